"""COLMAP text model export (cameras.txt, images.txt, points3D.txt) of a triangulated survey.

For COLMAP, GLOMAP and OpenMVS users: the model opens in COLMAP's GUI, ``colmap model_converter``
and ``pycolmap.Reconstruction(dir)``. The world frame is the survey's local ENU frame in metres.

Conventions converted here:

* COLMAP poses are world-to-camera (``x_cam = R X + t``) with quaternions (w, x, y, z); ours are
  ``enu_from_optical`` and the projection centre, with the same camera axes (x right, y down,
  z forward).
* COLMAP's pixel origin is the top-left corner of the top-left pixel, whose centre is (0.5, 0.5);
  OpenCV (ours) puts that centre at (0, 0). Principal points and observations get +0.5 px.

Only aligned images enter the model; a tie point enters when at least two of its observations
are in aligned images and it is triangulated.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from ..core.errors import InputError
from ..core.geometry import CameraIntrinsics, quaternion_xyzw_from_matrix
from ..core.types import CameraEstimate, TiePoint

_COLMAP_PIXEL_OFFSET = 0.5  # OpenCV pixel centre (0, 0) is COLMAP's (0.5, 0.5)


def image_name(stamp_ns: int) -> str:
    """The name an image gets in the exports: its stamp, as in the bag."""
    return f'{int(stamp_ns)}.png'


def _camera_line(camera_id: int, k: CameraIntrinsics) -> str:
    o = _COLMAP_PIXEL_OFFSET
    if k.distortion:
        d = list(k.distortion) + [0.0] * (4 - len(k.distortion))
        if len(k.distortion) > 4 and any(v != 0.0 for v in k.distortion[4:]):
            params = [k.fx_px, k.fy_px, k.cx_px + o, k.cy_px + o, d[0], d[1], d[2], d[3],
                      k.distortion[4], 0.0, 0.0, 0.0]
            model = 'FULL_OPENCV'
        else:
            params = [k.fx_px, k.fy_px, k.cx_px + o, k.cy_px + o, *d[:4]]
            model = 'OPENCV'
    else:
        params = [k.fx_px, k.fy_px, k.cx_px + o, k.cy_px + o]
        model = 'PINHOLE'
    return f'{camera_id} {model} {k.width_px} {k.height_px} ' + ' '.join(f'{p:.10g}'
                                                                        for p in params)


def write_colmap_text(directory: str | Path, cameras: Iterable[CameraEstimate],
                      tie_points: Iterable[TiePoint],
                      intrinsics: CameraIntrinsics | Mapping[int, CameraIntrinsics]
                      ) -> tuple[int, int]:
    """Write the three COLMAP text files into ``directory`` (created); returns the number of
    images and of 3D points written. ``intrinsics`` is one camera for all images or one per
    image stamp (identical intrinsics share a COLMAP camera)."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    aligned = [c for c in cameras if c.aligned]
    image_id = {c.stamp_ns: i + 1 for i, c in enumerate(aligned)}
    cam_ids: dict[CameraIntrinsics, int] = {}
    image_cam: dict[int, int] = {}
    for c in aligned:
        k = intrinsics if isinstance(intrinsics, CameraIntrinsics) else intrinsics.get(c.stamp_ns)
        if k is None:
            msg = f'no intrinsics for image {c.stamp_ns}'
            raise InputError(msg)
        image_cam[c.stamp_ns] = cam_ids.setdefault(k, len(cam_ids) + 1)

    # Observations per image (POINTS2D) and tracks per point (TRACK).
    points2d: dict[int, list[tuple[float, float, int]]] = {s: [] for s in image_id}
    point_lines: list[str] = []
    for tp in tie_points:
        obs = [o for o in tp.observations if o.stamp_ns in image_id]
        if tp.position_enu_m is None or len(obs) < 2:
            continue
        pid = len(point_lines) + 1
        track = []
        for o in obs:
            idx = len(points2d[o.stamp_ns])
            points2d[o.stamp_ns].append((o.u_px + _COLMAP_PIXEL_OFFSET,
                                         o.v_px + _COLMAP_PIXEL_OFFSET, pid))
            track.append(f'{image_id[o.stamp_ns]} {idx}')
        x, y, z = (float(v) for v in tp.position_enu_m)
        err = tp.reprojection_rms_px if np.isfinite(tp.reprojection_rms_px) else -1.0
        point_lines.append(f'{pid} {x:.6f} {y:.6f} {z:.6f} 255 255 255 {err:.6f} '
                           + ' '.join(track))

    with open(out / 'cameras.txt', 'w') as f:
        f.write('# Camera list with one line of data per camera:\n'
                '#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n'
                f'# Number of cameras: {len(cam_ids)}\n')
        for k, cid in cam_ids.items():
            f.write(_camera_line(cid, k) + '\n')
    with open(out / 'images.txt', 'w') as f:
        n_obs = sum(len(v) for v in points2d.values())
        f.write('# Image list with two lines of data per image:\n'
                '#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n'
                '#   POINTS2D[] as (X, Y, POINT3D_ID)\n'
                f'# Number of images: {len(aligned)}, mean observations per image: '
                f'{n_obs / max(1, len(aligned)):.1f}\n')
        for c in aligned:
            cam_from_world = c.pose.enu_from_optical.T
            t = -cam_from_world @ c.pose.position_enu_m
            qx, qy, qz, qw = quaternion_xyzw_from_matrix(cam_from_world)
            f.write(f'{image_id[c.stamp_ns]} {qw:.12f} {qx:.12f} {qy:.12f} {qz:.12f} '
                    f'{t[0]:.6f} {t[1]:.6f} {t[2]:.6f} {image_cam[c.stamp_ns]} '
                    f'{image_name(c.stamp_ns)}\n')
            f.write(' '.join(f'{u:.3f} {v:.3f} {pid}' for u, v, pid in points2d[c.stamp_ns])
                    + '\n')
    with open(out / 'points3D.txt', 'w') as f:
        f.write('# 3D point list with one line of data per point:\n'
                '#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n'
                f'# Number of points: {len(point_lines)}\n')
        for line in point_lines:
            f.write(line + '\n')
    return len(aligned), len(point_lines)
