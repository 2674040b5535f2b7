"""Duck-typed conversion of decoded ROS messages into core types.

The functions read only field names, so they accept rclpy messages, rosbags-decoded dataclasses and
mcap_ros2-decoded objects alike (all three follow the .msg field names). Nothing here imports rclpy
or a ROS message package. Every malformed input raises :class:`InputError` with a message naming
the message type and what is wrong; callers count it and go on.

Supported inputs:

* ``sensor_msgs/Image`` (rgb8, bgr8, mono8, mono16, 32FC1) and ``sensor_msgs/CompressedImage``
  -> (ndarray, encoding), see :func:`image_from_msg` / :func:`image_from_compressed_msg`;
* ``sensor_msgs/NavSatFix`` -> :class:`GnssFix`;
* ``geometry_msgs/QuaternionStamped`` (optical frame -> ENU) -> :class:`Attitude`;
* ``geometry_msgs/Vector3Stamped`` with DJI gimbal angles in degrees -> :class:`Attitude`;
* ``sensor_msgs/CameraInfo`` -> :class:`CameraIntrinsics`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..core.errors import ConfigError, GeometryError, InputError
from ..core.geometry import CameraIntrinsics, enu_from_optical_dji, matrix_from_quaternion_xyzw
from ..core.types import IMAGE_ENCODINGS, Attitude, GnssFix

# sensor_msgs/NavSatStatus.STATUS_NO_FIX
NAVSAT_STATUS_NO_FIX = -1
# sensor_msgs/NavSatFix.COVARIANCE_TYPE_*: 0 unknown, 1 approximated, 2 diagonal known, 3 known.
NAVSAT_COVARIANCE_TYPES_KNOWN = (1, 2, 3)
NAVSAT_COVARIANCE_TYPE_DIAGONAL_KNOWN = 2

# Bytes per pixel, numpy dtype and channel count of each supported raw encoding.
_ENCODINGS: dict[str, tuple[np.dtype, int]] = {
    'rgb8': (np.dtype(np.uint8), 3),
    'bgr8': (np.dtype(np.uint8), 3),
    'mono8': (np.dtype(np.uint8), 1),
    'mono16': (np.dtype(np.uint16), 1),
    '32FC1': (np.dtype(np.float32), 1),
}
# Images larger than this are certainly not thermal frames and would only exhaust memory.
_MAX_SIDE_PX = 16384
# A quaternion whose norm is this far from 1 is not a rotation that was meant (garbage in).
_QUATERNION_NORM_TOLERANCE = 1e-2


def _field(msg: Any, name: str, kind: str) -> Any:
    try:
        return getattr(msg, name)
    except AttributeError:
        msg_text = f'{kind}: message has no field {name!r} (got {type(msg).__name__})'
        raise InputError(msg_text) from None


def stamp_ns(stamp: Any) -> int:
    """Integer nanoseconds of a builtin_interfaces/Time (``sec``, ``nanosec``)."""
    sec = _field(stamp, 'sec', 'Time')
    nanosec = _field(stamp, 'nanosec', 'Time')
    try:
        sec_i, nanosec_i = int(sec), int(nanosec)
    except (TypeError, ValueError):
        msg = f'Time: sec/nanosec must be integers, got {sec!r}/{nanosec!r}'
        raise InputError(msg) from None
    if not 0 <= nanosec_i < 1_000_000_000:
        msg = f'Time: nanosec must be in [0, 1e9), got {nanosec_i}'
        raise InputError(msg)
    return sec_i * 1_000_000_000 + nanosec_i


def header_stamp_ns(msg: Any, kind: str = 'message') -> int:
    """The header stamp of a stamped message, integer nanoseconds."""
    return stamp_ns(_field(_field(msg, 'header', kind), 'stamp', kind))


def header_frame_id(msg: Any) -> str:
    """The header frame_id of a stamped message ('' when absent)."""
    header = getattr(msg, 'header', None)
    return str(getattr(header, 'frame_id', '') or '')


def _as_bytes_view(data: Any, kind: str) -> np.ndarray:
    """A flat uint8 view of a message's byte payload (bytes, array.array, ndarray, list)."""
    if isinstance(data, np.ndarray):
        return np.ascontiguousarray(data).reshape(-1).view(np.uint8)
    try:
        return np.frombuffer(memoryview(data).cast('B'), dtype=np.uint8)
    except TypeError:
        pass
    try:
        return np.asarray(data, dtype=np.uint8).reshape(-1)
    except (TypeError, ValueError):
        msg = f'{kind}: data is not a byte sequence (got {type(data).__name__})'
        raise InputError(msg) from None


