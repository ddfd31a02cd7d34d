"""One state model for the FaceLight panels and the operators' polls.

What a panel shows and whether a button is enabled derive from one place: the capture imported in
the scene (`scene.facelight.capture_path`) plus the files next to it on disk (`capture_files`: the
annotations file capture.json names, `lights.json`, `maps/`). The scene's panel states
(`scene.facelight_lights`, `scene.facelight_fit`) hold only what was loaded or computed from those
files, and are refreshed from them:

- on import (`start_capture`): the previous capture's results are cleared (`clear_results`), then
  the new capture's files are read (`capture.load_from_disk`): its annotations into the annotation
  state, its `lights.json` into area lights, its fits' `fit.json` into the Appearance panel;
- on opening a .blend (`on_load_post`) and on Refresh Status: the file flags again;
- after a save, load, reconstruction or fit: the operator that wrote or read the file.

`why_not_*` give the reason an operator cannot run now (None: it can), worded for the tooltip; the
polls set it with `poll_message_set`. Main thread only (bpy).
"""

from __future__ import annotations

import contextlib
import json
from dataclasses import dataclass
from pathlib import Path

import bpy

from ..facelight_addon.base.paths import BadPath, capture_relpath
from ..facelight_addon.io.capture import CAPTURE_FILE

LIGHTS_FILE = "lights.json"
MAPS_DIR = "maps"
MAP_FILE = "diffuse.exr"  # a maps folder holds maps when this file is there
#: Where annotations go when the capture names no annotations file (design.md's usual place).
DEFAULT_ANNOTATIONS = "mirror/annotations.json"


# --- the capture's names, read cheaply (no validation) for menus ------------------------------------
_INFO_CACHE: dict = {}


def _relpath(value) -> str | None:
    """A capture-relative path from capture.json in its `/` form (`\\` read as `/`), None if invalid
    (the import refuses that capture and says why)."""
    try:
        return capture_relpath(value).as_posix()
    except BadPath:
        return None


def capture_info(path: str) -> dict:
    """{"bars": [names], "sizes": {bar: (w, h)}, "cameras": {name: camera dict}, "annotations":
    relative path or None, "mirror": {camera: relpath}} from capture.json (cached by mtime)."""
    if not path:
        return {"bars": [], "sizes": {}, "cameras": {}, "annotations": None, "mirror": {}}
    f = Path(path) / CAPTURE_FILE
    try:
        mtime = f.stat().st_mtime_ns
    except OSError:
        mtime = None
    hit = _INFO_CACHE.get(path)
    if hit is not None and hit[0] == mtime:
        return hit[1]
    try:
        doc = json.loads(f.read_text(encoding="utf-8"))
        ms = doc.get("mirror_sphere") or {}
        info = {"bars": [b["name"] for b in doc.get("bars", [])],
                "sizes": {b["name"]: (b["width"], b["height"]) for b in doc.get("bars", [])},
                "cameras": {c["name"]: c for c in doc.get("cameras", [])},
                "annotations": _relpath(ms.get("annotations")),
                "mirror": {cam: _relpath(rel) for cam, rel in (ms.get("images") or {}).items()}}
    except (OSError, ValueError, KeyError, TypeError):
        info = {"bars": [], "sizes": {}, "cameras": {}, "annotations": None, "mirror": {}}
    _INFO_CACHE[path] = (mtime, info)
    return info


def annotations_target(capture_path: str) -> tuple[Path, bool]:
    """The annotations file of a capture and whether capture.json names it."""
    rel = capture_info(capture_path)["annotations"]
    return Path(capture_path) / (rel or DEFAULT_ANNOTATIONS), bool(rel)


@dataclass(frozen=True)
class CaptureFiles:
    """The files of an imported capture (paths; `has_*` look at the disk when asked)."""

    root: Path
    annotations: Path  # the file capture.json names, or where Save Annotations would write it
    annotations_named: bool  # capture.json names an annotations file (calibration reads only that)
    lights: Path
    maps: Path

    @property
    def has_annotations(self) -> bool:
        return self.annotations_named and self.annotations.is_file()

    @property
    def has_lights(self) -> bool:
        return self.lights.is_file()

    @property
    def has_maps(self) -> bool:
        return (self.maps / MAP_FILE).is_file()

    def rel(self, path: Path) -> str:
        with contextlib.suppress(ValueError):
            return str(Path(path).relative_to(self.root))
        return str(path)


def capture_files(capture_path: str) -> CaptureFiles | None:
    """The files of the capture at `capture_path` (None: no capture)."""
    if not capture_path:
        return None

    root = Path(capture_path)
    annotations, named = annotations_target(capture_path)
    return CaptureFiles(root, annotations, named, root / LIGHTS_FILE, root / MAPS_DIR)


_FRAMES: dict = {}


def frame_names(capture_path: str) -> list[str]:
    """The capture's frame names, in capture.json's order (cached by its modification time; [] when
    it cannot be read)."""
    f = Path(capture_path) / CAPTURE_FILE if capture_path else None
    try:
        mtime = f.stat().st_mtime_ns
    except (OSError, AttributeError):
        return []
    hit = _FRAMES.get(capture_path)
    if hit is None or hit[0] != mtime:
        try:
            names = [str(fr["name"]) for fr in json.loads(f.read_text(encoding="utf-8")).get("frames") or []]
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            names = []
        hit = _FRAMES[capture_path] = (mtime, names)
    return hit[1]


