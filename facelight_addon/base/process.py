"""Memory figures of this process, of a child and of the machine, on Linux, macOS and Windows.

fit.json's `peak_memory_bytes`, batch.json's `peak_rss_bytes` and the batch's worker plan need
them. The `resource` module and `os.wait4` exist only on Unix, and there `ru_maxrss` is in KiB on
Linux but in bytes on macOS; Windows has the peak working set (`GetProcessMemoryInfo`) and the
physical memory (`GlobalMemoryStatusEx`) instead, read here through ctypes.
"""

from __future__ import annotations

import ctypes
import os
import subprocess
import sys
import threading
import time

try:
    import resource
except ImportError:  # Windows: no resource module; the peak comes from GetProcessMemoryInfo
    resource = None

__all__ = ["peak_rss_bytes", "physical_memory_bytes", "wait_with_peak", "maxrss_bytes", "exit_with_parent",
           "PARENT_ENV"]

#: set by a batch step for its child: the pid of the worker whose death must end the child too
PARENT_ENV = "FACELIGHT_EXIT_WITH_PARENT"

_WINDOWS = sys.platform.startswith("win")


def maxrss_bytes(ru_maxrss: int, platform: str = sys.platform) -> int:
    """getrusage's ru_maxrss in bytes: macOS reports bytes, Linux and the BSDs KiB."""
    return int(ru_maxrss) if platform == "darwin" else int(ru_maxrss) * 1024


class _ProcessMemoryCounters(ctypes.Structure):  # PROCESS_MEMORY_COUNTERS (psapi.h)
    _fields_ = [("cb", ctypes.c_ulong), ("PageFaultCount", ctypes.c_ulong),
                ("PeakWorkingSetSize", ctypes.c_size_t), ("WorkingSetSize", ctypes.c_size_t),
                ("QuotaPeakPagedPoolUsage", ctypes.c_size_t), ("QuotaPagedPoolUsage", ctypes.c_size_t),
                ("QuotaPeakNonPagedPoolUsage", ctypes.c_size_t), ("QuotaNonPagedPoolUsage", ctypes.c_size_t),
                ("PagefileUsage", ctypes.c_size_t), ("PeakPagefileUsage", ctypes.c_size_t)]


def _windows_peak(handle) -> int | None:
    """The peak working set of the process `handle` (Windows), or None when it cannot be read."""
    counters = _ProcessMemoryCounters()
    counters.cb = ctypes.sizeof(counters)
    kernel32 = ctypes.WinDLL("kernel32", use_last_error=True)  # K32GetProcessMemoryInfo: Windows 7+
    kernel32.K32GetProcessMemoryInfo.argtypes = [ctypes.c_void_p, ctypes.POINTER(_ProcessMemoryCounters),
                                                 ctypes.c_ulong]
    if not kernel32.K32GetProcessMemoryInfo(ctypes.c_void_p(int(handle)), ctypes.byref(counters), counters.cb):
        return None
    return int(counters.PeakWorkingSetSize)


def peak_rss_bytes() -> int:
    """This process's peak resident memory so far, in bytes (0 when the OS does not say)."""
    if _WINDOWS:
        kernel32 = ctypes.WinDLL("kernel32")
        kernel32.GetCurrentProcess.restype = ctypes.c_void_p
        return _windows_peak(kernel32.GetCurrentProcess()) or 0
    return maxrss_bytes(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


class _MemoryStatusEx(ctypes.Structure):  # MEMORYSTATUSEX (sysinfoapi.h)
    _fields_ = [("dwLength", ctypes.c_ulong), ("dwMemoryLoad", ctypes.c_ulong),
                ("ullTotalPhys", ctypes.c_ulonglong), ("ullAvailPhys", ctypes.c_ulonglong),
                ("ullTotalPageFile", ctypes.c_ulonglong), ("ullAvailPageFile", ctypes.c_ulonglong),
                ("ullTotalVirtual", ctypes.c_ulonglong), ("ullAvailVirtual", ctypes.c_ulonglong),
                ("ullAvailExtendedVirtual", ctypes.c_ulonglong)]


def physical_memory_bytes() -> int | None:
    """The machine's physical memory in bytes, or None when the OS does not say."""
    if _WINDOWS:
        status = _MemoryStatusEx()
        status.dwLength = ctypes.sizeof(status)
        if ctypes.WinDLL("kernel32").GlobalMemoryStatusEx(ctypes.byref(status)):
            return int(status.ullTotalPhys)
        return None
    try:  # Linux and macOS both have these
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def wait_with_peak(proc: subprocess.Popen) -> tuple[int, int | None]:
    """Wait for `proc`; (its exit code, its peak resident memory in bytes or None). Unix: wait4's
    rusage of that child alone (on Linux a forked child's peak also counts the parent's pages it
    held before exec, so it is at least the parent's size at the fork). Windows: the child's peak
    working set, read from its process handle, which Popen keeps open after the wait."""
    if _WINDOWS:
        code = proc.wait()
        handle = getattr(proc, "_handle", None)
        return code, (_windows_peak(handle) if handle is not None else None)
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    return proc.returncode, maxrss_bytes(usage.ru_maxrss)


def _parent_alive_check(parent: int):
    """A function that says whether process `parent` still runs. POSIX: the child is re-parented
    when its parent dies, so getppid() changes. Windows: getppid() keeps the dead parent's pid, so
    a handle to the parent, opened now, is waited on without blocking."""
    if not _WINDOWS:
        return lambda: os.getppid() == parent
    kernel32 = ctypes.WinDLL("kernel32")
    kernel32.OpenProcess.restype = ctypes.c_void_p
    handle = kernel32.OpenProcess(0x00100000, False, parent)  # SYNCHRONIZE
    if not handle:
        return lambda: False  # already gone
    kernel32.WaitForSingleObject.argtypes = [ctypes.c_void_p, ctypes.c_ulong]
    return lambda: kernel32.WaitForSingleObject(handle, 0) != 0  # WAIT_OBJECT_0: it has exited


def exit_with_parent(parent: int, poll_seconds: float = 1.0) -> threading.Thread | None:
    """End this process (exit code 137, as a SIGKILL) soon after process `parent` dies: a batch
    step's child must not go on writing outputs after Dask has given its step to another worker.
    Linux also has PR_SET_PDEATHSIG (batch.steps); this daemon thread covers macOS and Windows.
    Nothing is watched when `parent` is not this process's parent (a variable inherited by a
    grandchild): None."""
    if os.getppid() != parent:
        return None
    alive = _parent_alive_check(parent)

    def watch():
        while alive():
            time.sleep(poll_seconds)
        print(f"facelight: error: the batch worker (pid {parent}) that started this step is gone; stopping",
              file=sys.stderr, flush=True)
        os._exit(137)

    t = threading.Thread(target=watch, name="facelight-exit-with-parent", daemon=True)
    t.start()
    return t
