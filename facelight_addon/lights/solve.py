"""Near-field light reconstruction: the sphere centre and every LED bar's rectangle, fitted jointly
to the corners annotated (or detected) in the mirror-sphere photos.

Unknowns: the sphere centre c and, per bar, its centre t_b and a rotation (width and height are
measured). The cost is a chi^2: every residual is divided by the standard deviation of what it
measures, so the families weigh by their noise, not by their units:
- for each annotated corner, the image-space distance between the annotation and where the
  rectangle's corner reflects in that camera's sphere photo (`mirror_sphere.project_reflection`),
  over the corners' noise sigma (`corner_sigma_px`; estimated from the residuals by default).
  The metric ray-to-corner distance would bias rectangles towards the sphere (physics.md);
- a Gaussian prior on each bar's normal: the angle between the normal and the direction from
  the bar to the aim point (where the studio points its bars: the subject; by default the point
  the cameras' optical axes meet), over `normal_prior_deg` (5°). A 5 cm wide bar barely shows
  its own yaw, so something must hold it; a wide prior about the subject is what a studio's
  rig promises. (Towards the sphere, as physics.md once suggested, it is a bias: studios aim at
  the face, with tilts of a few degrees.)
- the sphere's image circle in each view against the annotated circle (centre and radius), in
  the corners' sigma (a dark studio has none: the centre then comes from the corners alone);
- with the outline stage (lights/outline.py), every pixel around every bar's reflection.
A soft-L1 loss (3 sigma) guards against mis-clicks. The Jacobian is finite-difference with the
problem's sparsity (each corner depends on c and its own bar only).
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from ..base.batched import inv_spd_batch
from ..base.errors import FaceLightError
from ..geometry.camera import Camera, CameraStack
from .mirror_sphere import mirror_points, reflected_rays, sphere_image_circle
from .model import CORNER_SIGNS, Rectangle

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
    # the normal prior: a Gaussian of this standard deviation (degrees) on the angle between each
    # bar's normal and the direction from the bar to the aim point; None or 0 switches it off
    normal_prior_deg: float | None = 5.0
    aim_point: tuple | None = None  # world point the bars face; None: where the cameras' optical axes meet
    # the corners' noise (pixels); None: estimated from the corner residuals (robust, corrected
    # for the fitted degrees of freedom), starting from `corner_sigma_start_px`, floored at
    # `corner_sigma_floor_px` (no photo places a corner better than ~1/50 px)
    corner_sigma_px: float | None = None
    corner_sigma_start_px: float = 0.5
    corner_sigma_floor_px: float = 1e-4
    loss: str = "soft_l1"
    f_scale: float = 3.0  # noise sigmas: where the robust loss starts to flatten
    fit_sphere: bool = True  # refine the sphere centre jointly (else keep the initial one)
    circle_weight: float = 1.0  # the outline circles' residuals against the corners' (both in pixels)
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

    def check(self) -> None:
        if self.normal_prior_deg is not None and not (np.isfinite(self.normal_prior_deg) and self.normal_prior_deg >= 0):
            raise FaceLightError(f"normal_prior_deg must be a non-negative number of degrees (got {self.normal_prior_deg})")
        if self.corner_sigma_px is not None and not self.corner_sigma_px > 0:
            raise FaceLightError(f"corner_sigma_px must be positive (got {self.corner_sigma_px})")
        if self.aim_point is not None:
            a = np.asarray(self.aim_point, dtype=np.float64)
            if a.shape != (3,) or not np.all(np.isfinite(a)):
                raise FaceLightError(f"aim_point must be three finite coordinates (got {self.aim_point!r})")

    @property
    def prior_sigma_rad(self) -> float | None:
        return float(np.radians(self.normal_prior_deg)) if self.normal_prior_deg else None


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
    edge_rms_px: dict[str, float] = field(default_factory=dict)  # outline stage: coverage residual RMS per bar
    edge_points: dict = field(default_factory=dict)  # outline stage: (camera, bar) -> pixels used
    stages: list[str] = field(default_factory=list)
    converged: bool = True  # False when the last solver stopped at its cap while still moving
    corner_sigma_px: float = 0.0  # the corners' noise the cost was weighted with
    corner_sigma_source: str = ""  # "given" or "estimated from the corner residuals"
    aim_point: np.ndarray | None = None  # the normal prior's aim point (None: no prior)
    aim_source: str = ""
    prior: dict = field(default_factory=dict)  # bar -> what the normal prior did to it (prior_effects)
    outline: dict = field(default_factory=dict)  # the outline stage's record (lights.outline)
    uncertainty: dict = field(default_factory=dict)  # bar -> its predicted 1-sigma errors (bar_uncertainty)

    @property
    def blur_px(self) -> dict[str, float]:
        """Camera name -> the mirror photos' blur (px) the outline stage found; {} without it."""
        return dict((self.outline or {}).get("blur_px") or {})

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


