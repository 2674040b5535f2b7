"""Data that flows between the stages. Frozen where it is a value; stats are filled as stages run.

Timestamps are integer nanoseconds (the image's header stamp, exactly as in the bag). Positions are
in the local ENU world frame in metres, rotations are ``enu_from_optical`` (see ``geometry``).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from .geometry import CameraIntrinsics, CameraPose

#: Image encodings the pipeline accepts (sensor_msgs/Image names).
IMAGE_ENCODINGS = ('rgb8', 'bgr8', 'mono8', 'mono16', '32FC1')


@dataclass(frozen=True)
class GnssFix:
    """A GNSS fix (NavSatFix). Altitude is ellipsoidal; covariance is ENU in m^2 (REP-145)."""

    stamp_ns: int
    latitude_deg: float
    longitude_deg: float
    altitude_m: float
    position_covariance_m2: np.ndarray | None = None  # (3, 3) or None when unknown


@dataclass(frozen=True)
class Attitude:
    """Camera attitude measurement: rotation of optical-frame vectors into ENU."""

    stamp_ns: int
    enu_from_optical: np.ndarray  # (3, 3)


@dataclass(frozen=True)
class PosePrior:
    """The GNSS/attitude prior of one image, interpolated to its stamp, in the ENU world frame."""

    pose: CameraPose
    position_sigma_m: np.ndarray  # (3,) one-sigma east, north, up
    attitude_sigma_deg: float


@dataclass(frozen=True)
class Frame:
    """One thermal image with its prior: the pipeline's input.

    ``image`` is (H, W, 3) uint8 for rgb8/bgr8, (H, W) uint8 for mono8, (H, W) uint16 for mono16
    and (H, W) float32 in deg C for 32FC1.
    """

    stamp_ns: int
    image: np.ndarray
    encoding: str
    intrinsics: CameraIntrinsics
    prior: PosePrior
    frame_id: str = 'thermal_optical'


class TieKind(enum.IntEnum):
    """What a tie point is (the values of pv_thermal_msgs/TiePoint KIND_*)."""

    POINT = 0
    LINE_START = 1
    LINE_END = 2


@dataclass(frozen=True, slots=True)
class Observation:
    """One observation of a track: image stamp and pixel (OpenCV convention).

    ``line_angle_rad``: for a line endpoint, the direction of its segment in this image (rad,
    from +u toward +v, in [0, pi)), the adjustment's axes for the endpoint's error along and
    across the segment; NaN for a point, or when unknown."""

    stamp_ns: int
    u_px: float
    v_px: float
    line_angle_rad: float = math.nan


@dataclass(frozen=True)
class TiePoint:
    """A track with its adjusted position (None until triangulated)."""

    track_id: int
    kind: TieKind
    observations: tuple[Observation, ...]
    position_enu_m: np.ndarray | None = None  # (3,)
    reprojection_rms_px: float = float('nan')


@dataclass(frozen=True)
class CameraEstimate:
    """An image's pose estimate. ``aligned`` is False when it only has its prior."""

    stamp_ns: int
    pose: CameraPose
    aligned: bool


@dataclass
class NeighbourStats:
    """Matching statistics of one image against one neighbour (pv_thermal_msgs/NeighbourStats)."""

    neighbour_stamp_ns: int
    footprint_overlap: float
    matched: bool
    candidate_line_matches: int = 0
    candidate_point_matches: int = 0
    accepted_line_matches: int = 0
    accepted_point_matches: int = 0


@dataclass
class FrameStats:
    """Per-image counts and timings (pv_thermal_msgs/FrameStats); stages add to it as they run."""

    stamp_ns: int
    pv_blocks: int = 0
    background_blocks: int = 0
    lines_detected: int = 0
    points_detected: int = 0
    neighbours: list[NeighbourStats] = field(default_factory=list)
    candidate_matches: int = 0
    rejected_length: int = 0
    rejected_slope: int = 0
    rejected_coordinate_difference: int = 0
    rejected_footprint_overlap: int = 0
    rejected_reprojection: int = 0
    rejected_post_adjustment: int = 0
    tie_observations: int = 0
    strip_end_turn: bool = False
    aligned: bool = False
    time_blocks_ms: float = 0.0
    time_lines_ms: float = 0.0
    time_points_ms: float = 0.0
    time_matching_ms: float = 0.0
    time_criteria_ms: float = 0.0
    time_smoother_ms: float = 0.0
    time_total_ms: float = 0.0
    queue_length: int = 0
    dropped_frames: int = 0
    error: str = ''  # non-empty when the frame failed and was counted, not processed


@dataclass(frozen=True)
class FrameResult:
    """What processing one image produced: its stats, the tie points it created or updated and
    the camera estimates the smoother changed (including this image's)."""

    stamp_ns: int
    stats: FrameStats
    tie_points: tuple[TiePoint, ...]
    cameras: tuple[CameraEstimate, ...]


@dataclass(frozen=True)
class SurveyResult:
    """The final product after the global refinement: every camera and every tie point."""

    cameras: tuple[CameraEstimate, ...]
    tie_points: tuple[TiePoint, ...]
    frame_stats: tuple[FrameStats, ...]
