"""Polarization-aware composition of the photos from Cycles's unpolarized component renders.

Cycles cannot polarize, so per camera it renders (per LED-bar pair, through light groups):
D_k = the diffuse component (Principled with Specular IOR Level 0: Lambert, no layering
attenuation) and S_k = the specular component (black base colour; its closure weighted by
rho_s / specular_scale), which carries the ordinary unpolarized Fresnel F(h . l) of IOR 1.4.
With the bars' light polarized along their width axis (Stokes (1, 1, 0, 0)), the photo of pair k is

  unpolarized camera:      I_k = D_k * f_k + specular_scale * S_k * r_k
  cross-polarized camera:  I_k = 0.5 * D_k * f_k + specular_scale * S_k * x_k

per pixel, where (Mueller model, paper section 5; gains from facelight_addon.optics.polarization):
  f_k = sum_q w_q (1 - s0_free(q)) / sum_q w_q            diffuse modulation 1 - s0,
  r_k = sum_q g_q s0_free(q) / sum_q g_q F(q)             polarized / unpolarized Fresnel,
  x_k = sum_q g_q s0_analyzed(q) / sum_q g_q F(q)         leak through the analyzer,
over points q along the pair's bars, with w_q = cos_surface cos_bar / d^2 (irradiance weight)
and g_q = w_q D(n . h) G2 / (4 cos_i cos_o) (the GGX lobe without Fresnel, Principled's own:
tests/test_cycles_units.py). Geometry per pixel from Cycles's Position and Normal passes
(divided by the pixel coverage alpha); the normal includes the normal map. 0.5 is the part of
depolarized (diffuse) light an ideal linear analyzer passes. all_on = sum over pairs.

Approximations (docs/synthetic-captures.md): visibility of individual points along a bar is not
known (the ratio is the one of the unshadowed bar); interreflected light gets the ratio of the
direct geometry; pixels on silhouettes mix geometry.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.camera import Camera
from ..optics.polarization import analyzer_axis_world, ideal_analyzer_diffuse
from .rig import Bar


@dataclass
class PixelGeometry:
    position: np.ndarray  # (N, 3) world positions of the covered pixels
    normal: np.ndarray  # (N, 3) unit shading normals
    to_view: np.ndarray  # (N, 3) unit, towards the camera
    index: np.ndarray  # flat pixel indices of the N pixels


def pixel_geometry(cam: Camera, position: np.ndarray, normal: np.ndarray, alpha: np.ndarray,
                   min_alpha: float = 1e-3) -> PixelGeometry:
    """Per-pixel geometry of the covered pixels from Cycles's passes (coverage-weighted means)."""
    idx = np.flatnonzero(alpha.ravel() > min_alpha)
    a = alpha.ravel()[idx][:, None].astype(np.float64)
    P = position.reshape(-1, 3)[idx].astype(np.float64) / a
    n = normal.reshape(-1, 3)[idx].astype(np.float64)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    v = cam.center - P
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return PixelGeometry(P, n, v, idx)


@dataclass
class PairFactors:
    diffuse: np.ndarray  # f_k (N,)
    specular_free: np.ndarray  # r_k (N,)
    specular_analyzed: np.ndarray | None  # x_k (N,) or None without analyzer


def _fresnel_amplitudes(ci, eta):
    """a_s, a_p (physics.md signs) for real eta > 1, float arrays; same as polarization's."""
    ct = np.sqrt(np.maximum(1.0 - (1.0 - ci * ci) / (eta * eta), 0.0))
    return (ci - eta * ct) / (ci + eta * ct), (eta * ci - ct) / (eta * ci + ct)


