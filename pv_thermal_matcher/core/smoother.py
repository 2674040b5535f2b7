"""Incremental aerial triangulation with GTSAM: the package's only GTSAM user.

Design (bounded cost per image, accuracy of a batch adjustment at the end):

1. Resection: a new image's tie observations of already triangulated tracks give its pose by PnP
   RANSAC (OpenCV), checked against its GNSS/attitude prior. Robust kernels need a good start;
   the raw prior is metres and degrees off (platform notes).
2. Triangulation of the tracks the image starts or extends (linear, all posed views, cheirality,
   ray angle and reprojection gates).
3. A local window adjustment (Levenberg-Marquardt, Cauchy kernel): the newest images plus the
   older ones sharing the most tracks with them are variables, the tie points of the newest
   images are variables, and every other image observing those tie points enters as a fixed
   camera (``TriangulationFactor``). The window is bounded, so an update costs the same at image
   50 and at image 3000, unlike plain ISAM2 over everything (seconds per update by image 500)
   or a fixed-lag smoother that marginalises landmarks (dense fill-in, 8 GB).
4. The paper's post-adjustment criterion (2.2.3) after every adjustment: observations whose
   residual exceeds 3 x RMSE against the adjusted solution are rejected (iterated, as the RMSE
   shrinks once gross errors are out), counted, and their tie points updated.
5. ``refine()``: a global batch LM over all images from the incremental solution, on the
   tie points (beyond ``refine_max_observations`` the longest tracks until every image has
   its share), then the same rejection and a final solve; every other
   tie point is triangulated again at the adjusted poses and judged by the same criterion.
   ``batch_adjust()`` is batch LM from the priors on the same tie points, the reference.

GNSS errors are correlated in time (metres of offset, a slow wander): consecutive fixes differ by
little more than their white noise, so a window gets robust factors on the differences of its
images' positions (without them a window's scale drifted, 4 m after 100 images). The global
refinement models that error as states instead (``refine_gnss_model`` 'walk', ``_add_gnss_walk``):
a bias per image, a random walk between consecutive ones, white noise on each fix. Attitude
errors are correlated too, so the attitude prior is a weak regulariser (``attitude_sigma_scale``).

GNSS enters as ``GPSFactor`` (translation in the world frame; ``PriorFactorPose3`` would put the
sigma in the body frame) and attitude as ``PoseRotationPrior3D``. Every tie point has a weak
prior so a two-view point can never make the system singular; a singular system that still
happens is isolated to the variable GTSAM names, which is dropped and counted.

Pixels are OpenCV convention; observations with distortion are undistorted once on arrival.
The camera pose is GTSAM's ``Pose3(enu_from_optical, position)``: GTSAM cameras use the same
optical axes (x right, y down, z forward).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import re
import time
from array import array
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import cv2
import gtsam
import numpy as np

from .config import CriteriaConfig, SmootherConfig
from .errors import InputError
from .geometry import CameraIntrinsics, CameraPose, rotation_angle_deg
from .tracks import TrackObservation
from .types import CameraEstimate, Observation, PosePrior, TieKind, TiePoint

X = gtsam.symbol_shorthand.X  # camera pose of image index i
L = gtsam.symbol_shorthand.L  # tie point of track id j
G = gtsam.symbol_shorthand.G  # GNSS bias of image index i (Smoother._add_gnss_walk)
A = gtsam.symbol_shorthand.A  # attitude bias of image index i (Smoother._add_attitude_bias)

_SYMBOL_RE = re.compile(r'Symbol: ([a-zA-Z])(\d+)')
# A window's LM stops at this relative cost decrease (it runs every image; the next windows
# adjust its tie points again); the global refinement has its own (global_relative_error_tol).
_WINDOW_RELATIVE_ERROR_TOL = 1e-4
# Observations per batch of _dlt_batch (its temporaries are ~250 bytes each: the refinement
# triangulates millions at once and must not raise the peak memory).
_DLT_CHUNK_OBSERVATIONS = 1 << 15


def _lm_params(max_iterations: int, relative_error_tol: float) -> gtsam.LevenbergMarquardtParams:
    """When a solve's LM stops."""
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(relative_error_tol)
    params.setAbsoluteErrorTol(1e-6)
    return params


class TrackObservationLike(Protocol):
    """What the smoother needs of a frontend observation (core.frontend.TrackObservation)."""

    track_id: int
    kind: TieKind
    stamp_ns: int
    u_px: float
    v_px: float
    line_angle_rad: float  # a line endpoint's segment direction (NaN: a point, or unknown)


@dataclass
class SmootherUpdate:
    """What one call changed: counts for FrameStats and the ids to publish."""

    aligned: bool = False
    resected: bool = False
    rejected_post_adjustment: int = 0
    dropped_observations: int = 0  # unknown image, duplicate, degenerate tie point
    degenerate: int = 0  # variables isolated after IndeterminantLinearSystem / failed solves
    cameras: tuple[int, ...] = ()  # image stamps whose pose changed
    tracks: tuple[int, ...] = ()  # track ids created or updated
    rejected_by_stamp: dict[int, int] = field(default_factory=dict)
    restarted: bool = False  # refine(): the solution strayed from GNSS; restarted from priors
    tiles: int = 0  # tile solves after a capped global solve (_sweep_tiles)
    time_ms: float = 0.0


@dataclass(frozen=True)
class _Priors:
    """Which prior terms a solve carries beside the GNSS and attitude priors."""

    increments: bool  # GNSS differences of consecutive images (_add_gnss_increments)
    increment_sigma_m: tuple[float, float]  # ... their sigma (m), east/north and up
    increment_max_turn_deg: float  # ... only between images whose attitude priors differ less
    attitude_scale: float  # times each image's attitude prior sigma
    relative_attitude_sigma_deg: float = 0.0  # consecutive images' relative rotation (0: none)
    # GNSS error as states instead of per-image priors and increments (_add_gnss_walk):
    # white sigma east/north and up (m), walk rate east/north and up (m per sqrt(s)); None: off
    walk: tuple[float, float, float, float] | None = None
    # ... and the attitude error as states (_add_attitude_bias, the last refinement): white
    # sigma, bias sigma roll/pitch and yaw (deg), bias correlation time (s); None: the priors
    attitude_bias: tuple[float, float, float, float] | None = None
    # a line endpoint weighed along and across its segment (_PixelNoise); False: alike
    line_directions: bool = False


@dataclass
class LinkCounts:
    """What :meth:`Smoother.link_pair` did with one pair's ties."""

    new: int = 0  # ties that started a track
    extended: int = 0  # ties that extended a track to the other image
    merged: int = 0  # ties that merged two tracks
    same: int = 0  # ties already in one track
    conflicts: int = 0  # ties that contradict the tracks (skipped)
    inconsistent: int = 0  # ties too far from the pair's median 3D difference (skipped)
    raised: int = 0  # ties on a track above the height limit (skipped)
    shift_m: float = 0.0  # the pair's median 3D difference of the two sides (m)
    rejected: bool = False  # too many conflicts, or the median too large: nothing linked


@dataclass
class DetachCounts:
    """What :meth:`Smoother.detach` did."""

    images: int = 0  # images cut loose and moved
    split: int = 0  # tracks split between them and the rest
    dropped: int = 0  # observations left alone on their side of a split (dropped)


class _Camera:
    __slots__ = ('stamp_ns', 'prior', 'intrinsics', 'cal', 'pose', 'aligned', 'tracks',
                 'gnss_bias', 'attitude_bias')

    def __init__(self, stamp_ns: int, prior: PosePrior, intrinsics: CameraIntrinsics,
                 cal: gtsam.Cal3_S2) -> None:
        self.stamp_ns = stamp_ns
        self.prior = prior
        self.intrinsics = intrinsics
        self.cal = cal
        self.pose = _pose3(prior.pose)
        self.aligned = False
        self.tracks = array('q')  # ids of the tracks it observes
        self.gnss_bias: np.ndarray | None = None  # fix minus position (m, ENU), last walk solve
        # the attitude's bias B (enu_from_optical prior = B x the unbiased attitude), last solve
        self.attitude_bias: gtsam.Rot3 | None = None


class _PixelNoise:
    """The robust pixel noise models of one kernel width: isotropic for points (and a line
    endpoint whose direction is unknown), and for a line endpoint the two sigmas along and
    across its segment, in one-degree bins of its direction (shared models, not one per
    observation: millions of them)."""

    def __init__(self, config: SmootherConfig, kernel_k: float) -> None:
        self._kernel = gtsam.noiseModel.mEstimator.Cauchy.Create(kernel_k)
        self._along = config.line_along_sigma_px
        self._across = config.line_across_sigma_px
        self.point = gtsam.noiseModel.Robust.Create(
            self._kernel, gtsam.noiseModel.Isotropic.Sigma(2, config.pixel_sigma_px))
        # weighed alike: the points' model itself, so such a solve is the one before the
        # directions bit for bit (a rotated isotropic model rounds differently)
        self._alike = self._along == self._across == config.pixel_sigma_px
        self._lines: dict[int, gtsam.noiseModel.Robust] = {}

    def of(self, kind: TieKind, angle_rad: float) -> gtsam.noiseModel.Robust:
        if self._alike or kind == TieKind.POINT or not math.isfinite(angle_rad):
            return self.point
        b = int(round(math.degrees(angle_rad))) % 180
        model = self._lines.get(b)
        if model is None:
            c, s = math.cos(math.radians(b)), math.sin(math.radians(b))
            # rows: the error's component along the segment, then across it, over its sigma
            r = np.array([[c / self._along, s / self._along],
                          [-s / self._across, c / self._across]])
            model = self._lines[b] = gtsam.noiseModel.Robust.Create(
                self._kernel, gtsam.noiseModel.Gaussian.SqrtInformation(r))
        return model


def _line_angle(angle_rad: float) -> float:
    """A stored segment direction as exported: modulo pi in [0, pi); the one NaN for none (a
    point costs no float object in the millions of observations of an export)."""
    if not math.isfinite(angle_rad):
        return math.nan
    folded = angle_rad % math.pi
    return 0.0 if folded >= math.pi else folded  # -1e-17 % pi rounds to pi


