"""matcher_node live over loopback DDS: replay_bag -> matcher_node -> this test's subscriber.

One live test on a tiny simulated bag with bad messages mixed in (see sample_bag.py): tie points
arrive for every real image and equal process_bag's per-image outputs on the same bag exactly
(track ids, kinds, observation stamps, float32 pixels, positions); every bad message is a
counted drop and the node keeps going;
SIGKILL leaves an MCAP log whose complete chunks hold every published TiePointArray.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pv_thermal_matcher.io.mcap_log import read_mcap_log
from pv_thermal_matcher.loopback import loopback_env

sys.path.insert(0, str(Path(__file__).parent))
import rosproc  # noqa: E402 - the helpers beside this file
import sample_bag  # noqa: E402

PARAMS_FILE = Path(__file__).resolve().parents[2] / 'config' / 'matcher.yaml'
DOMAIN_LIVE = rosproc.domain(rosproc.NODE_LIVE)
DOMAIN_PARAMS = rosproc.domain(rosproc.NODE_PARAMS)
DOMAIN_SHUTDOWN = rosproc.domain(rosproc.NODE_SHUTDOWN)


def _stamp(t) -> int:
    return t.sec * 10**9 + t.nanosec


def _spawn(module: str, args: list[str], domain: int, log: Path) -> subprocess.Popen:
    return rosproc.spawn(['-m', module, *args], domain, log)


def _stop(proc: subprocess.Popen) -> None:
    rosproc.stop(proc, signal.SIGKILL)


@pytest.fixture(scope='module')
def bag(tmp_path_factory):
    return sample_bag.write_sample_bag(tmp_path_factory.mktemp('bag'))


@pytest.mark.timeout(180)
def test_replayed_bag_gives_offline_tie_points_counts_bad_input_and_survives_sigkill(
        bag, tmp_path):
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from pv_thermal_msgs.msg import FrameStats, TiePointArray
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.serialization import deserialize_message

    from pv_thermal_matcher.cli.process_bag import load_params, process_bag

    # The reference: process_bag on the same bag with the same parameter file (no refinement:
    # the per-image outputs are what the node publishes).
    offline = process_bag(bag.path, tmp_path / 'offline', params=load_params(PARAMS_FILE),
                          refinement=False, progress=False)
    assert offline['images'] == len(bag.image_stamps_ns)
    offline_log, _ = read_mcap_log(tmp_path / 'offline' / 'tie_points.mcap')
    expected = [deserialize_message(m.data, TiePointArray) for m in offline_log
                if m.topic == 'matcher/tie_points']
    expected_stats = [deserialize_message(m.data, FrameStats) for m in offline_log
                      if m.topic == 'matcher/frame_stats']
    assert [_stamp(a.image_stamp) for a in expected] == list(bag.image_stamps_ns)

    log_path = tmp_path / 'live.mcap'
    node = _spawn('pv_thermal_matcher.cli.matcher_node',
                  ['--ros-args', '--params-file', str(PARAMS_FILE),
                   '-p', f'mcap_log_path:={log_path}', '-p', 'sensor_qos:=reliable',
                   '-p', 'queue_size:=100', '-p', 'log_inputs:=true',
                   '-p', 'diagnostics_period_s:=0.3', '-p', 'finish_on_shutdown:=false'],
                  DOMAIN_LIVE, tmp_path / 'node.log')
    replay = None
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_LIVE)
    try:
        sub = Node('live_test_subscriber', context=ctx)
        reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        arrays, stats, diags = [], [], []
        sub.create_subscription(TiePointArray, 'matcher/tie_points', arrays.append, reliable)
        sub.create_subscription(FrameStats, 'matcher/frame_stats', stats.append, reliable)
        sub.create_subscription(DiagnosticArray, '/diagnostics', diags.append, reliable)
        executor = rclpy.executors.SingleThreadedExecutor(context=ctx)
        executor.add_node(sub)

        def spin_until(cond, timeout_s):
            deadline = time.monotonic() + timeout_s
            while not cond() and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.05)
            return cond()

        assert spin_until(lambda: diags, 60), (tmp_path / 'node.log').read_text()
        replay = _spawn('pv_thermal_matcher.cli.replay_bag',
                        [str(bag.path), '--rate', '4', '--wait-for-subscribers', '10'],
                        DOMAIN_LIVE, tmp_path / 'replay.log')
        n = len(expected)
        # Both topics: a loaded machine delivered the last FrameStats after the last array.
        assert spin_until(lambda: len(arrays) >= n and len(stats) >= n, 90), \
            (tmp_path / 'node.log').read_text()
        assert replay.wait(timeout=30) == 0, (tmp_path / 'replay.log').read_text()

        def status():
            return {kv.key: kv.value for kv in diags[-1].status[0].values}

        assert spin_until(lambda: status().get('frames_processed') == str(n), 10)
        assert node.poll() is None  # survived every bad message

        # Tie points for every image, equal to the offline run.
        assert [_stamp(a.image_stamp) for a in arrays] == list(bag.image_stamps_ns)
        for got, want in zip(arrays, expected, strict=True):
            assert got.header.frame_id == 'map'
            assert sample_bag.tie_point_rows(got.tie_points) == \
                sample_bag.tie_point_rows(want.tie_points)
        assert sum(len(a.tie_points) for a in arrays) > 0
        assert [s.tie_observations for s in stats] == \
            [s.tie_observations for s in expected_stats]

        # Every bad message a counted drop, in the diagnostics and in FrameStats.
        st = status()
        drops = {k.removeprefix('dropped.'): int(v) for k, v in st.items()
                 if k.startswith('dropped.')}
        assert drops == sample_bag.EXPECTED_DROPS
        assert int(st['dropped_total']) == sum(sample_bag.EXPECTED_DROPS.values())
        assert diags[-1].status[0].level in (b'\x00', b'\x01', 0, 1)  # OK/WARN, never ERROR
        assert stats[-1].dropped_frames == sum(sample_bag.EXPECTED_DROPS.values())

        # SIGKILL: the log's complete chunks hold everything that was published.
        node.send_signal(signal.SIGKILL)
        node.wait(timeout=10)
        logged, complete = read_mcap_log(log_path)
        assert not complete
        logged_arrays = [deserialize_message(m.data, TiePointArray) for m in logged
                         if m.topic == '/matcher/tie_points']
        assert [(a.image_stamp, sample_bag.tie_point_rows(a.tie_points)) for a in arrays] == \
            [(a.image_stamp, sample_bag.tie_point_rows(a.tie_points)) for a in logged_arrays]
        inputs = {m.topic for m in logged}
        assert {'/thermal/image_raw', '/gnss/fix', '/thermal/attitude'} <= inputs
    finally:
        if replay is not None:
            _stop(replay)
        _stop(node)
        rclpy.try_shutdown(context=ctx)


@pytest.mark.timeout(60)
def test_invalid_parameter_is_refused_with_its_reason(tmp_path):
    env = loopback_env(DOMAIN_PARAMS)
    out = subprocess.run([sys.executable, '-m', 'pv_thermal_matcher.cli.matcher_node',
                          '--ros-args', '-p', 'sync.gnss_tolerance_s:=-1.0'],
                         env=env, capture_output=True, text=True, timeout=50)
    assert out.returncode == 2
    assert 'SyncConfig.gnss_tolerance_s must be > 0.0, got -1.0' in out.stderr


@pytest.mark.timeout(120)
def test_sigint_refines_finalises_the_log_and_it_is_never_overwritten(bag, tmp_path):
    log_path = tmp_path / 'run.mcap'
    node = _spawn('pv_thermal_matcher.cli.matcher_node',
                  ['--ros-args', '-p', f'mcap_log_path:={log_path}', '-p', 'queue_size:=100',
                   '-p', 'sensor_qos:=reliable'], DOMAIN_SHUTDOWN, tmp_path / 'node.log')
    replay = None
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not log_path.exists():
            time.sleep(0.1)
        replay = _spawn('pv_thermal_matcher.cli.replay_bag',
                        [str(bag.path), '--rate', '4', '--duration', '6',
                         '--wait-for-subscribers', '20'], DOMAIN_SHUTDOWN, tmp_path / 'rp.log')

        def arrays() -> int:  # the log is readable while it is written
            return sum(m.topic == '/matcher/tie_points' for m in read_mcap_log(log_path)[0])

        assert replay.wait(timeout=30) == 0
        while time.monotonic() < deadline and arrays() < 3:
            time.sleep(0.2)
        assert arrays() >= 3  # of the ~5 images in the 6 s played
        node.send_signal(signal.SIGINT)
        assert node.wait(timeout=60) == 0, (tmp_path / 'node.log').read_text()
    finally:
        if replay is not None:
            _stop(replay)
        _stop(node)
    logged, complete = read_mcap_log(log_path)
    assert complete
    topics = {m.topic for m in logged}
    assert {'/matcher/final/tie_points', '/matcher/final/trajectory', '/diagnostics'} <= topics
    again = subprocess.run([sys.executable, '-m', 'pv_thermal_matcher.cli.matcher_node',
                            '--ros-args', '-p', f'mcap_log_path:={log_path}'],
                           env=loopback_env(DOMAIN_SHUTDOWN), capture_output=True, text=True,
                           timeout=50)
    assert again.returncode != 0 and 'exists already' in again.stderr + again.stdout
    assert read_mcap_log(log_path)[1]  # untouched
