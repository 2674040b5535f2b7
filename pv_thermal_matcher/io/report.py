"""A self-contained HTML report of one run: the pictures people look at before the numbers.

``write_report(run_dir, out_html)`` reads what ``process_bag`` (or a peer exported through the same
contract) writes into ``run_dir``:

* ``cameras.csv`` (required): the adjusted cameras; ``tie_points.csv`` (required): observations;
* ``priors.csv`` (optional, the cameras.csv columns): the GNSS/attitude prior of every image, for
  the trajectory and the adjustments vs GNSS (the paper's Table 2 metric); the simulator's
  ``truth/priors.csv`` is used when the run has none;
* ``frame_stats.csv`` (optional, :mod:`.frame_stats_csv`): per-image counts, rejections, timings;
* ``colmap/cameras.txt`` or ``cameras.txt`` (optional, COLMAP text model): the intrinsics; the
  H20T defaults otherwise;
* ``summary.json`` (optional): a flat dict of headline numbers shown as a table.

Tie points are triangulated here from the exported cameras (least-squares ray intersection), so
the cloud and the residual histograms describe exactly what was exported, for any method. With
``truth_dir`` (the simulator's ground truth, its ``cameras.csv``) the true trajectory is drawn and
camera errors vs truth are added. ``comparison`` rows (one mapping per method) become the
side-by-side table.

Pure: matplotlib with the Agg backend, no display, no ROS. Pictures are PNGs embedded as base64,
so the HTML file is all one needs to send.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402 - the backend must be chosen first
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402

from ..core.errors import InputError  # noqa: E402
from ..core.geometry import CameraIntrinsics, EnuFrame  # noqa: E402
from . import exports  # noqa: E402
from .frame_stats_csv import read_frame_stats_csv  # noqa: E402

#: Rejection counters of FrameStats, in the order of the paper's criteria, with their labels.
REJECTION_COLUMNS = (
    ('rejected_footprint_overlap', 'coverage (delta_3)'),
    ('rejected_length', 'length ratio (delta_1)'),
    ('rejected_slope', 'slope (delta_2)'),
    ('rejected_coordinate_difference', 'coordinate difference'),
    ('rejected_reprojection', 'reprojection (delta_4)'),
    ('rejected_post_adjustment', 'post-adjustment 3 x RMSE'),
)
#: Stage timers of FrameStats with their labels.
TIMING_COLUMNS = (
    ('time_blocks_ms', 'blocks'), ('time_lines_ms', 'lines'), ('time_points_ms', 'points'),
    ('time_matching_ms', 'matching'), ('time_criteria_ms', 'criteria'),
    ('time_smoother_ms', 'smoother'),
)
_DPI = 90
_CHUNK = 200_000  # observations per step of triangulate_tracks
_MIN_SPREAD = 1.0 - math.cos(math.radians(1.0))
_FIGSIZE = (7.5, 4.6)


@dataclass(frozen=True)
class RunData:
    """A run as arrays in one local ENU frame (the first camera's position as origin).

    ``positions_enu_m`` (N, 3) and ``rotations`` (N, 3, 3) enu_from_optical are the exported
    cameras sorted by stamp; ``prior_*`` the same for priors.csv (empty when absent);
    ``obs_track``, ``obs_stamp`` (M,) int64 and ``obs_uv_px`` (M, 2) float64 the observations.
    """

    stamps_ns: np.ndarray
    positions_enu_m: np.ndarray
    rotations: np.ndarray
    prior_stamps_ns: np.ndarray
    prior_positions_enu_m: np.ndarray
    obs_track: np.ndarray
    obs_stamp: np.ndarray
    obs_uv_px: np.ndarray
    intrinsics: CameraIntrinsics
    frame_stats: list[dict[str, object]]
    summary: dict[str, object]
    enu: EnuFrame


@dataclass(frozen=True)
class Triangulation:
    """Tie points intersected from the exported cameras (tracks with >= 2 usable rays)."""

    track_ids: np.ndarray  # (T,) int64
    points_enu_m: np.ndarray  # (T, 3)
    track_length: np.ndarray  # (T,) observations per track
    residual_uv_px: np.ndarray  # (K, 2) reprojection residuals of the observations used


def _read_cameras(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(stamps (N,), geodetic (N, 3), quaternions xyzw (N, 4)) from a cameras.csv, by stamp."""
    rows = exports.read_cameras_csv(path)
    stamps = np.array([r.stamp_ns for r in rows], dtype=np.int64)
    geo = np.array([[r.latitude_deg, r.longitude_deg, r.altitude_m] for r in rows]).reshape(-1, 3)
    quat = np.array([[r.qx, r.qy, r.qz, r.qw] for r in rows]).reshape(-1, 4)
    order = np.argsort(stamps, kind='stable')
    return stamps[order], geo[order], quat[order]


def _read_intrinsics(path: Path) -> CameraIntrinsics:
    """The first camera of a COLMAP cameras.txt (PINHOLE, SIMPLE_PINHOLE, OPENCV...)."""
    for line in path.read_text().splitlines():
        if not line.strip() or line.startswith('#'):
            continue
        parts = line.split()
        model, w, h, params = parts[1], int(parts[2]), int(parts[3]), list(map(float, parts[4:]))
        # COLMAP puts pixel centres at +0.5; this package at integers.
        if model.startswith('SIMPLE'):
            f, cx, cy = params[:3]
            return CameraIntrinsics(w, h, f, f, cx - 0.5, cy - 0.5)
        return CameraIntrinsics(w, h, params[0], params[1], params[2] - 0.5, params[3] - 0.5)
    msg = f'{path}: no camera line'
    raise InputError(msg)


def load_run(run_dir: str | Path, *, intrinsics: CameraIntrinsics | None = None,
             priors_csv: str | Path | None = None) -> RunData:
    """Read a run directory (see the module docstring); InputError when cameras.csv is missing.

    ``priors_csv``: the GNSS/attitude priors when the run folder has no priors.csv.
    """
    from ..core.geometry import matrix_from_quaternion_xyzw

    run_dir = Path(run_dir)
    cam_path = run_dir / 'cameras.csv'
    if not cam_path.is_file():
        msg = f'{run_dir}: no cameras.csv, nothing to report'
        raise InputError(msg)
    stamps, geo, quat = _read_cameras(cam_path)
    prior_path = run_dir / 'priors.csv'
    if not prior_path.is_file() and priors_csv is not None:
        prior_path = Path(priors_csv)
    p_stamps, p_geo, _ = (_read_cameras(prior_path) if prior_path.is_file()
                          else (np.zeros(0, np.int64), np.zeros((0, 3)), None))
    anchor = p_geo if len(p_geo) else geo
    if not len(anchor):
        msg = f'{cam_path}: no cameras'
        raise InputError(msg)
    enu = EnuFrame(float(anchor[0, 0]), float(anchor[0, 1]), float(anchor[0, 2]))
    pos = enu.enu_from_geodetic(geo[:, 0], geo[:, 1], geo[:, 2]) if len(geo) else np.zeros((0, 3))
    p_pos = (enu.enu_from_geodetic(p_geo[:, 0], p_geo[:, 1], p_geo[:, 2]) if len(p_geo)
             else np.zeros((0, 3)))
    rot = np.array([matrix_from_quaternion_xyzw(q) for q in quat]).reshape(-1, 3, 3)
    tie_path = run_dir / 'tie_points.csv'
    obs_track, obs_stamp, obs_uv = (exports.read_tie_points_arrays(tie_path) if tie_path.is_file()
                                    else (np.zeros(0, np.int64), np.zeros(0, np.int64),
                                          np.zeros((0, 2))))
    if intrinsics is None:
        found = [p for p in (run_dir / 'colmap' / 'cameras.txt', run_dir / 'cameras.txt')
                 if p.is_file()]
        intrinsics = _read_intrinsics(found[0]) if found else CameraIntrinsics()
    stats_path = run_dir / 'frame_stats.csv'
    summary_path = run_dir / 'summary.json'
    return RunData(
        stamps_ns=stamps, positions_enu_m=pos, rotations=rot, prior_stamps_ns=p_stamps,
        prior_positions_enu_m=p_pos,
        obs_track=obs_track, obs_stamp=obs_stamp, obs_uv_px=obs_uv,
        intrinsics=intrinsics,
        frame_stats=read_frame_stats_csv(stats_path) if stats_path.is_file() else [],
        summary=json.loads(summary_path.read_text()) if summary_path.is_file() else {},
        enu=enu)


def triangulate_tracks(run: RunData) -> Triangulation:
    """Least-squares intersection of every track's rays from the exported cameras.

    The point minimising the summed squared distances to the rays solves
    ``sum(I - d d^T) X = sum((I - d d^T) C)``, batched over tracks. Tracks with fewer than two
    rays in exported cameras, near-parallel rays or points behind a camera are left out.
    """
    index = {int(s): i for i, s in enumerate(run.stamps_ns)}
    cam = np.array([index.get(int(s), -1) for s in run.obs_stamp], dtype=np.int64)
    keep = cam >= 0
    track, cam, uv = run.obs_track[keep], cam[keep], run.obs_uv_px[keep]
    empty = Triangulation(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int64),
                          np.zeros((0, 2)))
    if not len(track):
        return empty
    ids, inverse, counts = np.unique(track, return_inverse=True, return_counts=True)
    k = run.intrinsics
    # In chunks of observations: whole-survey (N, 3, 3) temporaries took 0.7 GB at 3758 images.
    chunks = [slice(lo, lo + _CHUNK) for lo in range(0, len(track), _CHUNK)]
    a = np.zeros((len(ids), 3, 3))
    b = np.zeros((len(ids), 3))
    for sl in chunks:
        d_cam = np.stack([(uv[sl, 0] - k.cx_px) / k.fx_px, (uv[sl, 1] - k.cy_px) / k.fy_px,
                          np.ones(len(uv[sl]))], axis=1)
        d = np.einsum('nij,nj->ni', run.rotations[cam[sl]], d_cam)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        proj = np.eye(3) - d[:, :, None] * d[:, None, :]
        np.add.at(a, inverse[sl], proj)
        np.add.at(b, inverse[sl], np.einsum('nij,nj->ni', proj, run.positions_enu_m[cam[sl]]))
    # The smallest eigenvalue of A measures the ray spread: 1 - cos(angle) for two rays. Below
    # one degree of intersection angle the depth is too uncertain to draw (COLMAP uses 1.5 deg).
    ok = (counts >= 2) & (np.linalg.eigvalsh(a)[:, 0] > _MIN_SPREAD)
    points = np.full((len(ids), 3), np.nan)
    points[ok] = np.linalg.solve(a[ok], b[ok][:, :, None])[:, :, 0]
    projected = np.zeros((len(track), 2))
    bad_track = np.zeros(len(ids), dtype=bool)
    for sl in chunks:
        x_cam = np.einsum('nji,nj->ni', run.rotations[cam[sl]],
                          points[inverse[sl]] - run.positions_enu_m[cam[sl]])
        np.logical_or.at(bad_track, inverse[sl], ~(x_cam[:, 2] > 0))
        with np.errstate(divide='ignore', invalid='ignore'):
            projected[sl, 0] = k.fx_px * x_cam[:, 0] / x_cam[:, 2] + k.cx_px
            projected[sl, 1] = k.fy_px * x_cam[:, 1] / x_cam[:, 2] + k.cy_px
    ok &= ~bad_track
    use = ok[inverse]
    residual = projected[use] - uv[use]
    return Triangulation(ids[ok], points[ok], counts[ok], residual)


