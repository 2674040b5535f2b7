"""Simulated GNSS and attitude streams, each on its own clock, and the priors they give.

* GNSS (NavSatFix) at ``gnss_rate_hz`` with a random phase: true position + a common offset of
  metres (constant over the survey) + a slowly wandering Gauss-Markov bias (decimetres, minutes) +
  white noise. After removing the common offset, the error is ~0.3 m horizontally: smaller than a
  module, which is what makes a position gate work against whole-module false matches. The reported
  covariance (ENU, m^2, REP-145) is the model's total variance.
* Attitude (QuaternionStamped, enu_from_optical) at ``attitude_rate_hz``: true rotation perturbed
  by a slow bias plus white noise (roll/pitch/yaw about ENU axes, degrees).

:func:`prior_at` turns the streams into the :class:`~pv_thermal_matcher.core.types.PosePrior` of an
image: positions interpolated linearly between the two fixes around the stamp, rotations slerped
between the two attitude samples around it.

Public API: :class:`SensorConfig`, :class:`SensorStreams` (``simulate_sensors(...)``),
:func:`prior_at`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..core.config import check_range
from ..core.errors import ConfigError, InputError
from ..core.geometry import (
    CameraPose,
    EnuFrame,
    axis_angle_matrix,
    matrix_from_quaternion_xyzw,
    quaternion_xyzw_from_matrix,
)
from ..core.types import Attitude, GnssFix, PosePrior
from .flight import Trajectory, gauss_markov


@dataclass(frozen=True)
class SensorConfig:
    """Error model of the navigation sensors (one-sigma values, ENU / roll-pitch-yaw)."""

    gnss_rate_hz: float = 5.0
    gnss_offset_sigma_m: tuple[float, float, float] = (1.5, 1.5, 3.0)  # common offset
    gnss_wander_sigma_m: tuple[float, float, float] = (0.25, 0.25, 0.45)  # slow bias
    gnss_wander_tau_s: float = 180.0
    gnss_noise_sigma_m: tuple[float, float, float] = (0.08, 0.08, 0.15)  # white
    attitude_rate_hz: float = 20.0
    attitude_bias_sigma_deg: tuple[float, float, float] = (0.3, 0.3, 0.8)
    attitude_bias_tau_s: float = 120.0
    attitude_noise_sigma_deg: float = 0.3
    clock_jitter_s: float = 0.002  # stamp jitter of each stream around its nominal rate

    def __post_init__(self) -> None:
        for name, low, high in (
                ('gnss_rate_hz', 0.5, 100.0), ('attitude_rate_hz', 1.0, 1000.0),
                ('gnss_wander_tau_s', 1.0, 1e6), ('attitude_bias_tau_s', 1.0, 1e6),
                ('attitude_noise_sigma_deg', 0.0, 20.0), ('clock_jitter_s', 0.0, 0.05)):
            check_range(self, name, low, high)
        for name in ('gnss_offset_sigma_m', 'gnss_wander_sigma_m', 'gnss_noise_sigma_m',
                     'attitude_bias_sigma_deg'):
            value = getattr(self, name)
            if len(value) != 3 or not all(math.isfinite(v) and 0.0 <= v <= 100.0 for v in value):
                msg = f'SensorConfig.{name} must be 3 values in [0, 100], got {value}'
                raise ConfigError(msg)

    @property
    def gnss_sigma_m(self) -> np.ndarray:
        """Total one-sigma error (3,) ENU the receiver reports."""
        return np.sqrt(np.square(self.gnss_offset_sigma_m) + np.square(self.gnss_wander_sigma_m)
                       + np.square(self.gnss_noise_sigma_m))

    @property
    def attitude_sigma_deg(self) -> float:
        return float(math.sqrt(np.mean(np.square(self.attitude_bias_sigma_deg))
                               + self.attitude_noise_sigma_deg ** 2))


@dataclass(frozen=True)
class SensorStreams:
    """The measured streams. ``gnss_enu_m`` (M, 3) are the fixes in the survey's ENU frame,
    ``attitude_rot`` (K, 3, 3) the measured enu_from_optical; stamps are int64 ns."""

    enu: EnuFrame
    gnss_stamps_ns: np.ndarray
    gnss_enu_m: np.ndarray
    gnss_covariance_m2: np.ndarray  # (3, 3) ENU, the same for every fix
    attitude_stamps_ns: np.ndarray
    attitude_rot: np.ndarray
    attitude_sigma_deg: float

    def gnss_fixes(self) -> list[GnssFix]:
        """NavSatFix-like fixes (geodetic, ellipsoidal altitude)."""
        geo = self.enu.geodetic_from_enu(self.gnss_enu_m)
        return [GnssFix(int(s), float(g[0]), float(g[1]), float(g[2]), self.gnss_covariance_m2)
                for s, g in zip(self.gnss_stamps_ns, geo, strict=True)]

    def attitudes(self) -> list[Attitude]:
        return [Attitude(int(s), r) for s, r in zip(self.attitude_stamps_ns, self.attitude_rot,
                                                    strict=True)]


def _stream_stamps(rng: np.random.Generator, t0_ns: int, t1_ns: int, rate_hz: float,
                   jitter_s: float) -> np.ndarray:
    period_ns = 1e9 / rate_hz
    start = t0_ns + rng.uniform(0.0, period_ns)
    n = int((t1_ns - start) / period_ns) + 1
    stamps = start + np.arange(n) * period_ns + rng.normal(0.0, jitter_s * 1e9, n)
    return np.maximum.accumulate(np.round(stamps).astype(np.int64))


def simulate_sensors(trajectory: Trajectory, image_stamps_ns: np.ndarray, enu: EnuFrame,
                     config: SensorConfig, seed: int) -> SensorStreams:
    """GNSS and attitude streams covering the images with 2 s to spare on each side."""
    rng = np.random.default_rng([seed, 5])
    t0 = int(image_stamps_ns[0]) - 2_000_000_000
    t1 = int(image_stamps_ns[-1]) + 2_000_000_000
    g_st = _stream_stamps(rng, t0, t1, config.gnss_rate_hz, config.clock_jitter_s)
    g_true, _ = trajectory.poses_at(g_st)
    dt = 1.0 / config.gnss_rate_hz
    offset = rng.normal(0.0, config.gnss_offset_sigma_m)
    wander = np.stack([gauss_markov(rng, len(g_st), dt, config.gnss_wander_tau_s, s)
                       for s in config.gnss_wander_sigma_m], axis=1)
    noise = rng.normal(0.0, 1.0, (len(g_st), 3)) * np.asarray(config.gnss_noise_sigma_m)
    g_meas = g_true + offset + wander + noise
    cov = np.diag(config.gnss_sigma_m ** 2)

    a_st = _stream_stamps(rng, t0, t1, config.attitude_rate_hz, config.clock_jitter_s)
    _, a_true = trajectory.poses_at(a_st)
    dt = 1.0 / config.attitude_rate_hz
    bias = np.stack([gauss_markov(rng, len(a_st), dt, config.attitude_bias_tau_s, s)
                     for s in config.attitude_bias_sigma_deg], axis=1)
    err = np.radians(bias + rng.normal(0.0, config.attitude_noise_sigma_deg, (len(a_st), 3)))
    a_meas = np.empty_like(a_true)
    for i in range(len(a_st)):
        # roll about ENU east, pitch about north, yaw about up: small errors in the world frame
        angle = float(np.linalg.norm(err[i]))
        r_err = axis_angle_matrix(err[i], angle) if angle > 0 else np.eye(3)
        a_meas[i] = r_err @ a_true[i]
    return SensorStreams(enu, g_st, g_meas, cov, a_st, a_meas, config.attitude_sigma_deg)


def _slerp(r_a: np.ndarray, r_b: np.ndarray, f: float) -> np.ndarray:
    qa, qb = quaternion_xyzw_from_matrix(r_a), quaternion_xyzw_from_matrix(r_b)
    if float(qa @ qb) < 0:
        qb = -qb
    dot = min(1.0, float(qa @ qb))
    theta = math.acos(dot)
    if theta < 1e-9:
        return r_a
    q = (math.sin((1 - f) * theta) * qa + math.sin(f * theta) * qb) / math.sin(theta)
    return matrix_from_quaternion_xyzw(q)


def _bracket(stamps_ns: np.ndarray, stamp_ns: int) -> tuple[int, int, float]:
    if len(stamps_ns) == 0 or stamp_ns < stamps_ns[0] or stamp_ns > stamps_ns[-1]:
        msg = f'stamp {stamp_ns} is outside the sensor stream'
        raise InputError(msg)
    j = int(np.searchsorted(stamps_ns, stamp_ns, side='right'))
    j = min(max(j, 1), len(stamps_ns) - 1)
    span = stamps_ns[j] - stamps_ns[j - 1]
    f = float((stamp_ns - stamps_ns[j - 1]) / span) if span > 0 else 0.0
    return j - 1, j, f


def prior_at(streams: SensorStreams, stamp_ns: int) -> PosePrior:
    """The GNSS/attitude prior of an image: streams interpolated to ``stamp_ns``."""
    i, j, f = _bracket(streams.gnss_stamps_ns, stamp_ns)
    pos = (1 - f) * streams.gnss_enu_m[i] + f * streams.gnss_enu_m[j]
    a, b, g = _bracket(streams.attitude_stamps_ns, stamp_ns)
    rot = _slerp(streams.attitude_rot[a], streams.attitude_rot[b], g)
    return PosePrior(CameraPose(pos, rot), np.sqrt(np.diag(streams.gnss_covariance_m2)),
                     streams.attitude_sigma_deg)