def nearest_point_to_rays(origins: np.ndarray, dirs: np.ndarray, what: str, cond_limit: float = 1e6) -> np.ndarray:
    """The point closest to rays (o_i, d_i) in least squares (physics.md); refuses rays too
    nearly parallel to meet (condition number above `cond_limit`)."""
    d = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    A = P.sum(axis=0)
    cond = float(np.linalg.cond(A))
    if not np.isfinite(cond) or cond > cond_limit:
        raise FaceLightError(f"{what}: the rays are too nearly parallel to meet (condition number {cond:.3g})")
    return np.linalg.solve(A, np.einsum("nij,nj->i", P, origins))


#: relative ridge of the aim-point solve towards a fallback point (the sphere centre): decides
#: only what the cameras' axes leave open (all views from one spot), ~1e-3 of a typical rig's
#: pull elsewhere
AIM_RIDGE = 1e-3


def cameras_aim_point(cameras: list[Camera], fallback) -> tuple[np.ndarray, str]:
    """Where the cameras' optical axes meet (least squares): the subject they frame. Where the
    axes leave a direction open (views from one spot, or one camera) a weak ridge towards
    `fallback` decides it; the returned text says when it did."""
    o = np.array([c.center for c in cameras])
    d = np.array([c.R[2] for c in cameras])  # OpenCV: the optical axis is the camera's +z
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    Pm = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    A = Pm.sum(axis=0)
    eps = AIM_RIDGE * np.trace(A) / 3.0
    f = np.asarray(fallback, dtype=np.float64)
    x = np.linalg.solve(A + eps * np.eye(3), np.einsum("nij,nj->i", Pm, o) + eps * f)
    lam = np.linalg.eigvalsh(A)
    if lam[0] < 100.0 * eps:
        return x, "where the cameras' optical axes meet (they leave a direction open: the sphere's position decides it)"
    return x, "where the cameras' optical axes meet"


def sphere_from_corners(cameras: list[Camera], obs: "CornerObservations") -> np.ndarray:
    """A first sphere centre without outline circles (a dark studio): the rays through each
    view's mean annotated corner meet near the centre (the reflections spread over the sphere's
    image); the joint fit refines it from the corners."""
    o, d = [], []
    for i in np.unique(obs.cam):
        ray_o, ray_d = cameras[i].rays(obs.uv[obs.cam == i].mean(axis=0, keepdims=True))
        o.append(ray_o[0])
        d.append(ray_d[0])
    if len(o) < 2:
        raise FaceLightError("the sphere's outline is annotated in no view and fewer than two views have corners: "
                             "cannot place the sphere (annotate its outline, or give an initial centre)")
    return nearest_point_to_rays(np.array(o), np.array(d), "the sphere from the corners' views")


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
    """What one bar's corner residuals need once the sphere centre is given."""

    name: str
    width: float
    height: float
    R0: np.ndarray  # (3, 3) initial axes; the fit rotates them (det may be -1, see _bar_frame)
    t0: np.ndarray  # (3,) initial centre
    corner_cam: np.ndarray  # (m,) camera index of each annotated corner
    corner_idx: np.ndarray  # (m,) corner index 0..3
    corner_uv: np.ndarray  # (m, 2)


