"""Reflectance model (facelight_addon.optics.reflectance): lobes, Fresnel / polarization variants,
derivatives, limits, and agreement with the synthetic capture's pixels (docs/model.md)."""

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from facelight_addon.optics import polarization as pol
from facelight_addon.optics import reflectance as rf

SAMPLE = Path(os.environ.get("FACELIGHT_SAMPLE", Path(__file__).resolve().parents[1] / "sample_scenes" / "sample"))


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _random_scene(rng, T=40, L=7):
    """Texels near the origin facing -Y, lights and a camera in front of them."""
    P = rng.normal(scale=0.03, size=(T, 3))
    n = _unit(np.array([0.0, -1.0, 0.0]) + rng.normal(scale=0.3, size=(T, 3)))
    lights = rf.PointLights(
        position=np.c_[rng.uniform(-0.8, 0.8, L), rng.uniform(-1.0, -0.6, L), rng.uniform(-0.5, 0.5, L)],
        intensity=rng.uniform(0.5, 2.0, (L, 3)),
        normal=np.tile([0.0, 1.0, 0.0], (L, 1)),
        axis=_unit(np.c_[np.ones(L), rng.normal(scale=0.2, size=(L, 2))]))
    albedo = rng.uniform(0.1, 0.9, (T, 3))
    rho_s = rng.uniform(0.3, 1.5, T)
    return P, n, lights, albedo, rho_s


# --- lobes -------------------------------------------------------------------------------------
@pytest.mark.parametrize("lobe", [rf.GGX(0.2025), rf.Beckmann(0.3), rf.make_lobe("ggx", 0.45, 0.2, 0.3)])
def test_lobe_derivatives_match_finite_differences(lobe):
    rng = np.random.default_rng(1)
    ch, ci, co = rng.uniform(0.3, 0.99, (3, 200))
    P, dh, di, do = lobe.projected(ch, ci, co)
    e = 1e-6
    for k, d in enumerate((dh, di, do)):
        args_p = [ch, ci, co]
        args_m = [ch, ci, co]
        args_p[k] = args_p[k] + e
        args_m[k] = args_m[k] - e
        fd = (lobe.projected(*args_p)[0] - lobe.projected(*args_m)[0]) / (2 * e)
        np.testing.assert_allclose(d, fd, rtol=1e-5, atol=1e-7 * np.abs(P).max())


def test_ggx_matches_the_textbook_form():
    """D G2 F / (4 ci co) with G2 = 1/(1 + Lambda_i + Lambda_o), as Cycles evaluates it."""
    a = 0.2025
    rng = np.random.default_rng(2)
    ch, ci, co = rng.uniform(0.05, 1.0, (3, 100))
    D = a * a / (np.pi * (ch * ch * (a * a - 1) + 1) ** 2)
    lam = lambda c: 0.5 * (-1 + np.sqrt(1 + a * a * (1 - c * c) / (c * c)))
    ref = D / (1 + lam(ci) + lam(co)) / (4 * ci * co) * ci
    np.testing.assert_allclose(rf.GGX(a).projected(ch, ci, co)[0], ref, rtol=1e-12)


def test_beckmann_smith_matches_the_textbook_form():
    from scipy.special import erf
    a = 0.3
    c = np.linspace(0.05, 0.999, 50)
    m = c / (a * np.sqrt(1 - c * c))
    lam = (erf(m) - 1) / 2 + np.exp(-m * m) / (2 * m * np.sqrt(np.pi))
    np.testing.assert_allclose(rf.Beckmann(a).smith_lambda(c)[0], c * lam, rtol=1e-9, atol=1e-15)


def _directional_albedo(lobe, cos_o, n_theta=1500, n_phi=720):
    """Integral of P(l) over the hemisphere of l (F = 1), by quadrature over half vectors
    (d omega_l = 4 (h.v) d omega_h), with theta_h spaced by the lobe's width."""
    v = np.array([np.sqrt(1 - cos_o ** 2), 0.0, cos_o])
    alpha = getattr(lobe, "alpha", 0.3)
    u = (np.arange(n_theta) + 0.5) / n_theta
    th = np.arctan(alpha * np.tan(u * np.pi / 2))
    dth = alpha * (np.pi / 2) / np.cos(u * np.pi / 2) ** 2 / (1 + (alpha * np.tan(u * np.pi / 2)) ** 2) / n_theta
    ph = (np.arange(n_phi) + 0.5) / n_phi * 2 * np.pi
    TH, PH = np.meshgrid(th, ph, indexing="ij")
    h = np.stack([np.sin(TH) * np.cos(PH), np.sin(TH) * np.sin(PH), np.cos(TH)], -1)
    hv = h @ v
    l = 2 * hv[..., None] * h - v
    P = lobe.projected(h[..., 2], l[..., 2], np.full(h.shape[:-1], cos_o))[0]
    dw = np.sin(TH) * dth[:, None] * (2 * np.pi / n_phi)
    return float(np.sum(np.where(hv > 0, P * 4 * hv, 0.0) * dw))


