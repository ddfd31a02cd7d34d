"""Light fit (stage 1, corners): accuracy on the paper-like rig (tests/light_rig.py) and stiff or
extreme cases. Every stiff case either converges (finite result, bounded error) or stops with a
FaceLightError naming the condition number; none may return NaN.

Measured here (4 bars of 2 pairs, views of 2 or 4 rig triplets, sphere imaged at ~163 px):
- noiseless, with or without the prior: corners to ~1e-7 mm (the corners' noise is estimated
  from their residuals, so exact corners outweigh the prior);
- σ = 0.5 px, 12 views, default prior (5° about the cameras' aim point), 8 seeds: corner RMS
  6.5-15.1 mm (mean 10.0), normal 2.1-4.7° (mean over bars). The old prior (weight 0.3 towards
  the sphere, here also the bars' aim) gave 3.9-5.9 mm: it was ~4x stronger than a 5° one, and a
  bias wherever bars are not aimed at the sphere; stage 2 (outlines) carries the yaw now;
- σ = 0.5 px without the prior: corner RMS 12-42 mm, normal 2.5-11° (the yaw is weakly seen).
"""

import math

import numpy as np
import pytest
from light_rig import RADIUS, annotate, rig_bars, rig_cameras

from facelight_addon.base.errors import FaceLightError
from facelight_addon.bench.lights import rectangle_errors, summarize_geometry
from facelight_addon.geometry.camera import Camera, look_at
from facelight_addon.lights.mirror_sphere import project_reflection, sphere_image_circle
from facelight_addon.lights.model import BarLight, EnvMap, Lights, Rectangle, load_lights, save_lights
from facelight_addon.lights.solve import CornerObservations, LightFitOptions, fit_lights


# --- helpers ---------------------------------------------------------------------------------
def names_of(rects):
    return [f"bar{i:02d}" for i in range(len(rects))]


def bar_at(az_deg, el_deg, distance, size=(0.06, 0.6)):
    """A bar facing the sphere (at the origin) from azimuth/elevation as in light_rig."""
    a, e = np.radians(az_deg), np.radians(el_deg)
    d = np.array([np.sin(a) * np.cos(e), -np.cos(a) * np.cos(e), np.sin(e)])
    n = -d
    h = np.array([0.0, 0.0, 1.0]) - n[2] * n
    h /= np.linalg.norm(h)
    return Rectangle(distance * d, np.column_stack([np.cross(h, n), h, n]), *size)


def fit_or_stop(cams, rects, corners, circles, opts=None, sphere_init=None):
    """('converged', fit, errors) or ('stopped', message, None); asserts the contract: a finite
    result, or a FaceLightError that names the condition number."""
    names = names_of(rects)
    obs = CornerObservations.from_annotations(corners, cams, names)
    try:
        fit = fit_lights(cams, names, [(r.width, r.height) for r in rects], RADIUS, obs, circles,
                         opts or LightFitOptions(), sphere_init=sphere_init)
    except FaceLightError as err:
        assert "condition number" in str(err), str(err)
        assert "\n" not in str(err)
        return "stopped", str(err), None
    assert np.all(np.isfinite(fit.sphere_center))
    assert set(fit.rectangles) == set(fit.bar_condition) == set(names)  # every bar placed, none skipped
    for r in fit.rectangles.values():
        assert np.all(np.isfinite(r.center)) and np.all(np.isfinite(r.rotation))
    assert np.all(np.isfinite(fit.residuals_px)) and math.isfinite(fit.condition)
    assert all(math.isfinite(v) for v in fit.bar_condition.values())
    return "converged", fit, rectangle_errors(fit.rectangles, dict(zip(names, rects)))


@pytest.fixture(scope="module")
def cams6():
    return rig_cameras(2)


@pytest.fixture(scope="module")
def bars4():
    return rig_bars(2)