class LightModel:
    """Residuals of the light fit in noise sigmas, split by bar (see the module docstring).

    A bar's parameters p = (centre (3), rotation vector (3) applied to its initial axes).
    `edges`: the outline stage's pixel model (lights.outline.OutlineEdges), or None; it gives each
    bar's pixel residuals, already in its own sigmas."""

    def __init__(self, cameras: list[Camera], radius: float, bars: list[BarData], circles: dict,
                 aim_point: np.ndarray | None, prior_sigma_rad: float | None, corner_sigma_px: float,
                 circle_weight: float = 1.0, edges=None):
        self.cameras = cameras
        self.radius = radius
        self.bars = bars
        self.circles = circles
        self.aim_point = None if aim_point is None else np.asarray(aim_point, dtype=np.float64)
        self.prior_sigma = prior_sigma_rad if (prior_sigma_rad and self.aim_point is not None) else None
        self.corner_sigma = float(corner_sigma_px)
        self.circle_weight = circle_weight
        self.edges = edges
        self.stack = CameraStack(cameras)
        self.eyes = self.stack.centers

    @staticmethod
    def rect(bar: BarData, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return p[:3], bar.R0 @ Rotation.from_rotvec(p[3:]).as_matrix()

    @contextlib.contextmanager
    def frozen(self):
        """Finite differences about the last point evaluated: the outline stage keeps that point's
        nuisance columns (variable projection with a frozen basis) and recomputes only the
        coverage, a fifth of its work."""
        freeze = getattr(self.edges, "freeze", None)
        if freeze is None:
            yield
            return
        with freeze():
            yield

    def corner_pixels(self, bar: BarData, p: np.ndarray, c: np.ndarray) -> np.ndarray:
        t, R = self.rect(bar, p)
        local = CORNER_SIGNS[bar.corner_idx] * [bar.width, bar.height]
        X = t + local[:, :1] * R[:, 0] + local[:, 1:] * R[:, 1]
        P, _ = mirror_points(self.eyes[bar.corner_cam], c, self.radius, X)
        return self.stack.project(bar.corner_cam, P)

    def corner_residuals(self, j: int, p: np.ndarray, c: np.ndarray) -> np.ndarray:
        """Predicted minus annotated corner pixels (px), flattened."""
        bar = self.bars[j]
        if not bar.corner_uv.shape[0]:
            return np.zeros(0)
        return (self.corner_pixels(bar, p, c) - bar.corner_uv).ravel()

    def prior_residuals(self, j: int, p: np.ndarray) -> np.ndarray:
        """n x (unit direction to the aim point) over the prior's sigma: its length is the sine
        of the angle between the normal and the aim, in prior sigmas."""
        if self.prior_sigma is None:
            return np.zeros(0)
        t, R = self.rect(self.bars[j], p)
        to_aim = self.aim_point - t
        to_aim = to_aim / np.linalg.norm(to_aim)
        return np.cross(R[:, 2], to_aim) / self.prior_sigma

    def data_residuals(self, j: int, p: np.ndarray, c: np.ndarray) -> np.ndarray:
        """Everything but the prior, in sigmas: the outline pixels, then the corners."""
        parts = [] if self.edges is None else [self.edges.residuals(j, self.rect(self.bars[j], p), c)]
        parts.append(self.corner_residuals(j, p, c) / self.corner_sigma)
        return np.concatenate(parts)

    def bar_residuals(self, j: int, p: np.ndarray, c: np.ndarray) -> np.ndarray:
        out = np.concatenate([self.data_residuals(j, p, c), self.prior_residuals(j, p)])
        return np.where(np.isfinite(out), out, 1e4)  # a lost reflection must not poison the solver

    def circle_residuals(self, c: np.ndarray) -> np.ndarray:
        if not self.circles:
            return np.zeros(0)
        return self.circle_weight * _circle_residuals(c, self.cameras, self.circles, self.radius) / self.corner_sigma

    def all_residuals(self, P: np.ndarray, c: np.ndarray) -> np.ndarray:
        parts = [self.bar_residuals(j, P[j], c) for j in range(len(self.bars))] + [self.circle_residuals(c)]
        out = np.concatenate(parts)
        return np.where(np.isfinite(out), out, 1e4)


#: absolute finite-difference steps: metres and radians (SciPy's relative steps vanish near 0)
FD_STEP_BAR = np.array([1e-7, 1e-7, 1e-7, 1e-7, 1e-7, 1e-7])
FD_STEP_SPHERE = 1e-8
#: trust-region scale of the bar parameters: 1 cm, 10 mrad
BAR_SCALE = np.array([0.01, 0.01, 0.01, 0.01, 0.01, 0.01])


def _dense_fd(fun, x, step, model: "LightModel | None" = None) -> tuple[np.ndarray, int]:
    """Forward-difference Jacobian with absolute steps (about x's own evaluation, frozen when
    `model` is given: LightModel.frozen); returns (J, evaluations)."""
    f0 = fun(x)
    J = np.empty((f0.size, x.size))
    with model.frozen() if model is not None else contextlib.nullcontext():
        for k in range(x.size):
            xp = x.copy()
            xp[k] += step[k] if np.ndim(step) else step
            J[:, k] = (fun(xp) - f0) / (xp[k] - x[k])
    return J, x.size + 1


class _Counted:
    """fun/jac pair for least_squares with absolute-step finite differences and evaluation counts."""

    def __init__(self, fun, step, model: "LightModel | None" = None):
        self.fun, self.step, self.evaluations, self.model = fun, step, 0, model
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
        with self.model.frozen() if self.model is not None else contextlib.nullcontext():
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
            f = _Counted(lambda p, j=j: model.bar_residuals(j, p, c), FD_STEP_BAR, model)
            sol = least_squares(f.residuals, P[j], jac=f.jac, method="trf", loss=opts.loss, f_scale=opts.f_scale,
                                x_scale=BAR_SCALE, max_nfev=opts.max_nfev, xtol=opts.xtol, ftol=opts.ftol)
            P[j] = sol.x
            evaluations += f.evaluations
            if not sol.success:
                messages.append(f"{model.bars[j].name}: {sol.message}")
        if fit_sphere:
            f = _Counted(lambda cc: model.all_residuals(P, cc), np.full(3, FD_STEP_SPHERE), model)
            sol = least_squares(f.residuals, c, jac=f.jac, method="trf", loss=opts.loss, f_scale=opts.f_scale,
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
        tail = model.circle_residuals(c) if fit_sphere else np.zeros(0)
        return blocks, tail

    def cost_of(blocks, tail):
        return _robust(np.concatenate(blocks + [tail]), opts.loss, opts.f_scale)

    blocks, tail = evaluate(P, c)
    evaluations += 1
    cost, _ = cost_of(blocks, tail)
    lam = 1e-3
    messages, converged, it = [], False, 0
    for it in range(1, (max_iterations or opts.joint_max_nfev) + 1):
        # Jacobian in scaled units (1 cm, 10 mrad, R/100)
        Jb = [np.empty((b.size, 6)) for b in blocks]
        Jc = [np.zeros((b.size, 3)) for b in blocks]
        Jt = np.zeros((tail.size, 3))
        with model.frozen():  # about the point `blocks` was evaluated at
            for k in range(6):
                h = FD_STEP_BAR[k]
                for j in range(nb):
                    p = P[j].copy()
                    p[k] += h
                    r = model.bar_residuals(j, p, c)
                    Jb[j][:, k] = np.where(np.isfinite(r), r - blocks[j], 0.0) / h * BAR_SCALE[k]
            evaluations += 6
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
            Ainv = list(inv_spd_batch(np.stack(Ad)))  # one LAPACK call per bar was slow under load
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
    if not converged and opts.outer_iterations > 0:  # expected at the cap: the joint solve takes over from here
        messages = [m for m in messages if "block sweeps" not in m]
        messages.append(f"{outer} block sweeps (cap {opts.outer_iterations}), then the joint solve")
    c, P, e2, it, m2, converged = solve_joint(model, c, P, fit_sphere, opts)
    if converged:
        messages.append(f"joint solve converged in {it} iterations")
    return c, P, evals + e2, outer + it, messages + m2, converged


#: a bar whose least determined tilt takes more than this share of its information from the normal
#: prior has that tilt set by the prior, not by its reflections (thin reflections: their width is eliminated
#: as a nuisance, lights.outline.WIDTH_STEP, so a turn about the bar's long axis is not seen)
PRIOR_HELD_SHARE = 0.5


#: singular values of a column-scaled Jacobian below this fraction of the largest leave their
#: direction undetermined: its variance is taken at that floor (a huge but finite number), so
#: (J^T J)^-1 never goes indefinite on a nearly singular bar (inv(J^T J) squares the condition)
COVARIANCE_RCOND = 1e-8


def _pose_covariance(J: np.ndarray) -> np.ndarray | None:
    """(J^T J)^-1 by the SVD of J scaled by column; None when J holds no information."""
    if J.size == 0 or not np.all(np.isfinite(J)):
        return None
    norms = np.linalg.norm(J, axis=0)
    if not np.all(norms > 0):
        return None
    _, sv, Vt = np.linalg.svd(J / norms, full_matrices=False)
    sv = np.maximum(sv, COVARIANCE_RCOND * sv[0])
    cov_scaled = (Vt.T / sv ** 2) @ Vt
    return cov_scaled / np.outer(norms, norms)


def bar_uncertainty(model: "LightModel", j: int, p: np.ndarray, c: np.ndarray, Jb: np.ndarray) -> dict:
    """What bar j's own data predict of its errors (lights.json `uncertainty`, 1 sigma): the
    covariance (Jb^T Jb)^-1 of its 6 pose parameters (Jb: the Jacobian of its whitened residuals,
    corners, outline pixels, then the prior's 3 rows; the Gauss-Newton posterior with the sphere
    held, whose own error is a micrometre on the matrix) carried to its corners (RMS, mm), its
    centre along the line from the sphere (depth, mm) and across it (per axis, mm), and its normal
    (the RMS of its two tilts, degrees). The same without the prior's rows gives the normal from
    the data alone, and the prior's share of the information of the bar's least determined tilt
    (`normal_prior_share`: 1 - var_with_prior / var_data_only along that tilt)."""
    bar = model.bars[j]
    n_prior = 3 if model.prior_sigma else 0
    cov = _pose_covariance(Jb)
    if cov is None:
        return {"corner_mm": None, "depth_mm": None, "lateral_mm": None, "normal_deg": None,
                "normal_data_only_deg": None, "normal_prior_share": None}
    local = CORNER_SIGNS * [bar.width, bar.height]

    def pose(q):
        t, R = model.rect(bar, q)
        return np.concatenate([(t + local @ R[:, :2].T).ravel(), R[:, 2]])

    f0 = pose(p)
    G = np.empty((f0.size, 6))
    for k in range(6):
        q = p.copy()
        q[k] += 1e-6
        G[:, k] = (pose(q) - f0) / 1e-6
    _, R = model.rect(bar, p)
    Gn = R[:, :2].T @ G[12:]  # the normal's two tilts (towards the width and the height axes)
    tilt = Gn @ cov @ Gn.T
    axis = (p[:3] - c) / max(float(np.linalg.norm(p[:3] - c)), 1e-12)
    ct = cov[:3, :3]
    depth = float(axis @ ct @ axis)
    out = {"corner_mm": 1e3 * float(np.sqrt(max(np.trace(G[:12] @ cov @ G[:12].T), 0.0) / 4.0)),
           "depth_mm": 1e3 * float(np.sqrt(max(depth, 0.0))),
           "lateral_mm": 1e3 * float(np.sqrt(max(np.trace(ct) - depth, 0.0) / 2.0)),
           "normal_deg": float(np.degrees(np.sqrt(max(np.trace(tilt), 0.0) / 2.0)))}
    if not n_prior:
        out.update(normal_data_only_deg=out["normal_deg"], normal_prior_share=0.0)
        return {k: _determined(k, v) for k, v in out.items()}
    data_cov = _pose_covariance(Jb[: Jb.shape[0] - n_prior])
    if data_cov is None:
        out.update(normal_data_only_deg=None, normal_prior_share=1.0)
        return {k: _determined(k, v) for k, v in out.items()}
    tilt_data = Gn @ data_cov @ Gn.T
    out["normal_data_only_deg"] = float(np.degrees(np.sqrt(max(np.trace(tilt_data), 0.0) / 2.0)))
    w, V = np.linalg.eigh(tilt)
    weakest = V[:, -1]  # the least determined tilt (with the prior)
    var_data = float(weakest @ tilt_data @ weakest)
    out["normal_prior_share"] = float(np.clip(1.0 - w[-1] / var_data, 0.0, 1.0)) if var_data > 0 else 0.0
    return {k: _determined(k, v) for k, v in out.items()}


def _determined(key: str, value):
    """None for a figure the data leave open (beyond a kilometre or a right angle, or not finite)."""
    if value is None or not np.isfinite(value):
        return None
    return None if value > (90.0 if key.endswith("_deg") else 1e6) else value


def _scaled_condition(J: np.ndarray) -> float:
    norms = np.linalg.norm(J, axis=0)
    if J.size == 0 or np.any(norms == 0):
        return float("inf")
    s = np.linalg.svd(J / norms, compute_uv=False)
    return float(s[0] / s[-1]) if s[-1] > 0 else float("inf")


def estimate_corner_sigma(model: LightModel, P: np.ndarray, c: np.ndarray, floor: float) -> float | None:
    """The corners' noise (px) from the fit's corner residuals: 1.4826 x their median absolute
    component (robust to mis-clicks), corrected for the degrees of freedom the fit spent
    (sqrt(n / (n - dof)), 6 per bar and 3 for the sphere), floored. None when there are too
    few residuals to tell."""
    r = np.concatenate([model.corner_residuals(j, P[j], c) for j in range(len(model.bars))])
    r = r[np.isfinite(r)]
    dof = 6 * len(model.bars) + 3
    if r.size <= dof + 4:
        return None
    sigma = 1.4826 * float(np.median(np.abs(r))) * np.sqrt(r.size / (r.size - dof))
    return max(sigma, floor)


def adapt_corner_sigma(model: LightModel, c, P, fit_sphere: bool, opts: LightFitOptions, evaluations: int,
                       outer: int, messages: list[str], converged: bool):
    """With `corner_sigma_px` unset, re-weigh the fit by the corners' noise its own residuals
    show (estimate_corner_sigma) and solve again (joint, warm), until the estimate settles
    within a factor 1.5: the prior's pull on a bar is its weight against the corners', so a
    prior sized for half-pixel clicks would bias exact corners. Returns the solver's tuple plus
    the final sigma and its source."""
    if opts.corner_sigma_px is not None:
        return c, P, evaluations, outer, messages, converged, model.corner_sigma, "given"
    for _ in range(5):
        est = estimate_corner_sigma(model, P, c, opts.corner_sigma_floor_px)
        if est is None:
            return c, P, evaluations, outer, messages, converged, model.corner_sigma, \
                "assumed (too few corners to estimate it)"
        if abs(np.log(est / model.corner_sigma)) < np.log(1.5):
            break
        model.corner_sigma = est
        c, P, e2, it2, m2, converged = solve_joint(model, c, P, fit_sphere, opts)
        evaluations, outer = evaluations + e2, outer + it2
        messages = [m for m in messages if not m.startswith("joint solve")] + m2 + (
            [f"joint solve converged in {it2} iterations, re-weighted by the corners' noise"] if converged else [])
    return c, P, evaluations, outer, messages, converged, model.corner_sigma, "estimated from the corner residuals"


def prior_effects(model: LightModel, P: np.ndarray, c: np.ndarray) -> dict:
    """What the normal prior does to each bar (lights.json `prior`): the angle between the fitted
    normal and the aim (`aim_offset_deg`), the prior's share of the bar's cost, and how far the
    bar would move with the prior off: the Gauss-Newton step of the data alone from the fit,
    dp = (J_d^T J_d)^+ J_p^T r_p (the data gradient balances the prior's there), as the largest
    corner move (mm) and the normal's turn (deg). A bar the data alone cannot hold (the step
    exceeds 10 cm or 10°) is flagged `held_by_prior`."""
    out = {}
    if model.prior_sigma is None:
        return out
    for j, bar in enumerate(model.bars):
        p = P[j]
        Jd, _ = _dense_fd(lambda q: model.data_residuals(j, q, c), p, FD_STEP_BAR, model)
        Jp, _ = _dense_fd(lambda q: model.prior_residuals(j, q), p, FD_STEP_BAR)
        rd, rp = model.data_residuals(j, p, c), model.prior_residuals(j, p)
        dp = np.linalg.lstsq(Jd.T @ Jd, Jp.T @ rp, rcond=1e-12)[0] if Jd.size else np.zeros(6)
        t, R = model.rect(bar, p)
        t2, R2 = model.rect(bar, p + dp)
        local = CORNER_SIGNS * [bar.width, bar.height]
        move = np.linalg.norm((t2 + local @ R2[:, :2].T) - (t + local @ R[:, :2].T), axis=1).max()
        turn = np.degrees(np.arccos(np.clip(R[:, 2] @ R2[:, 2], -1.0, 1.0)))
        aim = model.aim_point - t
        offset = np.degrees(np.arccos(np.clip(R[:, 2] @ aim / np.linalg.norm(aim), -1.0, 1.0)))
        total = float(rd @ rd + rp @ rp)
        out[bar.name] = {"aim_offset_deg": float(offset), "prior_cost_share": float(rp @ rp) / total if total > 0 else 0.0,
                         "shift_without_prior_mm": 1e3 * float(move), "turn_without_prior_deg": float(turn),
                         "held_by_prior": bool(move > 0.1 or turn > 10.0)}
    return out


def finish_fit(model: LightModel, c: np.ndarray, P: np.ndarray, fit_sphere: bool, opts: LightFitOptions,
               first_stage: "LightFitResult | None", obs: CornerObservations, bar_names: list[str],
               slot_of_bar: dict[int, int], evaluations: int, outer: int, messages: list[str], t0: float,
               stage: str, rho: float, skipped: list[str], converged: bool = True,
               sigma_source: str = "", aim_source: str = "") -> LightFitResult:
    """Residual statistics, condition numbers, outliers, the prior's effects and the record."""
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(c))):
        raise FaceLightError("the light fit diverged (non-finite parameters); check the annotations")
    # condition: the whole problem's Jacobian, scaled by column (block structure, one bar at a time)
    blocks, bar_cond, edge_rms, uncertainty = [], {}, {}, {}
    for j, bar in enumerate(model.bars):
        Jb, _ = _dense_fd(lambda p: model.bar_residuals(j, p, c), P[j], FD_STEP_BAR, model)
        bar_cond[bar.name] = _scaled_condition(Jb)
        uncertainty[bar.name] = bar_uncertainty(model, j, P[j], c, Jb)
        blocks.append(Jb)
        if model.edges is not None:
            rms = model.edges.coverage_rms(j, model.rect(bar, P[j]), c)
            if rms is not None:
                edge_rms[bar.name] = rms
    rows = sum(b.shape[0] for b in blocks)
    J = np.zeros((rows, 6 * len(blocks) + (3 if fit_sphere else 0)))
    r0 = 0
    for j, Jb in enumerate(blocks):
        J[r0 : r0 + Jb.shape[0], 6 * j : 6 * j + 6] = Jb
        r0 += Jb.shape[0]
    if fit_sphere:
        Jc, _ = _dense_fd(lambda cc: np.concatenate([model.bar_residuals(j, P[j], cc) for j in range(len(model.bars))]),
                          c, np.full(3, FD_STEP_SPHERE), model)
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
        bar_rms[bar.name] = float(np.sqrt(np.mean(vals ** 2))) if vals.size else 0.0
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
        stages=stages, corner_sigma_px=float(model.corner_sigma), corner_sigma_source=sigma_source,
        aim_point=None if model.prior_sigma is None else model.aim_point.copy(), aim_source=aim_source,
        prior=prior_effects(model, P, c), uncertainty=uncertainty,
    )


