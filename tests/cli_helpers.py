"""The command line from tests, in a child process (as a pipeline script runs it)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def report_cli(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "facelight_addon", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def report_ok(proc):
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc
