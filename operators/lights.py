"""The lights step in Blender: the annotation state (`scene.facelight_lights`, props.py), corner
detection, saving and loading the capture's annotations file, and reconstructing the LED bars as
lights.

Thin: each operator converts between the scene state and the core's documents and calls one
core function (`lights.detect.detect_corners`, `annotation_file.save_annotations`,
`calibrate.run_calibrate`) or one blender_render function (`lights_scene.build_lights`). The
state remembers the file it was loaded from (`base`), so a save merges the state's changes into
the file and never drops what the state does not hold. The reconstruction runs in a worker thread that never
touches bpy (`worker.JobOperator`): a modal timer drains its queue on the main thread (progress in
the status bar and the panel, Esc cancels and keeps the earlier lights). In background mode it runs
in execute().
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from pathlib import Path

import bpy
from bpy.props import IntProperty, StringProperty

from ..blender_render import annotation_overlay as overlay
from ..blender_render import images as photos
from ..blender_render import lights_scene
from ..facelight_addon.base import atomic
from ..facelight_addon.base.errors import FaceLightError
from ..facelight_addon.io import annotation_file
from ..facelight_addon.io.capture import CAPTURE_FILE, load_capture, validate_annotations
from . import status, worker
from .progress import CalibrateProgress
from .status import DEFAULT_ANNOTATIONS, annotations_target, capture_info

#: The reconstruction's lights.json is written here first, and moved over lights.json on success.
PENDING_LIGHTS = ".lights.reconstructing.json"


def redraw_editors(context=None) -> None:
    wm = bpy.context.window_manager if context is None else context.window_manager
    for win in getattr(wm, "windows", ()):
        for area in win.screen.areas:
            if area.type in ("IMAGE_EDITOR", "VIEW_3D"):
                area.tag_redraw()


# --- helpers ----------------------------------------------------------------------------------------
def _capture_or_poll(cls, context) -> bool:
    if context.scene is None or not context.scene.facelight.capture_path:
        cls.poll_message_set("Import a capture first")
        return False
    return True


def state_base(state, target: Path) -> dict | None:
    """The document the state's changes are relative to (None: none, or another file's)."""
    if not state.base or state.base_file != str(target):
        return None
    try:
        return json.loads(state.base)
    except ValueError:
        return None


def load_into_state(state, doc: dict, target: Path, source: str = "file") -> int:
    """Replace the state by a file's document, which becomes the base of the next save."""
    n = overlay.document_to_state(state, doc, source)
    state.base, state.base_file = json.dumps(doc), str(target)
    state.dirty = False
    return n


def save_state(state, capture_path: str) -> tuple[annotation_file.AnnotationsSave, int, bool]:
    """Merge the state's changes into the capture's annotations file (annotation_file: nothing
    the state did not change is dropped; the previous file becomes annotations.json.bak; atomic,
    validated first). The state then holds the file's document, plus the incomplete quads, which
    the file keeps at their previous corners. Returns (the save, incomplete quads, named by
    capture.json). Raises FaceLightError and leaves the file as it was."""
    info = capture_info(capture_path)
    edited, partial = overlay.state_to_document(state)
    keep = overlay.incomplete_quads(state)
    target, named = annotations_target(capture_path)
    saved = annotation_file.save_annotations(target, edited, state_base(state, target), info["cameras"],
                                             set(info["bars"]), keep=keep, label=str(target))
    overlay.sync_state(state, saved.document, keep)
    state.base, state.base_file = json.dumps(saved.document), str(target)
    state.dirty = False
    return saved, partial, named


