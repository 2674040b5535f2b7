"""Score a run (cameras.csv + tie_points.csv, the export contract) against the simulator's truth.

**Tie points.** Every pair of observations of one track is checked with the ground truth. A pair
(image A, pixel a) - (image B, pixel b) is *correct* when the surface point seen at a, projected
into B, lands within ``tolerance_px`` (default 3 px) of b, and is not hidden there by another
surface; or the same from b into A (whichever direction is better). *Depth edges* (panel borders,
table ends, building walls, tree rims) are tolerated: when a pixel lies within ``edge_radius_px``
(default 2 px) of a depth discontinuity (a pixel on the ring of that radius whose ray travels more
than ``depth_jump_m`` = 0.1 m further or less), the surface points seen from the ring pixels across
the discontinuity count as what the pixel may see, too; so a panel corner matched to a panel corner
is correct whichever side of the edge the rays fall. Visibility: the ray of the projected pixel
must meet the point within ``max(0.05 m, 3 pixel footprints)``.

Reported: pair precision (overall, within a strip, across strips, with a turn image, on elevated
structures more than 4 m above the terrain such as rooftop arrays, at ground level), tracks,
observations, images with tie points, tracks with every pair correct, and observations whose
stamp the truth does not know.

**Cameras.** cameras.csv rows are matched to the truth by stamp; positions in the truth's ENU
frame. Position RMSE per axis (X east, Y north, Z up) three ways: *absolute*; after removing the
*common offset* (mean error); and after a best-fit 7-parameter *similarity* (Helmert: scale,
rotation, translation; Umeyama's closed form), which measures the block's internal geometry that a
slowly wandering GNSS bias cannot reveal. Rotation error (angle of R_est^T R_true) median and p95,
absolute and after applying the similarity's rotation. The same numbers for the raw GNSS/attitude
*baseline* (the priors at the image stamps: ``truth/priors.csv``, or computed from a bag's
streams).

Public API: :class:`EvalConfig`, :func:`evaluate_run`, :func:`pair_correctness`,
:func:`camera_errors`, :func:`helmert`, :func:`format_report`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.config import check_range
from ..core.errors import InputError
from ..core.geometry import CameraPose, EnuFrame, rotation_angle_deg
from ..io.exports import CameraRow, TieRow, read_cameras_csv, read_tie_points_csv
from .truth import GroundTruth, load_truth


@dataclass(frozen=True)
class EvalConfig:
    """How strictly tie-point pairs are judged."""

    tolerance_px: float = 3.0  # the paper's delta_4 scale: a correct pair reprojects within 3 px
    edge_radius_px: float = 2.0
    depth_jump_m: float = 0.1
    max_track_observations: int = 60  # longer tracks: pairs of the first 60 observations only
    elevated_height_m: float = 4.0  # above the terrain: elevated (panel tops are <= 2.6 m)

    def __post_init__(self) -> None:
        check_range(self, 'tolerance_px', 0.0, 100.0, low_open=True)
        check_range(self, 'edge_radius_px', 0.0, 20.0)
        check_range(self, 'depth_jump_m', 0.0, 100.0, low_open=True)
        check_range(self, 'max_track_observations', 2, 100000)
        check_range(self, 'elevated_height_m', 0.0, 1000.0, low_open=True)


_RING = np.array([[math.cos(a), math.sin(a)] for a in np.arange(8) * math.pi / 4])


def _candidates(truth: GroundTruth, stamps: np.ndarray, uv: np.ndarray,
                config: EvalConfig) -> np.ndarray:
    """Surface points (N, 9, 3) each observation may see: its own ray's, then those across a
    depth edge within the edge radius (NaN where there is no such edge)."""
    n = len(stamps)
    out = np.full((n, 1 + len(_RING), 3), np.nan)
    for s in np.unique(stamps):
        idx = np.nonzero(stamps == s)[0]
        pose = truth.pose(int(s))
        centre = truth.scene.intersect(pose.position_enu_m, pose.rays_enu(uv[idx],
                                                                          truth.intrinsics))
        out[idx, 0] = centre.point
        if config.edge_radius_px <= 0:
            continue
        ring_uv = (uv[idx, None, :] + config.edge_radius_px * _RING[None]).reshape(-1, 2)
        ring = truth.scene.intersect(pose.position_enu_m, pose.rays_enu(ring_uv,
                                                                        truth.intrinsics))
        jump = np.abs(ring.t.reshape(len(idx), -1) - centre.t[:, None]) > config.depth_jump_m
        pts = ring.point.reshape(len(idx), -1, 3)
        pts[~jump] = np.nan
        out[idx, 1:] = pts
    return out


def _directional_error(truth: GroundTruth, cand: np.ndarray, target_stamps: np.ndarray,
                       target_uv: np.ndarray, config: EvalConfig) -> np.ndarray:
    """Smallest pixel distance (P,) in the target image between the target pixel and the
    projection of a visible candidate point (inf when none is visible within the tolerance)."""
    p, k = cand.shape[:2]
    best = np.full(p, np.inf)
    for s in np.unique(target_stamps):
        idx = np.nonzero(target_stamps == s)[0]
        pts = cand[idx].reshape(-1, 3)
        ok = np.isfinite(pts).all(axis=1)
        uv = np.full((len(pts), 2), np.nan)
        depth = np.full(len(pts), np.nan)
        if ok.any():
            uv[ok], depth[ok] = truth.project(int(s), pts[ok])
        err = np.linalg.norm(uv - np.repeat(target_uv[idx], k, axis=0), axis=1)
        err = np.where(np.isfinite(err), err, np.inf)
        near = np.nonzero(err <= config.tolerance_px)[0]
        if len(near):
            pose = truth.pose(int(s))
            seen = truth.scene.intersect(pose.position_enu_m,
                                         pose.rays_enu(uv[near], truth.intrinsics))
            tol_m = np.maximum(0.05, 3.0 * depth[near] / truth.intrinsics.fx_px)
            hidden = ~(np.linalg.norm(seen.point - pts[near], axis=1) <= tol_m)
            err[near[hidden]] = np.inf
        err[err > config.tolerance_px] = np.inf
        best[idx] = err.reshape(len(idx), k).min(axis=1)
    return best


def pair_correctness(truth: GroundTruth, stamps_a: np.ndarray, uv_a: np.ndarray,
                     stamps_b: np.ndarray, uv_b: np.ndarray, config: EvalConfig | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """For pairs (P,) of observations: correct (P,) bool and the best error (P,) px (inf: none
    within the tolerance). Stamps int64 (P,), pixels (P, 2) float64, OpenCV convention."""
    config = config or EvalConfig()
    stamps_a = np.asarray(stamps_a, dtype=np.int64)
    stamps_b = np.asarray(stamps_b, dtype=np.int64)
    uv_a = np.asarray(uv_a, dtype=np.float64).reshape(-1, 2)
    uv_b = np.asarray(uv_b, dtype=np.float64).reshape(-1, 2)
    cand_a = _candidates(truth, stamps_a, uv_a, config)
    cand_b = _candidates(truth, stamps_b, uv_b, config)
    err = np.minimum(_directional_error(truth, cand_a, stamps_b, uv_b, config),
                     _directional_error(truth, cand_b, stamps_a, uv_a, config))
    return err <= config.tolerance_px, err


# ----------------------------------------------------------------------------------------------
# Tie points


def _pairs(ties: Sequence[TieRow], known: set[int], max_obs: int
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Observation arrays (stamps, uv, track) of known stamps and the index pairs within tracks."""
    stamps = np.array([t.stamp_ns for t in ties if t.stamp_ns in known], dtype=np.int64)
    uv = np.array([[t.u_px, t.v_px] for t in ties if t.stamp_ns in known]).reshape(-1, 2)
    track = np.array([t.track_id for t in ties if t.stamp_ns in known], dtype=np.int64)
    order = np.argsort(track, kind='stable')
    ia, ib = [], []
    bounds = np.nonzero(np.diff(track[order]))[0] + 1
    for group in np.split(order, bounds):
        g = group[:max_obs]
        if len(g) >= 2:
            a, b = np.triu_indices(len(g), 1)
            ia.append(g[a])
            ib.append(g[b])
    ia_arr = np.concatenate(ia) if ia else np.zeros(0, dtype=np.int64)
    ib_arr = np.concatenate(ib) if ib else np.zeros(0, dtype=np.int64)
    return stamps, uv, track, np.stack([ia_arr, ib_arr], axis=1)