def image_from_msg(msg: Any) -> tuple[np.ndarray, str]:
    """sensor_msgs/Image -> (image, encoding).

    Returns (H, W, 3) uint8 for rgb8/bgr8 (channel order as encoded), (H, W) uint8 for mono8,
    (H, W) uint16 for mono16 and (H, W) float32 for 32FC1, native byte order, C-contiguous and
    owning its memory (the message buffer may be reused). Rows may be padded (``step`` larger than
    width x bytes per pixel); the data must hold exactly ``step * height`` bytes.
    """
    kind = 'Image'
    encoding = str(_field(msg, 'encoding', kind))
    if encoding not in _ENCODINGS:
        msg_text = (f'{kind}: unsupported encoding {encoding!r} '
                    f'(supported: {", ".join(IMAGE_ENCODINGS)})')
        raise InputError(msg_text)
    dtype, channels = _ENCODINGS[encoding]
    height, width, step = (int(_field(msg, n, kind)) for n in ('height', 'width', 'step'))
    if not (0 < width <= _MAX_SIDE_PX and 0 < height <= _MAX_SIDE_PX):
        msg_text = f'{kind}: image size {width}x{height} out of range (1..{_MAX_SIDE_PX} px)'
        raise InputError(msg_text)
    row_bytes = width * channels * dtype.itemsize
    if step < row_bytes:
        msg_text = (f'{kind}: step {step} is smaller than width x bytes per pixel = {row_bytes} '
                    f'({width} px, {encoding})')
        raise InputError(msg_text)
    data = _as_bytes_view(_field(msg, 'data', kind), kind)
    if data.size != step * height:
        msg_text = (f'{kind}: data has {data.size} bytes, expected step x height = '
                    f'{step} x {height} = {step * height}')
        raise InputError(msg_text)
    rows = data.reshape(height, step)[:, :row_bytes]
    big_endian = bool(getattr(msg, 'is_bigendian', False))
    wire = dtype.newbyteorder('>' if big_endian else '<') if dtype.itemsize > 1 else dtype
    image = np.ascontiguousarray(rows).view(wire).astype(dtype.newbyteorder('='), copy=True)
    shape = (height, width, channels) if channels > 1 else (height, width)
    image = image.reshape(shape)
    if encoding == '32FC1' and not np.isfinite(image).any():
        msg_text = f'{kind}: 32FC1 image has no finite pixel'
        raise InputError(msg_text)
    return image, encoding


def image_from_compressed_msg(msg: Any) -> tuple[np.ndarray, str]:
    """sensor_msgs/CompressedImage (JPEG/PNG via cv2.imdecode) -> (image, encoding).

    Colour images decode as bgr8 unless the image_transport format string says the original was
    rgb8 (``"rgb8; jpeg compressed bgr8"``), in which case they are returned as rgb8. 8-bit grey
    gives mono8, 16-bit grey (PNG) mono16. An alpha channel is dropped.
    """
    import cv2

    kind = 'CompressedImage'
    fmt = str(_field(msg, 'format', kind)).strip().lower()
    data = _as_bytes_view(_field(msg, 'data', kind), kind)
    if data.size == 0:
        msg_text = f'{kind}: empty data (format {fmt!r})'
        raise InputError(msg_text)
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if image is None:
        msg_text = f'{kind}: cannot decode {data.size} bytes as an image (format {fmt!r})'
        raise InputError(msg_text)
    if image.ndim == 3 and image.shape[2] == 4:
        image = image[:, :, :3]
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 2 and image.dtype == np.uint8:
        return np.ascontiguousarray(image), 'mono8'
    if image.ndim == 2 and image.dtype == np.uint16:
        return np.ascontiguousarray(image), 'mono16'
    if image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.uint8:
        if fmt.startswith('rgb8'):
            return np.ascontiguousarray(image[:, :, ::-1]), 'rgb8'
        return np.ascontiguousarray(image), 'bgr8'
    msg_text = (f'{kind}: decoded image of shape {image.shape} and dtype {image.dtype} has no '
                f'supported encoding')
    raise InputError(msg_text)


def _finite(values: Any, what: str, kind: str) -> np.ndarray:
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        msg = f'{kind}: {what} is not numeric (got {values!r})'
        raise InputError(msg) from None
    if not np.isfinite(arr).all():
        msg = f'{kind}: {what} is not finite ({arr.tolist()})'
        raise InputError(msg)
    return arr