class _Track:
    """One tie track, its observations in compact arrays (not a Python object per
    observation: at the paper's 3767 images that is millions of them)."""

    __slots__ = ('kind', 'cams', 'uv', 'raw', 'angles', 'active', 'point')

    def __init__(self, kind: TieKind) -> None:
        self.kind = kind
        self.cams = array('i')  # camera indices
        self.uv = array('d')  # undistorted pixels u0, v0, u1, v1, ... (adjustment)
        self.raw: array | None = None  # pixels as observed (export); None: the same as uv
        self.angles = array('f')  # a line endpoint's segment direction per observation (rad)
        self.active = bytearray()  # 1: in use, 0: rejected
        self.point: np.ndarray | None = None

    def add(self, ci: int, uv: tuple[float, float], raw: tuple[float, float],
            angle_rad: float = math.nan) -> None:
        if self.raw is None and raw != uv:
            self.raw = array('d', self.uv)
        self.cams.append(ci)
        self.uv.extend(uv)
        if self.raw is not None:
            self.raw.extend(raw)
        self.angles.append(angle_rad)
        self.active.append(1)

    def uv_at(self, k: int) -> tuple[float, float]:
        return self.uv[2 * k], self.uv[2 * k + 1]

    def raw_at(self, k: int) -> tuple[float, float]:
        px = self.uv if self.raw is None else self.raw
        return px[2 * k], px[2 * k + 1]

    def activate_all(self) -> None:
        self.active = bytearray(b'\x01') * len(self.cams)

    def subset(self, ks: list[int]) -> _Track:
        """A new track (no point) with these observations, their active flags kept."""
        out = _Track(self.kind)
        for k in ks:
            out.add(self.cams[k], self.uv_at(k), self.raw_at(k), self.angles[k])
        out.active = bytearray(self.active[k] for k in ks)
        return out

    def active_cams(self) -> list[int]:
        return [c for c, a in zip(self.cams, self.active) if a]


def _conflict_free_groups(cams: Sequence[int], cut: Mapping[int, set[int]]
                          ) -> list[list[int]]:
    """A track's observations (indices into ``cams``, its camera per observation, cameras
    in arrival order) in groups without a ``cut`` pair of cameras inside. The observations in
    a cut pair are grouped first: the first group is all of them less, one by one, the one
    with the most cut partners left in it; the removed ones are grouped the same way. Every
    other observation then joins the group of the nearest camera in arrival order (its own
    pass over the ground: an image of strip 1 beside a stretch tied a row off to strip 0
    stays with its strip)."""
    involved = [k for k in range(len(cams))
                if cams[k] in cut and cut[cams[k]].intersection(cams)]
    groups: list[list[int]] = []
    rest = involved
    while rest:
        group, rest = rest, []
        while True:
            conflicts = [sum(cams[j] in cut.get(cams[k], ()) for j in group) for k in group]
            worst = max(range(len(group)), key=conflicts.__getitem__)
            if not conflicts[worst]:
                break
            rest.append(group.pop(worst))
        groups.append(group)
        rest.sort()
    if not groups:
        return [list(range(len(cams)))]
    home = {k: g for g, group in enumerate(groups) for k in group}
    for k in range(len(cams)):
        if k not in home:
            nearest = min(home, key=lambda j: abs(cams[j] - cams[k]))
            groups[home[nearest]].append(k)
    return [sorted(group) for group in groups]


def _pose3(pose: CameraPose) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3(pose.enu_from_optical), pose.position_enu_m)


def _camera_pose(pose: gtsam.Pose3) -> CameraPose:
    return CameraPose(pose.translation(), pose.rotation().matrix())


def _project(rotations: np.ndarray, centres: np.ndarray, cal: np.ndarray,
             points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) and depths (N,) of points (N, 3) in cameras (N, 3, 3), (N, 3); cal (N, 4)
    holds fx, fy, cx, cy."""
    x_cam = np.einsum('nji,nj->ni', rotations, points - centres)
    depth = x_cam[:, 2]
    with np.errstate(divide='ignore', invalid='ignore'):
        u = cal[:, 0] * x_cam[:, 0] / depth + cal[:, 2]
        v = cal[:, 1] * x_cam[:, 1] / depth + cal[:, 3]
    return np.stack([u, v], axis=1), depth


def _chain(ci: int, previous: int | None, step: Callable[[int, int], None],
           anchor: Callable[[int, int], bool],
           first: Callable[[int], None] | None = None) -> None:
    """Link free image ci into a chain of bias states (previous: the free image before it):
    a step from ci - 1 when it is free; else an anchor at a fixed neighbour ci - 1, or a step
    across the unaligned images from the previous free one, or ``first`` for the very first;
    and an anchor at a fixed ci + 1."""
    if previous == ci - 1:
        step(ci - 1, ci)
    elif not anchor(ci, ci - 1):
        if previous is not None:
            step(previous, ci)  # across unaligned images
        elif first is not None:
            first(ci)
    anchor(ci, ci + 1)


def _closest_on_ray(origin: np.ndarray, direction: np.ndarray, point: np.ndarray) -> np.ndarray:
    """The point of the ray (unit ``direction``) nearest to ``point``."""
    return origin + direction * float((point - origin) @ direction)


def release_freed_memory() -> bool:
    """Hand the heap that a large adjustment freed back to the OS (glibc ``malloc_trim``).

    The global LM allocates its linear systems by the GB and frees them on return, but glibc
    keeps freed heap mapped, so everything allocated afterwards (exports, messages) stacks on
    top of the refinement's peak. Returns False where there is no glibc (nothing to do)."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library('c') or 'libc.so.6')
        return bool(libc.malloc_trim(0))
    except (OSError, AttributeError):
        return False


def post_adjustment_inliers(residuals_px: np.ndarray, *, factor: float, min_px: float,
                            max_rounds: int) -> np.ndarray:
    """The paper's 2.2.3 criterion: boolean mask (N,) of residual norms (N,) in pixels that stay.

    Residuals above ``factor`` x RMSE are rejected; the RMSE is recomputed over the remaining ones
    until nothing more goes (a gross error inflates the first RMSE). Residuals below ``min_px``
    always stay: they are pixel noise, whatever the RMSE.
    """
    keep = np.isfinite(residuals_px)
    for _ in range(max_rounds):
        if not keep.any():
            break
        rmse = math.sqrt(float(np.mean(residuals_px[keep] ** 2)))
        new = keep & ((residuals_px <= factor * rmse) | (residuals_px <= min_px))
        if new.sum() == keep.sum():
            break
        keep = new
    return keep


