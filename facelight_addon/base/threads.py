"""How many threads the core's own pools use (texel ranges, shadow rays, EXR chunks).

By default the cores this process may run on, at most 4 (the fit's stages gained nothing beyond
4 when measured). A batch step pins its child with FACELIGHT_THREADS, with the BLAS and numba
variables, so that N workers times M threads fit the machine's cores; a render farm can set it too.
"""

from __future__ import annotations

import os

__all__ = ["THREADS_ENV", "default_threads", "available_cores"]

THREADS_ENV = "FACELIGHT_THREADS"
MAX_DEFAULT_THREADS = 4


def available_cores() -> int:
    """The cores this process may run on: its CPU affinity where the OS has one (Linux: a
    container's or a farm job's cpuset), else all of them."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except (AttributeError, OSError):  # macOS and Windows have no sched_getaffinity
        return os.cpu_count() or 1


def default_threads() -> int:
    """FACELIGHT_THREADS when it is a whole number >= 1, else min(available cores, 4)."""
    value = os.environ.get(THREADS_ENV, "").strip()
    if value.isdigit() and int(value) >= 1:
        return int(value)
    return min(available_cores(), MAX_DEFAULT_THREADS)
