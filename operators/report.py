"""The report in Blender: Write Report (`facelight.write_report`) runs the command line's `report`
on the loaded capture (its lights.json, CAPTURE/maps and maps_*, the folders of the panel's last
fit of each model, and renders/compare.json) in a worker thread, then opens index.html in the
system browser (`bpy.ops.wm.url_open`); Open Report opens the last one again. The core writes the
report folder atomically, so Esc (or a failure) leaves the earlier report as it was."""

from __future__ import annotations

from pathlib import Path

import bpy

from ..blender_render.core import module
from ..facelight_addon.base.errors import FaceLightError
from ..facelight_addon.base.paths import file_url
from . import status, worker
from .fit import lights_file, redraw

REPORT_DIR = "report"


def report_folder(capture: str) -> Path:
    return Path(capture) / REPORT_DIR


def fit_folders(scene) -> list[str]:
    """The folders of the panel's last fit of each model that still hold a fit.json."""
    out = []
    for r in scene.facelight_fit.records:
        path = r.folder or ""
        if path and (Path(path) / "fit.json").is_file() and path not in out:
            out.append(path)
    return out


def why_not_report(context) -> str | None:
    why = status.why_no_capture(context)
    if why:
        return why
    capture = context.scene.facelight.capture_path
    if not lights_file(context.scene.facelight_fit, capture).is_file() and not fit_folders(context.scene) \
            and not (Path(capture) / "maps" / "fit.json").is_file():
        return "Nothing to report yet: reconstruct the lights or fit the appearance first"
    return None


class _Job(worker.Job):
    thread_name = "FaceLight report"

    def __init__(self, capture: str, lights: Path, fits: list[str], echo: bool = False):
        self.capture, self.lights, self.fits = capture, lights, fits
        super().__init__(echo)

    def say(self, message: str) -> None:  # worker thread
        if self.cancel.is_set():
            raise worker.Cancelled()
        self.post(message)

    def work(self) -> tuple:  # worker thread: no bpy here
        rep = module("report", "the report")
        return (rep.write_report(self.capture, fits=self.fits, lights=self.lights if self.lights.is_file() else None,
                                 progress=self.say),)


JOBS = worker.Jobs(on_reap=redraw)


def report_url(index: Path) -> str:
    """index.html as the file:// URL the system browser opens (base.paths.file_url: on Windows
    without the long-path prefix resolve() may return, which no browser opens)."""
    return file_url(str(Path(index).resolve()))


def open_in_browser(index: Path) -> None:
    bpy.ops.wm.url_open(url=report_url(index))


class FACELIGHT_OT_write_report(worker.JobOperator, bpy.types.Operator):
    """Write the capture's report (lights, every fit's maps and held-out error, error against run
    time, the Cycles comparison, numerical health) to CAPTURE/report/ and open index.html in the
    system browser"""

    bl_idname = "facelight.write_report"
    bl_label = "Write Report"
    bl_options = {"REGISTER"}

    jobs, state_name, noun, status_prefix = JOBS, "facelight_report", "report", "FaceLight report"
    cancelled_text = "cancelled: earlier report kept"
    cancelled_report = "Report cancelled; the earlier report folder is unchanged"
    one_line_errors = True
    redraw = staticmethod(redraw)

    @classmethod
    def poll(cls, context):
        return cls.poll_inputs(context, status.why_no_capture, why_not_report)

    def make_job(self, context, echo: bool):
        scene = context.scene
        capture = scene.facelight.capture_path
        return _Job(capture, lights_file(scene.facelight_fit, capture), fit_folders(scene), echo=echo)

    def start_text(self, job) -> str:
        return "gathering"

    def on_progress(self, state, job, message) -> None:
        state.progress_text = str(message).removeprefix("report: ")
        state.progress = min(0.95, state.progress + 0.15)

    def finish(self, context, job, result) -> set:
        state = context.scene.facelight_report
        state.index, state.fits, state.seconds = str(result.index), len(result.doc["fits"]), result.seconds
        state.progress, state.progress_text = 1.0, f"done in {result.seconds:.1f} s"
        if state.open_browser and not bpy.app.background:
            open_in_browser(result.index)
        self.report({"INFO"}, f"Report of {state.fits} fit{'' if state.fits == 1 else 's'} written: {result.index}")
        return {"FINISHED"}


def report_index(scene) -> Path | None:
    """The last report's index.html, else the capture's report/index.html (None: neither exists)."""
    for p in (scene.facelight_report.index, scene.facelight.capture_path and
              str(report_folder(scene.facelight.capture_path) / "index.html")):
        if p and Path(p).is_file():
            return Path(p)
    return None


class FACELIGHT_OT_open_report(bpy.types.Operator):
    """Open the report's index.html in the system browser"""

    bl_idname = "facelight.open_report"
    bl_label = "Open Report"

    @classmethod
    def poll(cls, context):
        if report_index(context.scene) is None:
            cls.poll_message_set("No report yet (Write Report)")
            return False
        return True

    def execute(self, context):
        try:
            open_in_browser(report_index(context.scene))
        except (RuntimeError, FaceLightError) as err:
            self.report({"ERROR"}, f"Could not open the report: {worker.one_line(err)}")
            return {"CANCELLED"}
        return {"FINISHED"}


classes = (FACELIGHT_OT_write_report, FACELIGHT_OT_open_report)