class Smoother:
    """Incremental aerial triangulation of images with GNSS/attitude priors and tie tracks."""

    def __init__(self, config: SmootherConfig = SmootherConfig(), *,
                 post_adjustment_rmse_factor: float =
                 CriteriaConfig().post_adjustment_rmse_factor) -> None:
        self.config = config
        self.rmse_factor = post_adjustment_rmse_factor
        self._cams: list[_Camera] = []
        self._index: dict[int, int] = {}
        self._tracks: dict[int, _Track] = {}
        self._cals: dict[CameraIntrinsics, gtsam.Cal3_S2] = {}
        # Per kernel width (the normal one, and a wide one for a graduated start when an image
        # has only its prior): the points' noise, and a line endpoint's per direction bin.
        # Indexed by whether the solve weighs a line endpoint by its direction.
        alike = dataclasses.replace(config, line_along_sigma_px=config.pixel_sigma_px,
                                    line_across_sigma_px=config.pixel_sigma_px)
        self._pixel_noise = (_PixelNoise(alike, config.cauchy_k_sigma),
                             _PixelNoise(config, config.cauchy_k_sigma))
        self._pixel_noise_wide = (_PixelNoise(alike, config.cauchy_k_sigma * 10.0),
                                  _PixelNoise(config, config.cauchy_k_sigma * 10.0))
        self._landmark_noise = gtsam.noiseModel.Isotropic.Sigma(3, config.landmark_prior_sigma_m)
        # link_pair: per camera, pixel -> track (built on demand); merged track -> survivor
        self._pixel_index: dict[int, dict[tuple[int, int], int]] = {}
        self._merged_into: dict[int, int] = {}
        self._next_track: int | None = None

    # ------------------------------------------------------------------------------------------
    # Queries

    @property
    def image_count(self) -> int:
        return len(self._cams)

    @property
    def track_count(self) -> int:
        return len(self._tracks)

    def camera_estimates(self, stamps_ns: Iterable[int] | None = None
                         ) -> tuple[CameraEstimate, ...]:
        """Current pose of the given images (all when None), in arrival order."""
        idx = range(len(self._cams)) if stamps_ns is None else \
            sorted(self._index[s] for s in stamps_ns if s in self._index)
        return tuple(CameraEstimate(self._cams[i].stamp_ns, _camera_pose(self._cams[i].pose),
                                    self._cams[i].aligned) for i in idx)

    def tie_points(self, track_ids: Iterable[int] | None = None, *,
                   active_only: bool = True) -> tuple[TiePoint, ...]:
        """Tracks with their active observations (raw pixels) and adjusted positions."""
        ids = self._tracks.keys() if track_ids is None else track_ids
        tracks = [(tid, self._tracks[tid]) for tid in ids if tid in self._tracks]
        pairs = [(tid, k) for tid, t in tracks if t.point is not None
                 for k, a in enumerate(t.active) if a]
        sq = self._residual_norms(pairs) ** 2
        sums: dict[int, list[float]] = {}
        for (tid, _), r2 in zip(pairs, sq):
            acc = sums.setdefault(tid, [0.0, 0.0])
            acc[0] += r2
            acc[1] += 1.0
        out = []
        for tid, t in tracks:
            keep = [k for k, a in enumerate(t.active) if a or not active_only]
            if not keep:
                continue
            obs = tuple(Observation(self._cams[t.cams[k]].stamp_ns, *t.raw_at(k),
                                    _line_angle(t.angles[k])) for k in keep)
            acc = sums.get(tid)
            rms = math.sqrt(acc[0] / acc[1]) if acc else float('nan')
            out.append(TiePoint(tid, t.kind, obs, None if t.point is None else t.point.copy(),
                                rms))
        return tuple(out)

    def observation_counts(self) -> tuple[int, int]:
        """(all observations received, observations in use: active, on a triangulated point)."""
        total = used = 0
        for t in self._tracks.values():
            total += len(t.cams)
            if t.point is not None:
                used += sum(t.active)
        return total, used

    def ground_height_m(self, recent_images: int = 5, *, prior_frame: bool = False,
                        percentile: float = 50.0) -> float | None:
        """Height (ENU up, m) of the tie points seen by the newest images at ``percentile``
        (the median by default; None before any).

        ``prior_frame``: the height in the GNSS/attitude priors' datum instead of the
        solution's: each image's prior altitude minus its adjusted height above the tie point.
        A frontend that predicts from the priors needs the ground where the priors put it; the
        incremental solution's datum can drift from the priors' along a long strip.
        """
        heights = []
        for c in self._cams[-recent_images:]:
            shift = 0.0
            if prior_frame:
                shift = float(c.prior.pose.position_enu_m[2] - c.pose.translation()[2])
            heights.extend(self._tracks[tid].point[2] + shift for tid in c.tracks
                           if self._tracks[tid].point is not None)
        return float(np.percentile(heights, percentile)) if heights else None

    # ------------------------------------------------------------------------------------------
    # Incremental update

    def add_image(self, stamp_ns: int, prior: PosePrior, intrinsics: CameraIntrinsics,
                  observations: Iterable[TrackObservationLike]) -> SmootherUpdate:
        """Insert one image with its prior and the observations the frontend produced for it.

        Observations may belong to earlier images (a new track's first observation in a
        neighbour). Raises InputError for a repeated stamp; everything else degenerate is
        dropped and counted in the returned update.
        """
        t0 = time.perf_counter()
        if stamp_ns in self._index:
            msg = f'image stamp {stamp_ns} was already added to the smoother'
            raise InputError(msg)
        up = SmootherUpdate()
        cal = self._cals.get(intrinsics)
        if cal is None:
            cal = gtsam.Cal3_S2(intrinsics.fx_px, intrinsics.fy_px, 0.0, intrinsics.cx_px,
                                intrinsics.cy_px)
            self._cals[intrinsics] = cal
        new = len(self._cams)
        self._cams.append(_Camera(stamp_ns, prior, intrinsics, cal))
        self._index[stamp_ns] = new
        touched = self._attach(observations, up)
        up.resected = self._resect(new)
        created = self._triangulate(touched, up)
        self._window(new, up, wide=not up.resected)
        up.tracks = tuple(sorted(touched | created))
        up.aligned = self._cams[new].aligned
        up.time_ms = (time.perf_counter() - t0) * 1e3
        return up

    def _attach(self, observations: Iterable[TrackObservationLike], up: SmootherUpdate
                ) -> set[int]:
        by_cam: dict[int, list[TrackObservationLike]] = {}
        for ob in observations:
            ci = self._index.get(int(ob.stamp_ns))
            if ci is None or not (math.isfinite(ob.u_px) and math.isfinite(ob.v_px)):
                up.dropped_observations += 1
                continue
            by_cam.setdefault(ci, []).append(ob)
        touched: set[int] = set()
        for ci, obs in by_cam.items():
            cam = self._cams[ci]
            raw = np.array([[o.u_px, o.v_px] for o in obs], dtype=np.float64)
            uv = self._undistorted(ci, raw)
            for o, r, u in zip(obs, raw, uv):
                tid = int(o.track_id)
                t = self._tracks.get(tid)
                if t is None:
                    t = self._tracks[tid] = _Track(TieKind(int(o.kind)))
                if ci in t.cams:
                    up.dropped_observations += 1
                    continue
                t.add(ci, (float(u[0]), float(u[1])), (float(r[0]), float(r[1])),
                      float(getattr(o, 'line_angle_rad', math.nan)))
                cam.tracks.append(tid)
                touched.add(tid)
        return touched

    def _resect(self, ci: int) -> bool:
        """PnP RANSAC of image ci from its triangulated tracks; sets its pose when plausible."""
        cfg, cam = self.config, self._cams[ci]
        pts, uvs = [], []
        for tid in cam.tracks:
            t = self._tracks[tid]
            if t.point is None:
                continue
            k = t.cams.index(ci)
            if t.active[k]:
                pts.append(t.point)
                uvs.append(t.uv_at(k))
        if len(pts) < cfg.min_resection_points:
            return False
        obj = np.array(pts, dtype=np.float64)
        img = np.array(uvs, dtype=np.float64)
        k_mat = cam.intrinsics.matrix
        try:
            ok, rvec, tvec, inliers = cv2.solvePnPRansac(
                obj, img, k_mat, None, iterationsCount=200,
                reprojectionError=cfg.resection_ransac_px, confidence=0.999,
                flags=cv2.SOLVEPNP_SQPNP)
        except cv2.error:
            return False
        if not ok or inliers is None or len(inliers) < cfg.min_resection_points:
            return False
        inl = inliers.reshape(-1)
        rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], k_mat, None, rvec, tvec)
        cam_from_world = cv2.Rodrigues(rvec)[0]
        r = cam_from_world.T
        c = -r @ tvec.reshape(3)
        prior = cam.prior.pose
        if (np.linalg.norm(c - prior.position_enu_m) > cfg.resection_max_offset_m
                or rotation_angle_deg(r, prior.enu_from_optical) > cfg.resection_max_rotation_deg):
            return False
        cam.pose = gtsam.Pose3(gtsam.Rot3(r), c)
        return True

    def _triangulate(self, track_ids: Iterable[int], up: SmootherUpdate) -> set[int]:
        """Linear triangulation of tracks without a point; returns the ids that got one.

        Every track's first try (all its active views) is solved in one batch
        (:meth:`_dlt_batch`: the same midpoint equations and gates as :meth:`_dlt`); a track
        whose worst view fails the gate drops it and is solved again alone."""
        cfg = self.config
        created: set[int] = set()
        todo: list[tuple[int, list[int]]] = []
        for tid in track_ids:
            t = self._tracks[tid]
            if t.point is None:
                ks = [k for k, a in enumerate(t.active) if a]
                if len(ks) >= 2:
                    todo.append((tid, ks))
        for (tid, ks), first in zip(todo, self._dlt_batch(todo)):
            t = self._tracks[tid]
            point, err, worst = first
            while point is not None:
                loose = any(not self._cams[t.cams[k]].aligned for k in ks)
                gate = cfg.bootstrap_triangulation_error_px if loose \
                    else cfg.max_triangulation_error_px
                if err <= gate:
                    t.point = point
                    created.add(tid)
                    break
                if len(ks) <= 2:
                    break
                ks.remove(worst)  # one wrong observation spoils a track: drop the worst
                point, err, worst = self._dlt(t, ks)
        return created

    def _dlt_batch(self, todo: list[tuple[int, list[int]]]
                   ) -> list[tuple[np.ndarray | None, float, int]]:
        """:meth:`_dlt` of many tracks at once, grouped by their number of views (numpy over
        each group rather than Python per track: the incremental pass spent 30 % of its
        smoother time here on the 3758-image survey), in chunks of
        ``_DLT_CHUNK_OBSERVATIONS``."""
        out: list[tuple[np.ndarray | None, float, int]] = [(None, math.inf, -1)] * len(todo)
        if not todo:
            return out
        cam_rows: dict[int, int] = {}
        for tid, ks in todo:
            track_cams = self._tracks[tid].cams
            for k in ks:
                cam_rows.setdefault(track_cams[k], len(cam_rows))
        rot, cen, cal = self._camera_arrays(cam_rows)
        by_size: dict[int, list[int]] = {}
        for i, (_, ks) in enumerate(todo):
            by_size.setdefault(len(ks), []).append(i)
        min_cos = math.cos(math.radians(self.config.min_triangulation_angle_deg))
        chunks = [(n, rows[start:start + max(1, _DLT_CHUNK_OBSERVATIONS // n)])
                  for n, rows in by_size.items()
                  for start in range(0, len(rows), max(1, _DLT_CHUNK_OBSERVATIONS // n))]
        for n, rows in chunks:
            jl: list[int] = []
            ul: list[float] = []
            for i in rows:
                tid, ks = todo[i]
                t = self._tracks[tid]
                cams_t, uv_t = t.cams, t.uv
                jl.extend([cam_rows[cams_t[k]] for k in ks])
                for k in ks:
                    ul.append(uv_t[2 * k])
                    ul.append(uv_t[2 * k + 1])
            j = np.array(jl, dtype=np.int64).reshape(len(rows), n)
            uv = np.array(ul, dtype=np.float64).reshape(len(rows), n, 2)
            c = cal[j]  # (G, n, 4)
            ray = np.stack([(uv[..., 0] - c[..., 2]) / c[..., 0],
                            (uv[..., 1] - c[..., 3]) / c[..., 1], np.ones(uv.shape[:2])], -1)
            d = np.einsum('gnij,gnj->gni', rot[j], ray)
            d /= np.linalg.norm(d, axis=-1, keepdims=True)
            m = np.eye(3) - d[..., :, None] * d[..., None, :]  # (I - d d^T) per ray
            a = m.sum(axis=1)
            b = np.einsum('gnij,gnj->gi', m, cen[j])
            cos_min = np.einsum('gni,gmi->gnm', d, d).min(axis=(1, 2))
            wide = np.minimum(cos_min, 1.0) <= min_cos
            ok = wide & (np.abs(np.linalg.det(a)) > 1e-12)
            if not ok.any():
                continue
            point = np.linalg.solve(a[ok], b[ok][..., None])[..., 0]
            sel = np.flatnonzero(ok)
            jj = j[sel].reshape(-1)
            px, depth = _project(rot[jj], cen[jj], cal[jj], np.repeat(point, n, axis=0))
            res = np.linalg.norm(px - uv[sel].reshape(-1, 2), axis=1)
            res[~(depth > 0)] = np.inf
            res = res.reshape(-1, n)
            finite = np.isfinite(res).all(axis=1)
            worst = np.argmax(res, axis=1)
            for g, r in enumerate(sel):
                if finite[g]:
                    i = rows[r]
                    out[i] = (point[g].copy(), float(res[g, worst[g]]), todo[i][1][worst[g]])
        return out

    def _dlt(self, t: _Track, ks: list[int]) -> tuple[np.ndarray | None, float, int]:
        """Point (3,), max reprojection error (px) and the worst observation index, or None."""
        rows = []
        centres, dirs = [], []
        for k in ks:
            cam = self._cams[t.cams[k]]
            r = cam.pose.rotation().matrix()
            c = cam.pose.translation()
            u, v = t.uv_at(k)
            d = r @ np.array([(u - cam.intrinsics.cx_px) / cam.intrinsics.fx_px,
                              (v - cam.intrinsics.cy_px) / cam.intrinsics.fy_px, 1.0])
            d /= np.linalg.norm(d)
            centres.append(c)
            dirs.append(d)
            # Midpoint-style least squares: (I - d d^T)(X - c) = 0 for every ray.
            rows.append(np.eye(3) - np.outer(d, d))
        a = np.sum(rows, axis=0)
        b = np.sum([m @ c for m, c in zip(rows, centres)], axis=0)
        dirs_a = np.array(dirs)
        cosines = dirs_a @ dirs_a.T
        angle = math.degrees(math.acos(min(1.0, float(cosines.min()))))
        if angle < self.config.min_triangulation_angle_deg:
            return None, math.inf, -1
        try:
            point = np.linalg.solve(a, b)
        except np.linalg.LinAlgError:
            return None, math.inf, -1
        res = self._residuals_at(t, ks, point)
        if not np.all(np.isfinite(res)):
            return None, math.inf, -1
        worst = int(np.argmax(res))
        return point, float(res[worst]), ks[worst]

    def _residuals_at(self, t: _Track, ks: list[int], point: np.ndarray) -> np.ndarray:
        rot, cen, cal = self._camera_arrays(t.cams[k] for k in ks)
        uv, depth = _project(rot, cen, cal, np.repeat(point[None], len(ks), 0))
        res = np.linalg.norm(uv - np.array([t.uv_at(k) for k in ks]), axis=1)
        res[~(depth > 0)] = np.inf
        return res

    def _camera_arrays(self, indices: Iterable[int]
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rotations (N, 3, 3), centres (N, 3) and fx, fy, cx, cy (N, 4) of these images at
        their current poses, for :func:`_project`."""
        cams = [self._cams[int(ci)] for ci in indices]
        rot = np.array([c.pose.rotation().matrix() for c in cams]).reshape(-1, 3, 3)
        cen = np.array([c.pose.translation() for c in cams]).reshape(-1, 3)
        cal = np.array([[c.intrinsics.fx_px, c.intrinsics.fy_px, c.intrinsics.cx_px,
                         c.intrinsics.cy_px] for c in cams]).reshape(-1, 4)
        return rot, cen, cal

    def _residual_norms(self, pairs: list[tuple[int, int]]) -> np.ndarray:
        """Reprojection residual norms (N,) in pixels of (track id, observation index) pairs at
        the current poses and points; inf behind a camera."""
        if not pairs:
            return np.zeros(0)
        cam_idx = np.array([self._tracks[tid].cams[k] for tid, k in pairs])
        used = np.unique(cam_idx)
        lut = np.full(len(self._cams), -1)
        lut[used] = np.arange(len(used))
        rot, cen, cal = self._camera_arrays(used)
        j = lut[cam_idx]
        pts = np.array([self._tracks[tid].point for tid, _ in pairs])
        meas = np.array([self._tracks[tid].uv_at(k) for tid, k in pairs])
        uv, depth = _project(rot[j], cen[j], cal[j], pts)
        res = np.linalg.norm(uv - meas, axis=1)
        res[~(depth > 0)] = np.inf
        return res

    # ------------------------------------------------------------------------------------------
    # Adjustments

    def _window(self, new: int, up: SmootherUpdate, *, wide: bool) -> None:
        """Adjust the newest images with their tie points; every older image observing those
        tie points is a fixed camera, so the window is a conditional estimate given the past
        (no double counting, no free image missing most of its observations).

        The cost is bounded by ``window_max_tie_points``: each free image contributes its
        best-observed tie points up to an equal share (an image needs tens of well-spread tie
        points for its pose, not thousands). The others keep their position until a later
        window or the global refinement adjusts them."""
        cfg = self.config
        n = len(self._cams)
        free = list(range(max(0, n - cfg.window_images), n))
        share = max(1, cfg.window_max_tie_points // len(free))
        chosen: set[int] = set()
        for ci in reversed(free):
            mine = [tid for tid in self._cams[ci].tracks if self._tracks[tid].point is not None]
            if len(mine) > share:
                mine.sort(key=lambda tid: (-sum(self._tracks[tid].active), tid))
                mine = mine[:share]
            chosen.update(mine)
        self._solve(free, sorted(chosen), up, wide=wide,
                    lm=_lm_params(cfg.window_max_iterations, _WINDOW_RELATIVE_ERROR_TOL),
                    resolve=False, priors=_Priors(increments=True, increment_sigma_m=(
                        cfg.gnss_increment_sigma_m, cfg.gnss_increment_sigma_up_m),
                                                  increment_max_turn_deg=180.0,
                                                  attitude_scale=cfg.attitude_sigma_scale,
                                                  line_directions=cfg.line_directions == 'all'))

    # ------------------------------------------------------------------------------------------
    # The guided second pass (core.densify): ties between images already in the block

    def shared_tracks(self, stamp_a: int, stamp_b: int) -> int:
        """How many tracks two images both observe."""
        ca, cb = self._cams[self._index[stamp_a]], self._cams[self._index[stamp_b]]
        return len(set(ca.tracks) & set(cb.tracks))

    def intrinsics(self, stamp_ns: int) -> CameraIntrinsics:
        return self._cams[self._index[stamp_ns]].intrinsics

    def prior(self, stamp_ns: int) -> PosePrior:
        return self._cams[self._index[stamp_ns]].prior

    def points_enu_m(self) -> np.ndarray:
        """Every triangulated tie point (N, 3), ENU m."""
        pts = [t.point for t in self._tracks.values() if t.point is not None]
        return np.array(pts, dtype=np.float64).reshape(-1, 3)

    def line_tie_heights_m(self, stamp_ns: int) -> np.ndarray:
        """Heights (ENU up, m) of an image's triangulated line-endpoint tie points."""
        cam = self._cams[self._index[stamp_ns]]
        return np.array([self._tracks[tid].point[2] for tid in cam.tracks
                         if self._tracks[tid].point is not None
                         and self._tracks[tid].kind != TieKind.POINT], dtype=np.float64)

    def link_pair(self, stamp_a: int, stamp_b: int, uv_a: np.ndarray, uv_b: np.ndarray,
                  kinds: list[TieKind], *, angles_a_rad: np.ndarray | None = None,
                  angles_b_rad: np.ndarray | None = None, conflict_fraction_max: float,
                  pair_shift_max_m: float, tie_deviation_max_m: float,
                  height_max_m: float = math.inf) -> LinkCounts:
        """Join a pair's ties (pixels as observed) to the tracks: a tie whose feature has a
        track in one image extends that track to the other, one whose features have a track in
        each image merges the two (the same ground point reached from two strips), one with
        none starts a track. Merged and new tracks are triangulated again by the next
        :meth:`refine`.

        Checks, against the current solution:

        * a tie that contradicts the tracks (the track already has another pixel in the other
          image, or the two tracks share an image: two different points) is a conflict and
          skipped; a pair with more conflicts than ``conflict_fraction_max`` of its ties is
          not linked at all (``rejected``);
        * each extending or merging tie measures where the block puts the two sides: a
          track's point against the other image's ray through the tie's pixel there (both
          ways for a merge), across the ray, so a track's depth error does not count. The
          pair's median of those 3D differences is the block's local
          error between the two images: above ``pair_shift_max_m`` the pair is not linked
          (aligned on a repetition); a tie farther than ``tie_deviation_max_m`` from the
          median is skipped (``inconsistent``: a feature matched one module off, as on rooftop
          arrays, where the pair's plane is metres off for one of the two surfaces);
        * a tie whose track stands above ``height_max_m`` (ENU up) is skipped (``raised``).
        """
        ca, cb = self._index[stamp_a], self._index[stamp_b]
        counts = LinkCounts()
        rays_a, rays_b = self._rays(ca, uv_a), self._rays(cb, uv_b)
        no_angles = np.full(len(kinds), math.nan)
        ang_a = no_angles if angles_a_rad is None else np.asarray(angles_a_rad, dtype=float)
        ang_b = no_angles if angles_b_rad is None else np.asarray(angles_b_rad, dtype=float)

        def plan(i: int) -> tuple[str, int | None, int | None]:
            ta, tb = self._track_at(ca, uv_a[i]), self._track_at(cb, uv_b[i])
            if ta is not None and tb is not None:
                if ta == tb:
                    return 'same', ta, tb
                shared = set(self._tracks[ta].cams) & set(self._tracks[tb].cams)
                return ('conflict' if shared else 'merge'), ta, tb
            if ta is not None:
                return ('conflict' if cb in self._tracks[ta].cams else 'extend'), ta, None
            if tb is not None:
                return ('conflict' if ca in self._tracks[tb].cams else 'extend'), None, tb
            return 'new', None, None

        n = len(kinds)
        plans = [plan(i) for i in range(n)]
        conflicts = sum(p[0] == 'conflict' for p in plans)
        if conflicts > conflict_fraction_max * n:
            counts.rejected = True
            counts.conflicts = conflicts
            return counts
        diffs = self._differences(rays_a, rays_b, ((i, ta, tb) for i, (what, ta, tb)
                                                   in enumerate(plans)
                                                   if what in ('merge', 'extend')))
        known = np.array(list(diffs.values())).reshape(-1, 3)
        median = np.median(known, axis=0) if len(known) else np.zeros(3)
        if len(known) >= 3 and not float(np.linalg.norm(median)) <= pair_shift_max_m:
            counts.rejected = True
            counts.shift_m = float(np.linalg.norm(median))
            return counts
        counts.shift_m = float(np.linalg.norm(median))
        for i in range(n):
            what, ta, tb = plan(i)  # again: earlier ties of the pair changed the tracks
            d = diffs.get(i)
            if any(t is not None and self._tracks[t].point is not None and
                   self._tracks[t].point[2] > height_max_m for t in (ta, tb)):
                counts.raised += 1
            elif what in ('merge', 'extend') and d is not None and \
                    not float(np.linalg.norm(d - median)) <= tie_deviation_max_m:
                counts.inconsistent += 1
            elif what == 'same':
                counts.same += 1
            elif what == 'conflict':
                counts.conflicts += 1
            elif what == 'merge':
                self._merge_tracks(ta, tb)
                counts.merged += 1
            elif what == 'extend':
                tid, ci, uv, ang = (ta, cb, uv_b[i], ang_b[i]) if ta is not None else \
                    (tb, ca, uv_a[i], ang_a[i])
                self._add_raw(tid, ci, uv, kinds[i], ang)
                counts.extended += 1
            else:
                tid = self._new_track_id()
                self._add_raw(tid, ca, uv_a[i], kinds[i], ang_a[i])
                self._add_raw(tid, cb, uv_b[i], kinds[i], ang_b[i])
                counts.new += 1
        return counts

    def pair_difference_m(self, stamp_a: int, stamp_b: int, uv_a: np.ndarray,
                          uv_b: np.ndarray) -> tuple[np.ndarray | None, int]:
        """The median 3D difference (m, ENU) where the block puts the two sides of a pair's
        ties (see :meth:`link_pair`) and how many ties measured it; (None, 0) when no tie has
        a triangulated track. Changes nothing."""
        ca, cb = self._index[stamp_a], self._index[stamp_b]
        tracks = ((i, self._track_at(ca, uv_a[i]), self._track_at(cb, uv_b[i]))
                  for i in range(len(uv_a)))
        diffs = self._differences(self._rays(ca, uv_a), self._rays(cb, uv_b),
                                  ((i, ta, tb) for i, ta, tb in tracks
                                   if ta is None or ta != tb))
        if not diffs:
            return None, 0
        return np.median(np.array(list(diffs.values())), axis=0), len(diffs)

    def _differences(self, rays_a: tuple[np.ndarray, np.ndarray],
                     rays_b: tuple[np.ndarray, np.ndarray],
                     ties: Iterable[tuple[int, int | None, int | None]]
                     ) -> dict[int, np.ndarray]:
        """Per tie (index i, track at its a pixel, track at its b pixel): where the block puts
        its b side minus its a side (m), for the ties where it is known: a track's point
        against the other image's ray through the tie's pixel (both ways when both sides have
        one), across the ray, not between two triangulated points: a track seen from one
        strip has its depth (height) errors, which are no repetition."""
        out = {}
        for i, ta, tb in ties:
            pa = None if ta is None else self._tracks[ta].point
            pb = None if tb is None else self._tracks[tb].point
            found = []
            if pa is not None:
                found.append(_closest_on_ray(rays_b[0], rays_b[1][i], pa) - pa)
            if pb is not None:
                found.append(pb - _closest_on_ray(rays_a[0], rays_a[1][i], pb))
            if found:
                out[i] = np.mean(found, axis=0)
        return out

    def _undistorted(self, ci: int, raw: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) as observed -> undistorted (the adjustment's pixels)."""
        intr = self._cams[ci].intrinsics
        raw = np.asarray(raw, dtype=np.float64).reshape(-1, 2)
        if not intr.distortion or not len(raw):
            return raw
        k = intr.matrix
        return cv2.undistortPoints(raw.reshape(-1, 1, 2), k, np.asarray(intr.distortion),
                                   P=k).reshape(-1, 2)

    def _rays(self, ci: int, raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera ci's centre (3,) and unit rays (N, 3) in ENU through pixels as observed."""
        cam = self._cams[ci]
        pose = _camera_pose(cam.pose)
        return pose.position_enu_m, pose.rays_enu(self._undistorted(ci, raw), cam.intrinsics)

    def release_pixel_index(self, stamp_ns: int | None = None) -> None:
        """Free the pixel -> track lookups :meth:`link_pair` built: one image's (it will not
        be linked again), or all of them and the merge records (None: the pass is over)."""
        if stamp_ns is not None:
            self._pixel_index.pop(self._index.get(stamp_ns, -1), None)
            return
        self._pixel_index.clear()
        self._merged_into.clear()

    @staticmethod
    def _pixel_key(uv: np.ndarray | tuple[float, float]) -> tuple[int, int]:
        return round(float(uv[0]) * 1000.0), round(float(uv[1]) * 1000.0)

    def _track_at(self, ci: int, uv: np.ndarray) -> int | None:
        """The track observed at exactly this pixel (as observed, to 1e-3 px) in camera ci."""
        index = self._pixel_index.get(ci)
        if index is None:
            index = {}
            for tid in self._cams[ci].tracks:
                t = self._tracks[tid]
                index[self._pixel_key(t.raw_at(t.cams.index(ci)))] = tid
            self._pixel_index[ci] = index
        tid = index.get(self._pixel_key(uv))
        while tid is not None and tid in self._merged_into:
            tid = self._merged_into[tid]
        return tid

    def _new_track_id(self) -> int:
        """A track id above every id ever given, merged ones included (a merged id stays
        taken: the pixel lookups follow it to its survivor)."""
        if self._next_track is None:
            self._next_track = max(max(self._tracks, default=-1),
                                   max(self._merged_into, default=-1)) + 1
        self._next_track += 1
        return self._next_track - 1

    def _add_raw(self, tid: int, ci: int, uv: np.ndarray, kind: TieKind,
                 angle_rad: float = math.nan) -> None:
        """One observation (pixel as observed) of track tid in camera ci."""
        ob = TrackObservation(tid, kind, self._cams[ci].stamp_ns, float(uv[0]), float(uv[1]),
                              float(angle_rad))
        self._attach([ob], SmootherUpdate())
        if ci in self._pixel_index:
            self._pixel_index[ci][self._pixel_key(uv)] = tid

    def _merge_tracks(self, ta: int, tb: int) -> None:
        """Move the shorter track's observations into the longer one (no shared image)."""
        keep, gone = (ta, tb) if len(self._tracks[ta].cams) >= len(self._tracks[tb].cams) \
            else (tb, ta)
        tk, tg = self._tracks[keep], self._tracks.pop(gone)
        for k, ci in enumerate(tg.cams):
            tk.add(ci, tg.uv_at(k), tg.raw_at(k), tg.angles[k])
            tk.active[-1] = tg.active[k]
            tracks = self._cams[ci].tracks
            tracks[tracks.index(gone)] = keep
        tk.point = None
        self._merged_into[gone] = keep

    def detach(self, poses: Mapping[int, CameraPose]) -> DetachCounts:
        """Cut a set of images loose from the rest of the block and give them new poses.

        ``poses``: per image stamp, its new pose. Every track seen both by these images and
        by others is split in two: the others keep it, the cut images' observations form a
        new track (dropped when only one is left; its feature may be linked again). Both
        sides are triangulated again at the current poses and the images' aligned flags
        follow; a cut image left with no track of its own keeps the new pose (the start of
        its next solve once it is linked again), not its prior. Used on a run of images
        aligned one module off against the block (core.densify): their ties with the block
        are all wrong, their ties among themselves right."""
        cut = {self._index[s]: _pose3(p) for s, p in poses.items() if s in self._index}
        counts = DetachCounts(images=len(cut))
        if not cut:
            return counts
        for ci, pose in cut.items():
            self._cams[ci].pose = pose
        touched: list[int] = []
        for tid in sorted({tid for ci in cut for tid in self._cams[ci].tracks}):
            t = self._tracks[tid]
            touched.append(tid)
            inside = [k for k, c in enumerate(t.cams) if c in cut]
            if len(inside) == len(t.cams):
                t.point = None
                continue
            self._tracks[tid] = t.subset([k for k, c in enumerate(t.cams) if c not in cut])
            counts.split += 1
            self._split_off(tid, t, inside, touched, counts)
        self.release_pixel_index()
        self._triangulate(touched, SmootherUpdate())
        self._update_aligned(range(len(self._cams)))
        for ci, pose in cut.items():
            self._cams[ci].pose = pose
        return counts

    def _split_off(self, tid: int, old: _Track, ks: list[int], touched: list[int],
                   counts: DetachCounts) -> None:
        """Observations ``ks`` of track ``tid`` (as it was: ``old``) leave it: a new track of
        their own (``touched``), or dropped when only one is left (``counts``)."""
        if len(ks) >= 2:
            new = self._new_track_id()
            self._tracks[new] = old.subset(ks)
            touched.append(new)
            for k in ks:
                tracks = self._cams[old.cams[k]].tracks
                tracks[tracks.index(tid)] = new
        else:
            for k in ks:
                self._cams[old.cams[k]].tracks.remove(tid)
            counts.dropped += len(ks)

    def track_stamps(self) -> Iterator[list[int]]:
        """Per triangulated track: the stamps of the aligned images that see it through active
        observations, in order."""
        for t in self._tracks.values():
            if t.point is not None:
                yield sorted({self._cams[c].stamp_ns for c in t.active_cams()
                              if self._cams[c].aligned})

    def tied_pairs(self) -> set[tuple[int, int]]:
        """Every pair of aligned images that shares a triangulated track through active
        observations: (stamp_a, stamp_b), a earlier."""
        out: set[tuple[int, int]] = set()
        for stamps in self.track_stamps():
            out.update(itertools.combinations(stamps, 2))
        return out

    def split_pairs(self, pairs: Iterable[tuple[int, int]]) -> DetachCounts:
        """Split the tracks that tie these image pairs (stamps) together: each such track
        falls into groups without a listed pair inside (:func:`_conflict_free_groups`; the
        largest keeps the id, a group of one observation is dropped). Both sides are
        triangulated again at the current poses, the aligned flags follow; poses are not
        touched. Used on pairs the block ties far from where the GNSS puts them relative to
        each other (core.densify)."""
        cut: dict[int, set[int]] = {}
        for sa, sb in pairs:
            if sa in self._index and sb in self._index:
                a, b = self._index[sa], self._index[sb]
                cut.setdefault(a, set()).add(b)
                cut.setdefault(b, set()).add(a)
        counts = DetachCounts()
        if not cut:
            return counts
        touched: list[int] = []
        for tid in sorted({tid for ci in cut for tid in self._cams[ci].tracks}):
            t = self._tracks[tid]
            cams = list(t.cams)
            groups = _conflict_free_groups(cams, cut)
            if len(groups) < 2:
                continue
            counts.split += 1
            groups.sort(key=len, reverse=True)
            touched.append(tid)
            self._tracks[tid] = t.subset(groups[0])
            for ks in groups[1:]:
                self._split_off(tid, t, ks, touched, counts)
        if touched:
            self.release_pixel_index()
            self._triangulate(touched, SmootherUpdate())
            self._update_aligned(range(len(self._cams)))
        return counts

    def refine(self, *, gnss_increments: bool | None = None, tiles: bool = True,
               rejudge: bool = True) -> SmootherUpdate:
        """Global batch LM over every image, from the incremental solution, with the
        post-adjustment rejection; ``rejected_by_stamp`` tells which images lost what.
        ``gnss_increments`` overrides ``gnss_increments_in_refinement`` for this call (a
        refinement whose block is searched for detached runs goes without: the increments
        spread a run's step into its neighbours). ``tiles``: after a capped global solve, the
        sweeps of ``refine_tile_sweeps`` (:meth:`_sweep_tiles`); the pipeline's intermediate
        refinements go without (they judge the block's shape, and the tiles cost a global solve
        each). ``rejudge`` False keeps the observations an earlier refinement rejected out (a
        further round of the post-adjustment rejection on the kept ones, as
        ``last_refinement_rounds`` runs it; a restart from the priors, below, judges them all
        again); True gives every one its chance again.

        A window-by-window solution can drift along long strips (metres after ~100 images),
        and LM from a bent block stops in a bent block. When the solution strays from the GNSS
        track by more than ``refine_restart_gnss_rms_m`` (after removing the common offset),
        or its attitudes from the attitude priors by more than ``refine_restart_attitude_deg``
        (median), after the refinement, it restarts from the priors (:meth:`batch_adjust`) and
        ``restarted`` is set; it starts from the priors at once when the incremental solution
        strayed more than ``refine_from_priors_above_m``. (Before the refinement the restart
        limit is no test: a 300-image survey strayed 1.5 m window by window, refined to
        0.06/0.08/0.03 m from there but only to 0.65 m in Z from the priors.)"""
        t0 = time.perf_counter()
        limit = self.config.refine_restart_gnss_rms_m
        if self.gnss_deviation_rms_m() > self.config.refine_from_priors_above_m:
            # Bent by metres: the priors are the better start (see the config).
            up = self.batch_adjust(gnss_increments=gnss_increments, tiles=tiles)
            up.restarted = True
            up.time_ms = (time.perf_counter() - t0) * 1e3
            return up
        up = SmootherUpdate()
        # The window rejections were made against partial solutions: judge every observation
        # again against the global one (the Cauchy kernel carries the start).
        if rejudge:
            for t in self._tracks.values():
                t.activate_all()
        # Tracks that could not be triangulated early may have enough aligned views now.
        self._triangulate([tid for tid, t in self._tracks.items() if t.point is None], up)
        self._global(up, wide=False, gnss_increments=gnss_increments, tiles=tiles)
        if self.gnss_deviation_rms_m() > limit or \
                self.attitude_deviation_deg() > self.config.refine_restart_attitude_deg:
            up = self.batch_adjust(gnss_increments=gnss_increments, tiles=tiles)
            up.restarted = True
        up.time_ms = (time.perf_counter() - t0) * 1e3
        return up

    def gnss_deviation_rms_m(self, moved_m: Mapping[int, np.ndarray] | None = None, *,
                             horizontal: bool = False) -> float:
        """Largest per-axis RMS of (estimate - GNSS) over the aligned images after removing the
        median offset (the offset is invisible to tie points; the rest should be the GNSS's
        wander and noise). 0 without aligned images. ``moved_m``: positions (ENU m) to count
        instead of the estimates of these images (stamps); ``horizontal``: east and north
        only."""
        moved_m = moved_m or {}
        d = np.array([moved_m.get(c.stamp_ns, c.pose.translation()) - c.prior.pose.position_enu_m
                      for c in self._cams if c.aligned]).reshape(-1, 3)
        if horizontal:
            d = d[:, :2]
        if not len(d):
            return 0.0
        d -= np.median(d, axis=0)
        return float(np.sqrt((d ** 2).mean(axis=0)).max())

    def attitude_deviation_deg(self) -> float:
        """Median angle (deg) between the aligned images' attitudes and their priors; 0 without
        aligned images."""
        angles = [rotation_angle_deg(c.pose.rotation().matrix(), c.prior.pose.enu_from_optical)
                  for c in self._cams if c.aligned]
        return float(np.median(angles)) if angles else 0.0

    def batch_adjust(self, *, gnss_increments: bool | None = None, tiles: bool = True
                     ) -> SmootherUpdate:
        """Batch LM from the priors on the same tie points: the reference the incremental
        solution and ``refine()`` are measured against. Every pose goes back to its prior, every
        track is triangulated from the priors, then a wide-kernel solve, the real kernel, the
        post-adjustment rejection and a final solve."""
        t0 = time.perf_counter()
        up = SmootherUpdate()
        for cam in self._cams:
            cam.pose = _pose3(cam.prior.pose)
            cam.aligned = False
        for t in self._tracks.values():
            t.point = None
            t.activate_all()
        self._triangulate(list(self._tracks), up)
        self._global(up, wide=True, gnss_increments=gnss_increments, tiles=tiles)
        up.time_ms = (time.perf_counter() - t0) * 1e3
        return up

    def _global(self, up: SmootherUpdate, *, wide: bool, gnss_increments: bool | None,
                tiles: bool) -> None:
        """The global solve on all tie points, or when they exceed ``refine_max_observations``
        on the best-observed ones (an equal share per image: memory and time stay bounded at
        thousands of images); every other tie point is then triangulated again at the adjusted
        poses and judged by the same criterion."""
        cfg = self.config
        tids = sorted(tid for tid, t in self._tracks.items() if t.point is not None)
        total = sum(sum(self._tracks[tid].active) for tid in tids)
        chosen = tids
        if cfg.refine_max_observations and total > cfg.refine_max_observations:
            # The share's grid only in the last refinement (with the tiles): the ones before
            # judge the block's shape for the cuts and the pass, tuned on the whole shares.
            chosen = self._select_within(tids, cfg.refine_max_observations,
                                         cells=cfg.refine_share_cells if tiles else 1)
        free = sorted({ci for tid in chosen for ci in self._tracks[tid].active_cams()})
        lm = _lm_params(cfg.global_max_iterations, cfg.global_relative_error_tol)
        increments = (cfg.gnss_increments_in_refinement if gnss_increments is None
                      else gnss_increments)
        walk = increments and cfg.refine_gnss_model == 'walk'
        if increments:
            # the bias states are this solve's; an image outside it anchors no tile with an
            # earlier one (a solve from the priors may have discarded it)
            for cam in self._cams:
                cam.gnss_bias = cam.attitude_bias = None
        priors = _Priors(
            increments=increments and not walk,
            walk=(cfg.refine_gnss_white_sigma_m, cfg.refine_gnss_white_sigma_up_m,
                  cfg.refine_gnss_walk_m_per_sqrt_s, cfg.refine_gnss_walk_up_m_per_sqrt_s
                  ) if walk else None,
            increment_sigma_m=(cfg.refine_gnss_increment_sigma_m,
                               cfg.refine_gnss_increment_sigma_up_m),
            increment_max_turn_deg=cfg.refine_gnss_increment_max_turn_deg,
            attitude_scale=cfg.refine_attitude_sigma_scale,
            relative_attitude_sigma_deg=cfg.refine_relative_attitude_sigma_deg,
            attitude_bias=(cfg.refine_attitude_white_sigma_deg,
                           cfg.refine_attitude_bias_sigma_deg,
                           cfg.refine_attitude_bias_sigma_yaw_deg, cfg.refine_attitude_bias_tau_s
                           ) if increments and cfg.refine_attitude_model == 'bias' else None,
            line_directions=cfg.line_directions == 'all'
            or (cfg.line_directions == 'last' and increments))
        self._solve(free, chosen, up, wide=wide, lm=lm, resolve=True, priors=priors)
        picked = set(chosen)
        rest = [tid for tid in tids if tid not in picked]
        for tid in rest:
            self._tracks[tid].point = None
        self._triangulate(rest, up)
        pairs = [(tid, k) for tid in rest if self._tracks[tid].point is not None
                 for k, a in enumerate(self._tracks[tid].active) if a]
        if pairs:
            self._reject(pairs, up)
        self._update_aligned(range(len(self._cams)))
        if tiles and len(chosen) < len(tids):
            for _ in range(cfg.refine_tile_sweeps):
                self._sweep_tiles(up, lm, priors)

    def _sweep_tiles(self, up: SmootherUpdate, lm: gtsam.LevenbergMarquardtParams,
                     priors: _Priors) -> None:
        """The block again in overlapping tiles, each with every tie point it observes: the
        capped global solve holds the block's shape with an equal share per image, a tile adds
        the information of all the other observations (a nadir camera's roll and pitch are held
        by the perspective of points far from the image centre, a weak term that a share of
        the observations resolves poorly). Tiles are bands across the block's long axis (the
        principal axis of the camera positions), each a core of
        ``refine_tile_core_fraction x refine_max_observations`` observations grown on both
        sides to ``refine_max_observations``; the images outside a tile are fixed cameras."""
        cfg = self.config
        budget = cfg.refine_max_observations
        count = np.zeros(len(self._cams), dtype=np.int64)
        for t in self._tracks.values():
            if t.point is not None:
                np.add.at(count, t.active_cams(), 1)
        cams = np.array([ci for ci, c in enumerate(self._cams) if c.aligned and count[ci]])
        if len(cams) < 2:
            return
        xy = np.array([self._cams[ci].pose.translation()[:2] for ci in cams])
        xy -= xy.mean(axis=0)
        axis = np.linalg.svd(xy, full_matrices=False)[2][0]
        cams = cams[np.argsort(xy @ axis, kind='stable')]
        cum = np.concatenate([[0], np.cumsum(count[cams])])
        core = max(1.0, cfg.refine_tile_core_fraction * budget)
        edges = np.searchsorted(cum, np.arange(core, cum[-1], core), side='left')
        bounds = [0, *sorted({int(e) for e in edges if 0 < e < len(cams)}), len(cams)]
        for lo, hi in zip(bounds[:-1], bounds[1:]):
            while cum[hi] - cum[lo] < budget and (lo > 0 or hi < len(cams)):
                lo, hi = max(0, lo - 1), min(len(cams), hi + 1)
            free = sorted(int(ci) for ci in cams[lo:hi])
            free_set = set(free)
            tids = sorted(tid for tid in {tid for ci in free for tid in self._cams[ci].tracks}
                          if self._tracks[tid].point is not None
                          and free_set.intersection(self._tracks[tid].active_cams()))
            self._solve(free, tids, up, wide=False, lm=lm, resolve=True, priors=priors)
        up.tiles += len(bounds) - 1

    def _select_within(self, tids: list[int], budget: int, *, cells: int = 1) -> list[int]:
        """The largest equal share per image (:meth:`_select`) whose tracks hold at most
        ``budget`` observations; ``refine_min_share`` when even that share holds more. Long
        tracks fill an image's share several times over, so a share of budget / images alone
        overshot it: 333k observations for 200k at 1000 images."""
        length = {tid: sum(self._tracks[tid].active) for tid in tids}
        order = sorted(tids, key=lambda j: (-length[j], j))
        slots = [array('q', self._share_slots(tid, cells).astype(np.int64, copy=False).tobytes())
                 for tid in order]
        lo = self.config.refine_min_share
        hi = max(lo, budget // max(1, len(self._cams)))
        best = self._select(order, slots, lo, cells)
        while lo < hi:
            mid = (lo + hi + 1) // 2
            chosen = self._select(order, slots, mid, cells)
            if sum(length[t] for t in chosen) <= budget:
                lo, best = mid, chosen
            else:
                hi = mid - 1
        return best

    def _share_slots(self, tid: int, n: int) -> np.ndarray:
        """The share cells (image index x n^2 + cell of the image's n x n grid) of a track's
        active observations."""
        t = self._tracks[tid]
        ks = [k for k, a in enumerate(t.active) if a]
        cams = np.array([t.cams[k] for k in ks], dtype=np.int64)
        if n == 1:
            return cams
        uv = np.array([t.uv_at(k) for k in ks], dtype=np.float64).reshape(-1, 2)
        size = np.array([[self._cams[ci].intrinsics.width_px, self._cams[ci].intrinsics.height_px]
                         for ci in cams], dtype=np.float64).reshape(-1, 2)
        cell = np.clip((uv / size * n).astype(np.int64), 0, n - 1)
        return cams * (n * n) + cell[:, 1] * n + cell[:, 0]

    def _select(self, order: list[int], slots: Sequence[array], per_image: int, n: int
                ) -> list[int]:
        """Tracks of ``order`` (longest first), each taken while one of its observations' share
        cells (:meth:`_share_slots`) holds fewer than its part of ``per_image`` (an equal part
        per cell of the n x n grid) from the tracks taken so far; sorted by id. Plain Python over
        ``array('q')`` cells: a track has a handful, where numpy's per-call cost was most of
        the time (this runs once per step of :meth:`_select_within`'s search over every
        track; 4x faster, the same tracks)."""
        cells = n * n
        quota = max(1, per_image // cells)
        count = [0] * (len(self._cams) * cells)
        chosen = []
        for tid, slot in zip(order, slots):
            if any(count[c] < quota for c in slot):
                chosen.append(tid)
                for c in slot:  # a track has one observation per image: its cells differ
                    count[c] += 1
        return sorted(chosen)

    def _build(self, free: list[int], tids: list[int], *, wide: bool, priors: _Priors
               ) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, list[tuple[int, int]]]:
        cfg = self.config
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        free_set = set(free)
        # A walk solve of the whole block starts at the fixes' mean; the windows (the hot
        # path) and every other solve start where the block is.
        shift = self._walk_datum_shift(free_set) if priors.walk is not None else None
        for ci in free:
            cam = self._cams[ci]
            values.insert(X(ci), cam.pose if shift is None else
                          gtsam.Pose3(cam.pose.rotation(), cam.pose.translation() + shift))
            if priors.walk is None:
                graph.add(gtsam.GPSFactor(X(ci), cam.prior.pose.position_enu_m,
                                          gtsam.noiseModel.Diagonal.Sigmas(self._gnss_sigma(ci))))
            if priors.attitude_bias is None:  # else as states (_add_attitude_bias)
                rot_sig = math.radians(max(cam.prior.attitude_sigma_deg * priors.attitude_scale,
                                           cfg.attitude_sigma_min_deg))
                graph.add(gtsam.PoseRotationPrior3D(
                    X(ci), gtsam.Rot3(cam.prior.pose.enu_from_optical),
                    gtsam.noiseModel.Isotropic.Sigma(3, rot_sig)))
        if priors.increments:
            self._add_gnss_increments(graph, free, free_set, priors)
        if priors.walk is not None:
            self._add_gnss_walk(graph, values, free, free_set, priors.walk)
        if priors.attitude_bias is not None:
            self._add_attitude_bias(graph, values, free, free_set, priors.attitude_bias)
        if priors.relative_attitude_sigma_deg > 0 and priors.attitude_bias is None:
            self._add_relative_attitudes(graph, free, free_set, priors.relative_attitude_sigma_deg)
        noise = (self._pixel_noise_wide if wide else self._pixel_noise)[priors.line_directions]
        # The hot loop of every window (a million factors per thousand images): names bound
        # once, each camera's role (free, fixed, left out) looked up once per solve.
        add, model_of = graph.add, noise.of
        landmark_noise = self._landmark_noise
        role: dict[int, gtsam.PinholeCameraCal3_S2 | gtsam.Cal3_S2 | None] = {}
        for ci in free:
            role[ci] = self._cams[ci].cal
        projection = gtsam.GenericProjectionFactorCal3_S2
        transfer = gtsam.TriangulationFactorCal3_S2
        used: list[tuple[int, int]] = []  # (track id, observation index) per projection
        for tid in tids:
            t = self._tracks[tid]
            obs = []
            for k, (ci, a) in enumerate(zip(t.cams, t.active)):
                if not a:
                    continue
                r = role.get(ci, False)
                if r is False:
                    cam = self._cams[ci]
                    r = role[ci] = (gtsam.PinholeCameraCal3_S2(cam.pose, cam.cal)
                                    if cam.aligned else None)
                if r is not None:
                    obs.append((k, ci, r))
            if len(obs) < 2:
                continue
            point = t.point if shift is None else t.point + shift
            lt = L(tid)
            values.insert(lt, point)
            add(gtsam.PriorFactorPoint3(lt, point, landmark_noise))
            uv, kind, angles = t.uv, t.kind, t.angles
            for k, ci, r in obs:
                z = np.array((uv[2 * k], uv[2 * k + 1]))
                if ci in free_set:
                    add(projection(z, model_of(kind, angles[k]), X(ci), lt, r))
                else:
                    add(transfer(r, z, model_of(kind, angles[k]), lt))
                used.append((tid, k))
        return graph, values, used

    def _add_gnss_increments(self, graph: gtsam.NonlinearFactorGraph, free: list[int],
                             free_set: set[int], priors: _Priors) -> None:
        """Consecutive GNSS fixes share most of their error (offset, slow wander): their
        difference is accurate to the white noise. Two free images get a factor on their
        position difference; a free image next to a fixed one gets a GPS factor at the fixed
        one's position plus the GNSS difference. This holds the block's scale and shape where a
        window (or a strip) has little else to hold them. Not between images whose attitude
        priors are more than ``priors.increment_max_turn_deg`` apart (180, the default: across
        the turns too; the rule dates from the simulator's kinked path, whose turn images
        stepped ~1 m off in their GNSS difference)."""
        cfg = self.config
        gap_ns = cfg.gnss_increment_max_gap_s * 1e9
        # Huber: where the GNSS difference is off (seen at strip-end turns: a metre in one
        # step) the tie points win instead of being bent to it.
        huber = gtsam.noiseModel.mEstimator.Huber.Create(1.345)
        horizontal, up = priors.increment_sigma_m
        noise = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Diagonal.Sigmas(np.array(
            [horizontal, horizontal, up])))
        # The between factor's translation is in image i's frame (x, y ~ horizontal, z ~ down
        # for a nadir camera); its rotation carries no information (sigma of 100 rad).
        between_noise = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Diagonal.Sigmas(
            np.array([100.0, 100.0, 100.0, horizontal, horizontal, up])))
        turns_limited = priors.increment_max_turn_deg < 180.0  # no angle exceeds 180 deg
        for ci in free:
            for cj in (ci - 1, ci + 1):
                if not 0 <= cj < len(self._cams):
                    continue
                a, b = self._cams[min(ci, cj)], self._cams[max(ci, cj)]
                if b.stamp_ns - a.stamp_ns > gap_ns or turns_limited and rotation_angle_deg(
                        a.prior.pose.enu_from_optical, b.prior.pose.enu_from_optical
                ) > priors.increment_max_turn_deg:
                    continue
                delta = b.prior.pose.position_enu_m - a.prior.pose.position_enu_m
                if cj in free_set:
                    if cj == ci + 1:
                        # A native factor, not a Python CustomFactor: GTSAM linearises in
                        # parallel and Python callbacks made each LM iteration 5x slower.
                        # The difference is expressed in image i's current frame, exact at
                        # the linearisation point; rotations move < 1 deg while adjusting.
                        ri, rj = a.pose.rotation(), b.pose.rotation()
                        graph.add(gtsam.BetweenFactorPose3(
                            X(ci), X(cj), gtsam.Pose3(ri.between(rj), ri.unrotate(delta)),
                            between_noise))
                elif self._cams[cj].aligned:
                    at = self._cams[cj].pose.translation()
                    graph.add(gtsam.GPSFactor(X(ci), at + delta if cj < ci else at - delta,
                                              noise))

    def _gnss_sigma(self, ci: int) -> np.ndarray:
        """The per-image GNSS position sigma (3,) ENU: the fix's, scaled and floored."""
        cfg = self.config
        return np.maximum(self._cams[ci].prior.position_sigma_m * cfg.gnss_sigma_scale,
                          cfg.gnss_sigma_min_m)

    def _walk_datum_shift(self, free_set: set[int]) -> np.ndarray | None:
        """Where a walk solve of the whole block starts: moved by the fixes' mean offset from
        the positions, the datum the walk's spread prior holds. That prior is as weak as the
        offset is unknown (metres), and LM, stopping at a relative cost decrease of 1e-4, does
        not move a block of thousands of tie points there by itself: a synthetic block stayed
        1.6 m off the fixes' mean. None for a tile (its runs start at fixed neighbours)."""
        if not free_set or any(c.aligned and ci not in free_set
                               for ci, c in enumerate(self._cams)):
            return None
        return np.mean([self._cams[ci].prior.pose.position_enu_m
                        - self._cams[ci].pose.translation() for ci in free_set], axis=0)

    def _add_gnss_walk(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                       free: list[int], free_set: set[int],
                       walk: tuple[float, float, float, float]) -> None:
        """The GNSS error as states: each free image i gets a bias b_i (fix = position + b_i
        + white noise), the biases of consecutive free images differ by a random walk of
        ``rate x sqrt(dt)`` (bridging unaligned images between them), and a run of free
        images starts at a fixed neighbour's bias where it has one (a tile of the block). So
        the GNSS holds the block's shape as far as its error is correlated, and no further.
        A random walk has no mean: the datum is the biases' mean held to zero at the fix's own
        sigma (the offset), spread as a prior of sigma x sqrt(n) on each of the n biases, so
        it is the fixes' mean (one prior on the first bias put it at the first fix: absolute
        errors worse than the raw GNSS) and no image is held on its own (per-image priors of
        the fix's sigma bent the shape: dense 1000's rotation 0.120 -> 0.167 deg).

        With native factors only (a Python CustomFactor made each LM iteration 5x slower):
        the state is the Pose3 G(i) = (I, fix_i - b_i), the position the GNSS says without its
        white noise, its rotation pinned at the identity. ``between(G(i), X(i))`` is then the
        white noise (compared with zero in the camera's current frame: x, y ~ horizontal, z ~
        down for a nadir camera) and ``between(G(i-1), G(i))`` the fixes' difference minus
        the bias step. Both levers are short (decimetres, one image step), so the pin (1e-4
        rad) absorbs nothing. Huber on both: a GNSS glitch or a jump after an outage is
        outvoted by the tie points."""
        white_h, white_up, rate_h, rate_up = walk
        huber = gtsam.noiseModel.mEstimator.Huber.Create(1.345)
        pin = gtsam.noiseModel.Isotropic.Sigma(3, 1e-4)
        fix_noise = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Diagonal.Sigmas(
            np.array([100.0, 100.0, 100.0, white_h, white_h, white_up])))
        rate = np.array([rate_h, rate_h, rate_up])
        cams = self._cams
        spread = math.sqrt(len(free))

        def step_noise(a: int, b: int) -> gtsam.noiseModel.Base:
            dt_s = max(abs(cams[b].stamp_ns - cams[a].stamp_ns) * 1e-9, 1e-3)
            return gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Diagonal.Sigmas(
                np.concatenate([[1.0, 1.0, 1.0], rate * math.sqrt(dt_s)])))

        def fix(ci: int) -> np.ndarray:
            return cams[ci].prior.pose.position_enu_m

        def step(a: int, b: int) -> None:
            graph.add(gtsam.BetweenFactorPose3(G(a), G(b), gtsam.Pose3(gtsam.Rot3(),
                                                                         fix(b) - fix(a)),
                                               step_noise(a, b)))

        def anchor(ci: int, cj: int) -> bool:
            """A prior on G(ci) at the bias of the fixed image cj, if cj has one."""
            if not self._fixed_with(cj, free_set, 'gnss_bias'):
                return False
            graph.add(gtsam.PriorFactorPose3(
                G(ci), gtsam.Pose3(gtsam.Rot3(), fix(ci) - cams[cj].gnss_bias),
                step_noise(ci, cj)))
            return True

        previous: int | None = None
        for ci in free:
            cam = cams[ci]
            values.insert(G(ci), gtsam.Pose3(gtsam.Rot3(), values.atPose3(X(ci)).translation()))
            graph.add(gtsam.PoseRotationPrior3D(G(ci), gtsam.Rot3(), pin))
            graph.add(gtsam.BetweenFactorPose3(
                G(ci), X(ci), gtsam.Pose3(cam.pose.rotation(), np.zeros(3)), fix_noise))
            graph.add(gtsam.PriorFactorPose3(
                G(ci), gtsam.Pose3(gtsam.Rot3(), fix(ci)), gtsam.noiseModel.Diagonal.Sigmas(
                    np.concatenate([[1.0, 1.0, 1.0], self._gnss_sigma(ci) * spread]))))
            _chain(ci, previous, step, anchor)
            previous = ci

    def _add_attitude_bias(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                           free: list[int], free_set: set[int],
                           attitude: tuple[float, float, float, float]) -> None:
        """The attitude error as states (``attitude``: white sigma per image, the bias's sigma
        about east/north and up in deg, its correlation time in s): the prior M_i = B_i S_i,
        S_i the attitude without the bias, B_i a first-order Gauss-Markov process in the world
        frame, plus white noise on each image. Each free image gets the state A(i) = (S_i,
        its position); ``between(A(i), X(i))`` is the white noise (its translation held at 1 m:
        A's position only follows the camera's, so no lever couples a rotation with it), and
        ``between(A(i-1), A(i))`` the priors' relative rotation minus the bias step (across
        unaligned images too; the translation free). The Gauss-Markov process enters as its
        usual split into native factors: a step of sigma s sqrt((1 - phi^2) / phi), a pull of
        the biases to zero at s sqrt((1 + phi) / (1 - phi)) per step (half on each end), phi =
        exp(-dt / tau), and s sqrt(2) on the chain's first and last biases (together the
        process's exact information for equal steps); a tile's runs start and end at their
        fixed neighbours' biases. So the block's tilt is held to the bias's mean, not to the
        GNSS heights' wander, and the shape to the bias's slow drift. In the camera's frame:
        x, y ~ horizontal, z ~ down for a nadir camera, so the yaw sigma is z's. Huber on all of
        it: a gimbal moving at a turn or a glitch in the stream is outvoted by the tie
        points."""
        white_deg, bias_h_deg, bias_up_deg, tau_s = attitude
        huber = gtsam.noiseModel.mEstimator.Huber.Create(1.345)
        bias_sig = np.radians([bias_h_deg, bias_h_deg, bias_up_deg])
        white = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Diagonal.Sigmas(
            np.array([*np.radians([white_deg] * 3), 1.0, 1.0, 1.0])))
        cams = self._cams

        def phi(a: int, b: int) -> float:
            dt_s = max(abs(cams[b].stamp_ns - cams[a].stamp_ns) * 1e-9, 1e-3)
            return math.exp(-dt_s / tau_s)

        def step_sigmas(f: float) -> np.ndarray:
            return bias_sig * math.sqrt((1 - f * f) / f)

        def measured(ci: int) -> gtsam.Rot3:
            return gtsam.Rot3(cams[ci].prior.pose.enu_from_optical)

        def step(a: int, b: int) -> None:
            f = phi(a, b)
            noise = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Diagonal.Sigmas(
                np.concatenate([step_sigmas(f), [1e3, 1e3, 1e3]])))
            rel = gtsam.Pose3(measured(a).between(measured(b)), cams[a].pose.rotation().unrotate(
                cams[b].pose.translation() - cams[a].pose.translation()))
            graph.add(gtsam.BetweenFactorPose3(A(a), A(b), rel, noise))
            pull = gtsam.noiseModel.Diagonal.Sigmas(bias_sig * math.sqrt(
                2 * (1 + f) / max(1 - f, 1e-12)))
            for ci in (a, b):
                graph.add(gtsam.PoseRotationPrior3D(A(ci), measured(ci), pull))

        def end(ci: int) -> None:
            """The chain's first or last bias: half the process's stationary information."""
            graph.add(gtsam.PoseRotationPrior3D(A(ci), measured(ci), gtsam.noiseModel.Diagonal
                                                .Sigmas(bias_sig * math.sqrt(2.0))))

        def anchor(ci: int, cj: int) -> bool:
            """A prior on A(ci) at the bias of the fixed image cj, if cj has one."""
            if not self._fixed_with(cj, free_set, 'attitude_bias'):
                return False
            graph.add(gtsam.PoseRotationPrior3D(
                A(ci), cams[cj].attitude_bias.inverse().compose(measured(ci)),
                gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Diagonal.Sigmas(
                    step_sigmas(phi(ci, cj))))))
            return True

        previous: int | None = None
        for ci in free:
            values.insert(A(ci), values.atPose3(X(ci)))
            graph.add(gtsam.BetweenFactorPose3(A(ci), X(ci), gtsam.Pose3(), white))
            _chain(ci, previous, step, anchor, first=end)
            previous = ci
        if previous is not None and not self._fixed_with(previous + 1, free_set,
                                                         'attitude_bias'):
            end(previous)

    def _fixed_with(self, cj: int, free_set: set[int], bias: str) -> bool:
        """Whether image index cj is an aligned image outside the solve with a ``bias``
        (attribute name) from an earlier one: a tile's run starts there."""
        return (0 <= cj < len(self._cams) and cj not in free_set and self._cams[cj].aligned
                and getattr(self._cams[cj], bias) is not None)

    def _add_relative_attitudes(self, graph: gtsam.NonlinearFactorGraph, free: list[int],
                                free_set: set[int], sigma_deg: float) -> None:
        """Consecutive images (at most ``relative_attitude_max_gap_s`` apart, both free) keep
        the relative rotation of their attitude priors to ``sigma_deg`` per axis: the sensor's
        slow bias cancels in the difference, its white noise does not. Huber, so a glitch in
        the attitude stream (or a gimbal moving at a turn) is outvoted by the tie points. The
        translation is left free (a sigma of 1 km)."""
        gap_ns = self.config.relative_attitude_max_gap_s * 1e9
        huber = gtsam.noiseModel.mEstimator.Huber.Create(1.345)
        sig = math.radians(sigma_deg)
        noise = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Diagonal.Sigmas(
            np.array([sig, sig, sig, 1e3, 1e3, 1e3])))
        for ci in free:
            cj = ci + 1
            if cj not in free_set:
                continue
            a, b = self._cams[ci], self._cams[cj]
            if b.stamp_ns - a.stamp_ns > gap_ns:
                continue
            ra = gtsam.Rot3(a.prior.pose.enu_from_optical)
            rb = gtsam.Rot3(b.prior.pose.enu_from_optical)
            graph.add(gtsam.BetweenFactorPose3(X(ci), X(cj),
                                               gtsam.Pose3(ra.between(rb), np.zeros(3)), noise))

    def _optimize(self, free: list[int], tids: list[int], up: SmootherUpdate, *, wide: bool,
                  lm: gtsam.LevenbergMarquardtParams, priors: _Priors
                  ) -> tuple[gtsam.Values | None, list[tuple[int, int]]]:
        """LM on the window; variables GTSAM reports as indeterminant are dropped and retried."""
        free, tids = list(free), list(tids)
        for _ in range(8):
            graph, values, used = self._build(free, tids, wide=wide, priors=priors)
            if not used:
                return None, []
            try:
                result = gtsam.LevenbergMarquardtOptimizer(graph, values, lm).optimize()
                return result, used
            except RuntimeError as exc:
                m = _SYMBOL_RE.search(str(exc))
                if m is None:
                    up.degenerate += 1
                    return None, []
                up.degenerate += 1
                key = int(m.group(2))
                if m.group(1) == 'l':
                    self._tracks[key].point = None
                    tids = [t for t in tids if t != key]
                else:
                    free = [c for c in free if c != key]
        return None, []

    def _solve(self, free: list[int], tids: list[int], up: SmootherUpdate, *, wide: bool,
               lm: gtsam.LevenbergMarquardtParams, resolve: bool, priors: _Priors) -> None:
        """Optimise, write back, reject (paper 2.2.3) and, when ``resolve``, solve again without
        the rejected observations. A window does not re-solve: the Cauchy kernel has already
        discounted what is rejected, and the next window adjusts those tie points again."""
        result, used = self._optimize(free, tids, up, wide=wide, lm=lm, priors=priors)
        if result is None:
            self._update_aligned(free)
            return
        if wide:
            # Graduated kernel: from the wide solution, again with the real one.
            self._write_back(result, free, used)
            result, used = self._optimize(free, tids, up, wide=False, lm=lm, priors=priors)
            if result is None:
                self._update_aligned(free)
                return
        self._write_back(result, free, used)
        rejected = self._reject(used, up)
        if rejected and resolve:
            # Tie points lost observations: solve once more without them (tie points updated).
            result, used = self._optimize(free, tids, up, wide=False, lm=lm, priors=priors)
            if result is not None:
                self._write_back(result, free, used)
        self._update_aligned(free)
        up.cameras = tuple(sorted(set(up.cameras) | {self._cams[c].stamp_ns for c in free}))

    def _write_back(self, result: gtsam.Values, free: list[int],
                    used: list[tuple[int, int]]) -> None:
        for ci in free:
            cam = self._cams[ci]
            if result.exists(X(ci)):
                cam.pose = result.atPose3(X(ci))
            if result.exists(G(ci)):
                cam.gnss_bias = (cam.prior.pose.position_enu_m
                                 - result.atPose3(G(ci)).translation())
            if result.exists(A(ci)):
                cam.attitude_bias = gtsam.Rot3(cam.prior.pose.enu_from_optical).compose(
                    result.atPose3(A(ci)).rotation().inverse())
        for tid in {tid for tid, _ in used}:
            if result.exists(L(tid)):
                self._tracks[tid].point = result.atPoint3(L(tid))

    def _reject(self, used: list[tuple[int, int]], up: SmootherUpdate) -> int:
        """Post-adjustment criterion on the observations of the last solve; returns the count."""
        res = self._residual_norms(used)
        cfg = self.config
        keep = post_adjustment_inliers(res, factor=self.rmse_factor,
                                       min_px=cfg.post_adjustment_min_px,
                                       max_rounds=cfg.post_adjustment_max_rounds)
        count = 0
        for (tid, k), ok in zip(used, keep):
            if ok:
                continue
            t = self._tracks[tid]
            t.active[k] = 0
            stamp = self._cams[t.cams[k]].stamp_ns
            up.rejected_by_stamp[stamp] = up.rejected_by_stamp.get(stamp, 0) + 1
            count += 1
            if sum(t.active) < 2:
                t.point = None
        up.rejected_post_adjustment += count
        return count

    def _update_aligned(self, cams: Iterable[int]) -> None:
        """An image is aligned with enough active observations on adjusted tie points;
        otherwise it keeps its prior pose."""
        need = self.config.min_aligned_observations
        for ci in cams:
            cam = self._cams[ci]
            count = 0
            for tid in cam.tracks:
                t = self._tracks[tid]
                if t.point is not None and t.active[t.cams.index(ci)]:
                    count += 1
                    if count >= need:
                        break
            cam.aligned = count >= need
            if not cam.aligned:
                cam.pose = _pose3(cam.prior.pose)
