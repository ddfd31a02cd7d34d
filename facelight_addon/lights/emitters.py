"""LED bars as rectangular area emitters: the pose, radiance and power a renderer's area light needs
(Blender's convention, without bpy: blender_render.lights_scene and compare_render make the lights).

Pose. An area light is the rectangle |x| <= size/2, |y| <= size_y/2 of its local XY plane and
emits along its local -Z. A bar's `Rectangle` has columns width axis w, height axis h and normal n
(towards the face). The light's rotation columns are (w, h, -n) when that frame is right-handed
(det(w, h, n) = -1, what the light fit writes), else (w, -h, -n): the same rectangle (it is
symmetric about its centre) with local -Z = n either way; size = width along local X, size_y =
height along local Y (`bar_matrix`).

Power. The points of a bar have radiant intensity I_k along n (photo units, cosine fall-off:
Lambertian). A Lambertian rectangle of area A = w h and radiance L has radiant intensity L A along
its normal, so L = sum_k I_k / A (RGB) and, with Blender's area-light convention (radiance =
colour * power / (pi A), `normalize` on; docs/compare.md, tests/test_cycles_units.py),
P = pi w h L = pi sum_k I_k per channel; energy = max over RGB, colour = P / energy (`bar_power`,
`energy_color`). Bars whose points are the cell centres of a grid on the rectangle
(Rectangle.sample_points) and whose intensities differ become one emitter per cell, so a render
keeps the fitted variation along the bar (`bar_emitters`).
"""

from __future__ import annotations

import numpy as np

from .model import BarLight, grid_columns


def bar_matrix(rect, center=None) -> np.ndarray:
    """4x4 matrix_world of a bar's area light: local X = width axis, local -Z = normal; at `center`
    (default: the rectangle's centre)."""
    w = np.asarray(rect.width_axis, dtype=np.float64)
    h = np.asarray(rect.height_axis, dtype=np.float64)
    n = np.asarray(rect.normal, dtype=np.float64)
    if np.linalg.det(np.stack([w, h, -n], axis=1)) < 0:
        h = -h  # left-handed (w, h, -n): the same rectangle, mirrored along its height
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2] = w, h, -n
    m[:3, 3] = np.asarray(rect.center if center is None else center, dtype=np.float64)
    return m


def _intensities(bar: BarLight) -> np.ndarray:
    """(L, 3) radiant intensities of a bar's points, negative values clipped to 0."""
    return np.maximum(np.asarray(bar.intensities, dtype=np.float64).reshape(-1, 3), 0.0)


def bar_power(bar: BarLight) -> tuple[np.ndarray, np.ndarray]:
    """(radiance L (RGB), power P = pi w h L (RGB)) of a bar from its points' intensities."""
    r = bar.rect
    L = _intensities(bar).sum(axis=0) / (r.width * r.height)
    return L, np.pi * r.width * r.height * L


def energy_color(P: np.ndarray) -> tuple[float, tuple]:
    """A light's (energy, colour) from its RGB power: energy = max over RGB, colour = P / energy."""
    ref = float(P.max())
    if ref <= 0:
        return 0.0, (1.0, 1.0, 1.0)
    return ref, tuple((P / ref).tolist())


def bar_emitters(bar: BarLight) -> tuple[list[tuple[float, float, np.ndarray, np.ndarray]], str]:
    """(width, height, RGB radiance, 4x4 matrix_world) of the area lights of one bar, and 'uniform'
    or 'cells'. Radiance from the points' radiant intensities: L = sum I / area (Lambertian)."""
    r = bar.rect
    I = _intensities(bar)
    count = len(I)
    if count > 1 and np.ptp(I, axis=0).max() > 1e-3 * max(I.max(), 1e-30):
        grid = r.sample_points(count)
        d = np.linalg.norm(bar.positions[:, None, :] - grid[None, :, :], axis=-1)
        match = d.argmin(axis=1)
        n_w = grid_columns(count, r.width, r.height)
        cw, ch = r.width / n_w, r.height / (count // n_w)
        if len(set(match.tolist())) == count and d.min(axis=1).max() < 1e-3 * min(cw, ch):
            return [(cw, ch, I[i] / (cw * ch), bar_matrix(r, grid[match[i]])) for i in range(count)], "cells"
    L, _ = bar_power(bar)
    return [(r.width, r.height, L, bar_matrix(r))], "uniform"
