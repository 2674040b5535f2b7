"""frame_stats.csv: FrameStats written and read back, neighbours summarised as counts."""

import dataclasses

import pytest

from pv_thermal_matcher.core.errors import InputError
from pv_thermal_matcher.core.types import FrameStats, NeighbourStats
from pv_thermal_matcher.io.frame_stats_csv import (
    FRAME_STATS_COLUMNS,
    read_frame_stats_csv,
    write_frame_stats_csv,
)


def _stats(i: int) -> FrameStats:
    neighbours = [NeighbourStats(neighbour_stamp_ns=10**9 * j, footprint_overlap=0.3 + 0.1 * j,
                                 matched=j % 2 == 0, accepted_line_matches=5 * j,
                                 accepted_point_matches=7 * j) for j in range(i)]
    return FrameStats(stamp_ns=1_700_000_000_123_456_789 + i, pv_blocks=20 + i,
                      background_blocks=12 - i, lines_detected=300, points_detected=410,
                      neighbours=neighbours, candidate_matches=900, rejected_length=3 * i,
                      rejected_slope=2, rejected_reprojection=1, tie_observations=450 + i,
                      strip_end_turn=i == 2, aligned=i != 3, time_lines_ms=31.25 + i / 3,
                      time_total_ms=181.5, error='decode failed, counted' if i == 3 else '')


def test_written_stats_read_back_with_types_and_neighbour_counts(tmp_path):
    stats = [_stats(i) for i in range(4)]
    path = tmp_path / 'frame_stats.csv'
    assert write_frame_stats_csv(path, iter(stats)) == 4
    assert path.read_text().splitlines()[0] == ','.join(FRAME_STATS_COLUMNS)
    rows = read_frame_stats_csv(path)
    assert len(rows) == 4
    for row, item in zip(rows, stats, strict=True):
        for f in dataclasses.fields(FrameStats):
            if f.name != 'neighbours':
                assert row[f.name] == getattr(item, f.name), f.name
                assert type(row[f.name]) is type(getattr(item, f.name)), f.name
    assert [r['neighbours'] for r in rows] == [0, 1, 2, 3]
    assert [r['neighbours_matched'] for r in rows] == [0, 1, 1, 2]
    assert rows[3]['neighbour_line_matches'] == 5 * (0 + 1 + 2)
    assert rows[3]['neighbour_point_matches'] == 7 * (0 + 1 + 2)


def test_reader_skips_unknown_and_defaults_missing_columns(tmp_path):
    path = tmp_path / 'frame_stats.csv'
    path.write_text('stamp_ns,tie_observations,future_column\n42,17,x\n')
    (row,) = read_frame_stats_csv(path)
    assert row['stamp_ns'] == 42 and row['tie_observations'] == 17
    assert row['rejected_slope'] == 0 and row['neighbours'] == 0 and row['aligned'] is False
    assert 'future_column' not in row


def test_reader_names_the_bad_column_and_line(tmp_path):
    path = tmp_path / 'frame_stats.csv'
    path.write_text('stamp_ns,tie_observations\n42,17\n43,many\n')
    with pytest.raises(InputError, match=r':3: column tie_observations'):
        read_frame_stats_csv(path)
    path.write_text('tie_observations\n17\n')
    with pytest.raises(InputError, match='no stamp_ns column'):
        read_frame_stats_csv(path)
