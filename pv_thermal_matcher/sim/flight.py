"""Serpentine survey flight plan and the true, continuous camera trajectory.

The drone flies ``strips`` parallel strips at ``altitude_m`` above the ground (ENU up = 0), taking
an image every ``capture_interval_s``; the spacing along a strip and between strips follows from
the footprint at that altitude and the front/side overlap (the image's up direction points along
the heading, so the image height is along track). Each strip flies the opposite heading of the
previous one (the paper's 180 deg rotation between strips); between strips the drone turns on a
half circle and takes ``turn_images`` images on it with changing yaw (the paper's strip-end
images).

The true trajectory is continuous in time and in velocity: positions and yaw follow a cubic
Hermite curve through the capture knots (Catmull-Rom tangents, so a strip's evenly spaced knots
stay a straight line flown at constant speed and a turn is a smooth curve: a path kinked at each
knot, as linear interpolation made it, put the GNSS fixes either side of a turn image on chords
that cut its corner, and their interpolation 0.3 m off the image's true position, which no
drone flies), plus smooth Gauss-Markov wander (path, altitude) and gimbal jitter (roll, pitch,
yaw). :meth:`Trajectory.poses_at` evaluates it at any stamp, so image poses and the sensor streams
(on their own clocks) come from the same motion.

Public API: :class:`FlightConfig`, :class:`FlightPlan` (``plan_flight(config, intrinsics, seed)``),
:class:`Trajectory`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..core.config import check_range
from ..core.geometry import CameraIntrinsics, CameraPose, enu_from_optical_dji

#: Default start of the survey: 2026-06-15 03:00:00 UTC (11:00 local in Guangzhou), integer ns.
DEFAULT_START_NS = 1_781_492_400_000_000_000


@dataclass(frozen=True)
class FlightConfig:
    """A serpentine survey flight."""

    strips: int = 4
    images_per_strip: int = 12  # straight-flight images per strip (turn images come on top)
    altitude_m: float = 40.0  # above ground; H20T: ~3.6 cm GSD at 40 m
    front_overlap: float = 0.8
    side_overlap: float = 0.7
    heading_deg: float = 0.0  # first strip's heading, clockwise from north (0: across E-W rows)
    capture_interval_s: float = 1.0  # speed = along-track spacing / interval
    turn_images: int = 2  # images on each strip-end turn
    centre_en_m: tuple[float, float] = (0.0, 0.0)
    start_ns: int = DEFAULT_START_NS
    stamp_jitter_s: float = 0.008  # trigger jitter (one sigma)
    path_wander_m: float = 0.4  # horizontal deviation from the plan (one sigma), tau below
    path_wander_tau_s: float = 6.0
    altitude_wander_m: float = 0.25
    gimbal_jitter_deg: float = 0.4  # roll/pitch (one sigma) around nadir
    yaw_jitter_deg: float = 0.8
    jitter_tau_s: float = 1.5

    def __post_init__(self) -> None:
        for name, low, high in (
                ('strips', 1, 10000), ('images_per_strip', 1, 100000),
                ('altitude_m', 5.0, 1000.0), ('front_overlap', 0.0, 0.95),
                ('side_overlap', 0.0, 0.95), ('heading_deg', -360.0, 360.0),
                ('capture_interval_s', 0.05, 60.0), ('turn_images', 0, 20), ('start_ns', 0, None),
                ('stamp_jitter_s', 0.0, 0.1), ('path_wander_m', 0.0, 20.0),
                ('altitude_wander_m', 0.0, 20.0), ('gimbal_jitter_deg', 0.0, 20.0),
                ('yaw_jitter_deg', 0.0, 20.0), ('path_wander_tau_s', 0.1, 1e4),
                ('jitter_tau_s', 0.05, 1e4)):
            check_range(self, name, low, high)

    @property
    def n_images(self) -> int:
        return self.strips * self.images_per_strip + (self.strips - 1) * self.turn_images


def gauss_markov(rng: np.random.Generator, n: int, dt_s: float, tau_s: float,
                 sigma: float) -> np.ndarray:
    """Stationary first-order Gauss-Markov sequence (n,) with std ``sigma`` (a slowly wandering
    bias: x[i] = phi x[i-1] + w[i], phi = exp(-dt / tau)); vectorised in blocks."""
    phi = math.exp(-dt_s / tau_s)
    w = rng.normal(0.0, sigma * math.sqrt(1.0 - phi * phi), n)
    w[0] = rng.normal(0.0, sigma)
    out = np.empty(n)
    block = 256  # x[i0 + j] = phi^(j+1) x[i0 - 1] + sum_k phi^(j-k) w[i0 + k]
    powers = phi ** np.arange(block)
    lower = np.tril(phi ** np.maximum(np.arange(block)[:, None] - np.arange(block)[None, :], 0))
    prev = 0.0
    for i0 in range(0, n, block):
        m = min(block, n - i0)
        seg = lower[:m, :m] @ w[i0:i0 + m] + prev * phi * powers[:m]
        out[i0:i0 + m] = seg
        prev = seg[-1]
    return out


def hermite(s: np.ndarray, knot_s: np.ndarray, values: np.ndarray) -> np.ndarray:
    """The C1 cubic Hermite curve through ``values`` (K,) or (K, D) at increasing ``knot_s``
    (K,), evaluated at ``s`` (N,): (N,) or (N, D). Tangents are the central differences of the
    neighbouring knots (Catmull-Rom, one-sided at the ends), so evenly spaced collinear knots
    give linear motion; outside the knots it holds the end values, like :func:`numpy.interp`."""
    s = np.clip(np.asarray(s, dtype=np.float64), knot_s[0], knot_s[-1])
    v = np.asarray(values, dtype=np.float64)
    col = v.reshape(len(knot_s), -1)
    ks = knot_s[:, None]
    slope = np.empty_like(col)
    slope[[0, -1]] = (col[[1, -1]] - col[[0, -2]]) / (ks[[1, -1]] - ks[[0, -2]])
    slope[1:-1] = (col[2:] - col[:-2]) / (ks[2:] - ks[:-2])
    j = np.clip(np.searchsorted(knot_s, s, side='right') - 1, 0, len(knot_s) - 2)
    h = (knot_s[j + 1] - knot_s[j])[:, None]
    t = (s - knot_s[j])[:, None] / h
    t2, t3 = t * t, t * t * t
    out = ((2 * t3 - 3 * t2 + 1) * col[j] + (t3 - 2 * t2 + t) * h * slope[j]
           + (-2 * t3 + 3 * t2) * col[j + 1] + (t3 - t2) * h * slope[j + 1])
    return out.reshape(len(s), *v.shape[1:])


def smooth_noise(rng: np.random.Generator, n: int, dt_s: float, tau_s: float,
                 sigma: float) -> np.ndarray:
    """Smooth zero-mean noise (n,) with std ``sigma`` and correlation time ~``tau_s``: white noise
    through a Gaussian kernel. Unlike a first-order Gauss-Markov path it has no jerky
    sample-to-sample steps, as a flying drone or a stabilised gimbal has none."""
    width = max(tau_s / dt_s / 2.0, 0.5)
    half = int(math.ceil(3 * width))
    kernel = np.exp(-0.5 * (np.arange(-half, half + 1) / width) ** 2)
    kernel /= math.sqrt(float(np.sum(kernel ** 2)))  # unit variance out of unit variance in
    white = rng.standard_normal(n + 2 * half)
    return sigma * np.convolve(white, kernel, mode='valid')[:n]


class Trajectory:
    """Continuous true camera motion: knots at the capture times plus smooth wander/jitter."""

    _GRID_DT_S = 0.05  # perturbation grid (20 Hz); perturbations are linear between samples

    def __init__(self, knot_ns: np.ndarray, knot_en_m: np.ndarray, knot_up_m: np.ndarray,
                 knot_yaw_deg: np.ndarray, config: FlightConfig, rng: np.random.Generator) -> None:
        self.knot_s = (knot_ns - knot_ns[0]) * 1e-9
        self.t0_ns = int(knot_ns[0])
        self.knot_en_m = knot_en_m
        self.knot_up_m = knot_up_m
        self.knot_yaw_deg = np.unwrap(np.radians(knot_yaw_deg))  # radians, unwrapped
        # east, north, up and yaw through one curve: each stamp's segment and weights found once
        self._knot_path = np.column_stack([knot_en_m, knot_up_m, self.knot_yaw_deg])
        span = self.knot_s[-1] + 20.0  # sensor streams run a little beyond the images
        n = int(span / self._GRID_DT_S) + 3
        self.grid_s = np.arange(n) * self._GRID_DT_S - 10.0
        dt, c = self._GRID_DT_S, config
        self.wander = np.stack([smooth_noise(rng, n, dt, c.path_wander_tau_s, c.path_wander_m),
                                smooth_noise(rng, n, dt, c.path_wander_tau_s, c.path_wander_m),
                                smooth_noise(rng, n, dt, c.path_wander_tau_s,
                                             c.altitude_wander_m)], axis=1)
        self.jitter_deg = np.stack([
            smooth_noise(rng, n, dt, c.jitter_tau_s, c.gimbal_jitter_deg),
            smooth_noise(rng, n, dt, c.jitter_tau_s, c.gimbal_jitter_deg),
            smooth_noise(rng, n, dt, c.jitter_tau_s, c.yaw_jitter_deg)], axis=1)

    def _interp(self, s: np.ndarray, values: np.ndarray) -> np.ndarray:
        return np.stack([np.interp(s, self.grid_s, values[:, k]) for k in range(values.shape[1])],
                        axis=1)

    def poses_at(self, stamps_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True positions (N, 3) ENU m and enu_from_optical (N, 3, 3) at integer-ns stamps."""
        s = (np.asarray(stamps_ns, dtype=np.int64).reshape(-1) - self.t0_ns) * 1e-9
        path = hermite(s, self.knot_s, self._knot_path)
        pos = path[:, :3] + self._interp(s, self.wander)
        yaw = np.degrees(path[:, 3])
        jit = self._interp(s, self.jitter_deg)
        rot = np.stack([enu_from_optical_dji(r, -90.0 + p, y + dy)
                        for r, p, y, dy in zip(jit[:, 0], jit[:, 1], yaw, jit[:, 2], strict=True)])
        return pos, rot

    def pose_at(self, stamp_ns: int) -> CameraPose:
        pos, rot = self.poses_at(np.array([stamp_ns]))
        return CameraPose(pos[0], rot[0])


