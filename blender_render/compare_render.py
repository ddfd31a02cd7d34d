"""The `compare` step: Cycles renders of a capture's maps under its lights, beside its photos.

`run_compare(capture, out=None, cameras=None, frame=None, lights=None, maps=None, samples=32, ...)`
builds the capture in Blender (cameras with exact intrinsics and pose, the mesh: import_capture's
`build_scene`), adds each LED bar of lights.json as a rectangular area light of the bar's size and
pose, gives the mesh the Principled material made from the maps (synth_render's mapping), renders
each requested camera for one frame, composes the polarized image exactly as the synthetic photos
are composed (synth.compose), and writes into `out` (default CAPTURE/renders, replaced atomically):

    <frame>/<camera>.exr            the render (RGBA float32, photo units; A = mesh coverage)
    <frame>/<camera>_compare.png    photo | render | signed error (render - photo)
    compare.json                    per frame and camera: RMSE, relative errors, times, settings

Render route (the one of the synthetic captures, docs/synthetic-captures.md): per camera a
diffuse-only and a specular-only render with one light group per set of bars always lit together
(the capture's frames define these sets: a pair of the synthetic rig is one), then per pixel the
polarization factors of each group (1 - s0 on the diffuse, polarized over unpolarized Fresnel on
the specular, the leak through a crossed analyzer) from the Position and Normal passes.

Light units (lights.json, design.md): a point's intensity is radiant intensity along the bar normal
with a cosine fall-off, so a bar of area w h emitting uniformly has radiance
L = (sum of its points' intensities) / (w h) and Blender power P = pi w h L
(synth_render.area_light; tests/test_cycles_units.py measures that Cycles then emits L). Bars whose
points are the cell centres of a grid on the rectangle (Rectangle.sample_points) and whose
intensities differ are split into one area light per cell, so the render keeps the fitted
variation along the bar; otherwise one uniform area light per bar.

This module is the Blender half (the scene, the lights, the renders); the core's
`facelight_addon.synth.compare` holds the rest (inputs, composition, scores, the records), and
`lights.emitters` the bars' area lights. docs/compare.md describes the outputs, the tone mapping
and the error images.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path
from typing import Callable

import bpy
import numpy as np

from . import synth_render as sr
from .cameras import apply_render_settings
from .core import import_names, module
from .import_capture import build_scene

atomic_dir, write_json_atomic = import_names("base.atomic", "atomic_dir", "write_json_atomic")
FaceLightError = module("base.errors").FaceLightError
to_blender = module("geometry.camera").to_blender
CAPTURE_FILE, Capture, load_capture = import_names("io.capture", "CAPTURE_FILE", "Capture", "load_capture")
write_exr = module("io.exr").write_exr
load_obj = module("io.obj").load_obj
write_png = module("io.png").write_png
bar_emitters = module("lights.emitters").bar_emitters
Lights = module("lights.model").Lights
SPECULAR_SCALE = module("synth").SPECULAR_SCALE
Stage, step = import_names("base.progress", "Stage", "step")
compare = module("synth.compare")  # the step's pure half: inputs, composition, scores, records


# --- lights in Blender -----------------------------------------------------------------------
def add_lights(scene, capture: Capture, lights: Lights, lights_path: Path, groups: list[list[str]]):
    """Area lights for the bars of `groups` (one light group each); returns ({group name: compose
    bars}, {bar: 'uniform'|'cells'}, notes)."""
    view_layer = scene.view_layers[sr.VIEW_LAYER]
    col = bpy.data.collections.new("Compare Lights")
    scene.collection.children.link(col)
    compose_bars: dict[str, list[compare.ComposeBar]] = {}
    kinds, notes = {}, []
    for gi, names in enumerate(groups):
        gname = f"lg{gi:02d}"
        view_layer.lightgroups.add(name=gname)
        compose_bars[gname] = []
        for name in names:
            try:
                bar = lights.bar(name)
            except FaceLightError:
                raise FaceLightError(f"no bar {name!r} (the frame lights it); use lights of this capture's "
                                     f"rig", str(lights_path)) from None
            axis = capture.bar(name).polarizer_axis
            if axis not in ("width", "height"):
                raise FaceLightError(f"bars: {name} has no polarizer; compare composes linearly polarized "
                                     f"bar light only (the synthetic-capture model)", str(capture.root / CAPTURE_FILE))
            r = bar.rect
            emit, kind = bar_emitters(bar)
            kinds[name] = kind
            if not any(float(L.max()) > 0 for _, _, L, _ in emit):
                notes.append(f"bar {name} has no light (zero intensities): left out")
                continue
            for k, (w, h, L, m) in enumerate(emit):
                if float(L.max()) > 0:
                    sr.area_light(name if len(emit) == 1 else f"{name}.{k:02d}", w, h, L, m, col, gname)
            long_axis, length = (r.height_axis, r.height) if r.height >= r.width else (r.width_axis, r.width)
            compose_bars[gname].append(compare.ComposeBar(r.width_axis if axis == "width" else r.height_axis,
                                                               r.normal, r.center, long_axis, length))
    return compose_bars, kinds, notes


# --- the step --------------------------------------------------------------------------------
def run_compare(capture: Path | str, out: Path | str | None = None, cameras: list[str] | None = None,
                frame: str | None = None, lights: Path | str | None = None, maps: Path | str | None = None,
                samples: int = 32, progress: Callable[[str], None] | None = None,
                seed: int = compare.DEFAULT_SEED) -> compare.CompareRecord:
    """Render `cameras` (default: the first) for `frame` (default: the first) and compare with the
    photos; write `out` (default CAPTURE/renders) atomically. See the module docstring."""
    progress = progress or (lambda s: None)
    t_all = time.perf_counter()
    if not bpy.app.background:
        raise FaceLightError("compare resets Blender to factory settings: run it headless "
                             "(python -m facelight_addon compare, or blender --background)")
    samples = int(samples)
    if samples < 1:
        raise FaceLightError(f"samples must be at least 1 (got {samples})")
    cap = load_capture(capture)
    out = Path(out) if out is not None else cap.root / "renders"
    if not cap.cameras or not cap.frames:
        raise FaceLightError("the capture has no cameras or no frames: nothing to compare",
                             str(cap.root / CAPTURE_FILE))
    cams = [cap.camera(n) for n in cameras] if cameras else [cap.cameras[0]]
    fr = cap.frame(frame) if frame else cap.frames[0]
    for c in cams:  # bad input first, before Blender is touched
        if c.name not in fr.images:
            compare.read_photo(cap, fr, c)
    lights_obj, lights_source, lights_path = compare.choose_lights(cap, lights)
    map_paths, maps_source, maps_where = compare.choose_maps(cap, maps)
    maps_arr = compare.load_maps(map_paths)
    params = compare.material_params(cap, maps_where if maps_source != "ground_truth" else cap.root, maps_source)
    spec_max = float(maps_arr.specular.max()) if maps_arr.specular.size else 0.0
    specular_scale = max(SPECULAR_SCALE, float(np.ceil(spec_max)))
    params["specular_scale"] = specular_scale
    notes = []
    if any(c.has_distortion for c in cams):
        notes.append("cameras with lens distortion: Cycles renders the ideal pinhole image, so the photo "
                     "and the render differ away from the image centre")
    maps_path = compare.rel_path(maps_where, cap.root) if maps_source != "ground_truth" else "ground_truth.maps"
    record = compare.CompareRecord(str(cap.root), str(out), fr.name, samples, int(seed), lights_source,
                                   compare.rel_path(lights_path, cap.root), maps_source, maps_path, params, notes=notes)

    t0 = time.perf_counter()
    progress(step(Stage.SCENE, f"compare: building the scene ({cap.name}, frame {fr.name}, lights {lights_source}, "
                  f"maps {maps_source})", frame=fr.name))
    scene = sr.reset_scene()
    sr.deterministic_cycles(scene, samples, int(seed), *params["bounces"])
    mesh = load_obj(cap.path(cap.mesh))
    built = build_scene(scene, cap, mesh, load_photos=False)
    mat_d, mat_s = sr.maps_materials(maps_arr.diffuse, maps_arr.specular, maps_arr.normal_tangent,
                                     params["roughness"], params["ior"], specular_scale, prefix="maps",
                                     name="compare")
    head = built.mesh
    head.data.materials.clear()
    head.data.materials.append(mat_d)
    groups = compare.light_groups(cap, fr.bars_on(cap.bars))
    compose_bars, kinds, light_notes = add_lights(scene, cap, lights_obj, lights_path, groups)
    record.notes += light_notes
    if "cells" in kinds.values():
        record.notes.append(f"{sum(k == 'cells' for k in kinds.values())} bars with varying point intensities "
                            f"rendered as one area light per cell")
    view_layer = scene.view_layers[sr.VIEW_LAYER]
    record.seconds["scene"] = round(time.perf_counter() - t0, 3)

    written: dict[tuple[str, str], dict] = {}
    with atomic_dir(out) as tmp:
        raw = tmp / ".raw"
        for cam in cams:
            times = {}
            obj = built.cameras[cam.name]
            scene.camera = obj
            apply_render_settings(scene, to_blender(cam))
            paths = {}
            for kind, mat in (("diffuse", mat_d), ("specular", mat_s)):
                head.data.materials[0] = mat
                sr.set_passes(view_layer, geometry=(kind == "specular"))
                view_layer.use_pass_uv = kind == "specular" and maps_arr.mask is not None
                progress(step(Stage.RENDER_DIFFUSE if kind == "diffuse" else Stage.RENDER_SPECULAR,
                              f"compare: render {cam.name} {kind} ({cam.width}x{cam.height}, {samples} spp)",
                              camera=cam.name, width=cam.width, height=cam.height, samples=int(samples)))
                t1 = time.perf_counter()
                paths[kind] = sr.render_to(scene, raw / f"{cam.name}_{kind}.exr", quiet=True)
                times[f"render_{kind}"] = round(time.perf_counter() - t1, 3)
            t1 = time.perf_counter()
            render, alpha, uv = compare.compose_renders(cam, paths, compose_bars, params, maps_arr.mask is not None,
                                                        sr.VIEW_LAYER)
            for p in paths.values():
                Path(p).unlink(missing_ok=True)
            times["compose"] = round(time.perf_counter() - t1, 3)
            t1 = time.perf_counter()
            photo = compare.read_photo(cap, fr, cam)
            if photo.shape[:2] != render.shape[:2]:
                raise FaceLightError(f"photo is {photo.shape[1]}x{photo.shape[0]}, camera {cam.name} renders "
                                     f"{render.shape[1]}x{render.shape[0]}", str(cap.path(fr.images[cam.name])))
            face = alpha >= compare.COVERAGE_MIN
            if maps_arr.mask is not None:
                face &= compare.mask_at(maps_arr.mask, uv / np.maximum(alpha, 1e-6)[..., None]) > 0.5
            rel_exr = f"{fr.name}/{cam.name}.exr"
            rel_png = f"{fr.name}/{cam.name}_compare.png"
            write_exr(tmp / rel_exr, np.concatenate([render, alpha[..., None]], axis=-1).astype(np.float32))
            panels, exposure, scale = compare.compare_panels(photo, render, face)
            write_png(tmp / rel_png, panels)
            times["write"] = round(time.perf_counter() - t1, 3)
            times["total"] = round(sum(times.values()), 3)
            m = compare.error_metrics(photo, render, face)
            res = compare.CameraResult(fr.name, cam.name, cam.cross_polarized, cam.width, cam.height,
                                       exposure=exposure, error_scale=scale, render=rel_exr, compare_png=rel_png,
                                       seconds=times, settings=compare.record_settings(record), **m)
            record.cameras.append(res)
            written[(fr.name, cam.name)] = res.to_dict()
            progress(step(Stage.COMPOSE, f"compare: {cam.name}: RMSE {100 * res.rmse_rel:.1f} % of the photo mean, "
                          f"bias {100 * res.bias_rel:+.1f} % ({times['total']:.1f} s)", camera=cam.name,
                          rmse_pct=100 * res.rmse_rel, bias_pct=100 * res.bias_rel, result=True))
        shutil.rmtree(raw, ignore_errors=True)
        results = compare.carry_over(out, tmp, written) + list(written.values())
        write_json_atomic(tmp / "compare.json", {"version": compare.COMPARE_VERSION, "capture": str(cap.root),
                                                 "results": results})
    record.seconds["total"] = round(time.perf_counter() - t_all, 3)
    return record


__all__ = ["run_compare", "add_lights"]
