"""Which light point reaches which texel: batched, threaded shadow rays (`light_visibility`)."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from ...base.errors import FaceLightError
from ...base.threads import default_threads
from ...geometry.raycast import norm3
from ...lights.model import grid_columns
from .bake import TEXEL_CHUNK, TexelGeometry, chunk_ranges, texel_subset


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
    idx = texel_subset(geom.n_texels, texels)
    n, P = len(idx), len(points)
    lit = np.zeros((P, n), np.uint8)
    if trace is not None:
        trace = np.asarray(trace, bool)
        if trace.shape != (P, n):
            raise FaceLightError(f"light_visibility: trace is {trace.shape}, expected {(P, n)}")
    stats = {"pairs": P * n, "below_horizon": 0, "behind_light": 0, "rays": 0, "occluded_rays": 0,
             "samples": S, "assumed_lit": 0}
    skipped_per_light = np.zeros(P, np.int64)
    n_threads = max(int(threads), 1) if threads is not None else default_threads()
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
        for sl in chunk_ranges(n, max(chunk // S, 1)):  # the former chunks: the BLAS fallback's arrays
            ctx = _ShadowChunk(raycaster, light, geom, idx[sl], lit[:, sl], None if trace is None else trace[:, sl])
            for f in pending:  # the previous chunk's blocks (bounded memory)
                add(f.result())
            pending = []
            for b in chunk_ranges(sl.stop - sl.start, block):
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
