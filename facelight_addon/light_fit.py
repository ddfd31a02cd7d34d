"""Near-field light reconstruction: the sphere centre and every LED bar's rectangle, fitted jointly
to the corners annotated (or detected) in the mirror-sphere photos.

Unknowns: the sphere centre c and, per bar, its centre t_b and a rotation (width and height are
measured). Residuals, all in pixels so that they weigh like the annotation noise they model:
- for each annotated corner, the image-space distance between the annotation and where the
  rectangle's corner reflects in that camera's sphere photo (`mirror_sphere.project_reflection`).
  The metric ray-to-corner distance would bias rectangles towards the sphere (physics.md);
- a weak prior turning each bar's normal towards the sphere centre (`normal_weight`, relative to
  reflected-ray angles; converted to pixels with the sphere's image radius): a 6 cm wide bar barely
  constrains its own yaw;
- the sphere's image circle in each view against the annotated circle (centre and radius).
A soft-L1 loss guards against mis-clicks. The Jacobian is finite-difference with the problem's
sparsity (each corner depends on c and its own bar only), so a 32-bar, 12-view fit costs about ten
residual evaluations per iteration.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from .camera import Camera, CameraStack
from .errors import FaceLightError
from .lights import CORNER_SIGNS, Rectangle
from .mirror_sphere import mirror_points, ray_sphere, reflect, reflected_rays, sphere_image_circle


#: outline points per view for the predicted image circle (a circle fit to the exact outline)
OUTLINE_POINTS = 90


@dataclass
class CornerObservations:
    """Annotated corners, one row each: camera index, bar index, corner index (0..3), pixel."""

    cam: np.ndarray
    bar: np.ndarray
    corner: np.ndarray
    uv: np.ndarray

    def __len__(self) -> int:
        return int(self.cam.size)

    @classmethod
    def from_annotations(cls, corners: dict, cameras: list[Camera], bar_names: list[str]) -> "CornerObservations":
        cam_index = {c.name: i for i, c in enumerate(cameras)}
        bar_index = {n: i for i, n in enumerate(bar_names)}
        rows = []
        for cam, per_bar in (corners or {}).items():
            if cam not in cam_index:
                raise FaceLightError(f"annotations name camera {cam!r}, which the capture lacks")
            for bar, quad in per_bar.items():
                if bar not in bar_index:
                    raise FaceLightError(f"annotations name bar {bar!r}, which the capture lacks")
                q = np.asarray(quad, dtype=np.float64)
                if q.shape != (4, 2) or not np.all(np.isfinite(q)):
                    raise FaceLightError(f"annotations corners.{cam}.{bar} must be 4 finite [u, v] pairs")
                for k in range(4):
                    rows.append((cam_index[cam], bar_index[bar], k, q[k, 0], q[k, 1]))
        a = np.array(rows, dtype=np.float64).reshape(-1, 5)
        return cls(a[:, 0].astype(int), a[:, 1].astype(int), a[:, 2].astype(int), a[:, 3:5].copy())


@dataclass
class LightFitOptions:
    normal_weight: float = 0.3  # prior on each bar's normal, relative to reflected-ray angles
    loss: str = "soft_l1"
    f_scale_px: float = 1.0  # residual size where the robust loss starts to flatten
    fit_sphere: bool = True  # refine the sphere centre jointly (else keep the initial one)
    circle_weight: float = 1.0  # weight of the outline circle residuals (pixels)
    max_nfev: int = 100  # per block solve
    outer_iterations: int = 8  # block sweeps (bars, then sphere)
    xtol: float = 1e-6  # per block solve: relative step (1e-6 of 1 m is a micrometre)
    ftol: float = 1e-6  # per block solve: relative cost change
    outer_tol: float = 1e-4  # stop when no parameter moved more than this (in 1 cm / 10 mrad / R/100 units)
    outlier_px: float = 3.0  # corners with a residual above this (and 4 robust sigmas) are flagged
    cond_limit: float = 1e12  # refuse a fit whose scaled Jacobian is worse conditioned than this
    max_distance_m: float = 50.0  # refuse bars placed farther than this from the sphere
    joint: bool = True  # after the block sweeps, one joint solve over the sphere and every bar
    joint_max_nfev: int = 50  # iterations of the joint solve
    joint_tol: float = 1e-7  # ... stops when the relative cost drop of a step is below this


@dataclass
class LightFitResult:
    """What the fit found and how well (a record, like scipy.optimize's results)."""

    sphere_center: np.ndarray
    rectangles: dict[str, Rectangle]
    residuals_px: np.ndarray  # (M,) per observed corner, in the order of `observations`
    observations: CornerObservations
    bar_rms_px: dict[str, float]
    bar_condition: dict[str, float]
    condition: float
    cost: float
    nfev: int
    status: int
    message: str
    success: bool
    outliers: list[tuple[str, str, int, float]]  # (camera, bar, corner, residual px)
    skipped_bars: list[str]
    time_s: float
    sphere_residual_px: dict[str, float] = field(default_factory=dict)
    image_radius_px: float = 0.0
    bar_names: list[str] = field(default_factory=list)  # the capture's bars (observations index them)
    edge_rms_px: dict[str, float] = field(default_factory=dict)  # outline stage: edge residual per bar
    edge_points: dict = field(default_factory=dict)  # outline stage: (camera, bar) -> edge points used
    stages: list[str] = field(default_factory=list)
    converged: bool = True  # False when the block sweeps stopped at their cap while still moving

    def summary(self) -> str:
        rms = float(np.sqrt(np.mean(self.residuals_px ** 2))) if len(self.residuals_px) else 0.0
        return (f"{len(self.rectangles)} bars from {len(self.observations)} corners: corner RMS {rms:.3f} px, "
                f"condition {self.condition:.3g}, {self.nfev} evaluations, {self.time_s:.2f} s"
                + (f", {len(self.outliers)} outlier corners" if self.outliers else ""))


# --- sphere ----------------------------------------------------------------------------------
def initial_sphere_center(cameras: list[Camera], circles: dict, radius: float) -> np.ndarray:
    """Each view's circle centre ray at the depth its image radius implies; least-squares point."""
    pts, weights = [], []
    for cam in cameras:
        if cam.name not in circles:
            continue
        (u, v), rho = circles[cam.name]["center"], float(circles[cam.name]["radius"])
        if rho <= 0:
            continue
        o, d = cam.rays(np.array([[u, v]]))
        f = 0.5 * (cam.K[0, 0] + cam.K[1, 1])
        depth = radius * np.sqrt(1.0 + (f / rho) ** 2)
        pts.append(o[0] + depth * d[0])
        weights.append(1.0)
    if not pts:
        raise FaceLightError("no view annotates the mirror sphere's outline (annotations 'sphere'): "
                             "cannot place the sphere")
    return np.average(np.array(pts), axis=0, weights=weights)


def _circle_residuals(center, cameras, circles, radius) -> np.ndarray:
    out = []
    for cam in cameras:
        if cam.name not in circles:
            continue
        c_pred, r_pred = sphere_image_circle(cam, center, radius, n=OUTLINE_POINTS)
        obs = circles[cam.name]
        out.extend([c_pred[0] - obs["center"][0], c_pred[1] - obs["center"][1], r_pred - obs["radius"]])
    return np.array(out, dtype=np.float64)


def fit_sphere_center(cameras: list[Camera], circles: dict, radius: float, init=None) -> tuple[np.ndarray, dict]:
    """Sphere centre from the outline circles of all views; returns (centre, per-view px error)."""
    c0 = initial_sphere_center(cameras, circles, radius) if init is None else np.asarray(init, dtype=np.float64)
    sol = least_squares(lambda c: _circle_residuals(c, cameras, circles, radius), c0, method="trf",
                        x_scale=radius, diff_step=1e-7)
    res = _circle_residuals(sol.x, cameras, circles, radius).reshape(-1, 3)
    names = [c.name for c in cameras if c.name in circles]
    return sol.x, {n: float(np.linalg.norm(r)) for n, r in zip(names, res)}


def image_radius_px(cameras: list[Camera], center, radius: float) -> dict[str, float]:
    """The sphere's image radius in each camera (pixels)."""
    return {c.name: sphere_image_circle(c, center, radius)[1] for c in cameras}


# --- bars ------------------------------------------------------------------------------------
def _kabsch(local: np.ndarray, world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid transform (R, t) with world ≈ R local + t, proper rotation."""
    lc, wc = local.mean(axis=0), world.mean(axis=0)
    H = (local - lc).T @ (world - wc)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ D @ U.T
    return R, wc - R @ lc


def _bar_frame(handed: float) -> np.ndarray:
    """Local corner coordinates use (width, height, normal) axes; a left-handed annotation order
    (normal = -(width x height)) is handled by mirroring the local normal axis."""
    return np.diag([1.0, 1.0, handed])


def initial_rectangle(cameras, obs: CornerObservations, b: int, width: float, height: float,
                      center, radius: float) -> tuple[Rectangle, float]:
    """A first guess of one bar from its corners' reflected rays: the corners' mean directions,
    the depth at which the known height subtends the observed angle, then a rigid fit.

    Returns the rectangle and its handedness (+1 when the normal towards the sphere is
    width x height, -1 when it is the opposite)."""
    sel = obs.bar == b
    dirs = np.zeros((4, 3))
    origins = np.zeros((4, 3))
    count = np.zeros(4)
    for i in np.unique(obs.cam[sel]):
        rows = sel & (obs.cam == i)
        p, _, r, hit = reflected_rays(cameras[i], obs.uv[rows], center, radius)
        for k, pk, rk, h in zip(obs.corner[rows], p, r, hit):
            if h:
                dirs[k] += rk
                origins[k] += pk
                count[k] += 1
    if np.any(count == 0):
        raise FaceLightError(f"bar {b}: some corners are never reflected on the sphere (pixels off the sphere's image)")
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    origins /= count[:, None]
    ang_h = 0.5 * (np.arccos(np.clip(dirs[0] @ dirs[3], -1, 1)) + np.arccos(np.clip(dirs[1] @ dirs[2], -1, 1)))
    depth = height / max(2.0 * np.tan(0.5 * ang_h), 1e-6)
    X = origins + depth * dirs
    w_axis = (X[1] - X[0]) + (X[2] - X[3])
    h_axis = (X[3] - X[0]) + (X[2] - X[1])
    to_sphere = np.asarray(center) - X.mean(axis=0)
    handed = 1.0 if np.dot(np.cross(w_axis, h_axis), to_sphere) >= 0 else -1.0
    local = np.column_stack([CORNER_SIGNS[:, 0] * width, CORNER_SIGNS[:, 1] * height, np.zeros(4)])
    local_h = local @ _bar_frame(handed)
    R, t = _kabsch(local_h, X)
    rot = R @ _bar_frame(handed)  # columns: width axis, height axis, normal towards the sphere
    return Rectangle(t, rot, width, height), handed


@dataclass
class BarData:
    """What one bar's residuals need once the sphere centre is given."""

    name: str
    width: float
    height: float
    R0: np.ndarray  # (3, 3) initial axes; the fit rotates them (det may be -1, see _bar_frame)
    t0: np.ndarray  # (3,) initial centre
    corner_cam: np.ndarray  # (m,) camera index of each annotated corner
    corner_idx: np.ndarray  # (m,) corner index 0..3
    corner_uv: np.ndarray  # (m, 2)
    corner_weight: float = 1.0
    # outline stage: pixels in a band around the reflection's outline and the fraction of the
    # bar's plateau radiance each shows (light_outline.py)
    edge_cam: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    edge_uv: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    edge_value: np.ndarray = field(default_factory=lambda: np.zeros(0))


def pixel_coverage(d: np.ndarray, nx: np.ndarray, ny: np.ndarray) -> np.ndarray:
    """Fraction of a unit pixel inside a half-plane whose border passes at signed distance `d`
    from the pixel centre (d > 0: the centre is inside) with unit normal (nx, ny): what a box
    filter of one pixel shows at a straight edge."""
    a = np.maximum(np.abs(nx), np.abs(ny))
    b = np.maximum(np.minimum(np.abs(nx), np.abs(ny)), 1e-12)
    half = 0.5 * (a + b)
    mid = 0.5 * (a - b)
    ad = np.abs(d)
    corner = np.maximum(half - ad, 0.0) ** 2 / (2.0 * a * b)  # the triangle cut off near a corner
    lin = 0.5 + d / a
    out = np.where(ad <= mid, lin, np.where(d > 0, 1.0 - corner, corner))
    return np.clip(out, 0.0, 1.0)


#: offset (pixels) of the extra rays that give each edge pixel its outline gradient
EDGE_GRADIENT_PX = 0.5


def signed_boundary_distance(a: np.ndarray, b: np.ndarray, w, h) -> np.ndarray:
    """Signed distance (outside > 0) from local points (a, b) to a w x h rectangle's border."""
    dx = np.abs(a) - 0.5 * w
    dy = np.abs(b) - 0.5 * h
    outside = np.hypot(np.maximum(dx, 0.0), np.maximum(dy, 0.0))
    return np.where((dx > 0) | (dy > 0), outside, np.maximum(dx, dy))


class LightModel:
    """Residuals of the light fit, in pixels, split by bar (see the module docstring).

    A bar's parameters p = (centre (3), rotation vector (3) applied to its initial axes)."""

    def __init__(self, cameras: list[Camera], radius: float, bars: list[BarData], circles: dict,
                 prior_px: float, circle_weight: float):
        self.cameras = cameras
        self.radius = radius
        self.bars = bars
        self.circles = circles
        self.prior_px = prior_px
        self.circle_weight = circle_weight
        self.stack = CameraStack(cameras)
        self.eyes = self.stack.centers
        self._cam_rays: list | None = None  # per bar: camera rays of its edge pixels (independent of c)
        self._rays_cache: dict = {}  # sphere centre (bytes) -> reflected edge rays, a few recent centres

    @staticmethod
    def rect(bar: BarData, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return p[:3], bar.R0 @ Rotation.from_rotvec(p[3:]).as_matrix()

    def _camera_rays(self) -> list:
        if self._cam_rays is None:
            offsets = np.array([[0.0, 0.0], [EDGE_GRADIENT_PX, 0.0], [0.0, EDGE_GRADIENT_PX]])
            out = []
            for bar in self.bars:
                k = bar.edge_uv.shape[0]
                o, d = np.empty((3, k, 3)), np.empty((3, k, 3))
                for ci in np.unique(bar.edge_cam):
                    rows = bar.edge_cam == ci
                    for m, off in enumerate(offsets):
                        o[m, rows], d[m, rows] = self.cameras[ci].rays(bar.edge_uv[rows] + off)
                out.append((o, d))
            self._cam_rays = out
        return self._cam_rays

    def edge_rays(self, c: np.ndarray) -> list:
        """Reflected rays of every bar's edge pixels at the centre and EDGE_GRADIENT_PX to the
        right and below; they depend on the sphere centre only (the camera rays are computed once,
        the reflections for the few most recent centres are kept)."""
        c = np.asarray(c, dtype=np.float64)
        key = c.tobytes()
        hit = self._rays_cache.get(key)
        if hit is not None:
            return hit
        rays = []
        for o, d in self._camera_rays():
            t, _ = ray_sphere(o, d, c, self.radius)
            p = o + t[..., None] * d
            rays.append((p, reflect(d, (p - c) / self.radius)))
        if len(self._rays_cache) >= 4:
            self._rays_cache.pop(next(iter(self._rays_cache)))
        self._rays_cache[key] = rays
        return rays

    def corner_pixels(self, bar: BarData, p: np.ndarray, c: np.ndarray) -> np.ndarray:
        t, R = self.rect(bar, p)
        local = CORNER_SIGNS[bar.corner_idx] * [bar.width, bar.height]
        X = t + local[:, :1] * R[:, 0] + local[:, 1:] * R[:, 1]
        P, _ = mirror_points(self.eyes[bar.corner_cam], c, self.radius, X)
        return self.stack.project(bar.corner_cam, P)

    def edge_residuals(self, j: int, p: np.ndarray, c: np.ndarray) -> np.ndarray:
        """Observed minus predicted coverage of each edge pixel (a coverage error of 0.01 is an
        edge displaced by about 0.01 px)."""
        bar = self.bars[j]
        if bar.edge_uv.shape[0] == 0:
            return np.zeros(0)
        o, r = self.edge_rays(c)[j]
        t, R = self.rect(bar, p)
        n = R[:, 2]
        denom = r @ n
        denom = np.where(np.abs(denom) > 1e-12, denom, np.copysign(1e-12, denom))
        dist = ((t - o) @ n) / denom
        q = o + dist[..., None] * r - t
        sd = signed_boundary_distance(q @ R[:, 0], q @ R[:, 1], bar.width, bar.height)  # (3, k) metres
        gu = (sd[1] - sd[0]) / EDGE_GRADIENT_PX
        gv = (sd[2] - sd[0]) / EDGE_GRADIENT_PX
        g = np.maximum(np.hypot(gu, gv), 1e-15)
        cover = pixel_coverage(-sd[0] / g, gu / g, gv / g)  # inside is sd < 0
        return bar.edge_value - cover

    def bar_residuals(self, j: int, p: np.ndarray, c: np.ndarray) -> np.ndarray:
        bar = self.bars[j]
        t, R = self.rect(bar, p)
        to_c = c - t
        to_c = to_c / np.linalg.norm(to_c)
        parts = [self.edge_residuals(j, p, c)]
        if bar.corner_uv.shape[0]:
            parts.append(bar.corner_weight * (self.corner_pixels(bar, p, c) - bar.corner_uv).ravel())
        parts.append(np.cross(R[:, 2], to_c) * self.prior_px)
        out = np.concatenate(parts)
        return np.where(np.isfinite(out), out, 1e4)  # a lost reflection must not poison the solver

    def all_residuals(self, P: np.ndarray, c: np.ndarray) -> np.ndarray:
        parts = [self.bar_residuals(j, P[j], c) for j in range(len(self.bars))]
        if self.circles:
            parts.append(self.circle_weight * _circle_residuals(c, self.cameras, self.circles, self.radius))
        out = np.concatenate(parts)
        return np.where(np.isfinite(out), out, 1e4)


#: absolute finite-difference steps: metres and radians (SciPy's relative steps vanish near 0)
FD_STEP_BAR = np.array([1e-7, 1e-7, 1e-7, 1e-7, 1e-7, 1e-7])
FD_STEP_SPHERE = 1e-8
#: trust-region scale of the bar parameters: 1 cm, 10 mrad
BAR_SCALE = np.array([0.01, 0.01, 0.01, 0.01, 0.01, 0.01])


def _dense_fd(fun, x, step) -> tuple[np.ndarray, int]:
    """Forward-difference Jacobian with absolute steps; returns (J, evaluations)."""
    f0 = fun(x)
    J = np.empty((f0.size, x.size))
    for k in range(x.size):
        xp = x.copy()
        xp[k] += step[k] if np.ndim(step) else step
        J[:, k] = (fun(xp) - f0) / (xp[k] - x[k])
    return J, x.size + 1


class _Counted:
    """fun/jac pair for least_squares with absolute-step finite differences and evaluation counts."""

    def __init__(self, fun, step):
        self.fun, self.step, self.evaluations = fun, step, 0
        self._last = (None, None)

    def residuals(self, x):
        f = self.fun(x)
        self.evaluations += 1
        self._last = (np.array(x, copy=True), f)
        return f

    def jac(self, x):
        lx, f0 = self._last
        if lx is None or not np.array_equal(lx, x):
            f0 = self.residuals(x)
        J = np.empty((f0.size, x.size))
        for k in range(x.size):
            xp = np.array(x, dtype=np.float64, copy=True)
            step = self.step[k] if np.ndim(self.step) else self.step
            xp[k] += step
            J[:, k] = (self.fun(xp) - f0) / step
            self.evaluations += 1
        return J


def solve_blocks(model: LightModel, c0: np.ndarray, P0: np.ndarray, fit_sphere: bool, opts: LightFitOptions):
    """Block-coordinate descent: every bar alone (its own trust region: a bar whose yaw is weakly
    determined still moves), then the sphere centre alone, until nothing moves.

    Returns (c, P, evaluations, outer iterations, messages, converged)."""
    c, P = c0.copy(), P0.copy()
    evaluations, messages = 0, []
    outer = 0
    if opts.outer_iterations <= 0:
        return c, P, evaluations, outer, messages, False
    for outer in range(1, opts.outer_iterations + 1):
        P_before, c_before = P.copy(), c.copy()
        for j in range(len(model.bars)):
            f = _Counted(lambda p, j=j: model.bar_residuals(j, p, c), FD_STEP_BAR)
            sol = least_squares(f.residuals, P[j], jac=f.jac, method="trf", loss=opts.loss, f_scale=opts.f_scale_px,
                                x_scale=BAR_SCALE, max_nfev=opts.max_nfev, xtol=opts.xtol, ftol=opts.ftol)
            P[j] = sol.x
            evaluations += f.evaluations
            if not sol.success:
                messages.append(f"{model.bars[j].name}: {sol.message}")
        if fit_sphere:
            f = _Counted(lambda cc: model.all_residuals(P, cc), np.full(3, FD_STEP_SPHERE))
            sol = least_squares(f.residuals, c, jac=f.jac, method="trf", loss=opts.loss, f_scale=opts.f_scale_px,
                                x_scale=model.radius * 0.01, max_nfev=opts.max_nfev, xtol=opts.xtol, ftol=opts.ftol)
            c = sol.x
            evaluations += f.evaluations
        moved_bar = np.max(np.abs((P - P_before) / BAR_SCALE))
        moved_sphere = np.max(np.abs(c - c_before)) / (model.radius * 0.01)
        moved = max(moved_bar, moved_sphere)
        if moved < opts.outer_tol:
            return c, P, evaluations, outer, messages, True
    messages.append(f"stopped after {outer} block sweeps while parameters still moved by {moved:.2g} "
                    f"(tolerance {opts.outer_tol:g}, in units of 1 cm / 10 mrad / R/100)")
    return c, P, evaluations, outer, messages, False


def _robust(r: np.ndarray, loss: str, f_scale: float) -> tuple[float, np.ndarray]:
    """SciPy's cost 0.5 sum f^2 rho(r^2 / f^2) and the IRLS weights rho'(z) of residuals r."""
    z = (r / f_scale) ** 2
    if loss == "linear":
        return 0.5 * float(np.sum(r * r)), np.ones_like(r)
    if loss == "soft_l1":
        q = np.sqrt(1.0 + z)
        return float(np.sum(f_scale ** 2 * (q - 1.0))), 1.0 / q
    if loss == "huber":
        big = z > 1.0
        rho = np.where(big, 2.0 * np.sqrt(z) - 1.0, z)
        return 0.5 * f_scale ** 2 * float(np.sum(rho)), np.where(big, 1.0 / np.sqrt(np.maximum(z, 1e-300)), 1.0)
    raise FaceLightError(f"light fit: loss {loss!r} is not supported by the joint solve (linear, soft_l1, huber)")


def solve_joint(model: LightModel, c0: np.ndarray, P0: np.ndarray, fit_sphere: bool, opts: LightFitOptions,
                max_iterations: int | None = None):
    """One least-squares problem over the sphere centre and every bar at once (damped Gauss-Newton
    on the robust cost, IRLS weights). A bar's residuals depend on its own 6 parameters and the
    centre only, so the Jacobian is block-diagonal plus 3 dense columns: the bar columns come
    from 6 grouped finite differences (the same column of every bar perturbed at once), the
    centre's from 3, and the normal equations are solved exactly by eliminating the bars (Schur
    complement on the centre). Bars and sphere are strongly coupled (a centre shift moves every
    reflection and the bars follow), which block sweeps resolve only slowly, and a bar's yaw is
    so weakly seen that an inexact (iterative) step hardly moves it: here all move together and
    every step is exact. Converged when a step moves no parameter by more than `outer_tol` (in
    units of 1 cm / 10 mrad / R/100) or the cost stops falling (relative change < joint_tol).

    Returns (c, P, evaluations, iterations, messages, converged)."""
    nb = len(model.bars)
    c = np.array(c0, dtype=np.float64)
    P = np.array(P0, dtype=np.float64)
    sc_c = model.radius * 0.01
    evaluations = 0

    def evaluate(P, c):
        blocks = [np.where(np.isfinite(r), r, 1e4) for r in (model.bar_residuals(j, P[j], c) for j in range(nb))]
        tail = (model.circle_weight * _circle_residuals(c, model.cameras, model.circles, model.radius)
                if (fit_sphere and model.circles) else np.zeros(0))
        return blocks, tail

    def cost_of(blocks, tail):
        return _robust(np.concatenate(blocks + [tail]), opts.loss, opts.f_scale_px)

    blocks, tail = evaluate(P, c)
    evaluations += 1
    cost, _ = cost_of(blocks, tail)
    lam = 1e-3
    messages, converged, it = [], False, 0
    for it in range(1, (max_iterations or opts.joint_max_nfev) + 1):
        # Jacobian in scaled units (1 cm, 10 mrad, R/100)
        Jb = [np.empty((b.size, 6)) for b in blocks]
        for k in range(6):
            h = FD_STEP_BAR[k]
            for j in range(nb):
                p = P[j].copy()
                p[k] += h
                r = model.bar_residuals(j, p, c)
                Jb[j][:, k] = np.where(np.isfinite(r), r - blocks[j], 0.0) / h * BAR_SCALE[k]
        evaluations += 6
        Jc = [np.zeros((b.size, 3)) for b in blocks]
        Jt = np.zeros((tail.size, 3))
        if fit_sphere:
            for k in range(3):
                cc = c.copy()
                cc[k] += FD_STEP_SPHERE
                bk, tk = evaluate(P, cc)
                for j in range(nb):
                    Jc[j][:, k] = (bk[j] - blocks[j]) / FD_STEP_SPHERE * sc_c
                if tail.size:
                    Jt[:, k] = (tk - tail) / FD_STEP_SPHERE * sc_c
            evaluations += 3
        _, w = cost_of(blocks, tail)
        wb = np.split(w, np.cumsum([b.size for b in blocks]))
        A = [J.T @ (wj[:, None] * J) for J, wj in zip(Jb, wb[:nb])]
        g = [J.T @ (wj * r) for J, wj, r in zip(Jb, wb[:nb], blocks)]
        B = [J.T @ (wj[:, None] * Jcj) for J, wj, Jcj in zip(Jb, wb[:nb], Jc)]
        C = sum(Jcj.T @ (wj[:, None] * Jcj) for Jcj, wj in zip(Jc, wb[:nb])) + Jt.T @ (wb[nb][:, None] * Jt)
        gc = sum(Jcj.T @ (wj * r) for Jcj, wj, r in zip(Jc, wb[:nb], blocks)) + Jt.T @ (wb[nb] * tail)
        while True:
            Ad = [a + lam * np.diag(np.diag(a) + 1e-12) for a in A]
            Ainv = [np.linalg.inv(a) for a in Ad]
            if fit_sphere:
                S = C + lam * np.diag(np.diag(C) + 1e-12) - sum(b.T @ ai @ b for b, ai in zip(B, Ainv))
                rhs = -gc + sum(b.T @ ai @ gj for b, ai, gj in zip(B, Ainv, g))
                dc = np.linalg.solve(S, rhs)
            else:
                dc = np.zeros(3)
            dP = np.array([ai @ (-gj - b @ dc) for ai, gj, b in zip(Ainv, g, B)])
            c_new, P_new = c + dc * sc_c, P + dP * BAR_SCALE
            b_new, t_new = evaluate(P_new, c_new)
            evaluations += 1
            cost_new, _ = cost_of(b_new, t_new)
            if np.isfinite(cost_new) and cost_new <= cost:
                break
            lam *= 10.0
            if lam > 1e8:
                break
        if not (np.isfinite(cost_new) and cost_new <= cost):
            converged = True  # no step lowers the cost: a minimum (to the finite-difference accuracy)
            break
        step = max(float(np.max(np.abs(dP))), float(np.max(np.abs(dc))))
        drop = (cost - cost_new) / max(cost, 1e-300)
        c, P, blocks, tail, cost = c_new, P_new, b_new, t_new, cost_new
        lam = max(lam * 0.3, 1e-9)
        if step < opts.outer_tol or drop < opts.joint_tol:
            converged = True
            break
    if not converged:
        messages.append(f"joint solve: stopped after {it} iterations while still moving")
    return c, P, evaluations, it, messages, converged


def solve_fit(model: LightModel, c0: np.ndarray, P0: np.ndarray, fit_sphere: bool, opts: LightFitOptions):
    """Block sweeps (`outer_iterations`, a robust start: every bar with its own trust region), then,
    with `joint`, the joint solve to convergence. Returns what `solve_blocks` returns; `outer`
    counts block sweeps plus joint iterations, and `converged` is the last solver's."""
    c, P, evals, outer, messages, converged = solve_blocks(model, c0, P0, fit_sphere, opts)
    if not opts.joint:
        return c, P, evals, outer, messages, converged
    if not converged:  # expected at the cap: the joint solve takes over from here
        messages = [m for m in messages if "block sweeps" not in m]
        messages.append(f"{outer} block sweeps (cap {opts.outer_iterations}), then the joint solve")
    c, P, e2, it, m2, converged = solve_joint(model, c, P, fit_sphere, opts)
    if converged:
        messages.append(f"joint solve converged in {it} iterations")
    return c, P, evals + e2, outer + it, messages + m2, converged


def _scaled_condition(J: np.ndarray) -> float:
    norms = np.linalg.norm(J, axis=0)
    if J.size == 0 or np.any(norms == 0):
        return float("inf")
    s = np.linalg.svd(J / norms, compute_uv=False)
    return float(s[0] / s[-1]) if s[-1] > 0 else float("inf")


def finish_fit(model: LightModel, c: np.ndarray, P: np.ndarray, fit_sphere: bool, opts: LightFitOptions,
               first_stage: "LightFitResult | None", obs: CornerObservations, bar_names: list[str],
               slot_of_bar: dict[int, int], evaluations: int, outer: int, messages: list[str], t0: float,
               stage: str, rho: float, skipped: list[str], converged: bool = True) -> LightFitResult:
    """Residual statistics, condition numbers, outliers and the result record."""
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(c))):
        raise FaceLightError("the light fit diverged (non-finite parameters); check the annotations")
    # condition: the whole problem's Jacobian, scaled by column (block structure, one bar at a time)
    blocks, bar_cond, edge_rms = [], {}, {}
    for j, bar in enumerate(model.bars):
        Jb, _ = _dense_fd(lambda p: model.bar_residuals(j, p, c), P[j], FD_STEP_BAR)
        bar_cond[bar.name] = _scaled_condition(Jb)
        blocks.append(Jb)
        e = model.edge_residuals(j, P[j], c)
        if e.size:
            edge_rms[bar.name] = float(np.sqrt(np.mean(e ** 2)))
    rows = sum(b.shape[0] for b in blocks)
    J = np.zeros((rows, 6 * len(blocks) + (3 if fit_sphere else 0)))
    r0 = 0
    for j, Jb in enumerate(blocks):
        J[r0 : r0 + Jb.shape[0], 6 * j : 6 * j + 6] = Jb
        r0 += Jb.shape[0]
    if fit_sphere:
        Jc, _ = _dense_fd(lambda cc: np.concatenate([model.bar_residuals(j, P[j], cc) for j in range(len(model.bars))]),
                          c, np.full(3, FD_STEP_SPHERE))
        J[:, -3:] = Jc
    cond = _scaled_condition(J)
    worst = max(bar_cond.values()) if bar_cond else 0.0
    if not np.isfinite(cond) or cond > opts.cond_limit or worst > opts.cond_limit:
        raise FaceLightError(f"the light fit is ill-conditioned (condition number {max(cond, worst):.3g} > "
                             f"{opts.cond_limit:.0e}): too few views or corners to place the bars; add views or annotations")
    # a bar its corners cannot place ends up anywhere (seen: 1e6 km for four coincident clicks,
    # condition only ~2e6): refuse implausible distances, naming the bar and its conditioning
    for j, bar in enumerate(model.bars):
        dist = float(np.linalg.norm(model.rect(bar, P[j])[0] - c))
        if not (2.0 * model.radius < dist < opts.max_distance_m):
            raise FaceLightError(f"bar {bar.name} lands {dist:.3g} m from the sphere, outside (2 R, "
                                 f"{opts.max_distance_m:g} m): its corners do not place it (condition number "
                                 f"{bar_cond.get(bar.name, float('inf')):.3g}); check its annotations or add views")
    per_corner = np.zeros(len(obs))
    for b, j in slot_of_bar.items():
        rows_b = np.flatnonzero(obs.bar == b)
        if rows_b.size:
            uv = model.corner_pixels(model.bars[j], P[j], c)
            per_corner[rows_b] = np.linalg.norm(uv - model.bars[j].corner_uv, axis=1)
    med = np.median(per_corner) if len(per_corner) else 0.0
    mad = 1.4826 * np.median(np.abs(per_corner - med)) + 1e-9 if len(per_corner) else 1.0
    flag = (per_corner > opts.outlier_px) & (per_corner > med + 4 * mad)
    outliers = [(model.cameras[obs.cam[m]].name, bar_names[obs.bar[m]], int(obs.corner[m]), float(per_corner[m]))
                for m in np.flatnonzero(flag)]
    rects, bar_rms = {}, {}
    for b, j in slot_of_bar.items():
        bar = model.bars[j]
        t, R = model.rect(bar, P[j])
        rects[bar.name] = Rectangle(t.copy(), R.copy(), bar.width, bar.height)
        sel = obs.bar == b
        keep = sel & ~flag
        vals = per_corner[keep] if keep.any() else per_corner[sel]
        bar_rms[bar.name] = float(np.sqrt(np.mean(vals ** 2))) if vals.size else edge_rms.get(bar.name, 0.0)
    sphere_res = {}
    if model.circles:
        rr = _circle_residuals(c, model.cameras, model.circles, model.radius).reshape(-1, 3)
        names = [cm.name for cm in model.cameras if cm.name in model.circles]
        sphere_res = {n: float(np.linalg.norm(v)) for n, v in zip(names, rr)}
    cost = 0.5 * float(np.sum(model.all_residuals(P, c) ** 2))
    stages = (first_stage.stages if first_stage else []) + [stage]
    prev_eval = first_stage.nfev if first_stage else 0
    return LightFitResult(
        sphere_center=c.copy(), rectangles=rects, residuals_px=per_corner, observations=obs, bar_rms_px=bar_rms,
        bar_condition=bar_cond, condition=cond, cost=cost, nfev=prev_eval + evaluations, status=outer,
        message="; ".join(messages) if messages else f"converged in {outer} block sweeps",
        success=all(("block sweeps" in m or "joint solve" in m) for m in messages), converged=converged, outliers=outliers, skipped_bars=skipped,
        time_s=time.perf_counter() - t0 + (first_stage.time_s if first_stage else 0.0),
        sphere_residual_px=sphere_res, image_radius_px=rho, bar_names=list(bar_names), edge_rms_px=edge_rms,
        stages=stages,
    )


def fit_lights(cameras: list[Camera], bar_names: list[str], bar_sizes: list[tuple[float, float]], radius: float,
               obs: CornerObservations, circles: dict, options: LightFitOptions | None = None,
               sphere_init=None) -> LightFitResult:
    """Stage 1: the sphere centre and every annotated bar from corners (see the module docstring)."""
    opts = options or LightFitOptions()
    t0 = time.perf_counter()
    if len(obs) == 0:
        raise FaceLightError("no bar corners are annotated: annotate or detect them first (calibrate --detect)")
    if sphere_init is not None:
        c0 = np.asarray(sphere_init, dtype=np.float64)
    elif circles:
        c0, _ = fit_sphere_center(cameras, circles, radius)
    else:
        raise FaceLightError("the sphere's outline is annotated in no view and no initial centre was given")
    rho_by_cam = image_radius_px(cameras, c0, radius)
    rho = float(np.mean([rho_by_cam[cameras[i].name] for i in np.unique(obs.cam)]))
    bar_ids = sorted(set(obs.bar.tolist()))
    skipped = [n for j, n in enumerate(bar_names) if j not in bar_ids]
    bars = []
    for b in bar_ids:
        rect, _ = initial_rectangle(cameras, obs, b, *bar_sizes[b], c0, radius)
        sel = obs.bar == b
        bars.append(BarData(bar_names[b], *bar_sizes[b], rect.rotation, rect.center, obs.cam[sel],
                            obs.corner[sel], obs.uv[sel]))
    model = LightModel(cameras, radius, bars, circles if opts.fit_sphere else {},
                       opts.normal_weight * 0.5 * rho, opts.circle_weight)
    P0 = np.array([np.concatenate([b.t0, np.zeros(3)]) for b in bars])
    c, P, evals, outer, messages, converged = solve_fit(model, c0, P0, opts.fit_sphere, opts)
    slot_of_bar = {b: j for j, b in enumerate(bar_ids)}
    return finish_fit(model, c, P, opts.fit_sphere, opts, None, obs, bar_names, slot_of_bar, evals, outer,
                      messages, t0, "corners", rho, skipped, converged)
