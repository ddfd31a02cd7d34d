"""The `compare` step (blender_render/compare_render.py, with the core's synth/compare.py) on the
tiny synthetic capture, real bpy. Its pieces without bpy: tests/test_compare_scores.py,
tests/test_emitters.py, tests/test_png.py.

The capture's photos are Cycles renders of the very scene compare builds from the ground truth
(lights, maps, params), at 8 spp; the all-on photos with seed ground_truth.params.all_on_seed
(the capture's second face render). So:
- with the photos' own seed and sample count compare must give the photos back up to their
  half-float rounding (relative rounding <= 2^-11 = 0.05 %, RMS ~0.03 %): any difference in
  lights, units, material mapping, cameras or polarization composition would show far above that;
- with other seeds the difference is Monte Carlo noise only: photo noise and render noise add in
  quadrature, the render noise (measured between two seeds) falls at least like 1/sqrt(spp), and
  the signed mean error (bias) stays within a few noise standard errors of zero.

Measured here (face pixels, relative to the photo's mean, cam00 / cam01 cross-polarized):
same seed 0.027 % / 0.027 %; render noise sigma 5.5 / 5.3 % at 8 spp, 1.86 / 1.82 % at 32 spp,
0.74 / 0.71 % at 128 spp (Cycles's stratified sampling beats 1/sqrt(spp): x2.96 from 8 to 32);
error vs the photo 7.4 / 7.2 % at 8 spp, 5.4 / 5.4 % at 32, 5.2 / 5.1 % at 128 (-> the photo's own
8-spp noise, ~5.3 %); bias < 0.1 %.
"""

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
pytestmark = pytest.mark.blender

from blender_render import compare_render as cr  # noqa: E402
from facelight_addon.base.errors import FaceLightError  # noqa: E402
from facelight_addon.io.exr import read_exr  # noqa: E402
from facelight_addon.synth import compare  # noqa: E402

CAMS = ["cam00", "cam01", "cam02"]  # cam01 is cross-polarized
SEED_A, SEED_B = 11, 12


@pytest.fixture(scope="session")
def runs(tiny_master, tmp_path_factory):
    root = tmp_path_factory.mktemp("compare_runs")
    same = json.loads((tiny_master / "capture.json").read_text())["ground_truth"]["params"]["all_on_seed"]
    plan = {"same": (CAMS, 8, same), "a8": (CAMS[:2], 8, SEED_A), "b8": (CAMS[:2], 8, SEED_B),
            "a32": (CAMS[:1], 32, SEED_A), "b32": (CAMS[:1], 32, SEED_B)}
    out = {}
    for key, (cams, spp, seed) in plan.items():
        messages = []
        rec = cr.run_compare(tiny_master, out=root / key, cameras=cams, samples=spp, seed=seed,
                             progress=messages.append)
        out[key] = (rec, root / key, messages)
    return out


def _result(run, cam):
    return next(c for c in run[0].cameras if c.camera == cam)


def _render(run, cam):
    a = read_exr(run[1] / "all_on" / f"{cam}.exr")
    return a[..., :3], a[..., 3] >= compare.COVERAGE_MIN


def _noise(run_a, run_b, cam):
    """RMS per-pixel render noise of one render, relative to the photo's mean: two independent
    seeds differ by sqrt(2) sigma."""
    a, face_a = _render(run_a, cam)
    b, face_b = _render(run_b, cam)
    face = face_a & face_b
    return float(np.sqrt(np.mean((a[face] - b[face]) ** 2) / 2)) / _result(run_a, cam).photo_mean


# --- agreement -----------------------------------------------------------------------------------
@pytest.mark.parametrize("cam", CAMS)
def test_same_seed_reproduces_the_photo(runs, cam):
    r = _result(runs["same"], cam)
    assert r.face_pixels > 6000
    assert r.cross_polarized == (cam == "cam01")
    assert r.rmse_rel < 1e-3, r  # half-float rounding of the photo: ~3e-4
    assert abs(r.bias_rel) < 1e-4


