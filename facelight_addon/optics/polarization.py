"""Polarized specular reflection: Stokes vectors, Mueller matrices, and the Jones closed form.

Conventions (stated once, Mitsuba 3 style; physics.md "Stokes vectors and Mueller matrices"):
- A Stokes vector s = (s0, s1, s2, s3) is expressed in a frame attached to the propagation
  direction d: a unit x axis perpendicular to d and y = d x x. s1 = +1 is linear polarization
  along x, s2 = +1 along (x + y)/sqrt2, s3 = +1 right circular. Angles of axes are measured
  counter-clockwise about d (right-hand rule about the direction of travel), from x.
- Matrices act on column Stokes vectors and compose right to left: M2 @ M1 @ s. Every function
  is vectorized: leading dimensions broadcast, matrices are (..., 4, 4), vectors (..., 3).
- `rotator(theta)` re-expresses a Stokes vector in a frame whose x axis is the old x rotated by
  theta about d; `linear_polarizer(theta)` has its transmission axis at theta from x.
- `fresnel_reflection_mueller(cos_i, eta)` is written in the s/p frames of the plane of
  incidence: x = e_s (normal to the plane of incidence, shared by both beams), so
  y_in = e_p,in = d_in x e_s and y_out = e_p,out = d_out x e_s. eta = n2 / n1 (skin ~1.4).
- Reflection geometry: `to_light` l and `to_view` v point away from the surface; specular
  reflection happens on the microfacet whose normal is the half vector h = (l + v)/|l + v|, so
  cos_i = h . l; the incident beam travels along d_in = -l, the reflected one along d_out = v.

The paper's model (Xu et al. 2022, section 5): the bars emit light linearly polarized along their
polarizer axis, s = (1, 1, 0, 0) in a frame with x on that axis; s' = M1 s after the specular
reflection gives the Fresnel gain s0 of the specular lobe (diffuse scaled by 1 - s0); a
cross-polarized camera adds its analyzer, s' = M2 M1 s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "linear_polarizer", "rotator", "fresnel_amplitudes", "fresnel_reflection_mueller", "stokes_basis",
    "rotation_angle", "rotate_stokes_basis", "polarized_light", "SpecularGains", "specular_gains",
    "specular_gains_jones", "fresnel_unpolarized", "analyzer_axis_world", "ideal_analyzer_diffuse",
    "specular_gains_closed",
]

#: Fraction of unpolarized (depolarized diffuse) light an ideal linear analyzer passes.
ideal_analyzer_diffuse = 0.5


def _dot(a, b):
    return np.sum(a * b, axis=-1)


def _normalize(a, eps=1e-300):
    n = np.linalg.norm(a, axis=-1, keepdims=True)
    return a / np.maximum(n, eps)


# --- optical elements -----------------------------------------------------------------------
def linear_polarizer(theta) -> np.ndarray:
    """Ideal linear polarizer, transmission axis at angle theta (rad) from the frame's x axis."""
    theta = np.asarray(theta, dtype=np.float64)
    c, s = np.cos(2 * theta), np.sin(2 * theta)
    z, one = np.zeros_like(c), np.ones_like(c)
    m = np.stack([
        np.stack([one, c, s, z], -1), np.stack([c, c * c, c * s, z], -1),
        np.stack([s, c * s, s * s, z], -1), np.stack([z, z, z, z], -1),
    ], -2)
    return 0.5 * m


def rotator(theta) -> np.ndarray:
    """Change of reference frame: the new x axis is the old one rotated by theta about d."""
    theta = np.asarray(theta, dtype=np.float64)
    c, s = np.cos(2 * theta), np.sin(2 * theta)
    z, one = np.zeros_like(c), np.ones_like(c)
    return np.stack([
        np.stack([one, z, z, z], -1), np.stack([z, c, s, z], -1),
        np.stack([z, -s, c, z], -1), np.stack([z, z, z, one], -1),
    ], -2)


