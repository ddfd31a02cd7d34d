"""One state model in Blender (the PyPI bpy module): what the panels show and which operators are
enabled follow the capture in the scene plus its files on disk.

- a second import replaces the first capture: its objects, collections, photos, lights and
  material go, its annotation, lights and fit results are cleared, and the report says so;
- the import reads what earlier steps left next to the capture (annotations, lights.json, fits);
- Reconstruct Lights replaces its own lights (run twice: the same 4 lights, no placeholder left);
- the polls, with the reason they give (the tooltip's text);
- progress lines an artist reads (from a real reconstruction's callbacks, and the core's wording);
- the file browser's filter shows capture.json; labels fit the default sidebar; the overlay's
  labels avoid each other.

The repository root is loaded as a package (as Blender loads the extension); Blender is reset to an
empty factory file before every test. The capture is `synth --preset tiny` (3 cameras, 4 bars,
3 frames; its ground-truth annotations file and gt/ folder), copied per test.
"""

from __future__ import annotations

import fnmatch
import json
import os
import re
import shutil
from pathlib import Path

import pytest

bpy = pytest.importorskip("bpy")
pytestmark = pytest.mark.blender

from blender_extension import submodule as _sub

from facelight_addon.lights.model import load_lights  # noqa: E402

BARS = {"bar06", "bar07", "bar24", "bar25"}


def _import(path: Path, **kw) -> None:
    assert bpy.ops.facelight.import_capture(filepath=str(path), **kw) == {"FINISHED"}


def _quick() -> None:
    """Reconstruct on the quick path: corners only, intensities from the mirror photos."""
    state = bpy.context.scene.facelight_lights
    state.use_outline, state.use_faces = False, False


def _scene_lights() -> list[str]:
    return sorted(o.name for o in bpy.context.scene.objects if o.type == "LIGHT")


def _placeholders() -> list[str]:
    return sorted(o.name for o in bpy.context.scene.objects if o.type == "EMPTY" and "facelight_bar" in o)


def _refused(op) -> str:
    """The text of a refused call: the poll's message (what the tooltip of the greyed button says)."""
    assert not op.poll()
    with pytest.raises(RuntimeError) as err:
        op()
    return str(err.value)


def _suffixed() -> list[str]:
    """Datablocks with Blender's clash suffix (.001): a second copy of something."""
    return [x.name for kind in ("objects", "collections", "lights", "cameras", "meshes", "materials")
            for x in getattr(bpy.data, kind) if re.search(r"\.\d{3}$", x.name)]


def _annotation_count(path: Path) -> int:
    return sum(len(v) for v in json.loads(path.read_text())["corners"].values())


# --- Reconstruct replaces its own lights --------------------------------------------------------------
PROGRESS = re.compile(r"facelight: Reconstructing(?: \(step (\d) of (\d)\))? · "
                      r"(bars from corners|intensities|overlay outlines) · (\d+) %")


def test_reconstruct_twice_replaces_its_lights(ext, tiny, capfd):
    _import(tiny, load_photos=True)
    _quick()
    root = bpy.context.scene.facelight.collection
    assert _placeholders() == sorted(BARS) and "Lights" in root.children
    assert bpy.ops.facelight.reconstruct_lights() == {"FINISHED"}
    names = sorted(f"{b} Area" for b in BARS)
    assert _scene_lights() == names
    assert _placeholders() == []  # the placeholders became the lights
    assert sorted(c.name for c in root.children) == ["Cameras", "FaceLight Lights", "Mesh", "Mirror Sphere"]
    first = {o.name: o.as_pointer() for o in bpy.context.scene.objects if o.type == "LIGHT"}
    # the artist moves one light elsewhere: a rebuild still finds it (no second copy)
    moved = bpy.data.objects["bar24 Area"]
    bpy.data.collections["FaceLight Lights"].objects.unlink(moved)
    bpy.context.scene.collection.objects.link(moved)

    assert bpy.ops.facelight.reconstruct_lights() == {"FINISHED"}
    assert _scene_lights() == names and len(bpy.data.lights) == 4
    assert {o.name: o.as_pointer() for o in bpy.context.scene.objects if o.type == "LIGHT"} == first  # in place
    assert _suffixed() == []
    assert bpy.ops.facelight.load_lights() == {"FINISHED"}
    assert _scene_lights() == names and _placeholders() == [] and _suffixed() == []

    # the progress the background runs printed: readable words, steps in order, never going back
    lines = [ln for ln in capfd.readouterr().out.splitlines() if ln.startswith("facelight: Reconstructing")]
    assert lines, "no progress printed"
    runs, run = [], []
    for ln in lines:
        m = PROGRESS.fullmatch(ln)
        assert m, ln
        if m.group(3) == "bars from corners" and run and run[-1][0] != "bars from corners":
            runs.append(run)
            run = []
        run.append((m.group(3), m.group(1), int(m.group(4))))
    runs.append(run)
    assert len(runs) == 2
    for run in runs:
        assert [s for s, _, _ in run] == ["bars from corners", "intensities", "overlay outlines"]
        assert [k for _, k, _ in run][:2] == ["1", "2"]
        pct = [p for _, _, p in run]
        assert pct == sorted(pct) and pct[0] == 0 and pct[-1] == 99


