"""Frame assembly: images synchronised with GNSS positions and attitudes by interpolation.

What message_filters' approximate-time policy does in a ROS graph, done here in pure Python so the
live node and the offline bag processor assemble identical frames. Feed messages in arrival order;
each ``add_*`` call returns the frames that became complete.

Rules (all times are header stamps, integer nanoseconds):

* Positions are converted to the local ENU frame of an origin the assembler owns (the first
  accepted fix, or the configured one) and interpolated linearly to the image stamp; attitudes are
  interpolated by slerp and, when ``attitude_fit_half_window_s`` > 0 (off by default), fitted:
  a local quadratic in time of the samples within that of the stamp (rotation vectors from the
  slerp), whose value at the stamp is the prior (at least 2 samples each side, else the
  slerp). Both bracketing samples must lie within the stream's tolerance of the image stamp (a
  sample exactly at the stamp brackets it on both sides).
* An image whose bracketing sample has not arrived yet waits in a bounded buffer. It is dropped
  when the newest stamp seen on any stream is ``max_wait_s`` past it, when the buffer overflows
  (oldest first), or at :meth:`FrameAssembler.flush`. A bracketed image waits for the rest of its
  fit window the same way, but is then assembled from the samples it has, never dropped.
* Images, fixes and attitudes whose stamps do not increase are dropped (out of order or
  duplicate). Every drop is counted by reason in :attr:`FrameAssembler.drops` and recorded in
  :meth:`FrameAssembler.pop_drop_events` for throttled warnings.
"""

from __future__ import annotations

import bisect
import collections
import math
from dataclasses import dataclass

import numpy as np

from .config import SyncConfig
from .geometry import (
    CameraIntrinsics,
    CameraPose,
    EnuFrame,
    matrix_from_quaternion_xyzw,
    quaternion_xyzw_from_matrix,
    rotation_from_vector,
    rotation_vector,
)
from .types import IMAGE_ENCODINGS, Attitude, Frame, GnssFix, PosePrior

_NS_PER_S = 1_000_000_000
# Drop events kept for warnings; counts are kept forever in ``drops``.
_MAX_DROP_EVENTS = 256


@dataclass(frozen=True)
class DropEvent:
    """One dropped input: its stamp (ns), the reason (a key of ``drops``) and a detail text."""

    stamp_ns: int
    reason: str
    detail: str


