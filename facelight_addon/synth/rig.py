"""The synthetic studio: 12 cameras in 4 triplets, 32 LED bars in 16 pairs, a mirror sphere.

Layout (world Z up, metres, the face at the origin looking towards -Y):
- Camera triplets around the face at 0.75-0.85 m, two above and two below the face (views from
  below matter for polarization): (azimuth, elevation) = (-28, +14), (+28, +14), (-20, -20),
  (+20, -20) degrees, azimuth from -Y towards +X. Each triplet: a narrow-baseline stereo pair
  (0.07 m either side of the triplet centre, no polarizer) and a central camera cross-polarized
  to the lights (polarizer {"angle_deg": 90}: vertical analyzer, the bars' polarizers are
  horizontal). All cameras look at the face centre, image up ~ +Z; zero distortion (the renders
  are ideal pinhole images). Focal lengths image the mirror sphere at the preset's radius.
- LED bars 0.06 x 0.60 m standing vertically, polarizer along the width (horizontal), in pairs
  side by side (0.10 m apart) on a 1 m sphere: 8 azimuths x 2 elevations (+28, -16 degrees);
  each bar aimed at the face centre, then tilted by a few degrees (seeded), with a seeded
  radiance (brightness and tint vary by a few per cent between bars).
- Mirror sphere: radius 0.075 m, centred at the face position (seeded offset of a few mm).

Also here: the ground-truth light description (lights.json) and the ground-truth annotations of
the mirror photos (projected sphere outline, reflections of the bar corners).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..geometry.camera import Camera, look_at
from .presets import Preset

SPHERE_RADIUS = 0.075  # a 15 cm chrome ball: >= 150 px image radius at modest image sizes
BAR_WIDTH, BAR_HEIGHT = 0.06, 0.60
BAR_DISTANCE = 1.0
PAIR_SPACING = 0.10
BAR_RADIANCE = 30.0  # W / (m^2 sr) in photo units: face pixels of ~0.1-0.5 per pair
BAR_TILT_DEG = 2.0  # standard deviation of the random tilts (clipped at 2 sigma)
POINTS_PER_BAR = 10
ENVMAP_DIRECTIONS = 450
TRIPLETS = ((-28.0, 14.0, 0.80), (28.0, 14.0, 0.85), (-20.0, -20.0, 0.75), (20.0, -20.0, 0.80))
STEREO_OFFSET = 0.07
PAIR_AZIMUTHS = (-78.0, -56.0, -34.0, -12.0, 12.0, 34.0, 56.0, 78.0)
PAIR_ELEVATIONS = (28.0, -16.0)
CROSS_POLARIZER_DEG = 90.0
FRONT = np.array([0.0, -1.0, 0.0])  # where the face looks


def direction(az_deg: float, el_deg: float) -> np.ndarray:
    """Unit vector from the face towards (azimuth, elevation): azimuth from -Y towards +X."""
    az, el = np.deg2rad(az_deg), np.deg2rad(el_deg)
    return np.array([np.cos(el) * np.sin(az), -np.cos(el) * np.cos(az), np.sin(el)])


@dataclass
class Bar:
    name: str
    pair: int
    center: np.ndarray  # (3,)
    width_axis: np.ndarray  # unit, along the width edge (the polarizer axis)
    height_axis: np.ndarray  # unit, along the long edge
    normal: np.ndarray  # unit, emitting side, towards the face; width x height = -normal
    width: float
    height: float
    radiance: np.ndarray  # (3,) RGB radiance of the emitting face, photo units

    @property
    def area(self) -> float:
        return self.width * self.height

    def corners(self) -> np.ndarray:
        """(4, 3) in FaceLight's corner order: (-w/2,-h/2), (+w/2,-h/2), (+w/2,+h/2), (-w/2,+h/2)."""
        s = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64) * 0.5
        return self.center + s[:, :1] * self.width * self.width_axis + s[:, 1:] * self.height * self.height_axis

    def points(self, n: int = POINTS_PER_BAR) -> np.ndarray:
        """n points uniformly inside the rectangle: cell centres along the long axis."""
        t = (np.arange(n) + 0.5) / n - 0.5
        return self.center + t[:, None] * self.height * self.height_axis

    def grid(self, n_h: int, n_w: int = 1) -> np.ndarray:
        """(n_h * n_w, 3) cell centres of an n_w x n_h grid on the rectangle."""
        th = (np.arange(n_h) + 0.5) / n_h - 0.5
        tw = (np.arange(n_w) + 0.5) / n_w - 0.5
        H, W = np.meshgrid(th, tw, indexing="ij")
        return (self.center + H.reshape(-1, 1) * self.height * self.height_axis
                + W.reshape(-1, 1) * self.width * self.width_axis)

    def matrix_world(self) -> np.ndarray:
        """Blender area light object transform: local X = width, Y = height, emission along -Z."""
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = self.width_axis, self.height_axis, -self.normal, self.center
        return m