@pytest.mark.parametrize("kind", ["ggx", "beckmann"])
def test_white_furnace(kind):
    # F = 1: the single-scattering lobe never reflects more than it receives, and at low
    # roughness (no shadowing to speak of) it reflects almost all of it
    for r in (0.1, 0.45, 0.8):
        lobe = rf.make_lobe(kind, r)
        for cos_o in (1.0, 0.7, 0.3):
            E = _directional_albedo(lobe, cos_o)
            assert E <= 1.0 + 2e-3, (kind, r, cos_o, E)
            if r <= 0.1:
                assert E > 0.98, (kind, r, cos_o, E)
    # the skin default (r 0.45, alpha 0.2025) seen head-on keeps > 90 %
    assert _directional_albedo(rf.make_lobe(kind, 0.45), 1.0) > 0.9


def test_diffuse_with_fresnel_transmission_is_energy_bounded():
    # hemisphere integral of (1 - s0)/pi cos_i for albedo 1, and the same plus the specular lobe
    rng = np.random.default_rng(4)
    n_t, n_p = 400, 400
    th = (np.arange(n_t) + 0.5) / n_t * np.pi / 2
    ph = (np.arange(n_p) + 0.5) / n_p * 2 * np.pi
    TH, PH = np.meshgrid(th, ph, indexing="ij")
    l = np.stack([np.sin(TH) * np.cos(PH), np.sin(TH) * np.sin(PH), np.cos(TH)], -1)
    dw = np.sin(TH) * (np.pi / 2 / n_t) * (2 * np.pi / n_p)
    lobe = rf.GGX(0.2025)
    totals = {}
    for cos_o in (1.0, 0.5, 0.1):
        v = np.broadcast_to([np.sqrt(1 - cos_o ** 2), 0, cos_o], l.shape)
        axis = _unit(rng.normal(size=3))
        for mode in rf.POLARIZATION_MODES:
            t, g, c = rf.fresnel_terms(rf.Model(polarization=mode), l, v, np.broadcast_to(axis, l.shape))
            diffuse = np.sum(c * t / np.pi * l[..., 2] * dw)
            assert 0.9 < diffuse <= 1.0
            h = _unit(l + v)
            spec = np.sum(g * lobe.projected(h[..., 2], l[..., 2], v[..., 2])[0] * dw)
            # diffuse + specular: ~1 seen head-on. The paper's diffuse factor 1 - s0 is the
            # Fresnel of the *specular* microfacet (h of l and v), not the transmission into and
            # out of the macro-surface, and nothing darkens the diffuse at grazing views: there the
            # sum exceeds 1 (measured, unpolarized light: 1.022 at cos_o 0.5, 1.131 at cos_o 0.1;
            # docs/model.md). It is the model the synthetic photos follow, so it stays.
            totals[cos_o, mode] = diffuse + spec
    assert max(v for (co, _), v in totals.items() if co == 1.0) <= 1.003  # 0.998 unpolarized, 1.002 polarized
    assert 1.0 < totals[0.1, "none"] < 1.2


# --- Fresnel / polarization through the reflectance path -------------------------------------
def test_normal_incidence_and_unpolarized_values():
    # physics.md: F0 = ((eta - 1)/(eta + 1))^2; eta 1.5 -> 0.04
    l = v = np.array([[0.0, 0.0, 1.0]])
    for eta, f0 in ((1.5, 0.04), (1.4, (0.4 / 2.4) ** 2)):
        for mode in rf.POLARIZATION_MODES:
            t, g, c = rf.fresnel_terms(rf.Model(polarization=mode, ior=eta), l, v, np.array([[1.0, 0, 0]]))
            np.testing.assert_allclose(g, f0, rtol=1e-12)
            np.testing.assert_allclose(t, 1 - f0, rtol=1e-12)


