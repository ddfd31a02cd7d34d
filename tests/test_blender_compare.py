"""Render Comparison from the Appearance panel (operators/compare.py) inside the bpy module: the
poll states with their reasons, and on the tiny capture after a real fit the comparison run by the
operator (the command line's compare in a child process) writes its renders folder and loads the
comparison image and the render as Blender images; a cancelled comparison leaves the renders folder
as it was.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
pytestmark = pytest.mark.blender

from blender_extension import submodule as _sub

from facelight_addon.io.exr import read_exr  # noqa: E402

#: A comparison's progress line as printed in background mode: every compare message in words.
COMPARE_PROGRESS = re.compile(r"facelight: Comparing · (?:building the scene|cam00 (?:diffuse|specular) render "
                              r"\(120x160, 8 samples\)|cam00: RMSE [0-9.]+ %, bias [-+0-9.]+ %|done) · (\d+) %")


def _refused(op) -> str:
    """The poll's message of a refused call (what the greyed button's tooltip says)."""
    assert not op.poll()
    with pytest.raises(RuntimeError) as err:
        op()
    return str(err.value)


def _digest(folder: Path) -> dict:
    files = {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
             for p in sorted(folder.rglob("*")) if p.is_file()}
    return {"files": files, "siblings": sorted(p.name for p in folder.parent.iterdir())}


def test_compare_poll_states(ext, tiny):
    op = bpy.ops.facelight.render_comparison
    assert "Import a capture first" in _refused(op)
    assert bpy.ops.facelight.import_capture(filepath=str(tiny), load_photos=False) == {"FINISHED"}
    assert "No lights file: lights.json is missing" in _refused(op)
    shutil.copy(tiny / "gt" / "lights.json", tiny / "lights.json")
    assert "No maps in maps/ yet" in _refused(op)
    shutil.copytree(tiny / "gt", tiny / "maps")
    assert op.poll()
    scene = bpy.context.scene
    cam = scene.camera
    scene.camera = None
    assert "active camera" in _refused(op)
    scene.camera = bpy.data.objects.new("plain", bpy.data.cameras.new("plain"))  # not a capture camera
    assert "active camera" in _refused(op)
    scene.camera = cam
    compare_ops = _sub("operators.compare")
    job = compare_ops._Job(str(tiny), cam.name, "all_on", tiny / "lights.json", tiny / "maps", 8)
    compare_ops.JOBS.active = job  # as the modal operator registers it (the thread is not started)
    try:
        assert "A comparison is running" in _refused(op)
    finally:
        compare_ops.JOBS.active = None
    assert op.poll()


@pytest.mark.slow
def test_compare_after_fit(ext, tiny, capfd):
    """Fit (positional 256) then Render Comparison for the active camera cam00 and frame all_on: the
    renders folder, the images loaded from it, the panel state, readable progress; then a comparison
    cancelled during its first render keeps that folder byte for byte, with nothing beside it."""
    scene = bpy.context.scene
    assert bpy.ops.facelight.import_capture(filepath=str(tiny), load_photos=False) == {"FINISHED"}
    shutil.copy(tiny / "gt" / "lights.json", tiny / "lights.json")
    fit = scene.facelight_fit
    fit.model, fit.resolution = "positional", "256"
    assert bpy.ops.facelight.fit_appearance() == {"FINISHED"}
    assert (tiny / "maps" / "diffuse.exr").is_file()
    capfd.readouterr()

    state = scene.facelight_compare
    state.frame, state.samples = "all_on", 8
    assert scene.camera.name == "cam00"
    assert bpy.ops.facelight.render_comparison() == {"FINISHED"}
    lines = [ln for ln in capfd.readouterr().out.splitlines() if ln.startswith("facelight: Comparing")]
    matches = [COMPARE_PROGRESS.fullmatch(ln) for ln in lines]
    assert len(lines) == 5 and all(matches), lines
    pct = [int(m.group(1)) for m in matches]
    assert pct == sorted(pct) and pct[-1] == 100

    out = tiny / "renders"
    record = json.loads((out / "compare.json").read_text())
    entry = next(r for r in record["results"] if (r["frame"], r["camera"]) == ("all_on", "cam00"))
    assert entry["settings"]["samples"] == 8
    assert entry["settings"]["maps"] == "given: maps" and entry["settings"]["lights"] == "given: lights.json"
    # the fitted maps explain the photo (8-spp photo noise is about 5 %)
    assert 0.0 < entry["rmse_rel"] < 0.15 and abs(entry["bias_rel"]) < 0.05
    assert (state.camera, state.compared_frame) == ("cam00", "all_on")
    assert state.rmse_rel == pytest.approx(entry["rmse_rel"]) and state.bias_rel == pytest.approx(entry["bias_rel"])
    assert not state.running and state.progress == 1.0

    png, render = bpy.data.images["compare all_on/cam00"], bpy.data.images["render all_on/cam00"]
    assert state.image == png.name
    assert Path(png.filepath) == out / "all_on" / "cam00_compare.png"
    assert tuple(png.size) == (3 * 120 + 4, 160)  # photo | render | error, 2 px separators
    px = np.array(png.pixels[:]).reshape(160, 364, 4)
    assert 0.05 < px[..., :3].mean() < 0.95 and px[..., :3].std() > 0.05  # a picture, not a blank
    exr = read_exr(out / "all_on" / "cam00.exr")
    assert np.array_equal(_sub("blender_render.images").image_pixels(render)[..., :3], exr[..., :3])
    rows = dict(_sub("panels.fit").compare_rows(state))
    assert rows["RMSE"] == f"{100 * entry['rmse_rel']:.1f} %"

    # again: the same images, pointed at the new files (no .001)
    n = len(bpy.data.images)
    assert bpy.ops.facelight.render_comparison() == {"FINISHED"}
    assert len(bpy.data.images) == n and not [i.name for i in bpy.data.images if i.name.endswith(".001")]

    # cancelled during the first render: the child is terminated, its temporary folder removed
    before = _digest(out)
    compare_ops = _sub("operators.compare")
    job = compare_ops._Job(str(tiny), "cam00", "all_on", tiny / "lights.json", tiny / "maps", 512)
    original = job.post

    def post(progress):
        original(progress)
        if progress.stage == "render_diffuse":
            job.cancel.set()

    job.post = post
    job.run()
    kinds = []
    while not job.events.empty():
        kinds.append(job.events.get()[0])
    assert kinds[-1] == "cancelled"
    assert job.proc.returncode != 0
    job.stopped()
    assert _digest(out) == before

    # a second import clears the result and removes the comparison images
    assert bpy.ops.facelight.import_capture(filepath=str(tiny), load_photos=False) == {"FINISHED"}
    assert state.rmse_rel == -1.0 and not state.camera
    assert "compare all_on/cam00" not in bpy.data.images and "render all_on/cam00" not in bpy.data.images


def test_compare_progress_reads_the_childs_json_steps(ext):
    """The child prints each step as a `--progress json` line; the reader goes by its stage id and
    figures (the text's wording plays no part)."""
    import json as _json

    from facelight_addon.base.progress import JSON_LINE_PREFIX, step_of_line

    progress = _sub("operators.progress")
    reader = progress.CompareProgress()
    assert reader.start().text == "Comparing · starting Blender"

    def line(stage, **info):
        return JSON_LINE_PREFIX + _json.dumps({"stage": stage, "text": "?", "fraction": None, **info})

    p = reader.update(step_of_line(line("render_specular", camera="cam01", width=120, height=160,
                                                 samples=32)))
    assert (p.stage, p.text, p.fraction) == ("render_specular", "Comparing · cam01 specular render "
                                                                "(120x160, 32 samples)", 0.5)
    assert reader.update(step_of_line(line("scene"))).fraction == 0.5  # never back
    p = reader.update(step_of_line(line("compose", camera="cam01", rmse_pct=7.84, bias_pct=0.51,
                                                 result=True)))
    assert (p.text, p.fraction) == ("Comparing · cam01: RMSE 7.8 %, bias +0.5 %", 0.95)
    assert reader.update(step_of_line(line("compose", done=True))).fraction == 1.0
    assert step_of_line("facelight: error: x") is None
    assert step_of_line("facelight-progress {not json") is None
    assert reader.update(step_of_line(line("a_stage_from_a_newer_core"))).stage is None
    assert reader.update("something new").text == "Comparing · something new"
