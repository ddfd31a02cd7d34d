"""Parametrized studio rigs with exact ground truth, for the light benchmark's rig matrix and the
tests: what FaceLight's own Cycles synth holds fixed (bar size, how the bars are aimed, the
sphere's size and place, blur, how many single-pair frames, a lit or dark studio) is a knob here.

A rig (`make_rig(spec)`): 12 cameras in 4 triplets around the face (the middle camera of each
cross-polarized), 16 pairs of LED bars on the frontal hemisphere at `bar_distance` from the face
centre, a mirror sphere `sphere_offset_m` from the face centre whose radius images it at about
`sphere_image_radius_px` (the cameras stay the same, so a smaller image is a smaller ball).
World frame Z up, metres; the face centre at the origin looking towards -Y (synth's head).

Photos (`render_photos`):
- mirror: `testing.mirror_render.render_mirror_sphere` (analytic, 4 x 4 stratified samples per pixel),
  a dim studio reflected on the sphere and behind it (or black: `dark`), blurred by a Gaussian of
  `blur_px` (rendered 4x finer, blurred, binned: a continuous blur, as optics give) and, with
  `photo_noise`, Gaussian noise of that fraction of the mean bar radiance;
- face: the cross-polarized views of synth's procedural head, at 1/`face_scale` of the mirror
  photos' resolution (calibration (b) needs a few thousand samples per view), in FaceLight's own
  diffuse model (lights.intensity.calibrate_from_faces): albedo / pi x 0.5 x sum over the lit
  points of I V cos_i cos_e / d^2 (1 - s0), 10 points per bar, with multiplicative noise
  `face_noise`; frames all-on plus `pair_frames` of the 16 pairs alone.

Bars are listed (and numbered) in lights.detect's documented position order: the upper row's
pairs, then the lower row's, each row left to right as the cameras see it.

Ground truth: the rectangles, the sphere, per point intensities I = L A / 10 (A the bar's
area), exact corner annotations (`annotations`), and the sphere's image circles (none in a dark
studio: no silhouette to click).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

import numpy as np
from scipy.ndimage import gaussian_filter

from ..base.errors import FaceLightError
from ..geometry.camera import Camera, look_at
from ..geometry.raycast import RayCaster
from ..lights.intensity import diffuse_modulation
from ..lights.mirror_sphere import project_reflection, sphere_image_circle
from ..lights.model import Rectangle
from ..synth.head import HeadGrid, build_head_mesh
from .mirror_render import render_mirror_sphere

#: camera triplets (azimuth deg from -Y towards +X, elevation deg, distance m), as synth's rig
TRIPLETS = ((-28.0, 14.0, 0.80), (28.0, 14.0, 0.85), (-20.0, -20.0, 0.75), (20.0, -20.0, 0.80))
STEREO_OFFSET = 0.07
PAIR_AZIMUTHS = (-78.0, -56.0, -34.0, -12.0, 12.0, 34.0, 56.0, 78.0)
PAIR_ELEVATIONS = (28.0, -16.0)
N_PAIRS = 16
POINTS_PER_BAR = 10
BAR_RADIANCE = 30.0  # photo units: the mirror photo of a bar reads this
#: the lit studio as the sphere reflects it (fractions of the bar radiance): dim, brighter above
STUDIO_ENVIRONMENT = (0.03, 0.015)  # level, + this x z of the reflected direction
STUDIO_BACKGROUND = 0.008  # behind the sphere (its silhouette is the step between the two)


@dataclass(frozen=True)
class RigSpec:
    """One rig of the matrix; every default is the independent capture's rig (issue 12)."""

    name: str = "base"
    bar_width: float = 0.05  # m
    bar_height: float = 0.55  # m
    bar_distance: tuple[float, float] = (0.9, 1.2)  # m, uniform per pair
    sphere_image_radius_px: float = 85.0
    aim: str = "face"  # the bars point at the face centre ("face") or at the sphere ("sphere")
    tilt_deg: float = 3.0  # each bar tilted off that aim by up to this (uniform, random axis)
    sphere_offset_m: float = 0.015  # sphere centre from the face centre
    blur_px: float = 0.0  # Gaussian blur (sigma, pixels) of the mirror photos
    pair_frames: int = 16  # single-pair face frames (of 16 pairs), besides all-on
    dark: bool = False  # no studio light: the sphere's silhouette is invisible
    image_size: tuple[int, int] = (1024, 768)  # mirror photos (width, height)
    focal_px: float = 2700.0
    face_scale: int = 4
    pair_spacing: float = 0.10  # m between the two bars of a pair (at least width + 4 cm)
    seed: int = 0

    def to_dict(self) -> dict:
        return asdict(self)

    def check(self) -> None:
        if not (0.0 < self.bar_width < self.bar_height):
            raise FaceLightError(f"rig {self.name}: bar width must be in (0, height) (got {self.bar_width})")
        if self.aim not in ("face", "sphere"):
            raise FaceLightError(f"rig {self.name}: aim must be 'face' or 'sphere' (got {self.aim!r})")
        if not 1 <= self.pair_frames <= N_PAIRS:
            raise FaceLightError(f"rig {self.name}: pair_frames must be 1..{N_PAIRS} (got {self.pair_frames})")
        if self.sphere_image_radius_px <= 0 or self.blur_px < 0 or self.tilt_deg < 0:
            raise FaceLightError(f"rig {self.name}: radius, blur and tilt must be non-negative")