def pair_factors(geom: PixelGeometry, bars: list[Bar], roughness: float, ior: float,
                 analyzer_axis: np.ndarray | None, points_per_bar: int) -> PairFactors:
    """Polarization factors of one pair of bars at every covered pixel (see module docstring).

    The gains use the Jones closed form, identical to the Mueller chain of
    facelight_addon.optics.polarization for fully polarized light (tests/test_polarization.py: 2000
    random geometries; tests/test_synth.py checks this function against specular_gains), written
    component-wise because it runs for every pixel x point x pair.
    """
    P, n, v = geom.position, geom.normal, geom.to_view
    px, py, pz = P.T
    nx, ny, nz = n.T
    vx, vy, vz = v.T
    a2 = (roughness * roughness) ** 2
    cos_o = nx * vx + ny * vy + nz * vz
    cos_oc = np.clip(cos_o, 1e-6, 1.0)
    lam_o = 0.5 * (-1.0 + np.sqrt(1.0 + a2 * (1.0 - cos_oc * cos_oc) / (cos_oc * cos_oc)))
    if analyzer_axis is not None:  # analyzer axis projected perpendicular to each view ray
        a = np.asarray(analyzer_axis, dtype=np.float64)
        d = a[0] * vx + a[1] * vy + a[2] * vz
        cx, cy, cz = a[0] - d * vx, a[1] - d * vy, a[2] - d * vz
        inv = 1.0 / np.maximum(np.sqrt(cx * cx + cy * cy + cz * cz), 1e-12)
        cx, cy, cz = cx * inv, cy * inv, cz * inv
    N = len(P)
    sw, swd, sg_f, sg_free = np.zeros(N), np.zeros(N), np.zeros(N), np.zeros(N)
    sg_an = np.zeros(N) if analyzer_axis is not None else None
    for b in bars:  # loops over the pair's bars and a few points along each: vectorized over pixels
        ax_, ay_, az_ = b.width_axis
        bn = b.normal
        for q in b.grid(points_per_bar):
            lx, ly, lz = q[0] - px, q[1] - py, q[2] - pz
            r2 = lx * lx + ly * ly + lz * lz
            inv = 1.0 / np.sqrt(r2)
            lx, ly, lz = lx * inv, ly * inv, lz * inv
            cos_bar = np.maximum(-(lx * bn[0] + ly * bn[1] + lz * bn[2]), 0.0)
            cos_i = nx * lx + ny * ly + nz * lz
            hx, hy, hz = lx + vx, ly + vy, lz + vz
            inv = 1.0 / np.maximum(np.sqrt(hx * hx + hy * hy + hz * hz), 1e-12)
            hx, hy, hz = hx * inv, hy * inv, hz * inv
            # GGX lobe without Fresnel: D G2 / (4 cos_i cos_o) * cos_i (height-correlated Smith)
            cos_h = nx * hx + ny * hy + nz * hz
            D = a2 / (np.pi * (cos_h * cos_h * (a2 - 1.0) + 1.0) ** 2)
            cic = np.clip(cos_i, 1e-6, 1.0)
            lam_i = 0.5 * (-1.0 + np.sqrt(1.0 + a2 * (1.0 - cic * cic) / (cic * cic)))
            ok = (cos_i > 0) & (cos_o > 0)
            w = np.where(ok, cos_i, 0.0) * cos_bar / r2
            g = np.where(ok, D / ((1.0 + lam_i + lam_o) * 4.0 * cos_oc), 0.0) * cos_bar / r2
            # Jones: e_s = l x v / |l x v|, e_p,in = -l x e_s, e_p,out = v x e_s
            ci = np.clip(lx * hx + ly * hy + lz * hz, 0.0, 1.0)
            a_s, a_p = _fresnel_amplitudes(ci, ior)
            sx, sy, sz = ly * vz - lz * vy, lz * vx - lx * vz, lx * vy - ly * vx
            ns = np.sqrt(sx * sx + sy * sy + sz * sz)
            inv = 1.0 / np.maximum(ns, 1e-12)
            sx, sy, sz = sx * inv, sy * inv, sz * inv
            pix, piy, piz = -(ly * sz - lz * sy), -(lz * sx - lx * sz), -(lx * sy - ly * sx)
            # light polarizer axis projected perpendicular to the beam (the beam runs along -l)
            d = ax_ * lx + ay_ * ly + az_ * lz
            alx, aly, alz = ax_ - d * lx, ay_ - d * ly, az_ - d * lz
            inv = 1.0 / np.maximum(np.sqrt(alx * alx + aly * aly + alz * alz), 1e-12)
            ls = (alx * sx + aly * sy + alz * sz) * inv
            lp = (alx * pix + aly * piy + alz * piz) * inv
            F = 0.5 * (a_s * a_s + a_p * a_p)
            s0_free = a_s * a_s * ls * ls + a_p * a_p * lp * lp
            sw += w
            swd += w * (1.0 - s0_free)
            sg_f += g * F
            sg_free += g * s0_free
            if sg_an is not None:
                pox, poy, poz = vy * sz - vz * sy, vz * sx - vx * sz, vx * sy - vy * sx
                amp = a_s * ls * (cx * sx + cy * sy + cz * sz) + a_p * lp * (cx * pox + cy * poy + cz * poz)
                sg_an += g * amp * amp
    f = np.where(sw > 0, swd / np.where(sw > 0, sw, 1.0), 1.0)
    ok = sg_f > 0
    den = np.where(ok, sg_f, 1.0)
    r = np.where(ok, sg_free / den, 1.0)
    x = None if sg_an is None else np.where(ok, sg_an / den, ideal_analyzer_diffuse)
    return PairFactors(f, r, x)


def compose_camera(cam: Camera, diffuse: dict[str, np.ndarray], specular: dict[str, np.ndarray],
                   position: np.ndarray, normal: np.ndarray, alpha: np.ndarray, pair_bars: dict[str, list[Bar]],
                   roughness: float, ior: float, specular_scale: float, points_per_bar: int) -> dict[str, np.ndarray]:
    """Per-pair photos (H, W, 3) of one camera; 'all_on' is their sum."""
    geom = pixel_geometry(cam, position, normal, alpha)
    analyzer = None
    if cam.polarizer_angle_deg is not None:
        analyzer = analyzer_axis_world(cam.world_to_camera, cam.polarizer_angle_deg)
    diffuse_pass = ideal_analyzer_diffuse if analyzer is not None else 1.0
    H, W = alpha.shape
    frames = {}
    total = np.zeros((H * W, 3))
    for name, bars in pair_bars.items():
        fac = pair_factors(geom, bars, roughness, ior, analyzer, points_per_bar)
        spec_gain = fac.specular_free if analyzer is None else fac.specular_analyzed
        D = diffuse[name].reshape(-1, 3).astype(np.float64)
        S = specular[name].reshape(-1, 3).astype(np.float64)
        img = np.zeros((H * W, 3))
        # uncovered pixels (alpha ~ 0) keep whatever Cycles rendered there (nothing)
        img[:] = diffuse_pass * D + specular_scale * S * (ideal_analyzer_diffuse if analyzer is not None else 1.0)
        i = geom.index
        img[i] = diffuse_pass * D[i] * fac.diffuse[:, None] + specular_scale * S[i] * spec_gain[:, None]
        frames[name] = img.reshape(H, W, 3)
        total += img
    frames["all_on"] = total.reshape(H, W, 3)
    return frames
