"""Sub-pixel outline primitives of the quad fits: the iso-contour of a patch's bilinear
interpolant (exact crossings on a denser grid), trimmed polynomial fits, batched Horner
evaluation, the even-odd point-in-polygon test."""

from __future__ import annotations

import numpy as np

from ...base.vectors import unit


def _interp_matrix(n: int, up: int) -> np.ndarray:
    """Linear interpolation from n samples to (n - 1) * up + 1 samples (exact sub-grid)."""
    x = np.arange((n - 1) * up + 1) / up
    i0 = np.minimum(np.floor(x).astype(int), n - 2) if n > 1 else np.zeros(x.size, int)
    f = x - i0
    M = np.zeros((x.size, n))
    M[np.arange(x.size), i0] = 1.0 - f
    if n > 1:
        M[np.arange(x.size), i0 + 1] += f
    return M


def _bilinear_upsample(patch: np.ndarray, up: int) -> np.ndarray:
    """The bilinear interpolant of `patch` on a grid `up` times denser (tensor product)."""
    return _interp_matrix(patch.shape[0], up) @ patch @ _interp_matrix(patch.shape[1], up).T


def iso_contour_points(patch: np.ndarray, level: float, up: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Points (x, y) where the bilinear interpolant of `patch` crosses `level` along the lines of
    a grid `up` times denser (pixel-centre coordinates of the patch), and the outward unit normal
    there (towards lower values). Along a grid line the bilinear surface is linear inside each
    cell, so the crossings are exact for it."""
    z = _bilinear_upsample(patch, up) - level
    gy, gx = np.gradient(z)
    pts, nrm = [], []
    # crossings along rows (between (i, j) and (i, j + 1)), then along columns
    for axis in (1, 0):
        a = z[:, :-1] if axis == 1 else z[:-1, :]
        b = z[:, 1:] if axis == 1 else z[1:, :]
        i, j = np.nonzero((a >= 0) != (b >= 0))
        fa, fb = a[i, j], b[i, j]
        f = fa / (fa - fb)
        if axis == 1:
            x, y = j + f, i.astype(np.float64)
            g = np.stack([(1 - f) * gx[i, j] + f * gx[i, j + 1], (1 - f) * gy[i, j] + f * gy[i, j + 1]], axis=1)
        else:
            x, y = j.astype(np.float64), i + f
            g = np.stack([(1 - f) * gx[i, j] + f * gx[i + 1, j], (1 - f) * gy[i, j] + f * gy[i + 1, j]], axis=1)
        pts.append(np.stack([x, y], axis=1) / up)
        nrm.append(-unit(g))
    return np.concatenate(pts), np.concatenate(nrm)


def polyfit(x, y, deg, iterations=3):
    """Least-squares polynomial with trimming of gross outliers; returns (coeffs, rms, inliers)."""
    deg = int(min(deg, max(x.size - 1, 0)))
    keep = np.ones(x.size, bool)
    for _ in range(iterations):
        c = np.polyfit(x[keep], y[keep], deg)
        r = y - np.polyval(c, x)
        rms = float(np.sqrt(np.mean(r[keep] ** 2)))
        new = np.abs(r) <= max(3.0 * rms, 0.15)
        if new.sum() <= deg or np.array_equal(new, keep):
            break
        keep = new
    return c, rms, keep


def pad(coeffs) -> np.ndarray:
    """Polynomial coefficient vectors (highest power first) padded to one (n, deg + 1) array."""
    n = max(max(len(c) for c in coeffs), 1)
    out = np.zeros((len(coeffs), n))
    for i, c in enumerate(coeffs):
        if len(c):
            out[i, n - len(c):] = c
    return out


def horner(C: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Row i of C evaluated at x[i]."""
    v = np.zeros_like(x, dtype=np.float64)
    for j in range(C.shape[1]):
        v = v * x + C[:, j]
    return v


def inside_polygon(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd rule, vectorized over points and polygon edges."""
    x0, y0 = poly[:, 0], poly[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    px, py = pts[:, :1], pts[:, 1:]
    crosses = (y0 > py) != (y1 > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        xi = x0 + (py - y0) * (x1 - x0) / (y1 - y0)
    return np.sum(crosses & (px < xi), axis=1) % 2 == 1
