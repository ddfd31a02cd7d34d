"""The solver's vectorized moments and normal equations against direct per-row references."""

from types import SimpleNamespace

import numpy as np
import pytest

from facelight_addon.appearance import solver as fs
from facelight_addon.base.vectors import tangent_basis, unit


def _random_terms(rng, T=60, F=5, empty=False):
    counts = rng.integers(1, 6, T)
    if empty:  # texels without observations, one of them last
        counts[[3, 4, 20, T - 1]] = 0
    start = np.concatenate([[0], np.cumsum(counts)])
    O = int(start[-1])
    n_e = unit(rng.standard_normal((T, 3)))
    t1, t2 = tangent_basis(n_e, rng.standard_normal((T, 3)))
    f32 = lambda *shape: rng.standard_normal(shape).astype(np.float32)
    return SimpleNamespace(texel_start=start, obs_texel=np.repeat(np.arange(T), counts), n_obs=O, n_frames=F,
                           M=f32(O, F, 3, 3), S0=f32(O, F, 3), SG=f32(O, F, 3, 2), y=f32(O, F, 3),
                           w=rng.uniform(0.0, 2.0, (O, F)).astype(np.float32), n_e=n_e, t1=t1, t2=t2)


@pytest.mark.parametrize("empty", [False, True])
def test_moments_match_direct_sum(empty):
    rng = np.random.default_rng(1)
    tm = _random_terms(rng, empty=empty)
    T = len(tm.n_e)
    ref = np.zeros((T, 3, 7, 7))
    for o in range(tm.n_obs):
        t = tm.obs_texel[o]
        B = np.stack([tm.n_e[t], tm.t1[t], tm.t2[t]], axis=1)
        for f in range(tm.n_frames):
            for c in range(3):
                p = tm.M[o, f, c].astype(np.float64) @ B
                p = p if p[0] > 0 else np.zeros(3)  # the clamp at the expansion normal
                z = np.concatenate([p, [tm.S0[o, f, c]], tm.SG[o, f, c], [tm.y[o, f, c]]])
                ref[t, c] += float(tm.w[o, f]) * np.outer(z, z)
    for rows, threads in ((8192, 1), (20, 2)):  # one chunk; many chunks on two threads
        Z = fs.data_moments(tm, rows=rows, threads=threads)
        assert Z.shape == (T, 3, 7, 7)
        assert np.allclose(Z, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())


def test_moment_system_matches_explicit_jacobian():
    rng = np.random.default_rng(2)
    tm = _random_terms(rng)
    T = len(tm.n_e)
    Z = fs.data_moments(tm)
    ab = 0.1 * rng.standard_normal((T, 2))
    albedo, rho_s = rng.uniform(0, 1, (T, 3)), rng.uniform(0, 2, T)
    cost, H, g = fs._moment_system(Z, albedo, rho_s, ab)
    for t in range(T):  # x_c = (rho_c u/|u|, rho_s u, -1); J its derivative over (rho RGB, rho_s, a, b)
        u = np.array([1.0, *ab[t]])
        s = np.linalg.norm(u)
        uh = u / s
        c_ref, H_ref, g_ref = 0.0, np.zeros((6, 6)), np.zeros(6)
        for c in range(3):
            x = np.concatenate([albedo[t, c] * uh, rho_s[t] * u, [-1.0]])
            X = np.zeros((7, 6))
            X[0:3, c] = uh
            X[3:6, 3] = u
            for k in (1, 2):
                X[0:3, 3 + k] = albedo[t, c] * (np.eye(3)[k] - uh * uh[k]) / s
                X[3 + k, 3 + k] = rho_s[t]
            Zc = Z[t, c]
            c_ref += x @ Zc @ x
            g_ref += X.T @ Zc @ x
            H_ref += X.T @ Zc @ X
        assert np.isclose(cost[t], c_ref, rtol=1e-10, atol=1e-10 * abs(Z[t]).max())
        assert np.allclose(g[t], g_ref, rtol=1e-10, atol=1e-10 * abs(Z[t]).max())
        assert np.allclose(H[t], H_ref, rtol=1e-10, atol=1e-10 * abs(Z[t]).max())


def test_inv_spd():
    rng = np.random.default_rng(3)
    A = rng.standard_normal((50, 4, 4))
    B = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(4)
    assert np.allclose(fs._inv_spd(B), np.linalg.inv(B), rtol=1e-9, atol=1e-9)


def test_solve_spd_batch():
    from facelight_addon.base.batched import inv_spd_batch, solve_spd_batch

    rng = np.random.default_rng(4)
    A = rng.standard_normal((50, 6, 6))
    A = A @ A.transpose(0, 2, 1) + 1e-3 * np.eye(6)
    b = rng.standard_normal((50, 6))
    assert np.allclose(solve_spd_batch(A, b), np.linalg.solve(A, b[..., None])[..., 0], rtol=1e-8, atol=1e-8)
    assert np.allclose(inv_spd_batch(A), np.linalg.inv(A), rtol=1e-8, atol=1e-8)


def test_two_level_cg_matches_direct_solve():
    from scipy import sparse
    from scipy.sparse.linalg import spsolve

    rng = np.random.default_rng(5)
    W, H = 40, 30
    T = W * H
    t = np.arange(T)
    r, c = t // W, t % W
    nb = np.stack([np.where(r > 0, t - W, -1), np.where(r < H - 1, t + W, -1),
                   np.where(c > 0, t - 1, -1), np.where(c < W - 1, t + 1, -1)], axis=1)
    A = rng.standard_normal((T, 4, 4))
    A = A @ A.transpose(0, 2, 1) + 1e-3 * np.eye(4)
    i, j = fs._laplacian_pairs(nb)
    L = sparse.coo_matrix((np.ones(i.size), (i, j)), shape=(T, T))
    L = sparse.diags(np.asarray((L + L.T).sum(axis=1)).ravel()) - (L + L.T)
    K = (sparse.block_diag(list(A)) + sparse.kron(L, np.diag([1.0, 1.0, 1.0, 50.0]))).tocsr()
    rhs = rng.standard_normal(4 * T)
    assert fs._coarse(K, nb) is not None  # raster order: runs of neighbours
    exact = spsolve(K.tocsc(), rhs)
    for neighbours in (None, nb):
        x = fs._solve_spd(K, rhs, np.zeros(4 * T), A, neighbours=neighbours)
        assert np.linalg.norm(K @ x - rhs) <= 1e-7 * np.linalg.norm(rhs) * 1.0001
        assert np.abs(x - exact).max() <= 1e-4 * np.abs(exact).max()
