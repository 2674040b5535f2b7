"""replay_bag BAG [--rate R]: publish a recorded bag onto its topics with the original timing."""

from __future__ import annotations

import argparse
import sys


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog='replay_bag', description=__doc__)
    p.add_argument('bag', help='a ROS 2 MCAP bag (.mcap file or rosbag2 folder)')
    p.add_argument('--rate', type=float, default=1.0, help='time factor (2 = twice as fast)')
    p.add_argument('--start-offset', type=float, default=0.0, metavar='S',
                   help='skip the first S seconds of the bag')
    p.add_argument('--duration', type=float, default=0.0, metavar='S',
                   help='play only S seconds of the bag (after the offset; default: all)')
    p.add_argument('--loop', action='store_true', help='play the bag again and again')
    p.add_argument('--preload', action='store_true',
                   help='read the bag into memory first (exact timing at high rates)')
    p.add_argument('--topics', nargs='+', default=[], metavar='TOPIC',
                   help='play only these topics (default: all)')
    p.add_argument('--remap', nargs='+', default=[], metavar='FROM:=TO',
                   help='publish topic FROM as TO')
    p.add_argument('--clock', action='store_true', help='publish /clock (use_sim_time nodes)')
    p.add_argument('--clock-hz', type=float, default=100.0, help='/clock rate (default 100)')
    p.add_argument('--wait-for-subscribers', type=float, default=0.0, metavar='S',
                   help='before playing, wait up to S seconds until every topic has a subscriber')
    p.add_argument('--best-effort', action='store_true',
                   help='publish best effort (default reliable, which also serves best-effort '
                        'subscribers)')
    return p


def main(args: list[str] | None = None) -> int:
    import rclpy
    from rclpy.executors import ExternalShutdownException

    from ..core.errors import BagError
    from ..ros.replay import BagReplayer, ReplayOptions

    argv = sys.argv[1:] if args is None else list(args)
    # Our options end where the ROS arguments begin: rcl would take FROM:=TO for its own.
    split = argv.index('--ros-args') if '--ros-args' in argv else len(argv)
    opts = _parser().parse_args(argv[:split])
    ros_argv = ['replay_bag', *argv[split:]]
    remap = {}
    for item in opts.remap:
        src, sep, dst = item.partition(':=')
        if not sep or not src or not dst:
            print(f'replay_bag: --remap wants FROM:=TO, got {item!r}', file=sys.stderr)
            return 2
        remap[src] = dst
    try:
        options = ReplayOptions(rate=opts.rate, start_offset_s=opts.start_offset, loop=opts.loop,
                                duration_s=opts.duration, preload=opts.preload,
                                topics=tuple(opts.topics), remap=remap, clock=opts.clock,
                                clock_hz=opts.clock_hz,
                                wait_for_subscribers_s=opts.wait_for_subscribers,
                                reliable=not opts.best_effort)
    except BagError as exc:
        print(f'replay_bag: {exc}', file=sys.stderr)
        return 2
    rclpy.init(args=ros_argv)
    node = BagReplayer(opts.bag, options)
    try:
        unmatched = node.prepare()
        if unmatched and opts.wait_for_subscribers > 0:
            node.get_logger().warning(f'no subscriber yet on {", ".join(unmatched)}')
        count = node.play(rclpy.ok)
        node.get_logger().info(f'published {count} messages from {opts.bag}')
    except BagError as exc:
        print(f'replay_bag: {exc}', file=sys.stderr)
        return 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
