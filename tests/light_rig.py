"""A paper-like rig for light-fit tests without rendering: 12 cameras as 4 triplets, 32 bars as
16 pairs about 1 m away on the frontal hemisphere with a few degrees of random tilt, a mirror
sphere at the origin; ground-truth corner annotations by exact mirror projection."""

from __future__ import annotations

import numpy as np

from facelight_addon.geometry.camera import Camera, look_at
from facelight_addon.lights.mirror_sphere import project_reflection, sphere_image_circle
from facelight_addon.lights.model import Rectangle

RADIUS = 0.05


def rig_cameras(n_triplets=4, distance=0.8, f=2600.0, size=(1100, 1000)):
    cams = []
    spots = [(-25, 12), (25, 12), (-22, -18), (22, -18)][:n_triplets]
    for t, (az, el) in enumerate(spots):
        for k, off in enumerate((-0.05, 0.0, 0.05)):
            a, e = np.radians(az), np.radians(el)
            eye = distance * np.array([np.sin(a) * np.cos(e), -np.cos(a) * np.cos(e), np.sin(e)])
            side = np.array([np.cos(a), np.sin(a), 0.0])
            eye = eye + off * side
            W, H = size
            K = [[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]]
            cams.append(Camera(f"cam{3 * t + k:02d}", W, H, K, look_at(eye, [0, 0, 0]),
                               polarizer_angle_deg=90.0 if k == 1 else None))
    return cams


def rig_bars(n_pairs=16, distance=1.0, size=(0.06, 0.6), tilt_deg=3.0, seed=0):
    rng = np.random.default_rng(seed)
    rects = []
    for p in range(n_pairs):
        az = np.radians(-75 + 150 * (p % 8) / 7)
        el = np.radians(25 if p < 8 else -20)
        for s in (-1, 1):
            a = az + s * np.radians(4.5)
            d = np.array([np.sin(a) * np.cos(el), -np.cos(a) * np.cos(el), np.sin(el)])
            center = distance * d * rng.uniform(0.9, 1.1)
            n = -d
            # tilt the normal a few degrees away from the sphere
            tilt = rng.normal(size=3)
            tilt -= tilt.dot(n) * n
            n = n + np.tan(np.radians(tilt_deg * rng.uniform(0.3, 1.0))) * tilt / np.linalg.norm(tilt)
            n /= np.linalg.norm(n)
            h = np.array([0, 0, 1.0]) - n[2] * n
            h /= np.linalg.norm(h)
            w = np.cross(h, n)  # right-handed: w x h = n
            rects.append(Rectangle(center, np.column_stack([w, h, n]), *size))
    return rects


def annotate(cams, rects, center=np.zeros(3), radius=RADIUS, sigma=0.0, seed=1):
    rng = np.random.default_rng(seed)
    corners, circles = {}, {}
    for cam in cams:
        c, r = sphere_image_circle(cam, center, radius)
        circles[cam.name] = {"center": c.tolist(), "radius": r}
        for b, rect in enumerate(rects):
            uv, ok = project_reflection(cam, center, radius, rect.corners())
            if ok.all():
                corners.setdefault(cam.name, {})[f"bar{b:02d}"] = (uv + rng.normal(0, sigma, uv.shape)).tolist()
    return corners, circles
