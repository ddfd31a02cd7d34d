"""The outline stage of the light fit: the pixel-coverage model and the refinement it drives."""

import numpy as np
import pytest

from facelight_addon.light_fit import CornerObservations, LightFitOptions, fit_lights, pixel_coverage
from facelight_addon.light_outline import OutlineOptions, gather_edges, refine_with_outlines
from facelight_addon.mirror_render import render_mirror_sphere
from light_rig import RADIUS, annotate, rig_bars, rig_cameras


def test_pixel_coverage_matches_supersampling():
    rng = np.random.default_rng(0)
    n = 300
    ang = rng.uniform(0, 2 * np.pi, n)
    d = rng.uniform(-1.0, 1.0, n)
    nx, ny = np.cos(ang), np.sin(ang)
    g = (np.arange(300) + 0.5) / 300 - 0.5
    X, Y = np.meshgrid(g, g)
    brute = np.array([np.mean(X * nx[k] + Y * ny[k] < d[k]) for k in range(n)])
    assert np.abs(brute - pixel_coverage(d, nx, ny)).max() < 2e-3
    # limits: far inside 1, far outside 0, on the border one half
    assert pixel_coverage(np.array([2.0]), np.array([0.6]), np.array([0.8]))[0] == 1.0
    assert pixel_coverage(np.array([-2.0]), np.array([0.6]), np.array([0.8]))[0] == 0.0
    assert pixel_coverage(np.array([0.0]), np.array([0.6]), np.array([0.8]))[0] == pytest.approx(0.5)


@pytest.fixture(scope="module")
def small_rig():
    cams = [c for i, c in enumerate(rig_cameras()) if i in (0, 4, 7, 10)]
    rects = [r for i, r in enumerate(rig_bars()) if i in (2, 3, 9, 12, 20, 27)]
    images = {c.name: render_mirror_sphere(c, np.zeros(3), RADIUS, rects, supersample=6) for c in cams}
    return cams, rects, images


def _errors(fit, rects, names):
    corner, normal = [], []
    for name, r in zip(names, rects):
        f = fit.rectangles[name]
        corner.append(np.linalg.norm(f.corners() - r.corners(), axis=1))
        normal.append(np.degrees(np.arccos(np.clip(f.normal @ r.normal, -1, 1))))
    return 1000 * float(np.sqrt(np.mean(np.concatenate(corner) ** 2))), float(np.mean(normal))


def test_edges_exclude_corners_and_thin_reflections(small_rig):
    cams, rects, images = small_rig
    names = [f"bar{k:02d}" for k in range(len(rects))]
    opts = OutlineOptions()
    edges = gather_edges(cams, images, np.zeros(3), RADIUS, rects, names, opts)
    assert len(edges.uv) > 2000
    assert np.all((edges.value > -0.05) & (edges.value < 1.05))  # fractions of the plateau
    # every kept pixel is near exactly one edge of its bar and not near a corner
    from facelight_addon.mirror_sphere import project_reflection

    for j, rect in enumerate(rects):
        for ci, cam in enumerate(cams):
            rows = (edges.slot == j) & (edges.cam == ci)
            if not rows.any():
                continue
            cuv, _ = project_reflection(cam, np.zeros(3), RADIUS, rect.corners())
            dmin = np.min(np.linalg.norm(edges.uv[rows][:, None] - cuv[None], axis=2), axis=1)
            assert dmin.min() > opts.corner_exclusion_px


def test_outline_stage_beats_corners(small_rig):
    cams, rects, images = small_rig
    names = [f"bar{k:02d}" for k in range(len(rects))]
    corners, circles = annotate(cams, rects, sigma=0.5, seed=3)
    obs = CornerObservations.from_annotations(corners, cams, names)
    first = fit_lights(cams, names, [(r.width, r.height) for r in rects], RADIUS, obs, circles, LightFitOptions())
    second = refine_with_outlines(first, cams, images, RADIUS, circles)
    c1, n1 = _errors(first, rects, names)
    c2, n2 = _errors(second, rects, names)
    print(f"\noutline stage on the small rig: corners {c1:.2f} -> {c2:.2f} mm, normal {n1:.2f} -> {n2:.2f}°; "
          f"{second.message}")
    assert second.stages == ["corners", "outlines"]
    assert second.converged and second.success, second.message  # the joint solve ends it (block sweeps alone hit their cap)
    assert np.isfinite(second.condition) and second.condition < 1e6
    assert c2 < 0.5 * c1, (c1, c2)
    assert c2 < 4.0 and n2 < 2.0, (c2, n2)
    assert max(second.edge_rms_px.values()) < 0.05  # coverage residual of the analytic renders
    assert np.linalg.norm(second.sphere_center) < 1e-4
