"""matcher_node throughput and latency, image in -> tie points out, over loopback DDS.

For each image rate: a fresh matcher_node process (default parameters: best-effort sensor QoS,
queue of 4, drop-oldest) receives the default simulated survey (54 images, 640x512 rgb8, GNSS 5 Hz,
attitude 20 Hz, camera_info) that a replay_bag process plays at that image rate (preloaded).
This process subscribes to the images and to the TiePointArray outputs: latency is tie points
received minus image received (one monotonic clock), so it holds decoding, waiting for the
bracketing GNSS fix (sync), the queue, the pipeline and the way back over DDS. An image counts
as sustained when its tie points arrive; drops are the node's own counts.

    nice -n 10 .venv/bin/python bench/bench_node.py                 # rates 1 2 3 4 img/s
    nice -n 10 .venv/bin/python bench/bench_node.py --rates 1 2 --bag /tmp/survey.mcap
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from pv_thermal_matcher.loopback import loopback_env

# Domain ids of its own (10..99 by process id), apart from another run's or a test session's.
DOMAIN_BASE = 10 + (os.getpid() % 22) * 4
IMAGE_TOPIC = '/thermal/image_raw'
IMAGE_TYPE = 'sensor_msgs/msg/Image'


def make_bag(directory: Path) -> Path:
    from pv_thermal_matcher.io.bags import write_survey_bag
    from pv_thermal_matcher.sim.survey import simulate

    path = directory / 'default_survey.mcap'
    t0 = time.perf_counter()
    counts = write_survey_bag(simulate(), path, single_file=True)
    print(f'bag: {path} ({counts}) in {time.perf_counter() - t0:.1f} s', flush=True)
    return path


def image_interval_s(bag: Path) -> tuple[float, int]:
    from pv_thermal_matcher.io.bags import iter_bag

    stamps = [m.log_time_ns for m in iter_bag(bag, topics=[IMAGE_TOPIC])]
    return float(np.mean(np.diff(stamps))) / 1e9, len(stamps)


def run_rate(bag: Path, image_rate: float, interval_s: float, domain: int,
             log_dir: Path, sensor_qos: str = 'sensor_data') -> dict:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from pv_thermal_msgs.msg import FrameStats, TiePointArray
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    from pv_thermal_matcher.io import encode
    from pv_thermal_matcher.io.decode import header_stamp_ns

    node_log = log_dir / f'node_{image_rate:g}.log'
    node = subprocess.Popen(
        [sys.executable, '-m', 'pv_thermal_matcher.cli.matcher_node', '--ros-args',
         '-p', 'finish_on_shutdown:=false', '-p', 'diagnostics_period_s:=0.5',
         '-p', f'sensor_qos:={sensor_qos}'],
        env=loopback_env(domain), stdout=node_log.open('w'), stderr=subprocess.STDOUT)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    received: dict[int, float] = {}
    published: dict[int, float] = {}
    diags: list = []
    pipeline_ms: list[float] = []
    spinner = None
    load = os.getloadavg()[0]
    try:
        sub = Node('bench_subscriber', context=ctx)
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)

        def on_ties(msg: TiePointArray) -> None:
            received.setdefault(msg.image_stamp.sec * 10**9 + msg.image_stamp.nanosec,
                                time.monotonic())

        def on_image(data: bytes) -> None:
            # Images as they reach subscribers (the node receives them at the same moment).
            published.setdefault(header_stamp_ns(encode.deserialize(data, IMAGE_TYPE)),
                                 time.monotonic())

        sub.create_subscription(Image, IMAGE_TOPIC, on_image, QoSProfile(
            depth=20, reliability=ReliabilityPolicy.RELIABLE), raw=True)
        sub.create_subscription(TiePointArray, 'matcher/tie_points', on_ties, qos)
        sub.create_subscription(FrameStats, 'matcher/frame_stats',
                                lambda m: pipeline_ms.append(m.time_total_ms), qos)
        sub.create_subscription(DiagnosticArray, '/diagnostics', diags.append, qos)
        executor = rclpy.executors.SingleThreadedExecutor(context=ctx)
        executor.add_node(sub)

        def spin() -> None:
            try:
                executor.spin()
            except (rclpy.executors.ExternalShutdownException, rclpy.executors.ShutdownException):
                pass

        spinner = threading.Thread(target=spin, daemon=True)
        spinner.start()
        deadline = time.monotonic() + 60
        while not diags and time.monotonic() < deadline:
            time.sleep(0.05)
        if not diags:
            raise RuntimeError(f'matcher_node did not come up: {node_log.read_text()}')
        replay = subprocess.Popen(
            [sys.executable, '-m', 'pv_thermal_matcher.cli.replay_bag', str(bag), '--rate',
             f'{image_rate * interval_s:.6f}', '--preload', '--wait-for-subscribers', '10'],
            env=loopback_env(domain), stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
        replay.wait()
        t_sent = time.monotonic()
        last_count, last_change = -1, time.monotonic()
        while len(received) < len(published) and time.monotonic() - last_change < 15:
            if len(received) != last_count:
                last_count, last_change = len(received), time.monotonic()
            time.sleep(0.1)
        time.sleep(1.0)  # one more diagnostics period
        status = {kv.key: kv.value for kv in diags[-1].status[0].values}
    finally:
        node.send_signal(signal.SIGINT)
        try:
            node.wait(timeout=30)
        except subprocess.TimeoutExpired:
            node.kill()
            node.wait(timeout=10)
        rclpy.try_shutdown(context=ctx)
        if spinner is not None:
            spinner.join(timeout=10)
    lat = np.array([received[s] - published[s] for s in published if s in received]) * 1e3
    t_last = max(received.values()) if received else t_sent
    t_start = min(published.values()) if published else t_sent
    return {
        'rate': image_rate, 'sent': len(published), 'tied': len(lat),
        'dropped': int(status.get('dropped_total', 0)),
        'queue_drops': int(status.get('dropped.queue_overflow', 0)),
        'throughput': len(lat) / max(1e-9, t_last - t_start),
        'p50': float(np.percentile(lat, 50)) if lat.size else float('nan'),
        'p95': float(np.percentile(lat, 95)) if lat.size else float('nan'),
        'max': float(lat.max()) if lat.size else float('nan'),
        'pipeline_p50': float(np.median(pipeline_ms)) if pipeline_ms else float('nan'),
        'load': load,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--bag', type=Path, help='survey bag (default: simulate the default one)')
    p.add_argument('--rates', type=float, nargs='+', default=[1.0, 2.0, 3.0, 4.0],
                   help='image rates to test, images/s')
    p.add_argument('--sensor-qos', choices=('reliable', 'sensor_data'), default='sensor_data',
                   help="the node's sensor_qos parameter (default: the node's default)")
    p.add_argument('--log-dir', type=Path, help='keep the node logs (and the bag) here')
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix='bench_node_') as tmp:
        tmp_dir = Path(args.log_dir or tmp)
        bag = args.bag or make_bag(tmp_dir)
        interval, n_images = image_interval_s(bag)
        print(f'{n_images} images, mean interval {interval:.3f} s in the bag', flush=True)
        rows = []
        for i, rate in enumerate(args.rates):
            row = run_rate(bag, rate, interval, DOMAIN_BASE + i, tmp_dir, args.sensor_qos)
            rows.append(row)
            print(f'  {rate:g} img/s: {row["tied"]}/{row["sent"]} tied, p95 {row["p95"]:.0f} ms',
                  flush=True)
    sustained = [r for r in rows if r['tied'] == r['sent'] and r['dropped'] == 0]
    best = max((r['rate'] for r in sustained), default=None)
    print()
    print('| image rate (img/s) | images sent | with tie points | dropped (queue) | '
          'throughput (img/s) | latency p50 (ms) | p95 (ms) | max (ms) | pipeline p50 (ms) | '
          'load avg |')
    print('|---|---|---|---|---|---|---|---|---|---|')
    for r in rows:
        mark = ' (max sustained)' if r['rate'] == best else ''
        print(f'| {r["rate"]:g}{mark} | {r["sent"]} | {r["tied"]} | {r["dropped"]} '
              f'({r["queue_drops"]}) | {r["throughput"]:.2f} | {r["p50"]:.0f} | '
              f'{r["p95"]:.0f} | {r["max"]:.0f} | {r["pipeline_p50"]:.0f} | {r["load"]:.1f} |')
    print(f'\nsensor_qos {args.sensor_qos}; max sustained rate: {best:g} img/s' if best
          else f'\nsensor_qos {args.sensor_qos}; no rate was sustained')
    return 0


if __name__ == '__main__':
    sys.exit(main())
