"""replay_bag publishes a bag's CDR with its timing: topic selection, remapping, start offset,
rate, loop and /clock."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pv_thermal_matcher.core.errors import BagError
from pv_thermal_matcher.io import encode
from pv_thermal_matcher.io.mcap_log import McapLog
from pv_thermal_matcher.ros.replay import ReplayOptions, iter_bag_raw

sys.path.insert(0, str(Path(__file__).parent))
import rosproc  # noqa: E402 - the helper beside this file

DOMAIN = rosproc.domain(rosproc.REPLAY)

S = 1_000_000_000
T0 = 1_700_000_000 * S
FIX = 'sensor_msgs/msg/NavSatFix'
ATT = 'geometry_msgs/msg/QuaternionStamped'


def _write_bag(path):
    t = encode.typestore().types
    with McapLog(path) as log:
        for k in range(10):  # fixes every 0.1 s, attitudes in between
            stamp = T0 + k * S // 10
            fix = t[FIX](header=encode.header_msg(stamp, 'gnss'),
                         status=t['sensor_msgs/msg/NavSatStatus'](status=0, service=1),
                         latitude=47.0 + k * 1e-6, longitude=8.0, altitude=500.0,
                         position_covariance=np.zeros(9), position_covariance_type=0)
            log.write_input('/gnss/fix', FIX, encode.serialize(fix, FIX), stamp)
            att = t[ATT](header=encode.header_msg(stamp + S // 20, 'cam'),
                         quaternion=t['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=0.0, w=1.0))
            log.write_input('/thermal/attitude', ATT, encode.serialize(att, ATT), stamp + S // 20)


def test_bag_reads_back_as_raw_cdr_in_log_time_order(tmp_path):
    bag = tmp_path / 'b.mcap'
    _write_bag(bag)
    msgs = list(iter_bag_raw(bag, ['/gnss/fix']))
    assert [m.log_time_ns for m in msgs] == [T0 + k * S // 10 for k in range(10)]
    assert encode.deserialize(msgs[3].data, FIX).latitude == pytest.approx(47.000003)
    with pytest.raises(BagError, match='rate'):
        ReplayOptions(rate=0.0)


@pytest.mark.timeout(60)
def test_replay_selects_remaps_offsets_loops_and_publishes_clock(tmp_path):
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import NavSatFix

    bag = tmp_path / 'b.mcap'
    _write_bag(bag)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN)
    proc = None
    try:
        node = Node('replay_probe', context=ctx)
        fixes, clocks, arrivals = [], [], []
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)

        def on_fix(m):
            fixes.append(m)
            arrivals.append(time.monotonic())

        node.create_subscription(NavSatFix, '/probe/fix', on_fix, qos)
        node.create_subscription(NavSatFix, '/gnss/fix', lambda m: pytest.fail('not remapped'),
                                 qos)
        node.create_subscription(Clock, '/clock', clocks.append, 10)
        executor = rclpy.executors.SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        proc = rosproc.spawn(
            ['-m', 'pv_thermal_matcher.cli.replay_bag', str(bag), '--rate', '0.5',
             '--topics', '/gnss/fix', '--remap', '/gnss/fix:=/probe/fix', '--start-offset',
             '0.25', '--loop', '--clock', '--wait-for-subscribers', '10'], DOMAIN)
        deadline = time.monotonic() + 40
        while len(fixes) < 10 and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        assert len(fixes) >= 10
        lats = [round((f.latitude - 47.0) * 1e6) for f in fixes[:10]]
        # Offset 0.25 s skips fixes 0-2; the loop starts again at 3.
        assert lats == [3, 4, 5, 6, 7, 8, 9, 3, 4, 5]
        # Rate 0.5: fixes 3..9 span 0.6 s of the bag and ~1.2 s of wall time (a loaded machine
        # can only delay the later ones, so the lower bound is the firm one).
        assert 0.9 < arrivals[6] - arrivals[0] < 3.0
        assert clocks and all(c.clock.sec == T0 // S for c in clocks)
    finally:
        if proc is not None:
            rosproc.stop(proc)
        rclpy.try_shutdown(context=ctx)