# --- accuracy --------------------------------------------------------------------------------
def test_noiseless_corners_recover_rectangles_without_prior():
    cams, rects = rig_cameras(4), rig_bars(2)
    corners, circles = annotate(cams, rects, sigma=0.0)
    state, fit, err = fit_or_stop(cams, rects, corners, circles, LightFitOptions(normal_prior_deg=None))
    assert state == "converged" and fit.success
    assert max(e["corner_max_m"] for e in err.values()) < 1e-4  # < 0.1 mm
    assert max(e["normal_deg"] for e in err.values()) < 1e-3
    assert np.linalg.norm(fit.sphere_center) < 1e-6
    assert not fit.outliers and fit.stages == ["corners"]
    assert fit.image_radius_px == pytest.approx(2600 * RADIUS / 0.8, rel=0.02)


def test_half_pixel_noise_within_measured_bound():
    """σ = 0.5 px, 12 views, default prior: measured corner RMS <= 15.1 mm and normal <= 4.7° over
    8 seeds (module docstring; this seed 9.6 mm, 3.0°); bounds with ~35 % margin. The corners'
    noise is estimated from their residuals."""
    cams, rects = rig_cameras(4), rig_bars(2)
    corners, circles = annotate(cams, rects, sigma=0.5, seed=3)
    state, fit, err = fit_or_stop(cams, rects, corners, circles)
    assert state == "converged" and fit.success
    g = summarize_geometry(err)
    assert g["corner_rms_mm"] < 20.0
    assert g["normal_mean_deg"] < 6.3
    assert np.linalg.norm(fit.sphere_center) < 1e-4  # exact circles pin the sphere
    rms_px = float(np.sqrt(np.mean(fit.residuals_px ** 2)))
    assert 0.3 < rms_px < 1.0  # the residual looks like the noise (sqrt(2) * 0.5 px, minus the fit)
    assert 0.4 < fit.corner_sigma_px < 0.6 and fit.corner_sigma_source.startswith("estimated")


def test_default_prior_does_not_bias_exact_corners(cams6, bars4):
    """The rig's bars are tilted up to 3° off the cameras' aim: from exact corners the default
    prior leaves them where the corners put them (issue 12: <= 0.5 mm and 0.2°), since the fit
    weighs the corners by the noise they show."""
    corners, circles = annotate(cams6, bars4, sigma=0.0)
    state, fit, err = fit_or_stop(cams6, bars4, corners, circles)
    assert state == "converged"
    assert max(e["corner_max_m"] for e in err.values()) < 5e-4
    assert max(e["normal_deg"] for e in err.values()) < 0.2
    np.testing.assert_allclose(fit.aim_point, np.zeros(3), atol=1e-9)  # the cameras look at the origin
    assert fit.aim_source.startswith("where the cameras' optical axes meet")


def test_prior_record_says_how_far_it_moved_each_bar(cams6, bars4):
    """With the corners' noise fixed at 0.5 px the prior does pull exact corners' bars (towards the
    aim, off their 1-3° tilts). The record's shift without the prior (a Gauss-Newton step of the
    data alone) matches the true displacement, since the fit without the prior is exact here."""
    corners, circles = annotate(cams6, bars4, sigma=0.0)
    state, fit, err = fit_or_stop(cams6, bars4, corners, circles, LightFitOptions(corner_sigma_px=0.5))
    assert state == "converged" and fit.corner_sigma_source == "given"
    for name, rect in zip(names_of(bars4), bars4):
        rec = fit.prior[name]
        true_shift = 1e3 * err[name]["corner_max_m"]
        assert true_shift > 0.05  # the prior moved it measurably
        assert rec["shift_without_prior_mm"] == pytest.approx(true_shift, rel=0.25)
        assert rec["turn_without_prior_deg"] == pytest.approx(err[name]["normal_deg"], rel=0.25)
        tilt = np.degrees(np.arccos(np.clip(-rect.center @ rect.normal / np.linalg.norm(rect.center), -1, 1)))
        assert rec["aim_offset_deg"] < tilt + 0.1  # pulled towards the aim, not past it
        assert 0.0 < rec["prior_cost_share"] < 1.0 and not rec["held_by_prior"]