# ----------------------------------------------------------------------------------------------
# Figures


def _png(fig: plt.Figure) -> bytes:
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format='png', dpi=_DPI)
    plt.close(fig)
    return buf.getvalue()


def _truth_folder(truth_dir: Path) -> Path:
    """The simulator's truth folder: ``truth_dir`` itself or its ``truth/``."""
    for folder in (truth_dir, truth_dir / 'truth'):
        if (folder / 'cameras.csv').is_file():
            return folder
    msg = f'{truth_dir}: no truth cameras.csv'
    raise InputError(msg)


def _truth_positions(truth_dir: Path | None, run: RunData) -> dict[int, np.ndarray]:
    """True camera centres by stamp in the run's ENU frame (empty without truth), from the
    simulator's ``truth/cameras.csv`` (the export contract with the exact poses)."""
    if truth_dir is None:
        return {}
    stamps, geo, _ = _read_cameras(truth_dir / 'cameras.csv')
    pos = run.enu.enu_from_geodetic(geo[:, 0], geo[:, 1], geo[:, 2])
    return {int(s): p for s, p in zip(stamps, pos, strict=True)}


def _plan_axes(run: RunData, truth: Mapping[int, np.ndarray], *, colorbar: bool = False
               ) -> tuple[plt.Figure, plt.Axes, tuple[np.ndarray, np.ndarray] | None]:
    """A plan-view figure sized to the survey's shape, limited to the survey (GNSS prior, else
    truth, else the cameras) plus a margin, so one lost camera or a far point does not shrink
    the picture; returns the figure, its axes and the (low, high) east/north box."""
    if len(run.prior_positions_enu_m):
        ref = run.prior_positions_enu_m
    elif truth:
        ref = np.array(list(truth.values()))
    else:
        ref = run.positions_enu_m
    box = None
    aspect = 1.0
    if len(ref):
        span = ref[:, :2].max(axis=0) - ref[:, :2].min(axis=0)
        margin = 6.0 + 0.1 * float(span.max())
        box = (ref[:, :2].min(axis=0) - margin, ref[:, :2].max(axis=0) + margin)
        extent = box[1] - box[0]
        aspect = float(extent[1] / extent[0])
    width = _FIGSIZE[0] * (0.85 if colorbar else 0.75)
    height = min(9.0, max(3.5, width * aspect + 0.8))
    fig, ax = plt.subplots(figsize=(width + (1.2 if colorbar else 0.0), height))
    if box is not None:
        ax.set_xlim(box[0][0], box[1][0])
        ax.set_ylim(box[0][1], box[1][1])
    ax.set_aspect('equal', adjustable='box')
    ax.set_xlabel('east (m)')
    ax.set_ylabel('north (m)')
    return fig, ax, box


