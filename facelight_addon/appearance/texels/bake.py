"""The mesh rasterized into its UV square: `bake` makes the TexelGeometry (positions, normals,
tangent frames, stretch) of every texel, with the gutter around each chart."""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from ...base.errors import FaceLightError
from ...geometry.mesh import Mesh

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


def check_resolution(resolution: int) -> int:
    r = int(resolution)
    if r != resolution or not MIN_RESOLUTION <= r <= MAX_RESOLUTION:
        raise FaceLightError(f"texture resolution must be an integer in {MIN_RESOLUTION}..{MAX_RESOLUTION} "
                             f"(got {resolution!r})")
    return r


def normalize_rows(a: np.ndarray, fallback: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Unit rows of a (N, 3) and a mask of rows that had zero/non-finite length (replaced by
    `fallback` rows when given, else left 0)."""
    n = np.linalg.norm(a, axis=-1, keepdims=True)
    ok = (n[..., 0] > 1e-300) & np.isfinite(n[..., 0])
    out = np.divide(a, n, out=np.zeros_like(a), where=ok[..., None])
    if fallback is not None:
        out = np.where(ok[..., None], out, fallback)
    return out, ~ok


def chunk_ranges(n: int, size: int):
    for s in range(0, n, size):
        yield slice(s, min(s + size, n))


def texel_subset(n: int, texels) -> np.ndarray:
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
    t_face, _ = normalize_rows(frames["dPdu"])
    n_c = vnormals[mesh.faces]  # (F, 3, 3)
    t_c = t_face[:, None, :] - n_c * np.einsum("fkj,fj->fk", n_c, t_face)[..., None]
    t_c, _ = normalize_rows(t_c)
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
    smooth, _ = normalize_rows(smooth.reshape(-1, 3), t_c.reshape(-1, 3))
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
    for sl in chunk_ranges(N, TEXEL_CHUNK):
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
        n, bad = normalize_rows(interp(N_c, tr, w1, w2), fn)
        if np.any(zero_fn):
            fn[zero_fn] = n[zero_fn]
            counts["zero_area_faces"] += int(np.count_nonzero(zero_fn))
        counts["normal_fallback"] += int(np.count_nonzero(bad))
        t = interp(T_c, tr, w1, w2)
        t -= n * np.einsum("nj,nj->n", n, t)[:, None]
        t, tbad = normalize_rows(t)
        if np.any(tbad):  # tangent along the normal: any direction in the tangent plane
            counts["tangent_fallback"] += int(np.count_nonzero(tbad))
            nb = n[tbad]
            axis = np.where(np.abs(nb[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
            t[tbad], _ = normalize_rows(axis - nb * np.einsum("nj,nj->n", nb, axis)[:, None])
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