def test_reflectance_path_matches_jones_over_random_geometries():
    rng = np.random.default_rng(7)
    l, v, a_l, a_c = (_unit(rng.standard_normal((2500, 3))) for _ in range(4))
    keep = np.sum(l * v, -1) > -0.95
    l, v, a_l, a_c = l[keep], v[keep], a_l[keep], a_c[keep]
    model = rf.Model(polarization="mueller", ior=1.4)
    free_j, an_j = pol.specular_gains_jones(l, v, a_l, a_c, eta=1.4)
    t, g_free, c = rf.fresnel_terms(model, l, v, a_l, None)
    np.testing.assert_allclose(g_free, free_j, rtol=1e-9, atol=1e-13)
    np.testing.assert_allclose(t, 1 - free_j, rtol=1e-9, atol=1e-13)
    assert c == 1.0
    t, g_an, c = rf.fresnel_terms(model, l, v, a_l, a_c)
    np.testing.assert_allclose(g_an, an_j, rtol=1e-9, atol=1e-13)
    assert c == 0.5
    # and at the radiance level: texel at the origin, light at l and camera at v (unit distances,
    # irradiance 1), normal = h so the lobe sits at its peak; albedo 0: radiance = g P
    n = _unit(l + v)
    for i in range(0, len(l), 10):
        view = rf.View(center=v[i], analyzer=a_c[i])
        light = rf.PointLights(position=l[i][None], intensity=np.ones((1, 3)), axis=a_l[i][None])
        sh = rf.shade(rf.prepare(np.zeros((1, 3)), light, view, model), n[i][None], np.zeros((1, 3)), np.ones(1),
                      model.lobe, derivatives=False)
        lobe = model.lobe.projected(np.ones(1), n[i] @ l[i] * np.ones(1), n[i] @ v[i] * np.ones(1))[0]
        np.testing.assert_allclose(sh.radiance[0], an_j[i] * lobe[0], rtol=1e-9, atol=1e-15)


def test_closed_form_equals_matrix_chain():
    rng = np.random.default_rng(9)
    l, v, a_l, a_c = (_unit(rng.standard_normal((1000, 3))) for _ in range(4))
    for eta in (1.0, 1.33, 1.4, 1.5):
        m = pol.specular_gains(l, v, a_l, a_c, eta=eta)
        c = pol.specular_gains_closed(l, v, a_l, a_c, eta=eta)
        np.testing.assert_allclose(c.free, m.free, rtol=1e-10, atol=1e-14)
        np.testing.assert_allclose(c.analyzed, m.analyzed, rtol=1e-10, atol=1e-14)
    # unpolarized light: s0 = F, and an analyzer passes (A + B cos 2 phi)/2 <= F
    u = pol.specular_gains_closed(l, v, None, a_c, eta=1.4)
    np.testing.assert_allclose(u.free, pol.fresnel_unpolarized(u.cos_i, 1.4), rtol=1e-12)
    assert np.all(u.analyzed <= u.free + 1e-15) and np.all(u.analyzed >= 0)


def _in_plane(theta):
    """l and v at +-theta from n = z in the x-z plane: h = n, h.l = cos theta; e_s = y direction."""
    l = np.array([[-np.sin(theta), 0.0, np.cos(theta)]])
    v = np.array([[np.sin(theta), 0.0, np.cos(theta)]])
    e_s = _unit(np.cross(l, v))
    e_pin = np.cross(-l, e_s)
    e_pout = np.cross(v, e_s)
    return l, v, e_s, e_pin, e_pout


def test_brewster_p_component_vanishes():
    eta = 1.4
    l, v, e_s, e_pin, e_pout = _in_plane(np.arctan(eta))
    model = rf.Model(ior=eta)
    r_s = pol.fresnel_amplitudes(np.cos(np.arctan(eta)), eta)[0] ** 2
    # p-polarized light: nothing reflects, whatever the analyzer
    for an in (None, e_s, e_pout):
        _, g, _ = rf.fresnel_terms(model, l, v, e_pin, an)
        assert abs(g[0]) < 1e-15
    # s-polarized light reflects r_s; through an analyzer along e_s all of it, crossed (along
    # e_p,out) none: the leak of a crossed analyzer comes from the s/p mix of oblique axes only
    np.testing.assert_allclose(rf.fresnel_terms(model, l, v, e_s, None)[1], r_s, rtol=1e-12)
    np.testing.assert_allclose(rf.fresnel_terms(model, l, v, e_s, e_s)[1], r_s, rtol=1e-12)
    assert rf.fresnel_terms(model, l, v, e_s, e_pout)[1][0] < 1e-15
    # light at 45 degrees: half of r_s passes an analyzer along e_s, none is p: the leak through a
    # crossed analyzer (along e_p,out) is exactly zero at Brewster, and positive elsewhere
    diag = _unit(e_s + e_pin)
    np.testing.assert_allclose(rf.fresnel_terms(model, l, v, diag, e_s)[1], 0.5 * r_s, rtol=1e-12)
    assert rf.fresnel_terms(model, l, v, diag, e_pout)[1][0] < 1e-15
    l2, v2, s2, pin2, pout2 = _in_plane(np.deg2rad(30))
    assert rf.fresnel_terms(model, l2, v2, _unit(s2 + pin2), pout2)[1][0] > 1e-4


