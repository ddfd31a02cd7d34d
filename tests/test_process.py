"""base/process.py: peak memory of this process and of a child, and the machine's memory, in
bytes on every OS (Linux reports ru_maxrss in KiB, macOS in bytes; Windows has neither)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from facelight_addon.base import process

MIB = 2 ** 20


def test_maxrss_units_per_os():
    assert process.maxrss_bytes(1000, platform="linux") == 1024000
    assert process.maxrss_bytes(1000, platform="darwin") == 1000


def test_peak_of_this_process_covers_what_it_touched():
    before = process.peak_rss_bytes()
    a = np.ones(300 * MIB // 8)  # 300 MiB, every page written
    assert process.peak_rss_bytes() >= max(before, 300 * MIB)
    del a


def test_peak_and_exit_code_of_a_child():
    code = "import numpy as np, sys; a = np.ones(400 * 2**20 // 8); sys.exit(3)"
    proc = subprocess.Popen([sys.executable, "-c", code])
    rc, peak = process.wait_with_peak(proc)
    assert rc == 3 and proc.returncode == 3
    assert 400 * MIB <= peak < 2 * 2 ** 30  # the child's own peak, not this process's


def test_physical_memory_matches_the_kernel():
    total = process.physical_memory_bytes()
    meminfo = Path("/proc/meminfo")
    if meminfo.exists():
        kib = int(next(line.split()[1] for line in meminfo.read_text().splitlines() if line.startswith("MemTotal")))
        assert abs(total - kib * 1024) <= 4096 * 1024  # sysconf counts whole pages
    assert total > 256 * MIB