def _outside(box: tuple[np.ndarray, np.ndarray] | None, points: np.ndarray) -> int:
    """How many points (N, 2+) lie outside the plan-view box."""
    if box is None or not len(points):
        return 0
    inside = np.all((points[:, :2] >= box[0]) & (points[:, :2] <= box[1]), axis=1)
    return int((~inside).sum())


def _nice_factor(value: float) -> int:
    """The largest 1-2-5 step not above ``value`` (at least 1): an arrow magnification."""
    if not math.isfinite(value) or value <= 1.0:
        return 1
    exp = 10 ** math.floor(math.log10(value))
    return int(max(m * exp for m in (1, 2, 5) if m * exp <= value))


def figure_trajectory(run: RunData, truth: Mapping[int, np.ndarray]) -> bytes:
    """Plan view of the flight: GNSS prior, adjusted cameras, truth, and the adjustment
    (adjusted - GNSS) as magnified arrows; unaligned images circled in red."""
    fig, ax, box = _plan_axes(run, truth)
    if len(run.prior_positions_enu_m):
        p = run.prior_positions_enu_m
        ax.plot(p[:, 0], p[:, 1], '-', color='0.8', lw=0.8, zorder=1)
        ax.scatter(p[:, 0], p[:, 1], s=10, marker='x', color='0.45', label='GNSS prior', zorder=2)
        aligned = set(run.stamps_ns.tolist())
        lost = np.array([s not in aligned for s in run.prior_stamps_ns.tolist()], dtype=bool)
        if lost.any():
            ax.scatter(p[lost, 0], p[lost, 1], s=60, facecolors='none', edgecolors='red',
                       lw=1.5, label=f'not aligned ({int(lost.sum())})', zorder=5)
    if truth:
        t = np.array([truth[s] for s in sorted(truth)])
        ax.scatter(t[:, 0], t[:, 1], s=14, marker='+', color='tab:green', label='truth',
                   zorder=3)
    q = run.positions_enu_m
    ax.scatter(q[:, 0], q[:, 1], s=9, color='tab:blue', label=f'adjusted ({len(q)})', zorder=4)
    adj = _adjustments(run)
    if adj is not None and len(run.prior_positions_enu_m) > 1:
        start = run.prior_positions_enu_m[adj[0]]
        # Magnify the arrows so the median one is about the spacing between images.
        gaps = np.linalg.norm(np.diff(run.prior_positions_enu_m[:, :2], axis=0), axis=1)
        size = float(np.median(np.linalg.norm(adj[1][:, :2], axis=1)))
        factor = _nice_factor(0.8 * float(np.median(gaps)) / size) if size > 0 else 1
        ax.quiver(start[:, 0], start[:, 1], factor * adj[1][:, 0], factor * adj[1][:, 1],
                  angles='xy', scale_units='xy', scale=1.0, color='tab:purple', width=0.004,
                  zorder=6, label=f'adjusted - GNSS (x{factor})')
    outside = _outside(box, q)
    ax.grid(alpha=0.3)
    ax.legend(loc='upper right', fontsize=8)
    ax.set_title('Flight trajectory (plan view)'
                 + (f'\n{outside} adjusted cameras outside the view' if outside else ''))
    return _png(fig)