# --- a second import replaces the first -----------------------------------------------------------------
def test_second_import_clears_the_first(ext, tiny, tmp_path, capfd):
    other = tmp_path / "other"
    shutil.copytree(tiny, other)
    (other / "mirror" / "annotations.json").unlink()  # a capture not annotated yet
    doc = json.loads((other / "capture.json").read_text())
    doc["mirror_sphere"]["annotations"] = None
    (other / "capture.json").write_text(json.dumps(doc))
    _import(tiny, load_photos=True)
    old = bpy.context.scene.facelight.capture_path
    _quick()
    assert bpy.ops.facelight.reconstruct_lights() == {"FINISHED"}
    assert bpy.ops.facelight.load_maps(directory=str(tiny / "gt")) == {"FINISHED"}
    state, fit = bpy.context.scene.facelight_lights, bpy.context.scene.facelight_fit
    ann = _sub("blender_render.annotation_overlay")
    corners = ann.quad_corners(state.quads[0])
    corners[0] = [corners[0][0] + 0.5, corners[0][1]]
    ann.set_quad_corners(state.quads[0], corners)  # an edit, not saved
    state.dirty = True
    assert len(state.bars) == 4 and len(state.timings) and state.summary and fit.material_summary
    capfd.readouterr()

    _import(other, load_photos=True)
    out = capfd.readouterr().out
    # the first capture's objects, collections, photos, lights and material are gone
    tagged = [x.name for kind in ("collections", "objects", "images", "lights", "materials")
              for x in getattr(bpy.data, kind) if x.get("facelight_capture") == old]
    assert tagged == []
    assert _scene_lights() == [] and len(bpy.data.lights) == 0
    assert "FaceLight face" not in bpy.data.materials
    assert not [i.name for i in bpy.data.images if "facelight_map" in i]
    root = bpy.context.scene.facelight.collection
    assert [c.name for c in bpy.context.scene.collection.children] == ["FaceLight other"] == [root.name]
    assert sorted(c.name for c in root.children) == ["Cameras", "Lights", "Mesh", "Mirror Sphere"]
    assert sorted(o.name for o in root.children["Cameras"].objects) == ["cam00", "cam01", "cam02"]
    assert _suffixed() == []
    # its results are cleared: no quads (the new capture has no annotations file), no bars, no fit
    assert len(state.quads) == 0 and not state.dirty and len(state.circles) == 0
    assert len(state.bars) == 0 and len(state.timings) == 0 and state.summary == "" and state.lights_path == ""
    assert fit.loaded_maps == "" and fit.material_summary == "" and len(fit.stages) == 0 and len(fit.records) == 0
    assert state.progress_text == "" and fit.progress_text == ""
    # and the report says so, as a warning since unsaved annotations went
    assert re.search(r"Warning: Replaced the previous capture \(FaceLight tiny: \d+ objects, \d+ collections, "
                     r"\d+ images, 1 material\); cleared 12 annotated quads \(unsaved\), 4 reconstructed bars, "
                     r"1 fit result", out), out
    panels = _sub("panels.lights")
    files = _sub("operators.status").capture_files(bpy.context.scene.facelight.capture_path)
    assert panels.annotation_summary(state, files) == ("No quads yet", "Detect, or annotate a photo", "INFO")

    # the new capture's reconstruction: its own 4 lights, one lights collection
    shutil.copy2(tiny / "mirror" / "annotations.json", other / "mirror" / "annotations.json")
    doc["mirror_sphere"]["annotations"] = "mirror/annotations.json"
    (other / "capture.json").write_text(json.dumps(doc))
    assert bpy.ops.facelight.reconstruct_lights() == {"FINISHED"}
    assert _scene_lights() == sorted(f"{b} Area" for b in BARS)
    assert [c.name for c in bpy.data.collections if c.name.startswith("FaceLight Lights")] == ["FaceLight Lights"]


