"""Mueller calculus of polarized specular reflection, pinned at known values and checked against
the independent Jones closed form (physics.md)."""

import numpy as np
import pytest

from facelight_addon.optics import polarization as pol


def test_fresnel_mueller_normal_incidence():
    M = pol.fresnel_reflection_mueller(1.0, 1.5)
    np.testing.assert_allclose(M, 0.04 * np.diag([1.0, 1.0, -1.0, -1.0]), atol=1e-12)


def test_fresnel_mueller_brewster():
    cos_b = np.cos(np.arctan(1.5))
    M = pol.fresnel_reflection_mueller(cos_b, 1.5)
    np.testing.assert_allclose(M[:2, :2], np.full((2, 2), 0.0739645), atol=1e-7)
    np.testing.assert_allclose(M[2:, :], 0.0, atol=1e-12)
    np.testing.assert_allclose(M[:, 2:], 0.0, atol=1e-12)


def test_fresnel_mueller_grazing_is_identity():
    np.testing.assert_allclose(pol.fresnel_reflection_mueller(0.0, 1.5), np.eye(4), atol=1e-12)


def test_fresnel_mueller_vectorized_and_skin_f0():
    cos_i = np.linspace(0.0, 1.0, 7)
    M = pol.fresnel_reflection_mueller(cos_i, 1.4)
    assert M.shape == (7, 4, 4)
    np.testing.assert_allclose(M[-1, 0, 0], ((1.4 - 1) / (1.4 + 1)) ** 2, rtol=1e-12)
    np.testing.assert_allclose(M[..., 0, 0], pol.fresnel_unpolarized(cos_i, 1.4), rtol=1e-12)


def test_polarizer_and_rotator():
    P = pol.linear_polarizer(0.0)
    np.testing.assert_allclose(P @ np.array([1, 1, 0, 0.0]), [1, 1, 0, 0])
    np.testing.assert_allclose(pol.linear_polarizer(np.pi / 2) @ np.array([1, 1, 0, 0.0]), 0, atol=1e-15)
    np.testing.assert_allclose(P @ np.array([1, 0, 0, 0.0]), [0.5, 0.5, 0, 0])  # half of unpolarized
    np.testing.assert_allclose(pol.linear_polarizer(np.pi / 2), 0.5 * np.array(
        [[1, -1, 0, 0], [-1, 1, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0.0]]), atol=1e-15)
    # Malus: light along x through an axis at 30 deg passes cos^2(30 deg)
    np.testing.assert_allclose((pol.linear_polarizer(np.deg2rad(30)) @ np.array([1, 1, 0, 0.0]))[0],
                               np.cos(np.deg2rad(30)) ** 2)
    # a rotator is a rotation of the frame: rotating by theta then -theta is the identity
    np.testing.assert_allclose(pol.rotator(0.3) @ pol.rotator(-0.3), np.eye(4), atol=1e-15)
    # light along the old x seen in a frame rotated by theta has angle -theta
    s = pol.rotator(np.deg2rad(20)) @ np.array([1, 1, 0, 0.0])
    np.testing.assert_allclose(s, [1, np.cos(np.deg2rad(-40)), np.sin(np.deg2rad(-40)), 0], atol=1e-15)


def test_rotation_angle_sign():
    d = np.array([0.0, 0.0, 1.0])
    assert pol.rotation_angle(d, np.array([1.0, 0, 0]), np.array([0, 1.0, 0])) == pytest.approx(np.pi / 2)
    b = pol.stokes_basis(np.array([[0.0, 0, 1], [1.0, 0, 0], [0.3, -0.4, 0.5]]))
    np.testing.assert_allclose(np.linalg.norm(b, axis=-1), 1.0)


def _random_geometry(rng, n):
    def unit(k):
        x = rng.standard_normal((k, 3))
        return x / np.linalg.norm(x, axis=-1, keepdims=True)
    l, v = unit(n), unit(n)
    # keep the reflection physical: l and v on the same side of h, not exactly back-scattering
    keep = np.sum(l * v, axis=-1) > -0.95
    return l[keep], v[keep], unit(keep.sum()), unit(keep.sum())


def test_mueller_matches_jones_over_random_geometries():
    rng = np.random.default_rng(7)
    l, v, a_l, a_c = _random_geometry(rng, 2100)
    assert len(l) >= 2000
    for eta in (1.4, 1.5, 1.33):
        g = pol.specular_gains(l, v, a_l, a_c, eta=eta)
        free_j, an_j = pol.specular_gains_jones(l, v, a_l, a_c, eta=eta)
        np.testing.assert_allclose(g.free, free_j, rtol=1e-9, atol=1e-13)
        np.testing.assert_allclose(g.analyzed, an_j, rtol=1e-9, atol=1e-13)


