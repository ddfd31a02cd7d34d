"""The outline stage of the light fit (lights/outline.py): the footprint-coverage model, the
radiance eliminated per view, the blur estimate, and when the stage is dropped for a bar.

The worlds are facelight_addon.testing.rigs: bars 4 cm wide about 1 m away on a 5 cm sphere
imaged at ~85 px, so each reflection is ~1.6 px wide and no pixel of it sees the bar's full
radiance (the independent capture of issue 12)."""

from dataclasses import replace

import numpy as np
import pytest
from matplotlib.path import Path

from facelight_addon.bench.lights import rectangle_errors, summarize_geometry
from facelight_addon.lights.mirror_sphere import project_reflection, ray_sphere, reflect
from facelight_addon.lights.outline import (
    OutlineEdges,
    OutlineOptions,
    gather_pixels,
    quad_rectangle_overlap,
    refine_with_outlines,
)
from facelight_addon.lights.solve import CornerObservations, LightFitOptions, fit_lights
from facelight_addon.testing.rigs import RigSpec, annotations, make_rig, mirror_photos

CAMS = [0, 2, 4, 6, 8, 10]  # two views of each triplet
BARS = [2, 3, 9, 12, 20, 27]


@pytest.fixture(scope="module")
def thin_rig():
    rig = make_rig(RigSpec(bar_width=0.04)).subset(CAMS, BARS)
    return rig, mirror_photos(rig, edge_supersample=32)


def _fit(rig, ann, images=None, fopts=None, oopts=None):
    obs = CornerObservations.from_annotations(ann["corners"], rig.cameras, rig.names)
    first = fit_lights(rig.cameras, rig.names, rig.sizes, rig.sphere_radius, obs, ann.get("sphere", {}),
                       fopts or LightFitOptions())
    if images is None:
        return first, None
    return first, refine_with_outlines(first, rig.cameras, images, rig.sphere_radius, ann.get("sphere", {}),
                                       oopts or OutlineOptions(), fopts)


def _pixel_centres(px, view):
    """(k, 2) pixel centres of a bar's measured pixels in one view."""
    out = []
    for g in px.groups:
        if g.view == view:
            r, c = np.divmod(g.index, g.shape[1])
            out.append(np.stack([g.origin[0] + c, g.origin[1] + r], axis=1).astype(float))
    return np.concatenate(out)


def _errors(fit, rig):
    return summarize_geometry(rectangle_errors(fit.rectangles, dict(zip(rig.names, rig.rects))))


def test_quad_clipping_matches_supersampling():
    """Area of random convex quadrilaterals (both orientations) inside a rectangle, against 400^2
    samples of each quad's bounding box."""
    rng = np.random.default_rng(0)
    K = 200
    ang = np.sort(rng.uniform(0, 2 * np.pi, (K, 4)), axis=1)
    circle = np.stack([np.cos(ang), np.sin(ang)], axis=2)  # convex, counter-clockwise
    M = rng.normal(0.0, 0.6, (K, 2, 2))
    quad = rng.uniform(-1.2, 1.2, (K, 1, 2)) + np.einsum("kij,knj->kni", M, circle)
    area = quad_rectangle_overlap(quad[..., 0], quad[..., 1], 1.0, 0.5)
    g = (np.arange(400) + 0.5) / 400
    for k in range(0, K, 10):
        P = quad[k]
        lo, hi = P.min(axis=0), P.max(axis=0)
        X, Y = np.meshgrid(lo[0] + (hi[0] - lo[0]) * g, lo[1] + (hi[1] - lo[1]) * g)
        orient = np.sign(np.linalg.det(M[k]))
        inside = np.ones(X.shape, bool)
        for i in range(4):
            a, b = P[i], P[(i + 1) % 4]
            inside &= orient * ((b[0] - a[0]) * (Y - a[1]) - (b[1] - a[1]) * (X - a[0])) >= 0
        brute = np.mean(inside & (np.abs(X) <= 1.0) & (np.abs(Y) <= 0.5)) * np.prod(hi - lo)
        assert area[k] == pytest.approx(brute, abs=5e-3 * np.prod(hi - lo) + 1e-4)
    assert np.all(area >= 0) and np.all(area <= 2.0 + 1e-12)


