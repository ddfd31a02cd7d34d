"""The appearance fit inside Blender (the PyPI bpy module): maps folders as images and a Principled
material on the face mesh (Load Maps), the fit operator in background mode on a real tiny capture,
cancelling, and bad input.

The repository root is loaded as a package (as Blender loads the extension); Blender is reset to
an empty factory file before every test. The capture is `synth --preset tiny --seed 0` (made once
per session, copied per test); its ground-truth maps folder `gt/` has the same file names as a
fit's output. The tests that run the fit itself are skipped while the core has no
`facelight_addon.appearance.fit`.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import re
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
pytestmark = pytest.mark.blender

from blender_extension import submodule as _sub

from facelight_addon.io.exr import read_exr  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = Path(os.environ.get("FACELIGHT_SAMPLE", ROOT / "sample_scenes" / "sample"))
HAS_FIT = importlib.util.find_spec("facelight_addon.appearance.fit") is not None
needs_fit = pytest.mark.skipif(not HAS_FIT, reason="the core has no facelight_addon.appearance.fit yet")
ROLES = ("diffuse", "specular", "normal_tangent", "mask")


def _import(path: Path):
    assert bpy.ops.facelight.import_capture(filepath=str(path), load_photos=False) == {"FINISHED"}
    return bpy.context.scene.facelight_fit


def _face():
    fm = _sub("blender_render.fit_material")
    obj = fm.face_mesh(bpy.context.scene, bpy.context.scene.facelight.capture_path)
    assert obj is not None and obj.type == "MESH"
    return obj


def _pixels(img) -> np.ndarray:
    return _sub("blender_render.images").image_pixels(img)


def _tree_digest(folder: Path) -> dict:
    """Every file under `folder` (relative path -> sha256), and the folder's siblings' names."""
    files = {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
             for p in sorted(folder.rglob("*")) if p.is_file()}
    return {"files": files, "siblings": sorted(p.name for p in folder.parent.iterdir())}


def _links(mat) -> set:
    return {(lk.from_node.bl_idname, lk.from_node.name, lk.from_socket.name, lk.to_node.bl_idname, lk.to_socket.name)
            for lk in mat.node_tree.links}


def _error_text(excinfo) -> str:
    return str(excinfo.value)


def check_material(obj, folder: Path, roughness=0.45, ior=1.4) -> None:
    """The material of `obj` is built from `folder`: nodes, links, colour spaces, parameters, and
    every image equal to read_exr of its file."""
    fm = _sub("blender_render.fit_material")
    mat = obj.data.materials[0]
    assert mat.name == f"FaceLight {obj.name}" and mat.node_tree is not None
    nodes = mat.node_tree.nodes
    bsdf = nodes["FaceLight Principled"]
    assert bsdf.bl_idname == "ShaderNodeBsdfPrincipled" and bsdf.distribution == "GGX"
    assert bsdf.inputs["Roughness"].default_value == pytest.approx(roughness)
    assert bsdf.inputs["IOR"].default_value == pytest.approx(ior)
    assert bsdf.inputs["Metallic"].default_value == 0.0
    assert tuple(bsdf.inputs["Specular Tint"].default_value)[:3] == (1.0, 1.0, 1.0)
    assert bsdf.inputs["Subsurface Weight"].default_value == 0.0
    uv = obj.data.uv_layers.active.name
    nmap = nodes["FaceLight Normal Map"]
    assert nmap.space == "TANGENT" and nmap.uv_map == uv
    assert nodes["FaceLight UV"].uv_map == uv
    level = nodes["FaceLight Specular Level"]
    assert level.operation == "MULTIPLY" and level.inputs[1].default_value == pytest.approx(0.5)
    links = _links(mat)
    expected = {
        ("ShaderNodeBsdfPrincipled", "FaceLight Principled", "BSDF", "ShaderNodeOutputMaterial", "Surface"),
        ("ShaderNodeTexImage", "FaceLight diffuse", "Color", "ShaderNodeBsdfPrincipled", "Base Color"),
        ("ShaderNodeTexImage", "FaceLight specular", "Color", "ShaderNodeSeparateColor", "Color"),
        ("ShaderNodeSeparateColor", "FaceLight Specular Channel", "Red", "ShaderNodeMath", "Value"),
        ("ShaderNodeMath", "FaceLight Specular Level", "Value", "ShaderNodeBsdfPrincipled", "Specular IOR Level"),
        ("ShaderNodeTexImage", "FaceLight normal_tangent", "Color", "ShaderNodeNormalMap", "Color"),
        ("ShaderNodeNormalMap", "FaceLight Normal Map", "Normal", "ShaderNodeBsdfPrincipled", "Normal"),
    } | {("ShaderNodeUVMap", "FaceLight UV", "UV", "ShaderNodeTexImage", "Vector")}
    assert expected <= links
    # nothing else feeds the Principled BSDF (mask is loaded, not linked)
    into_bsdf = {lk.to_socket.name for lk in mat.node_tree.links if lk.to_node == bsdf}
    assert into_bsdf == {"Base Color", "Specular IOR Level", "Normal"}
    assert {lk.to_node.name for lk in mat.node_tree.links if lk.from_node.name == "FaceLight UV"} == \
        {f"FaceLight {r}" for r in ROLES if (folder / f"{r}.exr").exists()}
    linear = fm.photos.linear_colorspace()
    for role in ROLES:
        f = folder / f"{role}.exr"
        if not f.exists():
            continue
        img = nodes[f"FaceLight {role}"].image
        assert img.name == f"{obj.name} {role}"
        assert Path(img.filepath).resolve() == f.resolve()
        assert img.colorspace_settings.name == (linear if role == "diffuse" else "Non-Color")
        ref = read_exr(f)
        ref = np.repeat(ref[..., None], 3, axis=2) if ref.ndim == 2 else ref
        got = _pixels(img)
        assert got.shape[:2] == ref.shape[:2]
        assert np.array_equal(got[..., :3], ref), role  # bit-exact
        assert np.all(got[..., 3] == 1.0)
    assert len(obj.data.polygons) > 0 and all(p.material_index == 0 for p in obj.data.polygons)


# --- Load Maps -----------------------------------------------------------------------------------------
def test_load_gt_maps_builds_material(ext, tiny):
    state = _import(tiny)
    assert bpy.ops.facelight.load_maps(directory=str(tiny / "gt")) == {"FINISHED"}
    obj = _face()
    check_material(obj, tiny / "gt")
    mat = obj.data.materials[0]
    assert mat["facelight_params_source"] == "capture.json ground truth"
    assert state.loaded_maps == str((tiny / "gt").resolve())
    assert state.material_summary == ("'FaceLight face': 4 maps 256 x 256\n"
                                      "roughness 0.45, IOR 1.4 (capture.json ground truth)")
    assert len(state.stages) == 0 and not state.fitted_model  # the gt folder has no fit.json


@pytest.mark.skipif(not (SAMPLE / "gt" / "diffuse.exr").exists(), reason="no sample capture (FACELIGHT_SAMPLE)")
def test_load_sample_gt_maps(ext):
    """The sample capture's 1024^2 ground-truth maps on its own mesh (the screenshot's set-up)."""
    _import(SAMPLE)
    assert bpy.ops.facelight.load_maps(directory=str(SAMPLE / "gt")) == {"FINISHED"}
    check_material(_face(), SAMPLE / "gt")


def test_load_maps_without_capture_uses_active_mesh(ext, tiny):
    bpy.ops.mesh.primitive_plane_add()
    obj = bpy.context.active_object
    assert bpy.ops.facelight.load_maps(directory=str(tiny / "gt")) == {"FINISHED"}
    check_material(obj, tiny / "gt")


def test_reload_replaces_in_place(ext, tiny, tmp_path):
    _import(tiny)
    obj = _face()
    assert bpy.ops.facelight.load_maps(directory=str(tiny / "gt")) == {"FINISHED"}
    n_images, n_mats, n_nodes = len(bpy.data.images), len(bpy.data.materials), len(obj.data.materials[0].node_tree.nodes)
    mat = obj.data.materials[0]
    assert bpy.ops.facelight.load_maps(directory=str(tiny / "gt")) == {"FINISHED"}
    assert (len(bpy.data.images), len(bpy.data.materials)) == (n_images, n_mats)
    assert obj.data.materials[0] == mat and len(mat.node_tree.nodes) == n_nodes
    assert not [x.name for x in (*bpy.data.images, *bpy.data.materials) if x.name.endswith(".001")]
    # another folder with other values, and its own fit.json: the same datablock names, new pixels
    other = tmp_path / "maps2"
    shutil.copytree(tiny / "gt", other)
    from facelight_addon.io.exr import write_exr
    diffuse = read_exr(other / "diffuse.exr")
    write_exr(other / "diffuse.exr", (0.5 * diffuse).astype(np.float32))
    (other / "mask.exr").unlink()
    (other / "fit.json").write_text(json.dumps({
        "model": "polarized", "resolution": 256, "stages": [{"name": "load", "seconds": 0.5},
                                                            {"name": "solve", "seconds": 2.25}],
        "iterations": [{"iteration": 0, "rmse": 0.2}, {"iteration": 1, "rmse": 0.0123}],
        "peak_memory_bytes": 3 * 2**20, "model_params": {"roughness": 0.3, "ior": 1.5}}))
    assert bpy.ops.facelight.load_maps(directory=str(other)) == {"FINISHED"}
    assert obj.data.materials[0] == mat and len(bpy.data.materials) == n_mats
    assert len(bpy.data.images) == n_images - 1  # the old mask is gone, not left stale
    assert "face mask" not in bpy.data.images
    assert not [x.name for x in (*bpy.data.images, *bpy.data.materials) if x.name.endswith(".001")]
    check_material(obj, other, roughness=0.3, ior=1.5)
    assert mat["facelight_params_source"] == "fit.json"
    state = bpy.context.scene.facelight_fit
    assert [(s.name, s.seconds) for s in state.stages] == [("load", 0.5), ("solve", 2.25)]
    assert state.total_seconds == pytest.approx(2.75)
    assert state.final_error == pytest.approx(0.0123) and state.error_label == "last iteration rmse"
    assert (state.fitted_model, state.fitted_resolution, state.peak_memory_mb) == ("polarized", 256, 3.0)


def test_material_build_time(ext, tiny):
    """Load Maps on the tiny capture's 256^2 maps stays well under a second (measured: ~0.03 s)."""
    _import(tiny)
    fm = _sub("blender_render.fit_material")
    built = fm.build_maps_material(_face(), tiny / "gt")
    assert built.seconds["total"] < 1.0


