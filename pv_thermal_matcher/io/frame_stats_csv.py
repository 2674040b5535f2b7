"""Per-image statistics table ``frame_stats.csv``: one row per processed image.

``process_bag`` writes it beside ``cameras.csv`` and ``tie_points.csv``; the report reads it for
the per-image tie-point counts, rejections per criterion and timings.

Columns: every scalar field of :class:`~pv_thermal_matcher.core.types.FrameStats` in declaration
order (``stamp_ns`` first, integer nanoseconds; counts as integers; ``time_*_ms`` in milliseconds;
booleans as ``0``/``1``; ``error`` as text, empty when the frame was processed), followed by the
neighbour list summarised as counts:

* ``neighbours``: neighbours considered (pairs whose footprints were compared);
* ``neighbours_matched``: of those, pairs that were matched (passed the coverage criterion);
* ``neighbour_line_matches`` / ``neighbour_point_matches``: accepted matches summed over the
  neighbours.

Readers ignore columns they do not know, so more columns may follow without breaking them.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from collections.abc import Iterable
from pathlib import Path

from ..core.errors import InputError
from ..core.types import FrameStats

#: Scalar FrameStats fields and their Python types (from their defaults), in declaration order.
_SCALAR_FIELDS: tuple[tuple[str, type], ...] = tuple(
    (f.name, type(f.default)) for f in dataclasses.fields(FrameStats)
    if f.name != 'stamp_ns' and isinstance(f.default, (bool, int, float, str)))

#: The neighbour summary columns (integers).
NEIGHBOUR_COLUMNS = ('neighbours', 'neighbours_matched', 'neighbour_line_matches',
                     'neighbour_point_matches')

#: The header of frame_stats.csv.
FRAME_STATS_COLUMNS: tuple[str, ...] = (('stamp_ns',) + tuple(n for n, _ in _SCALAR_FIELDS)
                                        + NEIGHBOUR_COLUMNS)

#: Column name -> Python type of its values once read.
COLUMN_TYPES: dict[str, type] = {'stamp_ns': int, **dict(_SCALAR_FIELDS),
                                 **dict.fromkeys(NEIGHBOUR_COLUMNS, int)}


def _format(value: object) -> str:
    if isinstance(value, bool):
        return '1' if value else '0'
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else 'nan'
    return str(value)


def frame_stats_row(stats: FrameStats) -> dict[str, object]:
    """The table row of one image: scalar fields plus the neighbour summary counts."""
    row: dict[str, object] = {'stamp_ns': int(stats.stamp_ns)}
    for name, _ in _SCALAR_FIELDS:
        row[name] = getattr(stats, name)
    row['neighbours'] = len(stats.neighbours)
    row['neighbours_matched'] = sum(1 for n in stats.neighbours if n.matched)
    row['neighbour_line_matches'] = sum(n.accepted_line_matches for n in stats.neighbours)
    row['neighbour_point_matches'] = sum(n.accepted_point_matches for n in stats.neighbours)
    return row


def write_frame_stats_csv(path: str | Path, stats: Iterable[FrameStats]) -> int:
    """Write one row per image to ``path`` (overwritten); returns the number of rows written."""
    count = 0
    with Path(path).open('w', newline='', encoding='utf-8') as fh:
        writer = csv.writer(fh, lineterminator='\n')
        writer.writerow(FRAME_STATS_COLUMNS)
        for item in stats:
            row = frame_stats_row(item)
            writer.writerow([_format(row[c]) for c in FRAME_STATS_COLUMNS])
            count += 1
    return count


def _parse(column: str, text: str, path: Path, line: int) -> object:
    kind = COLUMN_TYPES[column]
    try:
        if kind is bool:
            return text.strip().lower() in ('1', 'true')
        if kind is int:
            return int(text)
        if kind is float:
            return float(text)
    except ValueError:
        msg = f'{path}:{line}: column {column} holds {text!r}, expected {kind.__name__}'
        raise InputError(msg) from None
    return text


def read_frame_stats_csv(path: str | Path) -> list[dict[str, object]]:
    """Read frame_stats.csv into one dict per row, values typed as in :data:`COLUMN_TYPES`.

    Known columns missing from the file take the FrameStats defaults (neighbour counts 0), unknown
    columns are skipped. A file without ``stamp_ns`` or with an unparsable value raises InputError.
    """
    path = Path(path)
    defaults = frame_stats_row(FrameStats(stamp_ns=0))
    rows: list[dict[str, object]] = []
    with path.open(newline='', encoding='utf-8') as fh:
        reader = csv.DictReader(fh)
        header = reader.fieldnames or []
        if 'stamp_ns' not in header:
            msg = f'{path}: no stamp_ns column (header: {",".join(header) or "empty"})'
            raise InputError(msg)
        known = [c for c in header if c in COLUMN_TYPES]
        for line, raw in enumerate(reader, start=2):
            row = dict(defaults)
            for column in known:
                text = raw.get(column)
                if text is not None:
                    row[column] = _parse(column, text, path, line)
            rows.append(row)
    return rows