def gnss_fix_from_msg(msg: Any) -> GnssFix:
    """sensor_msgs/NavSatFix -> GnssFix (ellipsoidal altitude, ENU covariance in m^2).

    Rejected (InputError): status STATUS_NO_FIX, a NaN/inf latitude, longitude or altitude, or
    coordinates out of range. The covariance is None when its type is unknown (0) or not a valid
    type, or when it is not finite or not positive semi-definite on the diagonal.
    """
    kind = 'NavSatFix'
    stamp = header_stamp_ns(msg, kind)
    status = getattr(_field(msg, 'status', kind), 'status', None)
    if status is None:
        msg_text = f'{kind}: status has no field "status"'
        raise InputError(msg_text)
    if int(status) <= NAVSAT_STATUS_NO_FIX:
        msg_text = f'{kind}: status {int(status)} is STATUS_NO_FIX (stamp {stamp} ns)'
        raise InputError(msg_text)
    lat, lon, alt = _finite([_field(msg, n, kind) for n in ('latitude', 'longitude', 'altitude')],
                            'latitude/longitude/altitude', kind)
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 360.0):
        msg_text = f'{kind}: latitude {lat} / longitude {lon} out of range'
        raise InputError(msg_text)
    cov = None
    cov_type = int(getattr(msg, 'position_covariance_type', 0))
    if cov_type in NAVSAT_COVARIANCE_TYPES_KNOWN:
        raw = np.asarray(_field(msg, 'position_covariance', kind), dtype=np.float64).reshape(-1)
        if raw.size == 9 and np.isfinite(raw).all():
            m = raw.reshape(3, 3)
            if cov_type == NAVSAT_COVARIANCE_TYPE_DIAGONAL_KNOWN:
                m = np.diag(np.diag(m))
            if (np.diag(m) > 0).all():
                cov = 0.5 * (m + m.T)
    return GnssFix(stamp_ns=stamp, latitude_deg=float(lat), longitude_deg=float(lon),
                   altitude_m=float(alt), position_covariance_m2=cov)


def attitude_from_quaternion_msg(msg: Any) -> Attitude:
    """geometry_msgs/QuaternionStamped (the optical frame's orientation in ENU) -> Attitude.

    The quaternion (x, y, z, w) rotates optical-frame vectors into ENU. It must be finite and of
    unit norm within 1e-2 (it is renormalised).
    """
    kind = 'QuaternionStamped'
    stamp = header_stamp_ns(msg, kind)
    q_msg = _field(msg, 'quaternion', kind)
    q = _finite([_field(q_msg, n, kind) for n in ('x', 'y', 'z', 'w')], 'quaternion', kind)
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > _QUATERNION_NORM_TOLERANCE:
        msg_text = f'{kind}: quaternion norm {norm:.4f} is not 1 (stamp {stamp} ns)'
        raise InputError(msg_text)
    try:
        r = matrix_from_quaternion_xyzw(q)
    except GeometryError as exc:
        raise InputError(f'{kind}: {exc}') from None
    return Attitude(stamp_ns=stamp, enu_from_optical=r)


def attitude_from_dji_angles_msg(msg: Any) -> Attitude:
    """geometry_msgs/Vector3Stamped of DJI gimbal angles in degrees -> Attitude.

    ``vector.x`` = roll, ``vector.y`` = pitch (0 horizontal, -90 nadir), ``vector.z`` = yaw
    (clockwise from north), converted with :func:`enu_from_optical_dji`.
    """
    kind = 'Vector3Stamped'
    stamp = header_stamp_ns(msg, kind)
    v = _field(msg, 'vector', kind)
    roll, pitch, yaw = _finite([_field(v, n, kind) for n in ('x', 'y', 'z')],
                               'gimbal roll/pitch/yaw', kind)
    if not (-180.0 <= roll <= 180.0 and -180.0 <= pitch <= 180.0 and -360.0 <= yaw <= 360.0):
        msg_text = (f'{kind}: gimbal angles roll {roll}, pitch {pitch}, yaw {yaw} deg out of '
                    f'range (are they radians?)')
        raise InputError(msg_text)
    return Attitude(stamp_ns=stamp, enu_from_optical=enu_from_optical_dji(roll, pitch, yaw))


def intrinsics_from_camera_info_msg(msg: Any) -> CameraIntrinsics:
    """sensor_msgs/CameraInfo -> CameraIntrinsics from K and (plumb_bob / rational) D.

    An empty distortion model or all-zero D gives no distortion. Unknown distortion models with
    non-zero coefficients are rejected rather than silently ignored.
    """
    kind = 'CameraInfo'
    width, height = int(_field(msg, 'width', kind)), int(_field(msg, 'height', kind))
    k = _finite(_field(msg, 'k', kind), 'K', kind).reshape(-1)
    if k.size != 9:
        msg_text = f'{kind}: K must have 9 entries, got {k.size}'
        raise InputError(msg_text)
    d = _finite(_field(msg, 'd', kind), 'D', kind).reshape(-1)
    model = str(getattr(msg, 'distortion_model', '') or '')
    if not d.any():
        distortion: tuple[float, ...] = ()
    elif model in ('plumb_bob', 'rational_polynomial') and d.size in (4, 5, 8, 12, 14):
        distortion = tuple(float(x) for x in d)
    else:
        msg_text = f'{kind}: unsupported distortion model {model!r} with {d.size} coefficients'
        raise InputError(msg_text)
    try:
        return CameraIntrinsics(width_px=width, height_px=height, fx_px=float(k[0]),
                                fy_px=float(k[4]), cx_px=float(k[2]), cy_px=float(k[5]),
                                distortion=distortion)
    except ConfigError as exc:
        raise InputError(f'{kind}: {exc}') from None

