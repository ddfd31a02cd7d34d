"""Near-field light model: LED bars as oriented rectangles holding point lights, the distant
environment-map baseline, and `lights.json` (design.md "Outputs"; the field names are fixed).

Units: positions in metres; a point light's `intensity` is radiant intensity along the bar normal
in the photos' units (a point at distance d lit head-on receives irradiance intensity / d²), with
a cosine fall-off about the normal. The bar normal points from the bar towards the face.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..base.atomic import write_json_atomic
from ..base.errors import FaceLightError

LIGHTS_VERSION = 1
#: corner order of a bar in its local (width, height) frame; the same in annotations and here
CORNER_SIGNS = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])


@dataclass
class Rectangle:
    """An LED bar's emitting rectangle. `rotation` columns: width axis, height axis, normal."""

    center: np.ndarray
    rotation: np.ndarray
    width: float
    height: float

    @property
    def width_axis(self) -> np.ndarray:
        return self.rotation[:, 0]

    @property
    def height_axis(self) -> np.ndarray:
        return self.rotation[:, 1]

    @property
    def normal(self) -> np.ndarray:
        return self.rotation[:, 2]

    def corners(self) -> np.ndarray:
        """(4, 3) corners in the annotation order."""
        local = CORNER_SIGNS * np.array([self.width, self.height])
        return self.center + local[:, :1] * self.width_axis + local[:, 1:] * self.height_axis

    def sample_points(self, count: int) -> np.ndarray:
        """`count` points uniformly inside: cell centres of an n_w x n_h grid, n_w * n_h = count,
        with cells as square as the divisors of `count` allow."""
        n_w = grid_columns(count, self.width, self.height)
        n_h = count // n_w
        u = (np.arange(n_w) + 0.5) / n_w - 0.5
        v = (np.arange(n_h) + 0.5) / n_h - 0.5
        uu, vv = np.meshgrid(u * self.width, v * self.height)
        return self.center + uu.reshape(-1, 1) * self.width_axis + vv.reshape(-1, 1) * self.height_axis


def grid_columns(count: int, width: float, height: float) -> int:
    if count < 1:
        raise FaceLightError(f"points per bar must be at least 1 (got {count})")
    target = np.sqrt(count * width / height)
    divisors = [d for d in range(1, count + 1) if count % d == 0]
    return min(divisors, key=lambda d: (abs(np.log(d / target)), d))


@dataclass
class BarLight:
    name: str
    rect: Rectangle
    positions: np.ndarray  # (L, 3)
    intensities: np.ndarray  # (L, 3) RGB
    residual_px: float = 0.0
    extra: dict = field(default_factory=dict)  # condition numbers, naming source, flags, ...

    def to_dict(self) -> dict:
        r = self.rect
        out = {
            "name": self.name,
            "center": r.center.tolist(),
            "width_axis": r.width_axis.tolist(),
            "height_axis": r.height_axis.tolist(),
            "normal": r.normal.tolist(),
            "width": float(r.width),
            "height": float(r.height),
            "points": [{"position": p.tolist(), "intensity": i.tolist()}
                       for p, i in zip(self.positions, self.intensities)],
            "residual_px": float(self.residual_px),
        }
        out.update(self.extra)
        return out


@dataclass
class EnvMap:
    """Distant lights: unit directions (towards the lights) and RGB intensities (irradiance
    on a surface facing the direction)."""

    directions: np.ndarray  # (N, 3)
    intensities: np.ndarray  # (N, 3)

    def to_dict(self) -> dict:
        return {"directions": self.directions.tolist(), "intensities": self.intensities.tolist()}


