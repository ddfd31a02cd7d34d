"""The appearance fit in Blender: the options and results (`scene.facelight_fit`, props.py), the fit
itself (`facelight.fit_appearance`) and loading an existing maps folder onto the face mesh
(`facelight.load_maps`).

Thin: the fit is one call of the core's `fit.run_fit` in a worker thread that never touches bpy
(`worker.JobOperator`); a modal timer (0.1 s) drains its queue on the main thread (progress in the
panel, the status bar and the window's progress cursor); Esc (or Cancel Fit) asks the core to stop,
which leaves the output folder exactly as it was (the core writes it atomically), so the earlier
maps and material stay. In background mode, or called from a script (EXEC), it runs to completion
in execute().
The result becomes images and a material through `blender_render.fit_material`.
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path

import bpy
from bpy.props import StringProperty

from ..blender_render import fit_material
from ..blender_render.core import module
from ..facelight_addon.base.errors import FaceLightError
from . import status, worker
from .progress import FitProgress
from .props import MODELS

LIGHTS_DEFAULT = "lights.json"
MAPS_DEFAULT = "maps"

#: model -> the core's reason for refusing it whatever the capture, or None (FitOptions.check, cached).
REFUSED: dict[str, str | None] = {}


# --- helpers ----------------------------------------------------------------------------------------
def holdout_frames(state) -> list[str]:
    return [n for n in (x.strip() for x in state.holdout.replace(";", ",").split(",")) if n]


def _resolve(path: str, capture: str, default: str) -> Path:
    return Path(bpy.path.abspath(path)) if path else Path(capture) / default


def lights_file(state, capture: str) -> Path:
    return _resolve(state.lights_path, capture, LIGHTS_DEFAULT)


def output_folder(state, capture: str) -> Path:
    return _resolve(state.out_dir, capture, MAPS_DEFAULT)


def maps_folder(state, capture: str) -> Path:
    return Path(bpy.path.abspath(state.maps_dir)) if state.maps_dir else output_folder(state, capture)


def final_error(report: dict) -> tuple[float | None, str]:
    """(value, what it is) of a fit.json: the re-render error over the fitted frames
    ("fit_rel_rmse", relative RMSE), else the last iteration's cost."""
    if not isinstance(report, dict):
        return None, ""
    fe = report.get("fit_rel_rmse")
    if isinstance(fe, (int, float)):
        return float(fe), "relative RMSE (fitted frames)"
    its = report.get("iterations") or []
    last = its[-1] if its else None
    if isinstance(last, dict):
        for key in ("rmse", "cost", "residual"):
            if isinstance(last.get(key), (int, float)):
                return float(last[key]), f"last iteration {key}"
    return None, ""


def results_from_report(state, report: dict | None) -> None:
    """Per-stage times, final error, model, resolution and memory of a fit.json into the state."""
    state.stages.clear()
    state.total_seconds, state.final_error, state.error_label = 0.0, 0.0, ""
    state.fitted_model, state.fitted_resolution, state.peak_memory_mb = "", 0, 0.0
    state.fitted_roughness = ""
    if not report:
        return
    for st in report.get("stages") or []:
        if isinstance(st, dict) and "name" in st:
            item = state.stages.add()
            item.name = str(st["name"])
            item.seconds = float(st.get("seconds") or 0.0)
            for key, value in st.items():  # the parts of a stage (e.g. a level: bake, shadows, solve)
                if key not in ("name", "seconds", "total") and isinstance(value, (int, float)):
                    part = state.stages.add()
                    part.name, part.seconds, part.depth = str(key), float(value), 1
    total = report.get("total_seconds")
    state.total_seconds = (float(total) if isinstance(total, (int, float))
                           else sum(s.seconds for s in state.stages if s.depth == 0))
    holdout = report.get("holdout_rel_rmse")
    state.holdout_error = float(holdout) if isinstance(holdout, (int, float)) else -1.0
    value, label = final_error(report)
    if value is not None:
        state.final_error, state.error_label = value, label
    state.fitted_model = str(report.get("model") or "")
    with contextlib.suppress(TypeError, ValueError):
        state.fitted_resolution = int(report.get("resolution") or 0)
    with contextlib.suppress(TypeError, ValueError):
        state.peak_memory_mb = float(report.get("peak_memory_bytes") or 0) / 2**20
    state.fitted_roughness = roughness_text(report)