# --- bad input: one line, no traceback, scene unchanged --------------------------------------------------
def _corrupt(folder: Path, how: str) -> None:
    f = folder / "specular.exr"
    data = f.read_bytes()
    if how == "truncated":
        f.write_bytes(data[:1000])
    elif how == "garbage":
        f.write_bytes(b"this is not an EXR file\n")
    elif how == "bad-chunk":  # a valid header and offsets, damaged compressed pixel data
        b = bytearray(data)
        mid = len(b) // 2
        b[mid:mid + 4000] = b"\x55" * 4000
        f.write_bytes(bytes(b))
    elif how == "missing":
        f.unlink()
    elif how == "size":
        from facelight_addon.io.exr import write_exr
        write_exr(f, np.zeros((128, 128), np.float32), channels=["Y"])


@pytest.mark.parametrize("how", ["missing-folder", "missing", "truncated", "garbage", "bad-chunk", "size"])
def test_bad_maps_folder_reports_one_line(ext, tiny, tmp_path, how):
    _import(tiny)
    obj = _face()
    assert bpy.ops.facelight.load_maps(directory=str(tiny / "gt")) == {"FINISHED"}
    images = {i.name: i.filepath for i in bpy.data.images}
    state = bpy.context.scene.facelight_fit
    summary = state.material_summary
    bad = tmp_path / "bad"
    if how != "missing-folder":
        shutil.copytree(tiny / "gt", bad)
        _corrupt(bad, how)
    with pytest.raises(RuntimeError) as excinfo:
        bpy.ops.facelight.load_maps(directory=str(bad))
    text = _error_text(excinfo)
    lines = [ln for ln in text.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("Error: Maps not loaded:"), text
    assert "Traceback" not in text
    assert {"missing-folder": "maps folder not found", "missing": "no specular.exr", "truncated": "truncated",
            "garbage": "not an OpenEXR file", "bad-chunk": "cannot decode", "size": "different sizes"}[how] in text
    # unchanged: same images from the same files, the material still on the earlier maps
    assert {i.name: i.filepath for i in bpy.data.images} == images
    assert state.material_summary == summary
    check_material(obj, tiny / "gt")


def test_load_maps_poll(ext):
    assert not bpy.ops.facelight.load_maps.poll()  # empty scene: no capture, no mesh
    assert not bpy.ops.facelight.fit_appearance.poll()


def test_fit_without_lights_reports_one_line(ext, tiny):
    _import(tiny)
    with pytest.raises(RuntimeError) as excinfo:
        bpy.ops.facelight.fit_appearance()
    lines = [ln for ln in _error_text(excinfo).splitlines() if ln.strip()]
    assert len(lines) == 1 and "No lights file" in lines[0] and "Traceback" not in lines[0]


def test_unregister_removes_fit_state(ext):
    ext.unregister()
    assert not hasattr(bpy.types.Scene, "facelight_fit")
    assert not hasattr(bpy.ops.facelight, "fit_appearance") or not hasattr(bpy.types, "FACELIGHT_OT_fit_appearance")
    assert not hasattr(bpy.types, "FACELIGHT_PT_fit")
    ext.register()
    assert hasattr(bpy.types.Scene, "facelight_fit")


# --- the fit (the core's run_fit) ---------------------------------------------------------------------
def _fit_state(tiny: Path, resolution="256", model="positional"):
    state = _import(tiny)
    state.lights_path = str(tiny / "gt" / "lights.json")
    state.model, state.resolution = model, resolution
    return state


#: A fit's progress line as printed in background mode (operators/progress.py): every core message
#: recognised, in words.
FIT_PROGRESS = re.compile(r"facelight: Fitting 256² · (?:baking texels|specular pass on \d+ texels|"
                          r"searching the roughness [0-9.]+-[0-9.]+|tile (\d+) of (\d+) · "
                          r"(?:lighting terms|solving, (?:pass \d+ )?iteration \d+)) · (\d+) %")


@needs_fit
def test_fit_operator_background(ext, tiny, capfd):
    state = _fit_state(tiny)
    state.holdout = "pair12"  # fitted on all_on and pair03, scored on pair12
    assert bpy.app.background
    assert bpy.ops.facelight.fit_appearance() == {"FINISHED"}
    lines = [ln for ln in capfd.readouterr().out.splitlines() if ln.startswith("facelight: Fitting")]
    matches = [FIT_PROGRESS.fullmatch(ln) for ln in lines]
    assert lines and all(matches), [ln for ln, m in zip(lines, matches) if not m][:3]
    pct = [int(m.group(3)) for m in matches]
    assert pct == sorted(pct) and pct[-1] >= 90
    assert any("solving" in ln for ln in lines) and any(m.group(1) == "1" for m in matches)
    maps = tiny / "maps"
    report = json.loads((maps / "fit.json").read_text())
    for role in ("diffuse", "specular", "normal", "normal_tangent", "mask"):
        assert (maps / f"{role}.exr").is_file(), role
    assert report["resolution"] == 256
    check_material(_face(), maps, **{k: report.get("model_params", {}).get(k, d)
                                     for k, d in (("roughness", 0.45), ("ior", 1.4))})
    assert [(s.name, pytest.approx(s.seconds)) for s in state.stages if s.depth == 0] == \
        [(s["name"], pytest.approx(s["seconds"])) for s in report["stages"]]
    level = next(s for s in report["stages"] if s["name"].startswith("level"))
    parts = [(s.name, pytest.approx(s.seconds)) for s in state.stages if s.depth == 1]
    assert parts == [(k, pytest.approx(v)) for k, v in level.items() if k not in ("name", "seconds", "total")]
    assert state.progress == 1.0 and not state.running
    assert state.final_error == pytest.approx(report["fit_rel_rmse"])
    # the held-out error: in the result box and as this model's row of the per-model table
    assert [n for n, f in report["frames"].items() if not f["fit"]] == ["pair12"] and report["holdout_rel_rmse"] > 0
    assert state.holdout_error == pytest.approx(report["holdout_rel_rmse"])
    panel = _sub("panels.fit")
    assert ("Error, held out", f"{report['holdout_rel_rmse']:.4f}") in panel.result_rows(state)
    assert panel.model_rows(state) == [("Positional 256²", f"{report['holdout_rel_rmse']:.4f}")]
    assert [(r.name, r.resolution, r.holdout_error) for r in state.records] == \
        [("positional", 256, pytest.approx(report["holdout_rel_rmse"]))]
    assert state.records[0].holdout_frames == "pair12"
    assert state.total_seconds == pytest.approx(report["total_seconds"])
    assert bpy.context.scene.facelight.has_maps
    assert state.loaded_maps == str(maps.resolve())
    # the fitted maps again (Load Maps): replaced in place (a second fit would take a minute more)
    n = (len(bpy.data.images), len(bpy.data.materials))
    assert bpy.ops.facelight.load_maps() == {"FINISHED"}  # empty: the fit's output folder
    assert (len(bpy.data.images), len(bpy.data.materials)) == n
    assert [(s.name, s.depth) for s in state.stages][:1] == [(report["stages"][0]["name"], 0)]


@needs_fit
def test_cancel_keeps_earlier_maps(ext, tiny):
    """A cancelled fit (the worker as the modal operator runs it; cancel asked at the first progress
    report) leaves the earlier maps folder byte for byte as it was, and no temporary beside it."""
    fit_ops = _sub("operators.fit")
    _fit_state(tiny)
    maps = tiny / "maps"
    shutil.copytree(tiny / "gt", maps)
    (maps / "fit.json").write_text('{"model": "earlier"}\n')
    before = _tree_digest(maps)
    opts = fit_ops.make_options("positional", 256, True)
    job = fit_ops._Job(str(tiny), tiny / "gt" / "lights.json", opts, maps)
    first = threading.Event()
    orig = job.progress

    def progress(fraction, message):
        orig(fraction, message)
        first.set()
        job.cancel.set()  # as Esc does, from the main thread, while the core runs

    job.progress = progress
    job.thread.start()
    job.thread.join(timeout=600)
    assert not job.thread.is_alive()
    events = []
    while not job.events.empty():
        events.append(job.events.get())
    assert first.is_set()
    assert events[-1] == ("cancelled",), events[-1]
    assert _tree_digest(maps) == before


@needs_fit
def test_full_model_runs_with_its_indirect_light(ext, tiny, capfd):
    """'Full' fits: the panel's rays and openness threshold reach the core (fit.json's plan), the
    progress line names the indirect pass, and the maps are written and loaded."""
    fit_ops = _sub("operators.fit")
    for model in ("baseline", "positional", "polarized", "full"):
        assert fit_ops.model_refusal(model) is None
    state = _fit_state(tiny, model="full")
    state.indirect_rays, state.indirect_threshold = 8, 0.95
    assert bpy.ops.facelight.fit_appearance.poll()
    assert bpy.ops.facelight.fit_appearance() == {"FINISHED"}
    lines = [ln for ln in capfd.readouterr().out.splitlines() if ln.startswith("facelight: Fitting")]
    assert any(re.search(r"indirect light, tile 1 of 1 \(\d+ concave texels\)", ln) for ln in lines), lines[-5:]
    report = json.loads((tiny / "maps" / "fit.json").read_text())
    entry = next(p for p in report["plan"] if p["id"] == "indirect_concavities")
    assert entry["threshold"] == pytest.approx(0.95) and "8 rays each" in entry["decision"]
    assert entry["texels"] > 0
    assert state.fitted_model == "full"
    check_material(_face(), tiny / "maps", **{k: report.get("model_params", {}).get(k, d)
                                             for k, d in (("roughness", 0.45), ("ior", 1.4))})
    with pytest.raises(Exception, match="indirect_rays"):
        fit_ops.make_options("full", 256, False, indirect_rays=0)


@needs_fit
def test_cancel_in_the_indirect_pass_keeps_earlier_maps(ext, tiny):
    """Esc while the full model's indirect pass runs (cancel asked at its first progress step)
    stops the fit there and leaves the earlier maps byte for byte."""
    fit_ops = _sub("operators.fit")
    from facelight_addon.base.progress import Stage

    _fit_state(tiny, model="full")
    maps = tiny / "maps"
    shutil.copytree(tiny / "gt", maps)
    before = _tree_digest(maps)
    job = fit_ops._Job(str(tiny), tiny / "gt" / "lights.json", fit_ops.make_options("full", 256, False), maps)
    seen = threading.Event()
    orig = job.progress

    def progress(fraction, message):
        orig(fraction, message)
        if getattr(message, "stage", None) == Stage.INDIRECT:
            seen.set()
            job.cancel.set()

    job.progress = progress
    job.thread.start()
    job.thread.join(timeout=600)
    events = []
    while not job.events.empty():
        events.append(job.events.get())
    assert seen.is_set() and events[-1] == ("cancelled",), events[-1:]
    assert _tree_digest(maps) == before


@needs_fit
def test_separation_fresnel_reaches_the_core(ext, tiny):
    """The panel's Fresnel choice (baseline and positional) becomes FitOptions.separation_fresnel;
    an unknown value is refused in one line by the core's check."""
    fit_ops = _sub("operators.fit")
    state = _fit_state(tiny)
    from facelight_addon.appearance.fit import FitOptions

    assert state.separation_fresnel == FitOptions().separation_fresnel == "p"  # the panel shows the core's default
    assert fit_ops.make_options("baseline", 256, False).separation_fresnel == "p"
    state.separation_fresnel = "unpolarized"
    assert (fit_ops.make_options(state.model, 256, False, state.separation_fresnel).separation_fresnel
            == "unpolarized")
    with pytest.raises(Exception, match="separation_fresnel") as excinfo:  # the extension's own class
        fit_ops.make_options("positional", 256, False, "s")
    assert type(excinfo.value).__name__ == "FaceLightError"


@needs_fit
def test_roughness_choice_reaches_the_core(ext, tiny):
    """The panel estimates the roughness by default (the core's default), a fixed value becomes
    FitOptions.roughness, a bad one is refused in one line; the result shows fit.json's roughness."""
    fit_ops = _sub("operators.fit")
    state = _fit_state(tiny)
    from facelight_addon.appearance.fit import FitOptions

    assert state.estimate_roughness and FitOptions().roughness is None
    assert fit_ops.make_options("polarized", 256, False, "p", None).roughness is None
    state.estimate_roughness, state.roughness = False, 0.3
    assert fit_ops.make_options(state.model, 256, False, "p",
                                None if state.estimate_roughness else state.roughness).roughness == pytest.approx(0.3)
    with pytest.raises(Exception, match="roughness") as excinfo:
        fit_ops.make_options("polarized", 256, False, "p", 1.5)
    assert type(excinfo.value).__name__ == "FaceLightError"
    fit_ops.results_from_report(state, {"model": "polarized", "resolution": 256,
                                        "roughness": {"value": 0.4521, "estimated": True, "sigma": 0.0031}})
    assert state.fitted_roughness == "0.4521 +- 0.0031 (estimated)"
    fit_ops.results_from_report(state, {"roughness": {"value": 0.3, "estimated": False}})
    assert state.fitted_roughness == "0.3 (fixed)"
