"""Child processes of the DDS tests: started on the loopback DDS environment, always stopped."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

from pv_thermal_matcher.loopback import loopback_env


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
