"""Operators of the capture step: import a capture, refresh its status, look through a camera,
show a photo. Thin: they parse properties, call blender_render, and report."""

from __future__ import annotations

import bpy
from bpy.props import BoolProperty, StringProperty
from bpy_extras.io_utils import ImportHelper

from ..blender_render import images as photos
from ..blender_render.cameras import apply_render_settings, read_camera
from ..blender_render.import_capture import import_capture
from ..facelight_addon.base.errors import FaceLightError
from ..facelight_addon.geometry.camera import to_blender
from ..facelight_addon.io.capture import CaptureInvalid, count_errors, load_capture
from ..facelight_addon.lights.model import load_lights
from . import compare as compare_ops
from . import fit as fit_ops
from . import lights as lights_ops
from . import status
from .props import show_image

#: At most this many problems become reports (the validator CLI prints them all).
MAX_REPORTED = 12


def report_problems(op: bpy.types.Operator, problems, path: str) -> None:
    """Summary first, then one ERROR (or WARNING) report per problem, capped."""
    errors = [p for p in problems if p.severity == "error"]  # in the validator's order: structural first
    warnings = [p for p in problems if p.severity != "error"]
    op.report({"ERROR"}, f"Capture refused: {count_errors(problems)} in {path}")
    shown = (errors + warnings)[:MAX_REPORTED]
    for p in shown:
        op.report({"ERROR"} if p.severity == "error" else {"WARNING"}, str(p))
    left = len(errors) + len(warnings) - len(shown)
    if left:
        op.report({"ERROR"}, f"... and {left} more: run `python -m facelight_addon validate {path}` to see all")


def store_status(props, result) -> None:
    """Copy an import's counts into `scene.facelight` (what the panel shows)."""
    c = result.capture
    props.capture_path = str(c.root)
    props.capture_name = c.name
    props.collection = result.collection
    props.n_cameras = len(c.cameras)
    props.n_polarized = result.n_polarized
    props.n_bars = len(c.bars)
    props.n_frames = len(c.frames)
    props.n_mirror_photos = result.n_mirror_photos
    props.n_photos = len(result.photos)
    props.n_vertices = len(result.mesh.data.vertices) if result.mesh else 0
    props.import_seconds = result.seconds.get("total", 0.0)
    props.status = "Imported"


def load_from_disk(context) -> tuple[list[str], list[str]]:
    """Read the imported capture's own files into the panel states: the annotations file into the
    annotation state, lights.json into the area lights, the fits' fit.json into the Appearance
    panel. Returns (what was loaded, what could not be: one line each)."""
    scene = context.scene
    files = status.capture_files(scene.facelight.capture_path)
    loaded, failed = [], []
    if files is None:
        return loaded, failed
    state = scene.facelight_lights
    if files.has_annotations:
        try:  # the Load Annotations operator itself: one loading path (validated, all or nothing)
            bpy.ops.facelight.load_annotations()
        except RuntimeError as err:
            failed.append(f"{files.rel(files.annotations)} not loaded: {_first_error(err)}")
            state.annotations_source = "- file refused (see Load)"
        else:
            loaded.append(f"{len(state.quads)} annotated quads")
    if files.has_lights:
        try:
            lights = load_lights(files.lights)
            built = lights_ops.apply_lights(context, lights, str(files.lights))
        except (FaceLightError, OSError) as err:
            failed.append(f"{status.LIGHTS_FILE} not loaded: {err}")
        else:
            state.summary = f"{len(lights.bars)} bars from {status.LIGHTS_FILE}"
            loaded.append(f"{len(built['area'])} area lights from {status.LIGHTS_FILE}")
    n = fit_ops.scan_fit_reports(scene.facelight_fit, files.root, files.maps)
    if n:
        loaded.append(f"{n} fit result{'s' * (n != 1)} (fit.json)")
    status.refresh(scene)
    return loaded, failed


def _first_error(err: Exception) -> str:
    lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
    lines = [ln[len("Error: "):] if ln.startswith("Error: ") else ln for ln in lines]
    return lines[0] if lines else type(err).__name__


def jobs_running() -> str | None:
    """The running (or still stopping) reconstruction, fit or comparison, if any: what an import must
    wait for."""
    for jobs, noun in ((lights_ops.JOBS, "reconstruction"), (fit_ops.JOBS, "fit"), (compare_ops.JOBS, "comparison")):
        if jobs.active is not None or jobs.stopping:
            return noun
    return None


