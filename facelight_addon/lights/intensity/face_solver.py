"""The solve of calibration (b), per colour channel: the albedo-free ratio equations and their
homogeneous NNLS, robust trimming, Gauss-Newton polishing with the albedo eliminated, the
smoothness and reference priors, the scale components the photos cannot tie and the
intensities' covariance from the photos' noise."""

from __future__ import annotations

import numpy as np
from scipy.optimize import nnls
from scipy.sparse.csgraph import connected_components

from ..model import grid_columns
from .face_model import FaceFitOptions


def second_differences(rects, count: int) -> np.ndarray:
    """(P, P) block-diagonal DᵀD of second differences along each bar's grid of points (along
    the height for every column and along the width for every row, where there are >= 3)."""
    B = len(rects)
    Q = np.zeros((B * count, B * count))
    for b, rect in enumerate(rects):
        n_w = grid_columns(count, rect.width, rect.height)
        n_h = count // n_w
        rows = []
        idx = np.arange(count).reshape(n_h, n_w)
        for line in [idx[:, j] for j in range(n_w)] + [idx[i, :] for i in range(n_h)]:
            for k in range(len(line) - 2):
                r = np.zeros(count)
                r[line[k]], r[line[k + 1]], r[line[k + 2]] = 1.0, -2.0, 1.0
                rows.append(r)
        if rows:
            D = np.array(rows)
            Q[b * count:(b + 1) * count, b * count:(b + 1) * count] = D.T @ D
    return Q


def _nnls_normal(H: np.ndarray, g: np.ndarray, active: np.ndarray) -> np.ndarray:
    """argmin_{I >= 0} ½ IᵀHI − gᵀI over the active unknowns (others 0), via NNLS on the
    Cholesky factor of H (a tiny ridge keeps it positive definite)."""
    out = np.zeros(len(g))
    a = np.flatnonzero(active)
    if a.size == 0:
        return out
    Ha = H[np.ix_(a, a)]
    ridge = 1e-12 * max(np.trace(Ha) / a.size, 1e-300)
    R = np.linalg.cholesky(Ha + ridge * np.eye(a.size)).T  # Ha = Rᵀ R
    z = np.linalg.solve(R.T, g[a])
    sol, _ = nnls(R, z, maxiter=50 * a.size)
    out[a] = sol
    return out


def _albedo(A, S, I, y, W):
    """Closed-form per-sample albedo given intensities, and the frames' light G (N, F)."""
    G = A @ (S.T * I[:, None])
    den = np.sum(W * G * G, axis=1)
    rho = np.where(den > 0, np.sum(W * y * G, axis=1) / np.where(den > 0, den, 1.0), 0.0)
    return rho, G


def _regularized(H, Q, B, L, smoothness, prior=None):
    """H plus the smoothness penalty (relative to each bar's data weight) and the reference
    prior `prior` = (matrix, weight) (relative to the data's trace)."""
    out = H
    if smoothness > 0:
        dH = np.diag(H).reshape(B, L).mean(axis=1)  # data weight of each bar's points
        out = out + smoothness * Q * np.repeat(dH, L)[:, None]
    if prior is not None and prior[1] > 0:
        Qp, w = prior
        # per group: the mean weight of its bars' data (a bar's = the sum over its points). One
        # number per group, so the block keeps its null space (the reference's ratios); scaling
        # entry (i, j) by sqrt(w_i w_j) instead pulled the split to ref_i / ref_j x
        # sqrt(w_j / w_i), ~5 % off on the sample capture
        dbar = np.repeat(np.diag(H).reshape(B, L).sum(axis=1), L)
        member = Qp != 0
        scale = (member @ dbar) / np.maximum(member.sum(axis=1), 1)
        out = out + w * scale[:, None] * Qp
    return out


def tied_groups(S_bar: np.ndarray) -> list[np.ndarray]:
    """Groups of bars (indices) that are on in exactly the same frames: the photos constrain
    only their sum directly, their split only through subtle shading differences."""
    groups = {}
    for b in range(S_bar.shape[1]):
        groups.setdefault(S_bar[:, b].tobytes(), []).append(b)
    return [np.array(g) for g in groups.values() if len(g) > 1]


def prior_matrix(ref_totals: np.ndarray, groups, B: int, L: int) -> np.ndarray | None:
    """(P, P) quadratic form of the relative deviations of tied bars' totals from the
    reference's, up to one common factor per group: r = D Cᵀ I (C sums a bar's points, D = 1 /
    reference total), penalty Σ_groups r_gᵀ (Id − 11ᵀ/n_g) r_g. Zero for any multiple of the
    reference's totals within each group, so it decides only the split the photos leave open;
    each group's block is normalized to unit trace."""
    if not groups:
        return None
    C = np.repeat(np.eye(B), L, axis=0)  # (P, B)
    M = np.zeros((B, B))
    for g in groups:
        d = 1.0 / ref_totals[g]
        block = (np.eye(len(g)) - np.ones((len(g), len(g))) / len(g)) * d[:, None] * d[None, :]
        M[np.ix_(g, g)] = block / np.trace(block)
    return C @ M @ C.T


