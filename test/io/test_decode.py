"""io/decode.py turns rclpy, rosbags and mcap_ros2 messages into core types, rejects bad ones."""

import math

import cv2
import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from pv_thermal_matcher.core.errors import InputError
from pv_thermal_matcher.core.geometry import (
    enu_from_optical_dji,
    quaternion_xyzw_from_matrix,
    rotation_angle_deg,
)
from pv_thermal_matcher.io import decode

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types
STAMP = T['builtin_interfaces/msg/Time'](sec=1_700_000_000, nanosec=123_456_789)
STAMP_NS = 1_700_000_000_123_456_789


def _header():
    return T['std_msgs/msg/Header'](stamp=STAMP, frame_id='thermal_optical')


def _rosbags_image(arr, encoding, *, big_endian=False, pad=0, data=None):
    h, w = arr.shape[:2]
    raw = arr.astype(arr.dtype.newbyteorder('>' if big_endian else '<')).tobytes()
    row = len(raw) // h
    rows = np.frombuffer(raw, np.uint8).reshape(h, row)
    padded = np.concatenate([rows, np.zeros((h, pad), np.uint8)], axis=1).reshape(-1)
    return T['sensor_msgs/msg/Image'](header=_header(), height=h, width=w, encoding=encoding,
                                      is_bigendian=int(big_endian), step=row + pad,
                                      data=padded if data is None else data)


def _rclpy_image(arr, encoding):
    from sensor_msgs.msg import Image

    m = Image()
    m.header.stamp.sec, m.header.stamp.nanosec = STAMP.sec, STAMP.nanosec
    m.height, m.width = arr.shape[:2]
    m.encoding = encoding
    m.step = arr.nbytes // arr.shape[0]
    m.data = arr.astype(arr.dtype.newbyteorder('<')).tobytes()
    return m


@pytest.mark.parametrize('encoding,dtype,channels', [
    ('rgb8', np.uint8, 3), ('bgr8', np.uint8, 3), ('mono8', np.uint8, 1),
    ('mono16', np.uint16, 1), ('32FC1', np.float32, 1)])
@pytest.mark.parametrize('maker', ['rosbags', 'rclpy'])
def test_image_round_trips_every_encoding(encoding, dtype, channels, maker):
    rng = np.random.default_rng(1)
    shape = (6, 5, 3) if channels == 3 else (6, 5)
    arr = (rng.random(shape) * 200).astype(dtype)
    msg = _rosbags_image(arr, encoding) if maker == 'rosbags' else _rclpy_image(arr, encoding)
    out, enc = decode.image_from_msg(msg)
    assert enc == encoding
    assert out.dtype == np.dtype(dtype) and out.shape == shape
    np.testing.assert_array_equal(out, arr)
    assert decode.header_stamp_ns(msg) == STAMP_NS


def test_image_honours_big_endian_and_row_padding():
    arr = np.arange(12, dtype=np.uint16).reshape(3, 4) * 1000
    out, _ = decode.image_from_msg(_rosbags_image(arr, 'mono16', big_endian=True, pad=3))
    np.testing.assert_array_equal(out, arr)
    assert out.dtype.byteorder in ('=', '<', '|') or out.dtype.isnative


def test_image_decodes_mcap_ros2_messages():
    from mcap.records import Schema
    from mcap_ros2.decoder import DecoderFactory

    arr = np.arange(20, dtype=np.uint8).reshape(4, 5)
    cdr = bytes(TS.serialize_cdr(_rosbags_image(arr, 'mono8'), 'sensor_msgs/msg/Image'))
    text = TS.generate_msgdef('sensor_msgs/msg/Image', ros_version=2)[0]
    schema = Schema(id=1, name='sensor_msgs/msg/Image', encoding='ros2msg', data=text.encode())
    msg = DecoderFactory().decoder_for('cdr', schema)(cdr)
    out, enc = decode.image_from_msg(msg)
    np.testing.assert_array_equal(out, arr)
    assert enc == 'mono8'


@pytest.mark.parametrize('change,needle', [
    (dict(step=4), 'step'),
    (dict(data=np.zeros(7, np.uint8)), 'data has 7 bytes'),
    (dict(encoding='yuv422'), 'unsupported encoding'),
    (dict(width=0), 'size'),
])
def test_bad_image_is_rejected_with_reason(change, needle):
    msg = _rosbags_image(np.zeros((4, 5), np.uint8), 'mono8')
    for k, v in change.items():
        setattr(msg, k, v)
    with pytest.raises(InputError, match=needle):
        decode.image_from_msg(msg)


def test_compressed_image_decodes_png_and_jpeg():
    gray16 = (np.arange(48, dtype=np.uint16).reshape(6, 8) * 1000)
    ok, png = cv2.imencode('.png', gray16)
    msg = T['sensor_msgs/msg/CompressedImage'](header=_header(), format='mono16; png compressed',
                                               data=np.frombuffer(png, np.uint8))
    out, enc = decode.image_from_compressed_msg(msg)
    assert enc == 'mono16'
    np.testing.assert_array_equal(out, gray16)
    rgb = np.zeros((16, 16, 3), np.uint8)
    rgb[..., 0] = 250  # red in RGB order
    ok, jpg = cv2.imencode('.jpg', rgb[:, :, ::-1])
    msg = T['sensor_msgs/msg/CompressedImage'](header=_header(),
                                               format='rgb8; jpeg compressed bgr8',
                                               data=np.frombuffer(jpg, np.uint8))
    out, enc = decode.image_from_compressed_msg(msg)
    assert enc == 'rgb8' and out[..., 0].mean() > 240 and out[..., 2].mean() < 15
    msg.data = np.frombuffer(b'not an image', np.uint8)
    with pytest.raises(InputError, match='cannot decode'):
        decode.image_from_compressed_msg(msg)