@dataclass
class Rig:
    spec: RigSpec
    cameras: list[Camera]
    face_cameras: list[Camera]  # the cross-polarized cameras at 1/face_scale resolution
    rects: list[Rectangle]
    names: list[str]
    radiance: np.ndarray  # (B, 3) per bar
    pairs: list[tuple[str, list[str]]]  # every pair (frame name, its two bars)
    frames: list[tuple[str, object]]  # the face frames: ("all_on", "all") and the pair frames photographed
    sphere_center: np.ndarray
    sphere_radius: float
    face_center: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def sizes(self) -> list[tuple[float, float]]:
        return [(r.width, r.height) for r in self.rects]

    def point_intensities(self) -> np.ndarray:
        """(B, L, 3) true radiant intensity of each of the L = 10 points (L x cell area)."""
        area = np.array([r.width * r.height for r in self.rects])
        return np.repeat((self.radiance * (area / POINTS_PER_BAR)[:, None])[:, None, :], POINTS_PER_BAR, axis=1)

    def subset(self, cameras=None, bars=None) -> "Rig":
        """The same rig with only the given camera and bar indices (a smaller world for tests)."""
        ci = range(len(self.cameras)) if cameras is None else list(cameras)
        bi = range(len(self.rects)) if bars is None else list(bars)
        cams = [self.cameras[i] for i in ci]
        names = [self.names[i] for i in bi]
        keep = lambda on: on if on == "all" else [n for n in on if n in names]  # noqa: E731
        frames = [(f, keep(on)) for f, on in self.frames if on == "all" or keep(on)]
        pairs = [(f, keep(on)) for f, on in self.pairs if keep(on)]
        face = [c for c in self.face_cameras if c.name in {c.name for c in cams}]
        return Rig(self.spec, cams, face, [self.rects[i] for i in bi], names, self.radiance[list(bi)], pairs, frames,
                   self.sphere_center, self.sphere_radius, self.face_center)

    def bar_totals(self) -> dict[str, float]:
        """name -> true per-bar total (sum of its points, mean of RGB)."""
        return {n: float(t) for n, t in zip(self.names, self.point_intensities().sum(axis=1).mean(axis=1))}


def _direction(az_deg: float, el_deg: float) -> np.ndarray:
    az, el = np.deg2rad(az_deg), np.deg2rad(el_deg)
    return np.array([np.cos(el) * np.sin(az), -np.cos(el) * np.cos(az), np.sin(el)])


