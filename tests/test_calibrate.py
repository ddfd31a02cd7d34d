"""`python -m facelight_addon calibrate` end to end on the tiny synthetic capture (Cycles, rendered
once per session: 3 cameras of 120 x 160 px, one triplet, 4 bars = 2 pairs, sphere imaged at
36 px, frames all_on + 2 pairs). Its mirror/annotations.json holds the exact projected corners of
all 4 bars in all 3 views and the sphere's circle in each view.

The command runs as users run it (a subprocess of the venv's python), so exit codes, the
one-line error and stderr progress are what is tested.
"""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from facelight_addon.lights.decisions import LightDecision

ROOT = Path(__file__).resolve().parents[1]
LIGHTS_FIELDS = {"version", "sphere", "bars", "envmap"}
BAR_FIELDS = {"name", "center", "width_axis", "height_axis", "normal", "width", "height", "points", "residual_px"}


def cli(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "facelight_addon", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def assert_one_line_error(proc, *needles):
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    errors = [line for line in proc.stderr.splitlines() if line.startswith("facelight: error:")]
    assert len(errors) == 1, proc.stderr
    for n in needles:
        assert n in errors[0], errors[0]
    return errors[0]


def test_tiny_annotations_hold_every_corner_and_circle(tiny_master):
    doc = json.loads((tiny_master / "capture.json").read_text())
    ann = json.loads((tiny_master / doc["mirror_sphere"]["annotations"]).read_text())
    cams = [c["name"] for c in doc["cameras"]]
    bars = [b["name"] for b in doc["bars"]]
    assert (len(cams), len(bars), ann["version"]) == (3, 4, 1)
    assert sorted(ann["sphere"]) == sorted(cams)
    assert all(set(ann["corners"][c]) == set(bars) for c in cams)
    assert all(np.shape(q) == (4, 2) for per in ann["corners"].values() for q in per.values())


@pytest.mark.slow
def test_calibrate_end_to_end_with_previews(tiny):
    proc = cli("calibrate", tiny, "--preview")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == ""  # progress goes to stderr
    assert "wrote" in proc.stderr.splitlines()[-1]
    doc_cap = json.loads((tiny / "capture.json").read_text())
    lights = json.loads((tiny / "lights.json").read_text())
    # fixed field names (design.md "Outputs")
    assert set(lights) >= LIGHTS_FIELDS and lights["version"] == 1
    assert set(lights["sphere"]) == {"center", "radius"}
    assert lights["sphere"]["radius"] == doc_cap["mirror_sphere"]["radius"]
    assert [b["name"] for b in lights["bars"]] == [b["name"] for b in doc_cap["bars"]]
    for b in lights["bars"]:
        assert set(b) >= BAR_FIELDS
        assert len(b["points"]) == 10
        assert all(set(p) == {"position", "intensity"} and len(p["intensity"]) == 3 for p in b["points"])
        R = np.array([b["width_axis"], b["height_axis"], b["normal"]]).T
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
        assert sum(sum(p["intensity"]) for p in b["points"]) > 0
        assert np.all(np.isfinite(b["center"])) and math.isfinite(b["residual_px"])
    env = lights["envmap"]
    assert np.shape(env["directions"]) == (450, 3) and np.shape(env["intensities"]) == (450, 3)
    np.testing.assert_allclose(np.linalg.norm(env["directions"], axis=1), 1.0, atol=1e-12)
    assert lights["calibration"]["stages"] == ["corners", "outlines"]
    assert lights["calibration"]["corners"] == "annotations"
    # close to the ground truth (exact annotations; a 36 px sphere)
    gt = json.loads((tiny / "gt" / "lights.json").read_text())
    assert np.linalg.norm(np.subtract(lights["sphere"]["center"], gt["sphere"]["center"])) < 1e-3
    gt_bars = {b["name"]: b for b in gt["bars"]}
    for b in lights["bars"]:
        g = gt_bars[b["name"]]
        assert np.linalg.norm(np.subtract(b["center"], g["center"])) < 0.05
        assert np.degrees(np.arccos(np.clip(np.dot(b["normal"], g["normal"]), -1, 1))) < 10.0
    # each bar's predicted errors; the bars whose tilt is mostly the prior's are named in a decision
    decisions = " ".join(lights["calibration"]["decisions"])
    # every decision has its stable id beside it, in the same order; the same for the intensity record's
    ids = lights["calibration"]["decision_ids"]
    assert len(ids) == len(lights["calibration"]["decisions"]) and set(ids) <= set(LightDecision)
    assert {LightDecision.CORNER_NOISE, LightDecision.DISTANT_BASELINE} <= set(ids)
    for b in lights["bars"]:
        u = b["uncertainty"]
        assert set(u) == {"corner_mm", "depth_mm", "lateral_mm", "normal_deg", "normal_data_only_deg",
                          "normal_prior_share"}
        assert all(v is None or v >= 0 for v in u.values()) and 0 <= (u["normal_prior_share"] or 0) <= 1
        assert u["normal_deg"] is not None and u["normal_deg"] <= 5.0 * 1.02  # never less sure than the prior alone
        if (u["normal_prior_share"] or 0) > 0.5:
            assert "sets most of the tilt" in decisions and b["name"] in decisions
    # previews, one PNG per camera
    previews = sorted(p.name for p in (tiny / "preview").glob("*.png"))
    assert previews == sorted(f"{c['name']}.png" for c in doc_cap["cameras"])
    for p in (tiny / "preview").glob("*.png"):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _sentinel(capture: Path) -> tuple[Path, bytes]:
    """An earlier lights.json in the capture, to check that a refusal leaves it as it was."""
    path = capture / "lights.json"
    data = b'{"version": 1, "note": "an earlier calibration"}\n'
    path.write_bytes(data)
    return path, data


def test_missing_annotations_without_detect(tiny):
    lights, before = _sentinel(tiny)
    doc = json.loads((tiny / "capture.json").read_text())
    doc["mirror_sphere"]["annotations"] = None
    (tiny / "capture.json").write_text(json.dumps(doc))
    proc = cli("calibrate", tiny)
    assert_one_line_error(proc, "no corner annotations", "--detect")
    assert lights.read_bytes() == before
    assert not (tiny / "preview").exists()


@pytest.mark.parametrize("content, needle", [
    ('{"version": 1, "corners": {', "invalid JSON"),
    ('{"version": 1, "sphere": {}, "corners": {"cam00": {"bar06": [[1, 2], [3, 4]]}}}', "corners.cam00.bar06"),
])
def test_malformed_annotations(tiny, content, needle):
    lights, before = _sentinel(tiny)
    (tiny / "mirror" / "annotations.json").write_text(content)
    proc = cli("calibrate", tiny, "--preview")
    assert_one_line_error(proc, "annotations.json", needle)
    assert lights.read_bytes() == before


def test_detect_that_names_no_bar_is_refused_in_one_line_and_writes_nothing(tiny):
    """calibrate --detect with only the sphere circles annotated, on the tiny capture, where the
    detector finds one bar in two views and nothing else (the two bars of a pair reflect as one
    blob ~2 px wide on the 36 px sphere, which it rejects): position order cannot name one bar
    found for 4 names and the pair frames do not, so calibrate refuses in one line that says why
    and what to do, leaves the earlier lights.json as it was and writes no detected annotations."""
    from facelight_addon.io.capture import load_capture
    from facelight_addon.io.exr import read_exr
    from facelight_addon.lights.detect import detect_corners

    ann_path = tiny / "mirror" / "annotations.json"
    circles = json.loads(ann_path.read_text())["sphere"]
    ann_path.write_text(json.dumps({"version": 1, "sphere": circles, "corners": {}}))
    cap = load_capture(tiny)
    images = {c: read_exr(cap.path(r)) for c, r in cap.mirror_sphere.images.items()}
    det = detect_corners(images, cap.cameras, cap.mirror_sphere.radius, [b.name for b in cap.bars],
                         bar_sizes=[(b.width, b.height) for b in cap.bars], sphere_hint=circles)
    # the premise, as measured: one bar found in two views (another in one), none named, no corners written
    found = [(b.name, sorted(b.corners)) for b in det.bars]
    assert sum(len(b.corners) >= 2 for b in det.bars) == 1 and all(b.name is None for b in det.bars), found
    assert not any((det.annotations.get("corners") or {}).values())
    lights, before = _sentinel(tiny)
    proc = cli("calibrate", tiny, "--detect", "--out", lights)
    assert_one_line_error(proc, "could name none of them", "annotate one bar in Blender")
    assert lights.read_bytes() == before
    assert not (tiny / "annotations.detected.json").exists()


@pytest.mark.slow
def test_bench_lights_on_tiny(tiny, tmp_path, capsys):
    """The benchmark's whole path on the tiny capture (3 views: the whole triplet)."""
    from argparse import Namespace

    from facelight_addon.bench.lights import TARGETS, run_bench_lights

    out = tmp_path / "bench" / "lights.json"
    rec = run_bench_lights(Namespace(capture=str(tiny), sigmas="0.5", views="3", seed=0, out=str(out),
                                     quick=False))
    printed = capsys.readouterr().out
    assert "| views | σ px |" in printed and "Targets" in printed
    assert [(r["sigma_px"], r["stages"], r["final"]) for r in rec.rows] == [(0.5, "1", False), (0.5, "1+2", True)]
    for r in rec.rows:
        assert r["geometry"]["bars"] == 4 and math.isfinite(r["geometry"]["corner_rms_mm"])
        # measured: 2.5 mm after stage 1 at σ = 0.5 (the 36 px sphere's exact circles
        # hold it only weakly against noisy corners), 0.05 mm after stage 2
        assert r["sphere_mm"] < 5.0 and "mean_abs_pct" in r["mirror"]
        assert r["sigma_over_rho_mrad"] == pytest.approx(1e3 * r["sigma_px"] / r["rho_px"])
    assert "mean_abs_pct" in rec.rows[-1]["faces"] and "faces" not in rec.rows[0]
    assert len(rec.distant) == 2 and all(d["summary"]["direction_mean_deg"] > 0 for d in rec.distant)
    assert [t["label"] for t in rec.targets] == [t["label"] for t in TARGETS]
    assert all(t["verdict"].startswith("NOT RUN") for t in rec.targets)  # needs 12 views
    doc = json.loads(out.read_text())
    assert doc["benchmark"] == "lights" and len(doc["rows"]) == 2
    assert out.with_suffix(".md").read_text().startswith("# bench lights")
    assert "2 rows" in rec.summary()
    with pytest.raises(Exception, match="4 views asked for"):
        run_bench_lights(Namespace(capture=str(tiny), sigmas="0", views="4", seed=0, out=None, quick=True))


@pytest.mark.slow
def test_the_outline_stage_answers_alike_to_corners_a_ten_millionth_of_a_pixel_apart(tiny_master):
    """On the tiny capture at σ 0.5 px (36 px sphere, 3 views, stage-1 corners ~30 mm off) the
    blur rounds chase the geometry's error (0.17 -> 0.16 -> 0.42 -> 0 px) and never settle.
    Taking the last round made the stage chaotic: corners 1e-7 px apart gave spheres 6.8 and
    5.6 mm off (and two CPUs' BLAS gave 1.5 and 6.8 mm). Unsettled, the stage keeps its sharp
    first solve and says so: the answers then agree to a micrometre."""
    from facelight_addon.bench import lights as bl
    from facelight_addon.io.capture import load_capture
    from facelight_addon.io.exr import read_exr
    from facelight_addon.lights.outline import OutlineOptions, refine_with_outlines
    from facelight_addon.lights.solve import CornerObservations, LightFitOptions, fit_lights

    cap = load_capture(tiny_master / "capture.json")
    ann = json.loads(cap.path(cap.mirror_sphere.annotations).read_text())
    cams, names = cap.cameras, [b.name for b in cap.bars]
    sizes = [(b.width, b.height) for b in cap.bars]
    images = {c: read_exr(cap.path(r)) for c, r in cap.mirror_sphere.images.items()}
    noise = bl.unit_noise(ann, 0)
    centres = []
    for sigma in (0.5, 0.5 + 1e-7):
        obs = CornerObservations.from_annotations(bl.noisy_corners(ann, sigma, noise, [c.name for c in cams]), cams,
                                                  names)
        fit1 = fit_lights(cams, names, sizes, cap.mirror_sphere.radius, obs, ann["sphere"], LightFitOptions())
        fit2 = refine_with_outlines(fit1, cams, images, cap.mirror_sphere.radius, ann["sphere"], OutlineOptions(),
                                    LightFitOptions())
        centres.append(fit2.sphere_center)
        assert fit2.outline["blur_settled"] is False, fit2.outline["blur_rounds"]
        assert "solved as sharp" in fit2.outline["blur_decision"] and fit2.outline["blur_decision"] in fit2.message
        assert fit2.outline["blur_px"] == {c.name: 0.0 for c in cams}
    assert 1e3 * np.linalg.norm(centres[0] - centres[1]) < 0.001


def test_a_bar_is_an_outlier_only_above_the_corners_own_noise():
    """Twice the median and above 0.1 px: on exact annotations (median ~1e-5 px) a bar at 0.04 px
    was flagged as thousands of times the median; a bar 3 px off among 0.3 px ones still is."""
    from facelight_addon.lights.calibrate import residual_outliers

    med, high = residual_outliers({"a": 1e-5, "b": 2e-5, "c": 1.5e-5, "d": 0.04})
    assert med == pytest.approx(1.75e-5) and high == {}
    med, high = residual_outliers({"a": 0.3, "b": 0.25, "c": 0.35, "d": 3.0})
    assert list(high) == ["d"] and high["d"].startswith("9.2x the median")
    assert residual_outliers({}) == (0.0, {})
