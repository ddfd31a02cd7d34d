"""The Cycles comparison in Blender: Render Comparison (`facelight.render_comparison`) renders the
fitted maps under the capture's lights for the active camera and one frame, beside its photo.

Thin: it runs the command line's own `compare` (`python -m facelight_addon compare`, which calls
`blender_render.compare_render.run_compare`) in a child Blender process. `run_compare` resets
Blender to factory settings, so it cannot run inside the artist's session: the child is this
Blender's executable in `--background --factory-startup` (or, for the bpy module, which has no
executable, this Python), with the extension's folder on its path so the core is the top-level
package as in the repository. A worker thread (`worker.Job`, no bpy) reads the child's progress
lines; Esc terminates the child, and the renders folder stays as it was (the core writes it
atomically; the temporary folder the killed child leaves is removed). When it is done, the
comparison image (photo | render | error) and the render are loaded as images and shown in an
Image Editor; the result (RMSE, bias) goes into `scene.facelight_compare` (props.py).
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import bpy

from ..facelight_addon.base.errors import FaceLightError
from ..facelight_addon.base.progress import step_of_line
from . import status, worker
from .fit import lights_file, maps_folder
from .progress import CompareProgress
from .props import show_image

#: The extension's folder (holds facelight_addon/ and blender_render/).
EXTENSION_ROOT = Path(__file__).resolve().parents[1]
RENDERS_DIR = "renders"
PROP_COMPARE = "facelight_compare"  # on the loaded images: the capture folder they belong to
#: How long a terminated child may take to exit before it is killed (s).
TERMINATE_WAIT = 5.0

def renders_folder(capture: str) -> Path:
    return Path(capture) / RENDERS_DIR


def active_camera(scene) -> str | None:
    """The scene camera's name when it is one of the capture's cameras (the compare renders those)."""
    cam = scene.camera
    if cam is None or cam.type != "CAMERA" or cam.get("facelight_K") is None:
        return None
    return cam.name


def why_not_compare(context) -> str | None:
    """Why Render Comparison cannot run now (None: it can): no capture, no capture camera active, no
    lights file, no fitted maps, no frame."""
    why = status.why_no_capture(context)
    if why:
        return why
    scene = context.scene
    capture, fit = scene.facelight.capture_path, scene.facelight_fit
    if active_camera(scene) is None:
        return "Make one of the capture's cameras the active camera (Look through)"
    why = status.why_no_lights_file(lights_file(fit, capture))
    if why:
        return why
    why = status.why_no_maps(maps_folder(fit, capture))
    if why:
        return why
    if scene.facelight_compare.frame not in status.frame_names(capture):
        return "Pick a frame to compare"
    return None


def child_command(args: list[str]) -> list[str]:
    """The command that runs `python -m facelight_addon <args>` headless: this Blender's executable
    with the extension's folder in front of its path and this session's package folders (the bundled
    wheels) behind it, or this Python when Blender is the bpy module. Blender's own script folders
    are not passed on (the bpy module's `scripts/modules/bpy` would shadow the module itself)."""
    packages = [p for p in sys.path if Path(p).name in ("site-packages", "dist-packages")]
    code = ("import sys\n"
            f"sys.path.insert(0, {str(EXTENSION_ROOT)!r})\n"
            f"sys.path += [p for p in {packages!r} if p not in sys.path]\n"
            "from facelight_addon.cli import main\n"
            f"rc = main({args!r})\n"
            "if rc:\n"
            "    raise SystemExit(rc)\n")
    if bpy.app.binary_path:
        return [bpy.app.binary_path, "--background", "--factory-startup", "--python-exit-code", "1",
                "--python-expr", code]
    return [sys.executable, "-c", code]


class _Job(worker.Job):
    """One `compare` in a child process; its stderr lines are the progress."""

    thread_name = "FaceLight compare"

    def __init__(self, capture: str, camera: str, frame: str, lights: Path, maps: Path, samples: int,
                 echo: bool = False):
        self.capture, self.camera, self.frame = capture, camera, frame
        self.out = renders_folder(capture)
        self.args = ["--progress", "json", "compare", capture, "--camera", camera, "--frame", frame,
                     "--lights", str(lights), "--maps", str(maps), "--samples", str(int(samples)),
                     "--out", str(self.out)]
        self.reader = CompareProgress()
        self.proc = None
        self.temp_before = self._temps()
        super().__init__(echo)

    def _temps(self) -> set[Path]:
        """The atomic writer's temporary folders beside the renders folder."""
        parent = self.out.parent
        return set(parent.glob(f".{self.out.name}.*.tmp")) if parent.is_dir() else set()

    def describe(self, progress) -> str:
        return progress.line()

    def _watch(self) -> None:
        """Terminate the child once cancel is set (its own thread: the worker waits on the pipe)."""
        proc = self.proc
        while proc.poll() is None:
            if self.cancel.wait(0.2):
                proc.terminate()
                try:
                    proc.wait(TERMINATE_WAIT)
                except subprocess.TimeoutExpired:
                    proc.kill()
                return

    def work(self) -> tuple:  # worker thread: no bpy here
        self.proc = subprocess.Popen(child_command(self.args), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE, text=True, errors="replace")
        threading.Thread(target=self._watch, name="FaceLight compare watch", daemon=True).start()
        errors, summary, other = [], "", ""
        for line in self.proc.stderr:
            line = line.rstrip("\n")
            if re.match(r"[A-Za-z_.]*(Error|Exception): ", line):
                other = line.strip()  # a traceback's last line says what went wrong
            if line.startswith("facelight: error: "):
                errors.append(line[len("facelight: error: "):])
            elif (message := step_of_line(line)) is not None:
                if message.info.get("done"):
                    summary = str(message)
                self.post(self.reader.update(message))
        rc = self.proc.wait()
        if self.cancel.is_set():
            raise worker.Cancelled()
        if rc != 0 or errors:
            raise FaceLightError(errors[0] if errors else f"the compare process exited with code {rc}"
                                 + (f" ({other})" if other else ""))
        return (summary,)

    def stopped(self) -> None:
        """Remove the temporary folder a terminated child left (the renders folder itself is untouched)."""
        for tmp in self._temps() - self.temp_before:
            shutil.rmtree(tmp, ignore_errors=True)


def compare_entry(out: Path, frame: str, camera: str) -> dict:
    """The compare.json entry of one frame and camera (raises FaceLightError)."""
    f = out / "compare.json"
    try:
        results = json.loads(f.read_text(encoding="utf-8"))["results"]
        return next(r for r in results if r.get("frame") == frame and r.get("camera") == camera)
    except (OSError, ValueError, KeyError, TypeError, StopIteration):
        raise FaceLightError(f"{f}: no result for frame {frame} and camera {camera}") from None


def load_image(name: str, path: Path, capture: str, colorspace: str | None = None):
    """A file-backed image `name` of `path` (an existing one of that name is pointed at it and reloaded)."""
    img = bpy.data.images.get(name)
    if img is None:
        img = bpy.data.images.load(str(path), check_existing=False)
        img.name = name
    else:
        img.filepath = str(path)
        img.reload()
    if colorspace:
        img.colorspace_settings.name = colorspace
    img[PROP_COMPARE] = capture
    return img


def show_in_image_editor(context, img) -> int:
    """Show `img` in the screen's Image Editors; with none, in a new render view window (GUI only).
    Returns how many editors show it."""
    shown = show_image(context, img)
    if shown or bpy.app.background or context.window is None:
        return shown
    try:
        bpy.ops.render.view_show("INVOKE_DEFAULT")  # a window with an Image Editor (Render Result)
    except RuntimeError:
        return 0
    for win in context.window_manager.windows:
        for area in win.screen.areas:
            if area.type == "IMAGE_EDITOR":
                area.spaces.active.image = img
                area.tag_redraw()
                shown += 1
    return shown


def redraw(context=None) -> None:
    from .fit import redraw as fit_redraw

    fit_redraw(context)


#: The running compare, and the cancelled ones still stopping.
JOBS = worker.Jobs(on_reap=redraw)


class FACELIGHT_OT_render_comparison(worker.JobOperator, bpy.types.Operator):
    """Render the fitted maps under the lights in Cycles for the active camera and the chosen frame,
    and show photo | render | error in an Image Editor. Runs in the background; Esc cancels and
    keeps the earlier renders"""

    bl_idname = "facelight.render_comparison"
    bl_label = "Render Comparison"
    bl_options = {"REGISTER"}

    jobs, state_name, noun, status_prefix = JOBS, "facelight_compare", "comparison", "FaceLight compare"
    cancelled_text = "cancelled: earlier renders kept"
    cancelled_report = "Comparison cancelled; the earlier renders folder is unchanged"
    one_line_errors = True
    redraw = staticmethod(redraw)

    @classmethod
    def poll(cls, context):
        return cls.poll_inputs(context, status.why_no_capture, why_not_compare)

    def make_job(self, context, echo: bool):
        why = why_not_compare(context)
        if why:
            self.report({"ERROR"}, why)
            return None
        scene = context.scene
        fit, capture, state = scene.facelight_fit, scene.facelight.capture_path, scene.facelight_compare
        return _Job(capture, active_camera(scene), state.frame, lights_file(fit, capture), maps_folder(fit, capture),
                    state.samples, echo=echo)

    def start_text(self, job) -> str:
        return job.reader.start().text

    def on_progress(self, state, job, progress) -> None:
        state.progress, state.progress_text = progress.fraction, progress.text

    def finish(self, context, job, summary) -> set:
        state = context.scene.facelight_compare
        key = f"{job.frame}/{job.camera}"
        try:
            entry = compare_entry(job.out, job.frame, job.camera)
            render = load_image(f"render {key}", job.out / entry["render"], job.capture)
            png = load_image(f"compare {key}", job.out / entry["compare_png"], job.capture)
        except (FaceLightError, RuntimeError) as err:  # RuntimeError: Blender could not load the file
            state.progress_text = "failed"
            self.report({"ERROR"}, f"Comparison written to {job.out}, but not loaded: {worker.one_line(err)}")
            return {"CANCELLED"}
        state.camera, state.compared_frame = job.camera, job.frame
        state.rmse_rel, state.bias_rel = float(entry["rmse_rel"]), float(entry["bias_rel"])
        state.seconds, state.image = job.elapsed, png.name
        state.progress, state.progress_text = 1.0, f"done in {job.elapsed:.1f} s"
        shown = show_in_image_editor(context, png)
        where = "shown in the Image Editor" if shown else f"image '{png.name}'"
        self.report({"INFO"}, f"Compared {key}: RMSE {100 * state.rmse_rel:.1f} %, bias {100 * state.bias_rel:+.1f} % "
                              f"of the photo mean ({job.elapsed:.1f} s); {where}; render '{render.name}'")
        return {"FINISHED"}


classes = (FACELIGHT_OT_render_comparison,)
