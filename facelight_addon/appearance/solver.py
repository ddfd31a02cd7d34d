"""The per-texel solver of the appearance fit: Levenberg-Marquardt on (rho_d RGB, rho_s, normal),
then bounded linear least squares for the albedos with the normals fixed.

Every texel is its own small problem (6 unknowns: 3 albedos, the specular intensity and 2 degrees
of freedom of the normal, n(a, b) = normalize(n + a t1 + b t2)), coupled to its neighbours only
through the regularizers, which use the previous iterate (Jacobi). The data term enters through
its per-texel moments (`data_moments`: 3 x 7 x 7 per texel, made once per outer iteration), so an
LM iteration is a few 7 x 7 products and a batched 6 x 6 solve per texel, whatever the number of
observations and frames: no Python loop over texels. Residuals are weighted by `Terms.w` (view
weight / noise^2, set by fit.py).

Regularizers on the normal: `normal_prior` pulls it towards the prior (the mesh normal or the
coarser level), `smoothness` towards the mean of its neighbours' normals; either scaled by the
texel's own data term (mean diagonal of its normal block) or, with `normal_sigma` /
`smoothness_sigma`, absolute Gaussian priors of that standard deviation in the units of a chi^2
data cost. Texels with no data keep the prior.

On rho_s: a Gaussian prior (`specular_prior_mean`, weight 1/sigma^2 in the same chi^2 units,
appearance.specular.SpecularPrior) in both the LM and the final linear solve, so that a texel whose
specular no camera sees takes the face's typical value instead of running to a bound.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import LinearOperator, cg, splu, spsolve

from ..base.batched import solve_spd_batch
from ..base.errors import FaceLightError
from ..base.progress import Stage, Step
from ..base.threads import default_threads
from ..base.vectors import unit
from .terms import Terms

__all__ = ["SolverOptions", "SolverState", "diffuse_shading", "evaluate", "normal_of", "coordinates_of", "neighbour_mean", "solve_texels",
           "solve_albedo", "specular_information", "rho_s_information"]






@dataclass
class SolverOptions:
    iterations: int = 8
    normal_prior: float = 0.01
    smoothness: float = 0.0
    # absolute alternatives (radians), in the units of a cost in chi^2 (weights 1 / noise^2): a
    # Gaussian prior of this standard deviation on the angle to the prior / to the neighbours' mean
    normal_sigma: float | None = None
    smoothness_sigma: float | None = None
    normals_only: bool = False  # LM moves the normals only (values from the smooth linear solve)
    value_smoothness: float = 0.0  # pull of albedo and rho_s towards their neighbours' mean (LM)
    albedo_smoothness: float = 0.0  # first-difference penalty in the final linear solve
    specular_smoothness: float = 0.0
    albedo_max: float = 1.0
    specular_max: float = 4.0
    # Gaussian prior on rho_s (appearance.specular.SpecularPrior): mean, and weight (a number, or (T,) per
    # texel) in the units of the data cost (a chi^2 with noise weights: 1 / sigma^2); None / 0: none
    specular_prior_mean: float | None = None
    specular_prior_weight: float | np.ndarray = 0.0
    max_normal_step: float = 0.35  # radians per iteration
    max_outer_step: float = 0.08  # trust radius about the expansion normal (the specular is linear about it)
    damping: float = 1e-3  # initial Marquardt factor
    tolerance: float = 1e-5  # relative cost decrease that ends the iterations


@dataclass
class SolverState:
    """Per-texel unknowns (T texels): `ab` (T, 2), the normal's coordinates about the terms'
    expansion normal (n = normalize(n_e + a t1 + b t2)), albedo (T, 3), rho_s (T,)."""

    ab: np.ndarray
    albedo: np.ndarray
    rho_s: np.ndarray
    history: list = field(default_factory=list)  # per iteration: cost, accepted share, seconds
    reference: np.ndarray | None = None  # the data weights the albedo solve's smoothness was scaled by
    # (T,) the data's Gauss-Newton curvature of rho_s at the final normals (solve_albedo's A[:, 3, 3],
    # the prior not included): its information, 1 / variance in chi^2 units with noise weights
    specular_information: np.ndarray | None = None


def normal_of(terms: Terms, ab):
    """(n (T, 3), dn/da, dn/db (T, 3) each) of the coordinates `ab` about the expansion normal."""
    m = terms.n_e + ab[:, :1] * terms.t1 + ab[:, 1:] * terms.t2
    r = np.maximum(np.linalg.norm(m, axis=1, keepdims=True), 1e-300)
    n = m / r
    dn = [(tk - n * np.einsum("ij,ij->i", n, tk)[:, None]) / r for tk in (terms.t1, terms.t2)]
    return n, dn[0], dn[1]


def coordinates_of(terms: Terms, normal):
    """`ab` of unit normals (T, 3) (clamped to the hemisphere about n_e)."""
    c = np.maximum(np.einsum("ij,ij->i", normal, terms.n_e), 0.2)
    return np.stack([np.einsum("ij,ij->i", normal, terms.t1) / c, np.einsum("ij,ij->i", normal, terms.t2) / c], 1)


def diffuse_shading(M, normals) -> np.ndarray:
    """max(M n, 0) (O, F, 3) float32 of diffuse matrices M (O, F, 3, 3) at one normal per row
    (O, 3), over the few columns elementwise (no (O, F, 3, 3) temporary)."""
    nf = np.asarray(normals).astype(np.float32)
    D = M[..., 0] * nf[:, None, None, 0]
    D += M[..., 1] * nf[:, None, None, 1]
    D += M[..., 2] * nf[:, None, None, 2]
    np.maximum(D, np.float32(0.0), out=D)
    return D


def evaluate(terms: Terms, ab):
    """Diffuse shading D (O, F, 3) and specular S (O, F, 3) at coordinates `ab` (T, 2), float32
    like the terms (the re-render errors and the robust weights; the solver itself works on the
    moments): D = max(M n, 0), S = max(S0 + SG (a, b), 0), elementwise over the few columns."""
    n = normal_of(terms, ab)[0]
    ti = terms.obs_texel
    D = diffuse_shading(terms.M, n[ti])
    a = np.asarray(ab, np.float64)[ti].astype(np.float32)
    S = terms.SG[..., 0] * a[:, None, None, 0]
    S += terms.SG[..., 1] * a[:, None, None, 1]
    S += terms.S0
    np.maximum(S, np.float32(0.0), out=S)
    return D, S


_NZ = 7  # moment vector z = (p (3), q (3), y): see data_moments
_PAIRS = np.triu_indices(_NZ)


def _to_frame(A, B):
    """B^T A on the diffuse rows: A (7, ..., T) with rows 0:3 the raw diffuse rows, B (T, 3, 3)
    each texel's (n_e, t1, t2) as columns."""
    out = np.empty_like(A)
    for k in range(3):
        np.multiply(A[0], B[:, 0, k], out=out[k])
        out[k] += A[1] * B[:, 1, k]
        out[k] += A[2] * B[:, 2, k]
    out[3:] = A[3:]
    return out