def test_grazing_and_eta_one_limits_have_no_nan():
    # grazing incidence on the microfacet (l = -v nearly): F -> 1, the diffuse transmission -> 0
    l = np.array([[1.0, 0.0, 1e-9]])
    v = _unit(np.array([[-1.0, 0.0, 1e-9]]))
    for mode in rf.POLARIZATION_MODES:
        t, g, c = rf.fresnel_terms(rf.Model(polarization=mode), _unit(l), v, np.array([[0, 1.0, 0]]))
        assert np.all(np.isfinite(t)) and np.all(np.isfinite(g))
    # eta -> 1: no interface, no reflection, all light enters; exactly at grazing too
    for theta in (1e-6, 0.7, np.pi / 2 - 1e-9, np.pi / 2 - 1e-15):
        l, v, e_s, e_pin, e_pout = _in_plane(theta)
        for mode in rf.POLARIZATION_MODES:
            t, g, c = rf.fresnel_terms(rf.Model(polarization=mode, ior=1.0), l, v, _unit(e_s + e_pin), e_pout)
            np.testing.assert_allclose(g, 0.0, atol=1e-15)
            np.testing.assert_allclose(t, 1.0, atol=1e-15)
    np.testing.assert_allclose(rf.fresnel_terms(rf.Model(ior=1.0 + 1e-9), *_in_plane(0.3)[:2], None)[1], 0, atol=1e-15)
    # texels with lights and views at and below grazing: finite radiance, finite derivatives
    P = np.zeros((5, 3))
    n = np.tile([0.0, 0.0, 1.0], (5, 1))
    lights = rf.PointLights(position=np.array([[1.0, 0, 0], [1.0, 0, 1e-12], [1.0, 0, -0.1], [0, 0, 1.0]]),
                            intensity=np.ones((4, 3)), axis=np.tile([0, 1.0, 0], (4, 1)))
    for center in ([0, 1.0, 0], [0, 1.0, 1e-13], [0, 0, 1.0], [0.3, 0, 1.0]):
        for lobe in (rf.GGX(0.01), rf.Beckmann(0.01), rf.GGX(1.0)):
            for mode in rf.POLARIZATION_MODES:
                m = rf.Model(lobe=lobe, polarization=mode)
                sh = rf.shade(rf.prepare(P, lights, rf.View(np.array(center, float), np.array([1.0, 0, 0])), m),
                              n, np.full((5, 3), 0.5), np.ones(5), lobe)
                for a in (sh.radiance, sh.d_albedo, sh.d_rho_s, sh.d_normal):
                    assert np.all(np.isfinite(a))
                assert np.all(sh.radiance >= 0)


def test_separation_gives_no_specular_in_cross_polarized_views():
    rng = np.random.default_rng(5)
    P, n, lights, albedo, rho_s = _random_scene(rng)
    cross = rf.View(np.array([0.1, -0.8, 0.1]), np.array([0.0, 0.0, 1.0]))
    plain = rf.View(np.array([0.1, -0.8, 0.1]))
    sep = rf.Model(polarization="separation", separation_fresnel="unpolarized")
    mue = rf.Model(polarization="mueller")
    s_sep = rf.render(P, n, albedo, rho_s, lights, [cross, plain], sep)
    assert np.all(s_sep[0].d_rho_s == 0)
    assert np.all(s_sep[1].d_rho_s > 0)
    s_mue = rf.render(P, n, albedo, rho_s, lights, [cross, plain], mue)
    assert np.all(s_mue[0].d_rho_s > 0)  # the paper's model keeps the leak
    assert np.all(s_mue[0].d_rho_s < s_mue[1].d_rho_s)
    # cross-polarized diffuse: half of the unfiltered one, in both models
    none = rf.render(P, n, albedo, rho_s, lights, [cross], rf.Model(polarization="none"))[0]
    np.testing.assert_allclose(s_sep[0].d_albedo, 0.5 * none.d_albedo, rtol=1e-12)
    # "p" variant of the baseline: the p-polarized Fresnel curve (<= the unpolarized one)
    p = rf.render(P, n, albedo, rho_s, lights, [plain], rf.Model(polarization="separation", separation_fresnel="p"))[0]
    assert np.all(p.d_rho_s <= s_sep[1].d_rho_s + 1e-15)