def record_fit(state, report: dict | None, folder, mtime: float = 0.0) -> None:
    """Keep a fit.json's errors as the last fit of its model (the per-model table), unless a newer
    fit of that model is already recorded."""
    if not isinstance(report, dict) or not report.get("model"):
        return
    model = str(report["model"])
    item = next((r for r in state.records if r.name == model), None)
    if item is not None and mtime and item.mtime > mtime:
        return
    if item is None:
        item = state.records.add()
        item.name = model
        order = [m for m, _, _ in MODELS]
        items = sorted(state.records, key=lambda r: order.index(r.name) if r.name in order else len(order))
        state.records.move(len(state.records) - 1, items.index(item))
    with contextlib.suppress(TypeError, ValueError):
        item.resolution = int(report.get("resolution") or 0)
    for key, attr in (("fit_rel_rmse", "fit_error"), ("holdout_rel_rmse", "holdout_error")):
        value = report.get(key)
        setattr(item, attr, float(value) if isinstance(value, (int, float)) else -1.0)
    frames = report.get("frames") if isinstance(report.get("frames"), dict) else {}  # name -> {"fit": bool, ...}
    item.holdout_frames = ", ".join(str(n) for n, f in frames.items() if isinstance(f, dict) and f.get("fit") is False)
    item.folder = str(folder)
    item.mtime = float(mtime)


def read_fit_report(folder: Path) -> tuple[dict | None, float]:
    """(fit.json of a maps folder, its modification time), (None, 0) when there is none or it is unreadable."""
    f = Path(folder) / "fit.json"
    try:
        return json.loads(f.read_text(encoding="utf-8")), f.stat().st_mtime
    except (OSError, ValueError):
        return None, 0.0


def scan_fit_reports(state, root: Path, maps: Path) -> int:
    """The fits found next to a capture (`root/*/fit.json`) into the per-model table, and the
    capture's own maps folder's fit.json into the result box when it shows nothing yet. Returns
    how many fit.json were read."""
    n = 0
    for f in sorted(Path(root).glob("*/fit.json"), key=lambda f: f.stat().st_mtime):
        report, mtime = read_fit_report(f.parent)
        if report is not None:
            record_fit(state, report, f.parent, mtime)
            n += 1
    if not (state.fitted_model or state.loaded_maps):
        report, _ = read_fit_report(maps)
        if report is not None:
            results_from_report(state, report)
    return n


def roughness_text(report: dict) -> str:
    """fit.json's roughness in words ("0.4521 +- 0.0031 (estimated)", "0.45 (fixed)", "" if none)."""
    r = report.get("roughness") if isinstance(report, dict) else None
    if isinstance(r, dict) and isinstance(r.get("value"), (int, float)):
        if r.get("estimated"):
            sig = r.get("sigma")
            return f"{r['value']:.4f}" + (f" +- {sig:.2g}" if isinstance(sig, (int, float)) else "") + " (estimated)"
        return f"{r['value']:g} (fixed)"
    value = (report.get("model_params") or {}).get("roughness") if isinstance(report, dict) else None
    return f"{value:g}" if isinstance(value, (int, float)) else ""


def redraw(context=None) -> None:
    wm = bpy.context.window_manager if context is None else context.window_manager
    for win in getattr(wm, "windows", ()):
        for area in win.screen.areas:
            if area.type == "VIEW_3D":
                area.tag_redraw()


def apply_maps(context, folder: Path) -> fit_material.MapsMaterial:
    """Build the material from a maps folder on the capture's face mesh, and fill the state.
    Raises FaceLightError (scene unchanged)."""
    scene = context.scene
    props, state = scene.facelight, scene.facelight_fit
    obj = fit_material.face_mesh(scene, props.capture_path)
    built = fit_material.build_maps_material(obj, folder)
    results_from_report(state, built.report)
    record_fit(state, built.report, Path(folder).resolve(), read_fit_report(folder)[1])
    state.loaded_maps = str(Path(folder).resolve())
    state.material_summary = built.summary(sep="\n")
    status.refresh(scene)
    redraw(context)
    return built


# --- the fit ------------------------------------------------------------------------------------------
def fit_core():
    """The core's appearance fit (scipy, numba): imported on first use, never at registration; a build
    without it raises FaceLightError "the appearance fit is not available in this build (...)"."""
    return module("appearance.fit", "the appearance fit")


class _Job(worker.Job):
    """One run_fit in a worker thread (the core checks `cancel` and stops, leaving the output folder
    as it was)."""

    thread_name = "FaceLight fit"

    def __init__(self, capture: str, lights: Path, options, out: Path, echo: bool = False):
        self.capture, self.lights, self.options, self.out = capture, lights, options, out
        self.reader = FitProgress(fit_core().levels_for(options.resolution, options.coarse_to_fine))
        super().__init__(echo)

    def progress(self, fraction: float, message) -> None:  # called by the core (a Step), worker thread
        self.post(self.reader.update(fraction, message))

    def describe(self, progress) -> str:
        return progress.line()

    def work(self) -> tuple:  # worker thread: no bpy here
        fit = fit_core()
        try:
            return (fit.run_fit(self.capture, self.lights, self.options, self.out, progress=self.progress,
                                cancel=self.cancel.is_set),)
        except fit.FitCancelled:
            raise worker.Cancelled() from None


