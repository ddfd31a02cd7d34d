"""Analytic, anti-aliased renders of mirror-sphere photos: test images whose exact bar-corner
positions are known (`mirror_sphere.project_reflection`), and quick previews.

Per pixel, `supersample` x `supersample` stratified sub-samples (one per cell of a regular grid,
placed without jitter so renders are deterministic; see `subsample_offsets`) are averaged with a
box filter: each sub-sample's camera
ray (distortion included, `Camera.rays`) hits the sphere, reflects (physics.md "Mirror sphere"),
and meets the nearest emitting rectangle from its emitting side (radiance `L`), else the
environment (a constant or a function of the reflected direction). Rays that miss the sphere see
the `background` (a constant or a function of the ray direction). Bars are seen only in the
mirror (their direct view by the camera is not rendered) and the sphere is a perfect mirror with
reflectance `reflectance`.

Only the pixels of the sphere's image (its bounding box plus a margin) are ray traced; the rest of
the image is the background. All float64 internally, vectorized over chunks of sub-samples.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
from scipy.ndimage import binary_dilation

from ..base.errors import FaceLightError
from ..geometry.camera import Camera
from ..lights.mirror_sphere import outline_pixels, ray_sphere, reflect
from ..lights.model import Rectangle

#: sub-samples traced at once (bounds memory: ~20 arrays of this many 3-vectors)
_CHUNK = 1 << 18

Shade = float | Sequence[float] | Callable[[np.ndarray], np.ndarray]


def _shade(value: Shade, dirs: np.ndarray, channels: int) -> np.ndarray:
    """Evaluate a constant or a callable of unit directions (N, 3) as (N, channels)."""
    if callable(value):
        out = np.asarray(value(dirs), dtype=np.float64)
        if out.ndim == 1:
            out = out[:, None]
    else:
        out = np.asarray(value, dtype=np.float64).reshape(1, -1)
    if out.shape[-1] not in (1, channels):
        raise FaceLightError(f"mirror render: a shade with {out.shape[-1]} channels for a {channels}-channel image")
    return np.broadcast_to(out, (dirs.shape[0], channels))


def _radiance_table(radiance, n_rects: int) -> np.ndarray:
    """Per-rectangle radiance (n_rects, C) from a scalar, an RGB triple, (n,) or (n, C)."""
    L = np.asarray(radiance, dtype=np.float64)
    if L.ndim == 0:
        return np.full((n_rects, 1), float(L))
    if L.ndim == 1 and L.size == n_rects and n_rects != 3:
        return L[:, None].copy()
    if L.ndim == 1 and L.size in (1, 3):
        return np.broadcast_to(L, (n_rects, L.size)).copy()
    if L.ndim == 2 and L.shape[0] == n_rects:
        return L.copy()
    raise FaceLightError(f"mirror render: radiance of shape {L.shape} does not fit {n_rects} rectangles")


def subsample_offsets(s: int, pattern: str = "rooks") -> np.ndarray:
    """(s*s, 2) sub-sample offsets from the pixel centre, one per cell of an s x s grid.

    "grid": cell centres. "rooks" (default): cell (i, j) holds x = (j s + i + 1/2) / s^2 and
    y = (i s + j + 1/2) / s^2 (minus 1/2), so all s^2 abscissae and all s^2 ordinates differ:
    an axis-aligned edge's coverage then resolves 1/s^2 of a pixel instead of 1/s (a regular grid
    would quantize near-vertical bar edges to 1/s px); along a diagonal, though, its samples fall
    on only ~2s distinct lines. "r2": the first s^2 points of the R2 low-discrepancy sequence
    (x_n = frac(1/2 + n / g), y_n = frac(1/2 + n / g^2), g the plastic number 1.3247...),
    centred: an edge of any direction resolves ~1/s^2 (the edge pass of `render_mirror_sphere`)."""
    i, j = np.mgrid[0:s, 0:s]
    if pattern == "grid":
        x, y = (j + 0.5) / s, (i + 0.5) / s
    elif pattern == "rooks":
        x, y = (j * s + i + 0.5) / (s * s), (i * s + j + 0.5) / (s * s)
    elif pattern == "r2":
        g = 1.32471795724474602596  # the plastic number: x^3 = x + 1
        n = np.arange(s * s)
        x, y = np.modf(0.5 + n / g)[0], np.modf(0.5 + n / (g * g))[0]
        x, y = x - x.mean() + 0.5, y - y.mean() + 0.5
    else:
        raise FaceLightError(f"mirror render: unknown sub-sample pattern {pattern!r} (grid, rooks or r2)")
    return np.stack([x.ravel() - 0.5, y.ravel() - 0.5], axis=1)


def sphere_bbox(cam: Camera, center, radius: float, margin: int = 3) -> tuple[int, int, int, int] | None:
    """Pixel bounding box (x0, y0, x1, y1), inclusive-exclusive, of the sphere's image plus
    `margin` pixels, clipped to the image; None when the sphere is not in view."""
    uv = outline_pixels(cam, center, radius, n=720)
    if not np.all(np.isfinite(uv)):
        return 0, 0, cam.width, cam.height  # sphere spans the camera plane: trace everything
    x0 = max(int(np.floor(uv[:, 0].min())) - margin, 0)
    y0 = max(int(np.floor(uv[:, 1].min())) - margin, 0)
    x1 = min(int(np.ceil(uv[:, 0].max())) + margin + 1, cam.width)
    y1 = min(int(np.ceil(uv[:, 1].max())) + margin + 1, cam.height)
    if x0 >= x1 or y0 >= y1:
        return None
    return x0, y0, x1, y1


def _trace(cam, uv, center, radius, rect_arrays, L, environment, background, reflectance, channels):
    """Radiance (N, C) of sub-sample pixels uv (N, 2), and what each sample sees (N,): the index
    of the bar, -1 the environment, -2 the background (a ray that misses the sphere)."""
    o, d = cam.rays(uv)
    out = np.empty((uv.shape[0], channels))
    t, hit = ray_sphere(o, d, center, radius)
    miss = ~hit
    seen = np.full(uv.shape[0], -2)
    if miss.any():
        out[miss] = _shade(background, d[miss], channels)
    if not hit.any():
        return out, seen
    idx = np.flatnonzero(hit)
    p = o[idx] + t[idx, None] * d[idx]
    n = (p - center) / radius
    r = reflect(d[idx], n)
    C, W, H, N, half = rect_arrays  # (B, 3) x 4, (B, 2)
    # plane of each rectangle: t_b = ((C_b - p) . N_b) / (r . N_b); emitting side faces the ray
    rn = r @ N.T  # (M, B)
    cn = np.einsum("bi,bi->b", C, N)[None, :] - p @ N.T
    with np.errstate(divide="ignore", invalid="ignore"):
        tb = cn / rn
    ok = (rn < 0) & (tb > 0)
    best_t = np.full(idx.size, np.inf)
    best_b = np.full(idx.size, -1)
    for b in range(C.shape[0]):  # a handful of bars; each step is vectorized over rays
        cand = np.flatnonzero(ok[:, b] & (tb[:, b] < best_t))
        if cand.size == 0:
            continue
        q = p[cand] + tb[cand, b, None] * r[cand] - C[b]
        inside = (np.abs(q @ W[b]) <= half[b, 0]) & (np.abs(q @ H[b]) <= half[b, 1])
        cand = cand[inside]
        best_t[cand] = tb[cand, b]
        best_b[cand] = b
    shade = np.empty((idx.size, channels))
    lit = best_b >= 0
    shade[lit] = L[best_b[lit]]
    if (~lit).any():
        shade[~lit] = _shade(environment, r[~lit], channels)
    out[idx] = reflectance * shade
    seen[idx] = best_b
    return out, seen


def _supersampled(cam, px: np.ndarray, sub: np.ndarray, trace) -> tuple[np.ndarray, np.ndarray]:
    """Box-filtered radiance (P, C) of pixels px (P, 2) from the sub-sample offsets `sub`, and
    whether a pixel's samples saw different things (P,)."""
    channels = trace[-1]
    acc = np.zeros((px.shape[0], channels))
    mixed = np.zeros(px.shape[0], bool)
    per = max(1, _CHUNK // sub.shape[0])
    for a in range(0, px.shape[0], per):
        block = px[a : a + per]
        uv = (block[:, None, :] + sub[None, :, :]).reshape(-1, 2)
        val, seen = _trace(cam, uv, *trace)
        acc[a : a + per] = val.reshape(block.shape[0], sub.shape[0], channels).mean(axis=1)
        seen = seen.reshape(block.shape[0], sub.shape[0])
        mixed[a : a + per] = np.any(seen != seen[:, :1], axis=1)
    return acc, mixed


def render_mirror_sphere(cam: Camera, sphere_center, sphere_radius: float, rects: Sequence[Rectangle],
                         radiance=1.0, *, supersample: int = 4, environment: Shade = 0.0, background: Shade = 0.0,
                         reflectance: float = 1.0, pattern: str = "rooks", dtype=np.float32,
                         edge_supersample: int | None = None) -> np.ndarray:
    """Render `cam`'s photo of the mirror sphere under emitting rectangles.

    radiance: a scalar, an RGB triple, or one value (or RGB) per rectangle. The image is (H, W)
    for single-channel radiance and environment, (H, W, C) otherwise; row 0 is the top row.
    environment, background: constants or callables of unit directions (N, 3) -> (N,) or (N, C).
    pattern: sub-sample layout, see `subsample_offsets`.
    edge_supersample: pixels whose `supersample`^2 samples do not all see the same thing (a bar's
    edge, the sphere's rim), and their 8 neighbours (a feature thinner than the samples' spacing
    in one pixel shows in the next), are traced again with this many samples per side: the edges'
    coverage to ~1/edge_supersample^2 of a pixel (the "r2" pattern: any edge direction) at the cost
    of the edge pixels only.
    """
    if supersample < 1 or int(supersample) != supersample:
        raise FaceLightError(f"mirror render: supersample must be a positive integer (got {supersample})")
    if edge_supersample is not None and (edge_supersample < 1 or int(edge_supersample) != edge_supersample):
        raise FaceLightError(f"mirror render: edge_supersample must be a positive integer (got {edge_supersample})")
    if not sphere_radius > 0:
        raise FaceLightError(f"mirror render: sphere radius must be positive (got {sphere_radius})")
    center = np.asarray(sphere_center, dtype=np.float64).reshape(3)
    rects = list(rects)
    L = _radiance_table(radiance, len(rects)) if rects else np.zeros((0, 1))
    channels = L.shape[1]
    for value in (environment, background):
        if not callable(value):
            channels = max(channels, np.asarray(value, dtype=np.float64).size)
    if channels not in (1, 3):
        raise FaceLightError(f"mirror render: images have 1 or 3 channels (got {channels})")
    L = np.broadcast_to(L, (L.shape[0], channels)) if rects else np.zeros((0, channels))
    if rects:
        rect_arrays = (np.array([r.center for r in rects], dtype=np.float64),
                       np.array([r.width_axis for r in rects], dtype=np.float64),
                       np.array([r.height_axis for r in rects], dtype=np.float64),
                       np.array([r.normal for r in rects], dtype=np.float64),
                       0.5 * np.array([[r.width, r.height] for r in rects], dtype=np.float64))
    else:
        rect_arrays = tuple(np.zeros((0, k)) for k in (3, 3, 3, 3, 2))

    img = np.empty((cam.height, cam.width, channels))
    # background everywhere first (pixel centres), then the sphere's box supersampled
    grid = cam.pixel_grid().reshape(-1, 2)
    _, dirs = cam.rays(grid)
    img[:] = _shade(background, dirs, channels).reshape(cam.height, cam.width, channels)
    box = sphere_bbox(cam, center, sphere_radius)
    if box is not None:
        x0, y0, x1, y1 = box
        vv, uu = np.mgrid[y0:y1, x0:x1]
        px = np.stack([uu.ravel(), vv.ravel()], axis=1).astype(np.float64)  # (P, 2)
        trace = (center, sphere_radius, rect_arrays, L, environment, background, reflectance, channels)
        acc, mixed = _supersampled(cam, px, subsample_offsets(int(supersample), pattern), trace)
        if edge_supersample is not None:
            mixed = binary_dilation(mixed.reshape(y1 - y0, x1 - x0), np.ones((3, 3), bool)).ravel()
            acc[mixed], _ = _supersampled(cam, px[mixed], subsample_offsets(int(edge_supersample), "r2"), trace)
        img[y0:y1, x0:x1] = acc.reshape(y1 - y0, x1 - x0, channels)
    img = img.astype(dtype, copy=False)
    return img[..., 0] if channels == 1 else img