def results_from_lights(state, lights, outliers=None) -> None:
    """Per-bar residuals and outlier flags (calibrate.residual_outliers), and per-stage times, into
    the panel state."""
    from ..facelight_addon.lights.calibrate import residual_outliers  # scipy and the light fit: not at registration

    cal = lights.extra.get("calibration") or {}
    flagged = {}
    for o in (outliers if outliers is not None else cal.get("outliers") or []):
        cam, bar, corner, px = (o["camera"], o["bar"], o["corner"], o["residual_px"]) if isinstance(o, dict) else o
        flagged.setdefault(bar, []).append(f"{cam} corner {corner}: {px:.2f} px")
    med, high = residual_outliers({b.name: float(b.residual_px) for b in lights.bars})
    state.bars.clear()
    for b in lights.bars:
        item = state.bars.add()
        item.name = b.name
        item.residual_px = float(b.residual_px)
        reasons = []
        if b.name in high:
            reasons.append(high[b.name])
        if b.name in flagged:
            reasons.append("outlier corners: " + "; ".join(flagged[b.name][:3]))
        item.outlier = bool(reasons)
        item.reason = ", ".join(reasons)
        item.name_source = str(b.extra.get("name_source", ""))
    state.median_residual = med
    state.timings.clear()
    for key, sec in (cal.get("timings_s") or {}).items():
        t = state.timings.add()
        t.name = key[:-2] if key.endswith("_s") else key
        t.seconds = float(sec)


def apply_lights(context, lights, lights_path: str, outlines=None, outliers=None) -> dict:
    """Build the lights in the scene (under the capture's collection) and fill the panel state."""
    scene = context.scene
    props, state = scene.facelight, scene.facelight_lights
    built = lights_scene.build_lights(scene, lights, parent=props.collection or None,
                                      point_lights=state.point_lights, capture=props.capture_path)
    results_from_lights(state, lights, outliers)
    state.lights_path = str(lights_path)
    overlay.OUTLINES.pop(props.capture_path, None)
    if outlines is not None:
        overlay.OUTLINES[props.capture_path] = outlines
    status.refresh(scene)
    redraw_editors(context)
    return built


# --- annotations: detect, save, load ----------------------------------------------------------------
class FACELIGHT_OT_detect_corners(bpy.types.Operator):
    """Detect the LED bars' corners in all mirror-sphere photos and put the quads found into the
    annotation state (annotated quads name the bars they cover and are otherwise kept; review, then
    Save Annotations). A detection that finds nothing changes nothing"""

    bl_idname = "facelight.detect_corners"
    bl_label = "Detect Corners"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return _capture_or_poll(cls, context)

    def execute(self, context):
        from ..facelight_addon.io.exr import read_exr
        from ..facelight_addon.lights.detect import detect_corners

        scene = context.scene
        path, state = scene.facelight.capture_path, scene.facelight_lights
        target, _ = annotations_target(path)
        t0 = time.perf_counter()
        fresh = not len(state.quads) and not len(state.circles)  # nothing annotated or loaded yet
        try:
            capture = load_capture(path)
            ms = capture.mirror_sphere
            if ms is None or not ms.images:
                raise FaceLightError("the capture has no mirror-sphere photos", str(Path(path) / CAPTURE_FILE))
            images = {}
            for cam, rel in ms.images.items():
                img = photos.find_photo(path, cam, photos.MIRROR_FRAME)
                images[cam] = photos.image_pixels(img)[..., :3] if img is not None else read_exr(capture.path(rel))
            # the state's annotations (or, before any, the file's) name the bars they cover, and their
            # sphere circles help where a photo shows no outline (a black synthetic sphere)
            file_doc = annotation_file.read_annotations(target) if fresh else None
            given = file_doc if fresh else overlay.state_to_document(state)[0]
            hint = annotation_file.circles(given) or None
            result = detect_corners(images, capture.cameras, ms.radius, [b.name for b in capture.bars],
                                    bar_sizes=[(b.width, b.height) for b in capture.bars], sphere_hint=hint,
                                    annotations=given if annotation_file.quads(given) else None)
        except FaceLightError as err:
            self.report({"ERROR"}, f"Corner detection failed: {err}")
            return {"CANCELLED"}
        found = annotation_file.detected_quads(result)
        seconds = time.perf_counter() - t0
        if not found:  # say so, and change nothing: not the state, not the file
            self.report({"WARNING"}, f"Detection found no bars in {len(images)} mirror photos: "
                                     f"{annotation_file.rejections(result)}; annotations unchanged")
            return {"CANCELLED"}
        if fresh and file_doc is not None:  # the file's quads stay as they are, as the file's
            load_into_state(state, file_doc, target)
        for (cam, bar), corners in found.items():
            item = overlay.ensure_quad(state.quads, cam, bar)
            overlay.set_quad_corners(item, corners)
            item.source = "detected"
        for cam, circle in annotation_file.outline_circles(result).items():
            overlay.set_circle(state, cam, circle)
        state.dirty = True
        bars = sorted({bar for _, bar in found})
        others = sum(1 for q in state.quads if q.source != "detected")
        state.annotations_source = f"detected: {len(found)} quads" + (f", {others} others kept" if others else "")
        sources: dict = {}
        for bar in result.bars:
            if bar.name in bars:
                sources[bar.naming] = sources.get(bar.naming, 0) + 1
        views = len({cam for cam, _ in found})
        text = ", ".join(f"{k} {v}" for k, v in sorted(sources.items()))
        self.report({"INFO"}, f"Detected {len(found)} quads of {len(bars)} bars in {views} of {len(images)} mirror "
                              f"photos in {seconds:.1f} s (names: {text})"
                              + (f"; {others} other quads kept as they were" if others else "")
                              + "; review, then Save Annotations")
        unnamed = sum(1 for b in result.bars if not b.name and len(b.corners) > 0)
        if unnamed:
            self.report({"WARNING"}, f"{unnamed} reflections could not be named (left out): annotate one view of "
                                     "them by hand and detect again")
        redraw_editors(context)
        return {"FINISHED"}


