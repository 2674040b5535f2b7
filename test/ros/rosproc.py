"""Child processes of the DDS tests: started on the loopback DDS environment, always stopped."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

from pv_thermal_matcher.loopback import loopback_env

# Each test session takes a block of 5 domain ids from its process id, so that two suites run at
# once on one machine (several engineers, CI) do not hear each other; ids stay in 10..99, the
# range ROS 2 documents as safe.
_BASE = 10 + (os.getpid() % 18) * 5

#: Offsets of the DDS tests in the session's block.
DDS_EXCHANGE, NODE_LIVE, NODE_PARAMS, NODE_SHUTDOWN, REPLAY = range(5)


def domain(offset: int) -> int:
    """This session's ROS_DOMAIN_ID for the test with this offset."""
    return _BASE + offset


def spawn(args: list[str], domain: int, log: Path | None = None) -> subprocess.Popen:
    """``python ARGS`` with the loopback environment on ``domain``, output to ``log``."""
    out = log.open('w') if log is not None else None
    return subprocess.Popen([sys.executable, *args], env=loopback_env(domain), stdout=out,
                            stderr=subprocess.STDOUT if out is not None else None)


def stop(proc: subprocess.Popen, sig: int = signal.SIGINT, timeout_s: float = 10.0) -> None:
    """Signal a child (SIGINT: a clean ROS shutdown) and reap it; SIGKILL if it hangs."""
    if proc.poll() is not None:
        return
    proc.send_signal(sig)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=timeout_s)