@dataclass(frozen=True)
class FlightPlan:
    """Image stamps (N,) int64 ns, their strip index (N,) (-1 on turns), nominal yaw (N,) deg,
    the true trajectory, and the planned spacings."""

    stamps_ns: np.ndarray
    strip: np.ndarray
    nominal_yaw_deg: np.ndarray
    trajectory: Trajectory
    along_spacing_m: float
    strip_spacing_m: float
    speed_m_s: float

    @property
    def is_turn(self) -> np.ndarray:
        return self.strip < 0

    def true_poses(self) -> list[CameraPose]:
        pos, rot = self.trajectory.poses_at(self.stamps_ns)
        return [CameraPose(p, r) for p, r in zip(pos, rot, strict=True)]

    def coverage_en_m(self, intrinsics: CameraIntrinsics, altitude_m: float,
                      margin_m: float = 20.0) -> tuple[float, float, float, float]:
        """(east_min, north_min, east_max, north_max) the images can see, plus a margin."""
        en = self.trajectory.knot_en_m
        half = 0.5 * math.hypot(intrinsics.width_px / intrinsics.fx_px,
                                intrinsics.height_px / intrinsics.fy_px) * altitude_m
        lo = en.min(axis=0) - half - margin_m
        hi = en.max(axis=0) + half + margin_m
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def plan_flight(config: FlightConfig, intrinsics: CameraIntrinsics, seed: int) -> FlightPlan:
    """The serpentine plan and its true trajectory (seeded)."""
    rng = np.random.default_rng([seed, 3])
    along_fp = config.altitude_m * intrinsics.height_px / intrinsics.fy_px
    across_fp = config.altitude_m * intrinsics.width_px / intrinsics.fx_px
    spacing = (1.0 - config.front_overlap) * along_fp
    strip_spacing = (1.0 - config.side_overlap) * across_fp
    h = math.radians(config.heading_deg)
    fwd = np.array([math.sin(h), math.cos(h)])
    right = np.array([fwd[1], -fwd[0]])
    centre = np.asarray(config.centre_en_m, dtype=np.float64)
    m = config.images_per_strip
    en, yaw, strip = [], [], []
    for k in range(config.strips):
        sign = 1.0 if k % 2 == 0 else -1.0
        cross = (k - (config.strips - 1) / 2.0) * strip_spacing
        for i in range(m):
            along = sign * (i - (m - 1) / 2.0) * spacing
            en.append(centre + along * fwd + cross * right)
            yaw.append(config.heading_deg + (0.0 if sign > 0 else 180.0))
            strip.append(k)
        if k < config.strips - 1 and config.turn_images:
            # half circle from this strip's end to the next strip's start, one spacing beyond
            end = en[-1] + sign * spacing * fwd
            mid = end + right * strip_spacing / 2.0
            for j in range(1, config.turn_images + 1):
                theta = math.pi * j / (config.turn_images + 1)
                # start at angle pi (the current strip), sweep towards the next strip
                p = mid + (strip_spacing / 2.0) * (-math.cos(theta) * right
                                                   + math.sin(theta) * sign * fwd)
                en.append(p)
                # turning right (towards +right) increases yaw when flying +fwd
                yaw.append(yaw[-1] + sign * 180.0 / (config.turn_images + 1))
                strip.append(-1)
    n = len(en)
    interval_ns = config.capture_interval_s * 1e9
    jitter = rng.normal(0.0, config.stamp_jitter_s * 1e9, n)
    stamps = config.start_ns + np.round(np.arange(n) * interval_ns + jitter).astype(np.int64)
    stamps = np.maximum.accumulate(stamps)
    en_arr = np.array(en)
    # lead-in and lead-out knots: the drone is already at speed at the first image and still at
    # speed after the last (no kink in the path there)
    first_dir = fwd
    last_dir = fwd if (config.strips - 1) % 2 == 0 else -fwd
    knot_ns = np.concatenate([[stamps[0] - int(interval_ns)], stamps,
                              [stamps[-1] + int(interval_ns)]])
    knot_en = np.vstack([en_arr[0] - spacing * first_dir, en_arr, en_arr[-1] + spacing * last_dir])
    knot_yaw = np.concatenate([[yaw[0]], yaw, [yaw[-1]]])
    up = np.full(n + 2, config.altitude_m)
    traj = Trajectory(knot_ns, knot_en, up, knot_yaw, config, rng)
    return FlightPlan(stamps, np.array(strip), np.array(yaw) % 360.0, traj, spacing, strip_spacing,
                      spacing / config.capture_interval_s)