class FACELIGHT_OT_save_annotations(bpy.types.Operator):
    """Save the changed quads into the capture's annotations file: a merge that keeps everything
    else in it (sphere circles, other cameras and bars); the previous file becomes
    annotations.json.bak (validated first, atomic)"""

    bl_idname = "facelight.save_annotations"
    bl_label = "Save Annotations"
    bl_options = {"REGISTER"}

    @classmethod
    def poll(cls, context):
        return _capture_or_poll(cls, context)

    def execute(self, context):
        scene = context.scene
        state, path = scene.facelight_lights, scene.facelight.capture_path
        try:
            saved, partial, named = save_state(state, path)
        except (FaceLightError, OSError) as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        rel = os.path.relpath(saved.path, path)
        state.annotations_source = f"saved: {rel}" if saved.written else f"from {rel}"
        for w in saved.warnings[:5]:
            self.report({"WARNING"}, str(w))
        if partial:
            self.report({"WARNING"}, f"{partial} incomplete quads (fewer than 4 corners) were not saved: the file "
                                     "keeps their previous corners, if it had any")
        if named:
            scene.facelight.has_annotations = True
            self.report({"INFO"}, f"Saved {saved.summary()}" if saved.written else saved.summary())
        else:
            self.report({"WARNING"}, f"The capture names no annotations file: wrote {saved.n_quads} quads to {rel}. "
                                     f'Add "annotations": "{DEFAULT_ANNOTATIONS}" to mirror_sphere in capture.json '
                                     "so that calibration reads it")
        return {"FINISHED"}