def _rotate(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    return v * np.cos(angle) + np.cross(axis, v) * np.sin(angle) + axis * (axis @ v) * (1 - np.cos(angle))


def _cameras(spec: RigSpec) -> list[Camera]:
    W, H = spec.image_size
    K = [[spec.focal_px, 0.0, (W - 1) / 2], [0.0, spec.focal_px, (H - 1) / 2], [0.0, 0.0, 1.0]]
    cams = []
    for t, (az, el, dist) in enumerate(TRIPLETS):
        centre = dist * _direction(az, el)
        right = -np.cross(centre / dist, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        for k, (off, pol) in enumerate(((-STEREO_OFFSET, None), (0.0, 90.0), (STEREO_OFFSET, None))):
            cams.append(Camera(f"cam{3 * t + k:02d}", W, H, K, look_at(centre + off * right, np.zeros(3)),
                               np.zeros(5), pol))
    return cams


def _scaled(cam: Camera, s: int) -> Camera:
    """The camera at 1/s of its resolution (pixel centres at integers: c' = (c + 1/2)/s - 1/2)."""
    K = cam.K.copy()
    K[0, 0] /= s
    K[1, 1] /= s
    K[0, 2] = (K[0, 2] + 0.5) / s - 0.5
    K[1, 2] = (K[1, 2] + 0.5) / s - 0.5
    return Camera(cam.name, cam.width // s, cam.height // s, K, cam.world_to_camera, cam.distortion,
                  cam.polarizer_angle_deg)


def make_rig(spec: RigSpec) -> Rig:
    """The rig of `spec` (seeded: the same spec gives the same rig)."""
    spec.check()
    rng = np.random.default_rng(np.random.SeedSequence([spec.seed, 0xF1C3]))
    cams = _cameras(spec)
    d_mean = float(np.mean([np.linalg.norm(c.center) for c in cams]))
    rho = spec.sphere_image_radius_px
    radius = rho * d_mean / np.hypot(spec.focal_px, rho)
    off = rng.normal(size=3)
    sphere = spec.sphere_offset_m * off / np.linalg.norm(off)
    spacing = max(spec.pair_spacing, spec.bar_width + 0.04)
    rects, names, radiance, pairs = [], [], [], []
    for p in range(N_PAIRS):
        dist = rng.uniform(*spec.bar_distance)
        tilts = rng.uniform(0.0, 1.0, size=2) * spec.tilt_deg
        axes = rng.normal(size=(2, 3))
        gains = 1.0 + rng.uniform(-0.08, 0.08, size=2)
        tints = 1.0 + rng.uniform(-0.03, 0.03, size=(2, 3))
        dpair = _direction(PAIR_AZIMUTHS[p % 8], PAIR_ELEVATIONS[p // 8])
        side = np.cross(dpair, [0.0, 0.0, 1.0])
        side /= np.linalg.norm(side)
        pair_names = []
        for k in (1, 0):  # listed left to right as the cameras see them: lights.detect's position order
            c = dist * dpair + (k - 0.5) * spacing * side
            target = np.zeros(3) if spec.aim == "face" else sphere
            n = (target - c) / np.linalg.norm(target - c)
            a = axes[k] - (axes[k] @ n) * n
            n = _rotate(n, a, np.deg2rad(tilts[k]))
            h = np.array([0.0, 0.0, 1.0]) - n[2] * n
            h /= np.linalg.norm(h)
            w = np.cross(h, n)  # right-handed: w x h = n
            rects.append(Rectangle(c, np.column_stack([w, h, n]), spec.bar_width, spec.bar_height))
            name = f"bar{2 * p + len(pair_names):02d}"
            names.append(name)
            pair_names.append(name)
            radiance.append(BAR_RADIANCE * gains[k] * tints[k] / tints[k].mean())
        pairs.append((f"pair{p:02d}", pair_names))
    chosen = sorted({int(round(i)) for i in np.linspace(0, N_PAIRS - 1, spec.pair_frames)})
    frames = [("all_on", "all")] + [pairs[i] for i in chosen]
    face_cams = [_scaled(c, spec.face_scale) for c in cams if c.cross_polarized]
    return Rig(spec, cams, face_cams, rects, names, np.array(radiance), pairs, frames, sphere, float(radius))


# --- ground-truth annotations -----------------------------------------------------------------
def annotations(rig: Rig, sigma_px: float = 0.0, seed: int = 1) -> dict:
    """Exact corner annotations (plus N(0, sigma_px) per coordinate, seeded) of every bar whose
    four corners reflect visibly, and the sphere's image circles unless the studio is dark."""
    rng = np.random.default_rng(seed)
    corners, circles = {}, {}
    for cam in rig.cameras:
        if not rig.spec.dark:
            c, r = sphere_image_circle(cam, rig.sphere_center, rig.sphere_radius)
            circles[cam.name] = {"center": c.tolist(), "radius": float(r)}
        for name, rect in zip(rig.names, rig.rects):
            uv, ok = project_reflection(cam, rig.sphere_center, rig.sphere_radius, rect.corners())
            noise = rng.normal(0.0, 1.0, uv.shape)  # drawn for every bar: nested noise levels
            if ok.all():
                corners.setdefault(cam.name, {})[name] = (uv + sigma_px * noise).tolist()
    out = {"version": 1, "corners": corners}
    if circles:
        out["sphere"] = circles
    return out


# --- photos -----------------------------------------------------------------------------------
def _studio(rig: Rig):
    if rig.spec.dark:
        return 0.0, 0.0
    level, slope = STUDIO_ENVIRONMENT
    mean_l = float(rig.radiance.mean())
    env = lambda d: mean_l * (level + slope * d[:, 2])  # noqa: E731
    return env, mean_l * STUDIO_BACKGROUND


#: the blurred photos are rendered this many times finer, blurred there and binned: the blur is
#: then a continuous Gaussian before the pixels' box filter (as optics blur), not a discrete
#: kernel on the pixel grid
BLUR_OVERSAMPLING = 4


def _finer(cam: Camera, k: int) -> Camera:
    """The camera with k x k pixels per pixel (pixel centres at integers: c' = (c + 1/2) k - 1/2)."""
    K = cam.K.copy()
    K[0, 0] *= k
    K[1, 1] *= k
    K[0, 2] = (K[0, 2] + 0.5) * k - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * k - 0.5
    return Camera(cam.name, cam.width * k, cam.height * k, K, cam.world_to_camera, cam.distortion,
                  cam.polarizer_angle_deg)


def mirror_photos(rig: Rig, photo_noise: float = 0.0, seed: int = 2, supersample: int = 4,
                  edge_supersample: int | None = 16) -> dict:
    """camera name -> (H, W, 3) float32 mirror photo (module docstring). With blur, each photo is
    rendered BLUR_OVERSAMPLING times finer, blurred by the Gaussian there and binned."""

    env, background = _studio(rig)
    blur = rig.spec.blur_px
    k = BLUR_OVERSAMPLING if blur > 0 else 1
    out = {}
    for cam in rig.cameras:
        img = render_mirror_sphere(_finer(cam, k) if k > 1 else cam, rig.sphere_center, rig.sphere_radius, rig.rects,
                                   rig.radiance, supersample=max(2, supersample // k),
                                   edge_supersample=None if edge_supersample is None else max(4, edge_supersample // k),
                                   environment=env, background=background, dtype=np.float64)
        if k > 1:
            img = gaussian_filter(img, sigma=(blur * k, blur * k, 0.0), mode="nearest")
            img = img.reshape(cam.height, k, cam.width, k, -1).mean(axis=(1, 3))
        out[cam.name] = np.maximum(img, 0.0).astype(np.float32)
    return add_photo_noise(out, rig, photo_noise, seed) if photo_noise > 0 else out


def add_photo_noise(photos: dict, rig: Rig, fraction: float, seed: int = 2) -> dict:
    """The photos plus Gaussian noise of `fraction` of the mean bar radiance (seeded, per camera
    in the rig's order), clipped at 0."""
    rng = np.random.default_rng(seed)
    sigma = fraction * float(rig.radiance.mean())
    return {cam.name: np.maximum(photos[cam.name] + rng.normal(0.0, sigma, photos[cam.name].shape), 0.0)
            .astype(np.float32) for cam in rig.cameras if cam.name in photos}


def head_mesh():
    """synth's procedural head (10k triangles), the subject of every rig."""

    return build_head_mesh(HeadGrid(96, 56))


def _albedo(x: np.ndarray) -> np.ndarray:
    return np.stack([0.62 + 0.15 * np.sin(45 * x[:, 0]) * np.cos(33 * x[:, 2]),
                     0.42 + 0.12 * np.cos(38 * x[:, 1] + 27 * x[:, 2]),
                     0.33 + 0.10 * np.sin(52 * x[:, 2])], axis=1)


def face_photos(rig: Rig, mesh=None, face_noise: float = 0.01, seed: int = 3) -> dict:
    """camera name -> {frame name: (h, w, 3) float32 photo} for the cross-polarized views."""

    mesh = head_mesh() if mesh is None else mesh
    rng = np.random.default_rng(seed)
    rc = RayCaster(mesh)
    vn = mesh.vertex_normals()
    pos = np.concatenate([r.sample_points(POINTS_PER_BAR) for r in rig.rects])  # (P, 3)
    pn = np.repeat(np.array([r.normal for r in rig.rects]), POINTS_PER_BAR, axis=0)
    axes = np.repeat(np.array([r.width_axis for r in rig.rects]), POINTS_PER_BAR, axis=0)
    I = rig.point_intensities().reshape(-1, 3)
    bar_of = np.repeat(np.arange(len(rig.rects)), POINTS_PER_BAR)
    out = {}
    for cam in rig.face_cameras:
        o, d = cam.rays(cam.pixel_grid().reshape(-1, 2))
        h = rc.intersect(o, d)
        idx = np.flatnonzero(h.hit)
        x = h.points(mesh)[idx]
        n = h.interpolate(mesh, vn)[idx]
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        fn = mesh.face_normals()[h.triangle[idx]]
        lvec = pos[None] - x[:, None]
        dist = np.linalg.norm(lvec, axis=2)
        l = lvec / dist[..., None]
        g = (np.maximum(np.einsum("npi,ni->np", l, n), 0.0) * np.maximum(-np.einsum("npi,pi->np", l, pn), 0.0)
             / dist ** 2)
        g *= diffuse_modulation(l, -d[idx], 1.4, axes)
        need = g > 0
        start = np.broadcast_to(rc.offset_points(x, fn)[:, None], lvec.shape)
        vis = np.zeros_like(need)
        vis[need] = ~rc.occluded(start[need], l[need], tfar=dist[need] - rc.epsilon)
        g *= vis
        rho = _albedo(x) / np.pi * 0.5
        imgs = {}
        for fname, on in rig.frames:
            lit = np.ones(len(bar_of), bool) if on == "all" else np.isin(np.array(rig.names)[bar_of], on)
            val = rho * (g[:, lit] @ I[lit])
            val *= 1.0 + face_noise * rng.normal(size=val.shape)
            img = np.zeros((cam.height * cam.width, 3))
            img[idx] = val
            imgs[fname] = img.reshape(cam.height, cam.width, 3).astype(np.float32)
        out[cam.name] = imgs
    return out


# --- the matrix -------------------------------------------------------------------------------
def matrix_specs(seed: int = 0) -> list[RigSpec]:
    """The benchmark's rows (issue 12, item 4): the base rig, then one knob turned per row."""
    base = RigSpec(seed=seed)
    return [
        base,
        replace(base, name="width 0.03", bar_width=0.03),
        replace(base, name="width 0.12", bar_width=0.12),
        replace(base, name="sphere 40 px", sphere_image_radius_px=40.0),
        replace(base, name="sphere 160 px", sphere_image_radius_px=160.0),
        replace(base, name="aim sphere, tilt 0", aim="sphere", tilt_deg=0.0),
        replace(base, name="aim face, tilt 5", tilt_deg=5.0),
        replace(base, name="offset 0", sphere_offset_m=0.0),
        replace(base, name="offset 3 cm", sphere_offset_m=0.03),
        replace(base, name="blur 0.5 px", blur_px=0.5),
        replace(base, name="blur 1 px", blur_px=1.0),
        replace(base, name="4 pair frames", pair_frames=4),
        replace(base, name="8 pair frames", pair_frames=8),
        replace(base, name="dark studio", dark=True),
    ]
