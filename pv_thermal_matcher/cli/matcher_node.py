"""matcher_node: the live matcher (`matcher_node --ros-args --params-file config/matcher.yaml`)."""

from __future__ import annotations

import sys

USAGE = """usage: matcher_node [--ros-args [-p NAME:=VALUE] [--params-file FILE] [-r FROM:=TO]]

The live pv_thermal_matcher node: subscribes to thermal images, camera_info, GNSS and attitude,
publishes tie points, frame stats, camera poses, the tie-point cloud and diagnostics, and logs them
to MCAP (parameter mcap_log_path). Every parameter with its default and meaning:
config/matcher.yaml (python -m pv_thermal_matcher.ros.params). Topics: README.md.
"""


def main(args: list[str] | None = None) -> int:
    argv = sys.argv[1:] if args is None else args
    user_args = argv[:argv.index('--ros-args')] if '--ros-args' in argv else argv
    if any(a in ('-h', '--help') for a in user_args):
        print(USAGE, end='')
        return 0
    import rclpy
    from rclpy.executors import ExternalShutdownException

    from ..core.errors import ConfigError, PvThermalError
    from ..ros.node import MatcherNode

    # The pipeline worker runs Python between its OpenCV/GTSAM calls; a shorter GIL switch
    # interval (default 5 ms) lets the executor thread take the 20-50 Hz sensor messages in
    # time, so their subscription queues do not lag behind each other.
    sys.setswitchinterval(0.001)
    rclpy.init(args=args)
    try:
        node = MatcherNode()
    except ConfigError as exc:
        print(f'matcher_node: invalid parameter: {exc}', file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    except PvThermalError as exc:  # e.g. the MCAP log exists already
        print(f'matcher_node: {exc}', file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