def _texel_last(Z):
    """Z (T, 3, 7, 7) as a view of a contiguous (7, 7, 3, T) array (the layout the solver reads;
    copied only when it is not already so)."""
    Zt = Z.transpose(2, 3, 1, 0)
    return Z if Zt.flags.c_contiguous else np.ascontiguousarray(Zt).transpose(3, 2, 0, 1)


def data_moments(terms: Terms, *, rows: int = 8192, threads: int | None = None) -> np.ndarray:
    """Per texel and colour channel, Z = sum over its observations and frames of w z z^T (T, 3, 7, 7),
    float64, with z = (p, q, y): p = (M n_e, M t1, M t2) the diffuse row in the expansion frame
    (zero where M n_e <= 0: the clamp of the diffuse at the expansion normal), q = (S0, SG) the
    linear specular, y the photo value. Returned as a view of a (7, 7, 3, T) array.

    Each row's model is rho_c p.u/|u| + rho_s q.u with u = (1, a, b), so the weighted cost of a
    texel is sum_c x_c^T Z_c x_c with x_c = (rho_c u/|u|, rho_s u, -1): the Levenberg-Marquardt
    iterations and the albedo solve then cost a few 7 x 7 products per texel, whatever the number
    of observations and frames.

    Made in chunks of about `rows` (observation, frame) rows: the 28 distinct products of the raw
    row (M, S0, SG, y) as long vectors, summed per texel (the rows of a texel are contiguous), then
    the diffuse block turned to the frame per texel (B^T Z B, B = (n_e, t1, t2))."""

    T, F = len(terms.texel_start) - 1, terms.n_frames
    if terms.n_obs == 0:
        return np.zeros((T, 3, _NZ, _NZ))
    threads = default_threads() if threads is None else int(threads)
    ts = terms.texel_start
    I, J = _PAIRS
    packed = np.zeros((len(I), 3, T))
    cuts = np.unique(np.r_[np.searchsorted(ts, np.arange(0, ts[-1], max(rows // max(F, 1), 1))), T])

    def chunk(k):
        t0, t1 = cuts[k], cuts[k + 1]
        s, e = ts[t0], ts[t1]
        n = (e - s) * F
        if n == 0:
            return
        z = np.empty((_NZ, 3, e - s, F))  # (component, channel, observation, frame)
        z[0:3] = terms.M[s:e].transpose(3, 2, 0, 1)
        z[3] = terms.S0[s:e].transpose(2, 0, 1)
        z[4:6] = terms.SG[s:e].transpose(3, 2, 0, 1)
        z[6] = terms.y[s:e].transpose(2, 0, 1)
        z = z.reshape(_NZ, 3, n)
        ne = np.repeat(terms.n_e[terms.obs_texel[s:e]].T, F, axis=1)  # (3, n)
        p0 = z[0] * ne[0]
        p0 += z[1] * ne[1]
        p0 += z[2] * ne[2]
        z[0:3] *= p0 > 0
        wz = z * terms.w[s:e].reshape(n).astype(np.float64)
        seg = (ts[t0:t1] - s) * F
        dest = slice(t0, t1)
        if np.any(ts[t0 + 1:t1 + 1] == ts[t0:t1]):  # texels without observations stay zero
            has = ts[t0 + 1:t1 + 1] > ts[t0:t1]
            seg, dest = seg[has], t0 + np.flatnonzero(has)
        buf = np.empty((_NZ, 3, n))
        r = 0
        for i in range(_NZ):  # row i of the upper triangle: w z_i z_j, j >= i, summed per texel
            m = _NZ - i
            np.multiply(wz[i], z[i:], out=buf[:m])
            packed[r:r + m, :, dest] = np.add.reduceat(buf[:m], seg, axis=2)
            r += m

    if threads > 1 and len(cuts) > 2:  # numpy releases the GIL in these passes

        with ThreadPoolExecutor(threads) as pool:
            list(pool.map(chunk, range(len(cuts) - 1)))
    else:
        for k in range(len(cuts) - 1):
            chunk(k)
    Zr = np.empty((_NZ, _NZ, 3, T))
    Zr[I, J] = packed
    Zr[J, I] = packed
    B = np.stack([terms.n_e, terms.t1, terms.t2], axis=2)
    Zt = np.empty_like(Zr)
    for t0 in range(0, T, 1024):  # B^T Z B (Z symmetric), in cache-sized blocks of texels
        sl = slice(t0, t0 + 1024)
        Zt[..., sl] = _to_frame(_to_frame(Zr[..., sl], B[sl]).swapaxes(0, 1), B[sl])
    return Zt.transpose(3, 2, 0, 1)


def _phi_t(A, a, b, s, s2, out=None):
    """Phi^T A for A (7, ..., T), Phi = blockdiag([uh, duh/da, duh/db], [u, e_a, e_b], 1) with
    u = (1, a, b), s = |u|, uh = u / s, duh/da = (e_a - uh uh_a) / s."""
    out = np.empty_like(A) if out is None else out
    r0 = A[0] + a * A[1] + b * A[2]  # u^T A
    np.divide(r0, s, out=out[0])
    out[1] = (A[1] - (a / s2) * r0) / s
    out[2] = (A[2] - (b / s2) * r0) / s
    out[3] = A[3] + a * A[4] + b * A[5]
    out[4:] = A[4:]
    return out


def _frame_moments(Z, ab, block: int = 2048):
    """Phi^T Z Phi (7, 7, 3, T) (see _phi_t) of the moments Z (T, 3, 7, 7) at the coordinates `ab`:
    with x_c = Phi (rho_c, 0, 0, rho_s, 0, 0, -1), and the Jacobian's columns as sparse in these
    coordinates, the data term's cost and normal equations are sums of its entries."""
    Zt = Z.transpose(2, 3, 1, 0)
    a, b = ab[:, 0], ab[:, 1]
    s2 = 1.0 + a * a + b * b
    s = np.sqrt(s2)
    W = np.empty(Zt.shape)
    for t0 in range(0, len(ab), block):  # in cache-sized blocks of texels
        sl = slice(t0, t0 + block)
        v = a[sl], b[sl], s[sl], s2[sl]
        _phi_t(_phi_t(Zt[..., sl], *v).swapaxes(0, 1), *v, out=W[..., sl])  # Z symmetric: (Phi^T Z)^T = Z Phi
    return W


def _moment_system(Z, albedo, rho_s, ab, derivatives: bool = True):
    """Cost (T,), and with derivatives the Gauss-Newton H (T, 6, 6) and g = J^T W r (T, 6) over
    (rho_d RGB, rho_s, a, b), of the data term from its moments (`data_moments`)."""
    W = _frame_moments(Z, ab)
    rho, rs = albedo.T, rho_s
    r = rho * W[:, 0] + rs * W[:, 3] - W[:, 6]  # (7, 3, T): Phi^T Z x_c
    cost = (rho * r[0] + rs * r[3] - r[6]).sum(axis=0)
    if not derivatives:
        return cost, None, None
    T = len(ab)
    # J's columns in Phi's coordinates: rho_c -> e_0 (channel c only), rho_s -> e_3,
    # a, b -> rho_c e_1 + rho_s e_4, rho_c e_2 + rho_s e_5
    g = np.empty((T, 6))
    g[:, 0:3] = r[0].T
    g[:, 3] = r[3].sum(axis=0)
    g[:, 4:6] = (rho * r[1:3] + rs * r[4:6]).sum(axis=1).T
    H = np.zeros((T, 6, 6))
    Ht = H.transpose(1, 2, 0)  # written entry by entry (a transposed copy costs more)
    for c in range(3):
        Ht[c, c] = W[0, 0, c]
    Ht[0:3, 3] = Ht[3, 0:3] = W[0, 3]
    Ht[3, 3] = W[3, 3].sum(axis=0)
    h = rho * W[0, 1:3] + rs * W[0, 4:6]  # (k, c, T)
    Ht[4:6, 0:3] = h
    Ht[0:3, 4:6] = h.transpose(1, 0, 2)
    Ht[3, 4:6] = Ht[4:6, 3] = (rho * W[3, 1:3] + rs * W[3, 4:6]).sum(axis=1)
    Ht[4:6, 4:6] = (rho * rho * W[1:3, 1:3] + rho * rs * (W[1:3, 4:6] + W[4:6, 1:3])
                    + rs * rs * W[4:6, 4:6]).sum(axis=2)
    return cost, H, g


def neighbour_mean(normal, neighbours):
    """Mean of the neighbours' normals (neighbours: (T, 4) indices, -1 = none), unit; the texel's
    own normal where it has none."""
    if neighbours is None:
        return normal
    ok = neighbours >= 0
    acc = np.where(ok[..., None], normal[np.maximum(neighbours, 0)], 0.0).sum(axis=1)
    has = ok.any(axis=1)
    return np.where(has[:, None], unit(acc), normal)


def _reg_terms(terms, ab, prior, scale, opts: SolverOptions, smooth_target=None):
    """Regularizers: cost (T,), H block (T, 2, 2) and g (T, 2) on the normal coordinates."""
    n, d1, d2 = normal_of(terms, ab)
    T = len(n)
    cost = np.zeros(T)
    H = np.zeros((T, 2, 2))
    g = np.zeros((T, 2))
    for lam, sigma, target in ((opts.normal_prior, opts.normal_sigma, prior),
                               (opts.smoothness, opts.smoothness_sigma, smooth_target)):
        if target is None or (sigma is None and lam <= 0):
            continue
        lam_t = lam * scale if sigma is None else np.full(T, 1.0 / max(sigma, 1e-9) ** 2)
        d = n - target
        cost += lam_t * np.einsum("ij,ij->i", d, d)
        for k, dk in enumerate((d1, d2)):
            g[:, k] += lam_t * np.einsum("ij,ij->i", d, dk)
            for m, dm in enumerate((d1, d2)):
                H[:, k, m] += lam_t * np.einsum("ij,ij->i", dk, dm)
    return cost, H, g


def _value_terms(x, target, vscale, lam):
    """Pull of (albedo RGB, rho_s) x (T, 4) towards `target` (T, 4): cost, H diagonal, g."""
    if lam <= 0 or target is None:
        return 0.0, None, None
    w = lam * vscale
    d = x - target
    return (w * d * d).sum(axis=1), w, w * d


def _specular_prior_terms(rho_s, opts: SolverOptions):
    """The Gaussian prior on rho_s: cost (T,), its curvature (scalar or (T,)) and gradient (T,)
    (None: off)."""
    w = np.asarray(opts.specular_prior_weight, np.float64)
    if opts.specular_prior_mean is None or not np.any(w > 0):
        return 0.0, 0.0, None
    if w.ndim and w.shape != np.shape(rho_s):
        raise FaceLightError(f"specular_prior_weight has {w.size} entries for {np.size(rho_s)} texels")
    d = rho_s - float(opts.specular_prior_mean)
    return w * d * d, w, w * d


def specular_information(moments, ab) -> np.ndarray:
    """(T,) the data's Gauss-Newton curvature of rho_s at the coordinates `ab` (solve_albedo's
    A[:, 3, 3]): 1 / its variance in chi^2 units with the other unknowns held."""
    return _frame_moments(_texel_last(moments), ab)[3, 3].sum(axis=0)


def rho_s_information(terms: Terms, state: SolverState, opts: SolverOptions, prior=None, moments=None) -> np.ndarray:
    """(T,) the information on rho_s with the albedo and the normal profiled out: the Schur
    complement 1 / [H^-1]_33 of the LM's Gauss-Newton matrix (data, and the normal prior's
    curvature) at the state. Where a highlight's place trades against the normal, this is far
    below H[:, 3, 3]: such a texel's rho_s is not observed, whatever its highlight's brightness."""
    Z = _texel_last(data_moments(terms) if moments is None else moments)
    _, H, _ = _moment_system(Z, state.albedo, state.rho_s, state.ab)
    scale = _scale(H)
    _, rH, _ = _reg_terms(terms, state.ab, prior, scale, opts)
    H = H.copy()
    H[:, 4:, 4:] += rH
    others = np.array([0, 1, 2, 4, 5])
    K = H[:, others][:, :, others]
    K[:, np.arange(5), np.arange(5)] += 1e-9 * np.maximum(np.einsum("tii->t", H), 1e-30)[:, None]
    h = H[:, others, 3]
    schur = H[:, 3, 3] - np.einsum("ti,ti->t", h, solve_spd_batch(K, h))
    return np.clip(np.nan_to_num(schur, nan=0.0, posinf=0.0), 0.0, None)


def _scale(H):
    """Each texel's data weight on its normal (the regularizers' unit)."""
    s = 0.5 * (H[:, 4, 4] + H[:, 5, 5])
    floor = 1e-9 * max(float(np.median(s)) if s.size else 0.0, 1e-30)
    return np.maximum(s, floor)


def solve_texels(terms: Terms, state: SolverState, opts: SolverOptions, *, prior=None, smooth_target=None,
                 value_target=None, cancel=None, progress=None, label: str = "", moments=None) -> SolverState:
    """Levenberg-Marquardt over all texels at once (each texel its own damping), on the data
    term's moments (`data_moments`, made here unless given). `prior`, `smooth_target`: unit
    normals (T, 3) the regularizers pull towards; `value_target` (T, 4): (albedo RGB, rho_s) the
    value smoothness pulls towards."""
    T = len(state.ab)
    if len(terms.texel_start) != T + 1 or np.any(np.diff(terms.texel_start) <= 0):
        raise FaceLightError("solve_texels: every texel needs at least one observation, sorted by texel")
    t0 = time.perf_counter()
    Z = _texel_last(data_moments(terms) if moments is None else moments)
    cost, H, g = _moment_system(Z, state.albedo, state.rho_s, state.ab)
    scale = _scale(H)
    rc, rH, rg = _reg_terms(terms, state.ab, prior, scale, opts, smooth_target)
    vscale = np.maximum(np.einsum("tii->ti", H)[:, :4], 1e-30)
    x_of = lambda st: np.concatenate([st.albedo, st.rho_s[:, None]], axis=1)
    vc, vH, vg = _value_terms(x_of(state), value_target, vscale, opts.value_smoothness)
    sc, sH, sg = _specular_prior_terms(state.rho_s, opts)
    total = cost + rc + vc + sc
    mu = np.full(T, opts.damping)
    state.history.append({"level": label, "iteration": 0, "cost": float(total.sum()), "accepted": 1.0,
                          "seconds": time.perf_counter() - t0})
    idx = np.arange(6)
    for it in range(1, opts.iterations + 1):
        if cancel is not None:
            cancel()
        A = H.copy()
        A[:, 4:, 4:] += rH
        b = g.copy()
        b[:, 4:] += rg
        if vH is not None:
            A[:, idx[:4], idx[:4]] += vH
            b[:, :4] += vg
        if sg is not None:
            A[:, 3, 3] += sH
            b[:, 3] += sg
        diag = np.einsum("tii->ti", A).copy()
        # Marquardt scaling with a floor at 1e-6 of the texel's mean diagonal: a direction the data
        # do not see (rho_s when eta -> 1) is damped, not thrown to its bound
        floor = 1e-6 * (diag.mean(axis=1, keepdims=True) + 1e-30)
        A[:, idx, idx] += mu[:, None] * np.maximum(diag, floor) + floor
        if opts.normals_only:
            step = np.zeros((T, 6))
            step[:, 4:] = -solve_spd_batch(A[:, 4:, 4:], b[:, 4:])
        else:
            step = -solve_spd_batch(A, b)
        dab = step[:, 4:]
        norm = np.linalg.norm(dab, axis=1)
        dab *= np.minimum(1.0, opts.max_normal_step / np.maximum(norm, 1e-300))[:, None]
        ab_new = state.ab + dab
        rad = np.linalg.norm(ab_new, axis=1)
        ab_new *= np.minimum(1.0, opts.max_outer_step / np.maximum(rad, 1e-300))[:, None]
        trial = SolverState(ab_new, np.clip(state.albedo + step[:, :3], 0.0, opts.albedo_max),
                            np.clip(state.rho_s + step[:, 3], 0.0, opts.specular_max), state.history)
        c_new, H_new, g_new = _moment_system(Z, trial.albedo, trial.rho_s, trial.ab)
        rc_n, rH_n, rg_n = _reg_terms(terms, trial.ab, prior, scale, opts, smooth_target)
        vc_n, _, vg_n = _value_terms(x_of(trial), value_target, vscale, opts.value_smoothness)
        sc_n, _, sg_n = _specular_prior_terms(trial.rho_s, opts)
        tot_new = c_new + rc_n + vc_n + sc_n
        ok = np.isfinite(tot_new) & (tot_new <= total)
        state.ab = np.where(ok[:, None], trial.ab, state.ab)
        state.albedo = np.where(ok[:, None], trial.albedo, state.albedo)
        state.rho_s = np.where(ok, trial.rho_s, state.rho_s)
        H = np.where(ok[:, None, None], H_new, H)
        g = np.where(ok[:, None], g_new, g)
        rH = np.where(ok[:, None, None], rH_n, rH)
        rg = np.where(ok[:, None], rg_n, rg)
        if vg is not None:
            vg = np.where(ok[:, None], vg_n, vg)
        if sg is not None:
            sg = np.where(ok, sg_n, sg)
        before = float(total.sum())
        total = np.where(ok, tot_new, total)
        mu = np.where(ok, np.maximum(mu / 3.0, 1e-9), np.minimum(mu * 4.0, 1e9))
        after = float(total.sum())
        state.history.append({"level": label, "iteration": it, "cost": after, "accepted": float(ok.mean()),
                              "seconds": time.perf_counter() - t0})
        if progress is not None:
            progress(it / opts.iterations, Step(f"{label} iteration {it}: cost {after:.6g}", Stage.SOLVE,
                                                iteration=it, cost=float(after)))
        if before - after <= opts.tolerance * max(before, 1e-300):
            break
    return state


def _inv_spd(B):
    """Inverses of symmetric positive definite matrices B (T, n, n): Gauss-Jordan without pivoting,
    vectorized over the texels (np.linalg.inv is a LAPACK call per matrix)."""
    n = B.shape[-1]
    G = np.empty((n, 2 * n, len(B)))  # [B | I], texels last
    G[:, :n] = B.transpose(1, 2, 0)
    G[:, n:] = np.eye(n)[:, :, None]
    for k in range(n):
        G[k] /= G[k, k].copy()
        for i in range(n):
            if i != k:
                G[i] -= G[i, k] * G[k]
    return G[:, n:].transpose(2, 0, 1)


def _coarse(K, neighbours, size: int = 16):
    """The coarse space of the albedo system's preconditioner: (R, factor of R K R^T without its
    couplings between variables) with R summing each variable over runs of up to `size`
    consecutive texels that are neighbours (the texels come in raster order: runs are row
    segments); None when the runs are too short to pay."""

    T = len(neighbours)
    i = np.arange(T)
    start = (i % size == 0) | ~(neighbours == (i - 1)[:, None]).any(axis=1)
    agg = np.cumsum(start) - 1
    na = int(agg[-1]) + 1
    if na > T // 4:
        return None
    R = sparse.csr_matrix((np.ones(4 * T), (4 * np.repeat(agg, 4) + np.tile(np.arange(4), T), np.arange(4 * T))),
                          shape=(4 * na, 4 * T))
    Kc = (R @ K @ R.T).tocoo()
    same = Kc.row % 4 == Kc.col % 4  # each variable on its own (a quarter of the fill, as few iterations)
    try:
        lu = splu(sparse.csc_matrix((Kc.data[same], (Kc.row[same], Kc.col[same])), shape=Kc.shape))
    except RuntimeError:  # singular: no coarse correction
        return None
    return R, lu


def _solve_spd(K, rhs, x0, blocks, rtol: float = 1e-7, neighbours=None):
    """K x = rhs for the symmetric positive definite albedo system: conjugate gradients from the
    current values, preconditioned by each texel's own 4 x 4 data block `blocks` with K's diagonal
    (ridge and smoothness included) plus, given the texels' `neighbours`, an additive coarse
    correction on runs of neighbouring texels (`_coarse`: the smoothness' slow modes, which the
    blocks alone take hundreds of iterations over); a sparse LU when CG does not converge in 500
    iterations."""

    T = len(blocks)
    K = K.tocsr()
    d = K.diagonal().reshape(T, 4)
    B = blocks.copy()
    B[:, np.arange(4), np.arange(4)] = d  # the block with the smoothness added to its diagonal
    # the block preconditioner as a block-diagonal CSR matrix: one sparse product per iteration
    cols = np.broadcast_to(np.arange(4 * T).reshape(T, 1, 4), (T, 4, 4)).ravel()
    pre = sparse.csr_matrix((_inv_spd(B).ravel(), cols, np.arange(0, 16 * T + 1, 4)), shape=K.shape)
    coarse = _coarse(K, neighbours) if neighbours is not None and T > 1 else None
    if coarse is not None:
        R, lu = coarse
        Rt = R.T.tocsr()
        blockpre = pre
        pre = LinearOperator(K.shape, matvec=lambda r: blockpre @ r + Rt @ lu.solve(R @ r), dtype=np.float64)
    x, info = cg(K, rhs, x0=x0, rtol=rtol, atol=0.0, maxiter=500, M=pre)
    if info != 0 or not np.all(np.isfinite(x)):
        x = spsolve(K.tocsc(), rhs)
    return x


def _laplacian_pairs(neighbours):
    """Unique (i, j) texel pairs of 4-neighbours."""
    i = np.repeat(np.arange(len(neighbours)), neighbours.shape[1])
    j = neighbours.ravel()
    keep = (j >= 0) & (j > i)
    return i[keep], j[keep]


def solve_albedo(terms: Terms, state: SolverState, opts: SolverOptions, neighbours=None,
                 moments=None, reference=None, boundary=None) -> SolverState:
    """Linear least squares for (rho_d RGB, rho_s) with the normals fixed, bounded to
    [0, albedo_max] and [0, specular_max]. Without smoothness each texel is a 4 x 4 problem: the
    unconstrained solve, then the out-of-bounds variables clamped and the others solved again.
    With `albedo_smoothness` / `specular_smoothness` > 0 and `neighbours` the texels are coupled by
    a first-difference penalty (weight x the median data weight of that variable) and the sparse
    system of the tile is solved at once (scipy.sparse), then clamped. The Gaussian prior on rho_s
    (`specular_prior_mean`, `specular_prior_weight`) is added to each texel's normal equations;
    `state.specular_information` receives the data's own curvature of rho_s (without the prior).

    Tiles: `reference` (4,) the data weights the smoothness is scaled by (default: this tile's
    medians, stored in `state.reference`; pass the level's first tile's so that every tile is
    smoothed alike); `boundary` (i (m,), values (m, 4)): neighbours outside the tile that are
    already solved, tied to texel i by the same first-difference penalty (no seam between tiles)."""
    Z = _texel_last(data_moments(terms) if moments is None else moments)
    T = len(Z)
    # with the normal fixed each channel's row is rho_c (p.uh) + rho_s (q.u): the 4 x 4 normal
    # equations are quadratic forms of the moments, entries of Phi^T Z Phi (_frame_moments)
    W = _frame_moments(Z, state.ab)
    A = np.zeros((T, 4, 4))
    b = np.empty((T, 4))
    for c in range(3):
        A[:, c, c] = W[0, 0, c]
    A[:, 0:3, 3] = A[:, 3, 0:3] = W[0, 3].T
    A[:, 3, 3] = W[3, 3].sum(axis=0)
    b[:, 0:3] = W[0, 6].T
    b[:, 3] = W[3, 6].sum(axis=0)
    state.specular_information = A[:, 3, 3].copy()
    diag = np.einsum("tii->ti", A).copy()  # the data's own weights (the smoothness' unit), before the prior
    _, sH, sg = _specular_prior_terms(state.rho_s, opts)
    if sg is not None:  # the Gaussian prior on rho_s: sH (rho_s - mean)^2 added to the cost
        A[:, 3, 3] += sH
        b[:, 3] += sH * float(opts.specular_prior_mean)
    lo = np.zeros(4)
    hi = np.array([opts.albedo_max] * 3 + [opts.specular_max])
    x0 = np.concatenate([state.albedo, state.rho_s[:, None]], axis=1)
    ridge = 1e-9 * np.maximum(np.einsum("tii->t", A), 1e-30)[:, None]
    lam = np.array([opts.albedo_smoothness] * 3 + [opts.specular_smoothness])
    if neighbours is not None and np.any(lam > 0) and T > 1:
        i, j = _laplacian_pairs(neighbours)
        # a ridge towards the current values at 1e-6 of each variable's median data weight keeps
        # the system regular where a texel has no data for a variable
        med = np.array([np.median(diag[:, p][diag[:, p] > 0]) if np.any(diag[:, p] > 0) else 1.0 for p in range(4)])
        if reference is not None:
            med = np.where(np.asarray(reference, np.float64) > 0, np.asarray(reference, np.float64), med)
        state.reference = med
        ridge = np.maximum(ridge, 1e-6 * med[None, :])
        rows, cols, vals = [], [], []
        base = np.arange(T) * 4
        for p in range(4):
            for q in range(4):
                rows.append(base + p)
                cols.append(base + q)
                vals.append(A[:, p, q] + (ridge[:, p] if p == q else 0.0))
        for p in range(4):
            if lam[p] <= 0:
                continue
            wp = lam[p] * float(med[p])
            ip, jp = base[i] + p, base[j] + p
            rows += [ip, jp, ip, jp]
            cols += [ip, jp, jp, ip]
            vals += [np.full(ip.size, wp), np.full(ip.size, wp), np.full(ip.size, -wp), np.full(ip.size, -wp)]
        pull = np.zeros((T, 4))  # the boundary's first differences: wp on the diagonal, wp v on the right
        if boundary is not None and len(boundary[0]):
            bi, bv = np.asarray(boundary[0], np.int64), np.asarray(boundary[1], np.float64)
            for p in range(4):
                if lam[p] > 0:
                    wp = lam[p] * float(med[p])
                    rows.append(base[bi] + p)
                    cols.append(base[bi] + p)
                    vals.append(np.full(bi.size, wp))
                    np.add.at(pull[:, p], bi, wp * bv[:, p])
        K = sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                              shape=(4 * T, 4 * T))
        rhs = (b + ridge * x0 + pull).ravel()
        x = np.clip(_solve_spd(K, rhs, x0.ravel(), A, neighbours=neighbours).reshape(T, 4), lo, hi)
        bad = ~np.all(np.isfinite(x), axis=1)
        if np.any(bad):  # per texel fallback: its own 4 x 4 system
            Ab = A[bad] + np.eye(4)[None] * ridge[bad][:, None]
            x[bad] = np.clip(np.linalg.solve(Ab, (b[bad] + ridge[bad] * x0[bad])[..., None])[..., 0], lo, hi)
    else:
        fixed = np.zeros((T, 4), bool)
        x = x0.copy()
        for _ in range(3):
            Af = A + np.eye(4)[None] * ridge[:, None]
            bf = b + ridge * x0
            # fixed variables: identity rows, their value on the right, removed from the others' rows
            xf = np.where(fixed, x, 0.0)
            bf = bf - np.einsum("tij,tj->ti", Af, xf)
            Af = np.where(fixed[:, :, None] | fixed[:, None, :], 0.0, Af)
            Af[:, np.arange(4), np.arange(4)] = np.where(fixed, 1.0, Af[:, np.arange(4), np.arange(4)])
            bf = np.where(fixed, x, bf)
            sol = np.linalg.solve(Af, bf[..., None])[..., 0]
            out = (sol < lo) | (sol > hi)
            x = np.clip(sol, lo, hi)
            if not np.any(out & ~fixed):
                break
            fixed |= out
    state.albedo = x[:, :3]
    state.rho_s = x[:, 3]
    return state
