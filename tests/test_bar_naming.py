"""Bar names from face frames (facelight_addon/lights/naming.py) on synthetic captures whose bar names
are shuffled pair-wise, so that the documented position order names them wrongly and only the
frames' shading can get them right.

- tiny (synth, Cycles; skipped without bpy): 2 pairs, 1 cross-polarized view. Its mirror photos
  are too small for the detector, so the "detection" is built from the capture's exact corner
  annotations, named the way the detector names bars without help (position order).
- the sample (FACELIGHT_SAMPLE or sample_scenes/sample; skipped when absent): 16 pairs, real
  `detect_corners` on 4 views.
- single-bar frames: rendered by the module's own forward model (Lambert + shadows) on the tiny
  capture's mesh, to check the "frame-shading" source and the set logic (not the physics).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from facelight_addon.io.capture import Frame, load_capture
from facelight_addon.lights.detect import DetectedBar, DetectionResult, position_key
from facelight_addon.lights.mirror_sphere import reflected_rays
from facelight_addon.lights.naming import NamingOptions, apply_names, name_bars_from_frames, shading_matrix

SAMPLE = Path(os.environ.get("FACELIGHT_SAMPLE", Path(__file__).resolve().parents[1] / "sample_scenes" / "sample"))


# --- helpers -------------------------------------------------------------------------------------
def shuffled_copy(src: Path, dst: Path, seed: int = 3) -> dict[str, str]:
    """A copy of a synth capture (photos linked, not copied) whose pairs swap names: every pair frame
    lists another pair's names (the order within a pair kept) and the annotations follow. Returns
    {original (physical) bar name: new name}."""
    dst.mkdir(parents=True, exist_ok=True)
    doc = json.loads((src / "capture.json").read_text())
    pairs = [f["lights_on"] for f in doc["frames"] if f["lights_on"] != "all"]
    rng = np.random.default_rng(seed)
    perm = np.roll(np.arange(len(pairs)), 1)
    if len(pairs) > 2:
        while True:
            perm = rng.permutation(len(pairs))
            if not np.any(perm == np.arange(len(pairs))):
                break
    ren = {b["name"]: b["name"] for b in doc["bars"]}
    for p, q in enumerate(perm):
        for a, b in zip(pairs[p], pairs[q]):
            ren[a] = b
    for f in doc["frames"]:
        if f["lights_on"] != "all":
            f["lights_on"] = [ren[b] for b in f["lights_on"]]
    for sub in ("frames", "geometry", "gt"):
        (dst / sub).symlink_to((src / sub).resolve(), target_is_directory=True)
    (dst / "mirror").mkdir()
    for p in (src / "mirror").iterdir():
        if p.suffix == ".exr":
            (dst / "mirror" / p.name).symlink_to(p.resolve())
    ann = json.loads((src / "mirror" / "annotations.json").read_text())
    ann["corners"] = {c: {ren[b]: q for b, q in per.items()} for c, per in ann["corners"].items()}
    (dst / "mirror" / "annotations.json").write_text(json.dumps(ann))
    (dst / "capture.json").write_text(json.dumps(doc, indent=1))
    return ren


def detection_from_annotations(capture, center) -> tuple[DetectionResult, dict[int, str]]:
    """A DetectionResult from the capture's exact annotations, named as the detector names bars
    without annotations or identify hook (position order); and the true name of each index."""
    ann = json.loads(capture.path(capture.mirror_sphere.annotations).read_text())
    cams = {c.name: c for c in capture.cameras}
    per_bar: dict[str, dict] = {}
    for cam, d in ann["corners"].items():
        for b, q in d.items():
            per_bar.setdefault(b, {})[cam] = np.asarray(q, dtype=np.float64)
    truth, bars = {}, []
    for b, corners in per_bar.items():
        dirs = np.mean([reflected_rays(cams[c], q, center, capture.mirror_sphere.radius)[2] for c, q in corners.items()],
                       axis=0)
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        truth[len(bars)] = b
        bars.append(DetectedBar(None, corners, dirs, None, "rule"))
    cam_dir = np.mean([cams[c].center - center for c in ann["corners"]], axis=0)
    cam_dir /= np.linalg.norm(cam_dir)
    ms = np.stack([b.directions.mean(axis=0) / np.linalg.norm(b.directions.mean(axis=0)) for b in bars])
    names = [b.name for b in capture.bars]
    for j, k in enumerate(position_key(ms, cam_dir, 8.0)):
        bars[k].name, bars[k].naming = names[j], "position-order"
    out = {"version": 1, "sphere": ann["sphere"], "corners": {}}
    for b in bars:
        for c, q in b.corners.items():
            out["corners"].setdefault(c, {})[b.name] = q.tolist()
    report = {"bars": {b.name: {"views": sorted(b.corners), "naming": b.naming} for b in bars}, "missing": [],
              "warnings": []}
    return DetectionResult(out, report, bars, {c: None for c in ann["corners"]}, np.asarray(center, float)), truth


def gt_center(capture) -> np.ndarray:
    return np.asarray(json.loads(capture.path("gt/lights.json").read_text())["sphere"]["center"], dtype=np.float64)


def pair_of(capture) -> dict[str, tuple]:
    return {b: tuple(f.lights_on) for f in capture.frames if f.lights_on != "all" for b in f.lights_on}


def within_pair_rule(detection, naming, capture, center):
    """The documented position order within each pair: the two bars' names in capture order follow it."""
    cams = {c.name: c for c in capture.cameras}
    cam_dir = np.mean([cams[c].center - center for c in detection.views], axis=0)
    cam_dir /= np.linalg.norm(cam_dir)
    by_pair: dict[tuple, list[int]] = {}
    for i, b in naming.bars.items():
        if b.source == "frame-shading+position":
            by_pair.setdefault(pair_of(capture)[b.name], []).append(i)
    for pair, members in by_pair.items():
        ms = np.stack([detection.bars[i].directions.mean(axis=0) for i in members])
        ms /= np.linalg.norm(ms, axis=1, keepdims=True)
        order = position_key(ms, cam_dir, 8.0)
        got = [naming.bars[members[k]].name for k in order]
        assert got == [n for n in pair if n in got], (pair, got)


