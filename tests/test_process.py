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
    # at least what the child touched; no upper bound: on Linux a forked child's ru_maxrss also
    # counts the parent's pages it held before exec (a 3 GB pytest process gives 2.9 GB here)
    assert peak >= 400 * MIB


def test_physical_memory_matches_the_kernel():
    total = process.physical_memory_bytes()
    meminfo = Path("/proc/meminfo")
    if meminfo.exists():
        kib = int(next(line.split()[1] for line in meminfo.read_text().splitlines() if line.startswith("MemTotal")))
        assert abs(total - kib * 1024) <= 4096 * 1024  # sysconf counts whole pages
    assert total > 256 * MIB


def test_a_child_stops_soon_after_its_parent_dies(tmp_path):
    """exit_with_parent: a batch step's child must not outlive the worker that started it (Dask
    gives the step to another worker, which would write the same outputs). A parent starts a child
    that watches it, then dies by SIGKILL; the child ends within a few polls."""
    import os
    import signal
    import time

    pidfile = tmp_path / "child.pid"
    child = ("import sys, time; sys.path.insert(0, %r); from facelight_addon.base.process import exit_with_parent; "
             "import os; open(%r, 'w').write(str(os.getpid())); exit_with_parent(int(sys.argv[1]), 0.2); "
             "time.sleep(60)") % (str(Path(__file__).resolve().parents[1]), str(pidfile))
    parent = ("import os, subprocess, sys, time; subprocess.Popen([sys.executable, '-c', %r, str(os.getpid())]); "
              "time.sleep(60)") % child
    p = subprocess.Popen([sys.executable, "-c", parent])
    for _ in range(100):
        if pidfile.exists() and pidfile.read_text():
            break
        time.sleep(0.1)
    pid = int(pidfile.read_text())
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    t0 = time.monotonic()
    while time.monotonic() - t0 < 10:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            break
        try:  # reaped by init once it exits; a zombie of ours it is not
            if Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z":
                break
        except FileNotFoundError:
            break
        time.sleep(0.1)
    else:
        os.kill(pid, signal.SIGKILL)
        raise AssertionError("the child outlived its parent by 10 s")
    assert time.monotonic() - t0 < 3


def test_an_inherited_parent_variable_is_not_watched():
    """A grandchild that inherited the variable sees another parent: it is not stopped."""
    import os

    assert process.exit_with_parent(os.getppid() + 12345) is None
    t = process.exit_with_parent(os.getppid(), poll_seconds=0.05)
    assert t is not None and t.daemon and t.is_alive()  # our real parent runs: the watcher waits
