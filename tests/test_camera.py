"""Core camera model: projection round trips, distortion inversion, rays, and the exact
OpenCV <-> Blender intrinsics conversion (no bpy here; see test_camera_blender.py for the check
against Blender itself)."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from facelight_addon.base.errors import FaceLightError  # noqa: E402
from facelight_addon.geometry.camera import (  # noqa: E402
    BlenderCameraParams,
    Camera,
    from_blender,
    look_at,
    resolve_sensor_fit,
    to_blender,
)

# Typical machine-vision lenses (k1, k2, p1, p2, k3) with the focal length they come with, in
# pixels, for a 2448 x 2048 sensor: a wide 8 mm lens with strong barrel distortion, a 16 mm lens
# with mild barrel distortion, and a tele lens with slight pincushion and decentring.
LENSES = {
    "wide_barrel": (1700.0, [-0.28, 0.09, 1.2e-3, -6.0e-4, -0.012]),
    "mild_barrel": (2900.0, [-0.06, 0.015, -3.0e-4, 2.0e-4, 0.0]),
    "pincushion": (5200.0, [0.11, -0.35, 8.0e-4, 5.0e-4, 1.1]),
}
W, H = 2448, 2048


def _camera(fx, dist, fy=None, cx=None, cy=None, width=W, height=H, eye=(0.4, -1.1, 0.3)):
    fy = fx if fy is None else fy
    cx = (width - 1) / 2 + 13.7 if cx is None else cx
    cy = (height - 1) / 2 - 8.2 if cy is None else cy
    K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
    return Camera("cam", width, height, K, look_at(eye, (0.0, 0.0, 0.1)), dist)


def _image_samples(cam, step=16):
    """Pixel positions covering the whole image: a regular grid plus the exact border and corners."""
    us = np.unique(np.r_[np.arange(-0.5, cam.width - 0.5, step), cam.width - 0.5])
    vs = np.unique(np.r_[np.arange(-0.5, cam.height - 0.5, step), cam.height - 0.5])
    u, v = np.meshgrid(us, vs)
    return np.stack([u.ravel(), v.ravel()], axis=-1)


def _points_in_front(cam, n=500, seed=0, depth=(0.3, 3.0)):
    rng = np.random.default_rng(seed)
    uv = rng.uniform([-0.5, -0.5], [cam.width - 0.5, cam.height - 0.5], (n, 2))
    return cam.unproject(uv, rng.uniform(*depth, n), distorted=False)


# --- projection -----------------------------------------------------------------------------
@pytest.mark.parametrize("lens", sorted(LENSES))
def test_project_unproject_round_trip(lens):
    cam = _camera(*LENSES[lens])
    X = _points_in_front(cam)
    uv = cam.project(X)
    back = cam.unproject(uv, cam.depth(X))
    assert np.max(np.abs(back - X)) < 1e-10  # metres
    # and in pixel space, starting from pixels
    uv2 = cam.project(cam.unproject(uv, np.full(len(uv), 1.7)))
    assert np.max(np.abs(uv2 - uv)) < 1e-9


def test_projection_matches_pinhole_formula():
    """With no distortion, project is exactly K [R|t] X / z (OpenCV convention, centres at integers)."""
    cam = _camera(2100.0, None)
    X = _points_in_front(cam, 50)
    Xc = X @ cam.R.T + cam.t
    h = Xc @ cam.K.T
    expected = h[:, :2] / h[:, 2:]
    assert np.max(np.abs(cam.project(X) - expected)) < 1e-9
    # the optical axis hits the principal point
    on_axis = cam.center + 2.0 * cam.R[2]
    assert np.allclose(cam.project(on_axis), cam.K[:2, 2], atol=1e-9)


@pytest.mark.parametrize("lens", sorted(LENSES))
def test_undistort_inverts_distort_over_whole_image(lens):
    cam = _camera(*LENSES[lens])
    uv = _image_samples(cam)
    # ideal -> distorted -> ideal
    err1 = np.max(np.abs(cam.undistort_points(cam.distort_points(uv)) - uv))
    # distorted -> ideal -> distorted (every observed pixel can be undistorted)
    err2 = np.max(np.abs(cam.distort_points(cam.undistort_points(uv)) - uv))
    assert err1 < 1e-9 and err2 < 1e-9, (err1, err2)
    # the distortion is not trivial: corners move by pixels
    assert np.max(np.abs(cam.distort_points(uv) - uv)) > 5.0


def test_distortion_formula_known_value():
    """Brown-Conrady as OpenCV writes it, checked on one hand-computed point."""
    cam = _camera(1000.0, [0.1, 0.01, 0.001, 0.002, 0.0001], cx=0.0, cy=0.0)
    x, y = 0.3, -0.2
    r2 = x * x + y * y
    radial = 1 + 0.1 * r2 + 0.01 * r2**2 + 0.0001 * r2**3
    xd = x * radial + 2 * 0.001 * x * y + 0.002 * (r2 + 2 * x * x)
    yd = y * radial + 0.001 * (r2 + 2 * y * y) + 2 * 0.002 * x * y
    got = cam.distort_points(np.array([[1000 * x, 1000 * y]]))
    assert np.allclose(got, [[1000 * xd, 1000 * yd]], rtol=0, atol=1e-9)


@pytest.mark.parametrize("lens", sorted(LENSES))
def test_rays_pass_through_projected_points(lens):
    cam = _camera(*LENSES[lens])
    X = _points_in_front(cam, seed=3)
    o, d = cam.rays(cam.project(X))
    assert np.allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-12)
    assert np.allclose(o, cam.center, atol=1e-12)
    v = X - o
    along = np.sum(v * d, axis=-1)
    assert np.all(along > 0)  # towards the point, not away from it
    dist = np.linalg.norm(v - along[:, None] * d, axis=-1)
    assert np.max(dist) < 1e-10  # metres off the ray


def test_points_behind_camera_give_nan():
    cam = _camera(*LENSES["mild_barrel"])
    X_front = _points_in_front(cam, 20)
    X_behind = 2 * cam.center - X_front  # mirrored through the camera centre: z < 0
    X_plane = cam.center + cam.R[0] * 0.5  # z == 0
    uv = cam.project(np.vstack([X_front, X_behind, X_plane[None]]))
    assert np.all(np.isfinite(uv[:20]))
    assert np.all(np.isnan(uv[20:]))
    assert np.all(np.isnan(cam.project(X_behind, distort=False)))


def test_pixel_grid_centres_at_integers():
    cam = Camera("c", 4, 3, np.diag([10.0, 10.0, 1.0]), np.eye(4))
    g = cam.pixel_grid()
    assert g.shape == (3, 4, 2)
    assert tuple(g[0, 0]) == (0.0, 0.0) and tuple(g[2, 3]) == (3.0, 2.0)


# --- extrinsics -----------------------------------------------------------------------------
def test_world_to_camera_round_trip():
    cam = _camera(*LENSES["mild_barrel"])
    M = cam.world_to_camera
    assert np.allclose(M @ cam.camera_to_world, np.eye(4), atol=1e-14)
    assert np.allclose(cam.R @ cam.R.T, np.eye(3), atol=1e-14) and np.linalg.det(cam.R) > 0
    X = _points_in_front(cam, 30)
    Xc = cam.world_to_camera_points(X)
    back = np.c_[Xc, np.ones(len(Xc))] @ cam.camera_to_world.T
    assert np.max(np.abs(back[:, :3] - X)) < 1e-14 * 10
    # the capture-format dict round-trips exactly
    cam2 = Camera(**{k: v for k, v in cam.to_dict().items() if k != "polarizer"})
    assert np.array_equal(cam2.world_to_camera, M) and np.array_equal(cam2.K, cam.K)


def test_look_at_orientation():
    eye, target = np.array([0.5, -1.0, 0.2]), np.array([0.0, 0.1, 0.15])
    cam = Camera("c", 800, 600, [[700, 0, 399.5], [0, 700, 299.5], [0, 0, 1]], look_at(eye, target))
    assert np.allclose(cam.center, eye, atol=1e-14)
    assert np.allclose(cam.project(target), [399.5, 299.5], atol=1e-9)
    above = cam.project(target + [0, 0, 0.05])
    assert above[1] < 299.5 - 1 and abs(above[0] - 399.5) < 5  # world up is image up (v smaller)
    with pytest.raises(FaceLightError):
        look_at([0, 0, 1], [0, 0, 0])


# --- Blender conversion ---------------------------------------------------------------------
BLENDER_CASES = {
    # name: (width, height, fx, fy, cx, cy)
    "landscape_centred": (2048, 1536, 2300.0, 2300.0, 1023.5, 767.5),
    "landscape": (2448, 2048, 3100.0, 3100.0, 1260.3, 1001.9),
    "portrait": (1536, 2048, 1900.0, 1900.0, 801.2, 1040.7),
    "square": (1024, 1024, 1500.0, 1500.0, 530.1, 490.6),
    "off_centre": (1920, 1080, 1700.0, 1700.0, 1500.0, 120.0),
    "far_off_centre": (640, 480, 900.0, 900.0, -250.0, 900.0),
    "wide_pixels_landscape": (2000, 1500, 2200.0, 1700.0, 990.0, 760.0),  # fx > fy
    "tall_pixels_landscape": (2000, 1500, 1700.0, 2200.0, 1010.0, 740.0),  # fx < fy
    "wide_pixels_portrait": (1200, 1600, 1900.0, 1400.0, 610.0, 790.0),
    "tall_pixels_portrait": (1200, 1600, 1400.0, 1900.0, 590.0, 810.0),
    # pixel aspect flips which side is wider: 1000*1 vs 900*1.25
    "aspect_flips_fit": (1000, 900, 1250.0, 1000.0, 499.5, 449.5),
    "tiny": (3, 2, 4.0, 5.0, 1.0, 0.5),
}


def _rel(a, b):
    return np.max(np.abs(np.asarray(a) - np.asarray(b))) / np.max(np.abs(b))


@pytest.mark.parametrize("case", sorted(BLENDER_CASES))
def test_K_to_blender_from_blender_round_trip(case):
    w, h, fx, fy, cx, cy = BLENDER_CASES[case]
    cam = Camera(case, w, h, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], look_at((0.2, -1.5, 0.4), (0, 0, 0.2)),
                 [-0.1, 0.02, 0.0, 0.0, 0.0])
    p = to_blender(cam)
    assert p.sensor_fit in ("HORIZONTAL", "VERTICAL")
    assert p.pixel_aspect_x >= 1.0 and p.pixel_aspect_y >= 1.0  # Blender's lower bound is 1
    assert min(p.pixel_aspect_x, p.pixel_aspect_y) == 1.0
    assert (p.resolution_x, p.resolution_y) == (w, h)
    back = from_blender(case, p, cam.distortion)
    assert _rel(back.K, cam.K) < 1e-9
    assert np.max(np.abs(back.world_to_camera - cam.world_to_camera)) < 1e-12
    assert np.array_equal(back.distortion, cam.distortion)
    # Blender's AUTO fit with equal sensor sides resolves to the same camera
    p_auto = BlenderCameraParams(**{**p.__dict__, "sensor_fit": "AUTO"})
    assert _rel(from_blender(case, p_auto).K, cam.K) < 1e-9


def test_blender_formulas_by_hand():
    """physics.md: lens = fx * sensor / W, shift_x = -(cx - (W-1)/2) / W, shift_y = (cy - (H-1)/2) / W."""
    cam = Camera("c", 2048, 1536, [[2300, 0, 1100.0], [0, 2300, 700.0], [0, 0, 1]], np.eye(4))
    p = to_blender(cam, sensor_mm=36.0)
    assert p.sensor_fit == "HORIZONTAL"
    assert p.lens_mm == pytest.approx(2300 * 36 / 2048, rel=1e-14)
    assert p.shift_x == pytest.approx(-(1100 - 1023.5) / 2048, rel=1e-14)
    assert p.shift_y == pytest.approx((700 - 767.5) / 2048, rel=1e-14)
    # OpenCV looks down +Z, Blender down -Z: the Blender camera's local -Z is the OpenCV +Z
    assert np.allclose(p.matrix_world[:3, :3] @ [0, 0, -1], cam.R[2], atol=1e-15)
    assert np.allclose(p.matrix_world[:3, :3] @ [0, 1, 0], -cam.R[1], atol=1e-15)


def test_from_blender_auto_fit_uses_sensor_width():
    """Blender's AUTO fit always measures the lens against sensor_width (BKE_camera_sensor_size),
    even when the frame is taller than wide; VERTICAL uses sensor_height."""
    common = dict(lens_mm=50.0, sensor_width_mm=36.0, sensor_height_mm=24.0, shift_x=0.0, shift_y=0.0,
                  resolution_x=600, resolution_y=1000, pixel_aspect_x=1.0, pixel_aspect_y=1.0,
                  matrix_world=np.eye(4))
    auto = from_blender("a", BlenderCameraParams(sensor_fit="AUTO", **common))
    vert = from_blender("v", BlenderCameraParams(sensor_fit="VERTICAL", **common))
    assert auto.K[0, 0] == pytest.approx(50.0 * 1000 / 36.0, rel=1e-14)
    assert vert.K[0, 0] == pytest.approx(50.0 * 1000 / 24.0, rel=1e-14)


def test_resolve_sensor_fit():
    assert resolve_sensor_fit("AUTO", 100, 100, 1, 1) == "HORIZONTAL"
    assert resolve_sensor_fit("AUTO", 100, 101, 1, 1) == "VERTICAL"
    assert resolve_sensor_fit("AUTO", 100, 101, 1.1, 1) == "HORIZONTAL"
    assert resolve_sensor_fit("VERTICAL", 200, 100, 1, 1) == "VERTICAL"


@pytest.mark.parametrize("K", [
    [[1000, 2.5, 500], [0, 1000, 400], [0, 0, 1]],  # skew
    [[-1000, 0, 500], [0, 1000, 400], [0, 0, 1]],  # mirrored
    [[1000, 0, 500], [0, 0, 400], [0, 0, 1]],  # degenerate
    [[1000, 0, 500], [3, 1000, 400], [0, 0, 1]],  # not upper triangular
    [[1000, 0, 500], [0, 1000, 400], [0, 0, 2]],  # not normalized
])
def test_unrepresentable_K_is_refused(K):
    cam = Camera("bad", 1000, 800, K, np.eye(4))
    with pytest.raises(FaceLightError) as err:
        to_blender(cam)
    assert "bad" in str(err.value) and err.value.where == "K"


def test_scaled_blender_camera_is_refused():
    cam = _camera(2000.0, None)
    p = to_blender(cam)
    p.matrix_world = p.matrix_world @ np.diag([2.0, 2.0, 2.0, 1.0])
    with pytest.raises(FaceLightError):
        from_blender("scaled", p)


def test_undistort_beyond_the_fold_is_nan_not_wrong():
    """A strong barrel polynomial folds back: distorted radii beyond its maximum have no
    undistorted preimage. Those pixels must come back as NaN, never as a wrong point."""
    cam = _camera(1400.0, LENSES["wide_barrel"][1])  # same lens on a shorter focal length
    uv = _image_samples(cam, step=64)
    ideal = cam.undistort_points(uv)
    bad = np.isnan(ideal).any(axis=-1)
    assert bad.any() and not bad.all()
    assert np.all(np.isnan(ideal[bad]))
    assert np.max(np.abs(cam.distort_points(ideal[~bad]) - uv[~bad])) < 1e-9
    # the unreachable pixels are the far corners
    r = np.linalg.norm(cam.pixels_to_normalized(uv), axis=-1)
    assert r[bad].min() > r[~bad].max() - 0.05
