"""The core's Blender conversion checked against Blender itself (the real bpy module).

Blender projects with `bpy_extras.object_utils.world_to_camera_view(scene, obj, co)`, which
returns normalized frame coordinates (x, y) with the origin at the bottom-left corner of the
frame and (1, 1) at the top-right corner. The frame spans pixel edges, so in OpenCV pixels
(centres at integers, y down): u = x * W - 0.5, v = (1 - y) * H - 0.5.
`test_frame_coordinate_convention` pins that convention on the frame corners and the centre.

Blender stores lens, shift, sensor and matrix_world as 32-bit floats, so a camera read back from
Blender carries float32 rounding (about 1e-7 relative); only cameras whose Blender parameters are
exactly representable in float32 come back to 1e-9 (`test_read_camera_exact_when_representable`).
"""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

bpy = pytest.importorskip("bpy")
pytestmark = pytest.mark.blender
from bpy_extras.object_utils import world_to_camera_view  # noqa: E402
from mathutils import Vector  # noqa: E402

from blender_render.cameras import apply_render_settings, camera_object, read_camera  # noqa: E402
from facelight_addon.geometry.camera import Camera, look_at, to_blender  # noqa: E402

# name: (width, height, fx, fy, cx, cy)
CASES = {
    "landscape": (2048, 1536, 2250.0, 2250.0, 1030.4, 760.9),
    "portrait": (1536, 2048, 2250.0, 2250.0, 760.9, 1030.4),
    "square": (1000, 1000, 1400.0, 1400.0, 512.3, 480.2),
    "wide_pixels": (1600, 1200, 2000.0, 1600.0, 790.0, 610.0),  # fx > fy
    "tall_pixels": (1600, 1200, 1600.0, 2000.0, 810.0, 590.0),  # fx < fy
    "tall_pixels_portrait": (1200, 1600, 1500.0, 2100.0, 590.0, 810.0),
    "aspect_flips_fit": (1000, 900, 1250.0, 1000.0, 499.5, 449.5),  # 1000 px wide but 900*1.25 tall
    "shifted": (1920, 1080, 1700.0, 1700.0, 1480.0, 150.0),
    "shifted_portrait": (1080, 1920, 1700.0, 1700.0, 100.0, 1700.0),
}


@pytest.fixture
def scene():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    yield bpy.context.scene
    bpy.ops.wm.read_factory_settings(use_empty=True)


def _make(scene, cam):
    obj = camera_object(cam, scene.collection)
    apply_render_settings(scene, to_blender(cam))
    scene.camera = obj
    bpy.context.view_layer.update()  # evaluate as a render would (matrix_world from loc/rot/scale)
    return obj


def _blender_pixels(scene, obj, X):
    W, H = scene.render.resolution_x, scene.render.resolution_y
    out = np.empty((len(X), 2))
    for i, x in enumerate(X):
        q = world_to_camera_view(scene, obj, Vector(x.tolist()))
        out[i] = (q.x * W - 0.5, (1.0 - q.y) * H - 0.5)
    return out


def _points_in_front(cam, n=64, seed=0, margin=0.2):
    """Points at 0.3-3 m whose images cover the frame and a margin beyond it."""
    rng = np.random.default_rng(seed)
    lo = np.array([-0.5, -0.5]) - margin * np.array([cam.width, cam.height])
    hi = np.array([cam.width - 0.5, cam.height - 0.5]) + margin * np.array([cam.width, cam.height])
    uv = rng.uniform(lo, hi, (n, 2))
    return cam.unproject(uv, rng.uniform(0.3, 3.0, n), distorted=False), uv


def _case_camera(name, eye=(0.35, -1.3, 0.45)):
    w, h, fx, fy, cx, cy = CASES[name]
    return Camera(name, w, h, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], look_at(eye, (0.0, 0.0, 0.12)),
                  [-0.12, 0.03, 1e-4, -2e-4, 0.0])


