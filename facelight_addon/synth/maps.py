"""Ground-truth appearance maps of the procedural head, in its UV space (numpy, seeded).

Maps (FaceLight's output formats, design.md "Maps folder"), all resolution x resolution, row 0 =
top = v near 1:
- diffuse (H, W, 3): linear RGB albedo in skin ranges: base tone with low-frequency blotches and
  redness, freckles, redder lips and cheeks, darker brows and hair (crown and back of the head);
- specular (H, W): specular intensity rho_s, the scale of the dielectric (IOR 1.4) microfacet
  lobe (rho_s = 1: plain dielectric; see docs/synthetic-captures.md); higher on the nose and the
  forehead (T-zone) and on the lips, low in the brows and the hair;
- normal_tangent (H, W, 3): fine detail (pores, forehead and eye-corner wrinkles) as a
  tangent-space normal encoded 0.5 n + 0.5, tangent = +u, bitangent = +v (Blender's Normal Map
  node with the mesh's UV tangents);
- normal (H, W, 3): the same detail normal in world space (T x + B y + N z with the surface's
  analytic frame), encoded as n;
- mask (H, W): 1 on every texel of the UV chart (the whole square: the parametrization covers it).

Detail heights are defined in metres on the surface (texel size from the surface metric), so
the normal detail has the same physical slope at every resolution, up to what the resolution
can hold.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import head


@dataclass
class GroundTruthMaps:
    diffuse: np.ndarray  # (H, W, 3) float32
    specular: np.ndarray  # (H, W) float32
    normal: np.ndarray  # (H, W, 3) world-space unit normal
    normal_tangent: np.ndarray  # (H, W, 3) 0.5 n + 0.5
    mask: np.ndarray  # (H, W)
    position: np.ndarray  # (H, W, 3) world position of each texel (not written; for checks)

    @property
    def resolution(self) -> int:
        return int(self.specular.shape[0])


def _smooth_noise(rng: np.random.Generator, shape, sigma_px: float) -> np.ndarray:
    """Zero-mean, unit-variance Gaussian-filtered white noise (periodic, via FFT)."""
    white = rng.standard_normal(shape)
    fy = np.fft.fftfreq(shape[0])[:, None]
    fx = np.fft.rfftfreq(shape[1])[None, :]
    filt = np.exp(-2.0 * (np.pi * sigma_px) ** 2 * (fx * fx + fy * fy))
    out = np.fft.irfft2(np.fft.rfft2(white) * filt, s=shape)
    out -= out.mean()
    std = out.std()
    return out / std if std > 0 else out


def _smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _blob(x, z, x0, z0, sx, sz):
    return np.exp(-0.5 * (((x - x0) / sx) ** 2 + ((z - z0) / sz) ** 2))


def make_maps(resolution: int, seed: int) -> GroundTruthMaps:
    """All ground-truth maps at `resolution` for `seed` (deterministic)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5EED, resolution]))
    R = resolution
    theta, phi, _, _ = head.texel_params(R)
    P, N, T, B, dphi, dtheta = head.frame(theta, phi)
    # metric size of one texel along u and v (m), for slopes in metres per metre
    du_dphi = (1.0 + head.BETA * np.cos(phi)) / (2.0 * np.pi)
    len_u = np.linalg.norm(dphi, axis=-1) / du_dphi / R  # |dP/du| / R
    len_v = np.linalg.norm(dtheta, axis=-1) * head.THETA_MAX / R
    x, y, z = P[..., 0], P[..., 1], P[..., 2]
    radial = P - head.HEAD_CENTRE
    radial /= np.linalg.norm(radial, axis=-1, keepdims=True)
    front = head.frontness(radial) * _smoothstep(0.3, 0.6, np.hypot(radial[..., 0], radial[..., 1]))

    # --- regions (world coordinates, face centre at the origin) ----------------------------
    px = 2048.0 / R  # noise widths below are in texels of a 2048 map, scaled to this resolution
    hair = _smoothstep(0.070, 0.095, z)  # crown
    hair = np.maximum(hair, _smoothstep(0.02, 0.07, y) * _smoothstep(-0.09, -0.02, z))  # back
    edge = _smooth_noise(rng, (R, R), 40 / px)
    hair = np.clip(hair + 0.25 * edge * hair * (1 - hair), 0, 1)
    brow_shape = _blob(np.abs(x), z, 0.031, 0.027 - 0.10 * (np.abs(x) - 0.031) ** 2 / 0.02, 0.017, 0.0045)
    brow_hairs = np.clip(0.6 + 0.5 * _smooth_noise(rng, (R, R), 1.5 / px), 0, 1)
    brows = np.clip(brow_shape * 1.4, 0, 1) * brow_hairs * front
    lips = _smoothstep(0.55, 0.85, np.maximum(_blob(x, z, 0.0, -0.058, 0.019, 0.0045),
                                              _blob(x, z, 0.0, -0.073, 0.016, 0.0050))) * front
    cheeks = (_blob(np.abs(x), z, 0.045, -0.028, 0.018, 0.018)) * front
    nose = _blob(x, z, 0.0, -0.02, 0.010, 0.025) * front
    forehead = _blob(x, z, 0.0, 0.058, 0.04, 0.018) * front
    eye = _blob(np.abs(x), z, 0.033, 0.009, 0.0085, 0.0050) * front
    iris = _blob(np.abs(x), z, 0.033, 0.009, 0.0035, 0.0035) * front

    # --- diffuse albedo ----------------------------------------------------------------------
    skin = np.array([0.50, 0.33, 0.25])
    blotch = _smooth_noise(rng, (R, R), 60 / px)
    redness = _smooth_noise(rng, (R, R), 25 / px)
    fine = _smooth_noise(rng, (R, R), 3 / px)
    freckle_field = _smooth_noise(rng, (R, R), 4 / px)
    freckles = _smoothstep(2.3, 3.0, freckle_field) * _smoothstep(0.0, 0.5, front)
    tone = 1.0 + 0.08 * blotch[..., None] + 0.03 * fine[..., None]
    red = np.clip(0.35 * cheeks + 0.25 * nose + 0.12 * np.clip(redness, 0, None), 0, 1)[..., None]
    albedo = skin * tone
    albedo = albedo * (1 - red * np.array([0.0, 0.25, 0.22]))
    albedo = albedo * (1 - 0.45 * freckles[..., None] * np.array([0.6, 0.8, 0.9]))
    lip_col = np.array([0.42, 0.14, 0.13]) * (1 + 0.05 * fine[..., None])
    albedo = albedo * (1 - lips[..., None]) + lip_col * lips[..., None]
    brow_col = np.array([0.10, 0.065, 0.045])
    albedo = albedo * (1 - brows[..., None]) + brow_col * brows[..., None]
    hair_col = np.array([0.09, 0.060, 0.042]) * (1 + 0.15 * fine[..., None])
    albedo = albedo * (1 - hair[..., None]) + hair_col * hair[..., None]
    sclera = np.array([0.62, 0.58, 0.55])
    iris_col = np.array([0.10, 0.07, 0.05])
    eye_w = _smoothstep(0.5, 0.8, eye)[..., None]
    albedo = albedo * (1 - eye_w) + sclera * eye_w
    iris_w = _smoothstep(0.5, 0.8, iris)[..., None]
    albedo = albedo * (1 - iris_w) + iris_col * iris_w
    albedo = np.clip(albedo, 0.02, 0.90)

    # --- specular intensity --------------------------------------------------------------------
    spec = 0.85 + 0.40 * np.clip(nose * 1.4, 0, 1) + 0.30 * forehead + 0.15 * lips - 0.15 * cheeks
    spec = spec * (1 + 0.10 * blotch + 0.08 * fine)
    spec = spec * (1 - 0.6 * np.maximum(hair, brows)) + 0.9 * _smoothstep(0.5, 0.8, eye)
    spec = np.clip(spec, 0.15, 2.0)

    # --- fine normal detail: a height field (m) -> tangent-space normals -----------------------
    pores = _smooth_noise(rng, (R, R), 1.2 / px)
    pores = -np.clip(pores - 1.2, 0.0, None)  # sparse small pits
    micro = _smooth_noise(rng, (R, R), 2.5 / px)
    h = 25e-6 * pores + 4e-6 * micro
    wrinkle_lines = np.sin(2 * np.pi * (z - 0.004 * np.sin(x / 0.02)) / 0.0065)
    wrinkles = 30e-6 * _smoothstep(0.3, 1.0, wrinkle_lines) * _blob(x, z, 0.0, 0.062, 0.035, 0.012)
    crow = np.sin(2 * np.pi * np.arctan2(z - 0.009, np.abs(x) - 0.033) / 0.35)
    wrinkles = wrinkles + 20e-6 * _smoothstep(0.4, 1.0, crow) * _blob(np.abs(x), z, 0.058, 0.005, 0.008, 0.010)
    h = (h - wrinkles) * front * (1 - 0.7 * hair)
    # gradient in texels (np.gradient along columns = +u, along rows = -v)
    dh_dj = (np.roll(h, -1, axis=1) - np.roll(h, 1, axis=1)) / 2.0  # periodic in u (the seam)
    dh_di = np.gradient(h, axis=0)
    slope_u = dh_dj / len_u
    slope_v = -dh_di / len_v
    nt = np.stack([-slope_u, -slope_v, np.ones_like(h)], axis=-1)
    nt /= np.linalg.norm(nt, axis=-1, keepdims=True)
    nw = T * nt[..., :1] + B * nt[..., 1:2] + N * nt[..., 2:3]
    nw /= np.linalg.norm(nw, axis=-1, keepdims=True)

    f32 = np.float32
    return GroundTruthMaps(
        diffuse=albedo.astype(f32), specular=spec.astype(f32), normal=nw.astype(f32),
        normal_tangent=(0.5 * nt + 0.5).astype(f32), mask=np.ones((R, R), f32), position=P.astype(f32),
    )