# --- tiny ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def shuffled_tiny(tmp_path_factory):
    pytest.importorskip("bpy")
    from facelight_addon.synth import run_synth

    root = tmp_path_factory.mktemp("naming")
    run_synth(root / "tiny", "tiny", seed=1)
    ren = shuffled_copy(root / "tiny", root / "shuffled")
    return root / "shuffled", ren


def test_tiny_shuffled_pairs_named_by_frames(shuffled_tiny):
    folder, ren = shuffled_tiny
    cap = load_capture(folder)
    center = gt_center(cap)
    det, truth = detection_from_annotations(cap, center)
    assert len(det.bars) == 4
    # the copy's annotations carry the shuffled names: they are the truth
    before = {i: b.name for i, b in enumerate(det.bars)}
    assert sum(before[i] == truth[i] for i in truth) == 0  # position order names every bar wrongly
    res = name_bars_from_frames(cap, det, center, NamingOptions(samples_per_view=1500))
    pairs = pair_of(cap)
    for i, b in res.bars.items():
        assert b.source == "frame-shading+position", (i, b)
        assert pairs[b.name] == pairs[truth[i]], (b.name, truth[i])
        assert b.margin is not None and b.margin >= 0.5, b
        assert abs(b.distance_m - 1.0) < 0.15  # from the bar height and its angular size
    within_pair_rule(det, res, cap, center)
    print(f"\ntiny: {res.summary()}; margins {[round(b.margin, 2) for b in res.bars.values()]}")
    # apply: bars, corner keys and report renamed consistently
    corners_before = {c: {k: list(map(list, q)) for k, q in per.items()} for c, per in det.annotations["corners"].items()}
    rename = apply_names(det, res)
    assert rename and all(det.bars[i].name == res.bars[i].name for i in res.bars)
    for i, b in enumerate(det.bars):
        assert b.naming == "frame-shading+position"
        for cam, q in b.corners.items():
            assert np.allclose(det.annotations["corners"][cam][b.name], q)
            assert corners_before[cam][before[i]] == det.annotations["corners"][cam][b.name]
    assert set(det.report["bars"]) == {b.name for b in det.bars}
    assert det.report["frame_naming"]["counts"] == {"frame-shading+position": 4}
    json.dumps(det.report)  # the record is JSON-ready (lights.json / report)