def _on_elevated_structures(truth: GroundTruth, stamps: np.ndarray, uv: np.ndarray,
                            config: EvalConfig) -> np.ndarray:
    """Per observation: does its pixel see a surface more than ``elevated_height_m`` above the
    terrain (rooftop arrays, buildings, trees)? There a plane prediction at the mean ground
    height is off by whole modules."""
    out = np.zeros(len(stamps), dtype=bool)
    for stamp in np.unique(stamps):
        sel = np.nonzero(stamps == stamp)[0]
        hit = truth.raycast(int(stamp), uv[sel])
        ok = np.isfinite(hit).all(axis=1)
        ground = np.full(len(sel), np.inf)
        ground[ok] = truth.scene.terrain.height(hit[ok, 0], hit[ok, 1])
        out[sel[ok]] = hit[ok, 2] - ground[ok] > config.elevated_height_m
    return out


def _ratio(num: int, den: int) -> float:
    return float(num) / den if den else float('nan')


def tie_point_metrics(truth: GroundTruth, ties: Sequence[TieRow],
                      config: EvalConfig | None = None, *,
                      pairs_csv: str | Path | None = None) -> dict:
    """Pair precision and counts of a tie-point export (see the module docstring).

    ``pairs_csv``: also write every judged pair (track_id, stamp_a_ns, u_a_px, v_a_px,
    stamp_b_ns, u_b_px, v_b_px, error_px (inf: nothing within the tolerance), correct)."""
    config = config or EvalConfig()
    known = set(truth.poses)
    stamps, uv, track, pairs = _pairs(ties, known, config.max_track_observations)
    out = {'observations': len(ties), 'observations_unknown_stamp': len(ties) - len(stamps),
           'tracks': len({t.track_id for t in ties}),
           'images_with_tie_points': len(set(stamps.tolist())), 'pairs': len(pairs)}
    if not len(pairs):
        out.update(pair_precision=float('nan'), pairs_correct=0)
        return out
    correct = np.zeros(len(pairs), dtype=bool)
    error = np.zeros(len(pairs))
    chunk = 50000
    for lo in range(0, len(pairs), chunk):
        pa, pb = pairs[lo:lo + chunk, 0], pairs[lo:lo + chunk, 1]
        correct[lo:lo + chunk], error[lo:lo + chunk] = pair_correctness(
            truth, stamps[pa], uv[pa], stamps[pb], uv[pb], config)
    if pairs_csv is not None:
        _write_pairs(pairs_csv, track, stamps, uv, pairs, error, correct)
    strip = np.array([truth.strips.get(int(s), 0) for s in stamps])
    sa, sb = strip[pairs[:, 0]], strip[pairs[:, 1]]
    turn = (sa < 0) | (sb < 0)
    within = ~turn & (sa == sb)
    across = ~turn & (sa != sb)
    elevated = _on_elevated_structures(truth, stamps, uv, config)[pairs[:, 0]]
    bad_tracks = set(track[pairs[~correct, 0]].tolist())
    n_tracks = len(set(track.tolist()))
    ids, counts = np.unique(track, return_counts=True)
    length = dict(zip(ids.tolist(), counts.tolist(), strict=True))
    pair_len = np.array([length[int(t)] for t in track[pairs[:, 0]]])
    by_length = {}
    for label, lo, hi in (('2', 2, 2), ('3-5', 3, 5), ('6+', 6, 1 << 30)):
        sel = (pair_len >= lo) & (pair_len <= hi)
        by_length[label] = _ratio(correct[sel].sum(), sel.sum())
    out.update(pairs_correct=int(correct.sum()), pair_precision=_ratio(correct.sum(), len(pairs)),
               pairs_within_strip=int(within.sum()),
               pair_precision_within_strip=_ratio(correct[within].sum(), within.sum()),
               pairs_across_strips=int(across.sum()),
               pair_precision_across_strips=_ratio(correct[across].sum(), across.sum()),
               pairs_with_turn_image=int(turn.sum()),
               pair_precision_with_turn_image=_ratio(correct[turn].sum(), turn.sum()),
               pairs_on_elevated_structures=int(elevated.sum()),
               pair_precision_on_elevated_structures=_ratio(correct[elevated].sum(),
                                                            elevated.sum()),
               pair_precision_at_ground_level=_ratio(correct[~elevated].sum(),
                                                     (~elevated).sum()),
               tracks_all_pairs_correct=_ratio(n_tracks - len(bad_tracks), n_tracks),
               pair_precision_by_track_length=by_length)
    return out