def refresh(scene) -> CaptureFiles | None:
    """The file flags of `scene.facelight` (has_annotations, has_lights, has_maps) from the disk."""
    props = scene.facelight
    files = capture_files(props.capture_path)
    flags = dict(has_annotations=False, has_lights=False, has_maps=False) if files is None else dict(
        has_annotations=files.has_annotations, has_lights=files.has_lights, has_maps=files.has_maps)
    for key, value in flags.items():
        if getattr(props, key) != value:
            setattr(props, key, value)
    return files


# --- import: clear the previous capture's results, load the new one's -------------------------------
#: Result properties of the panel states, reset to their defaults by `clear_results` (the options an
#: artist set, such as the model or Refine on Outlines, are kept).
LIGHTS_RESULTS = ("dirty", "annotations_source", "running", "progress", "progress_text", "lights_path", "summary",
                  "median_residual", "base", "base_file")  # base: the file as last loaded (annotation merges)
LIGHTS_COLLECTIONS = ("quads", "circles", "bars", "timings")
FIT_RESULTS = ("running", "progress", "progress_text", "total_seconds", "final_error", "error_label", "holdout_error",
               "fitted_model", "fitted_resolution", "fitted_roughness", "peak_memory_mb", "loaded_maps",
               "material_summary", "lights_path", "out_dir", "maps_dir", "holdout")
FIT_COLLECTIONS = ("stages", "records")
COMPARE_RESULTS = ("running", "progress", "progress_text", "camera", "compared_frame", "rmse_rel", "bias_rel",
                   "seconds", "image")


@dataclass
class Cleared:
    """What `clear_results` dropped (for the import's report)."""

    quads: int = 0
    unsaved: bool = False
    bars: int = 0
    fits: int = 0

    def summary(self) -> str:
        parts = []
        if self.quads:
            parts.append(f"{self.quads} annotated quads" + (" (unsaved)" if self.unsaved else ""))
        if self.bars:
            parts.append(f"{self.bars} reconstructed bars")
        if self.fits:
            parts.append(f"{self.fits} fit result{'s' * (self.fits != 1)}")
        return ", ".join(parts)


def clear_results(scene) -> Cleared:
    """Reset the Lights and Appearance panel states to "nothing yet" (their options are kept)."""
    lights, fit = scene.facelight_lights, scene.facelight_fit
    gone = Cleared(len(lights.quads), bool(lights.dirty and len(lights.quads)), len(lights.bars),
                   max(len(fit.records), 1 if (fit.fitted_model or fit.loaded_maps) else 0))
    for state, names, collections in ((lights, LIGHTS_RESULTS, LIGHTS_COLLECTIONS),
                                      (fit, FIT_RESULTS, FIT_COLLECTIONS),
                                      (scene.facelight_compare, COMPARE_RESULTS, ())):
        for name in collections:
            getattr(state, name).clear()
        for name in names:
            state.property_unset(name)
    from ..blender_render import annotation_overlay as overlay

    overlay.OUTLINES.clear()
    return gone


# --- why an operator cannot run now (the polls' messages) ---------------------------------------------
def why_no_capture(context) -> str | None:
    if context.scene is None or not context.scene.facelight.capture_path:
        return "Import a capture first"
    return None


def why_not_reconstruct(context) -> str | None:
    """Reconstruct Lights needs annotations calibration can read: capture.json must name the file, and
    the file or the annotation state must hold complete quads."""
    why = why_no_capture(context)
    if why:
        return why
    scene = context.scene
    files = capture_files(scene.facelight.capture_path)
    if not files.annotations_named:
        return ('The capture names no annotations file: add "annotations": "mirror/annotations.json" to '
                "mirror_sphere in capture.json")
    from ..blender_render import annotation_overlay as overlay

    complete = any(all(p is not None for p in overlay.quad_corners(q)) for q in scene.facelight_lights.quads)
    if not complete and not files.has_annotations:
        return (f"No annotations yet ({files.rel(files.annotations)} is missing): detect or annotate the bars' "
                "corners first (Image Editor > FaceLight)")
    return None


def why_no_lights_file(path: Path) -> str | None:
    if not path.is_file():
        return f"No lights file: {path.name} is missing. Reconstruct the lights first (Lights panel) or pick one"
    return None


def why_no_maps(folder: Path) -> str | None:
    if not (folder / MAP_FILE).is_file():
        return f"No maps in {folder.name}/ yet: fit the appearance first, or pick a maps folder"
    return None


@bpy.app.handlers.persistent
def on_load_post(*_args) -> None:
    """After a .blend is opened: the file flags of every scene with a capture from the disk again,
    and no job shown as running (a job does not outlive the session that started it)."""
    for scene in bpy.data.scenes:
        props = getattr(scene, "facelight", None)
        if props is None:
            continue
        for state in (scene.facelight_lights, scene.facelight_fit, scene.facelight_compare):  # no job survives
            if state.running:
                state.running = False
        if props.capture_path:
            refresh(scene)