def test_lights_json_round_trip(tmp_path, cams6, bars4):
    corners, circles = annotate(cams6, bars4, sigma=0.25)
    _, fit, _ = fit_or_stop(cams6, bars4, corners, circles)
    rng = np.random.default_rng(0)
    bars = []
    for name, rect in fit.rectangles.items():
        pos = rect.sample_points(10)
        bars.append(BarLight(name, rect, pos, rng.uniform(0.1, 2.0, (10, 3)), fit.bar_rms_px[name],
                             {"condition": fit.bar_condition[name]}))
    env = EnvMap(rng.normal(size=(450, 3)), rng.uniform(0, 1, (450, 3)))
    lights = Lights(fit.sphere_center, RADIUS, bars, env, {"calibration": {"stages": fit.stages}})
    path = save_lights(lights, tmp_path / "lights.json")
    back = load_lights(path)
    assert [b.name for b in back.bars] == [b.name for b in bars]
    np.testing.assert_array_equal(back.sphere_center, lights.sphere_center)
    assert back.sphere_radius == RADIUS
    for a, b in zip(bars, back.bars):
        np.testing.assert_array_equal(a.rect.center, b.rect.center)
        np.testing.assert_array_equal(a.rect.rotation, b.rect.rotation)
        np.testing.assert_array_equal(a.positions, b.positions)
        np.testing.assert_array_equal(a.intensities, b.intensities)
        assert (a.rect.width, a.rect.height, a.residual_px) == (b.rect.width, b.rect.height, b.residual_px)
        assert b.extra["condition"] == a.extra["condition"]
    np.testing.assert_array_equal(back.envmap.directions, env.directions)
    np.testing.assert_array_equal(back.envmap.intensities, env.intensities)
    assert back.extra == {"calibration": {"stages": ["corners"]}}
    # the fixed field names (design.md "Outputs")
    import json
    doc = json.loads(path.read_text())
    assert set(doc) >= {"version", "sphere", "bars", "envmap"} and doc["version"] == 1
    assert set(doc["bars"][0]) >= {"name", "center", "width_axis", "height_axis", "normal", "width", "height",
                                   "points", "residual_px"}
    assert set(doc["bars"][0]["points"][0]) == {"position", "intensity"}


# --- stiff and extreme cases -----------------------------------------------------------------
def test_bar_seen_by_one_view_only(cams6, bars4):
    """bar00 annotated in cam00 alone: converges (known size gives depth, the prior the yaw);
    noiseless it is placed within a few mm (the prior bias), and without the prior exactly."""
    def only_cam00(corners):
        for cam in corners:
            if cam != "cam00":
                corners[cam].pop("bar00", None)
        return corners

    corners, circles = annotate(cams6, bars4, sigma=0.0)
    state, fit, err = fit_or_stop(cams6, bars4, only_cam00(corners), circles)
    assert state == "converged"
    assert err["bar00"]["corner_rms_m"] < 0.005 and err["bar00"]["normal_deg"] < 3.0
    obs = fit.observations
    assert set(obs.cam[obs.bar == 0].tolist()) == {0}
    state, fit, err = fit_or_stop(cams6, bars4, only_cam00(annotate(cams6, bars4, sigma=0.0)[0]), circles,
                                  LightFitOptions(normal_prior_deg=None))
    assert state == "converged" and err["bar00"]["corner_max_m"] < 1e-4
    # with noise one view still places it, only less well (measured 8.7 mm at σ = 0.5 with the prior)
    corners, _ = annotate(cams6, bars4, sigma=0.5)
    state, fit, err = fit_or_stop(cams6, bars4, only_cam00(corners), circles)
    assert state == "converged" and err["bar00"]["corner_rms_m"] < 0.02