def _ratio_normal_matrix(A, S, y, W):
    """Normal matrix of the albedo-free equations. Each sample x has a reference frame r (its
    brightest usable one); for every other usable frame f, ρ_x cancels in
        y_xf · g_xr(I) − y_xr · g_xf(I) = 0,
    linear and homogeneous in I. Divided by y_xr and weighted by the frame weight, the row is
    w_f · (y_xf / y_xr · A_x∘S_r − A_x∘S_f): the mismatch of the ratio of two photos against
    the ratio of their lights, in units of the brighter one. Returns H = Σ rowᵀ row."""
    N, F = W.shape
    P = A.shape[1]
    usable = W > 0
    ref = np.argmax(np.where(usable, y, -np.inf), axis=1)
    yr = y[np.arange(N), ref]
    keep = (usable.sum(axis=1) >= 2) & (yr > 0)
    H = np.zeros((P, P))
    for r in np.unique(ref[keep]):
        g = np.flatnonzero(keep & (ref == r))
        cr = np.flatnonzero(S[r])
        Ag = A[g]
        c = np.where(usable[g], W[g] * y[g] / yr[g, None], 0.0)  # (n, F)
        e = np.where(usable[g], W[g], 0.0)
        c[:, r] = 0.0
        e[:, r] = 0.0
        Ar = Ag[:, cr]
        H[np.ix_(cr, cr)] += Ar.T @ (Ar * np.sum(c * c, axis=1)[:, None])
        for f in range(F):
            if not np.any(e[:, f] > 0):
                continue
            cf = np.flatnonzero(S[f])
            Af = Ag[:, cf]
            cross = Ar.T @ (Af * (c[:, f] * e[:, f])[:, None])  # (|r|, |f|)
            H[np.ix_(cr, cf)] -= cross
            H[np.ix_(cf, cr)] -= cross.T
            H[np.ix_(cf, cf)] += Af.T @ (Af * (e[:, f] ** 2)[:, None])
    return H, keep


def _solve_homogeneous(H, active):
    """argmin IᵀHI over I >= 0 with Σ I = 1 (scale fixed afterwards): NNLS on the Cholesky
    factor of H with one heavy row for the sum (any weight gives the same direction)."""
    out = np.zeros(H.shape[0])
    a = np.flatnonzero(active)
    if a.size == 0:
        return out
    Ha = H[np.ix_(a, a)]
    Ha = 0.5 * (Ha + Ha.T)
    # a factor with R^T R = H from the symmetric eigendecomposition: H is positive semi-definite
    # in exact arithmetic but can come out slightly indefinite (seen on the tiny capture, where
    # Cholesky failed); eigenvalues below round-off are clamped to zero
    lam, V = np.linalg.eigh(Ha)
    lam = np.maximum(lam, 1e-12 * max(float(lam.max(initial=0.0)), 1e-300))
    R = np.sqrt(lam)[:, None] * V.T
    mu = np.sqrt(max(np.trace(Ha), 1e-300))
    M = np.vstack([R, np.full((1, a.size), mu)])
    rhs = np.zeros(a.size + 1)
    rhs[-1] = mu
    sol, _ = nnls(M, rhs, maxiter=50 * a.size)
    out[a] = sol
    return out


def _frame_normal_matrix(A, S, W, rho, y=None):
    """H = sum_f A_fᵀ diag(W_f ρ²) A_f over each frame's lit columns, and with `y` also
    g = sum_f A_fᵀ (W_f ρ y_f): the intensities' normal equations for fixed albedo ρ."""
    P = A.shape[1]
    H = np.zeros((P, P))
    g = np.zeros(P)
    for f in range(S.shape[0]):
        w = W[:, f] * rho * rho
        sel = np.flatnonzero(w > 0)
        if sel.size == 0:
            continue
        cols = np.flatnonzero(S[f])
        Af = A[np.ix_(sel, cols)]
        H[np.ix_(cols, cols)] += Af.T @ (Af * w[sel, None])
        if y is not None:
            g[cols] += Af.T @ (W[sel, f] * rho[sel] * y[sel, f])
    return H, g


def _als_step(A, S, y, W, I, active, Q, B, L, smoothness, prior=None):
    """One alternating step: albedo in closed form, then the intensities by NNLS."""
    rho, _ = _albedo(A, S, I, y, W)
    H, g = _frame_normal_matrix(A, S, W, rho, y)
    return _nnls_normal(_regularized(H, Q, B, L, smoothness, prior), g, active)


