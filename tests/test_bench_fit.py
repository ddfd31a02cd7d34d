"""bench fit: the scoring pieces on hand-made maps, and one real bench run on the tiny synthetic
capture (`synth --preset tiny --seed 0`, ~12 s) at 256² for one model without the plan check
(~30-40 s on two shared cores). The run is skipped, not failed, when the capture cannot be made
(no bpy / Cycles) or the fit itself stops for lack of something; it is what `bench fit` does on
the sample, at the smallest size."""

import json
from argparse import Namespace

import numpy as np
import pytest

from facelight_addon.appearance import fit
from facelight_addon.appearance.fit.plan import Decision
from facelight_addon.base.errors import FaceLightError
from facelight_addon.bench import fit as bf


def test_area_average_blocks_and_mask_weights():
    img = np.arange(16, dtype=float).reshape(4, 4)
    out, cover = bf.area_average(img, 2)
    assert np.allclose(out, [[2.5, 4.5], [10.5, 12.5]]) and np.allclose(cover, 1.0)
    w = np.zeros((4, 4))
    w[0, 0] = 1.0
    out, cover = bf.area_average(img, 2, w)
    assert out[0, 0] == 0.0 and cover[0, 0] == 0.25 and cover[1, 1] == 0.0
    up, _ = bf.area_average(img, 8)
    assert up.shape == (8, 8) and up[1, 1] == img[0, 0]
    with pytest.raises(FaceLightError):
        bf.area_average(np.zeros((6, 6)), 4)


def _maps(R, albedo=0.3, spec=0.5, normal=(0, 0, 1)):
    return {"diffuse": np.full((R, R, 3), albedo), "specular": np.full((R, R), spec),
            "normal": np.broadcast_to(np.asarray(normal, float), (R, R, 3)).copy(), "mask": np.ones((R, R))}


def test_map_errors_against_a_finer_ground_truth():
    gt = _maps(8, albedo=0.3, spec=0.5)
    fit = _maps(4, albedo=0.32, spec=0.6, normal=(0, np.sin(np.radians(2)), np.cos(np.radians(2))))
    fit["mask"][0, 0] = 0.0
    e = bf.map_errors(fit, gt)
    assert e["texels"] == 15
    assert e["albedo_rmse"] == pytest.approx(0.02)
    assert e["specular_rel_error"] == pytest.approx(0.2) and e["specular_bias"] == pytest.approx(0.2)
    assert e["normal_mean_deg"] == pytest.approx(2.0) and e["normal_median_deg"] == pytest.approx(2.0)
    ch = bf.map_change(gt, gt)
    assert ch["albedo_rel_rms"] == 0.0 and ch["specular_rel_mean_abs"] == 0.0 and ch["normal_mean_deg"] < 1e-6


def test_scale_corrected_albedo_rmse_by_hand():
    """Each channel of the fitted albedo scaled by its least-squares factor sum f g / sum f^2, then
    the RMSE. By hand: f = (1, 2), g = (2, 3): k = 8 / 5 = 1.6, residuals -0.4 and 0.2, RMSE
    sqrt(0.1); a fit that is the truth up to a scale per channel scores 0 with k = 1 / scale."""
    k, rmse = bf.scale_corrected_rmse(np.array([[1.0], [2.0]]), np.array([[2.0], [3.0]]))
    assert k == pytest.approx([1.6]) and rmse == pytest.approx(np.sqrt(0.1))
    rng = np.random.default_rng(0)
    g = rng.uniform(0.1, 0.8, size=(50, 3))
    k, rmse = bf.scale_corrected_rmse(g * [0.8, 1.0, 1.25], g)
    assert k == pytest.approx([1.25, 1.0, 0.8]) and rmse == pytest.approx(0.0, abs=1e-12)
    # in map_errors: a fit 10 % dark in red and 20 % bright in blue has a bias but no scale-corrected error
    gt = _maps(8)
    gt["diffuse"] = np.repeat(np.repeat(rng.uniform(0.1, 0.8, size=(4, 4, 3)), 2, axis=0), 2, axis=1)
    fit = _maps(4)
    fit["diffuse"] = bf.area_average(gt["diffuse"], 4)[0] * [0.9, 1.0, 1.2]
    e = bf.map_errors(fit, gt)
    assert e["albedo_rmse"] > 0.02 and e["albedo_bias_rgb"][0] < 0 < e["albedo_bias_rgb"][2]
    assert e["albedo_scale_factors_rgb"] == pytest.approx([1 / 0.9, 1.0, 1 / 1.2])
    assert e["albedo_rmse_scale_corrected"] == pytest.approx(0.0, abs=1e-12)


