"""Automatic corners on analytic mirror-sphere renders of the paper-like rig (tests/light_rig.py):
sub-pixel accuracy against the exact reflections, corner order and names across views, partial
annotations, the identify hook, noise, merged and occluded reflections, a black sphere, bad input,
and a round trip through the light fit. 6 bars x 4 views, 400 x 400 px with the sphere imaged at
~162 px radius (the studio's minimum is 150 px)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from light_rig import RADIUS, rig_bars, rig_cameras

from facelight_addon.base.errors import FaceLightError
from facelight_addon.io.capture import validate_annotations
from facelight_addon.lights.detect import detect_corners, detect_view
from facelight_addon.lights.mirror_sphere import project_reflection, sphere_image_circle
from facelight_addon.lights.solve import CornerObservations, fit_lights
from facelight_addon.testing.mirror_render import render_mirror_sphere, subsample_offsets

CENTER = np.zeros(3)
VIEWS = (0, 4, 7, 11)  # one or two cameras of every triplet
SELECTED = (4, 5, 6, 7, 20, 21)  # two upper pairs and one lower pair of the rig
NAMES = [f"bar{i:02d}" for i in SELECTED]
SIZES = [(0.06, 0.6)] * len(SELECTED)


def environment(d):
    return 0.03 + 0.02 * d[:, 2]  # a dim studio, brighter above


@pytest.fixture(scope="module")
def rig():
    cams_all = rig_cameras(size=(400, 400))
    cams = [cams_all[i] for i in VIEWS]
    rects_all = rig_bars()
    rects = [rects_all[i] for i in SELECTED]
    for cam in cams:
        assert sphere_image_circle(cam, CENTER, RADIUS)[1] >= 150.0
    images, times = {}, []
    for cam in cams:
        t0 = time.perf_counter()
        images[cam.name] = render_mirror_sphere(cam, CENTER, RADIUS, rects, 1.0, environment=environment)
        times.append(time.perf_counter() - t0)
    print(f"\nrender: {np.mean(times):.2f} s per 400x400 view (4x4 sub-samples, {len(rects)} bars)")
    return cams, rects, images


@pytest.fixture(scope="module")
def clean(rig):
    cams, rects, images = rig
    return detect_corners(images, cams, RADIUS, NAMES, bar_sizes=SIZES)


def exact_corners(cam, rect):
    uv, ok = project_reflection(cam, CENTER, RADIUS, rect.corners())
    return uv, bool(ok.all())


def corner_errors(result, cams, rects, names=NAMES):
    """Errors (px) of every written corner against the exact reflection of the same-index 3D corner."""
    errs, seen = [], 0
    for cam in cams:
        for rect, name in zip(rects, names):
            uv, ok = exact_corners(cam, rect)
            q = result.annotations["corners"].get(cam.name, {}).get(name)
            if q is None:
                continue
            seen += 1
            errs.append(np.linalg.norm(np.asarray(q) - uv, axis=1))
    return np.concatenate(errs) if errs else np.zeros(0), seen


# --- renderer ----------------------------------------------------------------------------------
def test_subsample_patterns_are_stratified():
    for s in (2, 4, 5):
        for pattern in ("grid", "rooks"):
            o = subsample_offsets(s, pattern)
            cells = np.floor((o + 0.5) * s).astype(int)
            assert len({tuple(c) for c in cells}) == s * s  # one sample per cell
        o = subsample_offsets(s, "rooks")
        assert len(np.unique(o[:, 0])) == s * s and len(np.unique(o[:, 1])) == s * s
    with pytest.raises(FaceLightError):
        subsample_offsets(4, "jitter")


def test_render_values(rig):
    cams, rects, images = rig
    cam, img = cams[0], images[cams[0].name]
    assert img.shape == (400, 400) and img.dtype == np.float32
    assert img[0, 0] == 0.0 and img[5, 200] == 0.0  # background off the sphere
    uv, _ = exact_corners(cam, rects[0])
    mid = np.round(uv.mean(axis=0)).astype(int)
    assert img[mid[1], mid[0]] == pytest.approx(1.0)  # inside a bar's reflection: L
    assert 0.005 < img[200, 120] < 0.06  # the dim environment on the sphere
    rgb = render_mirror_sphere(cam, CENTER, RADIUS, rects[:1], [1.0, 0.5, 0.25], supersample=2)
    assert rgb.shape == (400, 400, 3)
    assert rgb[mid[1], mid[0]] == pytest.approx([1.0, 0.5, 0.25])
    with pytest.raises(FaceLightError):
        render_mirror_sphere(cam, CENTER, RADIUS, rects, np.ones(4))  # 4 radiances for 6 bars


def test_emitting_side_only(rig):
    cams, rects, _ = rig
    r = rects[0]
    flipped = type(r)(r.center, r.rotation @ np.diag([1.0, -1.0, -1.0]), r.width, r.height)  # normal away
    img = render_mirror_sphere(cams[0], CENTER, RADIUS, [flipped], supersample=1)
    assert img.max() == 0.0


# --- detection accuracy --------------------------------------------------------------------------
def test_every_corner_within_half_a_pixel(rig, clean):
    cams, rects, _ = rig
    err, seen = corner_errors(clean, cams, rects)
    visible = sum(exact_corners(c, r)[1] for c in cams for r in rects)
    assert seen == visible == len(cams) * len(rects)
    rms = float(np.sqrt(np.mean(err ** 2)))
    per_view = np.mean([v["time_s"] for v in clean.report["views"].values()])
    print(f"\ndetection: {err.size} corners, max {err.max():.3f} px, RMS {rms:.3f} px; {per_view:.2f} s per view")
    assert err.max() < 0.5
    assert rms < 0.15


def test_sphere_circles(rig, clean):
    cams, _, _ = rig
    for cam in cams:
        c, r = sphere_image_circle(cam, CENTER, RADIUS)
        got = clean.annotations["sphere"][cam.name]
        assert clean.report["views"][cam.name]["sphere"]["source"] == "outline"
        assert np.linalg.norm(np.asarray(got["center"]) - c) < 0.3
        assert abs(got["radius"] - r) < 0.2
    assert np.linalg.norm(clean.sphere_center - CENTER) < 2e-4  # 0.2 mm


def test_corner_order_is_the_same_physical_corner_in_every_view(rig, clean):
    cams, rects, _ = rig
    for rect, name in zip(rects, NAMES):
        per_view = [np.asarray(clean.annotations["corners"][c.name][name]) for c in cams]
        exact = [exact_corners(c, rect)[0] for c in cams]
        for q, uv in zip(per_view, exact):
            # the nearest exact corner of every detected corner i is corner i (not just close)
            assert np.array_equal(np.argmin(np.linalg.norm(q[:, None] - uv[None], axis=2), axis=1), np.arange(4))
        # and the rule: corner 3 - corner 0 runs up the bar (height towards +Z) in the bar's frame
        assert rect.height_axis[2] > 0


def test_position_order_names(clean):
    assert list(clean.report["bars"]) == NAMES
    for name, entry in clean.report["bars"].items():
        assert entry["naming"] == "position-order"
        assert entry["views"] == sorted(f"cam{i:02d}" for i in VIEWS)
        assert entry["corner_order"] == "rule"
    assert clean.report["missing"] == [] and clean.report["unnamed"] == []
    assert "position" in clean.report["naming_rule"]


def test_annotations_document_validates(rig, clean, tmp_path):
    cams, _, _ = rig
    path = tmp_path / "annotations.json"
    path.write_text(json.dumps(clean.annotations))
    cam_dicts = {c.name: c.to_dict() for c in cams}
    problems = validate_annotations(path, cam_dicts, set(NAMES))
    assert [str(p) for p in problems if p.severity == "error"] == []
    assert clean.annotations["version"] == 1
    json.dumps(clean.report)  # the report is plain JSON


# --- naming ---------------------------------------------------------------------------------------
def test_partial_annotations_anchor_names(rig):
    cams, rects, images = rig
    scrambled = NAMES[::-1]  # a capture whose bar list is not in position order
    truth = dict(zip(NAMES, rects))
    partial = {"version": 1, "corners": {
        cams[1].name: {"bar06": (exact_corners(cams[1], truth["bar06"])[0] + 0.4).tolist()},
        cams[3].name: {"bar21": exact_corners(cams[3], truth["bar21"])[0].tolist()}}}
    res = detect_corners(images, cams, RADIUS, scrambled, bar_sizes=SIZES, annotations=partial)
    bars = res.report["bars"]
    assert bars["bar06"]["naming"] == "annotation" and bars["bar21"]["naming"] == "annotation"
    for name in ("bar06", "bar21"):  # anchored names are right in every view, corner order too
        err, _ = corner_errors(res, cams, [truth[name]], [name])
        assert err.size == 16 and err.max() < 0.5
    # the anchors contradict the position order, so no other bar takes a (wrong) position name
    assert set(bars) == {"bar06", "bar21"}
    assert len(res.report["unnamed"]) == 4
    assert all("contradict the position order" in e["not_written"] for e in res.report["unnamed"])
    assert any("contradict the position order" in w for w in res.report["warnings"])
    assert {n for per in res.annotations["corners"].values() for n in per} == {"bar06", "bar21"}
    # the detector's corners replace the (offset) annotated ones
    assert np.abs(np.asarray(res.annotations["corners"][cams[1].name]["bar06"])
                  - exact_corners(cams[1], truth["bar06"])[0]).max() < 0.5


def test_a_missing_bar_does_not_shift_the_position_names(rig):
    """bar05 is not in the photos: position order alone would call bar06 "bar05", bar07 "bar06" and
    so on. Without anchors no bar is named; an annotated bar06 names the stretch after it (as many
    bars as names there), and the stretch before it (bar04 alone for bar04 and bar05) stays
    unnamed, with the reason."""
    cams, rects, _ = rig
    gone = NAMES.index("bar05")
    kept = [r for k, r in enumerate(rects) if k != gone]
    views = cams[:2]
    images = {c.name: render_mirror_sphere(c, CENTER, RADIUS, kept, 1.0, environment=environment) for c in views}
    alone = detect_corners(images, views, RADIUS, NAMES, bar_sizes=SIZES)
    assert alone.report["bars"] == {} and len(alone.report["unnamed"]) == 5
    assert all("cannot say which bar is missing" in e["not_written"] for e in alone.report["unnamed"])
    truth = dict(zip(NAMES, rects))
    anchor = {views[0].name: {"bar06": exact_corners(views[0], truth["bar06"])[0].tolist()}}
    res = detect_corners(images, views, RADIUS, NAMES, bar_sizes=SIZES, annotations=anchor)
    named = res.report["bars"]
    assert set(named) == {"bar06", "bar07", "bar20", "bar21"}
    assert named["bar06"]["naming"] == "annotation"
    assert all(named[n]["naming"] == "position-order" for n in ("bar07", "bar20", "bar21"))
    err, seen = corner_errors(res, views, [truth[n] for n in named], list(named))
    assert seen == 8 and err.max() < 0.5  # each name on its own bar
    assert [e["not_written"] for e in res.report["unnamed"]] == [
        "only 1 bars found between the start and bar06 of the position order for the 2 names bar04, bar05: "
        "position order cannot say which bar is missing, so none is named; annotate one of them"]
    assert res.report["missing"] == ["bar04", "bar05"]


def test_annotation_in_a_flipped_corner_order_is_followed(rig):
    cams, rects, images = rig
    uv = exact_corners(cams[0], rects[2])[0][[2, 3, 0, 1]]  # someone's frame: height pointing down
    res = detect_corners(images, cams, RADIUS, NAMES, bar_sizes=SIZES,
                         annotations={cams[0].name: {NAMES[2]: uv.tolist()}})
    assert res.report["bars"][NAMES[2]]["corner_order"] == "annotation"
    for cam in cams:
        q = np.asarray(res.annotations["corners"][cam.name][NAMES[2]])
        assert np.abs(q - exact_corners(cam, rects[2])[0][[2, 3, 0, 1]]).max() < 0.5


def test_identify_hook_names_bars(rig):
    cams, rects, images = rig
    truth = {n: r.center / np.linalg.norm(r.center) for n, r in zip(NAMES, rects)}
    calls = []

    def identify(dirs):
        calls.append(dirs.shape)
        d = dirs.mean(axis=0)
        name = max(truth, key=lambda n: d @ truth[n])
        return None if name == "bar20" else name  # the hook may give up on a bar

    res = detect_corners(images, cams, RADIUS, NAMES[::-1], bar_sizes=SIZES, identify=identify)
    assert calls and all(s == (4, 3) for s in calls)
    bars = res.report["bars"]
    assert {n for n in bars if bars[n]["naming"] == "frame-shading"} == set(NAMES) - {"bar20"}
    assert bars["bar20"]["naming"] == "elimination"  # the only name left
    err, seen = corner_errors(res, cams, rects)
    assert seen == 24 and err.max() < 0.5


def test_identify_hook_bad_answers_are_reported(rig):
    cams, rects, images = rig
    res = detect_corners(images, cams, RADIUS, NAMES, bar_sizes=SIZES, identify=lambda d: "nope")
    assert any("not a bar of the capture" in w for w in res.report["warnings"])
    assert all(b["naming"] == "position-order" for b in res.report["bars"].values())


# --- degradation -------------------------------------------------------------------------------
@pytest.mark.parametrize("sigma", [0.01, 0.03])
def test_noise(rig, sigma):
    cams, rects, images = rig
    rng = np.random.default_rng(7)
    noisy = {k: v + rng.normal(0.0, sigma, v.shape) for k, v in images.items()}
    res = detect_corners(noisy, cams, RADIUS, NAMES, bar_sizes=SIZES)
    err, seen = corner_errors(res, cams, rects)
    print(f"\nnoise sigma {sigma} x L: {seen} bar views, max {err.max():.3f} px, RMS {np.sqrt(np.mean(err ** 2)):.3f} px")
    assert seen == 24 and err.max() < 0.5


def test_merged_and_occluded_reflections_are_reported(rig):
    cams, rects, images = rig
    imgs = {k: v.astype(np.float64).copy() for k, v in images.items()}
    # cam04: a bright bridge (flare) joins the reflections of bar04 and bar05
    c = cams[1]
    m4, m5 = exact_corners(c, rects[0])[0].mean(axis=0), exact_corners(c, rects[1])[0].mean(axis=0)
    y, (x0, x1) = int(round(0.5 * (m4[1] + m5[1]))), sorted((int(m4[0]), int(m5[0])))
    imgs[c.name][y - 1 : y + 2, x0 : x1 + 1] = 1.0
    # cam07: a dark rod across the middle of bar06's reflection
    c = cams[2]
    m6 = exact_corners(c, rects[2])[0].mean(axis=0).astype(int)
    imgs[c.name][m6[1] - 2 : m6[1] + 2, m6[0] - 8 : m6[0] + 8] = 0.03
    res = detect_corners(imgs, cams, RADIUS, NAMES, bar_sizes=SIZES)
    rep = res.report
    merged = rep["views"][cams[1].name]["rejected"]
    assert len(merged) == 1 and "not a quadrilateral" in merged[0]["reason"]
    # the component is split at its cores (above half the plateau): bar04's core is clean and
    # keeps this view (its corners are checked below), bar05's carries the bridge and is rejected
    assert cams[1].name in rep["bars"]["bar04"]["views"]
    assert cams[1].name not in rep["bars"]["bar05"]["views"]
    assert len(rep["bars"]["bar05"]["views"]) == 3
    assert cams[2].name not in rep["bars"]["bar06"]["views"]
    pieces = [u for u in rep["unnamed"] if cams[2].name in u["dropped_views"]]
    assert pieces and all("merged or cut" in u["dropped_views"][cams[2].name] for u in pieces)
    err, seen = corner_errors(res, cams, rects)
    assert seen == 24 - 2 and err.max() < 0.5  # every other bar view is still found and right


def test_black_sphere_needs_a_hint(rig):
    cams, rects, _ = rig
    black = {c.name: render_mirror_sphere(c, CENTER, RADIUS, rects, supersample=2) for c in cams[:3]}
    res = detect_corners(black, cams[:3], RADIUS, NAMES, bar_sizes=SIZES,
                         sphere_hint={"center": [0.0005, -0.0005, 0.0003]})
    assert all(v["sphere"]["source"] == "prior" for v in res.report["views"].values())
    assert any("sphere_hint" in w for w in res.report["warnings"])
    err, seen = corner_errors(res, cams[:3], rects)
    assert seen == 18 and err.max() < 0.5
    # a per-view circle hint works the same way
    circles = {c.name: dict(zip(("center", "radius"), sphere_image_circle(c, CENTER, RADIUS))) for c in cams[:3]}
    res = detect_corners(black, cams[:3], RADIUS, NAMES, bar_sizes=SIZES, sphere_hint=circles)
    assert all(v["sphere"]["source"] == "hint" for v in res.report["views"].values())
    # no hint: the detector says the sphere is placed from the reflections only
    vd = detect_view(black[cams[0].name], cams[0])
    assert vd.circle["source"] == "reflections" and "sphere_hint" in vd.circle["note"]


def test_bad_input(rig):
    cams, _, images = rig
    one = {cams[0].name: images[cams[0].name]}
    with pytest.raises(FaceLightError, match="camera is 400x400"):
        detect_corners({cams[0].name: np.zeros((10, 12))}, cams, RADIUS, NAMES)
    bad = images[cams[0].name].astype(np.float64).copy()
    bad[3, 3] = np.nan
    with pytest.raises(FaceLightError, match="NaN"):
        detect_corners({cams[0].name: bad}, cams, RADIUS, NAMES)
    with pytest.raises(FaceLightError, match="lacks"):
        detect_corners({"camXX": images[cams[0].name]}, cams, RADIUS, NAMES)
    with pytest.raises(FaceLightError, match="black"):
        detect_corners({cams[0].name: np.zeros((400, 400))}, cams, RADIUS, NAMES)
    with pytest.raises(FaceLightError, match="radius"):
        detect_corners(one, cams, 0.0, NAMES)
    with pytest.raises(FaceLightError, match="sphere_hint"):
        detect_corners(one, cams, RADIUS, NAMES, sphere_hint={"center": [0, 0]})
    with pytest.raises(FaceLightError, match="lacks"):
        detect_corners(one, cams, RADIUS, NAMES, annotations={cams[0].name: {"barZZ": [[0, 0]] * 4}})
    with pytest.raises(FaceLightError, match="4 finite"):
        detect_corners(one, cams, RADIUS, NAMES, annotations={cams[0].name: {NAMES[0]: [[0, 0]] * 3}})
    with pytest.raises(FaceLightError, match="unique"):
        detect_corners(one, cams, RADIUS, ["a", "a"])
    with pytest.raises(FaceLightError, match="expected an"):
        detect_view(np.zeros((4, 4, 4, 4)))


# --- round trip ---------------------------------------------------------------------------------
def test_round_trip_through_the_light_fit(rig, clean):
    cams, rects, _ = rig
    obs = CornerObservations.from_annotations(clean.annotations["corners"], cams, NAMES)
    assert len(obs) == 4 * 24
    fit = fit_lights(cams, NAMES, SIZES, RADIUS, obs, clean.annotations["sphere"])
    err_mm = np.concatenate([np.linalg.norm(fit.rectangles[n].corners() - r.corners(), axis=1)
                             for n, r in zip(NAMES, rects)]) * 1000.0
    rms_mm = float(np.sqrt(np.mean(err_mm ** 2)))
    print(f"\nround trip: detect -> fit_lights: corner RMS {rms_mm:.2f} mm (max {err_mm.max():.2f} mm), "
          f"reprojection RMS {np.sqrt(np.mean(fit.residuals_px ** 2)):.3f} px, sphere centre off by "
          f"{1000 * np.linalg.norm(fit.sphere_center - CENTER):.3f} mm; {fit.time_s:.1f} s")
    assert np.sqrt(np.mean(fit.residuals_px ** 2)) < 0.2
    assert rms_mm < 15.0  # the fit's own limit on this rig is ~7 mm with exact corners (normal prior vs tilt)


# --- Cycles capture ----------------------------------------------------------------------------
SAMPLE = Path(__file__).resolve().parents[1] / "sample_scenes" / "sample"


@pytest.mark.slow
def test_cycles_sample_capture_corners():
    """Every bar reflection of the Cycles `sample` capture (12 views x 32 bars, 64 spp, box filter,
    UV-sphere mirror) against project_reflection of the ground-truth rectangles (annotations.json).
    The pairs' bars are often < 1 px apart: split pieces, nearest-component masking, then a joint
    refit of touching reflections on the photo minus their neighbours' modelled light. Measured:
    384/384, max 0.25 px, RMS 0.036 px (before the joint refit: 3 corners > 0.5 px, max 1.23 px,
    where the two bars of a pair touch at a corner: cam00 bar30, cam05 bar16). Bound: all found,
    every corner within 0.5 px (the issue's target)."""
    ann_path = SAMPLE / "mirror" / "annotations.json"
    if not ann_path.exists():
        pytest.skip(f"Cycles sample capture not present ({SAMPLE}); the tiny synthetic capture's 36 px spheres "
                    "are too small for this bound")
    from facelight_addon.io.capture import load_capture
    from facelight_addon.io.exr import read_exr

    cap = load_capture(SAMPLE)
    ann = json.loads(ann_path.read_text())
    hint = ann["sphere"]
    errs, found, total = [], 0, 0
    for cam in cap.cameras:
        vd = detect_view(read_exr(cap.path(cap.mirror_sphere.images[cam.name])), cam, sphere_hint=hint,
                         sphere_radius=cap.mirror_sphere.radius)
        for quad in ann["corners"].get(cam.name, {}).values():
            total += 1
            q = np.asarray(quad)
            if not vd.quads:
                continue
            d = min(vd.quads, key=lambda Q: np.linalg.norm(Q.corners.mean(axis=0) - q.mean(axis=0))).corners
            if np.linalg.norm(d.mean(axis=0) - q.mean(axis=0)) > 5.0:
                continue
            found += 1
            perms = [np.roll(p, k) for p in (np.arange(4), np.arange(4)[::-1]) for k in range(4)]
            errs.append(min((np.linalg.norm(d[p] - q, axis=1) for p in perms), key=lambda e: e.max()))
    err = np.concatenate(errs)
    print(f"\nCycles sample: {found}/{total} quads, corner max {err.max():.3f} px, RMS "
          f"{np.sqrt(np.mean(err ** 2)):.3f} px, {(err > 0.5).sum()} corners > 0.5 px")
    assert total == 384 and found == total
    assert err.max() < 0.5 and np.sqrt(np.mean(err ** 2)) < 0.045


def _views_found(res, truth: dict, names) -> dict:
    """Per bar, the views holding a detected quad whose every corner is within 1.5 px of the
    bar's true corners (in any cyclic order or direction)."""
    found = {n: 0 for n in names}
    for cam, quads in (res.annotations.get("corners") or {}).items():
        for quad in quads.values():
            q = np.asarray(quad)
            errs = {n: min(np.max(np.linalg.norm(np.roll(q, k, 0)[::s] - np.asarray(t), axis=1))
                           for k in range(4) for s in (1, -1))
                    for n, t in truth[cam].items()}
            best = min(errs, key=errs.get)
            if errs[best] <= 1.5:
                found[best] += 1
    return found


@pytest.mark.slow
def test_thin_reflections_of_a_pair_are_each_found():
    """The rig matrix's base rig (facelight_addon.testing.rigs: 5 cm bars at 0.9-1.2 m, the
    sphere imaged at 85 px): reflections 1.5-2 px wide with no plateau, the two bars of a pair
    3-4 px apart. Before the moments fallback the contour fit rejected them (15 of 32 bars on
    the whole rig); before the clusters were points in space, the two bars of pair 15 were mixed
    up across views (the sphere's parallax is half their angle) and a piece seen in fewer views
    took bar30's name. Every bar of the whole rig (12 views, 32 bars; a subset shows neither
    failure) is found in 2+ views with its corners within 1.5 px."""
    from facelight_addon.testing.rigs import RigSpec, annotations, make_rig, mirror_photos

    rig = make_rig(RigSpec())
    photos = mirror_photos(rig)
    truth = annotations(rig, 0.0, seed=1)["corners"]
    res = detect_corners(photos, rig.cameras, rig.sphere_radius, rig.names, bar_sizes=rig.sizes)
    found = _views_found(res, truth, rig.names)
    assert all(v >= 2 for v in found.values()), found


@pytest.mark.slow
def test_a_dark_studio_sphere_is_placed_where_the_views_agree():
    """The rig matrix's dark studio (no silhouette, no sphere_hint): the circles around the
    reflections put the sphere 7 mm off and 23 of 32 bars were found. The sphere is now moved to
    where the most views' quads agree across views: it lands within 1 mm, every bar is found in
    2+ views with its corners within 1.5 px, and the report says how far it moved."""
    from facelight_addon.testing.rigs import RigSpec, annotations, make_rig, mirror_photos

    rig = make_rig(RigSpec(dark=True))
    photos = mirror_photos(rig)
    truth = annotations(rig, 0.0, seed=1)["corners"]
    res = detect_corners(photos, rig.cameras, rig.sphere_radius, rig.names, bar_sizes=rig.sizes)
    assert any("where the most views' quads agree" in w for w in res.report["warnings"])
    assert 1e3 * np.linalg.norm(res.sphere_center - rig.sphere_center) < 1.0
    found = _views_found(res, truth, rig.names)
    assert all(v >= 2 for v in found.values()), found


@pytest.mark.slow
def test_a_blurred_views_thin_reflections_keep_their_width():
    """The base rig photographed through 1 px of Gaussian blur (and sharp): the view's blur is
    read off its reflections' ends, and the thin reflections' widths are taken from their light's
    spread less that blur, not from the half-level contour, which the blur widens (by 1.1 px).
    Measured in this view: each quad's worst corner 1.02 -> 0.75 px off in the median, 77 -> 81 %
    of the quads within 1.5 px; blur 1.01 px. A sharp view keeps its contour widths."""
    from facelight_addon.testing.rigs import RigSpec, annotations, make_rig, mirror_photos

    def worst_corners(rig, photo):
        cam = rig.cameras[0]
        view = detect_view(photo, cam, sphere_radius=rig.sphere_radius)
        truth = [np.asarray(q) for q in annotations(rig, 0.0, seed=1)["corners"][cam.name].values()]
        worst = []
        for q in view.quads:
            orders = [np.roll(t, k, 0) for t in truth for k in range(4)] + [np.roll(t[::-1], k, 0) for t in truth
                                                                            for k in range(4)]
            worst.append(min(np.linalg.norm(o - q.corners, axis=1).max() for o in orders))
        return view, np.array(worst)

    blurred = make_rig(RigSpec(blur_px=1.0)).subset([0])
    view, worst = worst_corners(blurred, mirror_photos(blurred)["cam00"])
    assert view.blur_px == pytest.approx(1.0, abs=0.1)
    assert len(worst) >= 24
    assert np.median(worst) < 0.85 and np.mean(worst < 1.5) > 0.75, (np.median(worst), np.mean(worst < 1.5))
    sharp = make_rig(RigSpec()).subset([0])
    view, worst = worst_corners(sharp, mirror_photos(sharp)["cam00"])
    assert view.blur_px < 0.3
    assert not any("deblurred" in b for b in view.blobs)
    assert np.median(worst) < 0.2


@pytest.mark.slow
def test_a_pair_blurred_into_one_outline_is_split_and_named():
    """The rig matrix's 1 px blur row: bar14 and bar15 (a pair 10 cm apart) merge into one outline
    in 11 of 12 views, 3.7-4.5 times a bar's angular width for its height, and the aspect check
    dropped it, so bar14 was never found and position order shifted the names after it. Now the
    outline is split at the bars' known width (each keeps one outer long side): both bars are
    found in every view with their corners within 1.5 px, and every written name is right."""
    from facelight_addon.testing.rigs import RigSpec, annotations, make_rig, mirror_photos

    rig = make_rig(RigSpec(blur_px=1.0)).subset(cameras=[0, 3, 4], bars=range(14, 18))
    photos = mirror_photos(rig)
    truth = annotations(rig, 0.0, seed=1)["corners"]
    res = detect_corners(photos, rig.cameras, rig.sphere_radius, rig.names, bar_sizes=rig.sizes)
    notes = [b.get("note", "") for v in res.views.values() for b in v.blobs]
    assert sum("side by side" in n for n in notes) >= 3  # the 14/15 outline in every view (and 16/17 in some)
    for bar in res.bars:
        if len(bar.corners) < 2:
            continue
        for cam, q in bar.corners.items():
            err = {n: np.linalg.norm(np.asarray(t) - q, axis=1).max() for n, t in truth[cam].items()}
            nearest = min(err, key=err.get)
            assert bar.name is None or bar.name == nearest, (bar.name, nearest, cam)
    written = res.annotations["corners"]
    assert set(res.report["bars"]) == set(rig.names)
    for name in ("bar14", "bar15"):
        got = [np.linalg.norm(np.asarray(written[c][name]) - np.asarray(truth[c][name]), axis=1).max()
               for c in written if name in written[c]]
        assert len(got) == 3 and max(got) < 1.5, (name, got)


def test_a_second_outline_over_a_bars_light_is_dropped():
    """Two quads of one view sharing pixels cannot both be bars: the one of the bar seen in fewer
    views is dropped there (a pair's merged outline otherwise clusters into an extra "bar" that
    takes a position name). Touching reflections (0 px overlap) and ones 0.2 px into each other
    (the sample's touching pairs reach -0.19 px) are both kept."""
    from facelight_addon.lights.detect import DetectedBar
    from facelight_addon.lights.detect.overlaps import drop_overlapping_quads

    def strip(x0, width, y0=10.0, length=40.0):
        return np.array([[x0, y0], [x0 + width, y0], [x0 + width, y0 + length], [x0, y0 + length]])

    def bar(views, quad):
        return DetectedBar(None, {v: quad.copy() for v in views}, np.zeros((4, 3)), None, "rule")

    strong = bar([f"cam{i:02d}" for i in range(6)], strip(100.0, 2.0))
    touching = bar([f"cam{i:02d}" for i in range(6)], strip(102.0, 2.0))
    close = bar(["cam00", "cam01", "cam02"], strip(103.8, 2.0))  # 0.2 px into `touching`
    extra = bar(["cam00", "cam01"], strip(101.4, 2.4))  # 0.6 px into `strong`, 2 px into `touching`
    bars = [strong, touching, close, extra]
    notes = drop_overlapping_quads(bars)
    assert len(strong.corners) == 6 and len(touching.corners) == 6 and len(close.corners) == 3
    assert extra.corners == {} and set(extra.dropped) == {"cam00", "cam01"}
    assert "overlaps the quad of a bar seen in 6 views" in extra.dropped["cam00"] and len(notes) == 2