def fresnel_amplitudes(cos_i, eta):
    """Fresnel amplitude coefficients (a_s, a_p) for reflection, physics.md signs
    (a_s = (ci - eta ct)/(ci + eta ct), a_p = (eta ci - ct)/(eta ci + ct)); complex under total
    internal reflection (eta < 1 beyond the critical angle)."""
    ci = np.clip(np.asarray(cos_i, dtype=np.float64), 0.0, 1.0)
    eta = np.asarray(eta, dtype=np.float64)
    # cos^2 t = 1 - (1 - ci^2)/eta^2, written so that eta = 1 gives ct = ci exactly (no rounding)
    cos2_t = (eta * eta - 1.0 + ci * ci) / (eta * eta)
    if np.any(cos2_t < 0.0):
        ct = np.sqrt(np.asarray(cos2_t, dtype=np.complex128))
    else:
        ct = np.sqrt(cos2_t)
    ct = np.where(eta == 1.0, ci, ct)  # ci^2 may underflow: no interface means ct = ci
    # the denominators vanish only at grazing incidence with ct = 0 (eta = 1, or the critical
    # angle): there the limit is -1 (total reflection at grazing), except eta = 1 (no interface: 0)
    den_s, den_p = ci + eta * ct, eta * ci + ct
    graze = np.where(eta == 1.0, 0.0, -1.0)
    ok_s, ok_p = den_s != 0, den_p != 0
    a_s = np.where(ok_s, (ci - eta * ct) / np.where(ok_s, den_s, 1.0), graze)
    a_p = np.where(ok_p, (eta * ci - ct) / np.where(ok_p, den_p, 1.0), graze)
    return a_s, a_p


def fresnel_reflection_mueller(cos_i, eta) -> np.ndarray:
    """Mueller matrix of dielectric reflection in the s/p frames (x = e_s on both sides).

    M = [[A, B, 0, 0], [B, A, 0, 0], [0, 0, C cos d, -C sin d], [0, 0, C sin d, C cos d]] with
    A = (r_s + r_p)/2, B = (r_s - r_p)/2 and C e^{i d} = a_s conj(a_p) (d = pi below Brewster's
    angle, 0 above, for real eta).
    """
    a_s, a_p = fresnel_amplitudes(cos_i, eta)
    r_s, r_p = np.abs(a_s) ** 2, np.abs(a_p) ** 2
    A, B = 0.5 * (r_s + r_p), 0.5 * (r_s - r_p)
    cross = a_s * np.conj(a_p)
    Cc, Cs = np.real(cross), np.imag(cross)
    z = np.zeros_like(A)
    return np.stack([
        np.stack([A, B, z, z], -1), np.stack([B, A, z, z], -1),
        np.stack([z, z, Cc, -Cs], -1), np.stack([z, z, Cs, Cc], -1),
    ], -2)


def fresnel_unpolarized(cos_i, eta) -> np.ndarray:
    """Ordinary (unpolarized) dielectric Fresnel reflectance (r_s + r_p)/2 = M[0, 0]."""
    a_s, a_p = fresnel_amplitudes(cos_i, eta)
    return 0.5 * (np.abs(a_s) ** 2 + np.abs(a_p) ** 2)