@dataclass
class Rig:
    cameras: list[Camera]
    bars: list[Bar]
    pairs: list[tuple[str, list[str]]]  # (frame name, bar names)
    sphere_center: np.ndarray
    sphere_radius: float

    def bars_of_pair(self, frame: str) -> list[Bar]:
        names = dict(self.pairs)[frame]
        return [b for b in self.bars if b.name in names]


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def make_cameras(preset: Preset, sphere_center: np.ndarray) -> list[Camera]:
    cams = []
    for t in preset.triplets:
        az, el, dist = TRIPLETS[t]
        centre = dist * direction(az, el)
        right = np.cross(centre / dist, np.array([0.0, 0.0, 1.0]))
        right = -right / np.linalg.norm(right)  # image right of a camera looking at the face
        for k, (offset, polar) in enumerate(((-STEREO_OFFSET, None), (0.0, CROSS_POLARIZER_DEG),
                                             (STEREO_OFFSET, None))):
            eye = centre + offset * right
            d = np.linalg.norm(eye - sphere_center)
            f = preset.sphere_image_radius_px * np.sqrt(d * d - SPHERE_RADIUS ** 2) / SPHERE_RADIUS
            K = np.array([[f, 0, (preset.width - 1) / 2], [0, f, (preset.height - 1) / 2], [0, 0, 1.0]])
            cams.append(Camera(f"cam{3 * t + k:02d}", preset.width, preset.height, K,
                               look_at(eye, np.zeros(3)), np.zeros(5), polar))
    return cams


def make_bars(preset: Preset, rng: np.random.Generator) -> tuple[list[Bar], list[tuple[str, list[str]]]]:
    bars, pairs = [], []
    for p in range(16):
        # draw every pair's randomness, used or not, so a subset keeps the same bars
        jitter_d = rng.uniform(-0.03, 0.03)
        tilts = np.clip(rng.normal(0.0, BAR_TILT_DEG, size=(2, 3)), -2 * BAR_TILT_DEG, 2 * BAR_TILT_DEG)
        gains = 1.0 + np.clip(rng.normal(0.0, 0.06, size=2), -0.12, 0.12)
        tints = 1.0 + np.clip(rng.normal(0.0, 0.03, size=(2, 3)), -0.06, 0.06)
        if p not in preset.pairs:
            continue
        az, el = PAIR_AZIMUTHS[p % 8], PAIR_ELEVATIONS[p // 8]
        dpair = direction(az, el)
        pc = (BAR_DISTANCE + jitter_d) * dpair
        # bar 2p on the larger-azimuth side of its pair (the pairs themselves run by increasing
        # azimuth): within a pair the rig lists its bars against lights.detect's position order,
        # so a name that only position order decides is swapped within its pair (docs)
        side = np.cross(dpair, np.array([0.0, 0.0, 1.0]))
        side /= np.linalg.norm(side)
        names = []
        for k in range(2):
            c = pc + (k - 0.5) * PAIR_SPACING * side
            n = -c / np.linalg.norm(c)  # towards the face centre
            h = np.array([0.0, 0.0, 1.0]) - n * n[2]
            h /= np.linalg.norm(h)
            w = np.cross(n, h)
            yaw, pitch, roll = np.deg2rad(tilts[k])
            Rt = _rotation(h, yaw) @ _rotation(w, pitch) @ _rotation(n, roll)
            n, h, w = Rt @ n, Rt @ h, Rt @ w
            tint = tints[k] / tints[k].mean()
            name = f"bar{2 * p + k:02d}"
            bars.append(Bar(name, p, c, w, h, n, BAR_WIDTH, BAR_HEIGHT, BAR_RADIANCE * gains[k] * tint))
            names.append(name)
        pairs.append((f"pair{p:02d}", names))
    return bars, pairs


def make_rig(preset: Preset, seed: int) -> Rig:
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xB0A5]))
    sphere_center = np.clip(rng.normal(0.0, 0.003, size=3), -0.006, 0.006)
    bars, pairs = make_bars(preset, rng)
    return Rig(make_cameras(preset, sphere_center), bars, pairs, sphere_center, SPHERE_RADIUS)