def make_options(model: str, resolution: int, sss: bool, separation_fresnel: str = "p", roughness=None,
                 holdout=(), indirect_rays=None, indirect_threshold=None):
    """The core's FitOptions, checked; `roughness` None estimates it, a number fixes it; `holdout`:
    frame names only scored; the full model's rays and openness threshold (None: the core's
    defaults); raises FaceLightError (also when the build has no fit)."""
    FitOptions = fit_core().FitOptions
    extra = {k: v for k, v in (("indirect_rays", None if indirect_rays is None else int(indirect_rays)),
                               ("indirect_threshold", None if indirect_threshold is None else float(indirect_threshold)))
             if v is not None}
    try:
        opts = FitOptions(model=model, resolution=int(resolution), sss=bool(sss),
                          separation_fresnel=str(separation_fresnel),
                          roughness=None if roughness is None else float(roughness), holdout=list(holdout), **extra)
    except (TypeError, ValueError) as err:
        raise FaceLightError(str(err).splitlines()[0] if str(err) else type(err).__name__) from None
    check = getattr(opts, "check", None)
    if check is not None:
        check()
    return opts


def model_refusal(model: str) -> str | None:
    """The core's reason for refusing a model whatever the capture (None: accepted), cached."""
    if model not in REFUSED:
        try:
            make_options(model, 512, True)
            REFUSED[model] = None
        except FaceLightError as err:
            REFUSED[model] = _one_line(err)
    return REFUSED[model]


def why_not_fit(scene) -> str | None:
    """Why Fit Appearance cannot run with the panel's settings (None: it can): the model refused by the
    core, no lights file, held-out frames the capture does not have or every frame held out."""
    state, capture = scene.facelight_fit, scene.facelight.capture_path
    why = model_refusal(state.model)
    if why:
        return f"Model '{state.model}' is refused: {why}"
    why = status.why_no_lights_file(lights_file(state, capture))
    if why:
        return why
    held, names = holdout_frames(state), status.frame_names(capture)
    unknown = [n for n in held if names and n not in names]
    if unknown:
        return f"Hold Out names no frame {unknown[0]!r} (the capture has {', '.join(names)})"
    if names and set(names) <= set(held):
        return "Every frame is held out: leave at least one to fit"
    return None


#: The running fit, and the cancelled ones still stopping (the core stops at its next cancel check).
JOBS = worker.Jobs(on_reap=redraw)
_one_line = worker.one_line


class FACELIGHT_OT_fit_appearance(worker.JobOperator, bpy.types.Operator):
    """Fit diffuse albedo, specular intensity and normal maps to the capture's photos under the
    calibrated lights, write the maps folder and build the material on the face mesh.
    Runs in the background; Esc cancels and keeps the earlier maps"""

    bl_idname = "facelight.fit_appearance"
    bl_label = "Fit Appearance"
    bl_options = {"REGISTER"}

    jobs, state_name, noun, status_prefix = JOBS, "facelight_fit", "fit", "FaceLight fit"
    cancelled_text = "cancelled: earlier maps kept"
    cancelled_report = "Fit cancelled; the earlier maps folder and material are unchanged"
    one_line_errors = True
    redraw = staticmethod(redraw)

    @classmethod
    def poll(cls, context):
        return cls.poll_inputs(context, status.why_no_capture, lambda c: why_not_fit(c.scene))

    def make_job(self, context, echo: bool):
        scene = context.scene
        state, capture = scene.facelight_fit, scene.facelight.capture_path
        lights = lights_file(state, capture)
        if not lights.is_file():
            self.report({"ERROR"}, f"No lights file at {lights}: reconstruct the lights first (Lights panel) "
                                   "or pick a lights.json")
            return None
        out = output_folder(state, capture)
        try:
            opts = make_options(state.model, int(state.resolution), state.sss, state.separation_fresnel,
                                None if state.estimate_roughness else state.roughness, holdout_frames(state),
                                state.indirect_rays, state.indirect_threshold)
        except FaceLightError as err:
            self.report({"ERROR"}, f"Fit refused: {_one_line(err)}")
            return None
        return _Job(capture, lights, opts, out, echo=echo)

    def start_text(self, job) -> str:
        return job.reader.start().text

    def on_progress(self, state, job, progress) -> None:
        state.progress, state.progress_text = progress.fraction, progress.text

    def finish(self, context, job, result) -> set:
        state = context.scene.facelight_fit
        elapsed = job.elapsed
        report = getattr(result, "report", None) or {}
        out = Path(getattr(result, "out_dir", job.out))
        state.progress, state.progress_text = 1.0, f"done in {elapsed:.1f} s"
        if state.apply_material:
            try:
                built = apply_maps(context, out)
            except FaceLightError as err:
                results_from_report(state, report)
                record_fit(state, report, Path(out).resolve(), read_fit_report(out)[1])
                status.refresh(context.scene)
                self.report({"WARNING"}, f"Maps written to {out}, but the material could not be built: "
                                         f"{_one_line(err)}")
                return {"FINISHED"}
            material = f"; material '{built.material.name}' ({built.seconds['total']:.2f} s)"
        else:
            results_from_report(state, report)
            record_fit(state, report, Path(out).resolve(), read_fit_report(out)[1])
            status.refresh(context.scene)
            material = ""
        err = f", {state.error_label} {state.final_error:.4g}" if state.error_label else ""
        if state.holdout_error >= 0:
            err += f", held-out error {state.holdout_error:.4g}"
        self.report({"INFO"}, f"Fitted {state.fitted_model or job.options.model} at {state.fitted_resolution or '?'}"
                              f" in {elapsed:.1f} s{err}: {out}{material}")
        return {"FINISHED"}


