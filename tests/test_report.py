"""`report` on the tiny capture (calibrated with previews, two fits, a Cycles compare): every
section is there, every image the page shows exists and decodes, the numbers in index.html equal
report.json's, report.md names existing images; without ground truth only what the photos tell;
bad input gets a one-line error and leaves the earlier report as it was. tests/test_report_browser.py
loads the page in a real browser."""

from __future__ import annotations

import json
import re
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
from cli_helpers import report_cli as cli
from cli_helpers import report_ok as ok

from facelight_addon.report.page import SECTIONS


def _get(doc, key: str):
    for part in key.split("."):
        doc = doc[int(part)] if isinstance(doc, list) else doc[part]
    return doc


def _images(html: str) -> list[str]:
    return re.findall(r"<img src='([^']+)'", html)


def _decode(path: Path) -> tuple[int, int]:
    """(width, height) of a PNG (decoded whole: zlib and the filter bytes) or an SVG (parsed)."""
    if path.suffix == ".svg":
        root = ET.fromstring(path.read_text())
        assert root.tag.endswith("svg")
        return int(float(root.get("width"))), int(float(root.get("height")))
    from PIL import Image

    with Image.open(path) as im:
        im.load()
        a = np.asarray(im)
    assert a.ndim == 3 and a.shape[2] in (3, 4)
    return a.shape[1], a.shape[0]


def test_report_has_every_section_and_its_numbers(reported):
    cap, proc = reported
    out = cap / "report"
    html = (out / "index.html").read_text()
    doc = json.loads((out / "report.json").read_text())
    for sid, _ in SECTIONS:
        assert f"<section id='{sid}'>" in html, sid
    assert "report:" in proc.stderr and str(out / "index.html") in proc.stderr
    # the capture, the lights against their ground truth, both fits with their map errors
    assert doc["capture"]["n_cameras"] == 3 and doc["capture"]["n_bars"] == 4 and doc["capture"]["ground_truth"]
    L = doc["lights"]
    assert L["n_bars"] == 4 and L["ground_truth"] and L["truth_summary"]["centre_mm_rms"] < 20.0
    names = sorted(f["name"] for f in doc["fits"])
    assert names == ["maps", "maps_positional"]
    for f in doc["fits"]:
        assert f["holdout_frames"] == ["pair12"] and 0 < f["holdout_rel_rmse"] < 1
        assert 0 < f["truth"]["albedo_rmse"] < 0.2
        assert f["stage_seconds"] and f["plan"] and f["peak_memory_bytes"] > 0
    assert doc["compare"]["results"][0]["frame"] == "pair12"
    assert {h["where"] for h in doc["health"]} >= {"lights", "maps", "maps_positional"}
    # every number the page shows is report.json's
    cells = re.findall(r"data-key='([^']+)' data-value='([^']+)'", html)
    assert len(cells) > 60
    for key, value in cells:
        assert json.loads(value) == _get(doc, key), key
    # the held-out errors of both models are on the page, as the CLI printed them
    for f in doc["fits"]:
        i = doc["fits"].index(f)
        assert f"data-key='fits.{i}.holdout_rel_rmse'" in html
        assert f"{f['name']} {100 * f['holdout_rel_rmse']:.2f} %" in proc.stderr


def test_every_image_exists_and_decodes(reported):
    cap, _ = reported
    out = cap / "report"
    html = (out / "index.html").read_text()
    srcs = _images(html)
    kinds = {Path(s).suffix for s in srcs}
    assert kinds == {".png", ".svg"}
    # maps of each fit and the truth, the rig, previews of every camera, the compare and its colour bar
    assert sum("_diffuse.png" in s for s in srcs) == 3
    assert sum("preview_" in s for s in srcs) == 3
    assert any("compare_0.png" in s for s in srcs) and any("colour_bar" in s for s in srcs)
    for s in srcs:
        assert not s.startswith(("http", "/")), s  # relative: the folder moves as one
        w, h = _decode(out / s)
        assert w > 0 and h > 0, s
    md = (out / "report.md").read_text()
    md_images = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert md_images and all((out / s).is_file() for s in md_images)
    # nothing in images/ the pages do not show
    assert {p.name for p in (out / "images").iterdir()} == {Path(s).name for s in srcs}


def test_report_without_ground_truth_tells_only_what_the_photos_can(reported, tmp_path):
    cap, _ = reported
    plain = tmp_path / "plain"
    shutil.copytree(cap, plain, ignore=shutil.ignore_patterns("report"))
    doc = json.loads((plain / "capture.json").read_text())
    doc["ground_truth"] = None
    (plain / "capture.json").write_text(json.dumps(doc))
    shutil.rmtree(plain / "gt")
    ok(cli("report", plain))
    rep = json.loads((plain / "report" / "report.json").read_text())
    assert not rep["capture"]["ground_truth"] and not rep["lights"]["ground_truth"]
    assert all("truth" not in f for f in rep["fits"])
    assert all(f["holdout_rel_rmse"] > 0 for f in rep["fits"])
    html = (plain / "report" / "index.html").read_text()
    assert "albedo RMSE" not in html and "truth_maps" not in rep["figures"]


def test_bad_fit_json_is_one_line_and_keeps_the_earlier_report(reported, tmp_path):
    cap, _ = reported
    copy = tmp_path / "bad"
    shutil.copytree(cap, copy)
    before = {p.relative_to(copy / "report"): p.read_bytes() for p in (copy / "report").rglob("*") if p.is_file()}
    (copy / "maps_positional" / "fit.json").write_text("{not json")
    proc = cli("report", copy)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    errors = [line for line in proc.stderr.splitlines() if line.startswith("facelight: error:")]
    assert len(errors) == 1 and "fit.json" in errors[0] and "maps_positional" in errors[0], proc.stderr
    after = {p.relative_to(copy / "report"): p.read_bytes() for p in (copy / "report").rglob("*") if p.is_file()}
    assert after == before
    assert not [p for p in copy.iterdir() if p.name.startswith(".report.")]  # no temporary folder left