def resolve_aim_point(cameras: list[Camera], opts: LightFitOptions, aim_point=None,
                      fallback=None) -> tuple[np.ndarray | None, str]:
    """The normal prior's aim point and where it came from: `opts.aim_point`, then the caller's
    `aim_point` (e.g. the subject mesh's centre), then where the cameras' optical axes meet
    (`fallback`, the first sphere centre, decides what the axes leave open)."""
    if not opts.prior_sigma_rad:
        return None, "no normal prior"
    if opts.aim_point is not None:
        return np.asarray(opts.aim_point, dtype=np.float64), "given (aim_point)"
    if aim_point is not None:
        a = np.asarray(aim_point, dtype=np.float64)
        if a.shape != (3,) or not np.all(np.isfinite(a)):
            raise FaceLightError(f"the aim point must be three finite coordinates (got {aim_point!r})")
        return a, "given by the caller"
    return cameras_aim_point(cameras, np.zeros(3) if fallback is None else fallback)


def fit_lights(cameras: list[Camera], bar_names: list[str], bar_sizes: list[tuple[float, float]], radius: float,
               obs: CornerObservations, circles: dict, options: LightFitOptions | None = None,
               sphere_init=None, aim_point=None) -> LightFitResult:
    """Stage 1: the sphere centre and every annotated bar from corners (see the module docstring).
    `aim_point`: where the bars are aimed (the subject), unless `options.aim_point` says; by
    default where the cameras' optical axes meet."""
    opts = options or LightFitOptions()
    opts.check()
    t0 = time.perf_counter()
    if len(obs) == 0:
        raise FaceLightError("no bar corners are annotated: annotate or detect them first (calibrate --detect)")
    if sphere_init is not None:
        c0 = np.asarray(sphere_init, dtype=np.float64)
    elif circles:
        c0, _ = fit_sphere_center(cameras, circles, radius)
    elif opts.fit_sphere:
        c0 = sphere_from_corners(cameras, obs)  # a dark studio: no silhouette to click
    else:
        raise FaceLightError("the sphere's outline is annotated in no view and no initial centre was given")
    aim, aim_source = resolve_aim_point(cameras, opts, aim_point, c0)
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
    sigma0 = opts.corner_sigma_px or opts.corner_sigma_start_px
    model = LightModel(cameras, radius, bars, circles if opts.fit_sphere else {}, aim, opts.prior_sigma_rad,
                       sigma0, opts.circle_weight)
    P0 = np.array([np.concatenate([b.t0, np.zeros(3)]) for b in bars])
    c, P, evals, outer, messages, converged = solve_fit(model, c0, P0, opts.fit_sphere, opts)
    c, P, evals, outer, messages, converged, _, source = adapt_corner_sigma(model, c, P, opts.fit_sphere, opts, evals,
                                                                           outer, messages, converged)
    slot_of_bar = {b: j for j, b in enumerate(bar_ids)}
    return finish_fit(model, c, P, opts.fit_sphere, opts, None, obs, bar_names, slot_of_bar, evals, outer,
                      messages, t0, "corners", rho, skipped, converged, source, aim_source)
