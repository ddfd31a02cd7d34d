"""A procedural head of our own: a smooth parametric surface P(theta, phi), meshed on a grid.

Conventions (stated once):
- World frame Z up, metres. The face looks towards -Y; the face centre (between the nose bridge
  and the mouth) is near the origin; the head's centre lies ~7.5 cm behind it (+Y).
- Parameters: theta in [0, THETA_MAX] is the polar angle from the top of the head (theta = 0 is
  the crown, THETA_MAX the open cut through the neck); phi in [-pi, pi] the azimuth about Z,
  phi = 0 facing -Y (the nose), phi > 0 towards +X (the subject's left, image right of a frontal
  camera).
- One UV set: u = 0.5 + (phi + BETA sin phi) / (2 pi) (monotone for BETA < 1; more texels on the
  face than on the back of the head), v = 1 - theta / THETA_MAX (v = 1 at the crown: row 0 of a
  map is the top of the head). The seam is at the back of the head (phi = +-pi): the seam vertices
  are shared, their UVs are not (u = 0 and u = 1), so UVs never overlap. The crown is one vertex
  with one UV per fan triangle.

The surface is an ellipsoid with a radial displacement (eye sockets, brow ridge, nose with alae,
lips, chin, cheeks) in the face region, a soft union with a neck cylinder (the crease under the
chin), then a jaw taper x -> x * s(z). Every step is a diffeomorphism of a star-shaped surface, so
the result does not self-intersect. Concavities: eye sockets, the sides of the nose, under the
nose (the nose overhangs the upper lip), the mouth line, under the chin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.mesh import Mesh

THETA_MAX = np.deg2rad(168.0)
BETA = 0.6  # UV warp: du/dphi is (1 + BETA) / 2pi at the face, (1 - BETA) / 2pi at the back
HEAD_CENTRE = np.array([0.0, 0.075, 0.012])  # world position of the ellipsoid centre
AXES = np.array([0.076, 0.098, 0.118])  # ellipsoid semi-axes x (half width), y (depth), z (half height)
NECK_RADIUS = 0.050
NECK_OFFSET_Y = 0.0  # neck axis under the head centre (the open cut is then level)
NECK_SOFTNESS = 0.006  # m, soft-max width of the crease under the chin

# Face features: (x0, z0, sigma_x, sigma_z, amplitude) in metres, in head-centred coordinates
# of the ellipsoid point (x, z); amplitude along the radial direction (negative = concave).
_FEATURES = np.array([
    # eye sockets and the eyeballs / lids filling them partly
    [-0.033, 0.010, 0.016, 0.011, -0.015], [0.033, 0.010, 0.016, 0.011, -0.015],
    [-0.033, 0.009, 0.010, 0.0065, 0.0075], [0.033, 0.009, 0.010, 0.0065, 0.0075],
    # brow ridge
    [-0.030, 0.030, 0.022, 0.007, 0.005], [0.030, 0.030, 0.022, 0.007, 0.005],
    # cheeks (cheekbones) and the nasolabial folds next to the nose
    [-0.045, -0.025, 0.018, 0.020, 0.009], [0.045, -0.025, 0.018, 0.020, 0.009],
    [-0.024, -0.035, 0.005, 0.016, -0.0035], [0.024, -0.035, 0.005, 0.016, -0.0035],
    # nose wings (alae)
    [-0.0135, -0.038, 0.0055, 0.0048, 0.010], [0.0135, -0.038, 0.0055, 0.0048, 0.010],
    # upper lip, lower lip, mouth line, groove under the lip
    [0.0, -0.058, 0.021, 0.0055, 0.010], [0.0, -0.073, 0.017, 0.0055, 0.011],
    [0.0, -0.0655, 0.025, 0.0013, -0.004], [0.0, -0.085, 0.014, 0.0035, -0.003],
    # chin
    [0.0, -0.100, 0.020, 0.012, 0.017],
    # temples
    [-0.068, 0.030, 0.012, 0.022, -0.004], [0.068, 0.030, 0.012, 0.022, -0.004],
])


def uv_warp(phi: np.ndarray) -> np.ndarray:
    """u of azimuth phi."""
    return 0.5 + (phi + BETA * np.sin(phi)) / (2.0 * np.pi)


def uv_unwarp(u: np.ndarray) -> np.ndarray:
    """Azimuth phi of u (Newton on the monotone warp, vectorized)."""
    target = (np.asarray(u, dtype=np.float64) - 0.5) * 2.0 * np.pi
    phi = target.copy()
    for _ in range(30):
        f = phi + BETA * np.sin(phi) - target
        phi = phi - f / (1.0 + BETA * np.cos(phi))
        phi = np.clip(phi, -np.pi, np.pi)
    return phi


def _gauss(x, z, feats):
    dx = (x[..., None] - feats[:, 0]) / feats[:, 2]
    dz = (z[..., None] - feats[:, 1]) / feats[:, 3]
    return np.sum(feats[:, 4] * np.exp(-0.5 * (dx * dx + dz * dz)), axis=-1)


def _nose(x, z):
    """Nose: a ridge along x = 0 growing from the bridge to the tip, cut off under the tip."""
    t = np.clip((0.012 - z) / 0.050, 0.0, None)  # 0 at the bridge, 1 at the tip (z ~ -0.038)
    height = 0.0045 + 0.021 * np.clip(t, 0, 1) ** 1.3
    width = 0.0055 + 0.0065 * np.clip(t, 0, 1)
    top = 1.0 / (1.0 + np.exp(-(0.030 - z) / 0.004))  # fades in above the bridge
    bottom = 1.0 / (1.0 + np.exp(-(z + 0.041) / 0.0028))  # sharp underside: the overhang
    tip = 0.004 * np.exp(-0.5 * ((z + 0.036) / 0.006) ** 2)  # rounded tip
    return (height + tip) * np.exp(-0.5 * (x / width) ** 2) * top * bottom


def frontness(d):
    """Weight of the face features: 1 on the front (-Y), 0 on the sides and back."""
    f = -d[..., 1] / np.sqrt(d[..., 1] ** 2 + (0.8 * d[..., 0]) ** 2 + 1e-12)
    return np.clip((f - 0.35) / 0.45, 0.0, 1.0) ** 2 * (3 - 2 * np.clip((f - 0.35) / 0.45, 0.0, 1.0))


def surface(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """World positions (..., 3) of the head surface at (theta, phi)."""
    theta = np.asarray(theta, dtype=np.float64)
    phi = np.asarray(phi, dtype=np.float64)
    st, ct = np.sin(theta), np.cos(theta)
    d = np.stack([st * np.sin(phi), -st * np.cos(phi), ct], axis=-1)
    r_ell = 1.0 / np.sqrt(np.sum((d / AXES) ** 2, axis=-1))
    base = d * r_ell[..., None]
    x, z = base[..., 0], base[..., 2] + HEAD_CENTRE[2]  # face coordinates: z relative to the world origin
    r_face = r_ell + frontness(d) * (_gauss(x, z, _FEATURES) + _nose(x, z))
    # neck cylinder x^2 + (y - yn)^2 = Rn^2, distance along d (horizontal part of d)
    s2 = np.maximum(st * st, 1e-9)
    dy = d[..., 1]
    disc = (dy * NECK_OFFSET_Y) ** 2 - s2 * (NECK_OFFSET_Y ** 2 - NECK_RADIUS ** 2)
    r_neck = (dy * NECK_OFFSET_Y + np.sqrt(np.maximum(disc, 0.0))) / s2
    r_neck = np.where(ct < 0.0, r_neck, 0.0)  # the neck only below the head centre
    k = NECK_SOFTNESS
    m = np.maximum(r_face, r_neck)
    r = m + k * np.log(np.exp((r_face - m) / k) + np.exp((r_neck - m) / k))
    p = d * r[..., None]
    # jaw taper: narrower towards the chin (x scaled by a function of z, a diffeomorphism)
    zc = p[..., 2]
    taper = 1.0 - 0.20 / (1.0 + np.exp((zc + 0.055) / 0.018)) * (1.0 / (1.0 + np.exp(-(zc + 0.16) / 0.01)))
    p = np.stack([p[..., 0] * taper, p[..., 1], p[..., 2]], axis=-1)
    return p + HEAD_CENTRE


def frame(theta: np.ndarray, phi: np.ndarray, eps: float = 1e-5):
    """Position P, unit outward normal N, UV tangent T (along +u) and bitangent B = N x T (along +v).

    T is dP/du made perpendicular to N, as MikkTSpace does with per-vertex normals; B points to
    +v (up), so (T, B, N) is right-handed with sign +1.
    """
    p = surface(theta, phi)
    dphi = (surface(theta, phi + eps) - surface(theta, phi - eps)) / (2 * eps)
    th_lo = np.maximum(theta - eps, 0.0)
    th_hi = theta + eps
    dtheta = (surface(th_hi, phi) - surface(th_lo, phi)) / (th_hi - th_lo)[..., None]
    n = np.cross(dtheta, dphi)
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-30)
    t = dphi - n * np.sum(dphi * n, axis=-1, keepdims=True)
    t /= np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-30)
    b = np.cross(n, t)
    return p, n, t, b, dphi, dtheta


@dataclass
class HeadGrid:
    """Mesh resolution: n_phi columns around, n_theta rows from the crown to the neck."""

    n_phi: int
    n_theta: int

    @property
    def n_triangles(self) -> int:
        return self.n_phi + 2 * self.n_phi * (self.n_theta - 1)


def build_head_mesh(grid: HeadGrid) -> Mesh:
    """The head as a triangle mesh (outward counter-clockwise winding) with its one UV set."""
    n_phi, n_theta = grid.n_phi, grid.n_theta
    # azimuth samples uniform in u (more triangles on the face)
    u_cols = np.arange(n_phi + 1) / n_phi
    phi_cols = uv_unwarp(u_cols)
    phi_cols[0], phi_cols[-1] = -np.pi, np.pi
    theta_rows = THETA_MAX * np.arange(1, n_theta + 1) / n_theta
    TH, PH = np.meshgrid(theta_rows, phi_cols[:-1], indexing="ij")  # (n_theta, n_phi)
    ring = surface(TH, PH).reshape(-1, 3)
    crown = surface(np.array([0.0]), np.array([0.0]))
    vertices = np.concatenate([crown, ring])

    def vid(i, j):  # row i in 1..n_theta, column j in 0..n_phi (j = n_phi wraps to 0)
        return 1 + (i - 1) * n_phi + (j % n_phi)

    # UVs: rows 1..n_theta with n_phi + 1 columns each, then the crown's n_phi fan UVs
    V_rows = 1.0 - theta_rows / THETA_MAX
    U, V = np.meshgrid(u_cols, V_rows)
    uvs_ring = np.stack([U, V], axis=-1).reshape(-1, 2)
    uvs_crown = np.stack([(np.arange(n_phi) + 0.5) / n_phi, np.ones(n_phi)], axis=-1)
    uvs = np.concatenate([uvs_ring, uvs_crown])

    def uid(i, j):
        return (i - 1) * (n_phi + 1) + j

    j = np.arange(n_phi)
    # crown fan: (crown, (1, j), (1, j+1)); theta increases from the crown, phi along j
    fan_f = np.stack([np.zeros(n_phi, dtype=np.int64), vid(1, j), vid(1, j + 1)], axis=-1)
    fan_t = np.stack([len(uvs_ring) + j, uid(1, j), uid(1, j + 1)], axis=-1)
    I, J = np.meshgrid(np.arange(1, n_theta), j, indexing="ij")
    I, J = I.ravel(), J.ravel()
    a, b, c, d = vid(I, J), vid(I + 1, J), vid(I + 1, J + 1), vid(I, J + 1)
    ta, tb, tc, td = uid(I, J), uid(I + 1, J), uid(I + 1, J + 1), uid(I, J + 1)
    quads_f = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)])
    quads_t = np.concatenate([np.stack([ta, tb, tc], -1), np.stack([ta, tc, td], -1)])
    faces = np.concatenate([fan_f, quads_f]).astype(np.int64)
    face_uvs = np.concatenate([fan_t, quads_t]).astype(np.int64)
    return Mesh(vertices=vertices.astype(np.float64), faces=faces, uvs=uvs, face_uvs=face_uvs)


def texel_params(resolution: int):
    """(theta, phi) of every texel centre of a resolution x resolution map (row 0 = top = v ~ 1)."""
    i, j = np.mgrid[0:resolution, 0:resolution].astype(np.float64)
    u = (j + 0.5) / resolution
    v = 1.0 - (i + 0.5) / resolution
    return (1.0 - v) * THETA_MAX, uv_unwarp(u), u, v
