"""Texture-space subsurface scattering (facelight_addon.optics.sss): energy, variance, adjoint, stretch,
masks and borders, speed at 1024^2."""

import time

import numpy as np
import pytest

from facelight_addon.base.errors import FaceLightError
from facelight_addon.optics import sss


def _stretch(H, W, su=0.3, sv=0.3, wobble=0.0):
    yy, xx = np.mgrid[0:H, 0:W] / max(H, W)
    return np.stack([su * (1 + wobble * np.sin(6 * xx + 1)), sv * (1 + wobble * np.cos(5 * yy))], -1)


def _moments(img):
    """Total, and variances along columns (u) and rows (v) of a non-negative 2D response."""
    H, W = img.shape
    y, x = np.mgrid[0:H, 0:W]
    tot = img.sum()
    mx, my = (img * x).sum() / tot, (img * y).sum() / tot
    return tot, (img * (x - mx) ** 2).sum() / tot, (img * (y - my) ** 2).sum() / tot


def test_skin_profile_constants():
    np.testing.assert_allclose(sss.SKIN.total_weight, [1.0, 1.0, 1.0], atol=1e-12)
    assert sss.SKIN.variances_mm2.shape == (6,) and sss.SKIN.weights.shape == (6, 3)
    # red scatters furthest
    v = sss.SKIN.variance_mm2()
    assert v[0] > v[1] > v[2]


def test_uniform_irradiance_stays_uniform():
    H, W = 96, 128
    S = sss.TextureSSS(_stretch(H, W, 0.25, 0.35, wobble=0.4))
    y = S.apply(np.full((H, W, 3), 2.0))
    np.testing.assert_allclose(y, np.broadcast_to(2.0 * sss.SKIN.total_weight, y.shape), rtol=1e-12)


