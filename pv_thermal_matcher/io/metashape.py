"""Agisoft Metashape camera reference CSV (File > Import > Import Reference).

Columns: ``label,latitude,longitude,altitude,yaw,pitch,roll`` (WGS84 degrees, ellipsoidal metres
like the NavSatFix, angles in degrees). Import it with the delimiter ',' and the columns in that
order, coordinate system WGS 84 (EPSG::4326), rotation angles "Yaw, Pitch, Roll".

Metashape's reference yaw/pitch/roll is the drone convention: (0, 0, 0) looks straight down with
the image top towards north (Metashape Pro 2.x manual; the scripting ``ypr2mat`` differs). DJI's
gimbal angles put nadir at pitch -90, so Metashape's pitch is DJI's plus 90, while yaw (clockwise
from north) and roll are the same (this is how Metashape reads DJI's XMP).

Labels are the image names of the other exports (the stamp in ns); rename the images the same
way, or map the labels, before importing.
"""

from __future__ import annotations

import csv
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from ..core.geometry import EnuFrame, dji_angles_from_enu_from_optical
from ..core.types import CameraEstimate
from .colmap import image_name

METASHAPE_COLUMNS = ('label', 'latitude', 'longitude', 'altitude', 'yaw', 'pitch', 'roll')


def metashape_angles_deg(enu_from_optical: np.ndarray) -> tuple[float, float, float]:
    """(yaw, pitch, roll) in Metashape's reference convention of a camera rotation (3, 3)."""
    roll, pitch, yaw = dji_angles_from_enu_from_optical(enu_from_optical)
    return yaw, pitch + 90.0, roll


def write_metashape_reference(path: str | Path, cameras: Iterable[CameraEstimate],
                              enu: EnuFrame, *, aligned_only: bool = True) -> int:
    """Write the reference CSV of the cameras (aligned ones by default); returns the rows."""
    cams = [c for c in cameras if c.aligned or not aligned_only]
    with open(path, 'w', newline='') as f:
        w = csv.writer(f)
        w.writerow(METASHAPE_COLUMNS)
        if not cams:
            return 0
        geo = enu.geodetic_from_enu(np.array([c.pose.position_enu_m for c in cams]))
        for c, (lat, lon, alt) in zip(cams, geo, strict=True):
            yaw, pitch, roll = metashape_angles_deg(c.pose.enu_from_optical)
            w.writerow([image_name(c.stamp_ns), f'{lat:.10f}', f'{lon:.10f}', f'{alt:.4f}',
                        f'{yaw:.6f}', f'{pitch:.6f}', f'{roll:.6f}'])
    return len(cams)
