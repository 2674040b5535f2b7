"""io/mcap_log.py writes rosbag2-compatible MCAP that rclpy, rosbags and a killed writer's reader
all read back."""

import math
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import yaml

from pv_thermal_matcher.core.errors import BagError
from pv_thermal_matcher.core.geometry import CameraPose, EnuFrame, enu_from_optical_dji
from pv_thermal_matcher.core.types import (
    CameraEstimate,
    FrameResult,
    FrameStats,
    NeighbourStats,
    Observation,
    SurveyResult,
    TieKind,
    TiePoint,
)
from pv_thermal_matcher.io import encode
from pv_thermal_matcher.io.mcap_log import McapLog, read_mcap_log

S = 1_000_000_000
T0 = 1_700_000_000 * S


def make_frame_result(k: int, n_points: int = 5) -> FrameResult:
    """A synthetic frame result: image k at T0 + k s, tie points observed in images k-1 and k."""
    stamp = T0 + k * S
    rng = np.random.default_rng(k)
    tps = tuple(
        TiePoint(track_id=1000 * k + i, kind=TieKind(i % 3),
                 observations=(Observation(stamp - S, float(rng.uniform(0, 640)), 10.5,
                                           0.25 * i if i % 3 else math.nan),
                               Observation(stamp, 320.25, float(rng.uniform(0, 512)),
                                           0.25 * i + 0.125 if i % 3 else math.nan)),
                 position_enu_m=None if i == 0 else rng.normal(size=3),
                 reprojection_rms_px=0.5 if i else float('nan'))
        for i in range(n_points))
    pose = CameraPose(np.array([5.0 * k, 1.0, 40.0]), enu_from_optical_dji(0.0, -90.0, 10.0 * k))
    stats = FrameStats(stamp_ns=stamp, pv_blocks=12, lines_detected=300, tie_observations=42,
                       time_total_ms=123.5, aligned=True,
                       neighbours=[NeighbourStats(stamp - S, 0.8, True, 10, 20, 8, 15)])
    return FrameResult(stamp_ns=stamp, stats=stats, tie_points=tps,
                       cameras=(CameraEstimate(stamp, pose, True),))


def test_log_reads_back_with_rclpy_and_has_rosbag2_metadata(tmp_path):
    from geometry_msgs.msg import PoseArray, PoseStamped
    from mcap.reader import make_reader
    from nav_msgs.msg import Path as PathMsg
    from pv_thermal_msgs.msg import FrameStats as FrameStatsMsg
    from pv_thermal_msgs.msg import TiePointArray
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import PointCloud2

    path = tmp_path / 'out.mcap'
    results = [make_frame_result(k) for k in range(1, 4)]
    with McapLog(path, encoder=encode.OutputEncoder(cloud_interval_frames=1)) as log:
        log.write_enu_origin(EnuFrame(23.25, 113.27, 10.0))
        for r in results:
            log.write_frame_result(r)
        log.write_survey_result(SurveyResult(cameras=tuple(c for r in results for c in r.cameras),
                                             tie_points=results[-1].tie_points,
                                             frame_stats=()), log_time_ns=T0 + 10 * S)
    msgs, complete = read_mcap_log(path)
    assert complete
    topics = {m.topic for m in msgs}
    assert topics == {t for t, _ in encode.DEFAULT_OUTPUT_TOPICS.values()} - {'/diagnostics'}

    tpa = [deserialize_message(m.data, TiePointArray) for m in msgs
           if m.topic == 'matcher/tie_points']
    assert len(tpa) == 3
    first = tpa[0]
    assert first.header.frame_id == 'map'
    assert first.image_stamp.sec == (T0 + S) // S and first.image_stamp.nanosec == 0
    assert [tp.track_id for tp in first.tie_points] == [1000, 1001, 1002, 1003, 1004]
    assert [tp.kind for tp in first.tie_points] == [0, 1, 2, 0, 1]
    assert not first.tie_points[0].triangulated and first.tie_points[1].triangulated
    np.testing.assert_allclose([first.tie_points[1].position.x, first.tie_points[1].position.y,
                                first.tie_points[1].position.z],
                               results[0].tie_points[1].position_enu_m)
    obs = first.tie_points[2].observations[1]
    assert obs.u_px == 320.25 and obs.stamp.sec == (T0 + S) // S
    assert obs.line_angle_rad == 0.625  # a line endpoint's segment direction; NaN for a point
    assert math.isnan(first.tie_points[0].observations[0].line_angle_rad)

    stats = [deserialize_message(m.data, FrameStatsMsg) for m in msgs
             if m.topic == 'matcher/frame_stats']
    assert stats[0].pv_blocks == 12 and stats[0].tie_observations == 42 and stats[0].aligned
    assert stats[0].neighbours[0].accepted_point_matches == 15
    assert abs(stats[0].time_total_ms - 123.5) < 1e-4

    pose = deserialize_message(next(m.data for m in msgs if m.topic == 'matcher/camera_pose'),
                               PoseStamped)
    assert pose.header.frame_id == 'map' and pose.pose.position.z == 40.0
    poses = deserialize_message(next(m.data for m in msgs if m.topic == 'matcher/camera_poses'),
                                PoseArray)
    assert len(poses.poses) == 1
    paths = [deserialize_message(m.data, PathMsg) for m in msgs
             if m.topic == 'matcher/trajectory']
    assert [len(p.poses) for p in paths] == [1, 2, 3]
    clouds = [deserialize_message(m.data, PointCloud2) for m in msgs
              if m.topic == 'matcher/tie_point_cloud']
    # 4 triangulated of 5 per frame, cumulative; then the final cloud of the survey result.
    assert [c.width for c in clouds] == [4, 8, 12, 4]
    pts = np.frombuffer(bytes(clouds[0].data), dtype=np.dtype(
        [('x', '<f4'), ('y', '<f4'), ('z', '<f4'), ('id', '<u4'), ('n', '<u2'), ('k', 'u1'),
         ('p', 'u1')]))
    assert pts['id'].tolist() == [1001, 1002, 1003, 1004] and (pts['n'] == 2).all()

    # rosbag2 layout: ros2 profile, ros2msg schemas, cdr, QoS and hash metadata, rosbag2 record.
    with path.open('rb') as f:
        reader = make_reader(f)
        header = reader.get_header()
        summary = reader.get_summary()
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert header.profile == 'ros2'
    assert {s.encoding for s in summary.schemas.values()} == {'ros2msg'}
    assert {c.message_encoding for c in summary.channels.values()} == {'cdr'}
    chan = next(c for c in summary.channels.values() if c.topic == 'matcher/tie_points')
    assert yaml.safe_load(chan.metadata['offered_qos_profiles'])[0]['reliability'] == 'reliable'
    assert chan.metadata['topic_type_hash'].startswith('RIHS01_')
    assert summary.statistics.message_count == len(msgs)
    info = yaml.safe_load(meta['rosbag2']['serialized_metadata'])
    assert info['version'] == 9 and info['storage_identifier'] == 'mcap'
    assert info['message_count'] == len(msgs)
    assert float(meta['enu_origin']['latitude_deg']) == 23.25


