"""What the benchmarks share: where the sample capture and the repository are, their list options,
and how a figure is written in their tables."""

from __future__ import annotations

import math
from pathlib import Path

from ..base.errors import FaceLightError

#: the core package's folder and the repository (or extension) folder that holds it
CORE_DIR = Path(__file__).resolve().parents[1]
REPO_ROOT = CORE_DIR.parent


def default_capture_path() -> Path:
    """The embedded sample capture (made by `make sample` when missing)."""
    return REPO_ROOT / "sample_scenes" / "sample"


def parse_list(text, kind, what: str) -> list:
    """A comma-separated option (--views 4,8,12) as a list of `kind`; a one-line error naming it."""
    try:
        vals = [kind(s.strip()) for s in str(text).split(",") if s.strip()]
    except ValueError:
        raise FaceLightError(f"--{what} must be a comma-separated list (got {text!r})") from None
    if not vals:
        raise FaceLightError(f"--{what} is empty")
    return vals


def table_cell(x, fmt: str = "{:.2f}", none: str = "–") -> str:
    """A figure in a benchmark table: `fmt` filled, `none` for a missing or non-finite value."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return none
    return fmt.format(x)