def _objective(A, S, y, W, I, R):
    """Profiled data term (albedo at its optimum) plus the quadratic regularization ½ IᵀRI."""
    rho, G = _albedo(A, S, I, y, W)
    r = y - rho[:, None] * G
    return 0.5 * float(np.sum(W * r * r)) + 0.5 * float(I @ R @ I)


def _gn_step(A, S, y, W, I, active, Q, B, L, smoothness, prior=None):
    """One Gauss-Newton step on the joint problem (albedo ρ_x per sample, intensities I) with
    the albedo eliminated (Schur complement), instead of an alternating step: alternating steps
    crawl along the direction an albedo change almost compensates (e.g. upper against lower
    bars on samples facing up or down). Residuals r = y − ρ G, G = A (S ∘ I); the normal
    matrix of I is H − Cᵀ D⁻¹ C with H = Σ_f w ρ² A_fᵀ A_f, C_x = ρ_x A_x ∘ (Σ_f w G S_f),
    D_x = Σ_f w G². Its null direction (a common scale, which ρ absorbs) is pinned by a ridge
    along I. Backtracks on the objective; returns the new I."""
    rho, G = _albedo(A, S, I, y, W)
    r = y - rho[:, None] * G
    P = A.shape[1]
    H, _ = _frame_normal_matrix(A, S, W, rho)
    Sf = S.astype(float)
    D = np.sum(W * G * G, axis=1)
    use = D > 0
    C = rho[use, None] * A[use] * ((W[use] * G[use]) @ Sf)  # (n, P)
    grad = np.sum(rho[use, None] * A[use] * ((W[use] * r[use]) @ Sf), axis=0)
    Hs = H - C.T @ (C / D[use, None])
    Hs = 0.5 * (Hs + Hs.T)
    Hr = _regularized(H, Q, B, L, smoothness, prior)
    R = Hr - H
    u = I / max(np.linalg.norm(I), 1e-300)
    kappa = max(np.trace(Hs) / P, 1e-300)
    M = Hs + R + kappa * np.outer(u, u)
    # new I: min ½ I'ᵀ(Hs + R)I' − (grad + Hs I)ᵀI' (+ the ridge keeping the scale), I' >= 0
    cand = _nnls_normal(M, grad + Hs @ I + kappa * u * (u @ I), active)
    f0 = _objective(A, S, y, W, I, R)
    step = 1.0
    for _ in range(6):
        new = I + step * (cand - I)
        if _objective(A, S, y, W, new, R) <= f0:
            return new
        step *= 0.5
    return I


def _relative_weights(A, S, y, W, I, floor):
    """Inverse-variance weights for noise proportional to the signal: 1 / μ² per kept (sample,
    frame), μ = the model's prediction ρ G (not the photo: weights from the noisy photo would
    bias the fit), bounded below by `floor` x the sample's brightest prediction; scaled to the
    mean of the kept W so the smoothness and prior terms keep their meaning."""
    rho, G = _albedo(A, S, I, y, W)
    mu = rho[:, None] * G
    kept = W > 0
    top = np.max(np.where(kept, mu, 0.0), axis=1, keepdims=True)
    mu = np.maximum(mu, floor * top)
    Wr = np.where(kept & (mu > 0), 1.0 / np.where(mu > 0, mu, 1.0) ** 2, 0.0)
    m = Wr[kept].mean() if kept.any() else 0.0
    return Wr * (W[kept].mean() / m) if m > 0 else W