def figure_adjustments(run: RunData) -> bytes | None:
    """Adjusted minus GNSS position per image, east/north/up: the paper's Table 2 quantity."""
    adj = _adjustments(run)
    if adj is None:
        return None
    idx, delta = adj
    fig, axes = plt.subplots(1, 2, figsize=_FIGSIZE, gridspec_kw={'width_ratios': [2.2, 1]})
    for c, (name, colour) in enumerate(zip('ENU', ('tab:blue', 'tab:orange', 'tab:green'),
                                           strict=True)):
        rms = math.sqrt(float(np.mean(delta[:, c] ** 2)))
        axes[0].plot(idx, delta[:, c], '.-', ms=3, lw=0.7, color=colour,
                     label=f'{name}: RMS {100 * rms:.1f} cm')
        axes[1].hist(delta[:, c], bins=30, histtype='step', color=colour, lw=1.4)
    axes[0].set_xlabel('image index (by stamp)')
    axes[0].set_ylabel('adjusted - GNSS (m)')
    axes[0].legend(fontsize=8)
    axes[0].grid(alpha=0.3)
    axes[0].set_title('Camera position adjustment vs GNSS')
    axes[1].set_xlabel('adjusted - GNSS (m)')
    axes[1].set_ylabel('images')
    axes[1].grid(alpha=0.3)
    return _png(fig)


