"""Ray casting against a triangle mesh with Embree (the `embreex` binding), float64 API.

`RayCaster(mesh)` builds one static Embree scene; `intersect` returns the nearest hit of each ray
(`Hits`: distance t, triangle index, barycentric u, v, hit mask) and `occluded` whether anything
lies on each segment. Both take float64 (..., 3) arrays of any batch shape (0 rays included) and
work through them in chunks of `chunk` rays, so memory stays bounded for big batches.

Precision. Embree works in float32. To keep float32 rounding relative to the mesh and not to
the world origin, the mesh and the ray origins are translated by the mesh's bounding-box centre
before conversion. Each Embree hit is then re-solved in float64 against the same triangle
(Moller-Trumbore), so `t`, `u`, `v` are float64-accurate for the triangle Embree picked; only
the choice of triangle (near shared edges, or between surfaces closer than float32 can separate)
carries float32 uncertainty, about 1e-7 of the mesh size.

Self-intersection. A ray that starts on the surface can hit its own triangle at t ~ 1e-7 of the
mesh size because of that rounding. `RayCaster.epsilon` = `EPSILON_SCALE` x the bounding-box
diagonal (1e-5: 3 micrometres for a 0.3 m head) is the distance to skip. Start rays leaving the
surface at `offset_points(points, normals)` (epsilon along the normal: measured on a 0.1 m
icosphere, no self-hit in 50,000 outward rays down to grazing, while 1e-3 epsilon still self-hits
5% of them); `tnear=epsilon` along the ray works too except at grazing angles, where the normal
offset is only epsilon x cos. Shorten shadow rays towards a light by epsilon. Triangles are
two-sided (back faces hit too).

Directions need not be unit length: they are normalized here, and t, tnear, tfar are distances
(metres) along the unit direction. Zero or non-finite directions or origins raise FaceLightError.

Bulk occlusion. `occluded_f32` is the unchecked core of `occluded` for callers that build their
rays themselves (shadow rays, appearance.texels.light_visibility): float32 origins already in Embree's
frame (world minus `offset`), float32 unit directions and float32 tfar, passed to Embree as they
are. The scene is committed when the RayCaster is built, so queries may run on several threads at
once (embreex releases the GIL while it traces).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..base.errors import FaceLightError
from .mesh import Mesh

#: self-intersection distance as a fraction of the mesh's bounding-box diagonal
EPSILON_SCALE = 1e-5
#: rays per Embree call (bounded memory: ~100 bytes per ray in flight)
DEFAULT_CHUNK = 1 << 18
_F32_MAX = float(np.finfo(np.float32).max)


@dataclass
class Hits:
    """Nearest hits of a batch of rays, shaped like the batch. Where `hit` is False: t = inf,
    triangle = -1, u = v = 0. The hit point is (1 - u - v) A + u B + v C for the triangle's
    vertices (A, B, C) = vertices[faces[triangle]], equal to origin + t * unit(direction)."""

    t: np.ndarray  # float64
    triangle: np.ndarray  # int64
    u: np.ndarray  # float64
    v: np.ndarray  # float64
    hit: np.ndarray  # bool

    def points(self, mesh: Mesh) -> np.ndarray:
        """Hit points from the barycentrics (NaN where missed)."""
        tri = np.where(self.hit, self.triangle, 0)
        V = mesh.vertices[mesh.faces[tri]]
        w = np.stack([1.0 - self.u - self.v, self.u, self.v], axis=-1)
        p = np.einsum("...k,...kj->...j", w, V)
        return np.where(self.hit[..., None], p, np.nan)

    def interpolate(self, mesh: Mesh, per_vertex: np.ndarray) -> np.ndarray:
        """Barycentric interpolation of per-vertex values, (V,) or (V, C), at the hits (NaN where
        missed); shape = the batch shape (+ (C,))."""
        per_vertex = np.asarray(per_vertex, dtype=np.float64)
        flat = per_vertex.reshape(len(per_vertex), -1)
        tri = np.where(self.hit, self.triangle, 0)
        vals = flat[mesh.faces[tri]]  # (..., 3, C)
        w = np.stack([1.0 - self.u - self.v, self.u, self.v], axis=-1)
        out = np.einsum("...k,...kc->...c", w, vals)
        out = np.where(self.hit[..., None], out, np.nan)
        return out.reshape(self.hit.shape + per_vertex.shape[1:])


def _as_rays(origins, dirs, where: str) -> tuple[np.ndarray, np.ndarray, tuple]:
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(dirs, dtype=np.float64)
    if o.shape[-1:] != (3,) or d.shape[-1:] != (3,):
        raise FaceLightError(f"{where}: origins and directions must be (..., 3) arrays "
                             f"(got {o.shape} and {d.shape})")
    shape = np.broadcast_shapes(o.shape, d.shape)[:-1]
    o = np.broadcast_to(o, shape + (3,)).reshape(-1, 3)
    d = np.broadcast_to(d, shape + (3,)).reshape(-1, 3)
    if not (np.all(np.isfinite(o)) and np.all(np.isfinite(d))):
        raise FaceLightError(f"{where}: ray origins or directions are NaN/inf")
    n = _row_norms(d)
    if n.size and not np.all(n > 0):
        raise FaceLightError(f"{where}: {int(np.sum(~(n > 0)))} ray directions have zero length")
    u = np.empty_like(d)
    for c in range(3):  # d / n[:, None], a column at a time (same values, no length-3 inner loop)
        np.divide(d[:, c], n, out=u[:, c])
    return o, u, shape


def norm3(x, y, z):
    """np.linalg.norm over the rows of components (x, y, z), bit for bit (numpy adds a row's three
    squares left to right), without numpy's slow length-3 reduction."""
    r = x * x
    r += y * y
    r += z * z
    return np.sqrt(r, out=r)


