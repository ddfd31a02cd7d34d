"""What both intensity calibrations return (`IntensityCalibration`: point positions and RGB
intensities per bar), the point positions themselves, the per-bar comparison of two
calibrations and their writing into a `Lights`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from ...base.errors import FaceLightError
from ..model import BarLight, Lights, Rectangle

DEFAULT_POINTS = 10


@dataclass
class IntensityCalibration:
    """Point-light intensities of every bar from one calibration.

    positions (B, L, 3), intensities (B, L, 3) RGB; `seen` (B, L) whether any data constrained
    the point; `diagnostics` per-method numbers (pixels used, residuals, masks, timings, scale).
    """

    method: str
    names: list[str]
    positions: np.ndarray
    intensities: np.ndarray
    seen: np.ndarray
    diagnostics: dict = field(default_factory=dict)
    success: bool = True
    message: str = ""

    def totals(self) -> np.ndarray:
        """Per-bar total intensity (B, 3)."""
        return self.intensities.sum(axis=1)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise FaceLightError(f"calibration {self.method!r} has no bar named {name!r}") from None

    def to_dict(self) -> dict:
        return {"method": self.method, "success": self.success, "message": self.message,
                "bars": {n: {"total": self.totals()[b].tolist(), "points": self.intensities[b].tolist(),
                             "seen": self.seen[b].tolist()} for b, n in enumerate(self.names)},
                "diagnostics": _jsonable(self.diagnostics)}


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


def check_rects(names: Sequence[str], rects: Sequence[Rectangle]) -> None:
    if len(names) != len(rects):
        raise FaceLightError(f"{len(names)} bar names for {len(rects)} rectangles")
    if len(set(names)) != len(names):
        raise FaceLightError("bar names are not unique")
    for n, r in zip(names, rects):
        if not (r.width > 0 and r.height > 0):
            raise FaceLightError(f"bar {n!r}: width and height must be positive (got {r.width}, {r.height})")
        if not (np.all(np.isfinite(r.center)) and np.all(np.isfinite(r.rotation))):
            raise FaceLightError(f"bar {n!r}: centre or rotation is NaN/inf")


def point_positions(rects: Sequence[Rectangle], points_per_bar: int = DEFAULT_POINTS) -> np.ndarray:
    """(B, L, 3) point-light positions, `Rectangle.sample_points` of each bar."""
    return np.stack([r.sample_points(points_per_bar) for r in rects]) if rects else np.zeros((0, points_per_bar, 3))


# --- comparisons and output ------------------------------------------------------------------
def compare(a: IntensityCalibration, b: IntensityCalibration) -> dict:
    """Per-bar disagreement of b against a, in per cent of a's total (mean over RGB), and the
    per-channel values: {bar: {"percent": x, "percent_rgb": [..], "total_a": .., "total_b": ..}}."""
    out = {}
    ta, tb = a.totals(), b.totals()
    for i, name in enumerate(a.names):
        j = b.index(name)
        with np.errstate(divide="ignore", invalid="ignore"):
            rgb = np.where(ta[i] > 0, 100.0 * (tb[j] - ta[i]) / np.where(ta[i] > 0, ta[i], 1.0), np.nan)
        pct = float(100.0 * (tb[j].mean() - ta[i].mean()) / ta[i].mean()) if ta[i].mean() > 0 else float("nan")
        out[name] = {"percent": pct, "percent_rgb": rgb.tolist(), "total_a": ta[i].tolist(), "total_b": tb[j].tolist()}
    return out


def apply_to_lights(lights: Lights, calib: IntensityCalibration, rects: Sequence[Rectangle] | None = None) -> Lights:
    """A copy of `lights` whose bars carry the calibration's points (positions and intensities);
    bars missing from `lights` are added when `rects` (in the calibration's order) is given."""
    bars = []
    have = {b.name: b for b in lights.bars}
    for i, name in enumerate(calib.names):
        if name in have:
            old = have[name]
            rect = old.rect
            extra = dict(old.extra)
            res = old.residual_px
        elif rects is not None:
            rect, extra, res = rects[i], {}, 0.0
        else:
            raise FaceLightError(f"lights have no bar named {name!r}")
        extra["intensity_method"] = calib.method
        bars.append(BarLight(name, rect, calib.positions[i].copy(), calib.intensities[i].copy(), res, extra))
    names = set(calib.names)
    bars += [b for b in lights.bars if b.name not in names]
    return Lights(lights.sphere_center, lights.sphere_radius, bars, lights.envmap, dict(lights.extra))