def _adjustments(run: RunData) -> tuple[np.ndarray, np.ndarray] | None:
    if not len(run.prior_stamps_ns) or not len(run.stamps_ns):
        return None
    prior = {int(s): p for s, p in zip(run.prior_stamps_ns, run.prior_positions_enu_m,
                                       strict=True)}
    order = {int(s): i for i, s in enumerate(run.prior_stamps_ns)}
    rows = [(order[int(s)], p - prior[int(s)]) for s, p in zip(run.stamps_ns,
                                                               run.positions_enu_m, strict=True)
            if int(s) in prior]
    if not rows:
        return None
    return np.array([r[0] for r in rows]), np.array([r[1] for r in rows])


def figure_cloud(run: RunData, tri: Triangulation, truth: Mapping[int, np.ndarray]) -> bytes:
    """Plan view of the triangulated tie points coloured by track length, cameras on top."""
    fig, ax, box = _plan_axes(run, truth, colorbar=True)
    if len(tri.points_enu_m):
        order = np.argsort(tri.track_length, kind='stable')  # long tracks drawn last
        p, n = tri.points_enu_m[order], tri.track_length[order]
        vmax = max(3, int(np.percentile(n, 99)))
        sc = ax.scatter(p[:, 0], p[:, 1], c=n, s=1.5, cmap='viridis', vmin=2, vmax=vmax,
                        linewidths=0, rasterized=True)
        fig.colorbar(sc, ax=ax, label='observations per track', shrink=0.8)
    q = run.positions_enu_m
    ax.scatter(q[:, 0], q[:, 1], s=8, marker='^', color='tab:red', label='cameras')
    outside = _outside(box, tri.points_enu_m)
    ax.legend(loc='upper right', fontsize=8)
    ax.set_title(f'Tie-point cloud ({len(tri.points_enu_m)} points'
                 + (f', {outside} outside the view)' if outside else ')'))
    return _png(fig)


def figure_residuals(tri: Triangulation) -> bytes:
    """Histograms of reprojection residuals (u, v and their norm), log counts."""
    fig, axes = plt.subplots(1, 2, figsize=_FIGSIZE)
    r = tri.residual_uv_px
    if len(r):
        norm = np.linalg.norm(r, axis=1)
        lim = max(1.0, float(np.percentile(np.abs(r), 99.5)))
        bins = np.linspace(-lim, lim, 61)
        axes[0].hist(np.clip(r[:, 0], -lim, lim), bins=bins, histtype='step', lw=1.4,
                     label='u')
        axes[0].hist(np.clip(r[:, 1], -lim, lim), bins=bins, histtype='step', lw=1.4,
                     label='v')
        axes[0].legend(fontsize=8)
        top = max(1.0, float(np.percentile(norm, 99.5)))
        axes[1].hist(np.clip(norm, 0, top), bins=60, color='tab:purple', alpha=0.8)
        rms = math.sqrt(float(np.mean(norm ** 2)))
        axes[1].axvline(3 * rms, color='k', ls='--', lw=1, label=f'3 x RMSE = {3 * rms:.2f} px')
        axes[1].legend(fontsize=8)
    for ax, label in zip(axes, ('residual (px)', '|residual| (px)'), strict=True):
        ax.set_yscale('log')
        # Plain numbers on the log axis (1, 10, 100), clearer than the default 10^n.
        ax.yaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f'{v:g}'))
        ax.set_xlabel(label)
        ax.set_ylabel('observations')
        ax.grid(alpha=0.3)
    axes[0].set_title('Reprojection residuals')
    axes[1].set_title('Residual norm')
    return _png(fig)


