"""What a run's tie structure can give: its tie points refined again, as recorded, without the
wrong observations, or re-made as exact projections.

Feeds ``RUN/tie_points.csv`` image by image with the GNSS/attitude priors of ``RUN/priors.csv``
into the pipeline's smoother, then runs batch LM from the priors (``Smoother.batch_adjust``) and
scores the cameras with the evaluator. ``--ties``:

* ``raw``: the observations as the run recorded them;
* ``clean``: without the observations the truth calls wrong (farther than ``--wrong-m`` from
  their track's median surface point);
* ``perfect``: the clean tracks re-made as exact projections of their mean surface point plus
  Gaussian noise (``--noise-px``, 0.13 px: the real endpoints' error across their segment,
  where they weigh; at 0.25 px the "perfect" ties were noisier than the real ones there,
  session 35): the same track structure with perfect association.

A line endpoint keeps its segment direction from the CSV (``line_angle_rad``; a run from before
that column has none, and every observation is then weighed as a point), so the smoother weighs
it along and across its segment as the run did (``--smoother '{"line_directions": "none"}'``
weighs all alike). The priors get the simulator's default sensor sigmas (the run's bag is not
read). Prints the camera errors after the best-fit similarity, the mean rotation error vector (a
common tilt shows there) and the reprojection RMS of the estimate against that of the truth poses
with the same tracks: equal costs with different poses mean the tie points cannot tell them
apart. ``--start`` says where the solve starts: ``priors`` (default) is batch LM from the priors
(``Smoother.batch_adjust``, the reference); ``incremental`` is the pipeline's last refinement
(``Smoother.refine``) from the window-by-window solution the feed built (it restarts from the
priors when that strayed, ``restarted``); ``run`` the same refinement from the run's own
cameras (``RUN/cameras.csv``, the pipeline's result): where it ends tells whether the run
stopped at a minimum; ``truth`` from the truth poses: where that ends is the cost's own
minimum, so an error left there is the model's (ties and priors), not the solver's.

    nice -n 10 .venv/bin/python bench/refine_ties.py RUN --truth TRUTH --ties clean [--images 340]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import cv2
import gtsam
import numpy as np

from pv_thermal_matcher.core.config import SmootherConfig
from pv_thermal_matcher.core.geometry import CameraIntrinsics
from pv_thermal_matcher.core.smoother import Smoother
from pv_thermal_matcher.core.tracks import TrackObservation
from pv_thermal_matcher.core.types import PosePrior, TieKind
from pv_thermal_matcher.io.exports import read_cameras_csv, read_tie_points_csv
from pv_thermal_matcher.sim.evaluate import _poses_from_rows, camera_errors, helmert
from pv_thermal_matcher.sim.sensors import SensorConfig
from pv_thermal_matcher.sim.truth import load_truth


def _surface_points(truth, tid: np.ndarray, stamps: np.ndarray, uv: np.ndarray,
                    wrong_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Per observation: consistent with its track (bool) and the track's mean surface point."""
    pts = np.full((len(tid), 3), np.nan)
    for s in np.unique(stamps):
        i = np.flatnonzero(stamps == s)
        pts[i] = truth.raycast(int(s), uv[i])
    good = np.zeros(len(tid), bool)
    mean = np.full((len(tid), 3), np.nan)
    order = np.argsort(tid, kind='stable')
    for grp in np.split(order, np.flatnonzero(np.diff(tid[order])) + 1):
        d = np.linalg.norm(pts[grp] - np.nanmedian(pts[grp], axis=0), axis=1)
        ok = grp[d < wrong_m]
        good[ok] = True
        if len(ok):
            mean[grp] = np.nanmean(pts[ok], axis=0)
    return good, mean


def _residual_rms(sm: Smoother) -> float:
    pairs = [(tid, k) for tid, t in sm._tracks.items() if t.point is not None
             for k, a in enumerate(t.active) if a]
    r = sm._residual_norms(pairs)
    r = r[np.isfinite(r)]
    return float(np.sqrt(np.mean(r ** 2))) if len(r) else float('nan')


def _move_to(sm: Smoother, poses: dict) -> None:
    """Every camera with a pose in ``poses`` (stamp -> CameraPose) there, every tie point
    intersected again at the poses."""
    for c in sm._cams:
        if c.stamp_ns in poses:
            t = poses[c.stamp_ns]
            c.pose = gtsam.Pose3(gtsam.Rot3(t.enu_from_optical), t.position_enu_m)
    for t in sm._tracks.values():
        if t.point is not None:
            t.point = sm._dlt(t, [k for k, a in enumerate(t.active) if a])[0]