def test_rosbags_reader_reads_the_log(tmp_path):
    from rosbags.highlevel import AnyReader

    path = tmp_path / 'out.mcap'
    with McapLog(path) as log:
        log.write_frame_result(make_frame_result(1))
    with AnyReader([path]) as reader:
        conns = [c for c in reader.connections if c.topic == 'matcher/tie_points']
        msg = next(reader.deserialize(raw, c.msgtype)
                   for c, _, raw in reader.messages(connections=conns))
    assert len(msg.tie_points) == 5


def test_log_never_overwrites(tmp_path):
    path = tmp_path / 'exists.mcap'
    path.write_bytes(b'precious')
    with pytest.raises(BagError, match='exists already'):
        McapLog(path)
    assert path.read_bytes() == b'precious'


_WRITER = textwrap.dedent('''
    import sys, time
    sys.path.insert(0, {test_dir!r})
    from test_mcap_log import make_frame_result
    from pv_thermal_matcher.io.mcap_log import McapLog
    log = McapLog({path!r})
    for k in range(1, 1000000):
        log.write_frame_result(make_frame_result(k))
        if k == 5:
            print('ready', flush=True)
        time.sleep(0.01)
''')


@pytest.mark.timeout(60)
def test_sigkill_leaves_complete_chunks_readable(tmp_path):
    from pathlib import Path

    path = tmp_path / 'killed.mcap'
    code = _WRITER.format(test_dir=str(Path(__file__).parent), path=str(path))
    proc = subprocess.Popen([sys.executable, '-c', code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == 'ready'
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    msgs, complete = read_mcap_log(path)
    assert not complete
    images = [m for m in msgs if m.topic == 'matcher/tie_points']
    assert len(images) >= 5
    tpa = [encode.deserialize(m.data, encode.TIE_POINT_ARRAY) for m in images]
    stamps = [t.image_stamp.sec for t in tpa]
    assert stamps == list(range(stamps[0], stamps[0] + len(stamps)))


def test_direct_cdr_writers_equal_the_typestore_serializer():
    results = [make_frame_result(k, n_points=40) for k in range(1, 4)]
    tps = [tp for r in results for tp in r.tie_points]
    cams = [c for r in results for c in r.cameras][::-1]
    now = T0 + 123_456_789
    assert encode.tie_point_array_cdr(T0, tps, stamp_ns=now, frame_id='map') == \
        encode.serialize(encode.tie_point_array_msg(T0, tps, stamp_ns=now, frame_id='map'),
                         encode.TIE_POINT_ARRAY)
    assert encode.tie_point_array_cdr(T0, (), stamp_ns=now, frame_id='') == \
        encode.serialize(encode.tie_point_array_msg(T0, (), stamp_ns=now, frame_id=''),
                         encode.TIE_POINT_ARRAY)
    assert encode.pose_array_cdr(cams, now, 'map') == \
        encode.serialize(encode.pose_array_msg(cams, now, 'map'), encode.POSE_ARRAY)
    assert encode.path_cdr(cams, now, 'map_frame') == \
        encode.serialize(encode.path_msg(cams, now, 'map_frame'), encode.PATH)
