"""Atomic outputs: write to a temporary sibling, then rename, so a failed or cancelled run never
leaves a half-written file or folder in place of an earlier good one.

The temporary is always beside its destination, never in the system's temporary folder: a rename
is atomic only within one volume, and on Windows %TEMP% is often on another drive than the
captures. Text is written as UTF-8 with '\n' line ends, so the same output has the same bytes on
every OS. On Windows a rename can fail for a moment while another process (an indexer, a virus
scanner, an image viewer) has just opened the file: `replace` retries it briefly there.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

from .paths import windows_long_path

#: tries of a rename that Windows refuses with a sharing violation (0.05 s doubling: ~1.5 s in all)
REPLACE_ATTEMPTS = 5
_WINDOWS = os.name == "nt"
#: what a temporary sibling adds to a path's length: "." + name + mkstemp's 8 characters + ".tmp"
_TEMP_MARGIN = 16


def _long(path: str | os.PathLike) -> Path:
    """`path` as Windows opens it however long it is, its temporary sibling included (the \\?\
    prefix from MAX_PATH, base.paths.windows_long_path); elsewhere `path` itself."""
    if not _WINDOWS:
        return Path(path)
    full = os.path.abspath(path)
    return Path(windows_long_path(full, margin=_TEMP_MARGIN + len(os.path.basename(full))))


def replace(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """os.replace, retried on Windows while PermissionError says another process holds the file
    open; elsewhere a PermissionError is a real one and raises at once."""
    for attempt in range(REPLACE_ATTEMPTS):
        try:
            os.replace(src, dst)
            return
        except PermissionError:
            if not _WINDOWS or attempt == REPLACE_ATTEMPTS - 1:
                raise
            time.sleep(0.05 * 2 ** attempt)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None):
    """Yield a temporary path beside `path`; on success rename it over `path`, on error delete it.

    `suffix` keeps the extension for writers that infer the format from it (OpenEXR does not).
    """
    path = _long(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix if suffix is not None else path.suffix + ".tmp",
                               dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8", newline="\n")  # the same bytes on every OS
    return Path(path)


def write_json_atomic(path: str | os.PathLike, obj, indent: int | None = 1) -> Path:
    """JSON with NaN refused (allow_nan=False): a NaN in an output is a bug, not data."""
    return write_text_atomic(path, json.dumps(obj, indent=indent, allow_nan=False) + "\n")


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike):
    """Yield a temporary folder beside `path`; on success it replaces `path` whole.

    The previous folder (if any) is moved aside and deleted only after the new one is in place;
    if the new one cannot be moved in, the previous one is moved back, so `path` keeps what it held.
    """
    path = _long(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    try:
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=path.parent))
            os.rmdir(old)
            replace(path, old)
        replace(tmp, path)
    except BaseException:
        if old is not None and old.exists() and not path.exists():
            os.replace(old, path)  # the earlier results back where they were
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