def _cluster(spread):
    """Three cameras within `spread` metres of one spot, all looking at the sphere."""
    base = np.array([0.3, -0.75, 0.1])
    W, H, f = 1100, 1000, 2600.0
    K = [[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]]
    offsets = [(-spread, 0, 0), (spread, 0, 0), (0, 0, spread)]
    return [Camera(f"cam{k:02d}", W, H, K, look_at(base + np.array(o), [0, 0, 0])) for k, o in enumerate(offsets)]


@pytest.mark.parametrize("spread", [0.005, 0.0])
def test_narrow_baseline_nearly_parallel_rays(bars4, spread):
    """All views within 1 cm (and all at one spot): the reflected rays of a corner are nearly
    parallel. Converges: the known size fixes the depth and the prior the yaw (measured at
    σ = 0.5: 11.9 mm with the 5° prior, 139 mm without, at 1 cm and at one spot). The sphere's
    circles keep the whole problem conditioned (measured condition ~210 at 1 cm, 3000-7800 at one
    spot). At one spot the cameras' axes do not meet: the aim point takes the sphere's depth."""
    cams = _cluster(spread)
    corners, circles = annotate(cams, bars4, sigma=0.5)
    state, fit, err = fit_or_stop(cams, bars4, corners, circles)
    assert state == "converged"
    assert max(e["corner_rms_m"] for e in err.values()) < 0.015
    state, fit, err = fit_or_stop(cams, bars4, corners, circles, LightFitOptions(normal_prior_deg=None))
    assert state == "converged"
    assert max(e["corner_rms_m"] for e in err.values()) < 0.3  # poorly determined, but finite and near


def test_one_misclicked_corner_is_flagged(cams6, bars4):
    corners, circles = annotate(cams6, bars4, sigma=0.25)
    _, clean, err_clean = fit_or_stop(cams6, bars4, corners, circles)
    corners["cam03"]["bar01"][2][0] += 20.0
    state, fit, err = fit_or_stop(cams6, bars4, corners, circles)
    assert state == "converged"
    flagged = [(c, b, k) for c, b, k, _ in fit.outliers]
    assert flagged == [("cam03", "bar01", 2)]
    assert fit.outliers[0][3] > 15.0
    # the soft-L1 loss keeps the bar where the clean fit put it (measured 2.1 vs 2.6 mm)
    assert err["bar01"]["corner_rms_m"] < err_clean["bar01"]["corner_rms_m"] + 0.002
    assert fit.bar_rms_px["bar01"] < 1.0  # the flagged corner is left out of the bar's RMS


def test_sphere_initialised_2cm_off_is_recovered(cams6, bars4):
    """The block sweeps alone moved the sphere only a little per sweep (bars and sphere are
    strongly coupled): from 2 cm off they ended 9-17 mm off after 8 sweeps. The joint solve
    (sphere + every bar, exact Schur steps) that follows them recovers it."""
    corners, circles = annotate(cams6, bars4, sigma=0.25)
    state, fit, err = fit_or_stop(cams6, bars4, corners, circles, sphere_init=[0.02, 0.0, 0.0])
    assert state == "converged" and fit.converged, fit.message
    assert np.linalg.norm(fit.sphere_center) < 1e-3
    assert max(e["corner_rms_m"] for e in err.values()) < 0.01


def test_a_sphere_start_2cm_off_reaches_the_fit_of_the_default_start(cams6, bars4):
    """Corners alone (no circles), σ = 0.25 px: started with the sphere 2 cm off (most of its
    radius), the joint fit converges to the same sphere and bars as from its own start (measured:
    the sphere 0.12 mm from the truth both ways, the bars within 0.01 mm of each other)."""
    corners, circles = annotate(cams6, bars4, sigma=0.25)
    state_off, off, _ = fit_or_stop(cams6, bars4, corners, {}, sphere_init=[0.02, 0.0, 0.0])
    state, own, _ = fit_or_stop(cams6, bars4, corners, {})
    assert state_off == state == "converged"
    assert np.linalg.norm(off.sphere_center - own.sphere_center) < 1e-5
    assert np.linalg.norm(off.sphere_center) < 1e-3  # the truth is at the origin
    for name, rect in own.rectangles.items():
        assert np.max(np.abs(off.rectangles[name].corners() - rect.corners())) < 1e-5