def figure_per_image(run: RunData) -> bytes:
    """Tie-point observations per image, and rejections per criterion (frame_stats.csv)."""
    stats = run.frame_stats
    fig, axes = plt.subplots(2, 1, figsize=(_FIGSIZE[0], _FIGSIZE[1] * 1.3), sharex=True)
    if stats:
        x = np.arange(len(stats))
        obs = np.array([r['tie_observations'] for r in stats], dtype=float)
        aligned = np.array([bool(r['aligned']) for r in stats])
        turns = np.array([bool(r['strip_end_turn']) for r in stats])
        # Steps, one artist each (a bar per image and counter was 170 MB at 3758 images).
        edges = np.arange(len(stats) + 1) - 0.5
        axes[0].stairs(np.where(aligned, obs, 0.0), edges, fill=True, color='tab:blue')
        axes[0].stairs(np.where(aligned, 0.0, obs), edges, fill=True, color='tab:red')
        if turns.any():
            axes[0].scatter(x[turns], obs[turns], marker='v', color='k', s=14, zorder=3,
                            label='strip-end turn')
            axes[0].legend(fontsize=8)
        axes[0].set_ylabel('tie observations')
        axes[0].set_title('Per image: tie points (red = not aligned) and rejections')
        bottom = np.zeros(len(stats))
        for key, label in REJECTION_COLUMNS:
            values = np.array([r[key] for r in stats], dtype=float)
            if values.any():
                axes[1].stairs(bottom + values, edges, baseline=bottom, fill=True, label=label)
                bottom += values
        if bottom.any():
            axes[1].legend(fontsize=7, ncol=2)
    else:
        obs_per = np.unique(run.obs_stamp, return_counts=True)[1] if len(run.obs_stamp) else []
        axes[0].stairs(np.asarray(obs_per, dtype=float), np.arange(len(obs_per) + 1) - 0.5,
                       fill=True, color='tab:blue')
        axes[0].set_ylabel('tie observations')
        axes[0].set_title('Per image: tie points (no frame_stats.csv: no rejections)')
    axes[1].set_ylabel('rejected matches')
    axes[1].set_xlabel('image index (processing order)')
    for ax in axes:
        ax.grid(alpha=0.3)
    return _png(fig)


def figure_timings(run: RunData) -> bytes | None:
    """Stacked stage times per image and the distribution of the total (frame_stats.csv)."""
    stats = run.frame_stats
    if not stats:
        return None
    fig, axes = plt.subplots(1, 2, figsize=_FIGSIZE, gridspec_kw={'width_ratios': [2.2, 1]})
    x = np.arange(len(stats))
    edges = np.arange(len(stats) + 1) - 0.5
    bottom = np.zeros(len(stats))
    for key, label in TIMING_COLUMNS:
        values = np.array([r[key] for r in stats], dtype=float)
        axes[0].stairs(bottom + values, edges, baseline=bottom, fill=True, label=label)
        bottom += values
    total = np.array([r['time_total_ms'] for r in stats], dtype=float)
    axes[0].plot(x, total, color='k', lw=0.6, label='total')
    axes[0].set_xlabel('image index (processing order)')
    axes[0].set_ylabel('time (ms)')
    axes[0].legend(fontsize=7, ncol=2)
    axes[0].set_title('Time per image by stage')
    axes[1].hist(total, bins=30, color='0.4')
    for q, ls in ((50, '-'), (95, '--')):
        value = float(np.percentile(total, q))
        axes[1].axvline(value, color='tab:red', ls=ls, label=f'p{q} {value:.0f} ms')
    axes[1].legend(fontsize=8)
    axes[1].set_xlabel('total per image (ms)')
    axes[1].set_ylabel('images')
    for ax in axes:
        ax.grid(alpha=0.3)
    return _png(fig)


# ----------------------------------------------------------------------------------------------
# Numbers and HTML


def run_numbers(run: RunData, tri: Triangulation,
                truth: Mapping[int, np.ndarray] | None = None) -> dict[str, object]:
    """Headline numbers of a run (computed here, from the exports)."""
    images = len(run.prior_stamps_ns) if len(run.prior_stamps_ns) else len(run.stamps_ns)
    out: dict[str, object] = {
        'images': images,
        'images aligned': len(run.stamps_ns),
        'tracks': len(np.unique(run.obs_track)),
        'observations': len(run.obs_track),
        'tracks triangulated': len(tri.track_ids),
        'mean track length': (round(float(tri.track_length.mean()), 2)
                              if len(tri.track_length) else float('nan')),
    }
    if len(tri.residual_uv_px):
        norm = np.linalg.norm(tri.residual_uv_px, axis=1)
        out['reprojection RMS / median (px)'] = (f'{math.sqrt(float(np.mean(norm ** 2))):.2f}/'
                                                 f'{float(np.median(norm)):.2f}')
    adj = _adjustments(run)
    if adj is not None:
        rms = np.sqrt(np.mean(adj[1] ** 2, axis=0)) * 100.0
        out['RMS adjustment vs GNSS X/Y/Z (cm)'] = '/'.join(f'{v:.1f}' for v in rms)
    if truth:
        index = {int(s): i for i, s in enumerate(run.stamps_ns)}
        common = [s for s in truth if s in index]
        if common:
            err = np.array([run.positions_enu_m[index[s]] - truth[s] for s in common])
            rms = np.sqrt(np.mean(err ** 2, axis=0))
            out['camera error vs truth X/Y/Z (m)'] = '/'.join(f'{v:.3f}' for v in rms)
    if run.frame_stats:
        total = np.array([r['time_total_ms'] for r in run.frame_stats], dtype=float)
        out['time per image p50/p95 (ms)'] = (f'{np.percentile(total, 50):.0f}/'
                                              f'{np.percentile(total, 95):.0f}')
    return out