class FACELIGHT_OT_load_annotations(bpy.types.Operator):
    """Load the capture's annotations file into the annotation state (replaces the current quads)"""

    bl_idname = "facelight.load_annotations"
    bl_label = "Load Annotations"
    bl_options = {"REGISTER", "UNDO"}

    filepath: StringProperty(name="File", subtype="FILE_PATH",
                             description="Annotations file (empty: the capture's own)")

    @classmethod
    def poll(cls, context):
        return _capture_or_poll(cls, context)

    def execute(self, context):
        scene = context.scene
        state, path = scene.facelight_lights, scene.facelight.capture_path
        target = Path(bpy.path.abspath(self.filepath)) if self.filepath else annotations_target(path)[0]
        if not target.is_file():
            self.report({"ERROR"}, f"No annotations file at {target}")
            return {"CANCELLED"}
        info = capture_info(path)
        problems = validate_annotations(target, info["cameras"], set(info["bars"]))
        errors = [p for p in problems if p.severity == "error"]
        if errors:
            self.report({"ERROR"}, f"Annotations refused: {len(errors)} problems in {target}")
            for p in errors[:8]:
                self.report({"ERROR"}, str(p))
            return {"CANCELLED"}
        for p in problems[:5]:
            self.report({"WARNING"}, str(p))
        doc = json.loads(target.read_text(encoding="utf-8"))
        n = load_into_state(state, doc, target)
        with contextlib.suppress(ValueError):
            state.annotations_source = f"from {os.path.relpath(target, path)}"
        cams = len(doc.get("corners") or {})
        self.report({"INFO"}, f"Loaded {n} quads in {cams} cameras from {target}")
        redraw_editors(context)
        return {"FINISHED"}


# --- reconstruction -----------------------------------------------------------------------------------
class _Job(worker.Job):
    """A calibration in a worker thread (it stops at calibrate's next progress report once
    cancelled, and removes the lights.json it was writing)."""

    thread_name = "FaceLight calibrate"

    def __init__(self, capture_path: str, options, out: Path, echo: bool = False):
        self.capture_path, self.options, self.out = capture_path, options, out
        self.reader = CalibrateProgress(options)
        super().__init__(echo)

    def progress(self, msg: str) -> None:
        if self.cancel.is_set():
            raise worker.Cancelled()
        self.post(self.reader.update(msg))

    def describe(self, progress) -> str:
        return progress.line()

    def work(self) -> tuple:  # worker thread: no bpy here
        from ..facelight_addon.lights.calibrate import run_calibrate

        try:
            record = run_calibrate(self.capture_path, out=self.out, options=self.options, progress=self.progress)
            if self.cancel.is_set():
                raise worker.Cancelled()
            self.post(self.reader.overlay())
            return record, overlay.compute_outlines(load_capture(self.capture_path), record.lights)
        finally:
            if self.cancel.is_set():
                self.stopped()

    def stopped(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.out)


#: The running reconstruction, and the cancelled ones still stopping (at calibrate's next stage).
JOBS = worker.Jobs()


