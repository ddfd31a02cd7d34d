"""The specular expansion as one compiled pass over (observation, light) pairs (numba).

`appearance.terms.expand_specular` spends most of a fit in array passes over every (observation, light)
pair: each pass reads and writes an (o, J) temporary. Compiled, each pair is a few dozen
multiply-adds in registers, pairs with the light below the horizon or shadowed are skipped, and
the sums into frames run over each light class's own frames only. The result is the numpy path's
(`appearance.terms._specular_chunk` and its frame sums) in float64 arithmetic, stored as float32; the
test suite checks the two agree. Without numba (`available()` False) the fit uses the numpy path.

Compiled on first use (~4-5 s) and cached on disk, so later processes load it (~0.5 s). The
cache is numba's `cache=True`: in the folder FACELIGHT_NUMBA_CACHE_DIR names when it is set (the
extension sets it to its user folder, `bpy.utils.extension_path_user`: an installed extension's
own folder may be read-only, and is replaced on update), else in `__pycache__` beside the module,
or numba's user cache directory where that is read-only. The dispatchers are made at the first
call, not at import, so that folder is the one in force then; numba's global CACHE_DIR is set only
while they are made, so another add-on's numba cache stays where it was.

No numba threads: the callers' thread pool runs texel ranges concurrently (`nogil`), as it does
the numpy path's chunks, and numba's own thread pool could not be entered from two threads at
once (the fit prepares the next tile while it solves this one).
"""

from __future__ import annotations

import math
import os
import threading

import numpy as np

from ..optics import reflectance as rf

try:  # optional: the numpy path stands in where numba is not installed
    import numba
except ImportError:  # pragma: no cover - exercised where numba is absent
    numba = None

__all__ = ["available", "lobe_kind", "light_classes", "expand_range", "self_check", "cache_dir", "CACHE_DIR_ENV"]

CACHE_DIR_ENV = "FACELIGHT_NUMBA_CACHE_DIR"

_INV_PI = 1.0 / math.pi
_INV_SQRT_PI = 1.0 / math.sqrt(math.pi)
FASTMATH = {"contract", "arcp", "nsz", "reassoc"}  # no "nnan"/"ninf": the guards must hold


def available() -> bool:
    """True when the compiled kernel can run (numba imported)."""
    return numba is not None


def lobe_kind(lobe) -> int | None:
    """The kernel's code of a component lobe: 0 GGX, 1 Beckmann, None (no compiled form)."""

    return 0 if isinstance(lobe, rf.GGX) else 1 if isinstance(lobe, rf.Beckmann) else None


def light_classes(member):
    """(cls (J,) int64, cls_frames_start (C + 1,), cls_frames (nnz,)): lights grouped by identical
    frame membership (member (F, J) bool), and each class's frames in CSR form."""
    member = np.asarray(member, bool)
    cols, cls = np.unique(member.T, axis=0, return_inverse=True)
    start = np.zeros(len(cols) + 1, np.int64)
    start[1:] = np.cumsum(cols.sum(axis=1))
    frames = np.concatenate([np.flatnonzero(c) for c in cols]).astype(np.int64) if len(cols) else \
        np.zeros(0, np.int64)
    return cls.reshape(-1).astype(np.int64), start, frames


def _distribution(kind, a2, ch):
    """(D, dD/dcos_h) of the lobe: GGX (0) or Beckmann (1), alpha^2 = a2."""
    if kind == 0:
        k = 1.0 + ch * ch * (a2 - 1.0)
        D = a2 * _INV_PI / (k * k)
        return D, -4.0 * a2 * (a2 - 1.0) * ch * _INV_PI / (k * k * k)
    c2 = ch * ch
    D = math.exp(-(1.0 - c2) / (c2 * a2)) * _INV_PI / (a2 * c2 * c2)
    return D, D * (2.0 / (a2 * c2 * ch) - 4.0 / ch)


