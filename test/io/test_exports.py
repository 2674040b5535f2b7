"""The export contract: cameras.csv and tie_points.csv write and read back exactly."""

import math

import numpy as np
import pytest

from pv_thermal_matcher.core.errors import InputError
from pv_thermal_matcher.core.geometry import CameraPose, EnuFrame, enu_from_optical_dji
from pv_thermal_matcher.core.types import Observation, TieKind, TiePoint
from pv_thermal_matcher.io.exports import (
    CAMERAS_COLUMNS,
    TIE_POINTS_COLUMNS,
    camera_rows,
    iter_tie_rows,
    read_cameras_csv,
    read_tie_points_arrays,
    read_tie_points_csv,
    tie_rows,
    write_cameras_csv,
    write_tie_points_csv,
)


def test_cameras_csv_round_trip_keeps_poses_to_a_millimetre(tmp_path):
    enu = EnuFrame(23.25, 113.27, 10.0)
    poses = [CameraPose(np.array([3.0 * i, -2.0, 40.0 + i]), enu_from_optical_dji(1, -89, 10 * i))
             for i in range(5)]
    stamps = [1_781_492_400_000_000_000 + i * 999_999_937 for i in range(5)]
    path = tmp_path / 'cameras.csv'
    assert write_cameras_csv(path, camera_rows(stamps, poses, enu)) == 5
    assert path.read_text().splitlines()[0] == ','.join(CAMERAS_COLUMNS)
    rows = read_cameras_csv(path)
    assert [r.stamp_ns for r in rows] == stamps
    for r, p in zip(rows, poses, strict=True):
        back = r.pose(enu)
        assert np.allclose(back.position_enu_m, p.position_enu_m, atol=1e-3)
        assert np.allclose(back.enu_from_optical, p.enu_from_optical, atol=1e-8)


def test_extra_columns_are_kept(tmp_path):
    enu = EnuFrame(23.25, 113.27, 10.0)
    row = camera_rows([5], [CameraPose(np.zeros(3), np.eye(3))], enu)[0]
    row = type(row)(**{**row.__dict__, 'extra': {'aligned': '1'}})
    write_cameras_csv(tmp_path / 'c.csv', [row], ('aligned',))
    assert read_cameras_csv(tmp_path / 'c.csv')[0].extra == {'aligned': '1'}


def test_tie_points_csv_round_trip(tmp_path):
    obs = (Observation(10, 1.25, 2.5, 0.5), Observation(20, 3.0, 4.0, 3.125))
    tps = [TiePoint(7, TieKind.LINE_START, obs),
           TiePoint(8, TieKind.POINT, (Observation(20, 100.125, 200.0),))]
    path = tmp_path / 'tie_points.csv'
    assert write_tie_points_csv(path, tie_rows(tps)) == 3
    lines = path.read_text().splitlines()
    assert lines[0] == ','.join(TIE_POINTS_COLUMNS) + ',line_angle_rad'
    assert lines[3].endswith(',')  # a point has no segment direction
    rows = read_tie_points_csv(path)
    assert [(r.track_id, r.stamp_ns, r.u_px, r.v_px) for r in rows] == [
        (7, 10, 1.25, 2.5), (7, 20, 3.0, 4.0), (8, 20, 100.125, 200.0)]
    assert [r.line_angle_rad for r in rows[:2]] == [0.5, 3.125] and math.isnan(
        rows[2].line_angle_rad)
    # The lazy rows write the same file; the array reader gives the same values.
    lazy = tmp_path / 'lazy.csv'
    assert write_tie_points_csv(lazy, iter_tie_rows(tps)) == 3
    assert lazy.read_text() == path.read_text()
    track, stamp, uv = read_tie_points_arrays(path)
    assert track.tolist() == [7, 7, 8] and stamp.tolist() == [10, 20, 20]
    assert uv.tolist() == [[1.25, 2.5], [3.0, 4.0], [100.125, 200.0]]


def test_tie_points_csv_without_the_line_direction_reads_as_points(tmp_path):
    path = tmp_path / 'tie_points.csv'
    path.write_text('track_id,stamp_ns,u_px,v_px\n1,2,3.5,4\n')
    (row,) = read_tie_points_csv(path)
    assert (row.track_id, row.stamp_ns, row.u_px, row.v_px) == (1, 2, 3.5, 4.0)
    assert math.isnan(row.line_angle_rad)
    path.write_text('track_id,stamp_ns,u_px,v_px,line_angle_rad\n1,2,3.5,4,x\n')
    with pytest.raises(InputError, match=':2'):
        read_tie_points_csv(path)


def test_bad_files_raise_input_error_naming_the_problem(tmp_path):
    path = tmp_path / 'tie_points.csv'
    path.write_text('track_id,stamp_ns,u_px\n1,2,3\n')
    with pytest.raises(InputError, match='v_px'):
        read_tie_points_csv(path)
    path.write_text('track_id,stamp_ns,u_px,v_px\n1,2,x,4\n')
    with pytest.raises(InputError, match=':2'):
        read_tie_points_csv(path)
    with pytest.raises(InputError, match=':2'):
        read_tie_points_arrays(path)
    with pytest.raises(InputError, match='cannot open'):
        read_cameras_csv(tmp_path / 'none.csv')
