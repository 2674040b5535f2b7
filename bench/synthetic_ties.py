"""Synthetic tie points from known geometry: the smoother's test bed, independent of the frontend.

A serpentine nadir survey over flat ground with panel rows (points 0-2.5 m above the ground),
every ground point projected into every camera that sees it, as a frontend would deliver them:
image by image, each track starting with the neighbour's observation when a second image sees its
point, pixel noise, a fraction of wrong observations (whole-module shifts like the repetitive-grid
mismatches and random ones), GNSS with a constant offset, a slowly wandering bias and white noise,
attitude with noise. Used by test/core/test_smoother.py and bench/bench_triangulation.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pv_thermal_matcher.core.geometry import (
    CameraIntrinsics,
    CameraPose,
    axis_angle_matrix,
    enu_from_optical_dji,
)
from pv_thermal_matcher.core.types import PosePrior, TieKind


@dataclass(frozen=True)
class SyntheticObservation:
    """Duck-type twin of core.frontend.TrackObservation."""

    track_id: int
    kind: TieKind
    stamp_ns: int
    u_px: float
    v_px: float
    line_angle_rad: float = math.nan


@dataclass(frozen=True)
class SyntheticImage:
    stamp_ns: int
    truth: CameraPose
    prior: PosePrior
    observations: tuple[SyntheticObservation, ...]


@dataclass(frozen=True)
class SyntheticSurvey:
    intrinsics: CameraIntrinsics
    images: tuple[SyntheticImage, ...]
    landmarks_enu_m: np.ndarray  # (L, 3)
    outlier_observations: int
    total_observations: int


def _flight_plan(strips: int, per_strip: int, altitude_m: float, intrinsics: CameraIntrinsics,
                 front_overlap: float, side_overlap: float, turn_images: int
                 ) -> list[tuple[np.ndarray, float]]:
    """(position (3,), yaw_deg) per image: serpentine north/south strips with turning images."""
    gsd = altitude_m / intrinsics.fx_px
    along = intrinsics.height_px * gsd * (1.0 - front_overlap)
    across = intrinsics.width_px * gsd * (1.0 - side_overlap)
    plan: list[tuple[np.ndarray, float]] = []
    for s in range(strips):
        north = s % 2 == 0
        ys = np.arange(per_strip) * along
        if not north:
            ys = ys[::-1]
        for y in ys:
            plan.append((np.array([s * across, y, altitude_m]), 0.0 if north else 180.0))
        if s + 1 < strips:
            # Turn on a half circle beyond the strip end towards the next strip.
            y_end = ys[-1] + (along if north else -along)
            for k in range(turn_images):
                a = math.pi * (k + 1) / (turn_images + 1)
                x = s * across + across / 2 * (1 - math.cos(a))
                y = y_end + (1 if north else -1) * across / 2 * math.sin(a)
                yaw = (0.0 if north else 180.0) + math.degrees(a) * (1 if north else -1)
                plan.append((np.array([x, y, altitude_m]), yaw % 360.0))
    return plan


def _ou(rng: np.random.Generator, n: int, dt_s: float, tau_s: float, sigma: float) -> np.ndarray:
    """Ornstein-Uhlenbeck samples (n, 3): a slowly wandering bias with stationary sigma."""
    phi = math.exp(-dt_s / tau_s)
    out = np.zeros((n, 3))
    out[0] = rng.normal(0.0, sigma, 3)
    for i in range(1, n):
        out[i] = phi * out[i - 1] + rng.normal(0.0, sigma * math.sqrt(1 - phi * phi), 3)
    return out


class _TrackEmitter:
    """Turns sightings into frontend-like observations: a track starts (with the earlier
    sighting, as the frontend emits the neighbour's observation) when a second image sees its
    point. Adds pixel noise and wrong observations (whole-module shifts of 20-60 px, the
    repetitive-grid mismatches). ``line_noise_px`` (along, across): line endpoints get their
    noise along and across a segment instead, the segment along the image rows or columns, and
    its direction in the observation (None: the points' noise, no direction)."""

    def __init__(self, rng: np.random.Generator, pixel_sigma_px: float,
                 outlier_fraction: float,
                 line_noise_px: tuple[float, float] | None = None) -> None:
        self.rng = rng
        self.sigma = pixel_sigma_px
        self.outlier_fraction = outlier_fraction
        self.line_noise_px = line_noise_px
        self.pending: dict[int, tuple[int, float, float, bool, float]] = {}
        self.started: set[int] = set()
        self.outliers = 0

    def observe(self, stamp_ns: int, ids: np.ndarray, uv_px: np.ndarray,
                kinds: np.ndarray) -> list[SyntheticObservation]:
        rng = self.rng
        noisy = uv_px + rng.normal(0.0, self.sigma, uv_px.shape)
        wrong = rng.random(len(ids)) < self.outlier_fraction
        shift = rng.choice([-1.0, 1.0], (len(ids), 2)) * rng.uniform(20.0, 60.0, (len(ids), 2))
        angles = np.full(len(ids), math.nan)
        if self.line_noise_px is not None:
            line = kinds != TieKind.POINT
            angles[line] = rng.choice([0.0, math.pi / 2], int(line.sum()))
            e = rng.normal(0.0, 1.0, (len(ids), 2)) * np.asarray(self.line_noise_px)
            c, s = np.cos(angles), np.sin(angles)
            noisy[line] = uv_px[line] + np.column_stack([e[:, 0] * c - e[:, 1] * s,
                                                         e[:, 0] * s + e[:, 1] * c])[line]
        noisy[wrong] += shift[wrong]
        obs: list[SyntheticObservation] = []
        for j, (u, v), bad, kind, a in zip(map(int, ids), noisy, wrong, kinds, angles):
            kind = TieKind(int(kind))
            if j not in self.started:
                if j not in self.pending:
                    self.pending[j] = (stamp_ns, float(u), float(v), bool(bad), float(a))
                    continue
                s0, u0, v0, bad0, a0 = self.pending.pop(j)
                obs.append(SyntheticObservation(j, kind, s0, u0, v0, a0))
                self.outliers += bad0
                self.started.add(j)
            obs.append(SyntheticObservation(j, kind, stamp_ns, float(u), float(v), float(a)))
            self.outliers += bool(bad)
        return obs


def make_survey(*, strips: int = 4, per_strip: int = 25, altitude_m: float = 40.0,
                front_overlap: float = 0.8, side_overlap: float = 0.7, turn_images: int = 2,
                points_per_m2: float = 0.6, detect_probability: float = 0.7,
                pixel_sigma_px: float = 0.5, outlier_fraction: float = 0.1,
                gnss_offset_sigma_m: float = 1.5, gnss_wander_sigma_m: float = 0.3,
                gnss_wander_tau_s: float = 120.0, gnss_noise_m: float = 0.05,
                attitude_sigma_deg: float = 1.0, attitude_bias_deg: float = 0.0,
                interval_s: float = 0.75, line_noise_px: tuple[float, float] | None = None,
                seed: int = 0) -> SyntheticSurvey:
    """A seeded synthetic survey; see the module docstring. Defaults: about 4 x 27 images.
    ``attitude_bias_deg``: every attitude prior also turned by this much about one fixed axis
    (a sensor bias common to the survey; 0: white noise only). ``line_noise_px``: the line
    endpoints' noise along and across their segment (see _TrackEmitter; None: the points')."""
    rng = np.random.default_rng(seed)
    intr = CameraIntrinsics()
    plan = _flight_plan(strips, per_strip, altitude_m, intr, front_overlap, side_overlap,
                        turn_images)
    n = len(plan)
    truth = []
    for pos, yaw in plan:
        roll, pitch = rng.normal(0.0, 0.5, 2)  # gimbal jitter around nadir
        truth.append(CameraPose(pos, enu_from_optical_dji(roll, -90.0 + pitch, yaw)))

    # Ground points over the flown area; panel rows (every 6 m, 3 m deep) raise points to 1-2.5 m.
    centres = np.array([p.position_enu_m for p in truth])
    lo, hi = centres[:, :2].min(0) - 20.0, centres[:, :2].max(0) + 20.0
    count = int(points_per_m2 * np.prod(hi - lo))
    xy = rng.uniform(lo, hi, (count, 2))
    on_panel = np.mod(xy[:, 1], 6.0) < 3.0
    z = np.where(on_panel, 1.0 + 0.5 * np.mod(xy[:, 1], 6.0), 0.0) + rng.normal(0, 0.05, count)
    landmarks = np.column_stack([xy, z])
    kinds = np.where(on_panel, rng.integers(1, 3, count), 0)

    offset = rng.normal(0.0, gnss_offset_sigma_m, 3)
    wander = _ou(rng, n, interval_s, gnss_wander_tau_s, gnss_wander_sigma_m)
    stamps = [1_700_000_000_000_000_000 + int(i * interval_s * 1e9) for i in range(n)]

    emit = _TrackEmitter(rng, pixel_sigma_px, outlier_fraction, line_noise_px)
    images = []
    for i, pose in enumerate(truth):
        uv, depth = pose.project(landmarks, intr)
        vis = np.flatnonzero(intr.contains(uv, 2.0) & (depth > 0)
                             & (rng.random(count) < detect_probability))
        obs = emit.observe(stamps[i], vis, uv[vis], kinds[vis])
        gnss = pose.position_enu_m + offset + wander[i] + rng.normal(0.0, gnss_noise_m, 3)
        tilt = axis_angle_matrix(rng.normal(size=3), math.radians(attitude_sigma_deg)
                                 * abs(rng.normal()))
        tilt = tilt @ axis_angle_matrix(np.array([1.0, 0.6, 0.3]),
                                        math.radians(attitude_bias_deg))
        prior = PosePrior(CameraPose(gnss, tilt @ pose.enu_from_optical),
                          np.array([2.0, 2.0, 3.0]), attitude_sigma_deg)
        images.append(SyntheticImage(stamps[i], pose, prior, tuple(obs)))
    total = sum(len(im.observations) for im in images)
    return SyntheticSurvey(intr, tuple(images), landmarks, emit.outliers, total)


def fit_similarity(estimated_m: np.ndarray, truth_m: np.ndarray):
    """Best-fit similarity (Umeyama) mapping estimated points (N, 3) onto truth (N, 3):
    a function applying it to (M, 3) points, and its rotation (3, 3)."""
    a, b = np.asarray(estimated_m), np.asarray(truth_m)
    ma, mb = a.mean(0), b.mean(0)
    cov = (b - mb).T @ (a - ma) / len(a)
    u, d, vt = np.linalg.svd(cov)
    s = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s[2, 2] = -1
    rot = u @ s @ vt
    scale = np.trace(np.diag(d) @ s) / ((a - ma) ** 2).sum() * len(a)
    return (lambda p: (scale * (rot @ (np.asarray(p) - ma).T)).T + mb), rot


def similarity_errors(estimated_m: np.ndarray, truth_m: np.ndarray,
                      est_rot: list[np.ndarray], true_rot: list[np.ndarray]
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis position RMSE (3,) after a best-fit similarity (Umeyama) and rotation errors (N,)
    in degrees after its rotation."""
    apply, rot = fit_similarity(estimated_m, truth_m)
    rmse = np.sqrt(((apply(estimated_m) - np.asarray(truth_m)) ** 2).mean(0))
    rot_err = []
    for re, rt in zip(est_rot, true_rot):
        c = (np.trace((rot @ re).T @ rt) - 1) / 2
        rot_err.append(math.degrees(math.acos(min(1.0, max(-1.0, c)))))
    return rmse, np.array(rot_err)


def sim_survey_ties(survey, *, new_points_per_image: int = 60, detect_probability: float = 0.6,
                    pixel_sigma_px: float = 0.5, outlier_fraction: float = 0.1,
                    seed: int = 0) -> SyntheticSurvey:
    """Tie points on the simulator's survey (pv_thermal_matcher.sim.survey.Survey): its true
    poses, its GNSS/attitude priors (offset, wander, noise, attitude bias) and its 3D scene.

    Every image adds ``new_points_per_image`` scene points (ray cast at random pixels); every
    image observes the points within its view that no other surface hides (sim truth), each
    with ``detect_probability``. No image is rendered.
    """
    rng = np.random.default_rng(seed)
    intr = survey.intrinsics
    truth = survey.truth
    stamps = [int(s) for s in survey.stamps_ns]
    cell = 10.0  # m, spatial hash of the points for the per-image visibility query
    buckets: dict[tuple[int, int], list[int]] = {}
    points: list[np.ndarray] = []
    kinds: list[int] = []
    emit = _TrackEmitter(rng, pixel_sigma_px, outlier_fraction)
    images = []
    reach = 0.75 * max(intr.width_px, intr.height_px) / intr.fx_px  # ground radius / height
    for i, stamp in enumerate(stamps):
        pose = survey.true_poses[i]
        uv_new = rng.uniform([0.0, 0.0], [intr.width_px - 1.0, intr.height_px - 1.0],
                             (new_points_per_image, 2))
        hit = truth.raycast(stamp, uv_new)
        sid = truth.surface_id(stamp, uv_new)
        for p, k in zip(hit, sid):
            if not np.all(np.isfinite(p)):
                continue
            buckets.setdefault((int(p[0] // cell), int(p[1] // cell)), []).append(len(points))
            points.append(p)
            kinds.append(0 if k == 0 else 1 + len(points) % 2)  # panels: line endpoints
        radius = reach * (pose.position_enu_m[2] - survey.mean_ground_height_m) + cell
        cx, cy = int(pose.position_enu_m[0] // cell), int(pose.position_enu_m[1] // cell)
        r = int(radius // cell) + 1
        cand = [j for dx in range(-r, r + 1) for dy in range(-r, r + 1)
                for j in buckets.get((cx + dx, cy + dy), ())]
        cand_a = np.array(cand, dtype=np.int64)
        pts = np.array([points[j] for j in cand]).reshape(-1, 3)
        vis = truth.visible(stamp, pts) & (rng.random(len(cand)) < detect_probability)
        ids = cand_a[vis]
        uv, _ = pose.project(pts[vis], intr)
        obs = emit.observe(stamp, ids, uv, np.array([kinds[j] for j in ids], dtype=np.int64))
        images.append(SyntheticImage(stamp, pose, survey.prior(i), tuple(obs)))
    total = sum(len(im.observations) for im in images)
    return SyntheticSurvey(intr, tuple(images), np.array(points), emit.outliers, total)
