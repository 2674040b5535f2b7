"""Two processes exchange pv_thermal_msgs/TiePointArray over loopback DDS; the receiver checks
every field against what the sender built."""

from __future__ import annotations

import math
import sys
import textwrap
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
import rosproc  # noqa: E402 - the helper beside this file

DOMAIN = rosproc.domain(rosproc.DDS_EXCHANGE)


_SENDER = textwrap.dedent('''
    import time
    import rclpy
    from rclpy.node import Node
    from pv_thermal_msgs.msg import TiePoint, TiePointArray, TiePointObservation

    rclpy.init()
    node = Node('tie_point_sender')
    pub = node.create_publisher(TiePointArray, 'matcher/tie_points', 10)
    msg = TiePointArray()
    msg.header.frame_id = 'map'
    msg.header.stamp.sec, msg.header.stamp.nanosec = 1700000001, 5
    msg.image_stamp.sec, msg.image_stamp.nanosec = 1700000000, 123456789
    for i in range(3):
        tp = TiePoint(track_id=2**40 + i, kind=i, triangulated=i > 0,
                      reprojection_rms_px=0.25 * i if i else float('nan'))
        tp.position.x, tp.position.y, tp.position.z = 1.5 * i, -2.0 * i, 40.0 + i
        for k in range(i + 2):
            obs = TiePointObservation(u_px=10.5 + k, v_px=500.25 - k)
            obs.stamp.sec, obs.stamp.nanosec = 1700000000 - k, 123456789
            tp.observations.append(obs)
        msg.tie_points.append(tp)
    try:
        while rclpy.ok():
            pub.publish(msg)
            time.sleep(0.05)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
''')


@pytest.mark.timeout(60)
def test_tie_point_array_crosses_processes_intact():
    import rclpy
    from pv_thermal_msgs.msg import TiePointArray
    from rclpy.node import Node

    sender = rosproc.spawn(['-c', _SENDER], DOMAIN)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN)
    try:
        node = Node('tie_point_receiver', context=ctx)
        got = []
        node.create_subscription(TiePointArray, 'matcher/tie_points', got.append, 10)
        executor = rclpy.executors.SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        deadline = time.monotonic() + 45
        while not got and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        assert got, 'no TiePointArray received within 45 s'
        msg = got[0]
        assert msg.header.frame_id == 'map'
        assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1700000001, 5)
        assert (msg.image_stamp.sec, msg.image_stamp.nanosec) == (1700000000, 123456789)
        assert [tp.track_id for tp in msg.tie_points] == [2**40, 2**40 + 1, 2**40 + 2]
        assert [tp.kind for tp in msg.tie_points] == [0, 1, 2]
        assert [tp.triangulated for tp in msg.tie_points] == [False, True, True]
        assert math.isnan(msg.tie_points[0].reprojection_rms_px)
        assert msg.tie_points[2].reprojection_rms_px == 0.5
        assert (msg.tie_points[2].position.x, msg.tie_points[2].position.y,
                msg.tie_points[2].position.z) == (3.0, -4.0, 42.0)
        obs = msg.tie_points[2].observations
        assert [(o.stamp.sec, o.u_px, o.v_px) for o in obs] == \
            [(1700000000 - k, 10.5 + k, 500.25 - k) for k in range(4)]
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
        rosproc.stop(sender)