def test_tiny_annotation_anchor_is_kept(shuffled_tiny):
    folder, _ = shuffled_tiny
    cap = load_capture(folder)
    center = gt_center(cap)
    det, truth = detection_from_annotations(cap, center)
    # one bar anchored by an annotation: its true name (the detector would have given it)
    a = 0
    other = [i for i in truth if det.bars[i].name == truth[a]]
    if other:  # free the name: swap with the bar that holds it
        det.bars[other[0]].name = det.bars[a].name
    det.bars[a].name, det.bars[a].naming = truth[a], "annotation"
    res = name_bars_from_frames(cap, det, center)
    assert res.bars[a].name == truth[a] and res.bars[a].source == "annotation"
    partner = [i for i in truth if i != a and pair_of(cap)[truth[i]] == pair_of(cap)[truth[a]]]
    assert len(partner) == 1
    # the anchor fixes its partner: one name left for one bar lit in the same frame
    assert res.bars[partner[0]].name == truth[partner[0]]
    assert res.bars[partner[0]].source == "frame-shading"
    names = [b.name for b in res.bars.values()]
    assert len(set(names)) == len(names) == 4
    apply_names(det, res)
    assert det.bars[a].name == truth[a] and det.bars[a].naming == "annotation"


def test_all_on_only_falls_back_to_position_order(shuffled_tiny):
    folder, _ = shuffled_tiny
    cap = load_capture(folder)
    center = gt_center(cap)
    det, _ = detection_from_annotations(cap, center)
    before = [b.name for b in det.bars]
    cap.frames = [f for f in cap.frames if f.lights_on == "all"]
    res = name_bars_from_frames(cap, det, center)
    assert len(res.bars) == len(before) == 4
    assert all(b.source == "position-order" for b in res.bars.values())
    assert [res.bars[i].name for i in range(len(before))] == before
    assert any("position order" in w for w in res.warnings)
    assert apply_names(det, res) == {}


def single_bar_frames(cap, inv) -> dict:
    """Single-bar frames of `cap` rendered by the module's own Lambert + shadow model from the
    ground-truth bars (albedo 1, one cross-polarized view); sets cap.frames, returns the images."""
    from facelight_addon.geometry.raycast import RayCaster
    from facelight_addon.io.obj import load_obj
    from facelight_addon.lights.model import load_lights

    gt = load_lights(cap.path("gt/lights.json"))
    mesh = load_obj(cap.path(cap.mesh))
    rc = RayCaster(mesh)
    cam = next(c for c in cap.cameras if c.cross_polarized)
    hits = rc.intersect(*cam.rays(cam.pixel_grid()))
    x = hits.points(mesh)
    n = hits.interpolate(mesh, mesh.vertex_normals())
    d = cam.rays(cam.pixel_grid())[1]
    n = np.where((np.einsum("...i,...i->...", n, d) > 0)[..., None], -n, n)
    m = hits.hit.reshape(-1)
    images = {}
    names = [b.name for b in cap.bars]
    for nm in names:
        rect = gt.bar(inv[nm]).rect
        em = [(rect.sample_points(6), rect.normal, 1.0)]
        img = np.zeros(cam.width * cam.height)
        img[m] = shading_matrix(rc, x.reshape(-1, 3)[m], n.reshape(-1, 3)[m], n.reshape(-1, 3)[m], em)[:, 0]
        images[nm] = img.reshape(cam.height, cam.width)
    frames = {f"single_{nm}": {cam.name: images[nm]} for nm in names}
    frames["all_on"] = {cam.name: sum(images.values())}
    cap.frames = [Frame("all_on", "all", {cam.name: "x.exr"})] + \
        [Frame(f"single_{nm}", [nm], {cam.name: "x.exr"}) for nm in names]
    return frames


def test_single_bar_frames_give_frame_shading(shuffled_tiny):
    """Single-bar frames: every bar named "frame-shading", each with a clear margin."""
    folder, ren = shuffled_tiny
    cap = load_capture(folder)
    center = gt_center(cap)
    det, truth = detection_from_annotations(cap, center)
    frames = single_bar_frames(cap, {v: k for k, v in ren.items()})
    res = name_bars_from_frames(cap, det, center, frame_images=frames)
    for i, b in res.bars.items():
        assert b.source == "frame-shading" and b.name == truth[i], (i, b, truth[i])
        assert b.margin > 0.4
    print(f"\nsingle-bar frames: margins {[round(b.margin, 3) for b in res.bars.values()]}")