def test_impulse_weight_and_variance_match_the_profile():
    # flat map, constant stretch: the response to an impulse holds the weights' sum, and its
    # variance along u and v is sum w_k v_k / s^2 / sum w (mm^2 -> texel^2), exactly
    H = W = 241  # wide enough that no kernel reaching the response touches the map's border
    su, sv = 0.3, 0.4
    S = sss.TextureSSS(_stretch(H, W, su, sv))
    x = np.zeros((H, W, 3))
    x[H // 2, W // 2] = 1.0
    y = S.apply(x)
    var = sss.SKIN.variance_mm2()
    for c in range(3):
        tot, vu, vv = _moments(y[..., c])
        np.testing.assert_allclose(tot, sss.SKIN.total_weight[c], rtol=1e-10)
        np.testing.assert_allclose(vu, var[c] / su ** 2, rtol=1e-9)
        np.testing.assert_allclose(vv, var[c] / sv ** 2, rtol=1e-9)
    # the shape: close to the analytic sum of Gaussians (mixing bracketing kernels is exact in
    # variance, approximate in shape)
    yy, xx = np.mgrid[0:H, 0:W]
    r2u, r2v = ((xx - W // 2) * su) ** 2, ((yy - H // 2) * sv) ** 2
    for c in range(3):
        ref = sum(w * np.exp(-0.5 * (r2u + r2v) / v) / (2 * np.pi * v)
                  for v, w in zip(sss.SKIN.variances_mm2, sss.SKIN.weights[:, c]) if w > 0) * su * sv
        far = (r2u + r2v) > 0.6 ** 2  # beyond the (sub-)texel core, where samples of the
        err = np.abs(y[..., c] - ref)[far].sum()  # continuous profile are a fair comparison
        assert err < 0.02, (c, err)  # measured 0.015 (R), 0.006 (G), 0.003 (B) of the total weight


def test_adjoint():
    rng = np.random.default_rng(0)
    H, W = 70, 90
    mask = (rng.random((H, W)) > 0.1).astype(float)
    mask[:, :10] = 0.0
    mask[5:20, 30:60] = 0.5
    red = sss.DiffusionProfile(sss.SKIN.variances_mm2, sss.SKIN.weights[:, :1])  # one channel
    for enabled in (True, False):
        for shape, profile in (((H, W, 3), sss.SKIN), ((H, W), red)):
            S = sss.TextureSSS(_stretch(H, W, 0.15, 0.4, wobble=0.5), mask, profile, enabled=enabled)
            x, y = rng.standard_normal(shape), rng.standard_normal(shape)
            lhs, rhs = np.sum(S.apply(x) * y), np.sum(x * S.adjoint(y))
            np.testing.assert_allclose(lhs, rhs, rtol=1e-12)
    op = sss.TextureSSS(_stretch(H, W), mask).as_linear_operator(3)
    x, y = rng.standard_normal(H * W * 3), rng.standard_normal(H * W * 3)
    np.testing.assert_allclose((op @ x) @ y, x @ (op.T @ y), rtol=1e-12)


def test_stretch_scaling():
    # twice the surface per texel -> a quarter of the variance in texels^2; the same surface blur
    # at twice the resolution -> four times the variance in texels^2
    H = W = 241
    x = np.zeros((H, W, 3))
    x[H // 2, W // 2] = 1.0
    v1 = _moments(sss.TextureSSS(_stretch(H, W, 0.3, 0.3)).apply(x)[..., 0])[1]
    v2 = _moments(sss.TextureSSS(_stretch(H, W, 0.6, 0.6)).apply(x)[..., 0])[1]
    np.testing.assert_allclose(v1 / v2, 4.0, rtol=1e-9)
    x2 = np.zeros((2 * H - 1, 2 * W - 1, 3))
    x2[H - 1, W - 1] = 1.0
    v3 = _moments(sss.TextureSSS(_stretch(2 * H - 1, 2 * W - 1, 0.15, 0.15)).apply(x2)[..., 0])[1]
    np.testing.assert_allclose(v3 / v1, 4.0, rtol=1e-9)
    # varying stretch: the local variance follows the local stretch (gather at the output texel)
    # (impulses far from the map's borders: within a kernel radius of a border the division by
    # the blurred mask re-weights the response, which is what keeps borders from darkening)
    Hs, Ws = 241, 800
    st = np.stack([np.where(np.arange(Ws) < Ws // 2, 0.15, 0.3)[None].repeat(Hs, 0), np.full((Hs, Ws), 0.3)], -1)
    S = sss.TextureSSS(st)
    for col, s_u in ((200, 0.15), (600, 0.3)):
        xi = np.zeros((Hs, Ws, 3))
        xi[Hs // 2, col] = 1.0
        vu = _moments(S.apply(xi)[..., 0])[1]
        np.testing.assert_allclose(vu, sss.SKIN.variance_mm2()[0] / s_u ** 2, rtol=1e-6)


def test_masks_and_borders():
    H, W = 120, 120
    yy, xx = np.mgrid[0:H, 0:W]
    mask = (((yy - 60) ** 2 + (xx - 60) ** 2) < 45 ** 2).astype(float)
    S = sss.TextureSSS(_stretch(H, W, 0.1, 0.1), mask)
    # uniform inside the chart: uniform up to its border (no darkening), zero outside
    x = np.full((H, W, 3), 3.0)
    y = S.apply(x)
    np.testing.assert_allclose(y[mask > 0], np.full((int(mask.sum()), 3), 3.0), rtol=1e-12)
    assert np.all(y[mask == 0] == 0)
    # whatever lies outside the chart does not leak in
    x_out = np.where(mask[..., None] > 0, 0.0, 100.0) * np.ones(3)
    assert np.all(S.apply(x_out) == 0)
    # the map's own edges are borders too (no mask)
    S0 = sss.TextureSSS(_stretch(H, W, 0.05, 0.05))
    np.testing.assert_allclose(S0.apply(np.ones((H, W, 3)))[[0, -1]], np.ones((2, W, 3)), rtol=1e-12)
    # a step: light diffuses across it over ~ the profile's width (red further than blue)
    step = np.where(xx < 60, 1.0, 0.0)[..., None] * np.ones(3)
    ys = S0.apply(step)[60]
    assert ys[62, 0] > ys[62, 2] > 0 and ys[57, 0] < ys[57, 2] < 1


def test_switch_off_and_errors():
    H, W = 20, 30
    x = np.random.default_rng(2).random((H, W, 3))
    S = sss.TextureSSS(_stretch(H, W), enabled=False)
    np.testing.assert_allclose(S.apply(x), x * sss.SKIN.total_weight, rtol=1e-15)
    np.testing.assert_allclose(S.adjoint(x), x * sss.SKIN.total_weight, rtol=1e-15)
    with pytest.raises(FaceLightError):
        sss.TextureSSS(np.ones((H, W)))
    with pytest.raises(FaceLightError):
        sss.TextureSSS(np.zeros((H, W, 2)))
    with pytest.raises(FaceLightError):
        sss.TextureSSS(_stretch(H, W)).apply(np.ones((H + 1, W, 3)))
    # stretch may be invalid where the mask is 0 (texels off the chart)
    st = _stretch(H, W)
    st[:, :3] = 0.0
    m = np.ones((H, W))
    m[:, :3] = 0.0
    sss.TextureSSS(st, m).apply(x)


def test_gaussian_levels_have_the_stated_variance():
    for v in (0.01, 0.3, 0.5):
        k = sss.gaussian_level(v)
        np.testing.assert_allclose(sss._kernel_variance(k), v, rtol=1e-12)
    for v in (1.0, 4.0, 30.0):
        np.testing.assert_allclose(sss._kernel_variance(sss.gaussian_level(v)), v, rtol=1e-3)


def test_time_1024():
    H = W = 1024
    rng = np.random.default_rng(3)
    st = _stretch(H, W, 0.3, 0.3, wobble=0.4)  # ~0.3 mm texels: a 30 cm head on a 1024^2 map
    t0 = time.perf_counter()
    S = sss.TextureSSS(st)
    t1 = time.perf_counter()
    x = rng.random((H, W, 3))
    y = S.apply(x)
    t2 = time.perf_counter()
    S.adjoint(y)
    t3 = time.perf_counter()
    print(f"\nSSS 1024^2 x 3: set-up {t1 - t0:.2f} s, apply {t2 - t1:.2f} s, adjoint {t3 - t2:.2f} s")
    assert t2 - t1 < 30 and t3 - t2 < 30