def test_unpolarized_lights_in_mueller_mode_are_ordinary_fresnel():
    rng = np.random.default_rng(6)
    P, n, lights, albedo, rho_s = _random_scene(rng)
    plain = rf.View(np.array([0.0, -0.8, 0.0]))
    unpol = rf.PointLights(lights.position, lights.intensity, lights.normal, None)
    a = rf.render(P, n, albedo, rho_s, unpol, [plain], rf.Model(polarization="mueller"))[0]
    b = rf.render(P, n, albedo, rho_s, unpol, [plain], rf.Model(polarization="none"))[0]
    np.testing.assert_allclose(a.radiance, b.radiance, rtol=1e-12)


# --- derivatives ---------------------------------------------------------------------------------
@pytest.mark.parametrize("mode", rf.POLARIZATION_MODES)
@pytest.mark.parametrize("lobe", [rf.GGX(0.2025), rf.Beckmann(0.3), rf.make_lobe("ggx", 0.45, 0.25, 0.4)])
def test_derivatives_match_finite_differences(mode, lobe):
    rng = np.random.default_rng(8)
    P, n, lights, albedo, rho_s = _random_scene(rng)
    model = rf.Model(lobe=lobe, polarization=mode)
    tangent = _unit(rng.normal(size=(len(P), 3)))
    for view in (rf.View(np.array([0.2, -0.8, 0.1])), rf.View(np.array([-0.3, -0.7, -0.2]), np.array([0, 0, 1.0]))):
        prep = rf.prepare(P, lights, view, model)
        sh = rf.shade(prep, n, albedo, rho_s, lobe, tangent)
        # linear in albedo and rho_s
        np.testing.assert_allclose(sh.radiance, albedo * sh.d_albedo + rho_s[:, None] * sh.d_rho_s, rtol=1e-12)
        e = 1e-4
        d2 = rf.shade(prep, n, albedo * (1 + e), rho_s, lobe, derivatives=False).radiance
        tol = 1e-9 * np.abs(sh.radiance).max() / e  # round-off of a difference quotient
        np.testing.assert_allclose((d2 - sh.radiance) / (e * albedo), sh.d_albedo, rtol=1e-7, atol=tol)
        d3 = rf.shade(prep, n, albedo, rho_s + e, lobe, derivatives=False).radiance
        np.testing.assert_allclose((d3 - sh.radiance) / e, sh.d_rho_s, rtol=1e-7, atol=tol)
        # normal: 2 dof in the tangent frame
        t1, t2 = sh.frame
        np.testing.assert_allclose(np.sum(t1 * n, -1), 0, atol=1e-12)
        # texels with a light or the view near the horizon have kinks there: skip those
        l_dots = np.einsum("tlk,tk->tl", prep.to_light, n)
        smooth = (np.abs(l_dots).min(1) > 0.02) & (np.sum(prep.to_view * n, -1) > 0.02)
        h = 1e-6
        for k, tk in enumerate((t1, t2)):
            rp = rf.shade(prep, n + h * tk, albedo, rho_s, lobe, derivatives=False).radiance
            rm = rf.shade(prep, n - h * tk, albedo, rho_s, lobe, derivatives=False).radiance
            fd = (rp - rm) / (2 * h)
            scale = np.abs(sh.radiance).max()
            np.testing.assert_allclose(sh.d_normal[smooth, :, k], fd[smooth], rtol=1e-5, atol=1e-7 * scale)


def test_render_chunks_and_views():
    rng = np.random.default_rng(10)
    P, n, lights, albedo, rho_s = _random_scene(rng, T=101)
    views = [rf.View(np.array([0.2, -0.8, 0.1])), rf.View(np.array([0.0, -0.8, 0.0]), np.array([0, 0, 1.0]))]
    a = rf.render(P, n, albedo, rho_s, lights, views, rf.Model(), derivatives=True)
    b = rf.render(P, n, albedo, rho_s, lights, views, rf.Model(), derivatives=True, chunk=30)
    for x, y in zip(a, b):
        np.testing.assert_allclose(x.radiance, y.radiance, rtol=1e-13)
        np.testing.assert_allclose(x.d_normal, y.d_normal, rtol=1e-13)
    # visibility zeroes a light's contribution
    vis = np.ones((len(P), len(lights.position)))
    vis[:, 0] = 0
    c = rf.render(P, n, albedo, rho_s, lights, views[:1], rf.Model(), visibility=vis)[0]
    d = rf.render(P, n, albedo, rho_s, rf.PointLights(lights.position[1:], lights.intensity[1:], lights.normal[1:],
                                                      lights.axis[1:]), views[:1], rf.Model())[0]
    np.testing.assert_allclose(c.radiance, d.radiance, rtol=1e-12)


