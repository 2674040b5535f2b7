"""The export contract every run writes, and its readers.

* ``cameras.csv``: header ``stamp_ns,latitude_deg,longitude_deg,altitude_m,qx,qy,qz,qw``, one row
  per aligned image; the quaternion (x, y, z, w) rotates optical-frame vectors (REP-103 optical:
  x right, y down, z forward) into local ENU; the altitude is ellipsoidal like NavSatFix. More
  columns may follow the contract's (readers keep them in ``CameraRow.extra``).
* ``tie_points.csv``: header ``track_id,stamp_ns,u_px,v_px``, one row per observation; pixels in
  the OpenCV convention (centres at integers) in the intrinsics of the bag's camera_info. A
  fifth column ``line_angle_rad`` follows: for a line endpoint the direction of its segment in
  that image (rad from +u toward +v, in [0, pi)), empty for a point. An adjuster weighs the
  endpoint along and across it (the truth error is ~4x larger along; ``SmootherConfig``'s
  ``line_along_sigma_px`` / ``line_across_sigma_px``). Readers take files without it (NaN).

``stamp_ns`` is the image's header stamp in integer nanoseconds, exactly as in the bag. Values are
written with enough digits for sub-millimetre positions (1e-10 deg ~ 0.01 mm) and 1e-3 px.
"""

from __future__ import annotations

import csv
import math
from array import array
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.errors import InputError
from ..core.geometry import (
    CameraPose,
    EnuFrame,
    matrix_from_quaternion_xyzw,
    quaternion_xyzw_from_matrix,
)
from ..core.types import TiePoint

CAMERAS_COLUMNS = ('stamp_ns', 'latitude_deg', 'longitude_deg', 'altitude_m', 'qx', 'qy', 'qz',
                   'qw')
TIE_POINTS_COLUMNS = ('track_id', 'stamp_ns', 'u_px', 'v_px')
LINE_ANGLE_COLUMN = 'line_angle_rad'  # after the contract's columns; empty for a point


@dataclass(frozen=True)
class CameraRow:
    """One cameras.csv row; ``extra`` holds columns beyond the contract (name -> text)."""

    stamp_ns: int
    latitude_deg: float
    longitude_deg: float
    altitude_m: float
    qx: float
    qy: float
    qz: float
    qw: float
    extra: Mapping[str, str] = field(default_factory=dict)

    @property
    def enu_from_optical(self) -> np.ndarray:
        """Rotation (3, 3) of the row's quaternion."""
        return matrix_from_quaternion_xyzw(np.array([self.qx, self.qy, self.qz, self.qw]))

    def pose(self, enu: EnuFrame) -> CameraPose:
        """The row as a CameraPose in the ENU frame ``enu``."""
        pos = enu.enu_from_geodetic(self.latitude_deg, self.longitude_deg, self.altitude_m)[0]
        return CameraPose(pos, self.enu_from_optical)


@dataclass(frozen=True, slots=True)
class TieRow:
    """One tie_points.csv row (an observation of a track)."""

    track_id: int
    stamp_ns: int
    u_px: float
    v_px: float
    line_angle_rad: float = math.nan  # a line endpoint's segment direction, [0, pi); NaN: a point


def camera_rows(stamps_ns: Iterable[int], poses: Iterable[CameraPose], enu: EnuFrame
                ) -> list[CameraRow]:
    """CameraRows of ENU poses (converted to geodetic in the frame ``enu``)."""
    stamps = [int(s) for s in stamps_ns]
    poses = list(poses)
    if len(stamps) != len(poses):
        msg = f'{len(stamps)} stamps but {len(poses)} poses'
        raise InputError(msg)
    if not stamps:
        return []
    geo = enu.geodetic_from_enu(np.array([p.position_enu_m for p in poses]))
    rows = []
    for s, p, g in zip(stamps, poses, geo, strict=True):
        q = quaternion_xyzw_from_matrix(p.enu_from_optical)
        rows.append(CameraRow(s, float(g[0]), float(g[1]), float(g[2]), *(float(v) for v in q)))
    return rows


def iter_tie_rows(tie_points: Iterable[TiePoint]) -> Iterator[TieRow]:
    """One TieRow per observation of each tie point, in track order, lazily (millions of them
    at thousands of images: write them without holding them)."""
    return (TieRow(tp.track_id, o.stamp_ns, o.u_px, o.v_px, o.line_angle_rad)
            for tp in tie_points for o in tp.observations)


def tie_rows(tie_points: Iterable[TiePoint]) -> list[TieRow]:
    """:func:`iter_tie_rows` as a list."""
    return list(iter_tie_rows(tie_points))