def test_import_reads_the_files_on_disk(ext, tiny):
    """What earlier steps wrote next to the capture is what the panels show after the import."""
    shutil.copy2(tiny / "gt" / "lights.json", tiny / "lights.json")
    for folder, model, holdout, age in (("maps", "positional", 0.07, 0), ("maps_baseline", "baseline", 0.09, 60)):
        shutil.copytree(tiny / "gt", tiny / folder, ignore=shutil.ignore_patterns("twin", "lights.json"))
        f = tiny / folder / "fit.json"
        frames = {"all_on": {"fit": True}, "pair03": {"fit": True}, "pair12": {"fit": False}}  # as fit.json has them
        f.write_text(json.dumps({"model": model, "resolution": 256, "fit_rel_rmse": 0.05, "holdout_rel_rmse": holdout,
                                 "frames": frames, "stages": [{"name": "load", "seconds": 1.0}]}))
        t = f.stat().st_mtime - age
        os.utime(f, (t, t))
    _import(tiny, load_photos=False)
    scene = bpy.context.scene
    props, state, fit = scene.facelight, scene.facelight_lights, scene.facelight_fit
    assert props.has_annotations and props.has_lights and props.has_maps
    # the annotations file in the annotation state, shown as that file's (the Capture panel agrees)
    assert len(state.quads) == _annotation_count(tiny / "mirror" / "annotations.json") == 12 and not state.dirty
    files = _sub("operators.status").capture_files(props.capture_path)
    assert _sub("panels.lights").annotation_summary(state, files) == \
        ("12 quads, 3 photos", "from mirror/annotations.json", "CHECKMARK")
    # lights.json as the area lights, the placeholders gone, its residuals in the panel
    lights = load_lights(tiny / "lights.json")
    assert _scene_lights() == sorted(f"{b.name} Area" for b in lights.bars) and _placeholders() == []
    assert [b.name for b in state.bars] == [b.name for b in lights.bars]
    assert state.lights_path == str(tiny / "lights.json")
    # the fits: the capture's maps/ in the result box, the last fit of each model in the table
    panels = _sub("panels.fit")
    assert fit.fitted_model == "positional" and fit.holdout_error == pytest.approx(0.07)
    assert ("Error, held out", "0.0700") in panels.result_rows(fit)
    assert panels.model_rows(fit) == [("Baseline 256²", "0.0900"), ("Positional 256²", "0.0700")]
    assert [(r.name, round(r.holdout_error, 6)) for r in fit.records] == [("baseline", 0.09), ("positional", 0.07)]
    assert [r.holdout_frames for r in fit.records] == ["pair12", "pair12"]
    assert fit.material_summary == ""  # the maps are not loaded until Load Maps


