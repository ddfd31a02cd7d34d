"""Each bar's intensities from the two calibrations (lights.intensity.calibrate_intensities): (b)
only for the bars some face frame separates, (a) by its uncertainty, (a) where the two disagree.

The world is facelight_addon.testing.rigs: 4 pairs of bars 5 cm wide at 0.9-1.2 m, the sphere
imaged at 85 px in a lit studio (its reflection is 3 % of a bar's radiance), the cross-polarized
views of synth's head in FaceLight's diffuse model with 1 % noise."""

from dataclasses import replace

import numpy as np
import pytest

from facelight_addon.lights.envmap import default_camera
from facelight_addon.lights.intensity import (
    FaceFitOptions,
    FaceView,
    calibrate_intensities,
    identifiable_bars,
)
from facelight_addon.lights.model import BarLight, Lights
from facelight_addon.testing.rigs import RigSpec, face_photos, head_mesh, make_rig, mirror_photos

BARS = [0, 1, 6, 7, 18, 19, 28, 29]  # pairs 0, 3, 9, 14


@pytest.fixture(scope="module")
def world():
    rig = make_rig(RigSpec(pair_frames=16)).subset(None, BARS)
    mesh = head_mesh()
    photos = mirror_photos(rig)
    return rig, mesh, photos


def _lights(rig):
    return Lights(rig.sphere_center.copy(), rig.sphere_radius,
                  [BarLight(n, r, r.sample_points(10), np.zeros((10, 3))) for n, r in zip(rig.names, rig.rects)])


def _run(rig, mesh, photos, faces):
    lights = _lights(rig)
    plain = [c for c in rig.cameras if not c.cross_polarized]
    front = default_camera(plain, lights.sphere_center)
    fc = {c.name: c for c in rig.face_cameras}
    return calibrate_intensities(
        lights, [(front, photos[front.name])], [(c, photos[c.name]) for c in plain], rig.frames,
        face_views_of=lambda used: [FaceView(fc[n], {f: faces[n][f] for f in used}) for n in fc],
        mesh_of=lambda: mesh, polarizer_axes_of=lambda keep: [lights.bar(n).rect.width_axis for n in keep],
        options=FaceFitOptions(samples_per_view=2500))


def _errors(rep, rig):
    truth = rig.bar_totals()
    return {b.name: 100.0 * (b.intensities.sum(axis=0).mean() / truth[b.name] - 1.0) for b in rep.lights.bars}


def test_identifiable_bars_are_those_some_frame_separates():
    names = ["a", "b", "c", "d"]
    frames = [("all_on", "all"), ("p0", ["a", "b"])]
    ident, used, left = identifiable_bars(frames, names)
    assert ident == {"a", "b"} and [f for f, _ in used] == ["p0"] and left == ["all_on"]
    ident, used, left = identifiable_bars(frames + [("p1", ["c", "d"])], names)
    assert ident == set(names) and left == []


@pytest.mark.slow
def test_mirror_calibration_removes_the_studio_around_thin_reflections(world):
    """(a) in a lit studio: the reflected studio over the assignment margin around 2 px wide
    reflections made the totals 5-10 % high; with each bar's ring background removed (and
    added back over its own area) every bar is within 1 %."""
    rig, mesh, photos = world
    faces = face_photos(rig, mesh)
    rep = _run(rig, mesh, photos, faces)
    truth = rig.bar_totals()
    a = {n: 100.0 * (t.mean() / truth[n] - 1.0) for n, t in zip(rep.mirror.names, rep.mirror.totals())}
    assert max(abs(v) for v in a.values()) < 1.0, a
    sigma = rep.mirror.diagnostics["bar_sigma_relative"]
    assert np.all(sigma >= 0.01) and np.all(sigma < 0.05)  # the views agree to within their floor