def test_thin_reflections_are_explained_without_a_plateau(thin_rig):
    """At the true geometry the footprint model explains the ~1.6 px wide reflections (their
    brightest pixel is well below the bar's radiance) to the renders' own accuracy, and agrees
    with tracing 64^2 rays per pixel."""
    rig, images = thin_rig
    cam = rig.cameras[0]
    widths = []
    for rect in rig.rects:
        mid = rect.center + np.outer([-0.5, 0.5], rect.width * rect.width_axis)
        uv, ok = project_reflection(cam, rig.sphere_center, rig.sphere_radius, mid)
        if ok.all():
            widths.append(np.linalg.norm(uv[1] - uv[0]))
    assert 1.2 < np.median(widths) < 1.8
    blur = np.zeros(len(rig.cameras))
    pix, _ = gather_pixels(rig.cameras, images, rig.sphere_center, rig.sphere_radius, rig.rects, rig.names,
                           OutlineOptions(), blur)
    edges = OutlineEdges(rig.cameras, rig.sphere_radius, pix, blur)
    res, depth = [], []
    for j, rect in enumerate(rig.rects):
        px = pix[j]
        cov = edges.coverage(j, (rect.center, rect.rotation), rig.sphere_center, rect.width, rect.height)
        for k in range(len(px.groups)):  # y = B + L c per group, residual over L
            sel = px.group == k
            L, B = np.polyfit(cov[sel], px.y[sel], 1)
            res.append((px.y[sel] - B - L * cov[sel]) / L)
        c = rect.corners()
        t = np.linspace(0.0, 1.0, 40, endpoint=False)[:, None]
        outline = np.concatenate([c[k] + t * (c[(k + 1) % 4] - c[k]) for k in range(4)])
        for v, cv in enumerate(rig.cameras):
            poly, ok = project_reflection(cv, rig.sphere_center, rig.sphere_radius, outline)
            if ok.all() and np.any(px.cam == v):
                uv = _pixel_centres(px, v)
                inside = Path(poly).contains_points(uv)
                dist = np.min(np.linalg.norm(uv[:, None] - poly[None], axis=2), axis=1)
                depth.append(float(np.max(np.where(inside, dist, 0.0))))
        if j == 0:  # against brute-force ray tracing in one view
            sel = np.flatnonzero(px.cam == 0)[::3]
            g = (np.arange(64) + 0.5) / 64 - 0.5
            off = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
            brute = []
            for uv in _pixel_centres(px, 0)[::3]:
                o, d = cam.rays(uv[None] + off)
                t, hit = ray_sphere(o, d, rig.sphere_center, rig.sphere_radius)
                p = o + t[:, None] * d
                rr = reflect(d, (p - rig.sphere_center) / rig.sphere_radius)
                den = rr @ rect.normal
                q = p + (((rect.center - p) @ rect.normal) / den)[:, None] * rr - rect.center
                brute.append(np.mean(hit & (den < 0) & (np.abs(q @ rect.width_axis) <= rect.width / 2)
                                     & (np.abs(q @ rect.height_axis) <= rect.height / 2)))
            assert np.abs(cov[sel] - np.array(brute)).max() < 3e-3
    assert max(depth) < 1.0  # no pixel lies a pixel inside a reflection: nothing to take a plateau from
    assert np.sqrt(np.mean(np.concatenate(res) ** 2)) < 4e-3  # measured 2.4e-3: the renders' 32^2 edge samples


def test_a_bar_hides_the_lit_studio_behind_it():
    """The studio the sphere reflects is hidden where a bar covers it: y = B (1 - c) + L c, with
    B sloping across the group. The same bars before the matrix's lit studio and before a black
    one leave the same residuals at the true geometry (the renders' sampling errors are the same
    in both, so they cancel). Modelled as B + L c the slope left 7.8e-4 of coverage, which moved
    the bars of noiseless photos 2 mm (0.5 px blur: 7 mm) from corners at σ = 0.25 px."""
    spec = RigSpec(bar_width=0.04)
    out = {}
    for dark in (False, True):
        rig = make_rig(replace(spec, dark=dark)).subset([3, 6, 10], [9, 20, 31])
        images = mirror_photos(rig)
        blur = np.zeros(len(rig.cameras))
        pix, _ = gather_pixels(rig.cameras, images, rig.sphere_center, rig.sphere_radius, rig.rects, rig.names,
                               OutlineOptions(), blur)
        edges = OutlineEdges(rig.cameras, rig.sphere_radius, pix, blur, sigma=1e-3, model_sigma=0.005)
        out[dark] = [edges.projection(j, (r.center, r.rotation), rig.sphere_center, r.width, r.height, 0.005)[0]
                     / rig.radiance[j].mean() for j, r in enumerate(rig.rects)]
        assert all(p.y.size > 300 for p in pix)
    diff = np.concatenate([a - b for a, b in zip(out[False], out[True])])
    assert np.sqrt(np.mean(diff ** 2)) < 3e-4  # measured 1.1e-4 (as B + L c: 7.8e-4)