# --- ray casting against the bars (analytic rectangles) ---------------------------------------
def trace_bars(origins: np.ndarray, dirs: np.ndarray, bars: list[Bar]):
    """Nearest front-face hit of rays with the bar rectangles: (bar index or -1, distance)."""
    best = np.full(dirs.shape[:-1], np.inf)
    idx = np.full(dirs.shape[:-1], -1)
    for i, b in enumerate(bars):  # a loop over the (few) bars, vectorized over rays
        denom = dirs @ b.normal
        front = denom < -1e-12  # the ray meets the emitting side
        t = ((b.center - origins) @ b.normal) / np.where(front, denom, -1.0)
        hit = origins + t[..., None] * dirs - b.center
        inside = front & (t > 0) & (np.abs(hit @ b.width_axis) <= b.width / 2) & (np.abs(hit @ b.height_axis) <= b.height / 2)
        closer = inside & (t < best)
        best = np.where(closer, t, best)
        idx = np.where(closer, i, idx)
    return idx, best


def fibonacci_hemisphere(n: int, axis: np.ndarray = FRONT) -> np.ndarray:
    """n unit directions spread uniformly (equal area) over the hemisphere around `axis`."""
    k = np.arange(n) + 0.5
    cos_t = 1.0 - k / n
    sin_t = np.sqrt(1.0 - cos_t ** 2)
    phi = np.pi * (3.0 - np.sqrt(5.0)) * np.arange(n)
    a = axis / np.linalg.norm(axis)
    e1 = np.cross(a, [0.0, 0.0, 1.0] if abs(a[2]) < 0.9 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    return cos_t[:, None] * a + sin_t[:, None] * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)


def envmap(rig: Rig, n_dirs: int = ENVMAP_DIRECTIONS, n_rays: int = 200_000, bars: list[Bar] | None = None):
    """Distant-light baseline seen from the sphere centre: directions (n_dirs, 3) and intensities
    (n_dirs, 3) = the radiance integrated over each direction's cell (irradiance at normal
    incidence, photo units): a surface with normal m gets sum_k I_k max(0, m . w_k)."""

    bars = rig.bars if bars is None else bars
    dirs = fibonacci_hemisphere(n_dirs)
    rays = fibonacci_hemisphere(n_rays)
    d_omega = 2.0 * np.pi / n_rays
    owner = cKDTree(dirs).query(rays)[1]
    out = np.zeros((n_dirs, 3))
    origins = np.broadcast_to(rig.sphere_center, rays.shape)
    idx, _ = trace_bars(origins, rays, bars)
    hit = idx >= 0
    rad = np.stack([b.radiance for b in bars])[idx[hit]]
    np.add.at(out, owner[hit], rad * d_omega)
    return dirs, out


def lights_json(rig: Rig, n_rays: int) -> dict:
    """Ground truth in lights.json format (design.md): rectangles, L = 10 point lights each with
    radiant intensity along the normal I = L_radiance * area / 10, and the env-map baseline."""
    bars = []
    for b in rig.bars:
        intensity = b.radiance * b.area / POINTS_PER_BAR
        bars.append({
            "name": b.name, "center": b.center.tolist(), "width_axis": b.width_axis.tolist(),
            "height_axis": b.height_axis.tolist(), "normal": b.normal.tolist(), "width": b.width,
            "height": b.height,
            "points": [{"position": p.tolist(), "intensity": intensity.tolist()} for p in b.points()],
            "residual_px": 0.0,
        })
    dirs, inten = envmap(rig, n_rays=n_rays)
    return {"version": 1, "sphere": {"center": rig.sphere_center.tolist(), "radius": rig.sphere_radius},
            "bars": bars, "envmap": {"directions": dirs.tolist(), "intensities": inten.tolist()}}


