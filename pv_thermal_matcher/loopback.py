"""The DDS environment that keeps every process of this repository on loopback.

Tests, demos and benchmarks call :func:`loopback_env` (or :func:`apply_loopback_env`) before any
rclpy process starts. Importing this module has no side effects.
"""

from __future__ import annotations

import os
from pathlib import Path

#: Fast DDS profile shipped in config/ (also installed to share/pv_thermal_matcher/config/).
PROFILE_PATH = Path(__file__).resolve().parent.parent / 'config' / 'fastdds_loopback.xml'

DEFAULT_DOMAIN_ID = 77


def loopback_env(domain_id: int | None = None,
                 base: dict[str, str] | None = None) -> dict[str, str]:
    """A copy of ``base`` (default os.environ) with discovery range, domain id and profile set."""
    env = dict(os.environ if base is None else base)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['ROS_DOMAIN_ID'] = str(domain_id if domain_id is not None
                               else env.get('ROS_DOMAIN_ID', DEFAULT_DOMAIN_ID))
    env['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(PROFILE_PATH)
    env['FASTDDS_DEFAULT_PROFILES_FILE'] = str(PROFILE_PATH)
    env['RMW_IMPLEMENTATION'] = 'rmw_fastrtps_cpp'
    env.pop('ROS_STATIC_PEERS', None)
    return env


def apply_loopback_env(domain_id: int | None = None) -> None:
    """Set the loopback DDS environment in this process (before rclpy.init)."""
    os.environ.update(loopback_env(domain_id))