def test_sss_settings_follow_the_capture():
    assert bf.sss_settings("auto", True) == [True] and bf.sss_settings(None, False) == [False]
    assert bf.sss_settings("both", True) == [True, False] and bf.sss_settings("both", False) == [False, True]
    assert bf.sss_settings("off", True) == [False] and bf.sss_settings("on", False) == [True]
    with pytest.raises(FaceLightError, match="--sss must be one of"):
        bf.sss_settings("maybe", True)
    assert bf.run_key("polarized", 256, False) == "polarized_256"  # the runs made before --sss are reused
    assert bf.run_key("polarized", 512, True, "shadow0") == "polarized_512_sss_shadow0"
    cap = Namespace(ground_truth={"params": {"subsurface": {"weight": 1.0}}})
    assert bf.capture_has_sss(cap) and not bf.capture_has_sss(Namespace(ground_truth={"params": {}}))
    argv = bf.fit_argv("c", "l", "polarized", 256, ["pair03"], "o", sss=True)
    assert "--no-sss" not in argv and argv[-2:] == ["--out", "o"]
    assert json.loads(bf.fit_argv("c", "l", "polarized", 256, [], "o", {"fresnel_cells": 10}, sss=True)[3])["sss"]


class _Cam:
    def __init__(self, name, z):
        self.name, self.center = name, np.array([0.0, -0.7, z])


def test_views_split_at_the_largest_gap_and_time_exponent():
    cams = [_Cam("a", 0.19), _Cam("b", 0.21), _Cam("c", -0.26), _Cam("d", -0.27)]
    assert bf.split_views(cams) == (["a", "b"], ["c", "d"])
    assert bf.split_views([_Cam("a", 0.2), _Cam("b", 0.203)]) == (["a", "b"], [])
    assert bf.time_exponent([(256, 10.0), (512, 40.0), (1024, 160.0)]) == pytest.approx(1.0)
    assert bf.time_exponent([(256, 10.0)]) is None


def test_fit_command_lines():
    argv = bf.fit_argv("cap", "cap/lights.json", "polarized", 256, ["pair03"], "out/maps")
    assert argv == ["-m", "facelight_addon", "fit", "cap", "--lights", "cap/lights.json", "--model", "polarized",
                    "--resolution", "256", "--holdout", "pair03", "--no-sss", "--out", "out/maps"]
    assert bf.fit_argv("c", "l", "positional", 256, [], "o", {"shadow_samples": 0})[-4:] == \
        ["--shadow-samples", "0", "--out", "o"]
    argv = bf.fit_argv("c", "l", "polarized", 256, ["pair03"], "o", {"fresnel_cells": 10})
    assert argv[:3] == ["-m", "facelight_addon.bench.fit", "fit-options"]
    assert json.loads(argv[3]) == {"model": "polarized", "resolution": 256, "sss": False, "holdout": ["pair03"],
                                   "fresnel_cells": 10}


def test_every_plan_check_and_named_switch_is_a_decision_of_the_fit():
    """bench fit matches fit.json plan entries by id: each id it names is one the fit writes."""
    assert {v[0] for v in bf.PLAN_CHECKS.values()} <= set(Decision)
    assert set(bf.OTHER_SWITCHES) <= set(Decision)
    assert not {v[0] for v in bf.PLAN_CHECKS.values()} & set(bf.OTHER_SWITCHES)