def write_cameras_csv(path: str | Path, rows: Iterable[CameraRow],
                      extra_columns: tuple[str, ...] = ()) -> int:
    """Write cameras.csv (the contract's columns, then ``extra_columns`` from ``row.extra``);
    returns the number of rows."""
    n = 0
    with open(path, 'w', newline='') as f:
        w = csv.writer(f)
        w.writerow(CAMERAS_COLUMNS + tuple(extra_columns))
        for r in rows:
            w.writerow([int(r.stamp_ns), f'{r.latitude_deg:.10f}', f'{r.longitude_deg:.10f}',
                        f'{r.altitude_m:.4f}', f'{r.qx:.10f}', f'{r.qy:.10f}', f'{r.qz:.10f}',
                        f'{r.qw:.10f}', *(r.extra.get(c, '') for c in extra_columns)])
            n += 1
    return n


def write_tie_points_csv(path: str | Path, rows: Iterable[TieRow]) -> int:
    """Write tie_points.csv (the contract's columns and ``line_angle_rad``); returns the number
    of observations."""
    n = 0
    with open(path, 'w', newline='') as f:
        w = csv.writer(f)
        w.writerow(TIE_POINTS_COLUMNS + (LINE_ANGLE_COLUMN,))
        for r in rows:
            a = r.line_angle_rad
            w.writerow([int(r.track_id), int(r.stamp_ns), f'{r.u_px:.3f}', f'{r.v_px:.3f}',
                        f'{a:.5f}' if math.isfinite(a) else ''])
            n += 1
    return n


def _read(path: str | Path, columns: tuple[str, ...]) -> Iterable[tuple[int, dict[str, str]]]:
    path = Path(path)
    try:
        f = open(path, newline='')
    except OSError as exc:
        msg = f'cannot open {path}: {exc}'
        raise InputError(msg) from exc
    with f:
        reader = csv.DictReader(f)
        missing = [c for c in columns if c not in (reader.fieldnames or [])]
        if missing:
            msg = f'{path}: missing column(s) {", ".join(missing)} (header {reader.fieldnames})'
            raise InputError(msg)
        for line, row in enumerate(reader, start=2):
            yield line, row


def read_cameras_csv(path: str | Path) -> list[CameraRow]:
    """All rows of a cameras.csv, in file order; InputError naming the line on bad values."""
    out = []
    for line, row in _read(path, CAMERAS_COLUMNS):
        try:
            vals = [float(row[c]) for c in CAMERAS_COLUMNS[1:]]
            stamp = int(row['stamp_ns'])
        except (TypeError, ValueError) as exc:
            msg = f'{path}:{line}: bad value ({exc})'
            raise InputError(msg) from exc
        extra = {k: v for k, v in row.items() if k not in CAMERAS_COLUMNS and k is not None}
        out.append(CameraRow(stamp, *vals, extra=extra))
    return out


def _tie_values(path: str | Path) -> Iterator[tuple[int, int, float, float, float]]:
    """(track_id, stamp_ns, u_px, v_px, line_angle_rad) per row of a tie_points.csv, in file
    order (NaN angle: a point, or a file without the column); InputError naming the line on bad
    values."""
    for line, row in _read(path, TIE_POINTS_COLUMNS):
        try:
            angle = row.get(LINE_ANGLE_COLUMN) or ''
            yield (int(row['track_id']), int(row['stamp_ns']), float(row['u_px']),
                   float(row['v_px']), float(angle) if angle.strip() else math.nan)
        except (TypeError, ValueError) as exc:
            msg = f'{path}:{line}: bad value ({exc})'
            raise InputError(msg) from exc


def read_tie_points_arrays(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A tie_points.csv as arrays (track ids (N,), image stamps (N,), pixels (N, 2)), in file
    order, without an object per row (millions of them at thousands of images: the report
    once took 0.7 GB for them); InputError naming the line on bad values."""
    track, stamp, uv = array('q'), array('q'), array('d')
    for t, st, u, v, _ in _tie_values(path):
        track.append(t)
        stamp.append(st)
        uv.extend((u, v))
    return (np.array(track, dtype=np.int64), np.array(stamp, dtype=np.int64),
            np.array(uv, dtype=np.float64).reshape(-1, 2))


def read_tie_points_csv(path: str | Path) -> list[TieRow]:
    """All rows of a tie_points.csv, in file order; InputError naming the line on bad values."""
    return [TieRow(*values) for values in _tie_values(path)]