def test_directional_lights_and_bad_settings():
    from facelight_addon.base.errors import FaceLightError
    dl = rf.DirectionalLights(np.array([[0.0, -1.0, 0.0]]), np.array([[1.0, 1.0, 1.0]]))
    sh = rf.render(np.zeros((1, 3)), np.array([[0.0, -1.0, 0.0]]), np.full((1, 3), 0.5), np.zeros(1), dl,
                   [rf.View(np.array([0.0, -1.0, 0.0]))], rf.Model())[0]
    f0 = (0.4 / 2.4) ** 2
    np.testing.assert_allclose(sh.radiance, 0.5 / np.pi * (1 - f0), rtol=1e-12)
    for bad in (dict(polarization="stokes"), dict(ior=0.9), dict(separation_fresnel="s")):
        with pytest.raises(FaceLightError):
            rf.Model(**bad)
    with pytest.raises(FaceLightError):
        rf.make_lobe("phong", 0.4)


# --- the synthetic capture's pixels -------------------------------------------------------------
def _sample_map(img, uv):
    from scipy.ndimage import map_coordinates
    H, W = img.shape[:2]
    x, y = uv[:, 0] * W - 0.5, (1.0 - uv[:, 1]) * H - 0.5  # row 0 = top = v near 1; texel centres
    img = img[..., None] if img.ndim == 2 else img
    return np.stack([map_coordinates(img[..., c], [y, x], order=1, mode="nearest") for c in range(img.shape[2])], -1)


@pytest.fixture(scope="module")
def sample_scene(tmp_path_factory):
    if not (SAMPLE / "capture.json").exists():
        pytest.skip(f"the sample synthetic capture ({SAMPLE}) is not available: make sample")
    from facelight_addon.geometry.raycast import RayCaster
    from facelight_addon.io import exr
    from facelight_addon.io.capture import load_capture
    from facelight_addon.io.obj import load_obj
    from facelight_addon.lights.model import load_lights
    root = tmp_path_factory.mktemp("sample")
    frame = "pair06"  # front-right bars (lights the face; visible leak in the cross-polarized view)
    for rel in ["capture.json", "gt/lights.json", "gt/diffuse.exr", "gt/specular.exr", "gt/normal.exr",
                "geometry/face.obj", f"frames/{frame}/cam00.exr", f"frames/{frame}/cam01.exr"]:
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(SAMPLE / rel, root / rel)
    cap = load_capture(SAMPLE)  # reads capture.json and image headers only; pixels come from the copies
    mesh = load_obj(root / "geometry/face.obj")
    maps = {k: exr.read_exr(root / f"gt/{k}.exr", dtype=np.float64) for k in ("diffuse", "specular", "normal")}
    params = cap.ground_truth["params"]
    return dict(cap=cap, root=root, mesh=mesh, rc=RayCaster(mesh), lights=load_lights(root / "gt/lights.json"),
                maps=maps, frame=frame, roughness=params["roughness"], ior=params["ior"])


