"""Mirror-sphere geometry: camera rays reflected on the sphere, where a 3D point appears in a
camera's mirror photo (Alhazen's problem), and the sphere's image outline.

All float64 and vectorized over points. Formulas: physics.md "Mirror sphere".
"""

from __future__ import annotations

import numpy as np

from ..base.errors import FaceLightError
from ..geometry.camera import Camera


def ray_sphere(origins: np.ndarray, dirs: np.ndarray, center, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit distance t (NaN where missed) and the hit mask; `dirs` are unit vectors."""
    oc = origins - np.asarray(center, dtype=np.float64)
    b = np.einsum("...i,...i->...", dirs, oc)
    q = np.einsum("...i,...i->...", oc, oc) - radius * radius
    disc = b * b - q
    hit = disc >= 0.0
    t = -b - np.sqrt(np.where(hit, disc, 0.0))
    hit &= t > 0.0
    return np.where(hit, t, np.nan), hit


def reflect(d: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Mirror reflection of directions `d` about unit normals `n`."""
    return d - 2.0 * np.einsum("...i,...i->...", d, n)[..., None] * n


def reflected_rays(cam: Camera, uv: np.ndarray, center, radius: float):
    """Camera rays through pixels `uv`, reflected on the sphere.

    Returns (points on the sphere, unit normals there, unit reflected directions, hit mask);
    missed pixels give NaN.
    """
    o, d = cam.rays(uv)
    t, hit = ray_sphere(o, d, center, radius)
    p = o + t[..., None] * d
    n = (p - np.asarray(center, dtype=np.float64)) / radius
    return p, n, reflect(d, n), hit


def mirror_points(eye, center, radius: float, X: np.ndarray, iterations: int = 40):
    """Points P on the sphere where a viewer at `eye` sees the reflection of world points `X`.

    `eye` is one point (3,) or one per point (N, 3). P lies in the plane of (eye, centre, X), on
    the arc between the directions from the centre to the eye and to X. There the signed angles
    from the normal to the eye and to X, g(theta) = a_eye + a_X, fall monotonically through zero;
    safeguarded Newton (analytic g', bracket kept, bisection when a step leaves it) from the
    far-field bisector converges in a few steps to machine precision. Returns (P, valid): valid
    where X is outside the sphere and P is visible from the eye.
    """
    X = np.atleast_2d(np.asarray(X, dtype=np.float64))
    c = np.asarray(center, dtype=np.float64)
    e = np.broadcast_to(np.asarray(eye, dtype=np.float64), X.shape)
    ec = e - c
    d_eye = np.linalg.norm(ec, axis=-1)
    if np.any(d_eye <= radius):
        raise FaceLightError("the camera is inside the mirror sphere")
    e1 = ec / d_eye[:, None]
    xc = X - c
    d_x = np.linalg.norm(xc, axis=-1)
    along = np.einsum("ij,ij->i", xc, e1)
    perp = xc - along[:, None] * e1
    perp_n = np.linalg.norm(perp, axis=-1)
    # X on the camera axis: any perpendicular spans the (degenerate) plane
    helper = np.where(np.abs(e1[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    fallback = np.cross(e1, helper)
    fallback /= np.linalg.norm(fallback, axis=-1, keepdims=True)
    e2 = np.where((perp_n > 1e-12 * np.maximum(d_x, 1.0))[:, None],
                  perp / np.where(perp_n > 0, perp_n, 1.0)[:, None], fallback)
    phi = np.arctan2(perp_n, along)  # angle of X from e1, in [0, pi]
    xx, xy = d_x * np.cos(phi), d_x * np.sin(phi)  # X in plane coordinates; the eye is (d_eye, 0)

    def g_and_slope(theta):
        nx, ny = np.cos(theta), np.sin(theta)
        ux, uy = d_eye - radius * nx, -radius * ny  # towards the eye
        vx, vy = xx - radius * nx, xy - radius * ny  # towards X
        g = np.arctan2(nx * uy - ny * ux, nx * ux + ny * uy) + np.arctan2(nx * vy - ny * vx, nx * vx + ny * vy)
        # d/dtheta of the angle of w = Q - R n is -R (w x n')/|w|^2, n' = (-sin, cos); minus 1 for n itself
        slope = -2.0 - radius * ((ux * nx + uy * ny) / (ux * ux + uy * uy) + (vx * nx + vy * ny) / (vx * vx + vy * vy))
        return g, slope

    lo = np.zeros_like(phi)
    hi = phi.copy()
    theta = 0.5 * phi
    for _ in range(iterations):
        g, slope = g_and_slope(theta)
        lo = np.where(g > 0, theta, lo)
        hi = np.where(g > 0, hi, theta)
        step = theta - g / np.where(slope < -1e-300, slope, -1e-300)
        bisect = 0.5 * (lo + hi)
        new = np.where((step >= lo) & (step <= hi), step, bisect)
        done = np.abs(new - theta) <= 4e-16 * np.maximum(phi, 1e-300)
        theta = new
        if np.all(done):
            break
    n = np.cos(theta)[:, None] * e1 + np.sin(theta)[:, None] * e2
    P = c + radius * n
    valid = (d_x > radius) & (np.einsum("ij,ij->i", e - P, n) > 0) & (np.einsum("ij,ij->i", X - P, n) > 0)
    return P, valid


def project_reflection(cam: Camera, center, radius: float, X: np.ndarray):
    """Pixels where world points `X` appear in `cam`'s photo of the mirror sphere, and a validity
    mask (reflection visible, not hidden behind the sphere's own silhouette, inside the image)."""
    P, valid = mirror_points(cam.center, center, radius, X)
    uv = cam.project(P)
    inside = (uv[:, 0] >= -0.5) & (uv[:, 0] <= cam.width - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= cam.height - 0.5)
    return uv, valid & inside & np.all(np.isfinite(uv), axis=1)


def silhouette_circle(eye, center, radius: float):
    """The circle where the cone from `eye` touches the sphere: (centre, unit axis, radius)."""
    c = np.asarray(center, dtype=np.float64)
    ec = np.asarray(eye, dtype=np.float64) - c
    d = np.linalg.norm(ec)
    if d <= radius:
        raise FaceLightError("the camera is inside the mirror sphere")
    axis = ec / d
    return c + axis * (radius * radius / d), axis, radius * np.sqrt(1.0 - (radius / d) ** 2)


def outline_pixels(cam: Camera, center, radius: float, n: int = 720) -> np.ndarray:
    """The sphere's exact image outline (projected contact circle, distortion included), (n, 2)."""
    cc, axis, r = silhouette_circle(cam.center, center, radius)
    a = np.cross(axis, [0.0, 0.0, 1.0] if abs(axis[2]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(axis, a)
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    pts = cc + r * (np.cos(t)[:, None] * a + np.sin(t)[:, None] * b)
    return cam.project(pts)


def fit_circle(uv: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares circle (algebraic fit, then centred): (centre (2,), radius); NaN when a
    point is not finite (e.g. the outline of a sphere behind the camera)."""
    uv = np.asarray(uv, dtype=np.float64)
    if uv.shape[0] < 3 or not np.all(np.isfinite(uv)):
        return np.full(2, np.nan), float("nan")
    m = uv.mean(axis=0)
    x, y = (uv - m).T
    A = np.stack([x, y, np.ones_like(x)], axis=1)
    rhs = x * x + y * y
    sol, *_ = np.linalg.lstsq(A, rhs, rcond=None)
    cx, cy = sol[0] / 2.0, sol[1] / 2.0
    r = float(np.sqrt(max(sol[2] + cx * cx + cy * cy, 0.0)))
    return np.array([cx, cy]) + m, r


def sphere_image_circle(cam: Camera, center, radius: float, n: int = 360) -> tuple[np.ndarray, float]:
    """The circle approximating the sphere's image (centre in pixels, radius in pixels): the
    least-squares circle through `n` points of the exact outline."""
    return fit_circle(outline_pixels(cam, center, radius, n=n))
