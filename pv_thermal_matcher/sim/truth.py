"""Ground truth of a simulated survey: exact poses and the scene, for ray casting any pixel.

:class:`GroundTruth` answers "what surface point does pixel (u, v) of image ``stamp_ns`` see?"
(:meth:`GroundTruth.raycast`, NaN where the ray leaves the scene) and the surface it belongs to
(:meth:`GroundTruth.surface_id`), projects ENU points into any image (``project``, ``visible``)
and transfers pixels between images (``transfer``). The evaluator and the matching engineers'
tests use it to decide whether two observations are the same point.

On disk (beside the bag, ``<output>/truth/``, see :func:`save_truth` / :func:`load_truth`):

* ``cameras.csv``: the export contract
  (``stamp_ns,latitude_deg,longitude_deg,altitude_m,qx,qy,qz,qw``, quaternion = optical -> ENU,
  ellipsoidal altitude) with the exact pose at every image stamp, plus extra columns
  ``east_m,north_m,up_m,strip`` (strip -1 = turn image).
* ``priors.csv``: the export contract with the raw GNSS/attitude prior at every image stamp (the
  baseline the evaluator compares against).
* ``scene.json``: ``format`` (``pv_thermal_truth/2``), ``seed``, ``scene`` (SceneConfig as a dict),
  ``extent_en_m``, ``enu_origin`` (latitude_deg, longitude_deg, altitude_m),
  ``mean_ground_height_m``, ``intrinsics`` (width_px, height_px, fx_px, fy_px, cx_px, cy_px,
  distortion), ``survey`` (the SurveyConfig that made it, for the record) and
  ``check_points_enu_m`` (the surface points a 5 x 5 pixel grid of the first image sees).
  ``Scene.build(scene, seed, extent_en_m)`` rebuilds the identical station; :func:`load_truth`
  recomputes the check points and refuses a scene that other simulator code rebuilds
  differently.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ..core.errors import InputError
from ..core.geometry import CameraIntrinsics, CameraPose, EnuFrame
from ..io.exports import camera_rows, read_cameras_csv, write_cameras_csv
from .scene import KIND_NONE, Scene, SceneConfig

TRUTH_FORMAT = 'pv_thermal_truth/2'
#: Columns the truth cameras.csv adds to the export contract (exact ENU position, strip index).
TRUTH_EXTRA_COLUMNS = ('east_m', 'north_m', 'up_m', 'strip')


class GroundTruth:
    """Exact camera poses by stamp plus the scene they look at."""

    def __init__(self, scene: Scene, intrinsics: CameraIntrinsics, enu: EnuFrame,
                 poses: dict[int, CameraPose], strips: dict[int, int] | None = None, *,
                 mean_ground_height_m: float | None = None) -> None:
        self.scene = scene
        self.intrinsics = intrinsics
        self.enu = enu
        self.poses = dict(poses)
        self.strips = dict(strips or {})
        # the paper's H_average: the survey's (measurement area's), else the whole scene's
        self.mean_ground_height_m = scene.mean_ground_height_m if mean_ground_height_m is None \
            else float(mean_ground_height_m)

    @property
    def stamps_ns(self) -> list[int]:
        return sorted(self.poses)

    def pose(self, stamp_ns: int) -> CameraPose:
        """True pose of the image with this stamp; InputError for an unknown stamp."""
        try:
            return self.poses[int(stamp_ns)]
        except KeyError:
            msg = f'no image with stamp {stamp_ns} ns in the ground truth'
            raise InputError(msg) from None

    def _hits(self, stamp_ns: int, uv_px: np.ndarray):
        pose = self.pose(stamp_ns)
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        return self.scene.intersect(pose.position_enu_m, pose.rays_enu(uv, self.intrinsics))

    def raycast(self, stamp_ns: int, uv_px: np.ndarray) -> np.ndarray:
        """ENU points (N, 3) seen by pixels (N, 2) of image ``stamp_ns``; NaN rows where the ray
        leaves the scene. Pixels follow the OpenCV convention (centres at integers)."""
        return self._hits(stamp_ns, uv_px).point

    def surface_id(self, stamp_ns: int, uv_px: np.ndarray) -> np.ndarray:
        """int64 (N,) surface ids (0 ground, else kind/object/row/table/module bits, -1 none)."""
        hits = self._hits(stamp_ns, uv_px)
        sid = hits.surface_id
        sid[hits.kind == KIND_NONE] = -1
        return sid

    def project(self, stamp_ns: int, points_enu_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N, 2) and depths (N,) of ENU points in image ``stamp_ns``."""
        return self.pose(stamp_ns).project(points_enu_m, self.intrinsics)

    def visible(self, stamp_ns: int, points_enu_m: np.ndarray, tolerance_m: float = 0.05
                ) -> np.ndarray:
        """True where the point is inside image ``stamp_ns`` and not hidden by another surface."""
        pts = np.asarray(points_enu_m, dtype=np.float64).reshape(-1, 3)
        uv, depth = self.project(stamp_ns, pts)
        ok = np.isfinite(uv).all(axis=1) & self.intrinsics.contains(np.nan_to_num(uv, nan=-9))
        out = np.zeros(len(pts), dtype=bool)
        if ok.any():
            seen = self.raycast(stamp_ns, uv[ok])
            dist = np.linalg.norm(seen - pts[ok], axis=1)
            out[ok] = np.nan_to_num(dist, nan=np.inf) <= tolerance_m
        return out

    def transfer(self, stamp_a: int, uv_a_px: np.ndarray, stamp_b: int) -> np.ndarray:
        """Where pixels (N, 2) of image a appear in image b: (N, 2), NaN rows where the surface
        point is outside image b or hidden there (the exact correspondence)."""
        pts = self.raycast(stamp_a, uv_a_px)
        uv_b, _ = self.project(stamp_b, pts)
        uv_b[~self.visible(stamp_b, pts)] = np.nan
        return uv_b