class FACELIGHT_OT_reconstruct_lights(worker.JobOperator, bpy.types.Operator):
    """Reconstruct the LED bars from the annotated corners (saved first if changed): bar rectangles,
    point-light intensities, lights.json, and an area light per bar in "FaceLight Lights".
    Runs in the background; Esc cancels and keeps the earlier lights"""

    bl_idname = "facelight.reconstruct_lights"
    bl_label = "Reconstruct Lights"
    bl_options = {"REGISTER"}

    points_per_bar: IntProperty(name="Points per Bar", default=10, min=1, max=200)

    jobs, state_name, noun, status_prefix = JOBS, "facelight_lights", "reconstruction", "FaceLight"
    cancelled_text = "cancelled: earlier lights kept"
    cancelled_report = "Reconstruction cancelled; the earlier lights and lights.json are unchanged"
    redraw = staticmethod(redraw_editors)

    @classmethod
    def poll(cls, context):
        return cls.poll_inputs(context, status.why_no_capture, status.why_not_reconstruct)

    def make_job(self, context, echo: bool):
        """Save changed annotations, and the job's options; returns the job or None (reported)."""
        from ..facelight_addon.lights.calibrate import CalibrateOptions

        scene = context.scene
        state, path = scene.facelight_lights, scene.facelight.capture_path
        target, named = annotations_target(path)
        if not named:
            self.report({"ERROR"}, f'The capture names no annotations file: add "annotations": '
                                   f'"{DEFAULT_ANNOTATIONS}" to mirror_sphere in capture.json (Save Annotations '
                                   "writes it there), then reconstruct")
            return None
        if state.dirty and len(state.quads):
            try:  # a merge: the file's sphere circles, other cameras and bars stay
                saved, _, _ = save_state(state, path)
            except (FaceLightError, OSError) as err:
                self.report({"ERROR"}, str(err))
                return None
            if saved.written:
                state.annotations_source = f"saved: {os.path.relpath(saved.path, path)}"
                self.report({"INFO"}, f"Saved {saved.summary()} before reconstructing")
        elif not target.is_file():
            self.report({"ERROR"}, f"No annotations yet ({target} is missing): annotate or detect corners first")
            return None
        opts = CalibrateOptions(points_per_bar=self.points_per_bar, outline=state.use_outline, faces=state.use_faces)
        return _Job(path, opts, Path(path) / PENDING_LIGHTS, echo=echo)

    def start_text(self, job) -> str:
        return job.reader.start().text

    def on_progress(self, state, job, progress) -> None:
        state.progress, state.progress_text = progress.fraction, progress.text

    def finish(self, context, job, record, outlines) -> set:
        path = Path(job.capture_path)
        final = path / "lights.json"
        atomic.replace(job.out, final)  # retried on Windows while a scanner holds the new file
        built = apply_lights(context, record.lights, str(final), outlines, record.geometry.outliers)
        state = context.scene.facelight_lights
        state.summary = record.summary().replace(str(job.out), str(final))
        state.progress, state.progress_text = 1.0, f"done in {job.elapsed:.1f} s"
        for d in record.decisions:
            self.report({"INFO"}, d)
        for w in record.warnings:  # acted on (a fallback taken), but the artist must know
            self.report({"WARNING"}, w)
        flagged = [b.name for b in state.bars if b.outlier]
        self.report({"WARNING"} if flagged else {"INFO"},
                    f"{len(built['area'])} area lights in '{built['collection'].name}'"
                    + (f", {sum(map(len, built['point'].values()))} point lights" if built["point"] else "")
                    + f"; median residual {state.median_residual:.3f} px"
                    + (f"; flagged: {', '.join(flagged)}" if flagged else ""))
        return {"FINISHED"}


class FACELIGHT_OT_load_lights(bpy.types.Operator):
    """Create the lights from an existing lights.json (no reconstruction) and show its residuals"""

    bl_idname = "facelight.load_lights"
    bl_label = "Load lights.json"
    bl_options = {"REGISTER", "UNDO"}

    filepath: StringProperty(name="File", subtype="FILE_PATH", description="lights.json (empty: the capture's)")

    @classmethod
    def poll(cls, context):
        return _capture_or_poll(cls, context)

    @classmethod
    def description(cls, context, properties):
        """The tooltip: why the panel's button is greyed out when the capture has no lights.json."""
        scene = getattr(context, "scene", None)
        if scene is not None and not properties.filepath and scene.facelight.capture_path:
            why = status.why_no_lights_file(Path(scene.facelight.capture_path) / "lights.json")
            if why:
                return why
        return " ".join(cls.__doc__.split())

    def execute(self, context):
        from ..facelight_addon.lights.model import load_lights

        capture = context.scene.facelight.capture_path
        path = Path(bpy.path.abspath(self.filepath)) if self.filepath else Path(capture) / "lights.json"
        try:
            lights = load_lights(path)
        except FaceLightError as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        try:  # the overlay's reprojected rectangles, now rather than on first draw
            outlines = overlay.compute_outlines(load_capture(capture), lights)
        except FaceLightError:
            outlines = None
        built = apply_lights(context, lights, str(path), outlines)
        context.scene.facelight_lights.summary = f"{len(lights.bars)} bars from {path.name}"
        self.report({"INFO"}, f"{len(built['area'])} area lights from {path}")
        return {"FINISHED"}


classes = (FACELIGHT_OT_detect_corners, FACELIGHT_OT_save_annotations, FACELIGHT_OT_load_annotations,
           FACELIGHT_OT_reconstruct_lights, FACELIGHT_OT_load_lights)