def test_exact_data_the_outline_stage_moves_nothing(thin_rig):
    """Exact corners and exact photos of 1.6 px reflections: the stage moves no bar (issue 12:
    <= 0.5 mm); corners and pixels agree."""
    rig, images = thin_rig
    first, second = _fit(rig, annotations(rig), images)
    assert _errors(first, rig)["corner_max_mm"] < 0.01
    g = _errors(second, rig)
    assert g["corner_max_mm"] < 0.5 and g["normal_max_deg"] < 0.2, g
    assert second.stages == ["corners", "outlines"] and not second.outline["dropped"]
    assert max(second.edge_rms_px.values()) < 5e-3


@pytest.mark.slow
def test_outline_pixels_carry_the_bars_from_noisy_corners(thin_rig):
    """Corners with σ = 0.5 px and photos with 1 % noise: the pixels of the thin reflections,
    not a plateau, move the bars towards the truth (the old plateau model moved bars of this
    capture from 0.26 to 4.6 mm)."""
    rig, _ = thin_rig
    noisy = mirror_photos(rig, photo_noise=0.01, edge_supersample=32)
    first, second = _fit(rig, annotations(rig, sigma_px=0.5, seed=4), noisy)
    g1, g2 = _errors(first, rig), _errors(second, rig)
    print(f"\nthin reflections: corners {g1['corner_rms_mm']:.2f} -> {g2['corner_rms_mm']:.2f} mm, normal "
          f"{g1['normal_mean_deg']:.2f} -> {g2['normal_mean_deg']:.2f}°; {second.message}")
    assert second.converged, second.message
    assert g2["corner_rms_mm"] < 0.5 * g1["corner_rms_mm"]
    assert g2["corner_rms_mm"] < 5.0 and g2["normal_mean_deg"] < 2.0
    assert np.linalg.norm(second.sphere_center - rig.sphere_center) < 2e-4
    assert 0.005 < second.outline["edge_sigma"] < 0.03  # the 1 % photo noise over the ~0.6 mean coverage


@pytest.mark.slow
def test_blur_is_estimated_and_modelled():
    """Photos blurred by a 1 px Gaussian (rendered finer, blurred, binned), corners with σ = 0.5 px
    and 1 % photo noise, four views of four bars: every view's blur is measured after a solve and
    then used, and the pixels still carry the bars (a box-filter model of such photos threw them
    130 mm off). Measured: blur 0.96-1.01 px, corners 13.7 -> 7.4 mm on six views."""
    rig = make_rig(RigSpec(bar_width=0.04, blur_px=1.0)).subset([0, 4, 6, 10], [2, 9, 20, 27])
    images = mirror_photos(rig, photo_noise=0.01, edge_supersample=32)
    first, second = _fit(rig, annotations(rig, sigma_px=0.5, seed=4), images)
    blur = np.array(list(second.outline["blur_px"].values()))
    assert np.all(np.abs(blur - 1.0) < 0.1), blur
    assert len(second.outline["blur_rounds"]) >= 2  # measured after a solve, then used
    g1, g2 = _errors(first, rig), _errors(second, rig)
    print(f"\nblur 1 px: corners {g1['corner_rms_mm']:.2f} -> {g2['corner_rms_mm']:.2f} mm, normal "
          f"{g1['normal_mean_deg']:.2f} -> {g2['normal_mean_deg']:.2f}°; blur {np.round(blur, 3)}")
    assert g2["corner_rms_mm"] < 0.7 * g1["corner_rms_mm"] and g2["normal_mean_deg"] < 3.0


@pytest.mark.slow
def test_a_contradicted_bar_keeps_its_corners(thin_rig):
    """One bar's reflections in the photos are where a bar 3 cm away would be (the corners say
    otherwise): the stage is dropped for that bar alone, recorded with the reason, and it keeps
    its corners-only geometry."""
    rig, _ = thin_rig
    moved = list(rig.rects)
    r = moved[1]
    moved[1] = replace(r, center=r.center + 0.03 * r.height_axis)
    fake = replace(rig, rects=moved)
    images = mirror_photos(fake, edge_supersample=16)
    first, second = _fit(rig, annotations(rig, sigma_px=0.1, seed=5), images)
    dropped = second.outline["dropped"]
    assert list(dropped) == [rig.names[1]], dropped
    assert "chi^2" in dropped[rig.names[1]]["reason"]
    e1 = rectangle_errors(first.rectangles, dict(zip(rig.names, rig.rects)))[rig.names[1]]
    e2 = rectangle_errors(second.rectangles, dict(zip(rig.names, rig.rects)))[rig.names[1]]
    assert e2["corner_rms_m"] < e1["corner_rms_m"] + 0.002  # not pulled 3 cm by the fake pixels