# --- polls and their reasons ------------------------------------------------------------------------------
def test_polls_say_why(ext, tiny):
    ops = bpy.ops.facelight
    for op in (ops.fit_appearance, ops.reconstruct_lights, ops.load_lights, ops.view_camera, ops.refresh_status):
        assert "Import a capture first" in _refused(op)
    _import(tiny, load_photos=False)
    scene = bpy.context.scene
    fit, state = scene.facelight_fit, scene.facelight_lights
    # no lights.json: Fit Appearance greyed, with the reason; Load lights.json's tooltip says why
    assert "No lights file: lights.json is missing" in _refused(ops.fit_appearance)
    wm = bpy.context.window_manager
    load_lights = bpy.types.FACELIGHT_OT_load_lights
    load_maps = bpy.types.FACELIGHT_OT_load_maps
    lights_props = wm.operator_properties_last("facelight.load_lights")
    maps_props = wm.operator_properties_last("facelight.load_maps")
    assert load_lights.description(bpy.context, lights_props).startswith("No lights file")
    assert load_maps.description(bpy.context, maps_props).startswith("No maps in maps/ yet")
    assert ops.reconstruct_lights.poll()  # the capture's annotations file is there
    fit.lights_path = str(tiny / "gt" / "lights.json")
    assert ops.fit_appearance.poll()
    fit.holdout = "pair99"
    assert "Hold Out names no frame 'pair99' (the capture has all_on, pair03, pair12)" in _refused(ops.fit_appearance)
    fit.holdout = "all_on, pair03,pair12"
    assert "Every frame is held out" in _refused(ops.fit_appearance)
    fit.holdout = "pair12"
    assert ops.fit_appearance.poll()
    shutil.copy2(tiny / "gt" / "lights.json", tiny / "lights.json")
    assert load_lights.description(bpy.context, lights_props) == \
        "Create the lights from an existing lights.json (no reconstruction) and show its residuals"
    # no annotations anywhere: Reconstruct greyed; a capture.json naming no annotations file: its reason
    (tiny / "mirror" / "annotations.json").unlink()
    state.quads.clear()
    assert "No annotations yet (mirror/annotations.json is missing)" in _refused(ops.reconstruct_lights)
    doc = json.loads((tiny / "capture.json").read_text())
    doc["mirror_sphere"]["annotations"] = None
    (tiny / "capture.json").write_text(json.dumps(doc))
    assert "names no annotations file" in _refused(ops.reconstruct_lights)
    # while a fit runs, no import (its result would land on the next capture)
    fit_ops = _sub("operators.fit")
    job = fit_ops._Job(str(tiny), tiny / "lights.json", fit_ops.make_options("positional", 256, True), tiny / "maps")
    fit_ops.JOBS.active = job  # as the modal operator registers it (the thread is not started)
    try:
        assert not ops.import_capture.poll()
        assert "A fit is running" in _refused_call(lambda: ops.import_capture(filepath=str(tiny)))
    finally:
        fit_ops.JOBS.active = None
    assert ops.import_capture.poll()


def _refused_call(fn):
    with pytest.raises(RuntimeError) as err:
        fn()
    return str(err.value)


# --- progress in words --------------------------------------------------------------------------------------
def test_progress_reads_the_core_steps_by_stage_id(ext):
    """The core's progress steps, as run_fit and run_calibrate make them (base.progress.Step: text,
    stage id, figures), read by id and figures; the wording of the text plays no part (a real run's
    lines are checked in test_reconstruct_twice_replaces_its_lights and tests/test_blender_fit.py)."""
    from facelight_addon.base.progress import Stage, Step, step
    from facelight_addon.lights.calibrate import CalibrateOptions

    progress = _sub("operators.progress")
    fit = progress.FitProgress([256, 512])
    seen = [fit.update(f, m) for f, m in (
        (0.0, step(Stage.BAKE_VISIBILITY, "?", level=256)),
        (0.0, step(Stage.SPECULAR_PASS, "?", level=256, texels=8192)),
        (0.0, step(Stage.SPECULAR_PASS, "?", texels=8192, low=0.2, high=0.8)),
        (0.02, step(Stage.SOLVE, "?", level=256, outer=0, iteration=5, cost=2.65468e6)),  # before any tile
        (0.25, step(Stage.TERMS, "?", level=256, tile=2, tiles=2)),
        (0.30, step(Stage.SOLVE, "?", level=256, outer=1, iteration=3, cost=1.2e6)),
        (0.5, step(Stage.BAKE_VISIBILITY, "?", level=512)), (0.1, step(Stage.TERMS, "?", level=512, tile=1, tiles=5)))]
    assert [p.text for p in seen] == [
        "Fitting 256² (level 1 of 2) · baking texels",
        "Fitting 256² (level 1 of 2) · specular pass on 8192 texels",
        "Fitting 256² (level 1 of 2) · searching the roughness 0.20-0.80",
        "Fitting 256² (level 1 of 2) · solving, iteration 5",
        "Fitting 256² (level 1 of 2) · tile 2 of 2 · lighting terms",
        "Fitting 256² (level 1 of 2) · tile 2 of 2 · solving, pass 2 iteration 3",
        "Fitting 512² (level 2 of 2) · baking texels",
        "Fitting 512² (level 2 of 2) · tile 1 of 5 · lighting terms"]
    assert [p.stage for p in seen] == ["bake_visibility", "specular_pass", "specular_pass", "solve", "terms", "solve",
                                       "bake_visibility", "terms"]
    assert [p.fraction for p in seen][-2:] == [0.5, 0.5]  # never back
    assert seen[3].line() == "Fitting 256² (level 1 of 2) · solving, iteration 5 · 2 %"
    assert all(p.stage in progress.STAGES for p in seen)
    plain = fit.update(0.6, "level 512: tile 1/5")  # plain text names no stage: said as it is
    assert plain.stage is None and plain.text.endswith("level 512: tile 1/5")

    cal = progress.CalibrateProgress(CalibrateOptions(outline=True))
    got = [cal.update(m) for m in (step(Stage.GEOMETRY_CORNERS, "?"), step(Stage.GEOMETRY_CORNERS, "?", result=True),
                                    step(Stage.GEOMETRY_OUTLINES, "?"), Step("warning: bar07 moved 2 mm", warning=True),
                                    step(Stage.INTENSITY, "?"), "something new")]
    assert [(p.text, round(100 * p.fraction)) for p in got] == [
        ("Reconstructing (step 1 of 3) · bars from corners", 0),
        ("Reconstructing (step 1 of 3) · bars from corners", 0),
        ("Reconstructing (step 2 of 3) · outline refinement", 6),
        ("Reconstructing (step 2 of 3) · outline refinement", 6),
        ("Reconstructing (step 3 of 3) · intensities", 82),
        ("Reconstructing · something new", 82)]  # unknown: said as it is, the bar stays
    assert got[-1].stage is None
    # the panels' stage times use the same words for the ids fit.json and lights.json write
    assert progress.stage_label("geometry_outlines") == "outline refinement"
    assert progress.stage_label("level 512") == "level 512²"


