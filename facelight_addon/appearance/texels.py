"""Texture space: the mesh rasterized into its UV square, and what each texel sees.

The appearance fit works per texel. This module turns the mesh into texels (`bake`), decides for
every texel and camera whether the texel is seen (`visibility`), for every texel and light point
whether the light reaches it (`light_visibility`), and samples the photos into texels
(`sample_photos`). docs/texture-space.md has the measured costs.

Conventions (stated once):
- A map of resolution R is R x R texels; texel (row i, col j) has its centre at
  u = (j + 0.5) / R, v = 1 - (i + 0.5) / R: row 0 = top = v near 1 (design.md "Maps folder").
  In continuous texel coordinates x = u R - 0.5 (column), y = (1 - v) R - 0.5 (row), texel
  centres sit at integers.
- A texel belongs to the triangle whose UV triangle holds its centre (edges included); on a
  shared edge, and where UVs overlap, the triangle that holds it deepest (largest smallest
  barycentric) wins. `mask` = texels that belong to some triangle. Only those are stored: flat
  arrays, one row per texel, in row-major order of (row, col).
- Gutter: texels outside the mask within `gutter` texels (Euclidean) of it take the values of the
  nearest masked texel when a per-texel quantity is scattered into an image (`to_image`), so
  bilinear lookups and blurs across chart borders read plausible values, not zeros.
- Geometry is float64 (positions, the interpolated normal). Unit directions that only feed dot
  products (face normal, tangent) are float32 (rounding 6e-8, far below any effect); barycentrics
  float32 (1e-7 of a triangle: nanometres).
- Normal: the barycentric interpolation of the mesh's smooth vertex normals (`Mesh.vertex_normals`,
  area-weighted), normalized. Face normal: the triangle's geometric normal (winding order).
- Tangent frame (Blender's Normal Map node, tangent space, the mesh's UV map): tangent T along +u,
  bitangent B = sign * (N x T) along +v, with sign = +1 when (dP/du, dP/dv, N) is right-handed
  (UVs not mirrored), -1 when mirrored. Per triangle, dP/du comes from the UV derivatives; as in
  MikkTSpace, each corner gets the corner-angle-weighted average of the triangles' dP/du, projected
  on the vertex normal's plane, over the corners that share the vertex, its UV and the sign (so
  tangents are continuous across triangles and split at UV seams and mirror lines); a texel's
  tangent is the barycentric interpolation of its triangle's corner tangents, Gram-Schmidt
  orthonormalized against the texel normal. Differences to Blender: Blender's vertex normals are
  corner-angle weighted (ours area-weighted, from mesh.py); MikkTSpace also merges corners by
  equal position rather than vertex index, and Cycles does not re-orthonormalize the interpolated
  tangent per shading point (we do). Both differences are second order on smooth meshes (measured on
  the synthetic head: docs/texture-space.md).
- Stretch: millimetres of surface per texel step along u and along v (|dP/du| / R, |dP/dv| / R),
  constant per triangle.
- Visibility and light arrays are (views or lights) x texels, compact types documented on each
  class. Nothing returned holds NaN: invalid entries are 0 with a flag/mask saying so.
"""

from __future__ import annotations

import functools
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
from scipy import ndimage

from ..base.errors import FaceLightError
from ..geometry.camera import Camera
from ..geometry.mesh import Mesh
from ..geometry.raycast import norm3
from ..io.exr import read_exr
from ..lights.model import grid_columns

MIN_RESOLUTION = 256
MAX_RESOLUTION = 4096
#: texels of gutter around every UV chart (dilated by nearest masked texel)
DEFAULT_GUTTER = 4
#: candidate texels tested per rasterization chunk (bounded memory: ~150 bytes each)
RASTER_CHUNK = 1 << 21
#: texels per chunk in the per-texel passes
TEXEL_CHUNK = 1 << 19
#: barycentric tolerance of the inside test (texel centres on an edge belong to the triangle)
INSIDE_TOL = 1e-9
#: smallest UV-triangle area (in texel units squared) that is rasterized
MIN_UV_AREA = 1e-12
#: observations seen at more than this angle from the normal get zero weight (degrees)
MAX_VIEW_ANGLE_DEG = 80.0


def check_resolution(resolution: int) -> int:
    r = int(resolution)
    if r != resolution or not MIN_RESOLUTION <= r <= MAX_RESOLUTION:
        raise FaceLightError(f"texture resolution must be an integer in {MIN_RESOLUTION}..{MAX_RESOLUTION} "
                             f"(got {resolution!r})")
    return r