def _row_norms(d: np.ndarray) -> np.ndarray:
    """np.linalg.norm(d, axis=1) of an (n, 3) array (`norm3` of its columns)."""
    return norm3(d[:, 0], d[:, 1], d[:, 2])


def _as_dist(value, shape, where: str, name: str) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64)
    try:
        a = np.broadcast_to(a, shape).reshape(-1)
    except ValueError:
        raise FaceLightError(f"{where}: {name} has shape {a.shape}, rays have {shape}") from None
    if np.any(np.isnan(a)):
        raise FaceLightError(f"{where}: {name} has NaN values")
    return a


class RayCaster:
    """Nearest-hit and occlusion queries against one triangle mesh (see the module docstring)."""

    def __init__(self, mesh: Mesh, chunk: int = DEFAULT_CHUNK, epsilon: float | None = None):
        try:
            from embreex import mesh_construction, rtcore_scene
        except ImportError as err:  # pragma: no cover - the wheel is bundled
            raise FaceLightError(f"the embreex ray tracer is not available ({err})") from None
        V = np.asarray(mesh.vertices, dtype=np.float64).reshape(-1, 3)
        F = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
        if F.size and (F.min() < 0 or F.max() >= len(V)):
            raise FaceLightError("mesh: face vertex index out of range")
        if not np.all(np.isfinite(V)):
            raise FaceLightError("mesh: vertices are NaN/inf")
        self.mesh = mesh
        self.vertices = V
        self.faces = F
        self.chunk = max(int(chunk), 1)
        if len(V):
            lo, hi = V.min(axis=0), V.max(axis=0)
            self.offset = 0.5 * (lo + hi)
            self.diagonal = float(np.linalg.norm(hi - lo))
        else:
            self.offset, self.diagonal = np.zeros(3), 0.0
        self.epsilon = float(epsilon) if epsilon is not None else EPSILON_SCALE * max(self.diagonal, 1e-9)
        # triangle vertices relative to the offset, float64, for the refinement
        self._A = V[F[:, 0]] - self.offset
        self._E1 = V[F[:, 1]] - V[F[:, 0]]
        self._E2 = V[F[:, 2]] - V[F[:, 0]]
        self._scene = None
        if len(F):
            self._scene = rtcore_scene.EmbreeScene()
            self._v32 = np.ascontiguousarray(V - self.offset, dtype=np.float32)
            self._f32 = np.ascontiguousarray(F, dtype=np.int32)
            self._geometry = mesh_construction.TriangleMesh(self._scene, self._v32, self._f32)
            # commit now (embreex commits lazily on the first query, which two threads could race)
            z = np.zeros((0, 3), np.float32)
            self._scene.run(z, z, dists=np.zeros(0, np.float32), query="OCCLUDED")

    def offset_points(self, points, normals, sign: float = 1.0) -> np.ndarray:
        """Points moved by `epsilon` along their normals (the side rays will leave from)."""
        n = np.asarray(normals, dtype=np.float64)
        return np.asarray(points, dtype=np.float64) + sign * self.epsilon * n

    # --- queries ----------------------------------------------------------------------------
    def intersect(self, origins, dirs, tnear=0.0, tfar=np.inf) -> Hits:
        """Nearest hit with t in [tnear, tfar] (distances along unit directions)."""
        o, d, shape = _as_rays(origins, dirs, "intersect")
        t0 = _as_dist(tnear, shape, "intersect", "tnear")
        t1 = _as_dist(tfar, shape, "intersect", "tfar")
        n = len(o)
        t = np.full(n, np.inf)
        tri = np.full(n, -1, dtype=np.int64)
        u = np.zeros(n)
        v = np.zeros(n)
        if self._scene is not None:
            for s in range(0, n, self.chunk):
                sl = slice(s, s + self.chunk)
                t[sl], tri[sl], u[sl], v[sl] = self._intersect_chunk(o[sl], d[sl], t0[sl], t1[sl])
        hit = tri >= 0
        return Hits(t.reshape(shape), tri.reshape(shape), u.reshape(shape), v.reshape(shape), hit.reshape(shape))

    def occluded(self, origins, dirs, tfar=np.inf, tnear=0.0) -> np.ndarray:
        """True where some triangle lies at a distance in [tnear, tfar] along the ray."""
        o, d, shape = _as_rays(origins, dirs, "occluded")
        t0 = _as_dist(tnear, shape, "occluded", "tnear")
        t1 = _as_dist(tfar, shape, "occluded", "tfar")
        out = np.zeros(len(o), dtype=bool)
        if self._scene is not None:
            for s in range(0, len(o), self.chunk):
                sl = slice(s, s + self.chunk)
                out[sl] = self._occluded_chunk(o[sl], d[sl], t0[sl], t1[sl])
        return out.reshape(shape)

    def occluded_f32(self, start: np.ndarray, dirs: np.ndarray, tfar: np.ndarray) -> np.ndarray:
        """`occluded` without the checks and conversions: start (n, 3) float32 origins in Embree's
        frame (world minus `offset`, tnear already applied), dirs (n, 3) float32 unit directions,
        tfar (n,) float32 >= 0. Returns bool (n,), equal to what `occluded` gives for the same
        float32 rays. Thread-safe (the scene is committed at construction)."""
        n = len(start)
        if self._scene is None or n == 0:
            return np.zeros(n, dtype=bool)
        if n <= self.chunk:
            return self._scene.run(start, dirs, dists=tfar, query="OCCLUDED") != -1
        out = np.empty(n, dtype=bool)
        for s in range(0, n, self.chunk):
            sl = slice(s, s + self.chunk)
            out[sl] = self._scene.run(start[sl], dirs[sl], dists=tfar[sl], query="OCCLUDED") != -1
        return out

    # --- internals --------------------------------------------------------------------------
    def _prepare(self, o, d, t0, t1):
        """Embree has no tnear here: start the rays at tnear, shorten tfar by it."""
        t0 = np.maximum(t0, 0.0)
        start = np.empty((len(o), 3), np.float32)
        for c in range(3):  # (o - offset + t0 d) in float64, a column at a time, then to float32
            col = o[:, c] - self.offset[c]
            col += t0 * d[:, c]
            start[:, c] = col
        length = t1 - t0
        valid = length >= 0
        dist = np.clip(length, 0.0, _F32_MAX).astype(np.float32)
        return start, np.ascontiguousarray(d, dtype=np.float32), dist, valid, t0

    def _occluded_chunk(self, o, d, t0, t1):
        start, d32, dist, valid, _ = self._prepare(o, d, t0, t1)
        return self.occluded_f32(start, d32, dist) & valid

    def _intersect_chunk(self, o, d, t0, t1):
        start, d32, dist, valid, t0 = self._prepare(o, d, t0, t1)
        res = self._scene.run(start, d32, dists=dist, output=1)
        tri = np.asarray(res["primID"], dtype=np.int64)
        tri = np.where((np.asarray(res["geomID"]) >= 0) & valid, tri, -1)
        t = np.full(len(o), np.inf)
        u = np.zeros(len(o))
        v = np.zeros(len(o))
        h = tri >= 0
        if np.any(h):
            th, uh, vh = self._refine(o[h] - self.offset, d[h], tri[h],
                                      np.asarray(res["tfar"], dtype=np.float64)[h] + t0[h],
                                      np.asarray(res["u"], dtype=np.float64)[h],
                                      np.asarray(res["v"], dtype=np.float64)[h])
            t[h], u[h], v[h] = th, uh, vh
        return t, tri, u, v

    def _refine(self, o, d, tri, t32, u32, v32):
        """Float64 Moller-Trumbore on the triangle Embree hit; keep Embree's values where the
        ray is too close to parallel to the triangle's plane for the division to be trusted."""
        A, E1, E2 = self._A[tri], self._E1[tri], self._E2[tri]
        p = np.cross(d, E2)
        det = np.einsum("ij,ij->i", E1, p)
        scale = np.linalg.norm(E1, axis=1) * np.linalg.norm(E2, axis=1)
        ok = np.abs(det) > 1e-9 * np.maximum(scale, 1e-300)
        inv = 1.0 / np.where(ok, det, 1.0)
        s = o - A
        u = np.einsum("ij,ij->i", s, p) * inv
        q = np.cross(s, E1)
        v = np.einsum("ij,ij->i", d, q) * inv
        t = np.einsum("ij,ij->i", E2, q) * inv
        ok &= np.isfinite(t) & (np.abs(t - t32) <= 1e-4 * np.maximum(self.diagonal, np.abs(t32)) + 1e-9)
        # clamp barycentrics rounding just outside the triangle (Embree said it is inside)
        u = np.clip(u, 0.0, 1.0)
        v = np.clip(v, 0.0, 1.0)
        over = u + v > 1.0
        sv = np.where(over, u + v, 1.0)
        u, v = u / sv, v / sv
        return np.where(ok, t, t32), np.where(ok, u, u32), np.where(ok, v, v32)