def stage_tables(run: RunData) -> tuple[dict[str, object], list[dict[str, object]]]:
    """Rejections per criterion summed over images, and per-stage time percentiles (ms)."""
    stats = run.frame_stats
    if not stats:
        return {}, []
    rejections: dict[str, object] = {'candidate matches': sum(int(r['candidate_matches'])
                                                              for r in stats)}
    for key, label in REJECTION_COLUMNS:
        rejections[f'rejected: {label}'] = sum(int(r[key]) for r in stats)
    rejections['tie observations'] = sum(int(r['tie_observations']) for r in stats)
    timings = []
    for key, label in (*TIMING_COLUMNS, ('time_total_ms', 'total')):
        values = np.array([r[key] for r in stats], dtype=float)
        timings.append({'stage': label,
                        'p50 (ms)': round(float(np.percentile(values, 50)), 1),
                        'p95 (ms)': round(float(np.percentile(values, 95)), 1),
                        'max (ms)': round(float(values.max()), 1),
                        'mean (ms)': round(float(values.mean()), 1)})
    return rejections, timings


def _fmt(value: object) -> str:
    if isinstance(value, float):
        if not math.isfinite(value):
            return '-'
        return f'{value:.4g}' if abs(value) < 1e5 else f'{value:,.0f}'
    if isinstance(value, int) and not isinstance(value, bool):
        return f'{value:,}'
    return str(value)


def html_table(rows: Sequence[Mapping[str, object]], columns: Sequence[str] | None = None) -> str:
    """An HTML table of rows (one mapping each); columns default to the union of their keys."""
    if columns is None:
        seen: dict[str, None] = {}
        for row in rows:
            seen.update(dict.fromkeys(row))
        columns = list(seen)
    head = ''.join(f'<th>{html.escape(str(c))}</th>' for c in columns)
    body = ''.join('<tr>' + ''.join(f'<td>{html.escape(_fmt(row.get(c, "")))}</td>'
                                    for c in columns) + '</tr>' for row in rows)
    return f'<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def _kv_table(values: Mapping[str, object]) -> str:
    body = ''.join(f'<tr><th>{html.escape(str(k))}</th><td>{html.escape(_fmt(v))}</td></tr>'
                   for k, v in values.items() if not isinstance(v, (dict, list)))
    return f'<table class="kv"><tbody>{body}</tbody></table>'


def _relative(path: Path, start: Path) -> str:
    import os

    return Path(os.path.relpath(path.resolve(), start.resolve())).as_posix()


def markdown_table(rows: Sequence[Mapping[str, object]]) -> str:
    """A Markdown pipe table of rows (one mapping each; columns from the first row)."""
    columns = list(rows[0])
    lines = ['| ' + ' | '.join(columns) + ' |', '|' + '---|' * len(columns)]
    lines += ['| ' + ' | '.join(_fmt(r.get(c, '')) for c in columns) + ' |' for r in rows]
    return '\n'.join(lines)


def _write_markdown(path: Path, title: str, note: str, numbers: Mapping[str, object],
                    comparison: Sequence[Mapping[str, object]] | None,
                    figures: Sequence[tuple[str, str, Path]]) -> None:
    rows = [{'quantity': k, 'value': v} for k, v in numbers.items()]
    parts = [f'# {title}', '', *([note, ''] if note else []), markdown_table(rows), '']
    if comparison:
        parts += ['## Comparison with the peers (same survey, same machine, one run)', '',
                  markdown_table(comparison), '']
    for name, caption, png in figures:
        parts += [f'![{name}]({_relative(png, path.parent)})', '', f'*{caption}*', '']
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text('\n'.join(parts), encoding='utf-8')


_CSS = """
body { font-family: system-ui, sans-serif; max-width: 1100px; margin: 2em auto; color: #222; }
h1 { font-size: 1.5em; }
h2 { font-size: 1.15em; margin-top: 1.6em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 0.6em 0; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 3px 8px; text-align: right; }
th { background: #f2f2f2; } table.kv th { text-align: left; }
td:first-child { text-align: left; }
figure { margin: 0.8em 0; } figcaption { font-size: 0.85em; color: #555; }
img { max-width: 100%; }
"""


