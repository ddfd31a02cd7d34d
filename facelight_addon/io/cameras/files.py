"""Reading a camera file whole, with FaceLightError naming it when it is missing, unreadable or
not UTF-8 text."""

from __future__ import annotations

from pathlib import Path

from ...base.errors import FaceLightError


def read_text(path: Path) -> str:
    try:
        return Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FaceLightError("file not found", str(path)) from None
    except UnicodeDecodeError:
        raise FaceLightError("not a UTF-8 text file", str(path)) from None
    except OSError as err:
        raise FaceLightError(f"cannot read: {err.strerror}", str(path)) from None


def read_bytes(path: Path) -> bytes:
    try:
        return Path(path).read_bytes()
    except FileNotFoundError:
        raise FaceLightError("file not found", str(path)) from None
    except OSError as err:
        raise FaceLightError(f"cannot read: {err.strerror}", str(path)) from None