def _model_vs_photo(scene, cam_name, models):
    """Photo and model radiance (sum of RGB) at convex, unshadowed face pixels of one view.

    Pixels: the camera ray hits the mesh away from silhouettes (5 x 5 neighbourhood hit, cos_o >
    0.35), 48 hemisphere rays from the hit find no mesh within 0.3 m (convex: no interreflection),
    all the pair's point lights are above the horizon and unoccluded. The model is evaluated at
    the pixel centre with the ground-truth maps at the hit's UV (bilinear, as Cycles samples them).
    """
    from scipy.ndimage import binary_erosion

    from facelight_addon.io import exr
    cap, mesh, rc = scene["cap"], scene["mesh"], scene["rc"]
    cam = cap.camera(cam_name)
    frame = cap.frame(scene["frame"])
    lights = rf.PointLights.from_lights(scene["lights"], frame.lights_on, {b.name: b.polarizer_axis for b in cap.bars})
    grid = cam.pixel_grid().reshape(-1, 2)
    o, d = cam.rays(grid)
    hit = rc.intersect(o, d)
    fn = mesh.face_normals()[np.where(hit.hit, hit.triangle, 0)]
    fn = np.where((np.sum(fn * d, -1) < 0)[:, None], fn, -fn)
    ok = hit.hit & (-np.sum(fn * d, -1) > 0.35)
    ok &= binary_erosion(hit.hit.reshape(cam.height, cam.width), np.ones((5, 5))).ravel()
    idx = np.flatnonzero(ok)
    X = hit.points(mesh)[idx]
    Q = rc.offset_points(X, fn[idx])
    rng = np.random.default_rng(0)
    dirs = _unit(rng.standard_normal((48, 3)))
    D = np.broadcast_to(dirs, (len(idx), 48, 3))
    D = np.where((D @ fn[idx][:, :, None]) < 0, -D, D)
    convex = ~rc.occluded(np.broadcast_to(Q[:, None], D.shape), D, tfar=0.3).any(1)
    to_l = lights.position[None] - Q[:, None]
    dist = np.linalg.norm(to_l, axis=-1)
    lit = ~rc.occluded(np.broadcast_to(Q[:, None], to_l.shape), to_l, tfar=dist - rc.epsilon).any(1)
    lit &= (np.einsum("tlk,tk->tl", to_l, fn[idx]) > 0).all(1)
    keep = convex & lit
    idx, X = idx[keep], X[keep]
    bary = np.stack([1 - hit.u[idx] - hit.v[idx], hit.u[idx], hit.v[idx]], -1)
    uv = np.einsum("nk,nkj->nj", bary, mesh.uvs[mesh.face_uvs[hit.triangle[idx]]])
    albedo = _sample_map(scene["maps"]["diffuse"], uv)
    rho_s = _sample_map(scene["maps"]["specular"], uv)[:, 0]
    normal = _unit(_sample_map(scene["maps"]["normal"], uv))
    photo = exr.read_exr(scene["root"] / frame.images[cam_name], dtype=np.float64).reshape(-1, 3)[idx].sum(1)
    out = {}
    for name, model in models.items():
        sh = rf.render(X, normal, albedo, rho_s, lights, [rf.View.from_camera(cam)], model)[0]
        out[name] = ((albedo * sh.d_albedo).sum(1), (rho_s[:, None] * sh.d_rho_s).sum(1))
    return photo, out


def _agreement(photo, diffuse, specular):
    """Ratio of sums photo/model with its standard error (pixel-bootstrap-free: from the spread of
    per-pixel ratios), and the least-squares split photo ~ a diffuse + b specular."""
    model = diffuse + specular
    ratio = photo.sum() / model.sum()
    w = model / model.sum()
    se = np.sqrt(np.sum(w * w * (photo / model - ratio) ** 2))
    A = np.stack([diffuse, specular], 1) / model[:, None]
    coef, *_ = np.linalg.lstsq(A, photo / model, rcond=None)
    res = photo / model - A @ coef
    cov = np.linalg.pinv(A.T @ A) * np.mean(res ** 2)
    rms = float(np.sqrt(np.mean((photo / model - 1) ** 2)))  # per-pixel relative error (noise)
    return ratio, se, coef, np.sqrt(np.diag(cov)), float(np.mean(specular / model)), rms


@pytest.mark.slow
def test_forward_model_reproduces_the_synthetic_photos(sample_scene):
    """The ground truth maps under the GT point lights reproduce the Cycles photos of the sample
    capture (16 spp: ~37 % noise per pixel in pair frames): ratio photo/model within 2 %."""
    s = sample_scene
    lobe = rf.make_lobe("ggx", s["roughness"])
    models = {m: rf.Model(lobe=lobe, ior=s["ior"], polarization=m) for m in ("mueller", "separation")}
    report = {}
    for cam in ("cam00", "cam01"):  # unpolarized stereo camera, cross-polarized centre camera
        photo, res = _model_vs_photo(s, cam, models)
        assert len(photo) > 5000
        for name, (dif, spec) in res.items():
            report[cam, name] = _agreement(photo, dif, spec)
        ratio, se, coef, coef_se, share, _ = report[cam, "mueller"]
        print(f"\n{cam} {s['frame']}: {len(photo)} px, mueller photo/model {ratio:.4f} +- {se:.4f}, "
              f"split diffuse {coef[0]:.4f} +- {coef_se[0]:.4f} specular {coef[1]:.3f} +- {coef_se[1]:.3f} "
              f"(specular share {share:.3f}), per-pixel relative RMS {report[cam, 'mueller'][5]:.3f}; "
              f"separation photo/model {report[cam, 'separation'][0]:.4f} "
              f"(specular share {report[cam, 'separation'][4]:.3f})")
        assert abs(ratio - 1) < 0.02
        assert abs(ratio - 1) < 4 * se + 0.005
        assert abs(coef[0] - 1) < 0.02
        assert abs(coef[1] - 1) < max(0.25, 4 * coef_se[1])
        # a few hundred pixels: the mean ratio is 1 within the noise
        sub = np.random.default_rng(1).choice(len(photo), 400, replace=False)
        r400 = _agreement(photo[sub], res["mueller"][0][sub], res["mueller"][1][sub])
        print(f"  400 random pixels: {r400[0]:.4f} +- {r400[1]:.4f}")
        assert abs(r400[0] - 1) < max(0.05, 3 * r400[1])
    # the unpolarized view: both models agree there (same unpolarized-vs-polarized Fresnel up to
    # the gain ratio); the cross-polarized view: separation misses the leak, mueller does not
    sep = report["cam01", "separation"]
    mue = report["cam01", "mueller"]
    assert mue[4] > 0.01  # the leak is a visible share of the cross-polarized photo
    assert sep[0] - 1 > mue[0] - 1 + 0.5 * mue[4]


