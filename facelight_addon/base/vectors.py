"""Small vector helpers shared by the geometry of cameras, lights and texels (one copy each)."""

from __future__ import annotations

import numpy as np


def unit(v) -> np.ndarray:
    """v / |v| along the last axis; a zero vector stays zero (no NaN)."""
    v = np.asarray(v)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def tangent_basis(n: np.ndarray, hint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(t1, t2) orthonormal, perpendicular to the unit normals n (N, 3); t1 from `hint` (N, 3),
    or from the x or y axis where the hint is (nearly) parallel to n."""
    t1 = hint - n * np.einsum("ij,ij->i", hint, n)[:, None]
    bad = np.linalg.norm(t1, axis=1) < 1e-6
    if np.any(bad):
        alt = np.where(np.abs(n[bad, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
        t1[bad] = alt - n[bad] * np.einsum("ij,ij->i", alt, n[bad])[:, None]
    t1 = unit(t1)
    return t1, np.cross(n, t1)