def run(run_dir: Path, truth_dir: Path, ties: str, *, images: int, noise_px: float,
        wrong_m: float, smoother: dict, seed: int, start: str = 'priors') -> dict:
    truth = load_truth(truth_dir)
    stamps, priors = _poses_from_rows(read_cameras_csv(run_dir / 'priors.csv'), truth.enu)
    if images:
        stamps, priors = stamps[:images], priors[:images]
    known = set(stamps)
    rows = [r for r in read_tie_points_csv(run_dir / 'tie_points.csv') if r.stamp_ns in known]
    tid = np.array([r.track_id for r in rows])
    st = np.array([r.stamp_ns for r in rows])
    uv = np.array([[r.u_px, r.v_px] for r in rows], dtype=np.float64).reshape(-1, 2)
    angle = np.array([r.line_angle_rad for r in rows], dtype=np.float64)
    good, mean = _surface_points(truth, tid, st, uv, wrong_m)
    keep = np.ones(len(tid), bool) if ties == 'raw' else good
    if ties == 'perfect':
        rng = np.random.default_rng(seed)
        for s in np.unique(st):
            i = np.flatnonzero((st == s) & keep)
            if len(i):
                proj, _ = truth.project(int(s), mean[i])
                uv[i] = proj + rng.normal(0.0, noise_px, proj.shape)
    by_image = defaultdict(list)
    for k in np.flatnonzero(keep):
        line = bool(np.isfinite(angle[k]))
        by_image[int(st[k])].append(TrackObservation(
            int(tid[k]), TieKind.LINE_START if line else TieKind.POINT, int(st[k]),
            float(uv[k, 0]), float(uv[k, 1]), float(angle[k])))
    sensors = SensorConfig()
    sigma, att = np.asarray(sensors.gnss_sigma_m), sensors.attitude_sigma_deg
    sm = Smoother(SmootherConfig(**smoother))
    intr = CameraIntrinsics()
    t0 = time.process_time()
    for s, p in zip(stamps, priors, strict=True):
        sm.add_image(int(s), PosePrior(p, sigma, att), intr, by_image.get(int(s), []))
    if start == 'priors':
        sm.batch_adjust()
        restarted = False
    else:
        if start == 'truth':
            _move_to(sm, truth.poses)
        elif start == 'run':
            _move_to(sm, dict(zip(*_poses_from_rows(read_cameras_csv(run_dir / 'cameras.csv'),
                                                    truth.enu), strict=True)))
        restarted = sm.refine().restarted  # from the priors after all if it strayed
    est = sm.camera_estimates()
    out = {'ties': ties, 'start': start, 'restarted': restarted, 'images': len(stamps),
           'observations': int(keep.sum()),
           'line_endpoints': int((keep & np.isfinite(angle)).sum()),
           'wrong_dropped': int((~good).sum()) if ties != 'raw' else 0,
           'cpu_s': round(time.process_time() - t0, 1)}
    cams = camera_errors(truth, [e.stamp_ns for e in est], [e.pose for e in est])
    out['aligned'] = sum(e.aligned for e in est)
    out['position_rmse_helmert'] = cams['position_rmse_helmert']
    out['rotation_error_helmert_deg'] = cams['rotation_error_helmert_deg']
    pe = np.array([e.pose.position_enu_m for e in est])
    tp = [truth.poses[e.stamp_ns] for e in est]
    _, rot, _ = helmert(pe, np.array([t.position_enu_m for t in tp]))
    rv = np.array([np.degrees(cv2.Rodrigues((rot @ e.pose.enu_from_optical)
                                            @ t.enu_from_optical.T)[0].ravel())
                   for e, t in zip(est, tp, strict=True)])
    out['mean_rotation_vector_deg_enu'] = rv.mean(axis=0).round(3).tolist()
    out['residual_rms_px'] = round(_residual_rms(sm), 3)
    # The truth poses with the same tracks (points intersected at them): the cost to beat.
    _move_to(sm, truth.poses)
    out['truth_residual_rms_px'] = round(_residual_rms(sm), 3)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('run', type=Path, help='a process_bag output (tie_points.csv, priors.csv)')
    parser.add_argument('--truth', type=Path, required=True)
    parser.add_argument('--ties', choices=('raw', 'clean', 'perfect'), default='clean')
    parser.add_argument('--images', type=int, default=0, help='the first N images (0: all)')
    parser.add_argument('--noise-px', type=float, default=0.13)
    parser.add_argument('--wrong-m', type=float, default=0.25)
    parser.add_argument('--seed', type=int, default=1)
    parser.add_argument('--start', choices=('priors', 'incremental', 'run', 'truth'),
                        default='priors',
                        help='batch LM from the priors, or the last refinement from the '
                        'incremental solution, the run\'s cameras or the truth poses')
    parser.add_argument('--smoother', type=json.loads, default={},
                        help='SmootherConfig overrides, e.g. \'{"pixel_sigma_px": 0.5}\'')
    args = parser.parse_args(argv)
    print(json.dumps(run(args.run, args.truth, args.ties, images=args.images,
                         noise_px=args.noise_px, wrong_m=args.wrong_m, smoother=args.smoother,
                         seed=args.seed, start=args.start)))
    return 0


if __name__ == '__main__':
    sys.exit(main())
