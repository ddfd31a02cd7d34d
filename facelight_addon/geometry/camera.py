"""OpenCV pinhole cameras with Brown-Conrady distortion, and their exact Blender equivalents.

Conventions (stated once):
- Pixel coordinates: OpenCV, x right, y down, the centre of pixel (i, j) at integer (j, i); the
  image spans [-0.5, W - 0.5] x [-0.5, H - 0.5].
- `world_to_camera` maps world points (Z up, metres) to OpenCV camera axes (x right, y down,
  z forward). Distortion (k1, k2, p1, p2, k3) acts on normalized coordinates x = X/Z, y = Y/Z.
- Blender cameras look down -Z with +Y up: camera_to_world(Blender) = camera_to_world(OpenCV) .
  diag(1, -1, -1, 1). Intrinsics follow Blender's viewplane computation (camera.cc,
  BKE_camera_params_compute_viewplane): with sensor fit F, `viewfac` = W (horizontal) or
  ycor * H (vertical), ycor = pixel_aspect_y / pixel_aspect_x:
  fx = lens * viewfac / sensor_F, fy = fx / ycor, where sensor_F is sensor_height for an
  explicit VERTICAL fit and sensor_width otherwise (AUTO included, BKE_camera_sensor_size),
  cx = (W - 1)/2 - shift_x * viewfac, cy = (H - 1)/2 + shift_y * viewfac / ycor.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..base.errors import FaceLightError

#: Blender's default sensor width; any value works, the lens is derived from it.
BLENDER_SENSOR_MM = 36.0
_OPENCV_TO_BLENDER_AXES = np.diag([1.0, -1.0, -1.0, 1.0])
#: Residual (normalized units, ~1e-5 px at f = 1000 px) above which undistortion has failed.
_UNDISTORT_FAIL = 1e-8
# A point whose depth is below this share of its distance lies on the camera plane: it has no
# image (dividing by a round-off depth gives pixels of 1e78), so it projects to NaN like one behind.
_PLANE_EPS = 1e-12


def brown_conrady(xy: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Brown-Conrady distortion of normalized coordinates (..., 2); `dist` is (5,) or one row of
    (k1, k2, p1, p2, k3) per point (..., 5)."""
    d = np.asarray(dist, dtype=np.float64)
    k1, k2, p1, p2, k3 = (d[..., i] for i in range(5))
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return np.stack([xd, yd], axis=-1)