def _fix(status=0, lat=47.0, lon=8.0, alt=450.0, cov_type=2,
         cov=(4.0, 0, 0, 0, 4.0, 0, 0, 0, 9.0)):
    return T['sensor_msgs/msg/NavSatFix'](
        header=_header(), status=T['sensor_msgs/msg/NavSatStatus'](status=status, service=1),
        latitude=lat, longitude=lon, altitude=alt,
        position_covariance=np.array(cov, dtype=np.float64), position_covariance_type=cov_type)


def test_fix_keeps_position_and_enu_covariance():
    fix = decode.gnss_fix_from_msg(_fix())
    assert fix.stamp_ns == STAMP_NS and fix.latitude_deg == 47.0 and fix.altitude_m == 450.0
    np.testing.assert_array_equal(np.diag(fix.position_covariance_m2), [4.0, 4.0, 9.0])
    assert decode.gnss_fix_from_msg(_fix(cov_type=0)).position_covariance_m2 is None
    assert decode.gnss_fix_from_msg(_fix(cov_type=7)).position_covariance_m2 is None


@pytest.mark.parametrize('kw,needle', [
    (dict(status=-1), 'NO_FIX'), (dict(lat=math.nan), 'not finite'),
    (dict(alt=math.inf), 'not finite'), (dict(lat=95.0), 'out of range')])
def test_bad_fix_is_rejected(kw, needle):
    with pytest.raises(InputError, match=needle):
        decode.gnss_fix_from_msg(_fix(**kw))


def test_attitude_from_quaternion_and_dji_angles_agree():
    r = enu_from_optical_dji(1.0, -88.0, 123.0)
    q = quaternion_xyzw_from_matrix(r)
    msg = T['geometry_msgs/msg/QuaternionStamped'](
        header=_header(), quaternion=T['geometry_msgs/msg/Quaternion'](x=q[0], y=q[1], z=q[2],
                                                                       w=q[3]))
    att_q = decode.attitude_from_quaternion_msg(msg)
    angles = T['geometry_msgs/msg/Vector3Stamped'](
        header=_header(), vector=T['geometry_msgs/msg/Vector3'](x=1.0, y=-88.0, z=123.0))
    att_d = decode.attitude_from_dji_angles_msg(angles)
    assert att_q.stamp_ns == att_d.stamp_ns == STAMP_NS
    assert rotation_angle_deg(att_q.enu_from_optical, att_d.enu_from_optical) < 1e-6
    # Nadir, yaw 0: the image's up direction (-v) points north, the optical axis down.
    nadir = decode.attitude_from_dji_angles_msg(T['geometry_msgs/msg/Vector3Stamped'](
        header=_header(), vector=T['geometry_msgs/msg/Vector3'](x=0.0, y=-90.0, z=0.0)))
    np.testing.assert_allclose(nadir.enu_from_optical[:, 2], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(-nadir.enu_from_optical[:, 1], [0, 1, 0], atol=1e-12)
    msg.quaternion.w = 5.0
    with pytest.raises(InputError, match='norm'):
        decode.attitude_from_quaternion_msg(msg)
    msg.quaternion.w = math.nan
    with pytest.raises(InputError, match='not finite'):
        decode.attitude_from_quaternion_msg(msg)


def test_camera_info_gives_intrinsics():
    k = np.array([1100.0, 0, 320.5, 0, 1098.0, 255.0, 0, 0, 1])
    info = T['sensor_msgs/msg/CameraInfo'](
        header=_header(), height=512, width=640, distortion_model='plumb_bob',
        d=np.array([-0.1, 0.01, 0.0, 0.0, 0.0]), k=k, r=np.eye(3).reshape(-1),
        p=np.zeros(12), binning_x=0, binning_y=0,
        roi=T['sensor_msgs/msg/RegionOfInterest'](x_offset=0, y_offset=0, height=0, width=0,
                                                  do_rectify=False))
    intr = decode.intrinsics_from_camera_info_msg(info)
    assert (intr.width_px, intr.height_px) == (640, 512)
    assert (intr.fx_px, intr.fy_px, intr.cx_px, intr.cy_px) == (1100.0, 1098.0, 320.5, 255.0)
    assert intr.distortion == (-0.1, 0.01, 0.0, 0.0, 0.0)
    info.d = np.zeros(5)
    assert decode.intrinsics_from_camera_info_msg(info).distortion == ()
    info.k = np.zeros(9)
    with pytest.raises(InputError, match='focal'):
        decode.intrinsics_from_camera_info_msg(info)


def test_bad_stamp_is_rejected():
    with pytest.raises(InputError, match='nanosec'):
        decode.stamp_ns(T['builtin_interfaces/msg/Time'](sec=1, nanosec=2_000_000_000))
