"""Lint runs as part of the suite: ruff with the repository's ruff.toml (99 columns)."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_ruff_reports_nothing():
    dirs = [d for d in ('pv_thermal_matcher', 'test', 'bench', 'tools') if (ROOT / d).is_dir()]
    cmd = [sys.executable, '-m', 'ruff', 'check', '--no-cache', *dirs]
    result = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