class FACELIGHT_OT_import_capture(bpy.types.Operator, ImportHelper):
    """Import a FaceLight capture (its capture.json, or the capture folder itself): cameras, mesh,
    LED bars, photos, and what earlier steps left on disk (annotations, lights.json, fits).
    Replaces the capture imported before"""

    bl_idname = "facelight.import_capture"
    bl_label = "Import Capture"
    bl_options = {"REGISTER", "UNDO"}

    filename_ext = ".json"
    # Blender matches the glob against the whole path of each file (4.3), hence the leading "*";
    # folders are always listed, and Import with no file selected takes the folder itself
    filter_glob: StringProperty(default="*capture.json", options={"HIDDEN"})
    load_photos: BoolProperty(name="Load Photos", default=True,
                              description="Add the mirror-sphere and frame photos as images "
                                          "(decoded when first shown)")

    @classmethod
    def poll(cls, context):
        if context.scene is None:
            cls.poll_message_set("Needs a scene to import into")
            return False
        if context.mode != "OBJECT":
            cls.poll_message_set("Switch to Object Mode to import a capture")
            return False
        running = jobs_running()
        if running:
            cls.poll_message_set(f"A {running} is running: let it finish or cancel it (Esc) before importing")
            return False
        return True

    def invoke(self, context, event):
        if self.properties.is_property_set("filepath") and hasattr(self, "invoke_popup"):
            return self.invoke_popup(context)  # dropped on the viewport (FACELIGHT_FH_capture)
        return super().invoke(context, event)

    def draw(self, context):  # the file browser's side panel
        layout = self.layout
        layout.prop(self, "load_photos")
        props, state = context.scene.facelight, context.scene.facelight_lights
        if props.capture_path:
            col = layout.column(align=True)
            col.label(text=f"Replaces {props.capture_name}", icon="INFO")
            if state.dirty and len(state.quads):
                col.alert = True
                col.label(text="Its unsaved annotations", icon="ERROR")
                col.label(text="are dropped (Ctrl Z undoes)", icon="BLANK1")

    def execute(self, context):
        path = self.filepath
        if not path:
            self.report({"ERROR"}, "Choose a capture folder or its capture.json")
            return {"CANCELLED"}
        scene = context.scene
        previous = scene.facelight.capture_name
        try:
            result = import_capture(scene, path, load_photos=self.load_photos, replace=True)
        except CaptureInvalid as err:
            report_problems(self, err.problems, path)
            return {"CANCELLED"}
        except FaceLightError as err:
            self.report({"ERROR"}, f"Capture refused: {err}")
            return {"CANCELLED"}
        cleared = status.clear_results(scene)
        store_status(scene.facelight, result)
        loaded, failed = load_from_disk(context)
        warnings = [p for p in result.capture.problems if p.severity != "error"]
        for p in warnings[:MAX_REPORTED]:
            self.report({"WARNING"}, str(p))
        for line in failed:
            self.report({"WARNING"}, line)
        if result.removed or previous:
            what = "; ".join(r.summary() for r in result.removed) or previous
            dropped = cleared.summary()
            self.report({"WARNING"} if cleared.unsaved else {"INFO"},
                        f"Replaced the previous capture ({what})" + (f"; cleared {dropped}" if dropped else ""))
        self.report({"INFO"}, result.summary() + (f"; from disk: {', '.join(loaded)}" if loaded else ""))
        return {"FINISHED"}


class FACELIGHT_FH_capture(bpy.types.FileHandler):
    """Drop a capture.json on the 3D viewport to import it"""

    bl_idname = "FACELIGHT_FH_capture"
    bl_label = "FaceLight capture"
    bl_import_operator = "facelight.import_capture"
    bl_file_extensions = ".json"

    @classmethod
    def poll_drop(cls, context):
        return context.area is not None and context.area.type == "VIEW_3D"


class _NeedsCapture:
    """poll() for operators that work on the imported capture."""

    @classmethod
    def poll(cls, context):
        if context.scene is None or not context.scene.facelight.capture_path:
            cls.poll_message_set("Import a capture first")
            return False
        return True


class FACELIGHT_OT_refresh_status(_NeedsCapture, bpy.types.Operator):
    """Check again which files exist next to the imported capture (annotations, lights, maps)"""

    bl_idname = "facelight.refresh_status"
    bl_label = "Refresh Capture Status"
    bl_options = {"REGISTER"}

    def execute(self, context):
        props = context.scene.facelight
        try:
            load_capture(props.capture_path)
        except FaceLightError as err:
            props.status = "Capture changed on disk and is no longer valid"
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        status.refresh(context.scene)
        props.status = "Imported"
        return {"FINISHED"}


class FACELIGHT_OT_view_camera(_NeedsCapture, bpy.types.Operator):
    """Look through a capture camera: make it the scene camera, set the render resolution and
    pixel aspect to its own, and switch the 3D view to camera view"""

    bl_idname = "facelight.view_camera"
    bl_label = "View Through Camera"
    bl_options = {"REGISTER", "UNDO"}

    camera: StringProperty(name="Camera", description="Camera object name")

    def execute(self, context):
        obj = context.scene.objects.get(self.camera)
        if obj is None or obj.type != "CAMERA":
            self.report({"ERROR"}, f"No camera object named {self.camera!r} in this scene")
            return {"CANCELLED"}
        try:
            params = to_blender(read_camera(obj, context.scene))
        except FaceLightError as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        context.scene.camera = obj
        apply_render_settings(context.scene, params)
        screen = context.screen
        for area in (screen.areas if screen else ()):
            if area.type == "VIEW_3D":
                area.spaces.active.region_3d.view_perspective = "CAMERA"
                area.tag_redraw()
        return {"FINISHED"}


class FACELIGHT_OT_show_photo(_NeedsCapture, bpy.types.Operator):
    """Show one capture photo in the Image Editor"""

    bl_idname = "facelight.show_photo"
    bl_label = "Show Photo"
    bl_options = {"REGISTER"}

    camera: StringProperty(name="Camera")
    frame: StringProperty(name="Frame")

    def execute(self, context):
        props = context.scene.facelight
        img = photos.find_photo(props.capture_path, self.camera, self.frame)
        if img is None:
            self.report({"ERROR"}, f"No photo of camera {self.camera!r} in frame {self.frame!r}")
            return {"CANCELLED"}
        if not show_image(context, img):
            self.report({"WARNING"}, f"Open an Image Editor to see {img.name}")
        return {"FINISHED"}


classes = (FACELIGHT_OT_import_capture, FACELIGHT_FH_capture, FACELIGHT_OT_refresh_status, FACELIGHT_OT_view_camera,
           FACELIGHT_OT_show_photo)