def save_truth(directory: Path, truth: GroundTruth, *, seed: int, survey: dict | None = None,
               priors: Mapping[int, CameraPose] | None = None) -> None:
    """Write ``cameras.csv``, ``scene.json`` and (given ``priors``, stamp -> prior pose)
    ``priors.csv`` into ``directory`` (created)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    stamps = truth.stamps_ns
    poses = [truth.poses[s] for s in stamps]
    rows = [dataclasses.replace(r, extra={
                'east_m': f'{p.position_enu_m[0]:.5f}', 'north_m': f'{p.position_enu_m[1]:.5f}',
                'up_m': f'{p.position_enu_m[2]:.5f}', 'strip': str(truth.strips.get(s, 0))})
            for s, p, r in zip(stamps, poses, camera_rows(stamps, poses, truth.enu), strict=True)]
    write_cameras_csv(directory / 'cameras.csv', rows, TRUTH_EXTRA_COLUMNS)
    if priors is not None:
        p_stamps = sorted(priors)
        write_cameras_csv(directory / 'priors.csv',
                          camera_rows(p_stamps, [priors[s] for s in p_stamps], truth.enu))
    k = truth.intrinsics
    doc = {
        'format': TRUTH_FORMAT,
        'seed': int(seed),
        'scene': truth.scene.config.to_dict(),
        'extent_en_m': list(truth.scene.extent_en_m),
        'enu_origin': {'latitude_deg': truth.enu.latitude_deg,
                       'longitude_deg': truth.enu.longitude_deg,
                       'altitude_m': truth.enu.altitude_m},
        'mean_ground_height_m': truth.mean_ground_height_m,
        'intrinsics': {'width_px': k.width_px, 'height_px': k.height_px, 'fx_px': k.fx_px,
                       'fy_px': k.fy_px, 'cx_px': k.cx_px, 'cy_px': k.cy_px,
                       'distortion': list(k.distortion)},
        'survey': survey or {},
        'check_points_enu_m': _check_points(truth).round(4).tolist() if stamps else [],
    }
    (directory / 'scene.json').write_text(json.dumps(doc, indent=2) + '\n')


def load_truth(directory: Path) -> GroundTruth:
    """Rebuild the :class:`GroundTruth` written by :func:`save_truth`.

    The exact poses come from the ENU columns of ``cameras.csv`` (so no geodetic round trip) and
    the rotations from the quaternion columns."""
    directory = Path(directory)
    try:
        doc = json.loads((directory / 'scene.json').read_text())
    except (OSError, ValueError) as exc:
        msg = f'cannot read {directory / "scene.json"}: {exc}'
        raise InputError(msg) from exc
    if doc.get('format') != TRUTH_FORMAT:
        msg = f'{directory / "scene.json"}: format {doc.get("format")!r}, expected {TRUTH_FORMAT}'
        raise InputError(msg)
    scene = Scene.build(SceneConfig.from_dict(doc['scene']), int(doc['seed']),
                        tuple(doc['extent_en_m']))
    k = dict(doc['intrinsics'])
    k['distortion'] = tuple(k.get('distortion', ()))
    intrinsics = CameraIntrinsics(**k)
    o = doc['enu_origin']
    enu = EnuFrame(o['latitude_deg'], o['longitude_deg'], o['altitude_m'])
    poses: dict[int, CameraPose] = {}
    strips: dict[int, int] = {}
    for row in read_cameras_csv(directory / 'cameras.csv'):
        try:
            p = [float(row.extra[c]) for c in TRUTH_EXTRA_COLUMNS[:3]]
            strips[row.stamp_ns] = int(row.extra.get('strip', 0))
        except (KeyError, ValueError) as exc:
            msg = f'{directory / "cameras.csv"}: bad truth column ({exc})'
            raise InputError(msg) from exc
        poses[row.stamp_ns] = CameraPose(np.array(p), row.enu_from_optical)
    truth = GroundTruth(scene, intrinsics, enu, poses, strips,
                        mean_ground_height_m=doc.get('mean_ground_height_m'))
    expected = np.asarray(doc.get('check_points_enu_m', []), dtype=np.float64).reshape(-1, 3)
    if poses and len(expected):
        got = _check_points(truth)
        if got.shape != expected.shape or np.nanmax(np.abs(got - expected)) > 2e-3:
            msg = (f'{directory}: the rebuilt scene does not reproduce the stored check points '
                   f'(truth written by a different simulator version?); regenerate the survey')
            raise InputError(msg)
    return truth


def _check_points(truth: GroundTruth) -> np.ndarray:
    """Surface points (25, 3) seen by a 5 x 5 pixel grid of the first image: stored in
    scene.json and compared on load, so a scene rebuilt by other code is caught."""
    k = truth.intrinsics
    u, v = np.meshgrid(np.linspace(0, k.width_px - 1, 5), np.linspace(0, k.height_px - 1, 5))
    return truth.raycast(truth.stamps_ns[0], np.stack([u.ravel(), v.ravel()], axis=1))