@pytest.mark.parametrize("cam", CAMS[:2])
def test_other_seeds_differ_by_noise_only(runs, cam):
    sigma8 = _noise(runs["a8"], runs["b8"], cam)
    assert 0.04 < sigma8 < 0.07
    for key in ("a8", "b8"):
        r = _result(runs[key], cam)
        assert r.rmse_rel < 0.085, r
        # the photo is another independent 8-spp render: the errors add in quadrature
        assert r.rmse_rel == pytest.approx(np.sqrt(2) * sigma8, rel=0.1)
        # bias: per-pixel noise ~7 % over ~7500 pixels x 3 channels -> standard error ~0.1 %
        assert abs(r.bias_rel) < 0.005


def test_noise_falls_with_samples(runs):
    sigma8 = _noise(runs["a8"], runs["b8"], "cam00")
    sigma32 = _noise(runs["a32"], runs["b32"], "cam00")
    assert sigma8 / sigma32 > 1.8  # 1/sqrt(spp) gives 2; Cycles measures ~3
    for key in ("a32", "b32"):
        r = _result(runs[key], "cam00")
        assert r.rmse_rel < 0.062
        assert r.rmse_rel == pytest.approx(np.hypot(sigma8, sigma32), rel=0.1)  # photo noise + render noise
        assert abs(r.bias_rel) < 0.005


# --- outputs ---------------------------------------------------------------------------------------
def test_outputs_and_record(runs, tiny_master):
    rec, out, messages = runs["same"]
    assert rec.lights_source == "ground_truth" and rec.lights_path == "gt/lights.json"
    assert rec.maps_source == "ground_truth"
    assert rec.params["roughness"] == 0.45 and rec.params["ior"] == 1.4 and rec.params["source"] == "ground_truth.params"
    params = json.loads((tiny_master / "capture.json").read_text())["ground_truth"]["params"]
    assert rec.frame == "all_on" and rec.samples == 8 and rec.seed == params["all_on_seed"] != params["seed"]
    s = rec.summary()
    assert "cam00" in s and "cam01" in s and "RMSE" in s and str(out) in s
    json.dumps(rec.to_dict())
    assert any("render cam01 specular" in m for m in messages)
    doc = json.loads((out / "compare.json").read_text())
    assert [e["camera"] for e in doc["results"]] == CAMS
    e = doc["results"][0]
    for key in ("rmse", "rmse_rel", "bias_rel", "mean_abs_rel_error", "seconds", "exposure", "error_scale"):
        assert key in e
    assert e["seconds"]["render_diffuse"] > 0 and e["settings"]["samples"] == 8
    import matplotlib.image as mpimg

    for cam in CAMS:
        img = read_exr(out / "all_on" / f"{cam}.exr")
        assert img.shape == (160, 120, 4)
        png = mpimg.imread(out / "all_on" / f"{cam}_compare.png")
        assert png.shape == (160, 3 * 120 + 4, 3)
        photo_panel, render_panel = png[:, :120], png[:, 122:242]
        assert np.abs(photo_panel - render_panel).max() < 2.5 / 255  # same seed: the same picture
        assert photo_panel[80, 60].mean() > 0.2  # the face is in the middle, lit
    assert sorted(p.name for p in out.iterdir()) == ["all_on", "compare.json"]  # no raw renders left


def test_default_camera_and_carry_over(runs, tiny_master, tmp_path):
    """A later run for another camera keeps the earlier cameras' results in the folder."""
    out = tmp_path / "renders"
    shutil.copytree(runs["a8"][1], out)
    rec = cr.run_compare(tiny_master, out=out, cameras=["cam02"], samples=1, seed=3)
    assert [c.camera for c in rec.cameras] == ["cam02"]
    doc = json.loads((out / "compare.json").read_text())
    assert sorted(e["camera"] for e in doc["results"]) == CAMS
    assert all((out / "all_on" / f"{c}_compare.png").is_file() for c in CAMS)
    rec = cr.run_compare(tiny_master, out=tmp_path / "default", samples=1)
    assert [c.camera for c in rec.cameras] == ["cam00"] and rec.frame == "all_on"