@pytest.mark.slow
def test_mirror_calibration_splits_a_blurred_pair_by_its_blurred_coverage():
    """(a) on mirror photos blurred by 1 px (1.9 px reflections, 1 % noise, a lit studio). By
    nearest ray each pixel between a pair's reflections went wholly to one bar: the split was
    up to 3-5 % wrong per bar, opposite within the pair. Given the blur, each pixel is shared by
    the bars' blurred coverage and the studio fitted with them: every bar within 1.5 %, also
    when the given blur is 30 % off (the view's blur is refined from the photo)."""
    from facelight_addon.lights.intensity import calibrate_from_mirror

    full = make_rig(RigSpec(blur_px=1.0))
    plain = [i for i, c in enumerate(full.cameras) if not c.cross_polarized][:3]
    rig = full.subset(plain, BARS)
    photos = mirror_photos(rig, photo_noise=0.01)
    truth = np.array([rig.bar_totals()[n] for n in rig.names])
    worst = {}
    for cam in rig.cameras:
        for label, given in (("nearest", None), ("shared", 1.0), ("shared, blur 0.7x", 0.7), ("shared, blur 1.3x", 1.3)):
            c = calibrate_from_mirror([cam], [photos[cam.name]], rig.names, rig.rects, rig.sphere_center,
                                      rig.sphere_radius, 10, blur_px=None if given is None else {cam.name: given})
            assert c.seen.all()
            err = np.abs(100.0 * (c.totals().mean(axis=1) / truth - 1.0)).max()
            worst[label] = max(worst.get(label, 0.0), float(err))
            if given is not None:
                fitted = c.diagnostics["cameras"][cam.name]["blur_fitted_px"]
                assert abs(fitted - 1.0) < 0.05, (cam.name, given, fitted)
    assert worst["nearest"] > 2.5, worst  # the split this fixes
    assert max(v for k, v in worst.items() if k != "nearest") < 1.5, worst


@pytest.mark.slow
def test_four_of_sixteen_pairs_in_frames_every_bar_within_3_percent(world):
    """All-on plus single-pair frames for 2 of the 4 pairs (issue 12: 4 of 16): calibration (b)
    solves the 4 bars those frames separate, the other 4 keep (a) and are named in a warning;
    every bar within 3 %."""
    rig, mesh, photos = world
    rig2 = replace(rig, frames=[("all_on", "all")] + [rig.pairs[0], rig.pairs[2]])
    faces = face_photos(rig2, mesh)
    rep = _run(rig2, mesh, photos, faces)
    err = _errors(rep, rig2)
    assert max(abs(v) for v in err.values()) < 3.0, err
    separated = set(rig.pairs[0][1]) | set(rig.pairs[2][1])
    assert sorted(rep.faces.names) == sorted(separated)
    for n, c in rep.choices.items():
        if n in separated:
            assert c["source"] in ("faces", "combined") and "faces_weight" in c
        else:
            assert c["source"] == "mirror" and c["reason"].startswith("not identifiable")
    assert any("lit only where every bar is lit" in w for w in rep.warnings)
    assert any("without frame(s) all_on" in d for d in rep.decisions)


@pytest.mark.slow
def test_a_disagreeing_pair_takes_the_mirror_with_a_warning(world):
    """One pair 40 % brighter in the face photos than its mirror reflections say (its dimmer set
    differently between the two shots): (a) and (b) disagree by more than 15 %, both bars take
    (a), the others are unaffected by them (the scale is refitted without them), and the
    warning names them. (A pair is lit only together, so (b) measures its sum: one bar of a
    pair brighter shows as half that on each.)"""
    rig, mesh, photos = world
    odd = set(rig.pairs[1][1])
    bright = replace(rig, radiance=rig.radiance * np.where(np.isin(rig.names, list(odd)), 1.4, 1.0)[:, None])
    faces = face_photos(bright, mesh)
    rep = _run(rig, mesh, photos, faces)
    for n in odd:
        c = rep.choices[n]
        assert c["source"] == "mirror" and c["disagreement_percent"] > 15.0, c
        assert any(n in w and "disagree" in w for w in rep.warnings)
    err = _errors(rep, rig)
    assert max(abs(v) for v in err.values()) < 3.0, err


def test_mirror_calibration_keeps_nearest_ray_where_the_given_blur_is_far_off():
    """A sharp view given 0.4 px of blur: the blur fit runs into its bound (0.2 px), where
    shared pixels were 6 % off against 0.4 % by nearest ray. (a) then keeps nearest ray and
    says why; with no bars and a blur given it runs as without one."""
    from facelight_addon.lights.intensity import calibrate_from_mirror

    full = make_rig(RigSpec())
    rig = full.subset([i for i, c in enumerate(full.cameras) if not c.cross_polarized][:1], BARS)
    cam = rig.cameras[0]
    photos = mirror_photos(rig)
    truth = np.array([rig.bar_totals()[n] for n in rig.names])
    c = calibrate_from_mirror([cam], [photos[cam.name]], rig.names, rig.rects, rig.sphere_center, rig.sphere_radius,
                              10, blur_px={cam.name: 0.4})
    d = c.diagnostics["cameras"][cam.name]
    assert d["shared_by"] == "nearest ray" and "far off" in d["blur_note"], d
    assert np.abs(100.0 * (c.totals().mean(axis=1) / truth - 1.0)).max() < 1.0
    none = calibrate_from_mirror([cam], [photos[cam.name]], [], [], rig.sphere_center, rig.sphere_radius, 10,
                                 blur_px={cam.name: 1.0})
    assert none.intensities.shape[0] == 0