def _smith(kind, alpha, c):
    """(lambda~(c), 1 + d lambda~/dc) of the lobe (reflectance.GGX / Beckmann.smith_lambda)."""
    if kind == 0:
        a2 = alpha * alpha
        S = math.sqrt(c * c + a2 * (1.0 - c * c))
        return 0.5 * (S - c), 1.0 + 0.5 * (c * (1.0 - a2) / max(S, 1e-300) - 1.0)
    s = math.sqrt(max(1.0 - c * c, 0.0))
    s_safe = max(s, 1e-150)
    a = c / (alpha * s_safe)
    e = math.exp(-a * a)
    ec = math.erfc(a)
    return (-0.5 * c * ec + 0.5 * alpha * s * e * _INV_SQRT_PI,
            1.0 - 0.5 * ec - 0.5 * alpha * c * e * _INV_SQRT_PI / s_safe)


def _pairs(kind, na, a2, co, vt1, vt2, lo, dlo1, ci, lt1, lt2, li, dli1, W4, x0, xb, x3):
    """One lobe's value and derivative parts of the first `na` packed lights at one observation,
    added to x0 (W P), xb (W dP/d(l.n) + A) and x3 (A + W dP/d(v.n)); W4 = weight x lobe factor."""
    for a in range(na):
        c = ci[a]
        ih = 2.0 * (c * co + lt1[a] * vt1 + lt2[a] * vt2) + 2.0
        ih = 1.0 / math.sqrt(max(ih, 1e-12))  # 1 / |l + v|
        ch = (c + co) * ih  # h.n
        D, dD = _distribution(kind, a2, ch)
        iQ = 1.0 / max(c * (co + lo) + li[a] * co, 1e-30)
        Dw = D * iQ * W4[a]
        p = Dw * c  # W P
        A = dD * iQ * c * W4[a] * ih  # W dP/d(h.n) / |l + v|
        xb[a] += Dw - (dli1[a] * co + lo) * p * iQ + A  # W dP/d(l.n) + A
        x3[a] += A - (c * dlo1 + li[a]) * p * iQ  # A + W dP/d(v.n)
        x0[a] += p