# --- Stokes frames ----------------------------------------------------------------------------
def stokes_basis(d) -> np.ndarray:
    """A canonical x axis (unit, perpendicular to d) for a beam travelling along d."""
    d = _normalize(np.asarray(d, dtype=np.float64))
    helper = np.where(np.abs(d[..., 2:3]) < 0.9, np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    return _normalize(np.cross(helper, d))


def rotation_angle(d, x_from, x_to) -> np.ndarray:
    """Signed angle (rad) about d taking x_from to x_to (both projected perpendicular to d)."""
    d = _normalize(np.asarray(d, dtype=np.float64))
    a = _normalize(x_from - d * _dot(x_from, d)[..., None])
    b = _normalize(x_to - d * _dot(x_to, d)[..., None])
    return np.arctan2(_dot(d, np.cross(a, b)), _dot(a, b))


def rotate_stokes_basis(d, x_from, x_to) -> np.ndarray:
    """Mueller rotator re-expressing a Stokes vector of a beam along d from frame x_from to x_to."""
    return rotator(rotation_angle(d, x_from, x_to))


def polarized_light(shape=()) -> np.ndarray:
    """Unit-intensity light linearly polarized along its frame's x axis: s = (1, 1, 0, 0)."""
    return np.broadcast_to(np.array([1.0, 1.0, 0.0, 0.0]), tuple(shape) + (4,)).copy()


def analyzer_axis_world(world_to_camera: np.ndarray, angle_deg: float) -> np.ndarray:
    """World direction of a camera polarizer's transmission axis: `angle_deg` from image +x,
    counter-clockwise as the image is viewed (towards image -y, i.e. up). OpenCV camera axes."""
    a = np.deg2rad(angle_deg)
    R = np.asarray(world_to_camera, dtype=np.float64)[:3, :3]
    return R.T @ np.array([np.cos(a), -np.sin(a), 0.0])


# --- the specular Fresnel gains -------------------------------------------------------------
@dataclass
class SpecularGains:
    """Per-sample Fresnel gains of the specular lobe (all (...,) arrays).

    unpolarized: ordinary Fresnel F(h . l) (unpolarized light, no analyzer);
    free: s0 of M1 s for light polarized along the light's axis, no analyzer;
    analyzed: s0 of M2 M1 s through the camera's analyzer (None when no analyzer was given).
    """

    unpolarized: np.ndarray
    free: np.ndarray
    analyzed: np.ndarray | None
    cos_i: np.ndarray


def _sp_frame(to_light, to_view):
    l = _normalize(np.asarray(to_light, dtype=np.float64))
    v = _normalize(np.asarray(to_view, dtype=np.float64))
    h = _normalize(l + v)
    cos_i = np.clip(_dot(h, l), 0.0, 1.0)
    e_s = np.cross(l, v)
    n_s = np.linalg.norm(e_s, axis=-1, keepdims=True)
    # back-scattering (l // v): the plane of incidence is undefined, any e_s is as good
    e_s = np.where(n_s > 1e-12, e_s / np.maximum(n_s, 1e-300), stokes_basis(-l))
    d_in, d_out = -l, v
    return l, v, h, cos_i, e_s, d_in, d_out


def specular_gains(to_light, to_view, light_axis, analyzer_axis=None, eta=1.4, normal=None) -> SpecularGains:
    """Fresnel gains of specular reflection of polarized light, by the Mueller chain.

    light -> (rotate light frame into s/p) -> M_fresnel -> (rotate s/p into the analyzer frame)
    -> linear polarizer along the analyzer (x of that frame). `light_axis` and `analyzer_axis`
    are world vectors (projected perpendicular to their beams). With `normal`, samples whose
    light or view is below the macro-surface get zero gains.
    """
    l, v, h, cos_i, e_s, d_in, d_out = _sp_frame(to_light, to_view)
    M = fresnel_reflection_mueller(cos_i, eta)
    a_l = np.broadcast_to(np.asarray(light_axis, dtype=np.float64), l.shape)
    s_light = polarized_light(l.shape[:-1])
    to_sp = rotate_stokes_basis(d_in, a_l, e_s)
    s_out = np.einsum("...ij,...jk,...k->...i", M, to_sp, s_light)
    free = s_out[..., 0]
    analyzed = None
    if analyzer_axis is not None:
        a_c = np.broadcast_to(np.asarray(analyzer_axis, dtype=np.float64), v.shape)
        to_an = rotate_stokes_basis(d_out, e_s, a_c)
        pol = linear_polarizer(np.zeros(v.shape[:-1]))
        analyzed = np.einsum("...ij,...jk,...k->...i", pol, to_an, s_out)[..., 0]
    unpol = M[..., 0, 0]
    if normal is not None:
        n = np.asarray(normal, dtype=np.float64)
        ok = (_dot(n, l) > 0) & (_dot(n, v) > 0)
        unpol, free = np.where(ok, unpol, 0.0), np.where(ok, free, 0.0)
        analyzed = None if analyzed is None else np.where(ok, analyzed, 0.0)
    return SpecularGains(unpolarized=unpol, free=free, analyzed=analyzed, cos_i=cos_i)


def specular_gains_jones(to_light, to_view, light_axis, analyzer_axis=None, eta=1.4):
    """Independent check of `specular_gains` by Jones calculus (fully polarized light):

    free = a_s^2 (a_L . e_s)^2 + a_p^2 (a_L . e_p,in)^2,
    analyzed = [a_s (a_L . e_s)(a_C . e_s) + a_p (a_L . e_p,in)(a_C . e_p,out)]^2,
    with e_p,in = d_in x e_s, e_p,out = d_out x e_s and a_L, a_C unit and perpendicular to their beams.
    Returns (free, analyzed or None). Real eta only.
    """
    l, v, h, cos_i, e_s, d_in, d_out = _sp_frame(to_light, to_view)
    a_s, a_p = fresnel_amplitudes(cos_i, eta)
    e_pin, e_pout = np.cross(d_in, e_s), np.cross(d_out, e_s)
    a_l = np.broadcast_to(np.asarray(light_axis, dtype=np.float64), l.shape)
    a_l = _normalize(a_l - d_in * _dot(a_l, d_in)[..., None])
    ls, lp = _dot(a_l, e_s), _dot(a_l, e_pin)
    free = a_s ** 2 * ls ** 2 + a_p ** 2 * lp ** 2
    if analyzer_axis is None:
        return free, None
    a_c = np.broadcast_to(np.asarray(analyzer_axis, dtype=np.float64), v.shape)
    a_c = _normalize(a_c - d_out * _dot(a_c, d_out)[..., None])
    analyzed = (a_s * ls * _dot(a_c, e_s) + a_p * lp * _dot(a_c, e_pout)) ** 2
    return free, analyzed


def _unit_perp(a, d):
    """`a` projected perpendicular to the unit direction d and normalized (0 where a // d)."""
    a = np.broadcast_to(np.asarray(a, dtype=np.float64), d.shape)
    a = a - d * _dot(a, d)[..., None]
    n = np.linalg.norm(a, axis=-1, keepdims=True)
    return np.where(n > 1e-12, a / np.maximum(n, 1e-300), 0.0)


def specular_gains_closed(to_light, to_view, light_axis=None, analyzer_axis=None, eta=1.4) -> SpecularGains:
    """The Mueller chain of `specular_gains`, multiplied out by hand (no 4 x 4 arrays): the same
    numbers for large batches (texels x lights x views), and unpolarized light when
    `light_axis` is None (s = (1, 0, 0, 0)).

    With theta the angle (about d_in) from the light's axis to e_s and phi the angle (about d_out)
    from e_s to the analyzer axis: R(theta) (1, 1, 0, 0) = (1, cos 2theta, -sin 2theta, 0), so
    s' = M1 R s = (A + B c, B + A c, -C cos(delta) s, -C sin(delta) s) with c, s = cos, sin 2theta,
    and the analyzer (a polarizer at 0 after R(phi)) passes (s'0 + cos 2phi s'1 + sin 2phi s'2)/2.
    Degenerate axes (along their beam) act as unpolarized light / no preferred analyzer angle.
    """
    l, v, h, cos_i, e_s, d_in, d_out = _sp_frame(to_light, to_view)
    a_s, a_p = fresnel_amplitudes(cos_i, eta)
    r_s, r_p = np.abs(a_s) ** 2, np.abs(a_p) ** 2
    A, B = 0.5 * (r_s + r_p), 0.5 * (r_s - r_p)
    Cc = np.real(a_s * np.conj(a_p))
    if light_axis is None:
        s0, s1, s2 = A, B, np.zeros_like(A)
    else:
        a = _unit_perp(light_axis, d_in)
        ct, st = _dot(a, e_s), _dot(d_in, np.cross(a, e_s))
        c2, s2t = ct * ct - st * st, 2.0 * st * ct
        s0, s1, s2 = A + B * c2, B + A * c2, -Cc * s2t
    analyzed = None
    if analyzer_axis is not None:
        c = _unit_perp(analyzer_axis, d_out)
        cp, sp = _dot(e_s, c), _dot(d_out, np.cross(e_s, c))
        analyzed = 0.5 * (s0 + (cp * cp - sp * sp) * s1 + 2.0 * sp * cp * s2)
    return SpecularGains(unpolarized=A, free=s0, analyzed=analyzed, cos_i=cos_i)
