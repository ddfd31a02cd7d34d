"""The mirror photo's pixels as rays: each pixel's reflected direction and solid angle on the
sphere, the sphere's box in the image, and which bar a reflected ray sees. Shared by the intensity
calibration (a) and the environment map, which read the same pixels."""

from __future__ import annotations

import numpy as np

from ..base.errors import FaceLightError
from ..geometry.camera import Camera
from .mirror_sphere import outline_pixels, reflected_rays
from .model import Rectangle


def as_image(img, cam: Camera, what: str) -> np.ndarray:
    a = np.asarray(img, dtype=np.float64)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[:2] != (cam.height, cam.width) or a.shape[2] not in (1, 3, 4):
        raise FaceLightError(f"{what} of camera {cam.name!r} is {a.shape}, expected "
                             f"({cam.height}, {cam.width}[, 3])")
    a = a[..., :3]
    return np.repeat(a, 3, axis=2) if a.shape[2] == 1 else a


def sphere_box(cam: Camera, center, radius: float):
    uv = outline_pixels(cam, center, radius, n=720)
    if not np.all(np.isfinite(uv)):
        return 0, 0, cam.width, cam.height
    x0 = max(int(np.floor(uv[:, 0].min())) - 1, 0)
    y0 = max(int(np.floor(uv[:, 1].min())) - 1, 0)
    x1 = min(int(np.ceil(uv[:, 0].max())) + 2, cam.width)
    y1 = min(int(np.ceil(uv[:, 1].max())) + 2, cam.height)
    return (x0, y0, x1, y1) if x0 < x1 and y0 < y1 else None


def triangle_solid_angle(a, b, c) -> np.ndarray:
    """Solid angle of spherical triangles of unit vectors (Van Oosterom & Strackee)."""
    num = np.abs(np.einsum("...i,...i->...", a, np.cross(b, c)))
    den = 1.0 + np.einsum("...i,...i->...", a, b) + np.einsum("...i,...i->...", b, c) \
        + np.einsum("...i,...i->...", c, a)
    return 2.0 * np.arctan2(num, den)


def pixel_footprints(cam: Camera, box, center, radius: float):
    """Reflected rays at the pixel centres of `box` and at the pixel corners.

    Returns (p, r, omega, valid, pc, rc): sphere points and reflected directions at the centres
    (h, w, 3), each pixel's reflected solid angle (the spherical quadrilateral of the reflected
    directions at its four corners, steradians), whether the centre and the four corners hit the
    sphere, and the corner rays (h + 1, w + 1, 3).
    """
    x0, y0, x1, y1 = box
    vv, uu = np.mgrid[y0:y1, x0:x1].astype(np.float64)
    p, _, r, hit = reflected_rays(cam, np.stack([uu, vv], -1), center, radius)
    cv, cu = np.mgrid[y0 - 0.5:y1, x0 - 0.5:x1].astype(np.float64)
    pc, _, rc, hc = reflected_rays(cam, np.stack([cu, cv], -1), center, radius)
    a, b, c, d = rc[:-1, :-1], rc[:-1, 1:], rc[1:, 1:], rc[1:, :-1]
    with np.errstate(invalid="ignore"):
        omega = triangle_solid_angle(a, b, c) + triangle_solid_angle(a, c, d)
    valid = hit & hc[:-1, :-1] & hc[:-1, 1:] & hc[1:, 1:] & hc[1:, :-1] & np.isfinite(omega)
    return p, r, np.where(valid, omega, 0.0), valid, pc, rc


def plane_coords(p, r, rect: Rectangle):
    """In-plane (width, height) coordinates where rays (p, r) meet the rectangle's plane from
    its emitting side, the distance along the ray, and whether they do."""
    n = rect.normal
    rn = r @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((rect.center - p) @ n) / rn
    front = (rn < 0) & (t > 0) & np.isfinite(t)
    q = p + np.where(front, t, 0.0)[..., None] * r - rect.center
    return np.stack([q @ rect.width_axis, q @ rect.height_axis], axis=-1), np.where(front, t, np.inf), front


def bar_assignment(p, r, rects, margin):
    """For rays (p, r): the rectangle they pass nearest, angularly, from its emitting side (-1
    when further than `margin` radians, an array or a scalar), and the angular miss."""
    M = len(p)
    best = np.full(M, -1)
    best_miss = np.full(M, np.inf)
    for k, rect in enumerate(rects):
        ab, t, front = plane_coords(p, r, rect)
        out = np.hypot(np.maximum(np.abs(ab[:, 0]) - rect.width / 2, 0.0),
                       np.maximum(np.abs(ab[:, 1]) - rect.height / 2, 0.0))
        miss = np.where(front, out / np.where(front, t, 1.0), np.inf)
        better = miss < best_miss
        best = np.where(better, k, best)
        best_miss = np.where(better, miss, best_miss)
    return np.where(best_miss <= margin, best, -1), best_miss