def _expand_range(t_lo, t_hi, texel_start, L, E, gain, gain_idx, col, cls, cls_start, cls_frames,
                  n, t1, t2, v, kinds, alphas, weights, S0, SG):
    """S0 (O, F, 3) and SG (O, F, 3, 2) rows of the observations of texels t_lo..t_hi-1 (module
    docstring; the formulas are appearance.terms._specular_chunk's). Per texel its lit lights are packed
    into contiguous arrays; per observation one loop per lobe over them makes each pair's value
    and derivative parts, a second adds them into classes (scalar code: LLVM does not vectorize
    these loops; 1.2 s per 512^2 tile on one thread against the numpy path's 3.4 s)."""
    J = L.shape[1]
    C = cls_start.shape[0] - 1
    n_parts = kinds.shape[0]
    ci = np.empty(J)
    lt1 = np.empty(J)
    lt2 = np.empty(J)
    ee = np.empty(J)
    li = np.empty((n_parts, J))
    dli1 = np.empty((n_parts, J))
    gj = np.empty(J, np.int64)
    cj = np.empty(J, np.int64)
    colj = np.empty((3, J))
    x0 = np.empty(J)
    xb = np.empty(J)
    x3 = np.empty(J)
    xa = np.empty(J)
    lo = np.empty(n_parts)
    dlo1 = np.empty(n_parts)
    acc = np.zeros((C, 3, 3))
    for t in range(t_lo, t_hi):
        na = 0
        for j in range(J):
            lx, ly, lz = L[t, j, 0], L[t, j, 1], L[t, j, 2]
            c = lx * n[t, 0] + ly * n[t, 1] + lz * n[t, 2]
            if c <= 0.0 or E[t, j] == 0.0:
                continue
            ci[na] = c
            lt1[na] = lx * t1[t, 0] + ly * t1[t, 1] + lz * t1[t, 2]
            lt2[na] = lx * t2[t, 0] + ly * t2[t, 1] + lz * t2[t, 2]
            ee[na] = E[t, j]
            for k in range(n_parts):
                li[k, na], dli1[k, na] = _smith(kinds[k], alphas[k], c)
            gj[na] = gain_idx[j]
            cj[na] = cls[j]
            for q in range(3):
                colj[q, na] = col[j, q]
            na += 1
        for o in range(texel_start[t], texel_start[t + 1]):
            for f in range(S0.shape[1]):
                for q in range(3):
                    S0[o, f, q] = 0.0
                    SG[o, f, q, 0] = 0.0
                    SG[o, f, q, 1] = 0.0
            co = v[o, 0] * n[t, 0] + v[o, 1] * n[t, 1] + v[o, 2] * n[t, 2]
            if co <= 1e-6 or na == 0:
                continue  # back-facing view (or no lit light): no specular
            vt1 = v[o, 0] * t1[t, 0] + v[o, 1] * t1[t, 1] + v[o, 2] * t1[t, 2]
            vt2 = v[o, 0] * t2[t, 0] + v[o, 1] * t2[t, 1] + v[o, 2] * t2[t, 2]
            for k in range(n_parts):
                lo[k], dlo1[k] = _smith(kinds[k], alphas[k], co)
            for a in range(na):
                x0[a] = 0.0
                xb[a] = 0.0
                x3[a] = 0.0
            for k in range(n_parts):
                kind = kinds[k]
                a2 = alphas[k] * alphas[k]
                wk = 0.25 * weights[k]
                lok = lo[k]
                dlok = dlo1[k]
                for a in range(na):
                    W4 = ee[a] * gain[o, gj[a]] * wk
                    xa[a] = W4
                _pairs(kind, na, a2, co, vt1, vt2, lok, dlok, ci, lt1, lt2, li[k], dli1[k], xa, x0, xb, x3)
            acc[:, :, :] = 0.0
            for a in range(na):
                m = cj[a]
                g1 = lt1[a] * xb[a] + vt1 * x3[a]
                g2 = lt2[a] * xb[a] + vt2 * x3[a]
                for q in range(3):
                    cq = colj[q, a]
                    acc[m, 0, q] += x0[a] * cq
                    acc[m, 1, q] += g1 * cq
                    acc[m, 2, q] += g2 * cq
            for m in range(C):
                for s in range(cls_start[m], cls_start[m + 1]):
                    f = cls_frames[s]
                    for q in range(3):
                        S0[o, f, q] += acc[m, 0, q]
                        SG[o, f, q, 0] += acc[m, 1, q]
                        SG[o, f, q, 1] += acc[m, 2, q]


_expand_range_compiled = None  # the dispatcher, made by _compiled() at the first call
_compile_lock = threading.Lock()
_cache_dir_used: str | None = None


def cache_dir() -> str | None:
    """The folder numba's disk cache of this kernel uses: FACELIGHT_NUMBA_CACHE_DIR's once the
    kernel is made under it, None for numba's own choice (or before the first call)."""
    return _cache_dir_used


def _compiled():
    """The kernel's dispatcher, made at the first call (texel ranges call it from several threads
    at once, hence the lock), its disk cache in FACELIGHT_NUMBA_CACHE_DIR when that is set."""
    global _expand_range_compiled, _distribution, _smith, _pairs, _cache_dir_used
    if _expand_range_compiled is not None:
        return _expand_range_compiled
    with _compile_lock:
        if _expand_range_compiled is None:
            from numba.core import config

            folder = os.environ.get(CACHE_DIR_ENV, "").strip() or None
            before = config.CACHE_DIR
            try:
                if folder:
                    os.makedirs(folder, exist_ok=True)
                    config.CACHE_DIR = folder  # read when each dispatcher picks its cache locator
                jit = numba.njit(inline="always", cache=True, fastmath=FASTMATH)
                _distribution, _smith, _pairs = jit(_distribution), jit(_smith), jit(_pairs)
                kernel = numba.njit(nogil=True, cache=True, fastmath=FASTMATH)(_expand_range)
            finally:
                config.CACHE_DIR = before
            _cache_dir_used = folder
            _expand_range_compiled = kernel
    return _expand_range_compiled