def test_grazing_reflections_near_the_silhouette(cams6):
    """Bars behind the sphere's sides: their reflections lie at 0.93-0.99 of the sphere's image
    radius in three of the six views. Converges: exact from exact corners, bounded at σ = 0.5."""
    rects = [bar_at(-125, 5, 1.0), bar_at(125, 5, 1.0), bar_at(-115, 30, 1.0), bar_at(135, -10, 1.0)]
    rim = []
    for cam in cams6:
        c, r = sphere_image_circle(cam, np.zeros(3), RADIUS)
        for rect in rects:
            uv, ok = project_reflection(cam, np.zeros(3), RADIUS, rect.corners())
            if ok.all():
                rim.append(np.linalg.norm(uv - c, axis=1).max() / r)
    assert max(rim) > 0.98
    corners, circles = annotate(cams6, rects, sigma=0.0)
    state, fit, err = fit_or_stop(cams6, rects, corners, circles)
    assert state == "converged" and max(e["corner_max_m"] for e in err.values()) < 1e-4
    corners, circles = annotate(cams6, rects, sigma=0.5)
    state, fit, err = fit_or_stop(cams6, rects, corners, circles)
    assert state == "converged"
    # measured over 6 noise seeds: 9-24 mm and 1.8-6.2° (the 5° prior holds the yaw these grazing
    # views hardly see); this seed 9.4 mm and 1.8°
    assert max(e["corner_rms_m"] for e in err.values()) < 0.03
    assert max(e["normal_deg"] for e in err.values()) < 8.0


@pytest.mark.parametrize("distance, bound_m", [(0.3, 0.008), (5.0, 0.15)])
def test_bars_near_and_far(cams6, distance, bound_m):
    """Bars at 0.3 m and at 5 m, σ = 0.5 px: both converge; the depth error grows with distance
    (measured 0.6-3.7 mm at 0.3 m, 24-75 mm at 5 m, i.e. ~1 % of the distance)."""
    rects = rig_bars(2, distance=distance)
    corners, circles = annotate(cams6, rects, sigma=0.5)
    state, fit, err = fit_or_stop(cams6, rects, corners, circles)
    assert state == "converged"
    assert max(e["corner_rms_m"] for e in err.values()) < bound_m
    assert max(e["normal_deg"] for e in err.values()) < 4.0


def _collapse_bar00(corners):
    """All four corners of bar00 clicked on one pixel in every view (a degenerate annotation)."""
    for per in corners.values():
        if "bar00" in per:
            per["bar00"] = [np.mean(per["bar00"], axis=0).tolist()] * 4
    return corners


def test_degenerate_bar_stops_with_condition_number(cams6, bars4):
    """A bar whose corners coincide cannot be placed: its scaled condition number is ~2e6
    (measured; well-posed bars here are < 300). With a limit below that the fit stops with one
    line naming the condition number."""
    corners, circles = annotate(cams6, bars4, sigma=0.0)
    state, msg, _ = fit_or_stop(cams6, bars4, _collapse_bar00(corners), circles, LightFitOptions(cond_limit=1e5))
    assert state == "stopped"
    assert "ill-conditioned" in msg and "add views or annotations" in msg


def test_degenerate_bar_stops_by_default(cams6, bars4):
    """Four coincident clicks: the condition number alone (~2e6) did not catch it; the plausible
    distance check does, naming the bar and its condition number."""
    corners, circles = annotate(cams6, bars4, sigma=0.0)
    state, msg, _ = fit_or_stop(cams6, bars4, _collapse_bar00(corners), circles)
    assert state == "stopped"
    assert "bar00" in msg and "from the sphere" in msg