# --- the file browser, labels, overlay ----------------------------------------------------------------------
def test_file_browser_shows_capture_json(ext, tiny):
    """Blender 4.3 matches each pattern of filter_glob against the file's whole path (fnmatch, case
    folded, each pattern cut to 15 characters); folders are always listed."""
    glob = bpy.ops.facelight.import_capture.get_rna_type().properties["filter_glob"].default
    patterns = glob.split(";")
    assert all(len(p) < 16 for p in patterns)
    for path, shown in ((tiny / "capture.json", True), (tiny / "mirror" / "annotations.json", False),
                        (tiny / "gt" / "lights.json", False)):
        for name in (str(path), path.name):  # the whole path (4.3) or the name (later versions)
            assert any(fnmatch.fnmatchcase(name.lower(), p.lower()) for p in patterns) == shown, (name, glob)
    _import(tiny / "capture.json", load_photos=False)  # the file itself, or
    _import(tiny, load_photos=False)  # the folder, with no file selected


def test_labels_fit_the_sidebar(ext):
    """Buttons and fixed labels, measured with Blender's UI font at 11 px (UI scale 1), fit their place
    at the default sidebar width (220 px: about 190 px inside a panel, 160 px in a box with an icon)."""
    import blf

    from facelight_addon.lights.calibrate import CalibrateOptions

    blf.size(0, 11)

    def width(text):
        return blf.dimensions(0, text)[0]

    common = _sub("panels.common")
    assert common.SIDEBAR_PX == 220
    ops = [getattr(bpy.types, n) for n in dir(bpy.types) if n.startswith("FACELIGHT_OT_")]
    assert len(ops) >= 10
    for op in ops:  # a button with the operator's own label and an icon
        assert width(op.bl_label) <= 150, op.bl_label
    # the file browser's Import button is about 5 UI units (100 px) wide
    assert width(bpy.types.FACELIGHT_OT_import_capture.bl_label) <= 90
    for _, name, _ in _sub("operators.fit").MODELS:  # two model buttons a row
        assert width(name) <= 75, name
    progress = _sub("operators.progress")
    for sid in progress.STAGES:  # the stage-time rows: a label beside the seconds
        assert width(progress.stage_label(sid)) <= 105, sid
    fit_ops, fit_panel = _sub("operators.fit"), _sub("panels.fit")
    state = bpy.context.scene.facelight_fit
    fit_ops.results_from_report(state, {"model": "positional", "resolution": 1024, "fit_rel_rmse": 0.04312,
                                        "holdout_rel_rmse": 0.07119, "peak_memory_bytes": 5.8e9,
                                        "roughness": {"value": 0.4483, "estimated": True, "sigma": 0.00041}})
    rows = fit_panel.result_rows(state)
    assert [label for label, _ in rows] == ["Fitted", "Roughness", "Error, fitted", "Error, held out", "Peak memory"]
    inner = 196  # the result box's rows inside the panel (read off Blender 4.3 at the default width)
    for label, value in rows:  # the label's share of the row, and the value's
        assert width(label) <= fit_panel.RESULT_SPLIT * inner - 4, label
        assert width(value) <= (1 - fit_panel.RESULT_SPLIT) * inner - 4, value
    from facelight_addon.base.progress import Stage, step

    reader = progress.FitProgress([256, 512, 1024])
    p = reader.update(0.42, step(Stage.TERMS, "level 1024: tile 12/40", level=1024, tile=12, tiles=40))
    p = reader.update(0.43, step(Stage.SOLVE, "level 1024: 1024/2 iteration 17: cost 1.23456e+07", level=1024,
                                 outer=2, iteration=17))
    lines = common.wrap(p.text)  # the running job's text under its progress bar: a line a part
    assert lines == ["Fitting 1024² (level 3 of 3)", "tile 12 of 40", "solving, pass 3 iteration 17"]
    for line in lines + common.wrap(progress.CalibrateProgress(CalibrateOptions()).update(
            step(Stage.GEOMETRY_OUTLINES, "refining against the reflections' outlines")).text):
        assert width(line) <= 170, line


