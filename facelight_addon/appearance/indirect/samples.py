"""Fixed texture-space samples of indirect light (Xu et al. 2022, section 6, step 1).

From a texel's 3D position, N rays leave over the hemisphere of its (interpolated) normal,
stratified and cosine-weighted; each ray's nearest hit is stored as the hit's texels (the 4
texels of a bilinear lookup at the hit's UV, with their weights). The directions stay fixed
while the fit runs, so the indirect light a texel receives is a fixed linear map of the maps.

What carries nothing (weight 0, counted in `stats`): a ray that leaves the mesh (the studio is
dark apart from the bars, which the direct term holds), a ray that goes below the texel's own
triangle, one that hits its own triangle or the back of a surface, and a hit whose bilinear
texels are all off the UV charts or across a UV seam (a texel farther from the hit than a few
texel widths in 3D is another chart's).

Openness: the cosine-weighted share of a texel's hemisphere that sees no mesh (1 open, 0 closed:
ambient occlusion). Only texels whose openness is below a threshold shoot rays: the paper's
"indirect illumination only in face concavities".
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ...base.vectors import tangent_basis, unit

#: a texel's bilinear texel counts for its hit when it lies within this many of its texel widths (3D)
SEAM_TEXELS = 3.0
#: the smallest cosine to the sampling normal a sample divides by (rays this grazing are rare)
MIN_COS = 1e-3


def hemisphere_samples(n_texels: int, n_rays: int, rng: np.random.Generator) -> np.ndarray:
    """(n_texels, n_rays, 3) cosine-weighted unit directions in a local frame (z the normal):
    an a x b stratified grid (a = floor(sqrt N), b = N // a, the rest uniform), shifted by a
    random offset per texel (Cranley-Patterson rotation), so neighbours' patterns differ."""
    a = max(int(np.sqrt(n_rays)), 1)
    b = max(n_rays // a, 1)
    grid = (np.stack(np.meshgrid(np.arange(a), np.arange(b), indexing="ij"), -1).reshape(-1, 2) + 0.5) / (a, b)
    extra = n_rays - len(grid)
    u = np.broadcast_to(grid[:n_rays], (n_texels, min(len(grid), n_rays), 2))
    if extra > 0:
        u = np.concatenate([u, rng.random((n_texels, extra, 2))], axis=1)
    u = np.mod(u + rng.random((n_texels, 1, 2)), 1.0)
    r = np.sqrt(u[..., 0])
    phi = 2.0 * np.pi * u[..., 1]
    z = np.sqrt(np.maximum(1.0 - u[..., 0], 0.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def world_directions(local: np.ndarray, normal: np.ndarray, tangent: np.ndarray) -> np.ndarray:
    """Local (T, N, 3) directions into the world frame of each texel's (tangent, bitangent, normal)."""
    n = unit(np.asarray(normal, np.float64))
    t1, t2 = tangent_basis(n, np.asarray(tangent, np.float64))
    return (local[..., 0:1] * t1[:, None] + local[..., 1:2] * t2[:, None] + local[..., 2:3] * n[:, None])


def openness(geom, rc, texels, n_rays: int = 32, seed: int = 0, chunk: int = 1 << 14) -> np.ndarray:
    """(len(texels),) the cosine-weighted share of each texel's hemisphere that sees no mesh
    (occlusion rays: any surface in the way closes it)."""
    texels = np.asarray(texels, np.int64)
    rng = np.random.default_rng(seed)
    out = np.ones(len(texels))
    for s in range(0, len(texels), chunk):
        ti = texels[s:s + chunk]
        d = world_directions(hemisphere_samples(len(ti), n_rays, rng), geom.normal[ti], geom.tangent[ti])
        fn = geom.face_normal[ti].astype(np.float64)
        below = np.einsum("tnk,tk->tn", d, fn) <= 0  # below its own triangle: closed
        o = rc.offset_points(geom.position[ti], fn)
        hit = rc.occluded(np.broadcast_to(o[:, None], d.shape), d, tnear=rc.epsilon)
        out[s:s + chunk] = 1.0 - (hit | below).mean(axis=1)
    return out


@dataclass
class IndirectSamples:
    """The fixed samples of the texels that shoot rays (`texels`, global texel indices, T_c).

    `dirs` (T_c, N, 3) float32 world unit directions; `corner` (T_c, N, 4) int32 index into
    `sources` (the texels hits land on, global indices), -1 where none; `weight` (T_c, N, 4)
    float32 bilinear weights (summing to 1 over a valid hit's corners, 0 for a ray that carries
    nothing). `stats`: rays, hits and each kind of ray that carries nothing."""

    texels: np.ndarray
    dirs: np.ndarray
    corner: np.ndarray
    weight: np.ndarray
    sources: np.ndarray
    n_rays: int
    stats: dict = field(default_factory=dict)

    @property
    def n_texels(self) -> int:
        return int(len(self.texels))

    def nbytes(self) -> int:
        return int(self.dirs.nbytes + self.corner.nbytes + self.weight.nbytes + self.sources.nbytes)


def hit_corners(geom, mesh, tri, bu, bv, hit_point):
    """The bilinear texels of hits on triangles `tri` at barycentrics (bu, bv) (hit_point (n, 3)):
    (texel (n, 4) int64, -1 invalid; weight (n, 4), renormalized over the valid corners, 0 where
    none is valid). A corner is valid when it is a texel of the map within SEAM_TEXELS of its
    texel widths of the hit in 3D (else the lookup crossed a UV seam into another chart)."""
    R = geom.resolution
    uv_c = mesh.uvs[mesh.face_uvs[tri]]  # (n, 3, 2)
    w = np.stack([1.0 - bu - bv, bu, bv], axis=-1)
    uv = np.einsum("nk,nkc->nc", w, uv_c)
    x = uv[:, 0] * R - 0.5
    y = (1.0 - uv[:, 1]) * R - 0.5
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = x - x0, y - y0
    cols = np.stack([x0, x0 + 1, x0, x0 + 1], axis=1)
    rows = np.stack([y0, y0, y0 + 1, y0 + 1], axis=1)
    wts = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
    inside = (cols >= 0) & (cols < R) & (rows >= 0) & (rows < R)
    tex = np.where(inside, geom.texel_at[np.clip(rows, 0, R - 1) * R + np.clip(cols, 0, R - 1)], -1)
    ok = tex >= 0
    k = np.maximum(tex, 0)
    dist = np.linalg.norm(geom.position[k] - hit_point[:, None, :], axis=2)
    reach = SEAM_TEXELS * 1e-3 * np.maximum(geom.stretch[k].max(axis=2).astype(np.float64), 1e-6)
    ok &= dist <= reach
    wts = np.where(ok, wts, 0.0)
    total = wts.sum(axis=1, keepdims=True)
    good = total[:, 0] > 1e-6
    wts = np.where(good[:, None], wts / np.maximum(total, 1e-300), 0.0)
    tex = np.where(ok & good[:, None], tex, -1)
    return tex, wts


def cast_samples(geom, mesh, rc, texels, n_rays: int, seed: int = 0, chunk: int = 1 << 13) -> IndirectSamples:
    """Shoot `n_rays` stratified cosine-weighted rays from each of `texels` (global indices) and
    keep their hits as bilinear texels (see the module docstring for what carries nothing)."""
    t0 = time.perf_counter()
    texels = np.asarray(texels, np.int64)
    T, N = len(texels), int(n_rays)
    rng = np.random.default_rng(seed)
    vnormals = mesh.vertex_normals()
    dirs = np.zeros((T, N, 3), np.float32)
    corner_tex = np.full((T, N, 4), -1, np.int64)
    weight = np.zeros((T, N, 4), np.float32)
    counts = {"rays": T * N, "hits": 0, "left_mesh": 0, "below_surface": 0, "own_triangle": 0, "back_face": 0,
              "off_chart": 0}
    for s in range(0, T, chunk):
        ti = texels[s:s + chunk]
        d = world_directions(hemisphere_samples(len(ti), N, rng), geom.normal[ti], geom.tangent[ti])
        fn = geom.face_normal[ti].astype(np.float64)
        below = np.einsum("tnk,tk->tn", d, fn) <= 0
        o = rc.offset_points(geom.position[ti], fn)
        h = rc.intersect(np.broadcast_to(o[:, None], d.shape), d, tnear=rc.epsilon)
        own = h.hit & (h.triangle == geom.triangle[ti].astype(np.int64)[:, None])
        n_hit = h.interpolate(mesh, vnormals)  # the hit's smooth normal (the bake's orientation)
        back = h.hit & (np.einsum("tnk,tnk->tn", np.nan_to_num(n_hit), d) > 0)
        good = h.hit & ~below & ~own & ~back
        counts["left_mesh"] += int((~h.hit & ~below).sum())
        counts["below_surface"] += int(below.sum())
        counts["own_triangle"] += int((own & ~below).sum())
        counts["back_face"] += int((back & ~own & ~below).sum())
        gi = np.flatnonzero(good.ravel())
        tex, wts = hit_corners(geom, mesh, h.triangle.ravel()[gi], h.u.ravel()[gi], h.v.ravel()[gi],
                               h.points(mesh).reshape(-1, 3)[gi])
        off = tex.max(axis=1) < 0
        counts["off_chart"] += int(off.sum())
        counts["hits"] += int((~off).sum())
        ct = corner_tex[s:s + chunk].reshape(-1, 4)
        wt = weight[s:s + chunk].reshape(-1, 4)
        ct[gi], wt[gi] = tex, wts
        dirs[s:s + chunk] = d
    sources, inv = np.unique(corner_tex[corner_tex >= 0], return_inverse=True)
    corner = np.full(corner_tex.shape, -1, np.int32)
    corner[corner_tex >= 0] = inv.astype(np.int32)
    counts["sources"] = int(len(sources))
    counts["seconds"] = time.perf_counter() - t0
    return IndirectSamples(texels, dirs, corner, weight, sources.astype(np.int64), N, counts)
