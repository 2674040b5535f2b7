"""Camera model, collinearity, ground footprints and frames (WGS84 <-> local ENU).

Conventions used everywhere in the package:

* World frame: a local East-North-Up (ENU) frame in metres, tangent at an origin given in WGS84
  (latitude, longitude, ellipsoidal height). Over a survey of a few kilometres the tangent frames
  at the cameras differ from the origin's by less than 0.02 deg; that difference is ignored.
* Camera frame: REP-103 optical frame (x right, y down, z forward along the optical axis).
* ``enu_from_optical`` (3x3) rotates optical-frame vectors into ENU; ``position_enu_m`` (3,) is the
  projection centre. A world point X projects as ``x_cam = enu_from_optical.T @ (X - position)``.
* Pixels: OpenCV convention, pixel centres at integer coordinates, u right, v down; the image's
  outer border runs from -0.5 to width - 0.5.
* Quaternions are (x, y, z, w), as in ROS messages.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .errors import ConfigError, GeometryError

# DJI Zenmuse H20T thermal camera (the paper, section 3.1): 640x512, 13.5 mm, 12.2873 um pixels.
H20T_WIDTH_PX = 640
H20T_HEIGHT_PX = 512
H20T_FOCAL_LENGTH_MM = 13.5
H20T_PIXEL_PITCH_UM = 12.2873


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics with OpenCV (plumb_bob) distortion coefficients (k1, k2, p1, p2[, k3]).

    The distortion coefficients are carried from camera_info to the exports; the simulator renders
    undistorted images (all zeros).
    """

    width_px: int = H20T_WIDTH_PX
    height_px: int = H20T_HEIGHT_PX
    fx_px: float = H20T_FOCAL_LENGTH_MM / (H20T_PIXEL_PITCH_UM * 1e-3)
    fy_px: float = H20T_FOCAL_LENGTH_MM / (H20T_PIXEL_PITCH_UM * 1e-3)
    cx_px: float = (H20T_WIDTH_PX - 1) / 2.0
    cy_px: float = (H20T_HEIGHT_PX - 1) / 2.0
    distortion: tuple[float, ...] = field(default=())

    def __post_init__(self) -> None:
        if self.width_px <= 0 or self.height_px <= 0:
            msg = f'image size must be positive, got {self.width_px}x{self.height_px}'
            raise ConfigError(msg)
        if not (self.fx_px > 0 and self.fy_px > 0):
            msg = f'focal lengths must be positive, got fx={self.fx_px}, fy={self.fy_px}'
            raise ConfigError(msg)

    @classmethod
    def from_sensor(cls, *, focal_length_mm: float = H20T_FOCAL_LENGTH_MM,
                    pixel_pitch_um: float = H20T_PIXEL_PITCH_UM, width_px: int = H20T_WIDTH_PX,
                    height_px: int = H20T_HEIGHT_PX) -> CameraIntrinsics:
        """Intrinsics of an ideal sensor with the principal point at the image centre."""
        f_px = focal_length_mm / (pixel_pitch_um * 1e-3)
        return cls(width_px=width_px, height_px=height_px, fx_px=f_px, fy_px=f_px,
                   cx_px=(width_px - 1) / 2.0, cy_px=(height_px - 1) / 2.0)

    @property
    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix K, float64."""
        return np.array([[self.fx_px, 0.0, self.cx_px],
                         [0.0, self.fy_px, self.cy_px],
                         [0.0, 0.0, 1.0]])

    def corners_px(self) -> np.ndarray:
        """The image's outer corners (4, 2) float64, clockwise from top-left."""
        w, h = self.width_px - 0.5, self.height_px - 0.5
        return np.array([[-0.5, -0.5], [w, -0.5], [w, h], [-0.5, h]])

    def contains(self, uv_px: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        """Mask (N,) of pixels (N, 2) inside the image, at least ``margin_px`` from its edge."""
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        return ((uv[:, 0] >= -0.5 + margin_px) & (uv[:, 0] <= self.width_px - 0.5 - margin_px)
                & (uv[:, 1] >= -0.5 + margin_px) & (uv[:, 1] <= self.height_px - 0.5 - margin_px))


@dataclass(frozen=True)
class CameraPose:
    """A camera's exterior orientation in the ENU world frame."""

    position_enu_m: np.ndarray
    enu_from_optical: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, 'position_enu_m',
                           np.asarray(self.position_enu_m, dtype=np.float64).reshape(3))
        object.__setattr__(self, 'enu_from_optical',
                           np.asarray(self.enu_from_optical, dtype=np.float64).reshape(3, 3))

    def to_optical(self, points_enu_m: np.ndarray) -> np.ndarray:
        """World points (N, 3) expressed in the optical frame (N, 3)."""
        pts = np.asarray(points_enu_m, dtype=np.float64).reshape(-1, 3)
        return (pts - self.position_enu_m) @ self.enu_from_optical

    def project(self, points_enu_m: np.ndarray,
                intrinsics: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
        """Collinearity equations: pixels (N, 2) and depths along the optical axis (N,) in metres.

        Points behind the camera (depth <= 0) get NaN pixels.
        """
        x_cam = self.to_optical(points_enu_m)
        depth = x_cam[:, 2]
        with np.errstate(divide='ignore', invalid='ignore'):
            u = intrinsics.fx_px * x_cam[:, 0] / depth + intrinsics.cx_px
            v = intrinsics.fy_px * x_cam[:, 1] / depth + intrinsics.cy_px
        uv = np.stack([u, v], axis=1)
        uv[depth <= 0] = np.nan
        return uv, depth

    def rays_enu(self, uv_px: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
        """Unit viewing directions (N, 3) in ENU of pixels (N, 2)."""
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        d_cam = np.stack([(uv[:, 0] - intrinsics.cx_px) / intrinsics.fx_px,
                          (uv[:, 1] - intrinsics.cy_px) / intrinsics.fy_px,
                          np.ones(len(uv))], axis=1)
        d = d_cam @ self.enu_from_optical.T
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def yaw_deg(self) -> float:
        """Heading of the image's up direction (-v), degrees clockwise from north in [0, 360)."""
        up_enu = -self.enu_from_optical[:, 1]
        return math.degrees(math.atan2(up_enu[0], up_enu[1])) % 360.0


def intersect_plane(pose: CameraPose, intrinsics: CameraIntrinsics, uv_px: np.ndarray,
                    height_m: float) -> np.ndarray:
    """Inverse collinearity: ENU points (N, 3) where the pixels' rays meet the plane up = height_m.

    Rays that are parallel to the plane or meet it behind the camera give NaN rows.
    """
    d = pose.rays_enu(uv_px, intrinsics)
    with np.errstate(divide='ignore', invalid='ignore'):
        t = (height_m - pose.position_enu_m[2]) / d[:, 2]
    t[~(t > 0)] = np.nan
    return pose.position_enu_m + t[:, None] * d


def footprint_en(pose: CameraPose, intrinsics: CameraIntrinsics, height_m: float) -> np.ndarray:
    """Ground footprint (4, 2) east/north of the image corners on the plane up = height_m.

    This is the paper's coverage range (2.3.1, equations 1-2): the corners projected with the
    collinearity equations at the mean ground height. Raises GeometryError when a corner ray
    misses the plane (camera looking above the horizon).
    """
    pts = intersect_plane(pose, intrinsics, intrinsics.corners_px(), height_m)
    if np.isnan(pts).any():
        msg = 'image corner rays do not all reach the ground plane'
        raise GeometryError(msg)
    return pts[:, :2]


def polygon_area(poly: np.ndarray) -> float:
    """Unsigned area of a simple polygon (N, 2)."""
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _ccw(poly: np.ndarray) -> np.ndarray:
    x, y = poly[:, 0], poly[:, 1]
    signed = float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    return poly if signed >= 0 else poly[::-1]


def convex_intersection(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Intersection polygon (K, 2) of two convex polygons (Sutherland-Hodgman clipping)."""
    out = _ccw(np.asarray(a, dtype=np.float64))
    clip = _ccw(np.asarray(b, dtype=np.float64))
    for i in range(len(clip)):
        if len(out) == 0:
            break
        p, q = clip[i], clip[(i + 1) % len(clip)]
        edge = q - p
        side = edge[0] * (out[:, 1] - p[1]) - edge[1] * (out[:, 0] - p[0])
        new = []
        for k in range(len(out)):
            cur, nxt = out[k], out[(k + 1) % len(out)]
            s_cur, s_nxt = side[k], side[(k + 1) % len(out)]
            if s_cur >= 0:
                new.append(cur)
            if (s_cur >= 0) != (s_nxt >= 0):
                t = s_cur / (s_cur - s_nxt)
                new.append(cur + t * (nxt - cur))
        out = np.array(new).reshape(-1, 2)
    return out


def footprint_overlap(footprint_a: np.ndarray, footprint_b: np.ndarray) -> float:
    """The paper's overlapping degree: shared area over each footprint's area, the smaller ratio.

    Both images must reach delta_3 relative to their own coverage (2.3.1), so the pair's degree is
    intersection / max(area_a, area_b), in [0, 1].
    """
    inter = convex_intersection(footprint_a, footprint_b)
    if len(inter) < 3:
        return 0.0
    denom = max(polygon_area(footprint_a), polygon_area(footprint_b))
    return polygon_area(inter) / denom if denom > 0 else 0.0


def plane_homography(pose_a: CameraPose, pose_b: CameraPose, intrinsics_a: CameraIntrinsics,
                     intrinsics_b: CameraIntrinsics, height_m: float) -> np.ndarray:
    """Homography (3, 3) mapping pixels of image a to image b through the plane up = height_m."""
    n = np.array([0.0, 0.0, 1.0])
    # Plane in camera a's frame: n_a . x = d_a, with x = R_a^T (X - C_a).
    r_a, r_b = pose_a.enu_from_optical, pose_b.enu_from_optical
    n_a = r_a.T @ n
    d_a = height_m - pose_a.position_enu_m[2]
    if abs(d_a) < 1e-9:
        msg = 'camera a lies on the homography plane'
        raise GeometryError(msg)
    r_ba = r_b.T @ r_a
    t_ba = r_b.T @ (pose_a.position_enu_m - pose_b.position_enu_m)
    k_a_inv = np.linalg.inv(intrinsics_a.matrix)
    h = intrinsics_b.matrix @ (r_ba + np.outer(t_ba, n_a) / d_a) @ k_a_inv
    return h / h[2, 2]


def apply_homography(h: np.ndarray, uv_px: np.ndarray) -> np.ndarray:
    """Map pixels (N, 2) with a homography (3, 3); points at infinity give NaN."""
    uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
    p = uv @ h[:, :2].T + h[:, 2]
    with np.errstate(divide='ignore', invalid='ignore'):
        return p[:, :2] / p[:, 2:3]


# ----------------------------------------------------------------------------------------------
# Rotations


def matrix_from_quaternion_xyzw(q_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a quaternion (x, y, z, w); normalises it first."""
    x, y, z, w = np.asarray(q_xyzw, dtype=np.float64).reshape(4)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not np.isfinite(n) or n < 1e-12:
        msg = f'quaternion {q_xyzw} has no direction'
        raise GeometryError(msg)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def quaternion_xyzw_from_matrix(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) with w >= 0 of a rotation matrix (3, 3)."""
    m = np.asarray(r, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def rotation_angle_deg(r_a: np.ndarray, r_b: np.ndarray) -> float:
    """Angle of the rotation r_a^T r_b, degrees in [0, 180]."""
    return math.degrees(_skew_half_and_angle(np.asarray(r_a).T @ np.asarray(r_b))[1])


def _skew_half_and_angle(r: np.ndarray) -> tuple[np.ndarray, float]:
    """Of a rotation matrix: half its skew part (axis times the angle's sine) and its angle
    (rad, [0, pi]). atan2 of sine and cosine stays accurate for tiny angles, where
    acos(trace) loses digits."""
    r = np.asarray(r, dtype=np.float64)
    v = 0.5 * np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return v, math.atan2(float(np.linalg.norm(v)), 0.5 * (np.trace(r) - 1.0))


def axis_angle_matrix(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Rotation matrix (3, 3) about a unit axis by an angle (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle_rad) * k + (1 - math.cos(angle_rad)) * (k @ k)


def rotation_vector(r: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) of a rotation matrix (axis times angle, rad; angles below pi)."""
    v, angle = _skew_half_and_angle(r)
    sin = float(np.linalg.norm(v))
    return v * (angle / sin) if sin > 1e-12 else v


def rotation_from_vector(v: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a rotation vector (axis times angle, rad)."""
    v = np.asarray(v, dtype=np.float64)
    angle = float(np.linalg.norm(v))
    return axis_angle_matrix(v, angle) if angle > 1e-12 else np.eye(3)


# Optical axes (x right, y down, z forward) expressed in a forward-right-down body frame.
_FRD_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
# NED -> ENU swaps north/east and flips down.
_ENU_FROM_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def enu_from_optical_dji(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """Camera rotation from DJI-style gimbal angles (aerospace Z-Y-X in NED).

    yaw: clockwise from north; pitch: 0 = horizontal, -90 = nadir; roll: right side down positive.
    At pitch -90 and yaw psi the image's up direction (-v) points along heading psi.
    """
    ned_from_frd = _rz(math.radians(yaw_deg)) @ _ry(math.radians(pitch_deg)) \
        @ _rx(math.radians(roll_deg))
    return _ENU_FROM_NED @ ned_from_frd @ _FRD_FROM_OPTICAL


def dji_angles_from_enu_from_optical(enu_from_optical: np.ndarray) -> tuple[float, float, float]:
    """Inverse of :func:`enu_from_optical_dji`: (roll_deg, pitch_deg, yaw_deg), yaw in [0, 360).

    The Z-Y-X decomposition is unique except at pitch exactly +-90 deg, where roll is set to 0.
    """
    ned_from_frd = _ENU_FROM_NED.T @ np.asarray(enu_from_optical) @ _FRD_FROM_OPTICAL.T
    pitch = math.asin(max(-1.0, min(1.0, -ned_from_frd[2, 0])))
    if abs(math.cos(pitch)) > 1e-6:
        roll = math.atan2(ned_from_frd[2, 1], ned_from_frd[2, 2])
        yaw = math.atan2(ned_from_frd[1, 0], ned_from_frd[0, 0])
    else:  # gimbal lock: pitch exactly +-90, put everything in yaw
        roll = 0.0
        yaw = math.atan2(-ned_from_frd[0, 1], ned_from_frd[1, 1])
    return math.degrees(roll), math.degrees(pitch), math.degrees(yaw) % 360.0


# ----------------------------------------------------------------------------------------------
# WGS84 <-> local ENU


@dataclass(frozen=True)
class EnuFrame:
    """Local ENU frame tangent to the WGS84 ellipsoid at an origin (deg, ellipsoidal metres)."""

    latitude_deg: float
    longitude_deg: float
    altitude_m: float

    def __post_init__(self) -> None:
        if not (-90.0 <= self.latitude_deg <= 90.0) or not (-180.0 <= self.longitude_deg <= 360.0):
            msg = f'ENU origin out of range: lat {self.latitude_deg}, lon {self.longitude_deg}'
            raise ConfigError(msg)
        if not np.isfinite(self.altitude_m):
            msg = f'ENU origin altitude must be finite, got {self.altitude_m}'
            raise ConfigError(msg)

    def enu_from_geodetic(self, latitude_deg, longitude_deg, altitude_m) -> np.ndarray:
        """ENU coordinates (N, 3) in metres of geodetic points (scalars or arrays of N)."""
        import pymap3d

        e, n, u = pymap3d.geodetic2enu(np.asarray(latitude_deg, dtype=np.float64),
                                       np.asarray(longitude_deg, dtype=np.float64),
                                       np.asarray(altitude_m, dtype=np.float64),
                                       self.latitude_deg, self.longitude_deg, self.altitude_m)
        return np.stack([np.atleast_1d(e), np.atleast_1d(n), np.atleast_1d(u)], axis=1)

    def geodetic_from_enu(self, enu_m: np.ndarray) -> np.ndarray:
        """Geodetic (N, 3): latitude_deg, longitude_deg, ellipsoidal altitude_m of ENU (N, 3)."""
        import pymap3d

        p = np.asarray(enu_m, dtype=np.float64).reshape(-1, 3)
        lat, lon, alt = pymap3d.enu2geodetic(p[:, 0], p[:, 1], p[:, 2], self.latitude_deg,
                                             self.longitude_deg, self.altitude_m)
        return np.stack([np.atleast_1d(lat), np.atleast_1d(lon), np.atleast_1d(alt)], axis=1)