def test_overlay_labels_avoid_each_other():
    """place_labels: spread-out quads keep the usual spots; crowded ones (a small photo) get labels
    that neither overlap nor cover a corner marker, bar names before corner indices."""
    overlay = _sub("blender_render.annotation_overlay")
    BAR_LABEL_SPOTS, CORNER_LABEL_SPOTS, place_labels = (overlay.BAR_LABEL_SPOTS, overlay.CORNER_LABEL_SPOTS,
                                                         overlay.place_labels)

    def labels(spacing):
        out = []
        for b in range(6):  # 6 bars side by side, a quad of 4 corners each
            x0 = 100 + spacing * b
            quad = [(x0, 100), (x0 + 0.3 * spacing, 100), (x0 + 0.3 * spacing, 100 + spacing), (x0, 100 + spacing)]
            out += [(p, (6.0, 8.0), 2, CORNER_LABEL_SPOTS) for p in quad]
            out.append((quad[2], (34.0, 9.0), 0 if b == 3 else 1, BAR_LABEL_SPOTS))
        return out

    def boxes(lab, at):
        return [(x, y, x + w, y + h) for ((_, (w, h), _, _), p) in zip(lab, at) if p is not None for x, y in [p]]

    def apart(a, b):
        return a[2] <= b[0] or b[2] <= a[0] or a[3] <= b[1] or b[3] <= a[1]

    for spacing in (60.0, 12.0, 6.0, 2.0):
        lab = labels(spacing)
        markers = [(p[0] - 3, p[1] - 3, p[0] + 3, p[1] + 3) for p, _, rank, _ in lab if rank == 2]
        at = place_labels(lab, obstacles=markers)
        b = boxes(lab, at)
        for i in range(len(b)):
            assert all(apart(b[i], m) for m in markers), (spacing, i)  # no label covers a corner
            for j in range(i + 1, len(b)):
                assert apart(b[i], b[j]), (spacing, i, j)
        assert at[5 * 3 + 4] is not None  # the active bar's name is always shown
        if spacing >= 12:  # room for every bar's name, the corner indices make way
            assert all(a is not None for (_, _, rank, _), a in zip(lab, at) if rank < 2)
        if spacing == 60:  # nothing crowded: every label shown, the names where they always were
            assert None not in at
            for (p, (w, h), rank, spots), a in zip(lab, at):
                if rank < 2:
                    assert a == (p[0] + spots[0][0] * w + spots[0][2], p[1] + spots[0][1] * h + spots[0][3])
    assert any(a is None for a in place_labels(labels(2.0)))  # crowded: some labels are left out