def test_frame_coordinate_convention(scene):
    """Frame corners of world_to_camera_view are pixel edges: (0,0) is the bottom-left corner of
    the bottom-left pixel, i.e. OpenCV (-0.5, H-0.5); (1,1) is OpenCV (W-0.5, -0.5)."""
    cam = _case_camera("landscape")
    obj = _make(scene, cam)
    W, H = cam.width, cam.height
    corners = np.array([[-0.5, H - 0.5], [W - 0.5, -0.5], [(W - 1) / 2, (H - 1) / 2]])
    X = cam.unproject(corners, np.full(3, 1.5), distorted=False)
    q = [world_to_camera_view(scene, obj, Vector(x.tolist())) for x in X]
    assert q[0].x == pytest.approx(0.0, abs=1e-6) and q[0].y == pytest.approx(0.0, abs=1e-6)
    assert q[1].x == pytest.approx(1.0, abs=1e-6) and q[1].y == pytest.approx(1.0, abs=1e-6)
    assert q[2].x == pytest.approx(0.5, abs=1e-6) and q[2].y == pytest.approx(0.5, abs=1e-6)
    assert q[2].z == pytest.approx(1.5, rel=1e-6)  # depth along the view axis


@pytest.mark.parametrize("name", sorted(CASES))
def test_projection_agrees_with_blender(scene, name):
    cam = _case_camera(name)
    obj = _make(scene, cam)
    X, uv = _points_in_front(cam)
    ours = cam.project(X, distort=False)
    assert np.max(np.abs(ours - uv)) < 1e-9
    blender = _blender_pixels(scene, obj, X)
    err = np.max(np.abs(blender - ours))
    # float32 noise is ~1e-3 px here; a half-pixel slip or a wrong fit would be >= 0.5 px
    assert err < 0.01, f"{name}: {err:.2e} px"


@pytest.mark.parametrize("name", sorted(CASES))
def test_read_camera_returns_the_camera(scene, name):
    """Blender keeps its camera parameters in float32: agreement to float32 rounding."""
    cam = _case_camera(name)
    obj = _make(scene, cam)
    back = read_camera(obj)
    assert (back.width, back.height, back.name) == (cam.width, cam.height, cam.name)
    assert np.max(np.abs(back.K - cam.K)) / cam.K[0, 0] < 3e-7
    assert np.max(np.abs(back.R - cam.R)) < 1e-6
    assert np.max(np.abs(back.center - cam.center)) < 1e-6  # metres, camera ~1.4 m from origin
    assert np.allclose(back.distortion, cam.distortion, rtol=0, atol=0)


def test_read_camera_exact_when_representable(scene):
    """With float32-exact Blender parameters (dyadic lens, shifts, position; a signed-permutation
    rotation) nothing is lost: K and world_to_camera come back to 1e-9. (Read before the depsgraph
    re-evaluates matrix_world from the float32 Euler angles, which costs ~1e-7 even here.)"""
    w2c = np.array([[1.0, 0, 0, -0.25], [0, 0, -1.0, 0.125], [0, 1.0, 0, 1.5], [0, 0, 0, 1]])
    # lens = fx*36/2048 = 31.640625, shift_x = -(1030-1023.5)/2048, shift_y = (760-767.5)/2048
    cam = Camera("exact", 2048, 1536, [[1800.0, 0, 1030.0], [0, 1800.0, 760.0], [0, 0, 1]], w2c)
    obj = camera_object(cam, scene.collection)
    apply_render_settings(scene, to_blender(cam))
    back = read_camera(obj)
    assert np.max(np.abs(back.K - cam.K)) / 1800.0 < 1e-9
    assert np.max(np.abs(back.world_to_camera - cam.world_to_camera)) < 1e-9


def test_user_camera_auto_fit_portrait(scene):
    """A camera made in Blender (not by FaceLight): default AUTO fit with a 36 x 24 mm sensor on a
    portrait frame, shifted; read_camera must reproduce what Blender projects."""
    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = 900, 1400, 100
    data = bpy.data.cameras.new("user")
    assert data.sensor_fit == "AUTO" and data.sensor_width != data.sensor_height
    data.lens, data.shift_x, data.shift_y = 42.0, 0.07, -0.04
    obj = bpy.data.objects.new("user", data)
    scene.collection.objects.link(obj)
    obj.location = (0.3, -2.5, 0.4)
    obj.rotation_euler = (1.45, 0.05, 0.12)
    bpy.context.view_layer.update()
    cam = read_camera(obj, scene)
    X, _ = _points_in_front(cam, n=32, seed=5)
    err = np.max(np.abs(_blender_pixels(scene, obj, X) - cam.project(X, distort=False)))
    assert err < 0.01, err
    for fit in ("VERTICAL", "HORIZONTAL"):  # explicit fits use their own sensor side
        data.sensor_fit = fit
        bpy.context.view_layer.update()
        cam = read_camera(obj, scene)
        err = np.max(np.abs(_blender_pixels(scene, obj, X) - cam.project(X, distort=False)))
        assert err < 0.01, (fit, err)