# --- mirror-sphere annotations ------------------------------------------------------------------
def sphere_outline(cam: Camera, center: np.ndarray, radius: float, n: int = 360):
    """The projected sphere outline (an ellipse) and its least-squares circle (centre, radius)."""
    C = cam.center
    D = np.linalg.norm(C - center)
    a = (C - center) / D
    e1 = np.cross(a, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    ang = 2 * np.pi * np.arange(n) / n
    rt = radius * np.sqrt(1.0 - (radius / D) ** 2)
    pts = center + (radius ** 2 / D) * a + rt * (np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2)
    uv = cam.project(pts)
    # Kasa fit: u^2 + v^2 + D u + E v + F = 0
    A = np.column_stack([uv, np.ones(n)])
    rhs = -(uv ** 2).sum(axis=1)
    (Dc, Ec, Fc), *_ = np.linalg.lstsq(A, rhs, rcond=None)
    cu, cv = -Dc / 2, -Ec / 2
    return uv, np.array([cu, cv]), float(np.sqrt(cu * cu + cv * cv - Fc))


def mirror_reflection_points(cam_center: np.ndarray, targets: np.ndarray, center: np.ndarray, radius: float,
                             iterations: int = 80):
    """Points on the sphere where `targets` (N, 3) are seen reflected from `cam_center`.

    The reflection point lies on the great circle through the directions of the camera and the
    target (seen from the centre); its normal n(t) = cos t a + sin t b must bisect the directions
    to the camera and to the target. Solved by bisection in t (vectorized). Returns points (N, 3),
    normals (N, 3) and the incidence cosine n . (C - p)/|C - p|.
    """
    a = cam_center - center
    a = a / np.linalg.norm(a)
    q = targets - center
    b = q - (q @ a)[:, None] * a
    b /= np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-15)
    t_max = np.arctan2(np.sum(q * b, axis=1), q @ a)
    lo, hi = np.zeros(len(q)), t_max

    def g(t):
        n = np.cos(t)[:, None] * a + np.sin(t)[:, None] * b
        p = center + radius * n
        uc = cam_center - p
        uq = targets - p
        uc /= np.linalg.norm(uc, axis=1, keepdims=True)
        uq /= np.linalg.norm(uq, axis=1, keepdims=True)
        return np.sum((uc - uq) * n, axis=1), n, p, uc

    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        val = g(mid)[0]
        lo, hi = np.where(val > 0, mid, lo), np.where(val > 0, hi, mid)
    _, n, p, uc = g(0.5 * (lo + hi))
    return p, n, np.sum(n * uc, axis=1)


def annotations(rig: Rig, max_incidence_deg: float = 80.0) -> dict:
    """Ground-truth mirror annotations: sphere circle per camera and, per camera, the bars whose
    four corner reflections are all visible (inside the image, the corner in front of the tangent
    plane, the sphere point in front of the bar, incidence below `max_incidence_deg`)."""
    out = {"version": 1, "sphere": {}, "corners": {}}
    cos_max = np.cos(np.deg2rad(max_incidence_deg))
    for cam in rig.cameras:
        _, c, r = sphere_outline(cam, rig.sphere_center, rig.sphere_radius)
        out["sphere"][cam.name] = {"center": c.tolist(), "radius": r}
        corners = {}
        for b in rig.bars:
            Q = b.corners()
            p, n, cos_c = mirror_reflection_points(cam.center, Q, rig.sphere_center, rig.sphere_radius)
            uv = cam.project(p)
            ok = (cos_c > cos_max) & (np.sum((Q - p) * n, axis=1) > 0) & ((p - b.center) @ b.normal > 0)
            ok &= np.all(np.isfinite(uv), axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] <= cam.width - 1) \
                & (uv[:, 1] >= 0) & (uv[:, 1] <= cam.height - 1)
            if np.all(ok):
                corners[b.name] = uv.tolist()
        out["corners"][cam.name] = corners
    return out