@dataclass
class Camera:
    """One calibrated camera of a capture rig (float64 throughout)."""

    name: str
    width: int
    height: int
    K: np.ndarray  # (3, 3)
    world_to_camera: np.ndarray  # (4, 4), OpenCV axes
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(5))  # k1, k2, p1, p2, k3
    polarizer_angle_deg: float | None = None  # analyzer axis from image +x, counter-clockwise

    def __post_init__(self):
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        self.world_to_camera = np.asarray(self.world_to_camera, dtype=np.float64).reshape(4, 4)
        d = np.zeros(5)
        dist = np.asarray(self.distortion if self.distortion is not None else [], dtype=np.float64).ravel()
        d[: min(5, dist.size)] = dist[:5]
        self.distortion = d
        self.width = int(self.width)
        self.height = int(self.height)

    # --- extrinsics -----------------------------------------------------------------------
    @property
    def R(self) -> np.ndarray:
        return self.world_to_camera[:3, :3]

    @property
    def t(self) -> np.ndarray:
        return self.world_to_camera[:3, 3]

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates."""
        return -self.R.T @ self.t

    @property
    def camera_to_world(self) -> np.ndarray:
        out = np.eye(4)
        out[:3, :3] = self.R.T
        out[:3, 3] = self.center
        return out

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.distortion != 0.0))

    @property
    def cross_polarized(self) -> bool:
        return self.polarizer_angle_deg is not None

    # --- intrinsics -----------------------------------------------------------------------
    def distort_normalized(self, xy: np.ndarray) -> np.ndarray:
        """Apply Brown-Conrady distortion to normalized coordinates (N, 2)."""
        return brown_conrady(xy, self.distortion)

    def _distortion_jacobian(self, xy: np.ndarray) -> np.ndarray:
        k1, k2, p1, p2, k3 = self.distortion
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
        J = np.empty(xy.shape[:-1] + (2, 2))
        J[..., 0, 0] = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x
        J[..., 0, 1] = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
        J[..., 1, 0] = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
        J[..., 1, 1] = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x
        return J

    def undistort_normalized(self, xyd: np.ndarray, iterations: int = 20, tol: float = 1e-14) -> np.ndarray:
        """Invert the distortion by Newton's method (vectorized), starting from the distorted point.

        Points the distortion cannot reach (beyond the fold of a strong barrel polynomial, where
        no undistorted point maps to them) do not converge and come back as NaN rather than as a
        wrong point.
        """
        xyd = np.asarray(xyd, dtype=np.float64)
        if not self.has_distortion:
            return xyd.copy()
        xy = xyd.copy()
        for _ in range(iterations):
            res = self.distort_normalized(xy) - xyd
            if not (np.max(np.abs(res), initial=0.0) >= tol):  # NaN inputs stay NaN and stop too
                break
            J = self._distortion_jacobian(xy)
            det = J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]
            det = np.where(np.abs(det) < 1e-12, np.copysign(1e-12, det), det)
            dx = (J[..., 1, 1] * res[..., 0] - J[..., 0, 1] * res[..., 1]) / det
            dy = (-J[..., 1, 0] * res[..., 0] + J[..., 0, 0] * res[..., 1]) / det
            xy[..., 0] -= dx
            xy[..., 1] -= dy
        res = np.max(np.abs(self.distort_normalized(xy) - xyd), axis=-1)
        xy[~(res < _UNDISTORT_FAIL)] = np.nan
        return xy

    def pixels_to_normalized(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixel coordinates -> distorted normalized coordinates (skew included)."""
        uv = np.asarray(uv, dtype=np.float64)
        fx, s, cx = self.K[0]
        fy, cy = self.K[1, 1], self.K[1, 2]
        y = (uv[..., 1] - cy) / fy
        x = (uv[..., 0] - cx - s * y) / fx
        return np.stack([x, y], axis=-1)

    def normalized_to_pixels(self, xy: np.ndarray) -> np.ndarray:
        fx, s, cx = self.K[0]
        fy, cy = self.K[1, 1], self.K[1, 2]
        u = fx * xy[..., 0] + s * xy[..., 1] + cx
        v = fy * xy[..., 1] + cy
        return np.stack([u, v], axis=-1)

    def undistort_points(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels -> the pixels an ideal (undistorted) camera with the same K would see."""
        return self.normalized_to_pixels(self.undistort_normalized(self.pixels_to_normalized(uv)))

    def distort_points(self, uv_ideal: np.ndarray) -> np.ndarray:
        """Ideal pixels -> distorted pixels (the inverse of `undistort_points`)."""
        return self.normalized_to_pixels(self.distort_normalized(self.pixels_to_normalized(uv_ideal)))

    # --- projection -----------------------------------------------------------------------
    def world_to_camera_points(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, dtype=np.float64)
        return X @ self.R.T + self.t

    def project(self, X: np.ndarray, distort: bool = True) -> np.ndarray:
        """World points (..., 3) -> pixels (..., 2). Points behind the camera give NaN."""
        Xc = self.world_to_camera_points(X)
        z = Xc[..., 2]
        in_front = z > _PLANE_EPS * np.linalg.norm(Xc, axis=-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = Xc[..., :2] / np.where(in_front, z, np.nan)[..., None]
        if distort and self.has_distortion:
            xy = self.distort_normalized(xy)
        return self.normalized_to_pixels(xy)

    def depth(self, X: np.ndarray) -> np.ndarray:
        """Z depth (along the optical axis) of world points."""
        return self.world_to_camera_points(X)[..., 2]

    def unproject(self, uv: np.ndarray, depth: np.ndarray, distorted: bool = True) -> np.ndarray:
        """Pixels and Z depths -> world points."""
        xy = self.pixels_to_normalized(uv)
        if distorted:
            xy = self.undistort_normalized(xy)
        depth = np.asarray(depth, dtype=np.float64)
        Xc = np.concatenate([xy * depth[..., None], depth[..., None]], axis=-1)
        return (Xc - self.t) @ self.R

    def rays(self, uv: np.ndarray, distorted: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """World rays through pixels: origins (..., 3) (the camera centre) and unit directions."""
        xy = self.pixels_to_normalized(uv)
        if distorted:
            xy = self.undistort_normalized(xy)
        d_cam = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
        d = d_cam @ self.R  # R^T d_cam per row
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        origins = np.broadcast_to(self.center, d.shape).copy()
        return origins, d

    def pixel_grid(self) -> np.ndarray:
        """Pixel-centre coordinates (H, W, 2) of the whole image."""
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        return np.stack([u, v], axis=-1)

    def to_dict(self) -> dict:
        """The capture-format v1 camera entry."""
        return {
            "name": self.name,
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "distortion": self.distortion.tolist(),
            "world_to_camera": self.world_to_camera.tolist(),
            "polarizer": None if self.polarizer_angle_deg is None else {"angle_deg": float(self.polarizer_angle_deg)},
        }


class CameraStack:
    """Several cameras' parameters stacked, to project points seen by different cameras in one
    vectorized call (the light fit's inner loop)."""

    def __init__(self, cameras: list[Camera]):
        self.K = np.array([c.K for c in cameras])
        self.R = np.array([c.R for c in cameras])
        self.t = np.array([c.t for c in cameras])
        self.distortion = np.array([c.distortion for c in cameras])
        self.has_distortion = np.any(self.distortion != 0.0, axis=1)
        self.centers = np.array([c.center for c in cameras])

    def project(self, index: np.ndarray, X: np.ndarray) -> np.ndarray:
        """Pixels of world points X (N, 3), point i seen by camera index[i]; NaN behind."""
        Xc = np.einsum("nij,nj->ni", self.R[index], X) + self.t[index]
        z = Xc[:, 2]
        in_front = z > _PLANE_EPS * np.linalg.norm(Xc, axis=-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = Xc[:, :2] / np.where(in_front, z, np.nan)[:, None]
        if self.has_distortion[index].any():
            xy = brown_conrady(xy, self.distortion[index])
        K = self.K[index]
        u = K[:, 0, 0] * xy[:, 0] + K[:, 0, 1] * xy[:, 1] + K[:, 0, 2]
        v = K[:, 1, 1] * xy[:, 1] + K[:, 1, 2]
        return np.stack([u, v], axis=-1)


# --- Blender camera conversion ------------------------------------------------------------
@dataclass
class BlenderCameraParams:
    """What a Blender camera object + scene render settings need to reproduce a pinhole camera.

    Applied by the bpy side: `cam.data.lens`, `sensor_fit`, `sensor_width`, `sensor_height`,
    `shift_x`, `shift_y`; `scene.render.resolution_x/_y` (100 %), `pixel_aspect_x/_y`;
    `obj.matrix_world`. Distortion is not representable in Blender and is carried separately.
    """

    lens_mm: float
    sensor_fit: str  # 'HORIZONTAL' or 'VERTICAL'
    sensor_width_mm: float
    sensor_height_mm: float
    shift_x: float
    shift_y: float
    resolution_x: int
    resolution_y: int
    pixel_aspect_x: float
    pixel_aspect_y: float
    matrix_world: np.ndarray  # (4, 4) Blender camera-to-world


def _viewfac(fit: str, width: int, height: int, ycor: float) -> float:
    return float(width) if fit == "HORIZONTAL" else ycor * float(height)


def resolve_sensor_fit(fit: str, width: int, height: int, pixel_aspect_x: float, pixel_aspect_y: float) -> str:
    """Blender's AUTO rule: horizontal when the frame (pixel aspect included) is at least as wide as tall."""
    if fit in ("HORIZONTAL", "VERTICAL"):
        return fit
    return "HORIZONTAL" if pixel_aspect_x * width >= pixel_aspect_y * height else "VERTICAL"


def to_blender(cam: Camera, sensor_mm: float = BLENDER_SENSOR_MM) -> BlenderCameraParams:
    """Exact Blender equivalent of `cam` (distortion aside). Refuses skewed intrinsics."""
    fx, skew, cx = cam.K[0]
    fy, cy = cam.K[1, 1], cam.K[1, 2]
    if not (fx > 0 and fy > 0):
        raise FaceLightError(f"camera {cam.name!r}: focal lengths must be positive (fx={fx}, fy={fy})", "K")
    if abs(skew) > 1e-9 * fx:
        raise FaceLightError(f"camera {cam.name!r}: Blender cameras cannot represent skew (K[0][1]={skew})", "K")
    if cam.K[1, 0] != 0.0 or cam.K[2, 0] != 0.0 or cam.K[2, 1] != 0.0 or cam.K[2, 2] != 1.0:
        raise FaceLightError(f"camera {cam.name!r}: K must be upper triangular with K[2] = [0, 0, 1] "
                             f"(got {cam.K.tolist()})", "K")
    ycor = fx / fy  # pixel_aspect_y / pixel_aspect_x
    if ycor >= 1.0:
        ax, ay = 1.0, ycor
    else:
        ax, ay = 1.0 / ycor, 1.0
    fit = resolve_sensor_fit("AUTO", cam.width, cam.height, ax, ay)
    viewfac = _viewfac(fit, cam.width, cam.height, ycor)
    lens = fx * sensor_mm / viewfac
    shift_x = -(cx - (cam.width - 1) / 2.0) / viewfac
    shift_y = (cy - (cam.height - 1) / 2.0) * ycor / viewfac
    return BlenderCameraParams(
        lens_mm=lens,
        sensor_fit=fit,
        sensor_width_mm=sensor_mm,
        sensor_height_mm=sensor_mm,
        shift_x=shift_x,
        shift_y=shift_y,
        resolution_x=cam.width,
        resolution_y=cam.height,
        pixel_aspect_x=ax,
        pixel_aspect_y=ay,
        matrix_world=cam.camera_to_world @ _OPENCV_TO_BLENDER_AXES,
    )


def from_blender(
    name: str,
    p: BlenderCameraParams,
    distortion: np.ndarray | None = None,
    polarizer_angle_deg: float | None = None,
) -> Camera:
    """Inverse of `to_blender`: a pinhole camera from Blender camera settings.

    `matrix_world` must be a rigid transform (object scale is not allowed on cameras here).
    """
    ycor = p.pixel_aspect_y / p.pixel_aspect_x
    fit = resolve_sensor_fit(p.sensor_fit, p.resolution_x, p.resolution_y, p.pixel_aspect_x, p.pixel_aspect_y)
    # BKE_camera_sensor_size: only an explicit VERTICAL fit uses sensor_height; AUTO measures the
    # lens against sensor_width whichever side it ends up fitting.
    sensor = p.sensor_height_mm if p.sensor_fit == "VERTICAL" else p.sensor_width_mm
    viewfac = _viewfac(fit, p.resolution_x, p.resolution_y, ycor)
    fx = p.lens_mm * viewfac / sensor
    fy = fx / ycor
    cx = (p.resolution_x - 1) / 2.0 - p.shift_x * viewfac
    cy = (p.resolution_y - 1) / 2.0 + p.shift_y * viewfac / ycor
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    cam_to_world_cv = np.asarray(p.matrix_world, dtype=np.float64) @ _OPENCV_TO_BLENDER_AXES
    R = cam_to_world_cv[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6):
        raise FaceLightError(f"camera {name!r}: matrix_world is not a rotation (scaled or sheared camera object)")
    w2c = np.eye(4)
    w2c[:3, :3] = R.T
    w2c[:3, 3] = -R.T @ cam_to_world_cv[:3, 3]
    return Camera(name, p.resolution_x, p.resolution_y, K, w2c,
                  distortion if distortion is not None else np.zeros(5), polarizer_angle_deg)


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """world_to_camera (OpenCV axes) of a camera at `eye` looking at `target`, image up ~ `up`."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up, dtype=np.float64)
    x = np.cross(z, up)  # image +x (right) for +y down
    n = np.linalg.norm(x)
    if n < 1e-9:
        raise FaceLightError("look_at: view direction is parallel to up")
    x /= n
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    w2c = np.eye(4)
    w2c[:3, :3] = R
    w2c[:3, 3] = -R @ eye
    return w2c