@dataclass
class Lights:
    sphere_center: np.ndarray
    sphere_radius: float
    bars: list[BarLight]
    envmap: EnvMap | None = None
    extra: dict = field(default_factory=dict)

    def bar(self, name: str) -> BarLight:
        for b in self.bars:
            if b.name == name:
                return b
        raise FaceLightError(f"lights have no bar named {name!r}")

    def to_dict(self) -> dict:
        out = {
            "version": LIGHTS_VERSION,
            "sphere": {"center": np.asarray(self.sphere_center).tolist(), "radius": float(self.sphere_radius)},
            "bars": [b.to_dict() for b in self.bars],
            "envmap": self.envmap.to_dict() if self.envmap is not None else None,
        }
        out.update(self.extra)
        return out

    def point_lights(self, bar_names=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All point lights of the given bars: positions (P, 3), intensities (P, 3), normals (P, 3)."""
        bars = self.bars if bar_names is None else [self.bar(n) for n in bar_names]
        if not bars:
            return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3))
        pos = np.concatenate([b.positions for b in bars])
        inten = np.concatenate([b.intensities for b in bars])
        nrm = np.concatenate([np.broadcast_to(b.rect.normal, b.positions.shape) for b in bars])
        return pos, inten, nrm


def save_lights(lights: Lights, path: str | Path) -> Path:
    return write_json_atomic(path, lights.to_dict())


def _vec(doc, key, where, n=3) -> np.ndarray:
    v = doc.get(key)
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape != (n,) or not np.all(np.isfinite(a)):
        raise FaceLightError(f"{where}.{key} is {v!r:.60}, expected {n} finite numbers")
    return a


def load_lights(path: str | Path) -> Lights:
    """Read lights.json; malformed fields give one FaceLightError naming the file and field."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FaceLightError("lights file not found", str(path)) from None
    except json.JSONDecodeError as err:
        raise FaceLightError(f"line {err.lineno} column {err.colno}: invalid JSON: {err.msg}", str(path)) from None
    try:
        if not isinstance(doc, dict) or doc.get("version") != LIGHTS_VERSION:
            raise FaceLightError(f"version is {doc.get('version') if isinstance(doc, dict) else doc!r}, "
                                 f"expected {LIGHTS_VERSION}")
        sphere = doc.get("sphere") or {}
        center = _vec(sphere, "center", "sphere")
        radius = float(sphere.get("radius", 0.0))
        bars = []
        for i, b in enumerate(doc.get("bars") or []):
            w = f"bars[{i}]"
            R = np.stack([_vec(b, "width_axis", w), _vec(b, "height_axis", w), _vec(b, "normal", w)], axis=1)
            if np.abs(R.T @ R - np.eye(3)).max() > 1e-6:
                raise FaceLightError(f"{w}: width_axis, height_axis and normal are not orthonormal")
            rect = Rectangle(_vec(b, "center", w), R, float(b["width"]), float(b["height"]))
            pts = b.get("points") or []
            pos = np.array([_vec(p, "position", f"{w}.points[{k}]") for k, p in enumerate(pts)]).reshape(-1, 3)
            inten = np.array([_vec(p, "intensity", f"{w}.points[{k}]") for k, p in enumerate(pts)]).reshape(-1, 3)
            known = {"name", "center", "width_axis", "height_axis", "normal", "width", "height", "points", "residual_px"}
            bars.append(BarLight(str(b["name"]), rect, pos, inten, float(b.get("residual_px", 0.0)),
                                 {k: v for k, v in b.items() if k not in known}))
        env = doc.get("envmap")
        envmap = None
        if env:
            d = np.asarray(env["directions"], dtype=np.float64).reshape(-1, 3)
            I = np.asarray(env["intensities"], dtype=np.float64).reshape(-1, 3)
            if d.shape != I.shape:
                raise FaceLightError(f"envmap has {len(d)} directions but {len(I)} intensities")
            envmap = EnvMap(d, I)
        extra = {k: v for k, v in doc.items() if k not in ("version", "sphere", "bars", "envmap")}
        return Lights(center, radius, bars, envmap, extra)
    except FaceLightError as err:
        raise FaceLightError(err.message, str(path)) from None
    except (KeyError, TypeError, ValueError) as err:
        raise FaceLightError(f"malformed lights file: {err!r:.80}", str(path)) from None