def test_annotation_errors_are_one_line(cams6, bars4):
    names = names_of(bars4)
    corners, circles = annotate(cams6, bars4)
    with pytest.raises(FaceLightError, match="camera 'camXX'"):
        CornerObservations.from_annotations({"camXX": corners["cam00"]}, cams6, names)
    with pytest.raises(FaceLightError, match="4 finite"):
        CornerObservations.from_annotations({"cam00": {"bar00": [[0, 0]] * 3}}, cams6, names)
    empty = CornerObservations.from_annotations({}, cams6, names)
    with pytest.raises(FaceLightError, match="no bar corners"):
        fit_lights(cams6, names, [(0.06, 0.6)] * 4, RADIUS, empty, circles)
    one_view = CornerObservations.from_annotations({"cam00": corners["cam00"]}, cams6, names)
    with pytest.raises(FaceLightError, match="outline"):  # no circles, and one view cannot place the sphere
        fit_lights(cams6, names, [(0.06, 0.6)] * 4, RADIUS, one_view, {})


def test_dark_studio_sphere_from_the_corners_alone(cams6, bars4):
    """No outline circles (a dark studio shows no silhouette): the sphere starts where the rays
    through the views' mean corners meet (a few cm off) and the corners place it exactly."""
    corners, _ = annotate(cams6, bars4, sigma=0.0)
    state, fit, err = fit_or_stop(cams6, bars4, corners, {})
    assert state == "converged" and fit.converged, fit.message
    assert np.linalg.norm(fit.sphere_center) < 1e-6
    assert max(e["corner_max_m"] for e in err.values()) < 1e-4
    assert fit.sphere_residual_px == {}


# --- the benchmark's measures (facelight_addon/bench/lights.py) --------------------------------
def test_bench_corner_matching_allows_the_rectangle_symmetries(bars4):
    from facelight_addon.bench.lights import RECT_SYMMETRIES

    r = bars4[0]
    R = r.rotation
    for flip in (np.diag([-1.0, -1.0, 1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([1.0, -1.0, -1.0])):
        twin = Rectangle(r.center, R @ flip, r.width, r.height)  # same corners, other order
        e = rectangle_errors({"b": twin}, {"b": r})["b"]
        assert e["corner_max_m"] < 1e-12
    assert len(set(RECT_SYMMETRIES)) == 4
    moved = Rectangle(r.center + [0.003, 0.0, 0.004], R, r.width, r.height)
    e = rectangle_errors({"b": moved}, {"b": r})["b"]
    assert e["corner_rms_m"] == pytest.approx(0.005) and e["normal_deg"] == pytest.approx(0.0, abs=1e-6)
    # a flipped normal is an error (the emitting side), not a symmetry
    back = Rectangle(r.center, R @ np.diag([-1.0, 1.0, -1.0]), r.width, r.height)
    assert rectangle_errors({"b": back}, {"b": r})["b"]["normal_deg"] == pytest.approx(180.0)


def test_bench_view_subsets_keep_every_triplet_direction():
    from facelight_addon.bench.lights import view_subset

    cams = rig_cameras(4)
    pick = lambda n: [c.name for c in view_subset(cams, n)]
    assert pick(4) == ["cam01", "cam04", "cam07", "cam10"]
    assert pick(8) == ["cam00", "cam02", "cam03", "cam05", "cam06", "cam08", "cam09", "cam11"]
    assert pick(12) == [c.name for c in cams]
    assert pick(6) == ["cam00", "cam01", "cam02", "cam09", "cam10", "cam11"]  # whole triplets, spread
    assert len(pick(5)) == 5
    with pytest.raises(FaceLightError, match="13 views"):
        view_subset(cams, 13)
