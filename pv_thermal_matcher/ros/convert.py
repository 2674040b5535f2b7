"""The one place in ros/ where messages meet core types.

Inputs arrive as serialized CDR (raw subscriptions), are deserialized with the same rosbags
typestore the offline bag processor reads bags with, and are converted by :mod:`io.decode`, so the
live node and ``process_bag`` see identical values. Outputs are encoded by :mod:`io.encode` into
CDR bytes that rclpy publishes unchanged and the MCAP log records unchanged.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

from ..core.errors import InputError
from ..core.geometry import CameraIntrinsics
from ..core.types import Attitude, GnssFix
from ..io import decode, encode

IMAGE = 'sensor_msgs/msg/Image'
COMPRESSED_IMAGE = 'sensor_msgs/msg/CompressedImage'
CAMERA_INFO = 'sensor_msgs/msg/CameraInfo'
NAV_SAT_FIX = 'sensor_msgs/msg/NavSatFix'
QUATERNION_STAMPED = 'geometry_msgs/msg/QuaternionStamped'
VECTOR3_STAMPED = 'geometry_msgs/msg/Vector3Stamped'


def message_class(typename: str) -> type:
    """The rclpy message class of 'pkg/msg/Type' (for publishers and subscriptions)."""
    pkg, _, name = typename.split('/')
    return getattr(importlib.import_module(f'{pkg}.msg'), name)


@dataclass(frozen=True)
class DecodedImage:
    stamp_ns: int
    image: Any  # ndarray, see io.decode.image_from_msg
    encoding: str
    frame_id: str


def _deserialize(data: bytes, typename: str) -> Any:
    try:
        return encode.deserialize(data, typename)
    except Exception as exc:  # noqa: BLE001 - any CDR error is a malformed input
        msg = f'cannot deserialize {typename} ({len(data)} bytes): {exc}'
        raise InputError(msg) from None


def image_from_cdr(data: bytes, typename: str = IMAGE) -> DecodedImage:
    """Image or CompressedImage CDR -> decoded image (InputError when malformed)."""
    msg = _deserialize(data, typename)
    if typename == COMPRESSED_IMAGE:
        image, encoding = decode.image_from_compressed_msg(msg)
    else:
        image, encoding = decode.image_from_msg(msg)
    return DecodedImage(decode.header_stamp_ns(msg, typename), image, encoding,
                        decode.header_frame_id(msg) or 'thermal_optical')


def fix_from_cdr(data: bytes) -> GnssFix:
    return decode.gnss_fix_from_msg(_deserialize(data, NAV_SAT_FIX))


def attitude_from_cdr(data: bytes, source: str) -> Attitude:
    """``source`` is 'quaternion' (QuaternionStamped) or 'dji_angles' (Vector3Stamped, deg)."""
    if source == 'dji_angles':
        return decode.attitude_from_dji_angles_msg(_deserialize(data, VECTOR3_STAMPED))
    return decode.attitude_from_quaternion_msg(_deserialize(data, QUATERNION_STAMPED))


def intrinsics_from_cdr(data: bytes) -> CameraIntrinsics:
    return decode.intrinsics_from_camera_info_msg(_deserialize(data, CAMERA_INFO))


def stamp_of_cdr(data: bytes, typename: str) -> int:
    """Header stamp (ns) of a stamped message, 0 when it cannot be read (for drop records)."""
    try:
        return decode.header_stamp_ns(encode.deserialize(data, typename))
    except Exception:  # noqa: BLE001 - best effort for a message that is already bad
        return 0


def attitude_typename(source: str) -> str:
    return VECTOR3_STAMPED if source == 'dji_angles' else QUATERNION_STAMPED


def image_typename(transport: str) -> str:
    return COMPRESSED_IMAGE if transport == 'compressed' else IMAGE


def diagnostics_cdr(stamp_ns: int, *, level: int, message: str,
                    values: dict[str, Any]) -> bytes:
    """diagnostic_msgs/DiagnosticArray CDR of the node's status."""
    return encode.serialize(encode.diagnostic_array_msg(
        stamp_ns, name='pv_thermal_matcher: matcher_node', hardware_id='pv_thermal_matcher',
        level=level, message=message, values=values), encode.DIAGNOSTIC_ARRAY)