def slerp_xyzw(q_a: np.ndarray, q_b: np.ndarray, t: float) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions (x, y, z, w) at t in [0, 1]."""
    a = np.asarray(q_a, dtype=np.float64)
    b = np.asarray(q_b, dtype=np.float64)
    dot = float(np.dot(a, b))
    if dot < 0.0:  # the shorter way round: q and -q are the same rotation
        b, dot = -b, -dot
    if dot > 0.9995:  # nearly equal: linear interpolation is exact to 1e-7 and avoids 0/0
        q = a + t * (b - a)
        return q / np.linalg.norm(q)
    theta = math.acos(min(1.0, dot))
    s = math.sin(theta)
    return (math.sin((1.0 - t) * theta) * a + math.sin(t * theta) * b) / s


class _Stream:
    """Stamped samples of one stream in increasing stamp order."""

    def __init__(self, name: str, tolerance_s: float) -> None:
        self.name = name
        self.tolerance_ns = int(round(tolerance_s * _NS_PER_S))
        self.stamps: list[int] = []
        self.values: list[tuple[np.ndarray, ...]] = []

    @property
    def newest_ns(self) -> int | None:
        return self.stamps[-1] if self.stamps else None

    def covers(self, stamp: int) -> bool:
        """True when a sample at or after ``stamp`` exists, so the bracket is final."""
        return bool(self.stamps) and self.stamps[-1] >= stamp

    def bracket(self, stamp: int) -> tuple[int, int, float] | str:
        """Indices (i, j) of the samples around ``stamp`` and the weight of j, or a drop detail."""
        j = bisect.bisect_left(self.stamps, stamp)
        if j < len(self.stamps) and self.stamps[j] == stamp:
            return j, j, 0.0
        if j == 0:
            return f'no {self.name} sample before the image'
        i = j - 1
        before, after = stamp - self.stamps[i], self.stamps[j] - stamp
        if before > self.tolerance_ns or after > self.tolerance_ns:
            return (f'{self.name} samples {before / 1e6:.0f} ms before and {after / 1e6:.0f} ms '
                    f'after the image, tolerance {self.tolerance_ns / 1e6:.0f} ms')
        return i, j, before / (before + after)

    def prune(self, oldest_needed_ns: int) -> None:
        """Forget samples that no future image can need (keep one at or before the stamp)."""
        k = bisect.bisect_right(self.stamps, oldest_needed_ns) - 1
        if k > 0:
            del self.stamps[:k]
            del self.values[:k]


@dataclass
class _PendingImage:
    stamp_ns: int
    image: np.ndarray
    encoding: str
    frame_id: str


class FrameAssembler:
    """Assembles :class:`Frame` objects from images, fixes, attitudes and camera infos.

    ``origin`` overrides the config's origin choice (used by the bag processor when the origin is
    known, e.g. from a previous run). Not thread-safe: call it from one thread.
    """

    def __init__(self, config: SyncConfig | None = None, *,
                 origin: EnuFrame | None = None) -> None:
        self.config = config or SyncConfig()
        c = self.config
        if origin is None and c.origin_mode == 'configured':
            origin = EnuFrame(c.origin_latitude_deg, c.origin_longitude_deg, c.origin_altitude_m)
        self._origin = origin
        self._intrinsics = CameraIntrinsics.from_sensor(
            focal_length_mm=c.focal_length_mm, pixel_pitch_um=c.pixel_pitch_um,
            width_px=c.width_px, height_px=c.height_px)
        self._have_camera_info = False
        self._fixes = _Stream('gnss', c.gnss_tolerance_s)
        self._attitudes = _Stream('attitude', c.attitude_tolerance_s)
        self._pending: collections.deque[_PendingImage] = collections.deque()
        self._last_image_ns: int | None = None
        self._newest_ns: int | None = None
        self._max_wait_ns = int(round(c.max_wait_s * _NS_PER_S))
        self._fit_ns = int(round(c.attitude_fit_half_window_s * _NS_PER_S))
        self.drops: collections.Counter[str] = collections.Counter()
        self._events: collections.deque[DropEvent] = collections.deque(maxlen=_MAX_DROP_EVENTS)
        self.images_in = 0
        self.frames_out = 0

    # ------------------------------------------------------------------------------------------
    # State

    @property
    def origin(self) -> EnuFrame | None:
        """The ENU origin of all positions (None until the first fix in 'first_fix' mode)."""
        return self._origin

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """The intrinsics frames get now: the last camera_info's, else the configured camera's."""
        return self._intrinsics

    @property
    def has_camera_info(self) -> bool:
        """True once a camera_info's intrinsics were set."""
        return self._have_camera_info

    @property
    def pending(self) -> int:
        """Images waiting for their GNSS/attitude (or camera_info)."""
        return len(self._pending)

    @property
    def dropped(self) -> int:
        """Inputs dropped so far, all reasons."""
        return sum(self.drops.values())

    def pop_drop_events(self) -> list[DropEvent]:
        """The drop events since the last call (at most the last 256), oldest first."""
        events = list(self._events)
        self._events.clear()
        return events

    def count_drop(self, stamp_ns: int, reason: str, detail: str = '') -> None:
        """Count an input the caller rejected (e.g. a message that failed to decode)."""
        self.drops[reason] += 1
        self._events.append(DropEvent(stamp_ns, reason, detail))

    # ------------------------------------------------------------------------------------------
    # Inputs

    def set_intrinsics(self, intrinsics: CameraIntrinsics) -> list[Frame]:
        """Use a camera_info's intrinsics for the images from now on."""
        self._intrinsics = intrinsics
        self._have_camera_info = True
        return self._drain()

    def add_fix(self, fix: GnssFix) -> list[Frame]:
        """Add a GNSS fix (already validated by io.decode); returns the frames it completed."""
        if not self._accept_sample(self._fixes, fix.stamp_ns):
            return self._drain()
        if self._origin is None:
            self._origin = EnuFrame(fix.latitude_deg, fix.longitude_deg, fix.altitude_m)
        enu = self._origin.enu_from_geodetic(fix.latitude_deg, fix.longitude_deg,
                                             fix.altitude_m)[0]
        self._fixes.stamps.append(fix.stamp_ns)
        self._fixes.values.append((enu, self._sigma_of(fix)))
        return self._drain()

    def add_attitude(self, attitude: Attitude) -> list[Frame]:
        """Add an attitude (optical -> ENU); returns the frames it completed."""
        if not self._accept_sample(self._attitudes, attitude.stamp_ns):
            return self._drain()
        self._attitudes.stamps.append(attitude.stamp_ns)
        self._attitudes.values.append((quaternion_xyzw_from_matrix(attitude.enu_from_optical),))
        return self._drain()

    def add_image(self, stamp_ns: int, image: np.ndarray, encoding: str,
                  frame_id: str = 'thermal_optical') -> list[Frame]:
        """Add an image (as decoded by io.decode); returns the frames that became complete."""
        self.images_in += 1
        last = self._last_image_ns
        if encoding not in IMAGE_ENCODINGS:
            self.count_drop(stamp_ns, 'image_invalid', f'unsupported encoding {encoding!r}')
        elif last is not None and stamp_ns == last:
            self.count_drop(stamp_ns, 'image_duplicate', f'stamp {stamp_ns} ns seen before')
        elif last is not None and stamp_ns < last:
            self.count_drop(stamp_ns, 'image_out_of_order',
                            f'stamp {(last - stamp_ns) / 1e6:.1f} ms before the previous image')
        else:
            self._last_image_ns = stamp_ns
            self._advance_clock(stamp_ns)
            self._pending.append(_PendingImage(stamp_ns, image, encoding, frame_id))
            while len(self._pending) > self.config.max_pending_images:
                old = self._pending.popleft()
                self.count_drop(old.stamp_ns, self._missing_reason(old.stamp_ns),
                                f'waiting buffer full ({self.config.max_pending_images} images)')
        return self._drain()

    def flush(self) -> list[Frame]:
        """End of stream: emit what can be completed and drop the rest (counted)."""
        frames = self._drain()
        while self._pending:
            old = self._pending.popleft()
            if self._bracketed(old.stamp_ns):  # only its fit window is short
                frame = self._assemble(old)
                if frame is not None:
                    frames.append(frame)
                continue
            self.count_drop(old.stamp_ns, self._missing_reason(old.stamp_ns), 'end of stream')
        return frames

    # ------------------------------------------------------------------------------------------
    # Internals

    def _accept_sample(self, stream: _Stream, stamp_ns: int) -> bool:
        newest = stream.newest_ns
        if newest is not None and stamp_ns <= newest:
            reason = 'duplicate' if stamp_ns == newest else 'out_of_order'
            self.count_drop(stamp_ns, f'{stream.name}_{reason}',
                            f'{stream.name} stamp {stamp_ns} ns not after {newest} ns')
            return False
        self._advance_clock(stamp_ns)
        return True

    def _fitted_attitude(self, stamp_ns: int, slerped: np.ndarray) -> np.ndarray:
        """The attitude (optical -> ENU) at ``stamp_ns``: a quadratic in time fitted to the
        samples within the fit window, as rotation vectors from ``slerped`` (the slerp of the
        two around the stamp), evaluated at the stamp; ``slerped`` itself when the window is
        off or holds fewer than 2 samples on a side."""
        if self._fit_ns <= 0:
            return slerped
        stamps = self._attitudes.stamps
        lo = bisect.bisect_left(stamps, stamp_ns - self._fit_ns)
        hi = bisect.bisect_right(stamps, stamp_ns + self._fit_ns)
        mid = bisect.bisect_left(stamps, stamp_ns)
        if mid - lo < 2 or hi - mid < 2:
            return slerped
        dt = (np.array(stamps[lo:hi], dtype=np.int64) - stamp_ns) / self._fit_ns
        vecs = np.array([rotation_vector(slerped.T @ matrix_from_quaternion_xyzw(v[0]))
                         for v in self._attitudes.values[lo:hi]])
        design = np.stack([np.ones_like(dt), dt, dt * dt], axis=1)
        at_stamp = np.linalg.lstsq(design, vecs, rcond=None)[0][0]
        return slerped @ rotation_from_vector(at_stamp)

    def _advance_clock(self, stamp_ns: int) -> None:
        if self._newest_ns is None or stamp_ns > self._newest_ns:
            self._newest_ns = stamp_ns

    def _sigma_of(self, fix: GnssFix) -> np.ndarray:
        c = self.config
        cov = fix.position_covariance_m2
        if c.use_fix_covariance and cov is not None:
            return np.sqrt(np.diag(cov))
        return np.array([c.position_sigma_m, c.position_sigma_m, c.position_sigma_up_m])

    def _missing_reason(self, stamp_ns: int) -> str:
        if not self._fixes.covers(stamp_ns):
            return 'gnss_missing'
        if not self._attitudes.covers(stamp_ns):
            return 'attitude_missing'
        return 'camera_info_missing'

    def _bracketed(self, stamp_ns: int) -> bool:
        return (self._fixes.covers(stamp_ns) and self._attitudes.covers(stamp_ns)
                and (self._have_camera_info or not self.config.require_camera_info))

    def _ready(self, stamp_ns: int) -> bool:
        return self._bracketed(stamp_ns) and self._attitudes.covers(stamp_ns + self._fit_ns)

    def _drain(self) -> list[Frame]:
        frames: list[Frame] = []
        while self._pending:
            head = self._pending[0]
            waited = self._newest_ns is not None and \
                self._newest_ns - head.stamp_ns > self._max_wait_ns
            if self._ready(head.stamp_ns) or (waited and self._bracketed(head.stamp_ns)):
                self._pending.popleft()
                frame = self._assemble(head)
                if frame is not None:
                    frames.append(frame)
            elif waited:
                self._pending.popleft()
                self.count_drop(head.stamp_ns, self._missing_reason(head.stamp_ns),
                                f'not complete {self.config.max_wait_s} s after the image')
            else:
                break
        oldest = self._pending[0].stamp_ns if self._pending else self._last_image_ns
        if oldest is not None:
            self._fixes.prune(oldest)
            self._attitudes.prune(oldest - self._fit_ns)
        return frames

    def _assemble(self, img: _PendingImage) -> Frame | None:
        intr = self._intrinsics
        h, w = img.image.shape[:2]
        if (w, h) != (intr.width_px, intr.height_px):
            self.count_drop(img.stamp_ns, 'image_size_mismatch',
                            f'image {w}x{h} px, camera {intr.width_px}x{intr.height_px} px')
            return None
        fix_bracket = self._fixes.bracket(img.stamp_ns)
        if isinstance(fix_bracket, str):
            self.count_drop(img.stamp_ns, 'gnss_out_of_tolerance', fix_bracket)
            return None
        att_bracket = self._attitudes.bracket(img.stamp_ns)
        if isinstance(att_bracket, str):
            self.count_drop(img.stamp_ns, 'attitude_out_of_tolerance', att_bracket)
            return None
        i, j, t = fix_bracket
        (p_i, s_i), (p_j, s_j) = self._fixes.values[i], self._fixes.values[j]
        position = (1.0 - t) * p_i + t * p_j
        # The larger of the two sigmas: interpolation does not make the fix more certain.
        sigma = np.maximum(s_i, s_j)
        i, j, t = att_bracket
        q = slerp_xyzw(self._attitudes.values[i][0], self._attitudes.values[j][0], t)
        rotation = self._fitted_attitude(img.stamp_ns, matrix_from_quaternion_xyzw(q))
        prior = PosePrior(pose=CameraPose(position, rotation),
                          position_sigma_m=sigma,
                          attitude_sigma_deg=self.config.attitude_sigma_deg)
        self.frames_out += 1
        return Frame(stamp_ns=img.stamp_ns, image=img.image, encoding=img.encoding,
                     intrinsics=intr, prior=prior, frame_id=img.frame_id)