def test_pair_frame_lights_only_its_bars(runs, tiny_master, tmp_path):
    """Only the frame's bars are lit. The synthetic pair photos come from light-group passes of
    the all-on render (each pair gets its share of the light samples), so even the photos' seed
    does not give them back exactly: measured 12.7 % RMSE at 8 and 12.8 % at 64 spp (the photo's
    own noise), bias -0.4 % (pair03) and +0.2 ... +0.6 % (pair12), within ~2 standard errors."""
    rec = cr.run_compare(tiny_master, out=tmp_path / "r", frame="pair03", cameras=["cam00"], samples=8, seed=0)
    r = rec.cameras[0]
    assert r.frame == "pair03" and (tmp_path / "r" / "pair03" / "cam00.exr").is_file()
    assert r.rmse_rel < 0.16 and abs(r.bias_rel) < 0.015
    assert r.photo_mean < 0.8 * _result(runs["same"], "cam00").photo_mean


# --- errors and atomicity ----------------------------------------------------------------------------
def test_bad_lights_path_is_one_clear_line(tiny_master, tmp_path):
    with pytest.raises(FaceLightError) as err:
        cr.run_compare(tiny_master, out=tmp_path / "r", lights=tmp_path / "nope.json")
    msg = str(err.value)
    assert "nope.json" in msg and "--lights" in msg and "\n" not in msg
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(FaceLightError, match="bad.json"):
        cr.run_compare(tiny_master, out=tmp_path / "r", lights=bad)
    with pytest.raises(FaceLightError, match="maps folder not found"):
        cr.run_compare(tiny_master, out=tmp_path / "r", maps=tmp_path / "no_maps")
    (tmp_path / "half").mkdir()
    with pytest.raises(FaceLightError, match="diffuse.exr"):
        cr.run_compare(tiny_master, out=tmp_path / "r", maps=tmp_path / "half")
    with pytest.raises(FaceLightError, match="no camera named"):
        cr.run_compare(tiny_master, out=tmp_path / "r", cameras=["camXX"])
    assert not (tmp_path / "r").exists()


def test_capture_without_lights_or_maps(tiny_master, tmp_path):
    cap = tmp_path / "real"
    shutil.copytree(tiny_master, cap)
    doc = json.loads((cap / "capture.json").read_text())
    doc["ground_truth"] = None
    (cap / "capture.json").write_text(json.dumps(doc))
    with pytest.raises(FaceLightError) as err:
        cr.run_compare(cap)
    assert "no lights" in str(err.value) and "calibrate" in str(err.value)
    shutil.copy(tiny_master / "gt" / "lights.json", cap / "lights.json")
    with pytest.raises(FaceLightError) as err:
        cr.run_compare(cap)
    assert "no maps" in str(err.value) and "--maps" in str(err.value)
    assert not (cap / "renders").exists()


def _tree(folder: Path) -> dict:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_failure_leaves_the_earlier_renders_intact(runs, tiny_master, tmp_path, monkeypatch):
    out = tmp_path / "renders"
    shutil.copytree(runs["same"][1], out)
    before = _tree(out)

    def boom(*args, **kwargs):
        raise RuntimeError("injected failure")

    monkeypatch.setattr(cr, "write_png", boom)
    with pytest.raises(RuntimeError, match="injected"):
        cr.run_compare(tiny_master, out=out, cameras=["cam00"], samples=1)
    assert _tree(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["renders"]  # no temporary folder left


# --- pieces ------------------------------------------------------------------------------------------
def test_light_groups_are_the_pairs(tiny_master):
    from facelight_addon.io.capture import load_capture

    cap = load_capture(tiny_master)
    groups = compare.light_groups(cap, cap.frames[0].bars_on(cap.bars))
    assert groups == [f.lights_on for f in cap.frames[1:]]