def solve_channel(A, S, y, W, active, Q, B, L, opt: FaceFitOptions, prior=None, comp_of_bar=None):
    """One colour channel: the linear albedo-free solve, robust trimming of (sample, frame)
    residuals (re-solving each round), then a few polishing steps on the joint (albedo,
    intensities) problem (Gauss-Newton with 1/μ² weights by default) that remove the
    errors-in-variables bias of the ratio equations (noisy photos multiply the unknowns)."""
    W = W.copy()
    trimmed = 0
    for rnd in range(opt.trim_rounds + 1):
        H, keep = _ratio_normal_matrix(A, S, y, W)
        I = _solve_homogeneous(_regularized(H, Q, B, L, opt.smoothness, prior), active)
        rho, G = _albedo(A, S, I, y, W)
        pred = rho[:, None] * G
        ok = (W > 0) & (pred > 0)
        rel = np.where(ok, (y - pred) / np.where(ok, pred, 1.0), 0.0)
        # only samples kept in two or more frames have a residual: in one frame the albedo fits it
        # exactly, and those zeros (most rows when pair frames light disjoint regions) made the
        # spread ~0 and trimmed every row that measures a ratio
        ok = ok & (np.count_nonzero(W > 0, axis=1) >= 2)[:, None]
        vals = rel[ok]
        if rnd == opt.trim_rounds or vals.size == 0:
            break
        sigma = 1.4826 * np.median(np.abs(vals - np.median(vals)))
        if sigma <= 1e-9:
            break
        out = ok & (np.abs(rel) > opt.trim_sigma * sigma)
        if not out.any():
            break
        trimmed += int(out.sum())
        W = np.where(out, 0.0, W)
    its = 0
    Wp = W
    for _ in range(opt.polish_iterations):
        if opt.polish_weights == "relative":
            Wp = _relative_weights(A, S, y, W, I, opt.weight_floor)
        step = _gn_step if opt.polish_method == "gauss_newton" else _als_step
        new = step(A, S, y, Wp, I, active, Q, B, L, opt.smoothness, prior)
        change = np.abs(new / max(new.sum(), 1e-300) - I / max(I.sum(), 1e-300)).sum()
        I = new
        its += 1
        if change < opt.tolerance:
            break
    rho, G = _albedo(A, S, I, y, W)
    pred = rho[:, None] * G
    ok = (W > 0) & (pred > 0)
    rel = np.where(ok, (y - pred) / np.where(ok, pred, 1.0), 0.0)
    return I, {"polish_iterations": its, "trimmed": trimmed,
               "rms_relative_residual": float(np.sqrt(np.mean(rel[ok] ** 2))) if ok.any() else 0.0,
               "covariance": _intensity_covariance(A, S, y, Wp, I, active, Q, B, L, opt.smoothness, prior,
                                                   comp_of_bar)}


def scale_components(M: np.ndarray, S_bar: np.ndarray, min_samples: int) -> tuple[np.ndarray, list]:
    """Which bars share one scale in the face photos: frames are tied when `min_samples` samples
    are usable in both (their ratio cancels the albedo) or when they light a common bar; the bars
    of each connected group of frames are one component (B,), -1 for bars no frame lights. Each
    component's scale is the albedo's, unknown: only the reference (a) can set it."""

    both = M.T.astype(np.int64) @ M.astype(np.int64)
    shared = (S_bar.astype(np.int64) @ S_bar.T.astype(np.int64)) > 0
    n, comp = connected_components((both >= min_samples) | shared, directed=False)
    of_bar = np.full(S_bar.shape[1], -1)
    for f in range(S_bar.shape[0]):
        of_bar[S_bar[f]] = comp[f]
    groups = [np.flatnonzero(of_bar == k) for k in range(n)]
    return of_bar, [g for g in groups if g.size]


def _intensity_covariance(A, S, y, W, I, active, Q, B, L, smoothness, prior=None, comp_of_bar=None) -> np.ndarray:
    """Covariance (P, P) of the intensities from the photos' noise: s^2 (H_s + R + k sum_c u_c u_c^T)^-1
    over the active points, H_s the Gauss-Newton matrix with the albedos eliminated (as in
    _gn_step), R the regularization, k u_c u_c^T a ridge that pins each scale component's scale
    (scale_components: which only the reference sets) and s^2 the weighted residuals' variance per
    degree of freedom over the samples usable in two or more frames (the others fit exactly and
    tell nothing). Infinite where no such sample is left: then the photos measured nothing but
    the albedo. It is what the photos' noise leaves of each intensity, not the model's own errors."""
    rho, G = _albedo(A, S, I, y, W)
    r = y - rho[:, None] * G
    P = A.shape[1]
    H, _ = _frame_normal_matrix(A, S, W, rho)
    D = np.sum(W * G * G, axis=1)
    use = D > 0
    C = rho[use, None] * A[use] * ((W[use] * G[use]) @ S.astype(float))
    Hs = H - C.T @ (C / D[use, None])
    M = 0.5 * (Hs + Hs.T) + (_regularized(H, Q, B, L, smoothness, prior) - H)
    kappa = max(np.trace(Hs) / P, 1e-300)
    comp = np.zeros(B, int) if comp_of_bar is None else np.asarray(comp_of_bar)
    point_comp = np.repeat(comp, L)
    for k in np.unique(comp[comp >= 0]):
        u = np.where(point_comp == k, I, 0.0)
        if np.linalg.norm(u) > 0:
            u = u / np.linalg.norm(u)
            M = M + kappa * np.outer(u, u)
    a = np.flatnonzero(active)
    multi = np.count_nonzero(W > 0, axis=1) >= 2
    rows = int(np.count_nonzero(W[multi] > 0))
    dof = rows - int(np.count_nonzero(multi)) - a.size
    cov = np.zeros((P, P))
    if a.size == 0:
        return cov
    if dof < 10:
        cov[np.ix_(a, a)] = np.inf
        return cov
    s2 = float(np.sum((W * r * r)[multi])) / dof
    cov[np.ix_(a, a)] = s2 * np.linalg.pinv(M[np.ix_(a, a)], rcond=1e-12, hermitian=True)
    return cov