def test_a_bar_position_order_left_unnamed_is_named_by_frames_and_written(shuffled_tiny):
    """The detector leaves a bar unnamed when position order cannot place it (a bar missing
    before it): the frames still name it, and apply_names writes its corners and report entry."""
    folder, ren = shuffled_tiny
    cap = load_capture(folder)
    center = gt_center(cap)
    det, truth = detection_from_annotations(cap, center)
    k = 2
    for cam in det.annotations["corners"].values():
        cam.pop(det.bars[k].name, None)
    det.report["bars"].pop(det.bars[k].name)
    det.report["missing"] = [det.bars[k].name]
    det.report["unnamed"] = [{"index": k, "views": sorted(det.bars[k].corners), "not_written": "unplaced"}]
    det.bars[k].name, det.bars[k].naming, det.bars[k].unplaced = None, None, "unplaced"
    frames = single_bar_frames(cap, {v: kk for kk, v in ren.items()})
    res = name_bars_from_frames(cap, det, center, frame_images=frames)
    assert res.bars[k].name == truth[k] and res.bars[k].source == "frame-shading"
    apply_names(det, res)
    assert det.bars[k].unplaced is None and det.bars[k].name == truth[k]
    for cam, q in det.bars[k].corners.items():
        assert np.allclose(det.annotations["corners"][cam][truth[k]], q)
    assert set(det.report["bars"]) == set(truth.values()) and det.report["unnamed"] == []
    assert det.report["missing"] == []


def test_the_fallback_does_not_shift_names_past_a_missing_bar(shuffled_tiny):
    """All-on frames only, one of the capture's 4 bars not detected: the fallback names none of
    the three by position (the missing one could be any), and says why."""
    folder, _ = shuffled_tiny
    cap = load_capture(folder)
    center = gt_center(cap)
    det, truth = detection_from_annotations(cap, center)
    gone = det.bars.pop(1).name
    for per in det.annotations["corners"].values():
        per.pop(gone)
    det.report["bars"].pop(gone)
    cap.frames = [f for f in cap.frames if f.lights_on == "all"]
    res = name_bars_from_frames(cap, det, center)
    assert len(res.bars) == 3
    assert all(b.name is None and "cannot say which bar is missing" in b.reason for b in res.bars.values())
    apply_names(det, res)
    assert det.annotations["corners"] == {c: {} for c in det.annotations["corners"]}
    assert det.report["bars"] == {} and len(det.report["unnamed"]) == 3


# --- the sample: real detection ------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.skipif(not (SAMPLE / "capture.json").exists(), reason="no sample capture (FACELIGHT_SAMPLE)")
def test_sample_shuffled_detected_bars(tmp_path):
    from facelight_addon.io.exr import read_exr
    from facelight_addon.lights.detect import detect_corners

    ren = shuffled_copy(SAMPLE, tmp_path / "s")
    cap = load_capture(tmp_path / "s")
    views = ["cam00", "cam03", "cam06", "cam09"]
    ann = json.loads(cap.path(cap.mirror_sphere.annotations).read_text())
    images = {v: read_exr(cap.path(cap.mirror_sphere.images[v])) for v in views}
    det = detect_corners(images, [cap.camera(v) for v in views], cap.mirror_sphere.radius,
                         [b.name for b in cap.bars], bar_sizes=[(b.width, b.height) for b in cap.bars],
                         sphere_hint={v: ann["sphere"][v] for v in views})
    gt = json.loads(cap.path("gt/lights.json").read_text())
    c = det.sphere_center

    def truth(b):
        mm = b.directions.mean(axis=0)
        mm /= np.linalg.norm(mm)
        best = max(gt["bars"], key=lambda g: mm @ ((np.array(g["center"]) - c) / np.linalg.norm(np.array(g["center"]) - c)))
        return ren[best["name"]]

    live = [i for i, b in enumerate(det.bars) if b.name]
    assert len(live) >= 28
    pairs = pair_of(cap)
    wrong_before = sum(pairs[det.bars[i].name] != pairs[truth(det.bars[i])] for i in live)
    assert wrong_before >= len(live) - 4  # position order puts most bars in the wrong pair
    res = name_bars_from_frames(cap, det, options=NamingOptions(samples_per_view=1200))
    framed = [i for i, b in res.bars.items() if b.source.startswith("frame-shading")]
    print(f"\nsample: {res.summary()}")
    assert len(framed) >= 20
    assert all(pairs[res.bars[i].name] == pairs[truth(det.bars[i])] for i in framed)  # no confident wrong pair
    assert all(res.bars[i].margin >= 0.3 for i in framed)
    for i, b in res.bars.items():
        if b.source == "position-order":
            assert b.reason  # says why the frames did not name it
    within_pair_rule(det, res, cap, c)
    names = [b.name for b in res.bars.values() if b.name]
    assert len(names) == len(set(names))
    apply_names(det, res)
    for cam, per in det.annotations["corners"].items():
        for b in det.bars:
            if b.name and cam in b.corners:
                assert np.allclose(per[b.name], b.corners[cam])