def write_report(run_dir: str | Path, out_html: str | Path, *,
                 comparison: Sequence[Mapping[str, object]] | None = None,
                 truth_dir: str | Path | None = None, title: str | None = None,
                 intrinsics: CameraIntrinsics | None = None,
                 png_dir: str | Path | None = None, embed: bool = True,
                 markdown: str | Path | None = None, note: str = '') -> dict[str, object]:
    """Write the HTML report of ``run_dir`` to ``out_html``; returns the headline numbers.

    ``comparison``: rows of the side-by-side table (one mapping per method, same keys).
    ``png_dir``: also save each figure there as ``<name>.png``; with ``embed=False`` the HTML
    links those files instead of embedding them (smaller, for a repository). ``markdown``: also
    write a Markdown twin that links the PNGs (renders on code hosts; needs ``png_dir``).
    ``note``: a paragraph under the title (how the run was made).
    """
    if (markdown is not None or not embed) and png_dir is None:
        msg = 'write_report: markdown output and embed=False need png_dir'
        raise InputError(msg)
    truth_path = _truth_folder(Path(truth_dir)) if truth_dir is not None else None
    run = load_run(run_dir, intrinsics=intrinsics,
                   priors_csv=truth_path / 'priors.csv' if truth_path is not None else None)
    tri = triangulate_tracks(run)
    truth = _truth_positions(truth_path, run)
    numbers = run_numbers(run, tri, truth)
    figures: list[tuple[str, str, bytes | None]] = [
        ('trajectory', 'Flight trajectory: GNSS prior (grey x), adjusted cameras (blue), truth '
         '(green +) when known, and the adjustment from GNSS to adjusted as magnified purple '
         'arrows; red circles are images that were not aligned.',
         figure_trajectory(run, truth)),
        ('adjustment', 'Adjusted minus GNSS camera positions per image (east, north, up) and '
         'their distribution: the paper\'s "RMS of adjusted values of positions".',
         figure_adjustments(run)),
        ('cloud', 'Tie points intersected from the exported cameras, plan view, coloured by the '
         'number of images that observe them.', figure_cloud(run, tri, truth)),
        ('residuals', 'Reprojection residuals of every observation against its intersected '
         'point (log counts); the dashed line is the paper\'s 3 x RMSE rejection level.',
         figure_residuals(tri)),
        ('per_image', 'Tie-point observations per image (red bars: not aligned) and matches '
         'rejected per criterion.', figure_per_image(run)),
        ('timings', 'Processing time per image by stage, and the distribution of the total.',
         figure_timings(run)),
    ]
    # Pictures first (people look before they read), the detailed tables after them.
    parts = [f'<h1>{html.escape(title or f"Run report: {Path(run_dir).name}")}</h1>']
    if note:
        parts.append(f'<p>{html.escape(note)}</p>')
    parts += ['<h2>Numbers</h2>', _kv_table(numbers)]
    if comparison:
        parts += ['<h2>Comparison with the peers (same survey, same machine, one run)</h2>',
                  html_table(comparison)]
    if png_dir is not None:
        Path(png_dir).mkdir(parents=True, exist_ok=True)
    shown = [(name, caption, png) for name, caption, png in figures if png is not None]
    parts.append('<h2>Pictures</h2>')
    for name, caption, png in shown:
        if png_dir is not None:
            (Path(png_dir) / f'{name}.png').write_bytes(png)
        src = (f'data:image/png;base64,{base64.b64encode(png).decode("ascii")}' if embed
               else _relative(Path(png_dir) / f'{name}.png', Path(out_html).parent))
        parts.append(f'<figure><img alt="{name}" src="{html.escape(src)}">'
                     f'<figcaption>{html.escape(caption)}</figcaption></figure>')
    rejections, timings = stage_tables(run)
    if rejections:
        parts += ['<h2>Matches rejected per criterion (all images)</h2>', _kv_table(rejections),
                  '<h2>Time per image by stage</h2>', html_table(timings)]
    if run.summary:
        parts += ['<h2>Run summary (summary.json)</h2>', _kv_table(run.summary)]
    if markdown is not None:
        _write_markdown(Path(markdown), title or f'Run report: {Path(run_dir).name}', note,
                        numbers, comparison,
                        [(n, c, Path(png_dir) / f'{n}.png') for n, c, _ in shown])
    doc = ('<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
           f'<title>{html.escape(title or "pv_thermal_matcher report")}</title>'
           f'<style>{_CSS}</style></head><body>\n' + '\n'.join(parts) + '\n</body></html>\n')
    Path(out_html).parent.mkdir(parents=True, exist_ok=True)
    Path(out_html).write_text(doc, encoding='utf-8')
    return numbers