class FACELIGHT_OT_cancel_fit(bpy.types.Operator):
    """Stop the running fit (like Esc): the earlier maps folder and material stay as they were"""

    bl_idname = "facelight.cancel_fit"
    bl_label = "Cancel Fit"
    bl_options = {"REGISTER"}

    @classmethod
    def poll(cls, context):
        if JOBS.active is None:
            cls.poll_message_set("No fit is running")
            return False
        return True

    def execute(self, context):
        job = JOBS.active
        if job is not None:
            job.cancel.set()  # the modal operator sees it at its next timer tick
        return {"FINISHED"}


class FACELIGHT_OT_load_maps(bpy.types.Operator):
    """Build the material on the face mesh from an existing maps folder (diffuse.exr, specular.exr,
    normal_tangent.exr, mask.exr; e.g. a capture's gt/ folder), without fitting"""

    bl_idname = "facelight.load_maps"
    bl_label = "Load Maps"
    bl_options = {"REGISTER", "UNDO"}

    directory: StringProperty(name="Maps Folder", subtype="DIR_PATH", options={"SKIP_SAVE"},
                              description="Maps folder (empty: the panel's Maps folder, else the fit's output)")

    @classmethod
    def poll(cls, context):
        scene = context.scene
        if scene is None:
            return False
        obj = fit_material.face_mesh(scene, scene.facelight.capture_path) if scene.facelight.capture_path else None
        if obj is None:
            active = context.active_object
            if active is None or active.type != "MESH":
                cls.poll_message_set("Import a capture (or select a mesh with a UV map) first")
                return False
        if context.mode != "OBJECT":
            cls.poll_message_set("Switch to Object Mode to load maps")
            return False
        return True

    @classmethod
    def description(cls, context, properties):
        """The tooltip: why the panel's Load Maps is greyed out when its folder has no maps."""
        scene = getattr(context, "scene", None)
        if scene is not None and not properties.directory and (scene.facelight.capture_path or
                                                                 scene.facelight_fit.maps_dir):
            why = status.why_no_maps(maps_folder(scene.facelight_fit, scene.facelight.capture_path))
            if why:
                return why
        return " ".join(cls.__doc__.split())

    def execute(self, context):
        scene = context.scene
        state, capture = scene.facelight_fit, scene.facelight.capture_path
        if self.directory:
            folder = Path(bpy.path.abspath(self.directory))
        elif capture or state.maps_dir:
            folder = maps_folder(state, capture)
        else:
            self.report({"ERROR"}, "No maps folder given")
            return {"CANCELLED"}
        try:
            built = apply_maps(context, folder)
        except FaceLightError as err:
            self.report({"ERROR"}, f"Maps not loaded: {_one_line(err)}")
            return {"CANCELLED"}
        self.report({"INFO"}, f"{built.summary()} from {folder} in {built.seconds['total']:.2f} s")
        return {"FINISHED"}


classes = (FACELIGHT_OT_fit_appearance, FACELIGHT_OT_cancel_fit, FACELIGHT_OT_load_maps)