def test_p_curve_is_the_closer_separation_fresnel_on_the_rig():
    """Why the separation model's unfiltered views take the p-polarized curve by default (the
    paper's Riviere et al. baseline, against physics.md's "ordinary (unpolarized) Fresnel"): with
    the bars' light polarized along their horizontal width and the cameras near the bars' plane,
    the plane of incidence is near horizontal, the light mostly p-polarized, and the true Mueller
    gain s0 lies far closer to R_p than to (R_s + R_p) / 2. Weighted by where specular light
    reaches the cameras (GGX lobe x irradiance) over a face-sized cap, on the synthetic rig."""
    from facelight_addon.synth import IOR, ROUGHNESS
    from facelight_addon.synth.presets import get_preset
    from facelight_addon.synth.rig import make_rig

    rig = make_rig(get_preset("sample"), 0)
    rng = np.random.default_rng(11)
    # face-sized cap (radius 9 cm) looking at -Y, normals outward
    d = rng.normal(size=(3000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[d[:, 1] < -0.3]
    P, n = 0.09 * d, d
    pts = np.concatenate([b.points() for b in rig.bars])
    axis = np.concatenate([np.repeat(b.width_axis[None], len(b.points()), 0) for b in rig.bars])
    bar_n = np.concatenate([np.repeat(b.normal[None], len(b.points()), 0) for b in rig.bars])
    lobe = rf.make_lobe("ggx", ROUGHNESS)
    err = {"p": 0.0, "unpolarized": 0.0}
    bias = dict(err)
    ref = total = 0.0
    plain = [c for c in rig.cameras if not c.cross_polarized]
    assert len(plain) == 8
    for cam in plain:
        to_l = pts[None] - P[:, None]
        dist = np.linalg.norm(to_l, axis=-1)
        l = to_l / dist[..., None]
        v = cam.center[None] - P
        v = np.broadcast_to((v / np.linalg.norm(v, axis=1, keepdims=True))[:, None], l.shape)
        h = l + v
        h /= np.linalg.norm(h, axis=-1, keepdims=True)
        ci, co, ch = (np.einsum("tli,ti->tl", a, n) for a in (l, v, h))
        E = np.maximum(-np.einsum("tli,li->tl", l, bar_n), 0.0) / dist ** 2
        w = E * lobe.projected(np.clip(ch, 0, 1), np.clip(ci, 0, 1), np.clip(co, 0, 1))[0] * ((ci > 0) & (co > 0))
        g = pol.specular_gains_closed(l, v, np.broadcast_to(axis[None], l.shape), None, eta=IOR).free
        cos_d = np.clip(np.einsum("tli,tli->tl", h, l), 0.0, 1.0)
        curves = {"unpolarized": pol.fresnel_unpolarized(cos_d, IOR), "p": pol.fresnel_amplitudes(cos_d, IOR)[1] ** 2}
        for k, F in curves.items():
            err[k] += float((w * (F - g) ** 2).sum())
            bias[k] += float((w * (F - g)).sum())
        ref += float((w * g * g).sum())
        total += float((w * g).sum())
    rel = {k: np.sqrt(e / ref) for k, e in err.items()}
    rel_bias = {k: b / total for k, b in bias.items()}
    print(f"weighted relative error: p {100 * rel['p']:.1f} % (bias {100 * rel_bias['p']:+.1f} %), "
          f"unpolarized {100 * rel['unpolarized']:.1f} % (bias {100 * rel_bias['unpolarized']:+.1f} %)")
    assert rel["p"] < 0.6 * rel["unpolarized"]
    assert rel_bias["unpolarized"] > 0.3  # (R_s + R_p) / 2 far above the mostly p-polarized gain
    assert abs(rel_bias["p"]) < rel_bias["unpolarized"]
