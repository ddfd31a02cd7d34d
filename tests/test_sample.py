"""The embedded sample capture, sample_scenes/studio_small (committed; `make sample` runs the main
job on it): small enough for the repository, valid, deterministic to regenerate, and its own
lights and fit are plausible against its ground truth."""

from __future__ import annotations

import hashlib
import importlib.util
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import report_cli as cli
from cli_helpers import report_ok as ok

from facelight_addon.bench import fit as bench_fit
from facelight_addon.io.capture import load_capture, validate_capture
from facelight_addon.io.exr import read_exr

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_scenes" / "studio_small"
#: what `make sample` writes into the sample folder (gitignored), left out of its size
OUTPUTS = ("lights.json", "maps", "preview", "renders", "report")
MAX_BYTES = 30 * 10 ** 6


def committed_files() -> list[Path]:
    out = []
    for p in sorted(SAMPLE.rglob("*")):
        rel = p.relative_to(SAMPLE)
        top = rel.parts[0]
        if p.is_file() and top not in OUTPUTS and not top.startswith(("maps_", ".")):
            out.append(p)
    return out


def test_the_sample_is_small_valid_and_has_every_part():
    files = committed_files()
    size = sum(p.stat().st_size for p in files)
    print(f"sample_scenes/studio_small: {len(files)} files, {size / 1e6:.1f} MB")
    assert size <= MAX_BYTES
    errors = [p for p in validate_capture(SAMPLE) if p.severity == "error"]
    assert not errors, errors[:3]
    cap = load_capture(SAMPLE)
    cross = [c for c in cap.cameras if c.polarizer_angle_deg is not None]
    pairs = [f for f in cap.frames if f.lights_on != "all"]
    assert len(cap.cameras) >= 8 and len(cross) >= 2 and len(cap.bars) >= 16
    assert any(f.lights_on == "all" for f in cap.frames) and len(pairs) >= 4
    assert cap.mirror_sphere is not None and len(cap.mirror_sphere.images) == len(cap.cameras)
    params = cap.ground_truth["params"]
    assert params["skin"] == "principled-sss" and params["subsurface"]["weight"] > 0
    assert set(cap.ground_truth["maps"]) >= {"diffuse", "specular", "normal"}
    # half floats throughout: the photos' and the truth's
    assert read_exr(SAMPLE / cap.frames[0].images[cap.cameras[0].name]).dtype in (np.float16, np.float32)


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="the sample is rendered with Cycles (bpy)")
def test_the_sample_regenerates(tmp_path):
    """`synth --preset small --seed 0 --skin principled-sss` again, one camera rendered: the rig,
    truth, mesh and annotations come back byte for byte, that camera's photos (every frame, its
    noise twin) and mirror photo to 1e-3 of their peak (Cycles with fixed seeds; 2e-4 measured on
    this machine: the half-float rounding of a few pixels' last bits)."""
    from facelight_addon.synth import run_synth

    cam = "cam05"
    out = tmp_path / "again"
    run_synth(out, preset="small", seed=0, skin="principled-sss", render_cameras=[cam])
    doc = json.loads((SAMPLE / "capture.json").read_text())
    exact = ["geometry/face.obj", "mirror/annotations.json", "gt/lights.json",
             *(doc["ground_truth"]["maps"][k] for k in ("diffuse", "specular", "normal", "normal_tangent", "mask"))]
    for rel in exact:
        assert _sha(out / rel) == _sha(SAMPLE / rel), rel
    photos = [f["images"][cam] for f in doc["frames"]] + [doc["mirror_sphere"]["images"][cam]]
    twin = (doc["ground_truth"].get("noise_twin") or {}).get("images") or {}
    photos += [v[cam] for v in twin.values() if cam in v]
    assert len(photos) == 2 * len(doc["frames"]) - 1 + 1  # every frame, the pairs' twins, the mirror
    worst = 0.0
    for rel in photos:
        a, b = (np.asarray(read_exr(p / rel), np.float64) for p in (out, SAMPLE))
        assert a.shape == b.shape, rel
        worst = max(worst, float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-12)))
    print(f"{len(photos)} photos of {cam}: largest difference {worst:.2e} of the photo's peak")
    assert worst <= 1e-3


@pytest.mark.slow
def test_the_samples_own_lights_and_fit_are_plausible(tmp_path):
    """calibrate and a polarized fit at 256^2 (two pairs held out), as make sample runs them:
    bar centres within 1 mm rms of the truth (0.001 measured); albedo RMSE below 0.025 (0.0151),
    concave below 0.08 (0.0547), normals within 2.5 degrees (1.68)."""
    cap = tmp_path / "sample"
    shutil.copytree(SAMPLE, cap, ignore=lambda d, names: [n for n in names if Path(d) == SAMPLE and (
        n in OUTPUTS or n.startswith(("maps_", ".")))])
    ok(cli("calibrate", cap))
    ok(cli("fit", cap, "--model", "polarized", "--resolution", 256, "--holdout", "pair02,pair11"))
    truth = {b["name"]: np.array(b["center"]) for b in json.loads((cap / "gt/lights.json").read_text())["bars"]}
    got = {b["name"]: np.array(b["center"]) for b in json.loads((cap / "lights.json").read_text())["bars"]}
    assert set(got) == set(truth)
    rms_mm = 1000 * np.sqrt(np.mean([np.sum((got[n] - truth[n]) ** 2) for n in truth]))
    c = load_capture(cap)
    mesh_normal, openness = bench_fit.texel_images(c, 256)
    e = bench_fit.map_errors(bench_fit.read_maps(cap / "maps"), bench_fit.read_gt(c), mesh_normal, openness)
    print(f"bar centres {rms_mm:.3f} mm rms; albedo RMSE {e['albedo_rmse']:.4f}, concave "
          f"{e['albedo_rmse_concave']:.4f}, normals {e['normal_mean_deg']:.2f} deg")
    assert rms_mm < 1.0
    assert e["albedo_rmse"] < 0.025 and e["albedo_rmse_concave"] < 0.08 and e["normal_mean_deg"] < 2.5