def _normalize(a: np.ndarray, fallback: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Unit rows of a (N, 3) and a mask of rows that had zero/non-finite length (replaced by
    `fallback` rows when given, else left 0)."""
    n = np.linalg.norm(a, axis=-1, keepdims=True)
    ok = (n[..., 0] > 1e-300) & np.isfinite(n[..., 0])
    out = np.divide(a, n, out=np.zeros_like(a), where=ok[..., None])
    if fallback is not None:
        out = np.where(ok[..., None], out, fallback)
    return out, ~ok


def _chunks(n: int, size: int):
    for s in range(0, n, size):
        yield slice(s, min(s + size, n))


def _texel_subset(n: int, texels) -> np.ndarray:
    if texels is None:
        return np.arange(n)
    if isinstance(texels, slice):
        return np.arange(n)[texels]
    idx = np.asarray(texels)
    if idx.dtype == bool:
        if idx.shape != (n,):
            raise FaceLightError(f"texel mask has shape {idx.shape}, geometry has {n} texels")
        return np.flatnonzero(idx)
    idx = idx.astype(np.int64).ravel()
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        raise FaceLightError(f"texel index out of range (geometry has {n} texels)")
    return idx


# --- the bake ----------------------------------------------------------------------------------
@dataclass
class TexelGeometry:
    """The masked texels of a UV rasterization (module docstring for the conventions).

    Per texel (N rows): `rows`, `cols` (uint16, row 0 = top), `position` (float64, m), `normal`
    (float64, unit, interpolated smooth normal), `face_normal` (float32, unit), `tangent`
    (float32, unit, along +u, orthogonal to `normal`), `sign` (int8, +-1: bitangent = sign N x T),
    `stretch` (float32 (N, 2), mm per texel along u and v), `triangle` (int32), `barycentric`
    (float32 (N, 2): weights of the triangle's corners 1 and 2; corner 0 has 1 - b1 - b2).
    Gutter (G rows): `gutter_rows`, `gutter_cols` (uint16) and `gutter_source` (int32, index of
    the nearest masked texel).
    """

    resolution: int
    rows: np.ndarray
    cols: np.ndarray
    position: np.ndarray
    normal: np.ndarray
    face_normal: np.ndarray
    tangent: np.ndarray
    sign: np.ndarray
    stretch: np.ndarray
    triangle: np.ndarray
    barycentric: np.ndarray
    gutter_rows: np.ndarray
    gutter_cols: np.ndarray
    gutter_source: np.ndarray
    gutter: int = DEFAULT_GUTTER
    stats: dict = field(default_factory=dict)

    PER_TEXEL = ("rows", "cols", "position", "normal", "face_normal", "tangent", "sign", "stretch",
                 "triangle", "barycentric")

    @property
    def n_texels(self) -> int:
        return int(self.rows.shape[0])

    @property
    def flat_index(self) -> np.ndarray:
        """row * R + col of every texel (int64)."""
        return self.rows.astype(np.int64) * self.resolution + self.cols

    @functools.cached_property
    def texel_at(self) -> np.ndarray:
        """(R * R,) int64: the texel at pixel row * R + col, -1 off the mask (made once per bake:
        the fit's neighbour, seam and shadow-reuse lookups share it)."""
        lut = np.full(self.resolution * self.resolution, -1, np.int64)
        lut[self.flat_index] = np.arange(self.n_texels)
        return lut

    def neighbours4(self, texels) -> np.ndarray:
        """(n, 4) texel indices of the neighbours above, below, left and right of `texels` (-1:
        off the map or off the mask)."""
        R = self.resolution
        r = self.rows[texels].astype(np.int64)
        c = self.cols[texels].astype(np.int64)
        out = np.full((len(r), 4), -1, np.int64)
        for k, (dr, dc) in enumerate(((-1, 0), (1, 0), (0, -1), (0, 1))):
            rr, cc = r + dr, c + dc
            ok = (rr >= 0) & (rr < R) & (cc >= 0) & (cc < R)
            out[ok, k] = self.texel_at[rr[ok] * R + cc[ok]]
        return out

    def uv(self) -> np.ndarray:
        """Texel-centre UV coordinates (N, 2), float64."""
        R = float(self.resolution)
        return np.stack([(self.cols + 0.5) / R, 1.0 - (self.rows + 0.5) / R], axis=-1)

    def bitangent(self, texels=slice(None)) -> np.ndarray:
        """sign * (N x T) (float64, unit): along +v."""
        n = self.normal[texels]
        t = self.tangent[texels].astype(np.float64)
        return self.sign[texels, None] * np.cross(n, t)

    def mask_image(self) -> np.ndarray:
        """(R, R) float32, 1 on masked texels (the mask.exr layout)."""
        out = np.zeros((self.resolution, self.resolution), np.float32)
        out[self.rows, self.cols] = 1.0
        return out

    def to_image(self, values, fill: float = 0.0, dilate: bool = True) -> np.ndarray:
        """Scatter per-texel values (N,) or (N, C) into an (R, R[, C]) image (row 0 = top); the
        gutter takes its nearest masked texel's value when `dilate`, the rest is `fill`."""
        values = np.asarray(values)
        if values.shape[0] != self.n_texels:
            raise FaceLightError(f"to_image: {values.shape[0]} values for {self.n_texels} texels")
        dtype = values.dtype if values.dtype.kind in "fc" else np.result_type(values.dtype, type(fill))
        out = np.full((self.resolution, self.resolution) + values.shape[1:], fill, dtype=dtype)
        out[self.rows, self.cols] = values
        if dilate and self.gutter_source.size:
            out[self.gutter_rows, self.gutter_cols] = values[self.gutter_source]
        return out

    def from_image(self, image) -> np.ndarray:
        """Per-texel values of an (R, R[, C]) map (e.g. a ground-truth map), nearest texel."""
        image = np.asarray(image)
        if image.shape[:2] != (self.resolution, self.resolution):
            raise FaceLightError(f"from_image: map is {image.shape[1]}x{image.shape[0]}, "
                                 f"texels are {self.resolution}^2")
        return image[self.rows, self.cols]

    def nbytes(self) -> int:
        """Bytes held by the per-texel and gutter arrays."""
        arrays = [getattr(self, k) for k in self.PER_TEXEL] + [self.gutter_rows, self.gutter_cols, self.gutter_source]
        return int(sum(a.nbytes for a in arrays))

    def bytes_per_texel(self) -> float:
        return float(sum(getattr(self, k).nbytes for k in self.PER_TEXEL)) / max(self.n_texels, 1)


def _uv_texel_coords(mesh: Mesh, R: int) -> np.ndarray:
    """(F, 3, 2) UV triangles in continuous texel coordinates (x = column, y = row)."""
    uv = mesh.uvs[mesh.face_uvs]
    return np.stack([uv[..., 0] * R - 0.5, (1.0 - uv[..., 1]) * R - 0.5], axis=-1)


def _scan_spans(T: np.ndarray, tri: np.ndarray, y: np.ndarray, R: int) -> tuple[np.ndarray, np.ndarray]:
    """Integer column range [x0, x1] of triangles tri on scanlines y (empty when x1 < x0)."""
    P = T[tri]  # (M, 3, 2)
    lo = np.full(len(tri), np.inf)
    hi = np.full(len(tri), -np.inf)
    tol = 1e-7
    for a, b in ((0, 1), (1, 2), (2, 0)):
        xa, ya = P[:, a, 0], P[:, a, 1]
        xb, yb = P[:, b, 0], P[:, b, 1]
        dy = yb - ya
        flat = np.abs(dy) < 1e-12
        t = np.divide(y - ya, dy, out=np.zeros_like(dy), where=~flat)
        on = ~flat & (t >= -tol) & (t <= 1 + tol)
        x = xa + np.clip(t, 0.0, 1.0) * (xb - xa)
        lo = np.where(on, np.minimum(lo, x), lo)
        hi = np.where(on, np.maximum(hi, x), hi)
        level = flat & (np.abs(y - ya) <= tol)
        lo = np.where(level, np.minimum(lo, np.minimum(xa, xb)), lo)
        hi = np.where(level, np.maximum(hi, np.maximum(xa, xb)), hi)
    with np.errstate(invalid="ignore"):
        x0 = np.clip(np.ceil(lo - 1e-6), 0, R - 1)
        x1 = np.clip(np.floor(hi + 1e-6), -1, R - 1)
    x0 = np.where(np.isfinite(lo), x0, 0).astype(np.int64)
    x1 = np.where(np.isfinite(hi), x1, -1).astype(np.int64)
    x1 = np.where(hi < 0, -1, x1)
    x0 = np.where(lo > R - 1, R, x0)
    return x0, x1


def _bary_coefficients(T: np.ndarray) -> np.ndarray:
    """(6, F) affine maps of texel coordinates to barycentrics: w1 = c0 x + c1 y + c2,
    w2 = c3 x + c4 y + c5 (degenerate triangles get 0: they are never rasterized)."""
    ax, ay = T[:, 0, 0], T[:, 0, 1]
    e1x, e1y = T[:, 1, 0] - ax, T[:, 1, 1] - ay
    e2x, e2y = T[:, 2, 0] - ax, T[:, 2, 1] - ay
    det = e1x * e2y - e1y * e2x
    inv = np.divide(1.0, det, out=np.zeros_like(det), where=np.abs(det) > 0)
    # w1 = ((x - ax) e2y - (y - ay) e2x) / det ; w2 = (e1x (y - ay) - e1y (x - ax)) / det
    c = np.stack([e2y * inv, -e2x * inv, (ay * e2x - ax * e2y) * inv,
                  -e1y * inv, e1x * inv, (ax * e1y - ay * e1x) * inv])
    return np.ascontiguousarray(c)


def _barycentric(C: np.ndarray, tri: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Barycentric weights (w1, w2) of points (x, y) in triangles tri (C from _bary_coefficients)."""
    w1 = np.take(C[0], tri) * x + np.take(C[1], tri) * y + np.take(C[2], tri)
    w2 = np.take(C[3], tri) * x + np.take(C[4], tri) * y + np.take(C[5], tri)
    return w1, w2


def _rasterize(T: np.ndarray, C: np.ndarray, R: int, ok: np.ndarray) -> tuple[np.ndarray, dict]:
    """Owner triangle of every texel ((R*R,) int32, -1 = none); work split by (triangle,
    scanline) items into chunks of about RASTER_CHUNK candidate texels."""
    owner = np.full(R * R, -1, np.int32)
    score = np.full(R * R, -np.inf, np.float32)
    tris = np.flatnonzero(ok)
    ymin = np.clip(np.ceil(T[tris, :, 1].min(axis=1) - 1e-6), 0, R).astype(np.int64)
    ymax = np.clip(np.floor(T[tris, :, 1].max(axis=1) + 1e-6), -1, R - 1).astype(np.int64)
    ny = np.maximum(ymax - ymin + 1, 0)
    keep = ny > 0
    tris, ymin, ny = tris[keep], ymin[keep], ny[keep]
    stats = {"candidates": 0, "overlap_texels": 0}
    # (triangle, scanline) items, generated per block of triangles to bound their count too
    cum_rows = np.cumsum(ny)
    block_rows = RASTER_CHUNK // 8
    start = 0
    while start < len(tris):
        stop = int(np.searchsorted(cum_rows, cum_rows[start] - ny[start] + block_rows, side="right"))
        stop = max(stop, start + 1)
        t_blk, y0_blk, ny_blk = tris[start:stop], ymin[start:stop], ny[start:stop]
        it = np.repeat(np.arange(len(t_blk)), ny_blk)
        first = np.cumsum(ny_blk) - ny_blk
        item_tri = t_blk[it]
        item_y = y0_blk[it] + (np.arange(len(it)) - first[it])
        x0, x1 = _scan_spans(T, item_tri, item_y.astype(np.float64), R)
        nx = np.maximum(x1 - x0 + 1, 0)
        sel = nx > 0
        item_tri, item_y, x0, nx = item_tri[sel], item_y[sel], x0[sel], nx[sel]
        cum = np.cumsum(nx)
        s = 0
        while s < len(nx):
            e = int(np.searchsorted(cum, cum[s] - nx[s] + RASTER_CHUNK, side="right"))
            e = max(e, s + 1)
            _raster_items(C, R, item_tri[s:e], item_y[s:e], x0[s:e], nx[s:e], owner, score, stats)
            s = e
        start = stop
    return owner, stats


def _raster_items(C, R, tri, y, x0, nx, owner, score, stats) -> None:
    total = int(nx.sum())
    stats["candidates"] += total
    rep = np.repeat(np.arange(len(nx)), nx)
    first = np.cumsum(nx) - nx
    col = x0[rep] + (np.arange(total) - first[rep])
    row = y[rep]
    ctri = tri[rep]
    w1, w2 = _barycentric(C, ctri, col.astype(np.float64), row.astype(np.float64))
    depth = np.minimum(np.minimum(w1, w2), 1.0 - w1 - w2)
    inside = depth >= -INSIDE_TOL
    flat = (row * R + col)[inside]
    depth = depth[inside].astype(np.float32)
    ctri = ctri[inside]
    # deepest candidate per texel within the chunk, then against what earlier chunks wrote
    order = np.lexsort((-depth, flat))
    flat, depth, ctri = flat[order], depth[order], ctri[order]
    head = np.ones(len(flat), bool)
    head[1:] = flat[1:] != flat[:-1]
    # overlapping UVs: a texel strictly inside two triangles
    second = np.zeros(len(flat), bool)
    second[1:] = ~head[1:] & (depth[1:] > 1e-4)
    stats["overlap_texels"] += int(np.count_nonzero(second & np.r_[False, head[:-1]]))
    flat, depth, ctri = flat[head], depth[head], ctri[head]
    old = score[flat]
    stats["overlap_texels"] += int(np.count_nonzero((old > 1e-4) & (depth > 1e-4)))
    better = depth > old
    score[flat[better]] = depth[better]
    owner[flat[better]] = ctri[better]


def _triangle_frames(mesh: Mesh) -> dict:
    """Per triangle: dP/du, dP/dv (UV units), UV determinant sign, valid UV mask."""
    V = mesh.vertices[mesh.faces]
    UV = mesh.uvs[mesh.face_uvs]
    E1, E2 = V[:, 1] - V[:, 0], V[:, 2] - V[:, 0]
    d1, d2 = UV[:, 1] - UV[:, 0], UV[:, 2] - UV[:, 0]
    det = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    ok = np.abs(det) > 1e-300
    inv = np.divide(1.0, det, out=np.zeros_like(det), where=ok)
    dPdu = (d2[:, 1:2] * E1 - d1[:, 1:2] * E2) * inv[:, None]
    dPdv = (-d2[:, 0:1] * E1 + d1[:, 0:1] * E2) * inv[:, None]
    return {"dPdu": dPdu, "dPdv": dPdv, "sign": np.where(det < 0, -1, 1).astype(np.int8), "ok": ok}


def _corner_tangents(mesh: Mesh, vnormals: np.ndarray, frames: dict) -> np.ndarray:
    """(F, 3, 3) MikkTSpace-like corner tangents: corner-angle weighted mean of the triangles'
    dP/du (projected on the vertex normal's plane, normalized) over corners sharing vertex, UV
    index and sign. Triangles without a valid UV frame contribute nothing and get their own
    (projected) dP/du, or 0."""
    F = mesh.n_faces
    V = mesh.vertices[mesh.faces]
    t_face, _ = _normalize(frames["dPdu"])
    n_c = vnormals[mesh.faces]  # (F, 3, 3)
    t_c = t_face[:, None, :] - n_c * np.einsum("fkj,fj->fk", n_c, t_face)[..., None]
    t_c, _ = _normalize(t_c)
    # corner angles
    ang = np.empty((F, 3))
    for k in range(3):
        a = V[:, (k + 1) % 3] - V[:, k]
        b = V[:, (k + 2) % 3] - V[:, k]
        ang[:, k] = np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.einsum("ij,ij->i", a, b))
    w = ang * frames["ok"][:, None]
    key = (mesh.faces * np.int64(max(len(mesh.uvs), 1)) + mesh.face_uvs) * 2 + (frames["sign"] > 0)[:, None]
    _, group = np.unique(key.ravel(), return_inverse=True)
    G = int(group.max()) + 1 if group.size else 0
    acc = np.stack([np.bincount(group, weights=(w[..., None] * t_c)[..., j].ravel(), minlength=G)
                    for j in range(3)], axis=-1)
    smooth = acc[group].reshape(F, 3, 3)
    smooth, _ = _normalize(smooth.reshape(-1, 3), t_c.reshape(-1, 3))
    return smooth.reshape(F, 3, 3)


def _gutter(rows, cols, flat, R: int, g: int):
    """Texels outside the mask within g texels (Euclidean) of it, and the index of a nearest
    masked texel for each: candidates from a binary dilation by the disk, then the disk's offsets
    tried in order of distance (a loop over ~pi g^2 offsets, vectorized over the candidates)."""

    empty = (np.zeros(0, np.uint16), np.zeros(0, np.uint16), np.zeros(0, np.int32))
    if g <= 0:
        return empty
    inside = np.zeros((R, R), bool)
    inside[rows, cols] = True
    dy, dx = np.mgrid[-g:g + 1, -g:g + 1]
    disk = dy * dy + dx * dx <= g * g
    cand = ndimage.binary_dilation(inside, structure=disk) & ~inside
    gr, gc = np.nonzero(cand)
    if gr.size == 0:
        return empty
    d2 = (dy * dy + dx * dx)[disk]
    order = np.argsort(d2, kind="stable")
    offs = np.stack([dy[disk], dx[disk]], -1)[order]
    src = np.full(gr.size, -1, np.int64)
    for oy, ox in offs[1:]:  # offs[0] is (0, 0)
        todo = np.flatnonzero(src < 0)
        if todo.size == 0:
            break
        r, c = gr[todo] + oy, gc[todo] + ox
        ok = (r >= 0) & (r < R) & (c >= 0) & (c < R)
        ok[ok] = inside[r[ok], c[ok]]
        src[todo[ok]] = r[ok].astype(np.int64) * R + c[ok]
    del inside, cand
    return gr.astype(np.uint16), gc.astype(np.uint16), np.searchsorted(flat, src).astype(np.int32)


def bake(mesh: Mesh, resolution: int, gutter: int = DEFAULT_GUTTER) -> TexelGeometry:
    """Rasterize `mesh` into its UV square at `resolution`^2 (256..4096): per-texel geometry of
    every texel a triangle covers, plus the gutter (module docstring for the conventions)."""
    R = check_resolution(resolution)
    problems = mesh.validate()
    if problems:
        raise FaceLightError(f"cannot bake the mesh: {problems[0]}")
    t0 = time.perf_counter()
    T = _uv_texel_coords(mesh, R)
    e1, e2 = T[:, 1] - T[:, 0], T[:, 2] - T[:, 0]
    uv_area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    ok = uv_area > MIN_UV_AREA
    C = _bary_coefficients(T)
    owner, rstats = _rasterize(T, C, R, ok)
    t_raster = time.perf_counter() - t0

    flat = np.flatnonzero(owner >= 0)
    tri = owner[flat]
    del owner
    N = len(flat)
    if N == 0:
        raise FaceLightError(f"the mesh's UVs cover no texel centre at {R}^2")
    rows = (flat // R).astype(np.uint16)
    cols = (flat % R).astype(np.uint16)

    fnormals = mesh.face_normals()
    vnormals = mesh.vertex_normals()
    frames = _triangle_frames(mesh)
    corner_t = _corner_tangents(mesh, vnormals, frames)
    len_u = np.linalg.norm(frames["dPdu"], axis=1) / R * 1000.0
    len_v = np.linalg.norm(frames["dPdv"], axis=1) / R * 1000.0

    # per-triangle corner values as (corner 0, corner 1 - corner 0, corner 2 - corner 0)
    def corners(per_corner):
        return (np.ascontiguousarray(per_corner[:, 0]), np.ascontiguousarray(per_corner[:, 1] - per_corner[:, 0]),
                np.ascontiguousarray(per_corner[:, 2] - per_corner[:, 0]))

    P_c = corners(mesh.vertices[mesh.faces])
    N_c = corners(vnormals[mesh.faces])
    T_c = corners(corner_t)

    def interp(c, tr, w1, w2):
        return (np.take(c[0], tr, axis=0) + w1[:, None] * np.take(c[1], tr, axis=0)
                + w2[:, None] * np.take(c[2], tr, axis=0))

    position = np.empty((N, 3))
    normal = np.empty((N, 3))
    face_normal = np.empty((N, 3), np.float32)
    tangent = np.empty((N, 3), np.float32)
    bary = np.empty((N, 2), np.float32)
    counts = {"zero_area_faces": 0, "normal_fallback": 0, "tangent_fallback": 0}
    for sl in _chunks(N, TEXEL_CHUNK):
        tr = tri[sl].astype(np.int64)
        w1, w2 = _barycentric(C, tr, cols[sl].astype(np.float64), rows[sl].astype(np.float64))
        # clamp the inside tolerance away: points stay on their triangle
        np.clip(w1, 0.0, 1.0, out=w1)
        np.clip(w2, 0.0, 1.0, out=w2)
        s = np.maximum(w1 + w2, 1.0)
        w1 /= s
        w2 /= s
        position[sl] = interp(P_c, tr, w1, w2)
        fn = np.take(fnormals, tr, axis=0)
        zero_fn = ~np.any(fn != 0.0, axis=1)
        n, bad = _normalize(interp(N_c, tr, w1, w2), fn)
        if np.any(zero_fn):
            fn[zero_fn] = n[zero_fn]
            counts["zero_area_faces"] += int(np.count_nonzero(zero_fn))
        counts["normal_fallback"] += int(np.count_nonzero(bad))
        t = interp(T_c, tr, w1, w2)
        t -= n * np.einsum("nj,nj->n", n, t)[:, None]
        t, tbad = _normalize(t)
        if np.any(tbad):  # tangent along the normal: any direction in the tangent plane
            counts["tangent_fallback"] += int(np.count_nonzero(tbad))
            nb = n[tbad]
            axis = np.where(np.abs(nb[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
            t[tbad], _ = _normalize(axis - nb * np.einsum("nj,nj->n", nb, axis)[:, None])
        normal[sl] = n
        face_normal[sl] = fn
        tangent[sl] = t
        bary[sl, 0], bary[sl, 1] = w1, w2
    t_attr = time.perf_counter() - t0 - t_raster

    gutter_rows, gutter_cols, gutter_source = _gutter(rows, cols, flat, R, int(gutter))
    stats = {
        "resolution": R, "texels": int(N), "gutter_texels": int(len(gutter_rows)),
        "coverage": N / float(R * R), "triangles": mesh.n_faces,
        "degenerate_uv_triangles": int(np.count_nonzero(~ok)),
        "raster_candidates": rstats["candidates"], "overlap_texels": rstats["overlap_texels"],
        **counts,
    }
    geom = TexelGeometry(
        resolution=R, rows=rows, cols=cols, position=position, normal=normal, face_normal=face_normal,
        tangent=tangent, sign=frames["sign"][tri], stretch=np.stack([len_u[tri], len_v[tri]], -1).astype(np.float32),
        triangle=tri.astype(np.int32), barycentric=bary, gutter_rows=gutter_rows, gutter_cols=gutter_cols,
        gutter_source=gutter_source, gutter=int(gutter), stats=stats,
    )
    t_total = time.perf_counter() - t0
    stats["seconds"] = {"rasterize": t_raster, "attributes": t_attr, "gutter": t_total - t_raster - t_attr,
                        "total": t_total}
    return geom


# --- visibility from the cameras ---------------------------------------------------------------
#: `Visibility.flags` bits
FRONT = 1  # the texel's triangle faces the camera (geometric normal)
IN_IMAGE = 2  # the distorted projection's bilinear footprint lies inside the image
UNOCCLUDED = 4  # nothing on the segment texel -> camera centre (tested only where FRONT and IN_IMAGE)
VISIBLE = FRONT | IN_IMAGE | UNOCCLUDED


@dataclass
class Visibility:
    """Which texels each camera sees. (V, N) arrays, views in `camera_names` order.

    `flags` (uint8): FRONT | IN_IMAGE | UNOCCLUDED bits; VISIBLE when all three are set.
    `cos_view` (float16): cosine between the texel's interpolated normal and the direction to the
    camera centre, in [-1, 1] (float16 keeps 3 significant digits: 5e-4 near 1, finer towards 0),
    0 for a texel at the camera centre. `weight()` is the observation weight the fit uses:
    cos_view where VISIBLE and the view angle is at most `max_view_angle_deg`, else 0 (grazing
    views are discarded: their pixel footprint is large and their projection error amplified).
    `stats`: texel-view pairs, rays cast, counts per failed test, seconds.
    """

    camera_names: list[str]
    flags: np.ndarray
    cos_view: np.ndarray
    max_view_angle_deg: float = MAX_VIEW_ANGLE_DEG
    texels: np.ndarray | None = None  # texel indices the columns refer to (None: all, in order)
    stats: dict = field(default_factory=dict)

    @property
    def cos_min(self) -> float:
        return float(np.cos(np.deg2rad(self.max_view_angle_deg)))

    def visible(self, view: int | None = None) -> np.ndarray:
        f = self.flags if view is None else self.flags[view]
        return (f & VISIBLE) == VISIBLE

    def weight(self, view: int | None = None) -> np.ndarray:
        """float32 observation weights (V, N) or (N,) for one view."""
        c = (self.cos_view if view is None else self.cos_view[view]).astype(np.float32)
        return np.where(self.visible(view) & (c >= self.cos_min), c, np.float32(0.0))

    def weight_at(self, texels) -> np.ndarray:
        """float32 observation weights (V, n) of the given texel columns only (what `weight()[:,
        texels]` gives, without the (V, N) array: 800 MB at 4096^2)."""
        c = self.cos_view[:, texels].astype(np.float32)
        seen = (self.flags[:, texels] & VISIBLE) == VISIBLE
        return np.where(seen & (c >= self.cos_min), c, np.float32(0.0))

    def nbytes(self) -> int:
        return int(self.flags.nbytes + self.cos_view.nbytes)


def _image_fold_radius(cam: Camera) -> float:
    """Largest undistorted normalized radius of the image border (inf without distortion or when
    the border cannot be undistorted). Points beyond it that the distortion polynomial folds back
    into the image are not really seen."""
    if not cam.has_distortion:
        return np.inf
    W, H = cam.width, cam.height
    s = np.linspace(0.0, 1.0, 65)
    border = np.concatenate([
        np.stack([s * (W - 1), np.zeros_like(s)], -1), np.stack([s * (W - 1), np.full_like(s, H - 1)], -1),
        np.stack([np.zeros_like(s), s * (H - 1)], -1), np.stack([np.full_like(s, W - 1), s * (H - 1)], -1)])
    xy = cam.undistort_normalized(cam.pixels_to_normalized(border))
    r = np.linalg.norm(xy, axis=-1)
    if not np.all(np.isfinite(r)):
        return np.inf
    return float(r.max()) * 1.001


def project_texels(cam: Camera, position: np.ndarray,
                   fold_radius: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Distorted pixel coordinates (n, 2) of world points and a mask of points whose bilinear
    footprint lies in the image (in front of the camera, not folded back by the distortion)."""
    Xc = cam.world_to_camera_points(position)
    z = Xc[:, 2]
    front = z > 0
    xy = np.divide(Xc[:, :2], z[:, None], out=np.zeros_like(Xc[:, :2]), where=front[:, None])
    if cam.has_distortion:
        r_max = _image_fold_radius(cam) if fold_radius is None else fold_radius
        front &= np.linalg.norm(xy, axis=1) <= r_max
        xy = cam.distort_normalized(xy)
    pix = cam.normalized_to_pixels(xy)
    inside = front & np.all(np.isfinite(pix), axis=1)
    inside &= (pix[:, 0] >= 0) & (pix[:, 0] <= cam.width - 1) & (pix[:, 1] >= 0) & (pix[:, 1] <= cam.height - 1)
    return pix, inside


def visibility(geom: TexelGeometry, cameras: Sequence[Camera], raycaster, *, texels=None,
               max_view_angle_deg: float = MAX_VIEW_ANGLE_DEG, chunk: int = TEXEL_CHUNK) -> Visibility:
    """Visibility of texels from cameras: back-facing test on the geometric normal, in-image test
    with the distorted projection, then one Embree occlusion ray from the texel (moved
    `raycaster.epsilon` off its triangle on the camera's side) to the camera centre, for the
    texels that passed both. `texels`: indices / bool mask / slice of a subset (tiles)."""
    if not 0.0 < max_view_angle_deg <= 90.0:
        raise FaceLightError(f"max_view_angle_deg must be in (0, 90] (got {max_view_angle_deg})")
    t0 = time.perf_counter()
    idx = _texel_subset(geom.n_texels, texels)
    n = len(idx)
    V = len(cameras)
    flags = np.zeros((V, n), np.uint8)
    cosv = np.zeros((V, n), np.float16)
    stats = {"pairs": V * n, "back_facing": 0, "outside_image": 0, "rays": 0, "occluded": 0}
    eps = raycaster.epsilon
    for v, cam in enumerate(cameras):
        fold = _image_fold_radius(cam)
        centre = cam.center
        for sl in _chunks(n, chunk):
            ti = idx[sl]
            p = geom.position[ti]
            fn = geom.face_normal[ti].astype(np.float64)
            d = centre - p
            dist = np.linalg.norm(d, axis=1)
            ok = dist > eps
            d = np.divide(d, dist[:, None], out=np.zeros_like(d), where=ok[:, None])
            front = ok & (np.einsum("ij,ij->i", fn, d) > 0.0)
            cosv[v, sl] = np.clip(np.einsum("ij,ij->i", geom.normal[ti], d), -1.0, 1.0)
            _, inside = project_texels(cam, p, fold)
            f = front.astype(np.uint8) * FRONT | inside.astype(np.uint8) * IN_IMAGE
            test = front & inside
            stats["back_facing"] += int(np.count_nonzero(~front))
            stats["outside_image"] += int(np.count_nonzero(front & ~inside))
            if np.any(test):
                o = raycaster.offset_points(p[test], fn[test])
                occ = raycaster.occluded(o, d[test], tfar=np.maximum(dist[test] - 2 * eps, 0.0))
                stats["rays"] += int(test.sum())
                stats["occluded"] += int(np.count_nonzero(occ))
                f[np.flatnonzero(test)[~occ]] |= UNOCCLUDED
            flags[v, sl] = f
    stats["visible"] = int(np.count_nonzero((flags & VISIBLE) == VISIBLE))
    stats["seconds"] = time.perf_counter() - t0
    return Visibility([c.name for c in cameras], flags, cosv, float(max_view_angle_deg),
                      None if texels is None else idx, stats)


# --- shadowing from the lights -------------------------------------------------------------------
@dataclass
class LightPoints:
    """Point lights for shadow rays. `positions` (P, 3); `normals` (P, 3): the emitting side (a
    texel behind a light is unlit); `cell_u`, `cell_v` (P, 3): half-extent vectors of the patch of
    the bar each point stands for (zero: a true point light). Built from `Lights` by
    `from_lights` (the bar's L points are cell centres of an n_w x n_h grid, lights.py)."""

    positions: np.ndarray
    normals: np.ndarray
    cell_u: np.ndarray
    cell_v: np.ndarray
    names: list[str] = field(default_factory=list)  # bar of each point

    @classmethod
    def points(cls, positions, normals=None) -> "LightPoints":
        p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        nrm = np.zeros_like(p) if normals is None else np.asarray(normals, dtype=np.float64).reshape(-1, 3)
        return cls(p, nrm, np.zeros_like(p), np.zeros_like(p), [""] * len(p))

    @classmethod
    def from_lights(cls, lights, bar_names=None) -> "LightPoints":
        bars = lights.bars if bar_names is None else [lights.bar(b) for b in bar_names]
        pos, nrm, cu, cv, names = [], [], [], [], []
        for b in bars:
            L = len(b.positions)
            if L == 0:
                continue
            r = b.rect
            n_w = grid_columns(L, r.width, r.height)
            n_h = max(L // n_w, 1)
            pos.append(b.positions)
            nrm.append(np.broadcast_to(r.normal, (L, 3)))
            cu.append(np.broadcast_to(0.5 * r.width / n_w * r.width_axis, (L, 3)))
            cv.append(np.broadcast_to(0.5 * r.height / n_h * r.height_axis, (L, 3)))
            names += [b.name] * L
        if not pos:
            z = np.zeros((0, 3))
            return cls(z, z, z, z, [])
        return cls(np.concatenate(pos), np.concatenate(nrm), np.concatenate(cu), np.concatenate(cv), names)

    def __len__(self) -> int:
        return int(self.positions.shape[0])


@dataclass
class LightVisibility:
    """Unoccluded shadow-ray samples per light point and texel. (P, N) arrays.

    `lit` (uint8): how many of the `samples` shadow rays reached the light (samples <= 255); the
    shadow factor is lit / samples (exact, `fraction()`). A light point below the texel's horizon
    (geometric normal), or whose bar faces away from the texel, has lit = 0 and no ray is cast:
    `stats` counts those skipped pairs for the fit's plan (in total and per light point).
    `samples` = 1: hard shadows towards the point itself; > 1: soft shadows, the rays aim at
    stratified points of the point's cell of the bar (a per-texel rotated grid, deterministic and
    independent of chunking).
    """

    lit: np.ndarray
    samples: int
    texels: np.ndarray | None = None
    stats: dict = field(default_factory=dict)

    def fraction(self, light: int | None = None) -> np.ndarray:
        a = self.lit if light is None else self.lit[light]
        return a.astype(np.float32) / np.float32(self.samples)

    def nbytes(self) -> int:
        return int(self.lit.nbytes)


_R2 = (0.7548776662466927, 0.5698402909980532)  # additive recurrence of the plastic number


def _sample_pattern(samples: int) -> tuple[np.ndarray, np.ndarray]:
    """(S, 2) cell centres of a near-square a x b grid in [0, 1]^2 (S = a b) and the cell size."""
    a = int(np.floor(np.sqrt(samples)))
    while samples % a:
        a -= 1
    b = samples // a
    i, j = np.meshgrid((np.arange(a) + 0.5) / a, (np.arange(b) + 0.5) / b, indexing="ij")
    return np.stack([i.ravel(), j.ravel()], axis=-1), np.array([1.0 / a, 1.0 / b])


#: shadow rays per work unit of `light_visibility` (a block of texels x its light points x samples)
_SHADOW_BLOCK_RAYS = 1 << 17
#: two floating-point evaluations of a 3-term dot product a.b (any order, FMA or not: numpy's
#: einsum, BLAS, the sum here) differ by at most 2 gamma_3 sum|a_i b_i| < 6.7e-16 sum|a_i b_i|;
#: beyond this many units of a bound of sum|a_i b_i| (6x margin) they all have the same sign
_DOT_SIGN_TOL = 4e-15
_F32_MAX = float(np.finfo(np.float32).max)


def light_visibility(geom: TexelGeometry, points, raycaster, samples: int = 1, *, texels=None,
                     chunk: int = TEXEL_CHUNK, threads: int | None = None, trace=None) -> LightVisibility:
    """Shadow rays from texels to light points (`LightPoints`, or a (P, 3) array of positions).

    Per light point and chunk of texels: pairs below the texel's horizon (geometric normal . l <= 0)
    or behind the bar (bar normal . (texel - light) <= 0, when the normal is given) are skipped
    (lit = 0, counted); the others cast `samples` Embree occlusion rays from the texel (moved
    `raycaster.epsilon` off its triangle) to the sample points, shortened by epsilon.

    Work goes in blocks of texels x all light points: the tests for the whole block at once, then
    the rays of its active pairs in one Embree call, in texel order (rays from one texel share most
    of their BVH path), on `threads` threads (default: the CPU count, at most 4). The result does
    not depend on the blocks or the threads and is the one of one `RayCaster.occluded` call per light
    point and chunk (the former code): the same float64 operations build each float32 ray, and a
    test whose dot product is too close to 0 for its sign to be sure is redone by the former
    numpy call (`_ShadowChunk`).

    `trace` (P, n) bool, optional: the pairs whose rays are cast; the other pairs above the horizon
    and in front of the bar are taken as lit without a ray (`stats["assumed_lit"]`; the fit passes
    the pairs near a shadow of the coarser level)."""

    if not isinstance(points, LightPoints):
        points = LightPoints.points(points)
    S = int(samples)
    if not 1 <= S <= 255:
        raise FaceLightError(f"shadow samples per light must be in 1..255 (got {samples})")
    t0 = time.perf_counter()
    idx = _texel_subset(geom.n_texels, texels)
    n, P = len(idx), len(points)
    lit = np.zeros((P, n), np.uint8)
    if trace is not None:
        trace = np.asarray(trace, bool)
        if trace.shape != (P, n):
            raise FaceLightError(f"light_visibility: trace is {trace.shape}, expected {(P, n)}")
    stats = {"pairs": P * n, "below_horizon": 0, "behind_light": 0, "rays": 0, "occluded_rays": 0,
             "samples": S, "assumed_lit": 0}
    skipped_per_light = np.zeros(P, np.int64)
    n_threads = max(int(threads), 1) if threads is not None else min(os.cpu_count() or 1, 4)
    block = max(_SHADOW_BLOCK_RAYS // (max(P, 1) * S), 1)  # texels per work unit
    light = _ShadowLights(points, S)

    def add(res):
        rays, occ, below, behind, skipped, assumed = res
        stats["assumed_lit"] += assumed
        stats["rays"] += rays
        stats["occluded_rays"] += occ
        stats["below_horizon"] += below
        stats["behind_light"] += behind
        skipped_per_light[:] += skipped

    pool = ThreadPoolExecutor(n_threads) if n_threads > 1 and P and n > block else None
    pending: list = []
    try:
        for sl in _chunks(n, max(chunk // S, 1)):  # the former chunks: the BLAS fallback's arrays
            ctx = _ShadowChunk(raycaster, light, geom, idx[sl], lit[:, sl], None if trace is None else trace[:, sl])
            for f in pending:  # the previous chunk's blocks (bounded memory)
                add(f.result())
            pending = []
            for b in _chunks(sl.stop - sl.start, block):
                if pool is None:
                    add(ctx.run(b))
                else:
                    pending.append(pool.submit(ctx.run, b))
        for f in pending:
            add(f.result())
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
    stats["skipped_pairs"] = stats["below_horizon"] + stats["behind_light"]
    stats["skipped_per_light"] = skipped_per_light.tolist()
    stats["seconds"] = time.perf_counter() - t0
    return LightVisibility(lit, S, None if texels is None else idx, stats)


class _ShadowLights:
    """The light points of `light_visibility`, component by component, and the sample pattern."""

    def __init__(self, points: LightPoints, S: int):
        self.points, self.S, self.P = points, S, len(points)
        self.pattern, self.cell = _sample_pattern(S)
        self.has_cell = np.any(points.cell_u != 0, axis=1) | np.any(points.cell_v != 0, axis=1)
        self.has_normal = np.any(points.normals != 0, axis=1)
        self.L, self.N, self.cu, self.cv = (np.ascontiguousarray(np.asarray(a, dtype=np.float64).reshape(-1, 3).T)
                                            for a in (points.positions, points.normals, points.cell_u, points.cell_v))
        with np.errstate(all="ignore"):
            self.max_abs = float(np.max(np.abs(self.L), initial=0.0))
            self.normal_l1 = np.sum(np.abs(self.N), axis=0)  # (P,)


class _ShadowChunk:
    """One chunk of texels of `light_visibility`; `run(block)` does a block of its texels (a slice
    of the chunk) against all light points: horizon / bar tests, the rays of the active pairs (one
    Embree call, texels in order), lit counts written into `lit` (P, n_chunk); it returns (rays,
    occluded rays, below horizon, behind the bar, skipped pairs per light, pairs taken as lit
    without a ray (not in `trace`)). Blocks are disjoint, so
    they may run on several threads.

    Exactly the former per-light code's numbers: the tests' differences L - p and each ray's
    float64 values come from the same elementwise operations (done per component here); a test
    dot product whose sign could depend on its rounding (|x| <= `_DOT_SIGN_TOL` x a bound of
    sum|a_i b_i|: in practice never, except exact zeros such as a light in a texel's plane) is
    recomputed by the former call: einsum on those rows (einsum's rows do not depend on the rest of
    the batch) or the matrix-vector product over the whole chunk (BLAS rows may)."""

    def __init__(self, raycaster, light: _ShadowLights, geom: TexelGeometry, ti: np.ndarray, lit: np.ndarray,
                 trace: np.ndarray | None = None):

        self.rc, self.light, self.ti, self.lit, self.trace = raycaster, light, ti, lit, trace
        self.eps = raycaster.epsilon
        self.p = geom.position[ti]
        self.fn = geom.face_normal[ti].astype(np.float64)
        origin = raycaster.offset_points(self.p, self.fn)
        self.pT = np.ascontiguousarray(self.p.T)
        self.fT = np.ascontiguousarray(self.fn.T)
        self.oT = np.ascontiguousarray(origin.T)
        self.origin_ok = np.all(np.isfinite(origin), axis=1)
        rel = origin - raycaster.offset  # Embree's frame, as RayCaster._prepare
        # `rel + 0.0 * d` (tnear = 0) equals rel except at signed zeros: keep the float64 path there
        self.rel, self.rel32 = (rel, None) if np.any(rel == 0.0) else (None, rel.astype(np.float32))
        if light.S > 1:  # per-texel Cranley-Patterson rotation within one grid cell (deterministic)
            k = ti.astype(np.float64)[:, None]
            jitter = (np.mod(k * np.array(_R2), 1.0) - 0.5) * light.cell  # (n, 2)
            self.ju, self.jv = np.ascontiguousarray(jitter[:, 0]), np.ascontiguousarray(jitter[:, 1])
        # sign thresholds of the tests' dot products (|d_i| <= max|L| + max|p|, up to rounding)
        with np.errstate(all="ignore"):
            dmax = (light.max_abs + float(np.max(np.abs(self.p), initial=0.0))) * (1.0 + 1e-12)
            fmax = float(np.max(np.sum(np.abs(self.fn), axis=1), initial=0.0))
            self.thr_h = _DOT_SIGN_TOL * dmax * fmax + 1e-290
            self.thr_a = _DOT_SIGN_TOL * dmax * light.normal_l1 + 1e-290  # (P,)
            # NaN / inf / huge (overflowing) values anywhere: no sign is trusted, all tests redone
            self.redo_all = not dmax * np.max(np.append(light.normal_l1, fmax)) < 1e100
        self._lock = threading.Lock()
        self._bar = {}  # light -> former (L - p) @ normal over the chunk

    # --- tests -------------------------------------------------------------------------------------
    def _bar_dot(self, li: int) -> np.ndarray:
        with self._lock:
            g = self._bar.get(li)
            if g is None:
                d = self.light.points.positions[li] - self.p
                g = self._bar[li] = d @ self.light.points.normals[li]
        return g

    def _active(self, blk: slice):
        """(b, P) bool: above the horizon and in front of the bar; and how many are below the horizon."""
        lt = self.light
        d = [lt.L[c][None, :] - self.pT[c, blk][:, None] for c in range(3)]  # L - p, (b, P)
        tmp = np.empty_like(d[0])
        with np.errstate(invalid="ignore", over="ignore"):
            h = self.fT[0, blk][:, None] * d[0]
            for c in (1, 2):
                h += np.multiply(self.fT[c, blk][:, None], d[c], out=tmp)
            above = h > self.thr_h
            unsure = np.abs(h, out=h) <= self.thr_h if not self.redo_all else np.ones_like(above)
        if unsure.any():  # the former einsum on those rows
            r, c = np.nonzero(unsure)
            dd = np.stack([d[0][r, c], d[1][r, c], d[2][r, c]], axis=1)
            above[r, c] = np.einsum("ij,ij->i", self.fn[blk.start + r], dd) > 0.0
        below = above.size - int(np.count_nonzero(above))
        if not lt.has_normal.any():
            return above, below
        N = lt.N
        with np.errstate(invalid="ignore", over="ignore"):
            a = np.multiply(N[0][None, :], d[0], out=d[0])
            for c in (1, 2):
                a += np.multiply(N[c][None, :], d[c], out=tmp)
            ahead = a < -self.thr_a[None, :]
            unsure = np.abs(a, out=a) <= self.thr_a[None, :] if not self.redo_all else np.ones_like(ahead)
        if not lt.has_normal.all():
            ahead |= ~lt.has_normal[None, :]
            unsure &= lt.has_normal[None, :]
        unsure &= above
        if unsure.any():  # the former BLAS product over the whole chunk, per light
            r, c = np.nonzero(unsure)
            for li in np.unique(c):
                sel = c == li
                ahead[r[sel], li] = self._bar_dot(int(li))[blk.start + r[sel]] < 0.0
        ahead &= above
        return ahead, below

    # --- rays ---------------------------------------------------------------------------------------
    def run(self, blk: slice):
        lt = self.light
        act, below = self._active(blk)
        n_above = act.size - below
        skipped = (blk.stop - blk.start) - np.count_nonzero(act, axis=0)  # per light
        assumed = 0
        if self.trace is not None:  # active pairs not traced: lit without a ray
            skip = act & ~self.trace[:, blk].T
            assumed = int(np.count_nonzero(skip))
            if assumed:
                act &= ~skip
        flat = np.flatnonzero(act)  # texel-major
        rays = occluded = 0
        tj, li = np.divmod(flat, lt.P)
        if flat.size:
            tj += blk.start
            if lt.S == 1:
                groups = [(None, 1)]
            else:
                c = lt.has_cell[li]
                groups = [(np.flatnonzero(c), lt.S), (np.flatnonzero(~c), 1)]
            vals = np.empty(flat.size, np.uint8)
            for sel, s in groups:
                if sel is None:
                    vals[:], r, o = self._cast(tj, li, s)
                elif sel.size:
                    vals[sel], r, o = self._cast(tj[sel], li[sel], s)
                else:
                    continue
                rays += r
                occluded += o
        if flat.size or assumed:  # (lit starts at 0: a block with neither keeps it)
            m = np.zeros(act.shape, np.uint8)
            if flat.size:
                m.reshape(-1)[flat] = vals
            if assumed:
                m[skip] = lt.S
            self.lit[:, blk] = m.T
        return rays, occluded, below, n_above - flat.size - assumed, skipped, assumed

    def _cast(self, t, li, s):
        """Lit counts, rays and occluded rays of the pairs (chunk texel t, light li), s samples each.
        Arrays are (s, k): sample-major, then the pairs' texel-major order (long inner loops)."""
        lt, k, eps = self.light, len(t), self.eps
        if s == 1:
            dx, dy, dz = (np.take(lt.L[c], li)[None, :] - np.take(self.oT[c], t)[None, :] for c in range(3))
        else:
            # (pattern + jitter) * 2 - 1 in [-1, 1], wrapped within the cell; per component (S, k)
            su = (lt.pattern[:, 0, None] + np.take(self.ju, t)[None, :]) * 2.0 - 1.0
            su = _mod2(su + 1.0) - 1.0
            sv = (lt.pattern[:, 1, None] + np.take(self.jv, t)[None, :]) * 2.0 - 1.0
            sv = _mod2(sv + 1.0) - 1.0
            comps = []
            for c in range(3):  # ((L + su cu) + sv cv) - origin
                x = su * np.take(lt.cu[c], li)
                x += np.take(lt.L[c], li)
                x += sv * np.take(lt.cv[c], li)
                x -= np.take(self.oT[c], t)
                comps.append(x)
            dx, dy, dz = comps
        dist = norm3(dx, dy, dz)  # (s, k)
        good = dist > 2 * eps  # the others count as occluded, no ray
        all_good = bool(good.all())
        rows = t if s == 1 else np.tile(t, s)
        if all_good:
            comps, tg = (dx.reshape(-1), dy.reshape(-1), dz.reshape(-1)), dist.reshape(-1)
        else:
            comps, tg = (dx[good], dy[good], dz[good]), dist[good]
            rows = rows[good.reshape(-1)]
        # RayCaster.occluded's checks, on the same rays (all good: no NaN distance)
        if not (np.all(self.origin_ok[t]) and (np.all(np.isfinite(tg)) or all(np.all(np.isfinite(c)) for c in comps))):
            raise FaceLightError("occluded: ray origins or directions are NaN/inf")
        if not all_good and np.any(np.isnan(dist)):
            raise FaceLightError("occluded: tfar has NaN values")
        d = np.empty((len(tg), 3))
        for c in range(3):
            np.divide(comps[c], tg, out=d[:, c])
        tfar = np.subtract(tg, eps, out=tg)  # (tg is no longer needed)
        np.maximum(tfar, 0.0, out=tfar)
        np.minimum(tfar, _F32_MAX, out=tfar)
        if self.rel32 is not None:
            start = np.take(self.rel32, rows, axis=0)
        else:
            start = (np.take(self.rel, rows, axis=0) + 0.0 * d).astype(np.float32)
        occ = self.rc.occluded_f32(start, d.astype(np.float32), tfar.astype(np.float32))
        if not all_good:
            full = np.ones((s, k), bool)
            full[good] = occ
            occ = full
        occ = occ.reshape(s, k).view(np.uint8)
        n_occ = occ[0].copy()  # occluded rays per pair (s <= 255)
        for q in range(1, s):
            n_occ += occ[q]
        return (s - n_occ) * np.uint8(lt.S // s), k * s, int(np.count_nonzero(occ))


def _mod2(x):
    """np.mod(x, 2.0) for x in [-2, 4) (the sample offsets: one wrap at most), the same values up to
    the sign of a zero: fmod gives x or the exact x - 2, and numpy adds 2 to a negative remainder
    (rounded, possibly to 2.0 itself: not wrapped again)."""
    r = x.copy()
    np.add(x, 2.0, out=r, where=x < 0.0)
    np.subtract(x, 2.0, out=r, where=x >= 2.0)
    return r


# --- photos into texture space -------------------------------------------------------------------
@dataclass
class Observations:
    """Photo values sampled at the texels. (V, N[, C]) arrays, views in `camera_names` order.

    `values` (float32 (V, N, C)): bilinear samples of the photo at the distorted projection of each
    texel centre, 0 where not observed; `valid` (bool (V, N)): observed (visible with a positive
    weight, the photo present, every pixel with a non-zero bilinear weight finite); `weight`
    (float16 (V, N)): `Visibility.weight` where valid, else 0. `nan_masked` (V,): observations
    dropped because a photo pixel under their footprint was NaN/inf; `missing`: views without a
    photo (all invalid).
    """

    camera_names: list[str]
    values: np.ndarray
    valid: np.ndarray
    weight: np.ndarray
    nan_masked: np.ndarray
    missing: list[str] = field(default_factory=list)
    texels: np.ndarray | None = None
    stats: dict = field(default_factory=dict)

    def nbytes(self) -> int:
        return int(self.values.nbytes + self.valid.nbytes + self.weight.nbytes)


def bilinear(image: np.ndarray, pix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear samples (n, C) of an (H, W, C) image at pixel coordinates (n, 2) (OpenCV: centre of
    pixel [i, j] at (j, i)), inside [0, W-1] x [0, H-1], and a mask of samples whose footprint (the
    pixels with a non-zero weight) is all finite. Non-finite pixels never reach the values."""
    out = np.zeros((len(pix), image.shape[2]), np.float64)
    good = np.ones(len(pix), bool)
    for yy, xx, w in bilinear_taps(pix, *image.shape[:2]):
        tap = image[yy, xx].astype(np.float64)
        fin = np.all(np.isfinite(tap), axis=1)
        good &= fin | (w <= 0)
        out += w[:, None] * np.where(fin[:, None], tap, 0.0)
    return out, good


def bilinear_taps(pix: np.ndarray, H: int, W: int, dtype=np.float64):
    """The four (row (n,), col (n,), weight (n,) in `dtype`) taps of `bilinear` at pixel
    coordinates (n, 2) of an H x W image (clamped inside it; weights sum to 1)."""
    x = np.clip(pix[:, 0], 0.0, W - 1)
    y = np.clip(pix[:, 1], 0.0, H - 1)
    x0 = np.minimum(np.floor(x).astype(np.int64), max(W - 2, 0))
    y0 = np.minimum(np.floor(y).astype(np.int64), max(H - 2, 0))
    fx, fy = (x - x0).astype(dtype, copy=False), (y - y0).astype(dtype, copy=False)
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    return ((y0, x0, (1 - fx) * (1 - fy)), (y0, x1, fx * (1 - fy)),
            (y1, x0, (1 - fx) * fy), (y1, x1, fx * fy))


def sample_photos(geom: TexelGeometry, images: Mapping, cameras: Sequence[Camera], vis: Visibility, *,
                  chunk: int = TEXEL_CHUNK) -> Observations:
    """Sample one frame's photos (`images`: camera name -> (H, W[, C]) array or EXR path) into the
    texels that `vis` says each camera sees with a positive weight. Projection through
    `Camera.project` with distortion (the photos are distorted; nothing is undistorted)."""

    t0 = time.perf_counter()
    names = [c.name for c in cameras]
    if names != list(vis.camera_names):
        raise FaceLightError(f"sample_photos: cameras {names} differ from the visibility's {vis.camera_names}")
    idx = vis.texels if vis.texels is not None else np.arange(geom.n_texels)
    n, V = len(idx), len(cameras)
    loaded, C = {}, None
    for cam in cameras:
        img = images.get(cam.name)
        if img is None:
            continue
        if not isinstance(img, np.ndarray):
            img = read_exr(img, allow_nonfinite=True)
        img = img[..., None] if img.ndim == 2 else img
        if img.shape[:2] != (cam.height, cam.width):
            raise FaceLightError(f"photo of {cam.name} is {img.shape[1]}x{img.shape[0]}, the camera is "
                                 f"{cam.width}x{cam.height}")
        if C is not None and img.shape[2] != C:
            raise FaceLightError(f"photo of {cam.name} has {img.shape[2]} channels, others {C}")
        C = img.shape[2]
        loaded[cam.name] = img
    C = C or 1
    values = np.zeros((V, n, C), np.float32)
    valid = np.zeros((V, n), bool)
    weight = np.zeros((V, n), np.float16)
    nan_masked = np.zeros(V, np.int64)
    missing = [c.name for c in cameras if c.name not in loaded]
    for v, cam in enumerate(cameras):
        if cam.name not in loaded:
            continue
        img = loaded[cam.name]
        wv = vis.weight(v)
        seen = np.flatnonzero(wv > 0)
        for sl in _chunks(len(seen), chunk):
            s = seen[sl]
            pix = cam.project(geom.position[idx[s]])
            val, good = bilinear(img, pix)
            nan_masked[v] += int(np.count_nonzero(~good))
            keep = s[good]
            values[v, keep] = val[good]
            valid[v, keep] = True
            weight[v, keep] = wv[keep]
    stats = {"observations": int(valid.sum()), "nan_masked": int(nan_masked.sum()), "missing_views": len(missing),
             "seconds": time.perf_counter() - t0}
    return Observations(names, values, valid, weight, nan_masked, missing, None if vis.texels is None else idx, stats)
