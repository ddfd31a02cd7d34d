"""The annotation tool's corner snapping (facelight_addon.lights.corner_snap): clicks near a bar
reflection's corner land on the corner, on a rendered mirror sphere and on an exactly
box-filtered rectangle whose corners are known."""

from __future__ import annotations

import numpy as np
import pytest

from facelight_addon.geometry.camera import Camera, look_at
from facelight_addon.lights.corner_snap import bilinear_upsample, luminance, snap_corner
from facelight_addon.lights.mirror_sphere import project_reflection
from facelight_addon.lights.model import Rectangle
from facelight_addon.testing.mirror_render import render_mirror_sphere


def _snap_rig():
    """A camera 0.5 m from a 5 cm mirror sphere, a thin bar (8 x 60 cm) and a square panel."""
    cam = Camera("c", 256, 256, [[1000.0, 0, 127.5], [0, 1000.0, 127.5], [0, 0, 1]], look_at((0, -0.5, 0), (0, 0, 0)))
    rects = []
    for c, w, h in (((0.5, -0.8, 0.3), 0.08, 0.6), ((-0.7, -0.7, -0.2), 0.3, 0.3)):
        c = np.array(c)
        n = -c / np.linalg.norm(c)  # towards the sphere
        ha = np.array([0, 0, 1.0]) - n[2] * n
        ha /= np.linalg.norm(ha)
        wa = np.cross(ha, n)
        rects.append(Rectangle(c, np.stack([wa, ha, n], axis=1), w, h))
    return cam, rects


def test_clicks_3px_off_snap_onto_the_reflections_corners():
    cam, rects = _snap_rig()
    img = render_mirror_sphere(cam, np.zeros(3), 0.05, rects, 8.0, environment=0.05, supersample=8)
    lum = luminance(img)
    worst, sizes = 0.0, []
    for rect in rects:
        uv, ok = project_reflection(cam, np.zeros(3), 0.05, rect.corners())
        assert ok.all()
        sizes.append(np.linalg.norm(uv[1] - uv[0]))
        for k in range(4):
            # a click 3 px off the corner: outwards along the bisector of its outer angle, and 30
            # degrees to either side
            e1, e2 = uv[(k + 1) % 4] - uv[k], uv[k - 1] - uv[k]
            out = -(e1 / np.linalg.norm(e1) + e2 / np.linalg.norm(e2))
            out /= np.linalg.norm(out)
            for turn in (-30.0, 0.0, 30.0):
                a = np.radians(turn)
                d = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) @ out
                got = snap_corner(lum, *(uv[k] + 3.0 * d))
                assert got is not None
                err = float(np.hypot(got[0] - uv[k][0], got[1] - uv[k][1]))
                worst = max(worst, err)
                assert err < 0.3, (k, turn, err)
    assert min(sizes) < 5.0  # the thin bar's reflection is 4 px wide, as in the sample capture
    assert worst < 0.1


def _box_filtered_rectangle(shape, u0, v0, u1, v1, lo=0.02, hi=1.0):
    """An image of the rectangle [u0, u1] x [v0, v1] (OpenCV pixels: centres at integers) of
    level `hi` on `lo`, each pixel the exact area fraction it covers."""
    h, w = shape
    cols, rows = np.arange(w), np.arange(h)
    fu = np.clip(np.minimum(cols + 0.5, u1) - np.maximum(cols - 0.5, u0), 0.0, 1.0)
    fv = np.clip(np.minimum(rows + 0.5, v1) - np.maximum(rows - 0.5, v0), 0.0, 1.0)
    return lo + (hi - lo) * np.outer(fv, fu)


@pytest.mark.parametrize("corner", [(0, 0), (1, 0), (1, 1), (0, 1)])
def test_a_box_filtered_rectangles_corner_is_found_exactly(corner):
    """The snapper fits the box-filtered image of the edges' half-planes: on such an image it finds
    the corner to the solver's tolerance (measured: 2e-9 px)."""
    u0, v0, u1, v1 = 20.3, 14.7, 41.6, 33.2
    lum = _box_filtered_rectangle((48, 64), u0, v0, u1, v1)
    cu, cv = (u0, u1)[corner[0]], (v0, v1)[corner[1]]
    out_u, out_v = (-1, 1)[corner[0]], (-1, 1)[corner[1]]  # away from the rectangle
    for du, dv in ((2.0 * out_u, 2.0 * out_v), (2.5 * out_u, 0.0), (0.0, -1.5 * out_v)):
        got = snap_corner(lum, cu + du, cv + dv)
        assert got is not None, (du, dv)
        assert np.hypot(got[0] - cu, got[1] - cv) < 1e-6, (du, dv, got)


def test_no_corner_within_the_radius_gives_none():
    assert snap_corner(np.zeros((50, 50)), 25.0, 25.0) is None  # nothing to snap to
    lum = _box_filtered_rectangle((64, 64), 10.2, 10.2, 20.7, 20.7)
    assert snap_corner(lum, 45.0, 45.0) is None  # flat background only in the window
    assert snap_corner(lum, 63.4, 63.4, radius=2) is None  # a window too small at the image's edge


def test_luminance_weights_rgb_by_rec709():
    assert luminance(np.ones((2, 3, 3)) * 0.5) == pytest.approx(np.full((2, 3), 0.5))
    rgb = np.zeros((1, 3, 4))
    rgb[0, 0, 0], rgb[0, 1, 1], rgb[0, 2, 2] = 1.0, 1.0, 1.0
    rgb[..., 3] = 7.0  # alpha is ignored
    np.testing.assert_allclose(luminance(rgb)[0], [0.2126, 0.7152, 0.0722])
    grey = np.arange(6, dtype=np.float32).reshape(2, 3)
    assert luminance(grey).dtype == np.float64 and np.array_equal(luminance(grey), grey)


def test_bilinear_upsample_keeps_the_samples_and_interpolates_linearly():
    rng = np.random.default_rng(0)
    patch = rng.random((5, 7))
    up = 4
    g = bilinear_upsample(patch, up)
    assert g.shape == ((5 - 1) * up + 1, (7 - 1) * up + 1)
    np.testing.assert_allclose(g[::up, ::up], patch, atol=1e-15)  # pixel centres on the grid
    # a quarter of the way from sample (1, 2) towards (2, 3): the bilinear weights
    expect = (0.75 * 0.75 * patch[1, 2] + 0.75 * 0.25 * patch[1, 3] + 0.25 * 0.75 * patch[2, 2]
              + 0.25 * 0.25 * patch[2, 3])
    assert g[up + 1, 2 * up + 1] == pytest.approx(expect, abs=1e-14)
    plane = np.add.outer(0.3 * np.arange(5), -0.2 * np.arange(7))  # a plane is reproduced exactly
    r, c = np.mgrid[0:g.shape[0], 0:g.shape[1]] / up
    np.testing.assert_allclose(bilinear_upsample(plane, up), 0.3 * r - 0.2 * c, atol=1e-12)