def test_plan_checks_run_at_the_smallest_resolution_they_apply_to():
    assert bf.plan_check_resolution("shadow0", [1024, 256, 512]) == 256
    # fewer re-expansions at the first level: only a fit of two or more levels has one to save
    assert bf.plan_check_resolution("start_outer4", [256, 512, 1024]) == 512
    assert bf.plan_check_resolution("start_outer4", [256]) is None
    assert bf.plan_check_resolution("shadow_full", [256, 512]) == 512
    assert fit.levels_for(bf.plan_check_resolution("start_outer4", [256, 1024])) == [256, 512, 1024]


def test_targets_not_run_without_rows():
    """With no runs every target is listed, and each as NOT RUN (none passes or fails by default)."""
    targets = bf.targets([])
    assert len(targets) >= 9 and len({t["label"] for t in targets}) == len(targets)
    assert all(t["verdict"] == "NOT RUN" for t in targets)


@pytest.mark.slow
def test_bench_fit_on_tiny(tiny_master, tmp_path):
    args = Namespace(capture=str(tiny_master), models="polarized", resolutions="256", lights=None,
                     out=str(tmp_path / "bench_fit.json"), seed=0, plan_checks=False)
    rec = bf.run_bench_fit(args)
    assert len(rec.rows) == 1 and not rec.failures, rec.failures
    row = rec.rows[0]
    assert (row["model"], row["resolution"]) == ("polarized", 256)
    assert "ground truth" in rec.plan[0]  # tiny has no calibrated lights.json
    e = row["errors"]
    assert e["texels"] > 1000 and np.isfinite(e["albedo_rmse"]) and e["normal_mean_deg"] >= 0
    assert row["rerender"]["fit"] is not None and row["rerender"]["holdout"] is not None  # pair03 held out
    assert row["total_seconds"] > 0 and row["peak_memory_bytes"] > 0 and row["stage_seconds"]
    saved = json.loads((tmp_path / "bench_fit.json").read_text())
    assert saved["complete"] and saved["sss"] is False and len(saved["rows"]) == 1
    md = (tmp_path / "bench_fit.md").read_text()
    assert "| polarized | 256 |" in md and "--no-sss" in md
    assert (tmp_path / "bench_fit.png").stat().st_size > 1000
    assert "bench fit: 1 fits" in rec.summary()
    # the plan's decisions are told apart by id: the switchable ones by PLAN_CHECKS, the rest by
    # OTHER_SWITCHES or the default
    switchable = {v[0] for v in bf.PLAN_CHECKS.values()}
    ids = [d["id"] for d in rec.plan_decisions]
    assert ids and len(ids) == len(set(ids))
    assert Decision.SHADOW_RAYS in ids and Decision.FRAMES in ids
    for d in rec.plan_decisions:
        want = "switchable" if d["id"] in switchable else bf.OTHER_SWITCHES.get(d["id"], "no FitOptions switch")
        assert d["switch"].startswith(want), (d["id"], d["switch"])
    # a second bench on the same folder reuses the finished run
    again = bf.run_bench_fit(args)
    assert again.rows[0]["reused"] and again.rows[0]["total_seconds"] == row["total_seconds"]


def test_inputs_hash_changes_with_the_capture_and_the_lights(tmp_path):
    """A re-rendered capture under the same path must not reuse the runs of the old one."""
    from facelight_addon.bench.fit import _inputs_hash, fit_argv

    (tmp_path / "capture.json").write_text('{"a": 1}')
    (tmp_path / "lights.json").write_text('{"b": 1}')
    argv = fit_argv(tmp_path, tmp_path / "lights.json", "polarized", 256, ["pair03"], tmp_path / "maps")
    opt_argv = fit_argv(tmp_path, tmp_path / "lights.json", "polarized", 256, [], tmp_path / "m", {"fresnel_cells": 10})
    h0, o0 = _inputs_hash(argv), _inputs_hash(opt_argv)
    assert h0 is not None and h0 == o0
    (tmp_path / "capture.json").write_text('{"a": 2}')
    h1 = _inputs_hash(argv)
    (tmp_path / "lights.json").write_text('{"b": 2}')
    h2 = _inputs_hash(argv)
    assert len({h0, h1, h2}) == 3 and _inputs_hash(opt_argv) == h2