def _write_pairs(path: str | Path, track: np.ndarray, stamps: np.ndarray, uv: np.ndarray,
                 pairs: np.ndarray, error: np.ndarray, correct: np.ndarray) -> None:
    import csv

    with open(path, 'w', newline='') as f:
        w = csv.writer(f)
        w.writerow(['track_id', 'stamp_a_ns', 'u_a_px', 'v_a_px', 'stamp_b_ns', 'u_b_px',
                    'v_b_px', 'error_px', 'correct'])
        for (a, b), e, c in zip(pairs, error, correct, strict=True):
            w.writerow([int(track[a]), int(stamps[a]), f'{uv[a, 0]:.3f}', f'{uv[a, 1]:.3f}',
                        int(stamps[b]), f'{uv[b, 0]:.3f}', f'{uv[b, 1]:.3f}', f'{e:.3f}',
                        int(c)])


# ----------------------------------------------------------------------------------------------
# Cameras


def helmert(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Best-fit similarity dst ~ s R src + t (Umeyama 1991): (s, R (3, 3), t (3,)).

    ``src``, ``dst``: (N, 3), N >= 3. Collinear points leave the roll about their line arbitrary.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if len(src) < 3:
        msg = f'a similarity needs at least 3 cameras, got {len(src)}'
        raise InputError(msg)
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    u, d, vt = np.linalg.svd(cov)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    rot = u @ sign @ vt
    var = (xs ** 2).sum() / len(src)
    scale = float(np.trace(np.diag(d) @ sign) / var) if var > 0 else 1.0
    return scale, rot, mu_d - scale * rot @ mu_s


def _rmse(err: np.ndarray) -> dict:
    r = np.sqrt(np.mean(err ** 2, axis=0))
    return {'x_m': float(r[0]), 'y_m': float(r[1]), 'z_m': float(r[2]),
            'xyz_m': float(np.sqrt(np.mean(np.sum(err ** 2, axis=1))))}


def camera_errors(truth: GroundTruth, stamps: Sequence[int], poses: Sequence[CameraPose]
                  ) -> dict:
    """Position RMSE (absolute, common offset removed, after Helmert) and rotation errors of
    poses (ENU in the truth's frame) at image stamps the truth knows."""
    pairs = [(truth.poses[int(s)], p) for s, p in zip(stamps, poses, strict=True)
             if int(s) in truth.poses]
    out: dict = {'cameras': len(pairs), 'cameras_unknown_stamp': len(stamps) - len(pairs),
                 'cameras_missing': len(truth.poses) - len({int(s) for s in stamps
                                                            if int(s) in truth.poses})}
    if not pairs:
        return out
    p_true = np.array([t.position_enu_m for t, _ in pairs])
    p_est = np.array([e.position_enu_m for _, e in pairs])
    err = p_est - p_true
    rot = np.array([rotation_angle_deg(e.enu_from_optical, t.enu_from_optical) for t, e in pairs])
    out['position_rmse_absolute'] = _rmse(err)
    out['common_offset_m'] = [float(v) for v in err.mean(axis=0)]
    out['position_rmse_offset_removed'] = _rmse(err - err.mean(axis=0))
    out['rotation_error_deg'] = {'median': float(np.median(rot)),
                                 'p95': float(np.percentile(rot, 95))}
    if len(pairs) >= 3:
        s, r, t = helmert(p_est, p_true)
        aligned = (s * (r @ p_est.T)).T + t
        rot_h = np.array([rotation_angle_deg(r @ e.enu_from_optical, tr.enu_from_optical)
                          for tr, e in pairs])
        out['position_rmse_helmert'] = _rmse(aligned - p_true)
        out['helmert'] = {'scale': s, 'rotation_deg': rotation_angle_deg(np.eye(3), r),
                          'translation_m': [float(v) for v in t]}
        out['rotation_error_helmert_deg'] = {'median': float(np.median(rot_h)),
                                             'p95': float(np.percentile(rot_h, 95))}
    return out


def _poses_from_rows(rows: Sequence[CameraRow], enu: EnuFrame
                     ) -> tuple[list[int], list[CameraPose]]:
    if not rows:
        return [], []
    geo = np.array([[r.latitude_deg, r.longitude_deg, r.altitude_m] for r in rows])
    pos = enu.enu_from_geodetic(geo[:, 0], geo[:, 1], geo[:, 2])
    return ([r.stamp_ns for r in rows],
            [CameraPose(p, r.enu_from_optical) for p, r in zip(pos, rows, strict=True)])


def baseline_from_bag(truth: GroundTruth, bag: str | Path) -> tuple[list[int], list[CameraPose]]:
    """The raw GNSS/attitude priors at the truth's image stamps, from a bag's streams."""
    from ..io.bags import TOPIC_ATTITUDE, TOPIC_GNSS, iter_bag
    from ..io.decode import attitude_from_quaternion_msg, gnss_fix_from_msg
    from .sensors import SensorStreams, prior_at

    fixes, atts = [], []
    for m in iter_bag(bag, topics=(TOPIC_GNSS, TOPIC_ATTITUDE)):
        if m.topic == TOPIC_GNSS:
            fixes.append(gnss_fix_from_msg(m.message))
        else:
            atts.append(attitude_from_quaternion_msg(m.message))
    fixes.sort(key=lambda f: f.stamp_ns)
    atts.sort(key=lambda a: a.stamp_ns)
    if not fixes or not atts:
        msg = f'{bag}: no GNSS fixes or no attitude samples for the baseline'
        raise InputError(msg)
    enu = truth.enu
    streams = SensorStreams(
        enu, np.array([f.stamp_ns for f in fixes], dtype=np.int64),
        enu.enu_from_geodetic([f.latitude_deg for f in fixes], [f.longitude_deg for f in fixes],
                              [f.altitude_m for f in fixes]),
        np.eye(3), np.array([a.stamp_ns for a in atts], dtype=np.int64),
        np.array([a.enu_from_optical for a in atts]), float('nan'))
    stamps, poses = [], []
    for s in truth.stamps_ns:
        try:
            poses.append(prior_at(streams, s).pose)
            stamps.append(s)
        except InputError:
            continue  # image outside the streams: no baseline for it
    return stamps, poses


def evaluate_run(run_dir: str | Path, truth_dir: str | Path, *, bag: str | Path | None = None,
                 config: EvalConfig | None = None, pairs_csv: str | Path | None = None) -> dict:
    """All metrics of a run directory against a truth directory (see the module docstring)."""
    run_dir, truth_dir = Path(run_dir), Path(truth_dir)
    truth = load_truth(truth_dir)
    result: dict = {'run': str(run_dir), 'truth': str(truth_dir),
                    'truth_images': len(truth.poses)}
    cam_path = run_dir / 'cameras.csv'
    if cam_path.is_file():
        result['cameras'] = camera_errors(truth, *_poses_from_rows(read_cameras_csv(cam_path),
                                                                   truth.enu))
    tie_path = run_dir / 'tie_points.csv'
    if tie_path.is_file():
        result['tie_points'] = tie_point_metrics(truth, read_tie_points_csv(tie_path), config,
                                                 pairs_csv=pairs_csv)
    if bag is not None:
        result['baseline'] = camera_errors(truth, *baseline_from_bag(truth, bag))
    elif (truth_dir / 'priors.csv').is_file():
        rows = read_cameras_csv(truth_dir / 'priors.csv')
        result['baseline'] = camera_errors(truth, *_poses_from_rows(rows, truth.enu))
    if 'cameras' not in result and 'tie_points' not in result:
        msg = f'{run_dir}: neither cameras.csv nor tie_points.csv'
        raise InputError(msg)
    return result


def _f(value: object, digits: int = 3) -> str:
    if isinstance(value, float):
        return 'n/a' if math.isnan(value) else f'{value:.{digits}f}'
    return str(value)


def format_report(result: dict) -> str:
    """A human-readable table of :func:`evaluate_run`'s result."""
    lines = [f'run {result["run"]} vs truth {result["truth"]} ({result["truth_images"]} images)']
    tp = result.get('tie_points')
    if tp:
        lines.append('')
        lines.append('tie points')
        for key in ('observations', 'tracks', 'images_with_tie_points', 'pairs', 'pairs_correct',
                    'pair_precision', 'pair_precision_within_strip',
                    'pair_precision_across_strips', 'pair_precision_with_turn_image',
                    'pairs_on_elevated_structures', 'pair_precision_on_elevated_structures',
                    'pair_precision_at_ground_level', 'tracks_all_pairs_correct',
                    'observations_unknown_stamp'):
            if key in tp:
                lines.append(f'  {key:<32} {_f(tp[key])}')
        for label, value in tp.get('pair_precision_by_track_length', {}).items():
            lines.append(f'  {"pair_precision, tracks of " + label:<32} {_f(value)}')
    for name in ('cameras', 'baseline'):
        cam = result.get(name)
        if not cam:
            continue
        lines.append('')
        title = 'cameras' if name == 'cameras' else 'baseline (raw GNSS/attitude priors)'
        lines.append(f'{title}: {cam["cameras"]} matched, {cam["cameras_missing"]} missing, '
                     f'{cam["cameras_unknown_stamp"]} unknown stamps')
        lines.append(f'  {"position RMSE (m)":<28} {"X":>8} {"Y":>8} {"Z":>8} {"XYZ":>8}')
        for key, label in (('position_rmse_absolute', 'absolute'),
                           ('position_rmse_offset_removed', 'common offset removed'),
                           ('position_rmse_helmert', 'after 7-param similarity')):
            if key in cam:
                r = cam[key]
                lines.append(f'  {label:<28} {r["x_m"]:8.3f} {r["y_m"]:8.3f} {r["z_m"]:8.3f} '
                             f'{r["xyz_m"]:8.3f}')
        for key, label in (('rotation_error_deg', 'rotation error (deg)'),
                           ('rotation_error_helmert_deg', 'rotation after similarity (deg)')):
            if key in cam:
                lines.append(f'  {label:<34} median {cam[key]["median"]:.3f}  '
                             f'p95 {cam[key]["p95"]:.3f}')
    return '\n'.join(lines)
