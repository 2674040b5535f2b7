"""Test-wide setup: every rclpy process started by the suite stays on loopback DDS.

The environment is set here, before any test imports rclpy, and child processes inherit it.
"""

from pv_thermal_matcher.loopback import apply_loopback_env


def pytest_configure(config):  # noqa: ARG001 - pytest hook signature
    apply_loopback_env()