def test_energy_bounds():
    rng = np.random.default_rng(11)
    l, v, a_l, a_c = _random_geometry(rng, 2000)
    g = pol.specular_gains(l, v, a_l, a_c, eta=1.4)
    a_s, a_p = pol.fresnel_amplitudes(g.cos_i, 1.4)
    upper = np.maximum(a_s ** 2, a_p ** 2)  # fully polarized light: at most the larger of r_s, r_p
    assert np.all(g.free >= -1e-15) and np.all(g.free <= upper + 1e-12)
    assert np.all(g.analyzed >= -1e-15) and np.all(g.analyzed <= g.free + 1e-12)
    # averaged over the light's polarization angle, the gain is the unpolarized Fresnel
    assert np.all(g.free <= 2 * g.unpolarized + 1e-12)


def test_average_over_light_axis_is_unpolarized():
    rng = np.random.default_rng(3)
    l, v, _, _ = _random_geometry(rng, 50)
    base = pol.stokes_basis(-l)
    other = np.cross(-l, base)
    acc = 0
    for ang in np.linspace(0, np.pi, 8, endpoint=False):
        acc = acc + pol.specular_gains(l, v, np.cos(ang) * base + np.sin(ang) * other).free
    np.testing.assert_allclose(acc / 8, pol.fresnel_unpolarized(pol.specular_gains(l, v, base).cos_i, 1.4),
                               rtol=1e-10)


def test_cross_polarized_frontal_is_dark():
    # horizontal light axis, camera on the light's side with a vertical analyzer: at near
    # back-scattering the specular leak of a crossed analyzer vanishes
    l = np.array([[0.0, -1.0, 0.02]])
    v = np.array([[0.02, -1.0, 0.0]])
    l /= np.linalg.norm(l)
    v /= np.linalg.norm(v)
    g = pol.specular_gains(l, v, np.array([1.0, 0, 0]), np.array([0, 0, 1.0]))
    assert g.analyzed[0] < 1e-3 * g.free[0]
    g_par = pol.specular_gains(l, v, np.array([1.0, 0, 0]), np.array([1.0, 0, 0]))
    np.testing.assert_allclose(g_par.analyzed, g.free, rtol=1e-3)


def test_analyzer_axis_world():
    from facelight_addon.geometry.camera import look_at
    w2c = look_at([0, -1, 0], [0, 0, 0])
    np.testing.assert_allclose(pol.analyzer_axis_world(w2c, 90.0), [0, 0, 1], atol=1e-12)  # image up
    np.testing.assert_allclose(pol.analyzer_axis_world(w2c, 0.0), [1, 0, 0], atol=1e-12)  # image right


def test_closed_form_gains_match_the_chain_and_jones():
    """specular_gains_closed (the chain multiplied out, used by reflectance for big batches)."""
    rng = np.random.default_rng(21)
    l, v, a_l, a_c = _random_geometry(rng, 2100)
    for eta in (1.0, 1.33, 1.4, 1.5):
        m = pol.specular_gains(l, v, a_l, a_c, eta=eta)
        c = pol.specular_gains_closed(l, v, a_l, a_c, eta=eta)
        np.testing.assert_allclose(c.free, m.free, rtol=1e-10, atol=1e-14)
        np.testing.assert_allclose(c.analyzed, m.analyzed, rtol=1e-10, atol=1e-14)
        np.testing.assert_allclose(c.unpolarized, m.unpolarized, rtol=1e-12, atol=1e-15)
        free_j, an_j = pol.specular_gains_jones(l, v, a_l, a_c, eta=eta)
        np.testing.assert_allclose(c.analyzed, an_j, rtol=1e-9, atol=1e-13)
    # unpolarized light, s = (1, 0, 0, 0): the chain with an unpolarized Stokes vector
    u = pol.specular_gains_closed(l, v, None, a_c, eta=1.4)
    np.testing.assert_allclose(u.free, pol.fresnel_unpolarized(u.cos_i, 1.4), rtol=1e-12)
    M = pol.fresnel_reflection_mueller(u.cos_i, 1.4)
    l_, v_, h_, ci_, e_s, d_in, d_out = pol._sp_frame(l, v)
    s_out = np.einsum("...ij,...j->...i", M, np.broadcast_to([1.0, 0, 0, 0], M.shape[:-1]))
    an = np.einsum("...ij,...jk,...k->...i", pol.linear_polarizer(np.zeros(len(l))),
                   pol.rotate_stokes_basis(d_out, e_s, a_c), s_out)[..., 0]
    np.testing.assert_allclose(u.analyzed, an, rtol=1e-10, atol=1e-15)


def test_amplitudes_at_eta_one_and_grazing():
    ci = np.array([0.0, 1e-300, 1e-12, 0.5, 1.0])
    a_s, a_p = pol.fresnel_amplitudes(ci, 1.0)
    np.testing.assert_array_equal(a_s, 0.0)  # no interface, no reflection, even at grazing
    np.testing.assert_array_equal(a_p, 0.0)
    a_s, a_p = pol.fresnel_amplitudes(0.0, 1.4)
    assert a_s == -1.0 and a_p == -1.0  # grazing: total reflection
    for eta in (1.0 + 1e-12, 1.0 + 1e-6):
        assert np.all(np.isfinite(pol.fresnel_reflection_mueller(ci, eta)))
        assert np.all(pol.fresnel_unpolarized(ci[1:], eta) < 1e-4 + (ci[1:] < 1e-3))