def expand_range(t_lo, t_hi, arrays) -> None:
    """Run the compiled kernel over texels t_lo..t_hi-1; `arrays` as appearance.terms prepares them."""
    kernel = _compiled()
    try:
        kernel(t_lo, t_hi, *arrays)
    except ModuleNotFoundError:
        # numba's disk cache (in __pycache__, keyed by this file) holds an overload pickled under
        # another package name the same files were imported as (the Blender extension tests load
        # the repository as `facelight_under_test`): compile afresh without the disk cache
        if kernel.overloads or not _drop_disk_cache():
            raise
        kernel(t_lo, t_hi, *arrays)


def _drop_disk_cache() -> bool:
    """Stop every kernel dispatcher of this module from reading or writing numba's disk cache."""
    from numba.core.caching import NullCache

    dispatchers = [d for d in (_distribution, _smith, _pairs, _compiled()) if hasattr(d, "_cache")]
    for d in dispatchers:
        d._cache = NullCache()
    return bool(dispatchers)


def self_check(seed: int = 0) -> float:
    """Largest relative difference between the compiled kernel and the same function's loops run as
    plain Python (its per-pair helpers compiled) on a small random problem (12 texels, 2 or 3 views each, 9 lights in 3 classes, a
    GGX + Beckmann mix): proves that numba compiles and runs here (the smoke test in a real
    Blender). The formulas themselves are checked by the test suite against the lobes."""
    if not available():
        raise RuntimeError("numba is not installed: the compiled specular kernel is unavailable")
    rng = np.random.default_rng(seed)
    T, J, F = 12, 9, 4
    per = rng.integers(2, 4, T)
    start = np.r_[0, np.cumsum(per)].astype(np.int64)
    O = int(start[-1])
    unit = lambda a: a / np.linalg.norm(a, axis=-1, keepdims=True)  # noqa: E731
    n = unit(rng.normal(size=(T, 3)) * 0.3 + [0, 0, 1])
    t1 = unit(np.cross(n, [0.0, 1.0, 0.0]))
    t2 = np.cross(n, t1)
    L = unit(rng.normal(size=(T, J, 3)) * 0.5 + [0, 0, 1]).astype(np.float32)
    E = (rng.uniform(0.1, 1.0, (T, J)) * (rng.random((T, J)) > 0.2)).astype(np.float32)
    gain = rng.uniform(0.02, 0.1, (O, J)).astype(np.float32)
    member = np.array([[1] * 9, [1, 1, 1, 0, 0, 0, 1, 1, 1], [0, 0, 0, 1, 1, 1, 0, 0, 0], [0] * 6 + [1] * 3], bool)
    cls, cs, cf = light_classes(member)
    v = unit(rng.normal(size=(O, 3)) * 0.6 + [0, 0, 1])
    args = [start, L, E, gain, np.arange(J, dtype=np.int64), rng.uniform(0.5, 1.0, (J, 3)), cls, cs, cf, n, t1, t2,
            v, np.array([0, 1], np.int64), np.array([0.2, 0.35]), np.array([0.7, 0.3])]
    out = []
    for compiled in (True, False):
        S0, SG = np.zeros((O, F, 3), np.float32), np.zeros((O, F, 3, 2), np.float32)
        if compiled:
            expand_range(0, T, [*args, S0, SG])
        else:
            _compiled().py_func(0, T, *args, S0, SG)
        out.append((S0, SG))
    scale = float(np.abs(out[1][0]).max())
    if not scale > 0:
        raise RuntimeError("the kernel self-check problem has no specular at all")
    return float(max(np.abs(out[0][0] - out[1][0]).max(), np.abs(out[0][1] - out[1][1]).max()) / scale)
