"""Capture format v1: load, validate and save `capture.json` (docs/capture-format.md).

`validate_capture` walks the whole document and the files it names and returns every problem as
one line (file, JSON path, what is wrong, what was expected); it never raises on bad input.
`load_capture` runs the same checks and returns typed objects, or raises `CaptureInvalid`.
"""

from __future__ import annotations

import copy
import difflib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..base.atomic import write_json_atomic
from ..base.errors import FaceLightError
from ..base.paths import BadPath, capture_relpath, file_name_problem, native_path, windows_warnings
from ..geometry.camera import Camera
from ..io.obj import load_obj
from . import exr

FORMAT_NAME = "facelight-capture"
FORMAT_VERSION = 1
ANNOTATIONS_VERSION = 1
CAPTURE_FILE = "capture.json"
TOP_LEVEL_KEYS = ("format", "version", "cameras", "bars", "mirror_sphere", "mesh", "frames", "ground_truth")
#: |R^T R - I| allowed in world_to_camera (float64 text round trips are ~1e-15; hand-typed
#: matrices with 9 significant digits stay below 1e-8).
ROTATION_TOLERANCE = 1e-6
POLARIZER_AXES = ("width", "height", None)
#: An unknown field this similar to a known field that is absent (difflib ratio, case ignored) is
#: taken for a misspelling of it: an error with a suggestion, not an ignored extra.
MISSPELLING_RATIO = 0.75


# --- typed capture -------------------------------------------------------------------------
@dataclass
class Bar:
    name: str
    width: float
    height: float
    polarizer_axis: str | None = "width"

    def to_dict(self) -> dict:
        return {"name": self.name, "width": self.width, "height": self.height, "polarizer_axis": self.polarizer_axis}


@dataclass
class MirrorSphere:
    radius: float
    images: dict[str, str]
    annotations: str | None = None

    def to_dict(self) -> dict:
        return {"radius": self.radius, "images": dict(self.images), "annotations": self.annotations}


@dataclass
class Frame:
    name: str
    lights_on: str | list[str]  # "all" or bar names
    images: dict[str, str]

    def bars_on(self, bars: list[Bar]) -> list[str]:
        return [b.name for b in bars] if self.lights_on == "all" else list(self.lights_on)

    def to_dict(self) -> dict:
        lights = self.lights_on if self.lights_on == "all" else list(self.lights_on)
        return {"name": self.name, "lights_on": lights, "images": dict(self.images)}


@dataclass
class Capture:
    root: Path
    cameras: list[Camera]
    bars: list[Bar]
    mirror_sphere: MirrorSphere | None
    mesh: str
    frames: list[Frame]
    ground_truth: dict | None = None
    problems: list["Problem"] = field(default_factory=list)  # warnings found while loading

    @property
    def name(self) -> str:
        return self.root.name

    def path(self, rel: str) -> Path:
        """The capture's file `rel` (capture-relative, `/` or `\\`) as this OS opens it (base.paths)."""
        try:
            return Path(native_path(self.root, rel))
        except BadPath as err:
            raise FaceLightError(f"the path {err}", str(self.root / CAPTURE_FILE)) from None

    def camera(self, name: str) -> Camera:
        for c in self.cameras:
            if c.name == name:
                return c
        raise FaceLightError(f"no camera named {name!r}", str(self.root / CAPTURE_FILE))

    def bar(self, name: str) -> Bar:
        for b in self.bars:
            if b.name == name:
                return b
        raise FaceLightError(f"no bar named {name!r}", str(self.root / CAPTURE_FILE))

    def frame(self, name: str) -> Frame:
        for f in self.frames:
            if f.name == name:
                return f
        raise FaceLightError(f"no frame named {name!r}", str(self.root / CAPTURE_FILE))

    def to_dict(self) -> dict:
        return {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "cameras": [c.to_dict() for c in self.cameras],
            "bars": [b.to_dict() for b in self.bars],
            "mirror_sphere": self.mirror_sphere.to_dict() if self.mirror_sphere else None,
            "mesh": self.mesh,
            "frames": [f.to_dict() for f in self.frames],
            "ground_truth": self.ground_truth,
        }


# --- problems --------------------------------------------------------------------------------
@dataclass
class Problem:
    file: str
    json_path: str
    message: str
    expected: str | None = None
    severity: str = "error"  # or "warning"
    #: a field missing, misspelt or unknown, or a value that is not the object it must be: the
    #: problems to fix first (reported first)
    structural: bool = False
    #: set when this error only follows from another one ("cameras[0] is invalid"): reported after
    #: the errors it follows from, with "(because ...)"
    cause: str | None = None

    def __str__(self) -> str:
        where = f"{self.file}: {self.json_path}" if self.json_path else self.file
        tail = f" (expected {self.expected})" if self.expected else ""
        tag = "warning: " if self.severity == "warning" else ""
        because = f" ({self.cause})" if self.cause else ""
        return f"{where}: {tag}{self.message}{tail}{because}"


def order_problems(problems: list[Problem]) -> list[Problem]:
    """Structural errors first, then the other errors, then the errors that follow from others,
    then warnings; document order within each group."""
    def rank(p: Problem) -> int:
        if p.severity != "error":
            return 3
        return 2 if p.cause else (0 if p.structural else 1)

    return sorted(problems, key=rank)


def count_errors(problems: list[Problem]) -> str:
    """"3 problems", or "1 problem (and 5 that follow from it)" when some errors are consequences."""
    errors = [p for p in problems if p.severity == "error"]
    own = sum(1 for p in errors if not p.cause)
    text = f"{own} problem{'' if own == 1 else 's'}"
    if len(errors) > own:
        text += f" (and {len(errors) - own} that follow from {'it' if own == 1 else 'them'})"
    return text


class CaptureInvalid(FaceLightError):
    """Raised by `load_capture`; `problems` holds every problem, `str()` the first and a count."""

    def __init__(self, problems: list[Problem]):
        self.problems = problems
        errors = [p for p in problems if p.severity == "error"]
        more = f" (and {len(errors) - 1} more problems)" if len(errors) > 1 else ""
        super().__init__(f"{errors[0]}{more}")


def _describe(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, (int, float)):
        return f"{value!r}"
    if isinstance(value, str):
        return f"the string {value[:40]!r}"
    if isinstance(value, list):
        return f"a list of {len(value)}"
    if isinstance(value, dict):
        return "an object"
    return type(value).__name__


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _misspelling(key: str, candidates: list[str]) -> str | None:
    """The candidate field `key` is most likely a misspelling of (case ignored), or None."""
    lower = {c.lower(): c for c in candidates}
    match = difflib.get_close_matches(key.lower(), list(lower), n=1, cutoff=MISSPELLING_RATIO)
    return lower[match[0]] if match else None


def _sub(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


class References:
    """What a reference by name (to a camera, bar or frame: the `kind`) can find, and why a name
    may be unknown only because of another error.

    `names[kind]`: names the capture's entries carry (valid entries or not: a reference to an
    invalid camera is not itself wrong). `broken[kind]`: {probable name: entry path} of entries
    whose name field is misspelt (the misspelt field's value). `nameless[kind]`: entries with no
    usable name. `lists[kind]`: what is wrong with the list itself ("cameras is missing") when it
    is missing or not a list."""

    def __init__(self):
        self.names: dict[str, set[str]] = {}
        self.broken: dict[str, dict[str, str]] = {}
        self.nameless: dict[str, list[str]] = {}
        self.lists: dict[str, str] = {}

    @classmethod
    def of(cls, **names) -> "References":
        """From plain name sets, e.g. References.of(camera={"cam00"}, bar={"bar00"})."""
        refs = cls()
        for kind, values in names.items():
            refs.names[kind] = set(values)
        return refs

    def known(self, kind: str, name: Any) -> bool:
        return isinstance(name, str) and name in self.names.get(kind, ())

    def cause(self, kind: str, name: Any) -> str | None:
        """Why a reference to `name` may fail only because of another error, or None."""
        if isinstance(name, str) and name in self.broken.get(kind, {}):
            return f"because {self.broken[kind][name]} is invalid"
        if kind in self.lists:
            return f"because {self.lists[kind]}"
        if self.nameless.get(kind):
            return f"perhaps because {self.nameless[kind][0]} has no name"
        return None


class _Checker:
    """Collects problems for one JSON file while walking it."""

    def __init__(self, file: str, refs: References | None = None):
        self.file = file
        self.problems: list[Problem] = []
        self.refs = refs if refs is not None else References()
        self.absent: set[str] = set()  # paths of fields reported missing or misspelt
        self.misspelt: dict[str, str] = {}  # path of the field meant -> the misspelt key found instead
        self.paths: dict[str, tuple[str, str]] = {}  # casefolded file path -> (JSON path, path) first naming it

    def error(self, path: str, message: str, expected: str | None = None, structural: bool = False,
              cause: str | None = None) -> None:
        if path in self.absent:  # already reported as missing or misspelt: no "is null" after it
            return
        self.problems.append(Problem(self.file, path, message, expected, structural=structural, cause=cause))

    def warn(self, path: str, message: str, expected: str | None = None) -> None:
        self.problems.append(Problem(self.file, path, message, expected, "warning"))

    def obj(self, path: str, value: Any, required: tuple[str, ...], optional: tuple[str, ...] = ()) -> bool:
        """An object with these fields. A missing required field is an error; an unknown field is
        a warning, unless it looks like a misspelling of an absent known field: then it is the
        error (with the suggestion), and the missing field is not reported again."""
        if not isinstance(value, dict):
            self.error(path, f"is {_describe(value)}", "an object", structural=True)
            return False
        known = required + optional
        absent = [k for k in known if k not in value]
        meant: dict[str, str] = {}  # unknown key -> the absent field it misspells
        for key in value:
            if key not in known:
                guess = _misspelling(key, [k for k in absent if k not in meant.values()])
                if guess is not None:
                    meant[key] = guess
        for key in required:
            if key not in value and key not in meant.values():
                self.error(_sub(path, key), "is missing", "a value", structural=True)
        for key in value:
            if key in meant:
                field_ = meant[key]
                kind = "required" if field_ in required else "optional"
                self.error(_sub(path, key), f"unknown field, did you mean {field_!r}?",
                           f"the {kind} field {field_!r}", structural=True)
                self.misspelt[_sub(path, field_)] = key
            elif key not in known:
                self.warn(_sub(path, key), "unknown field, ignored")
        self.absent.update(_sub(path, k) for k in absent)
        return True

    def refer(self, path: str, name: Any, kind: str, expected: str) -> bool:
        """A reference to a camera, bar or frame by name: an error if the capture has none of that
        name, marked as a consequence when another error explains it."""
        if self.refs.known(kind, name):
            return True
        self.error(path, f"names no {kind} ({name!r})", expected, cause=self.refs.cause(kind, name))
        return False

    def entry_name(self, kind: str, path: str, entry: Any) -> None:
        """Record a list entry's name (or why it has none) for the references to it."""
        name = entry.get("name") if isinstance(entry, dict) else None
        if isinstance(name, str) and name.strip():
            self.refs.names.setdefault(kind, set()).add(name)
            return
        typo = self.misspelt.get(f"{path}.name")
        probable = entry.get(typo) if typo else None
        if isinstance(probable, str) and probable.strip():
            self.refs.broken.setdefault(kind, {}).setdefault(probable, path)
        else:
            self.refs.nameless.setdefault(kind, []).append(path)

    def string(self, path: str, value: Any, nonempty: bool = True) -> bool:
        if not isinstance(value, str) or (nonempty and not value.strip()):
            self.error(path, f"is {_describe(value)}", "a non-empty string")
            return False
        return True

    def unique_name(self, path: str, value: Any, seen: set, what: str) -> bool:
        """A non-empty string not used by another `what` (camera, bar, frame); adds it to `seen`.
        Outputs are named after these names, so each must be a file name on every OS
        (base.paths.file_name_problem), and unique also when case is ignored: "Cam1" and "cam1"
        would be one output file on Windows and macOS."""
        if not self.string(path, value):
            return False
        if value in seen:
            self.error(path, f"{value!r} is used by another {what}", f"unique {what} names")
            return False
        if problem := file_name_problem(value):
            self.error(path, problem, f"a {what} name that is a file name on every OS")
            return False
        other = next((n for n in seen if n.casefold() == value.casefold()), None)
        if other is not None:
            self.error(path, f"{value!r} and {other!r} differ only in case: their outputs would be one file "
                             "on Windows and macOS", f"{what} names unique whatever their case")
            return False
        seen.add(value)
        return True

    def number(self, path: str, value: Any, lo: float | None = None, hi: float | None = None,
               lo_open: bool = False, what: str = "a finite number") -> bool:
        if not _is_number(value):
            self.error(path, f"is {_describe(value)}", what)
            return False
        if lo is not None and (value < lo or (lo_open and value == lo)):
            self.error(path, f"is {value!r}", f"{'>' if lo_open else '>='} {lo}")
            return False
        if hi is not None and value > hi:
            self.error(path, f"is {value!r}", f"<= {hi}")
            return False
        return True

    def integer(self, path: str, value: Any, lo: int = 1) -> bool:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                self.error(path, f"is {value!r} (a float)", "an integer")
            else:
                self.error(path, f"is {_describe(value)}", "an integer")
            return False
        if value < lo:
            self.error(path, f"is {value}", f"an integer >= {lo}")
            return False
        return True

    def matrix(self, path: str, value: Any, rows: int, cols: int) -> np.ndarray | None:
        shape = f"a {rows}x{cols} matrix of finite numbers (list of rows)"
        if not isinstance(value, list) or len(value) != rows or not all(isinstance(r, list) for r in value):
            self.error(path, f"is {_describe(value)}", shape)
            return None
        bad_len = [i for i, r in enumerate(value) if len(r) != cols]
        if bad_len:
            self.error(f"{path}[{bad_len[0]}]", f"has {len(value[bad_len[0]])} entries", shape)
            return None
        for i, r in enumerate(value):
            for j, x in enumerate(r):
                if not _is_number(x):
                    self.error(f"{path}[{i}][{j}]", f"is {_describe(x)}", "a finite number")
                    return None
        return np.asarray(value, dtype=np.float64)

    def relpath(self, path: str, value: Any) -> str | None:
        """A path to a file inside the capture folder (base.paths.capture_relpath: `/` or `\\`, no
        absolute path, no '..' out of it, no name Windows reads as another file): its normalised
        `/` form, or None after an error. Names Windows refuses, and two paths that differ only in
        case (one file on Windows and macOS, two on Linux), are warnings."""
        if not self.string(path, value):
            return None
        try:
            rel = capture_relpath(value)
        except BadPath as err:
            self.error(path, err.message, err.expected)
            return None
        for message in windows_warnings(rel):
            self.warn(path, message)
        posix = rel.as_posix()
        other = self.paths.setdefault(posix.casefold(), (path, posix))
        if other[1] != posix:
            self.warn(path, f"{posix!r} and {other[1]!r} ({other[0]}) differ only in case: one file on Windows "
                            "and macOS, two on Linux")
        return posix


# --- validation ------------------------------------------------------------------------------
def _check_cameras(ck: _Checker, cams: Any) -> dict[str, dict]:
    """Returns the well-formed cameras by name (for the size checks of images)."""
    good: dict[str, dict] = {}
    if not isinstance(cams, list) or not cams:
        ck.error("cameras", f"is {_describe(cams)}", "a non-empty list of cameras")
        ck.refs.lists["camera"] = "cameras is " + ("missing" if "cameras" in ck.absent else "invalid")
        return good
    seen: set[str] = set()
    for i, c in enumerate(cams):
        p = f"cameras[{i}]"
        valid = ck.obj(p, c, ("name", "width", "height", "K", "world_to_camera"), ("distortion", "polarizer"))
        ck.entry_name("camera", p, c)
        if not valid:
            continue
        name = c.get("name")
        ok = ck.unique_name(f"{p}.name", name, seen, "camera")
        ok &= ck.integer(f"{p}.width", c.get("width")) & ck.integer(f"{p}.height", c.get("height"))
        K = ck.matrix(f"{p}.K", c.get("K"), 3, 3) if "K" in c else None
        if K is not None:
            if not np.allclose(K[2], [0, 0, 1], atol=1e-12) or K[1, 0] != 0:
                ck.error(f"{p}.K", f"has last row {K[2].tolist()} and K[1][0] = {K[1, 0]}",
                         "[[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
                ok = False
            if K[0, 0] <= 0 or K[1, 1] <= 0:
                ck.error(f"{p}.K", f"has focal lengths fx={K[0, 0]}, fy={K[1, 1]}", "positive focal lengths")
                ok = False
            w, h = c.get("width"), c.get("height")
            if _is_number(w) and _is_number(h) and not (-0.5 <= K[0, 2] <= w - 0.5 and -0.5 <= K[1, 2] <= h - 0.5):
                ck.warn(f"{p}.K", f"principal point ({K[0, 2]}, {K[1, 2]}) lies outside the {w}x{h} image")
        else:
            ok = False
        if "distortion" in c and c["distortion"] is not None:
            d = c["distortion"]
            if not isinstance(d, list) or len(d) not in (4, 5) or not all(_is_number(x) for x in d):
                ck.error(f"{p}.distortion", f"is {_describe(d)}", "[k1, k2, p1, p2, k3] (finite numbers)")
                ok = False
        M = ck.matrix(f"{p}.world_to_camera", c.get("world_to_camera"), 4, 4) if "world_to_camera" in c else None
        if M is not None:
            if not np.allclose(M[3], [0, 0, 0, 1], atol=1e-12):
                ck.error(f"{p}.world_to_camera[3]", f"is {M[3].tolist()}", "[0, 0, 0, 1]")
                ok = False
            R = M[:3, :3]
            err = float(np.abs(R.T @ R - np.eye(3)).max())
            if err > ROTATION_TOLERANCE:
                ck.error(f"{p}.world_to_camera", f"rotation part is not orthonormal (|RᵀR − I| = {err:.2g})",
                         f"a rotation to {ROTATION_TOLERANCE:g}")
                ok = False
            elif np.linalg.det(R) < 0:
                ck.error(f"{p}.world_to_camera", "rotation part is a reflection (det = −1)", "det(R) = +1")
                ok = False
        else:
            ok = False
        pol = c.get("polarizer")
        if pol is not None:
            if ck.obj(f"{p}.polarizer", pol, ("angle_deg",)):
                ok &= ck.number(f"{p}.polarizer.angle_deg", pol.get("angle_deg"))
            else:
                ok = False
        if ok:
            good[name] = c
    return good


def _check_bars(ck: _Checker, bars: Any) -> set[str]:
    names: set[str] = set()
    if not isinstance(bars, list) or not bars:
        ck.error("bars", f"is {_describe(bars)}", "a non-empty list of LED bars")
        ck.refs.lists["bar"] = "bars is " + ("missing" if "bars" in ck.absent else "invalid")
        return names
    for i, b in enumerate(bars):
        p = f"bars[{i}]"
        valid = ck.obj(p, b, ("name", "width", "height"), ("polarizer_axis",))
        ck.entry_name("bar", p, b)
        if not valid:
            continue
        ck.unique_name(f"{p}.name", b.get("name"), names, "bar")
        ck.number(f"{p}.width", b.get("width"), 0, 100, lo_open=True, what="a width in metres")
        ck.number(f"{p}.height", b.get("height"), 0, 100, lo_open=True, what="a height in metres")
        axis = b.get("polarizer_axis", None)
        if axis not in POLARIZER_AXES:
            ck.error(f"{p}.polarizer_axis", f"is {_describe(axis)}", '"width", "height" or null')
    return names


def _check_image_map(ck: _Checker, path: str, images: Any, cameras: dict[str, dict],
                     files: list[tuple[str, str, dict | None]]) -> None:
    """An image per camera; `cameras`: the valid ones (an invalid camera's images are not size-checked)."""
    if not isinstance(images, dict):
        ck.error(path, f"is {_describe(images)}", "an object mapping camera names to image paths")
        return
    for cam, rel in images.items():
        names = sorted(ck.refs.names.get("camera", ()))
        if not ck.refer(f"{path}.{cam}", cam, "camera", f"one of {names[:6]}" if names else "a camera of the capture"):
            continue
        if posix := ck.relpath(f"{path}.{cam}", rel):
            files.append((f"{path}.{cam}", posix, cameras.get(cam)))


def _check_lights_on(ck: _Checker, path: str, value: Any) -> None:
    if value == "all":
        return
    if not isinstance(value, list) or not value:
        ck.error(path, f"is {_describe(value)}", '"all" or a non-empty list of bar names')
        return
    seen = set()
    for j, name in enumerate(value):
        if not isinstance(name, str):
            ck.error(f"{path}[{j}]", f"is {_describe(name)}", "a bar name")
        elif not ck.refer(f"{path}[{j}]", name, "bar", "a name from bars[]"):
            pass
        elif name in seen:
            ck.error(f"{path}[{j}]", f"repeats {name!r}", "each bar once")
        seen.add(name)


def _load_json(path: Path, label: str) -> tuple[Any, list[Problem]]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None, [Problem(label, "", "file not found")]
    except (OSError, UnicodeDecodeError) as err:
        return None, [Problem(label, "", f"cannot be read: {err}")]
    try:
        return json.loads(text), []
    except json.JSONDecodeError as err:
        return None, [Problem(label, f"line {err.lineno} column {err.colno}", f"invalid JSON: {err.msg}")]


def validate_annotations(path: Path, cameras: dict[str, dict], bar_names: set[str], label: str | None = None,
                         refs: References | None = None) -> list[Problem]:
    """Checks mirror/annotations.json: known cameras and bars, 4 corners of 2 finite numbers.

    `cameras`: the capture's valid cameras by name (corners are checked against their image
    size); `refs`: the names the capture carries and why some may be missing (from
    `validate_document`; default: exactly `cameras` and `bar_names`)."""
    label = label or str(path)
    doc, problems = _load_json(path, label)
    if doc is None:
        return problems
    ck = _Checker(label, refs if refs is not None else References.of(camera=set(cameras), bar=set(bar_names)))
    if not ck.obj("", doc, ("version",), ("sphere", "corners")):
        return ck.problems
    if doc.get("version") != ANNOTATIONS_VERSION:
        ck.error("version", f"is {_describe(doc.get('version'))}", f"{ANNOTATIONS_VERSION}")
    for cam, s in (doc.get("sphere") or {}).items():
        p = f"sphere.{cam}"
        if not ck.refer(p, cam, "camera", "a camera of the capture"):
            continue
        if ck.obj(p, s, ("center", "radius")):
            c = s.get("center")
            if not (isinstance(c, list) and len(c) == 2 and all(_is_number(x) for x in c)):
                ck.error(f"{p}.center", f"is {_describe(c)}", "[u, v] in pixels")
            ck.number(f"{p}.radius", s.get("radius"), 0, lo_open=True, what="a radius in pixels")
    for cam, per_bar in (doc.get("corners") or {}).items():
        p = f"corners.{cam}"
        if not ck.refer(p, cam, "camera", "a camera of the capture"):
            continue
        if not isinstance(per_bar, dict):
            ck.error(p, f"is {_describe(per_bar)}", "an object mapping bar names to 4 corners")
            continue
        size = (cameras[cam]["width"], cameras[cam]["height"]) if cam in cameras else None
        for bar, quad in per_bar.items():
            q = f"{p}.{bar}"
            if not ck.refer(q, bar, "bar", "a name from bars[]"):
                continue
            if not (isinstance(quad, list) and len(quad) == 4 and all(
                    isinstance(c, list) and len(c) == 2 and all(_is_number(x) for x in c) for c in quad)):
                ck.error(q, f"is {_describe(quad)}", "4 corners [[u0, v0], ..., [u3, v3]] of finite numbers")
                continue
            if size is None:  # an invalid camera: its own error says why
                continue
            w, h = size
            outside = [k for k, (u, v) in enumerate(quad) if not (-0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5)]
            if outside:
                ck.warn(q, f"corner {outside[0]} lies outside the {w}x{h} image")
    return order_problems(ck.problems)


def _check_file(root: Path, label: str, json_path: str, rel: str, camera: dict | None, deep: bool,
                kind: str) -> list[Problem]:
    """`rel`: a path `_Checker.relpath` returned."""
    p = Path(native_path(root, rel))
    if not p.is_file():
        return [Problem(label, json_path, f"file {rel!r} not found", "an existing file")]
    if kind != "image":
        return []

    size = (int(camera["width"]), int(camera["height"])) if camera else None
    if deep:
        issues = exr.check_image(p, expected_size=size, label=f"camera {camera['name']}" if camera else None)
    else:
        try:
            info = exr.exr_info(p)
        except FaceLightError as err:
            return [Problem(label, json_path, f"{rel}: {err.message}")]
        issues = [] if size is None or (info.width, info.height) == size else [
            f"is {info.width}x{info.height}, expected {size[0]}x{size[1]} (camera {camera['name']})"]
    return [Problem(label, json_path, f"{rel}: {msg}") for msg in issues]


def validate_document(doc: Any, root: Path, label: str, deep: bool = True, check_files: bool = True) -> list[Problem]:
    """Every problem of a parsed capture document (and, with check_files, of its files)."""
    ck = _Checker(label)
    if not ck.obj("", doc, ("format", "version", "cameras", "bars", "mesh", "frames"), ("mirror_sphere", "ground_truth")):
        return ck.problems
    if doc.get("format") != FORMAT_NAME:
        ck.error("format", f"is {_describe(doc.get('format'))}", f'"{FORMAT_NAME}"')
    version = doc.get("version")
    if isinstance(version, int) and not isinstance(version, bool) and version > FORMAT_VERSION:
        ck.error("version", f"is {version}, newer than this FaceLight reads", f"{FORMAT_VERSION} (update FaceLight)")
        return ck.problems
    if version != FORMAT_VERSION:
        ck.error("version", f"is {_describe(version)}", f"{FORMAT_VERSION}")
    cameras = _check_cameras(ck, doc.get("cameras"))
    bar_names = _check_bars(ck, doc.get("bars"))
    files: list[tuple[str, str, dict | None]] = []  # (json path, relpath, camera) of images
    other_files: list[tuple[str, str]] = []

    ms = doc.get("mirror_sphere")
    annotations_rel = None
    if ms is not None and ck.obj("mirror_sphere", ms, ("radius", "images"), ("annotations",)):
        ck.number("mirror_sphere.radius", ms.get("radius"), 0, 10, lo_open=True, what="a radius in metres")
        if "images" in ms:
            _check_image_map(ck, "mirror_sphere.images", ms["images"], cameras, files)
        ann = ms.get("annotations")
        if ann is not None:
            annotations_rel = ck.relpath("mirror_sphere.annotations", ann)

    mesh = ck.relpath("mesh", doc.get("mesh"))

    frames = doc.get("frames")
    if not isinstance(frames, list) or not frames:
        ck.error("frames", f"is {_describe(frames)}", "a non-empty list of frames")
        ck.refs.lists["frame"] = "frames is " + ("missing" if "frames" in ck.absent else "invalid")
    else:
        seen: set[str] = set()
        for i, f in enumerate(frames):
            p = f"frames[{i}]"
            valid = ck.obj(p, f, ("name", "lights_on", "images"))
            ck.entry_name("frame", p, f)
            if not valid:
                continue
            ck.unique_name(f"{p}.name", f.get("name"), seen, "frame")
            if "lights_on" in f:
                _check_lights_on(ck, f"{p}.lights_on", f["lights_on"])
            if "images" in f:
                _check_image_map(ck, f"{p}.images", f["images"], cameras, files)

    gt = doc.get("ground_truth")
    if gt is not None and ck.obj("ground_truth", gt, ("lights", "maps"), ("params", "noise_twin")):
        if lights := ck.relpath("ground_truth.lights", gt.get("lights")):
            other_files.append(("ground_truth.lights", lights))
        maps = gt.get("maps")
        if isinstance(maps, dict):
            for k, rel in maps.items():
                if posix := ck.relpath(f"ground_truth.maps.{k}", rel):
                    files.append((f"ground_truth.maps.{k}", posix, None))
        else:
            ck.error("ground_truth.maps", f"is {_describe(maps)}", "an object of map paths")
        if gt.get("params") is not None and not isinstance(gt.get("params"), dict):
            ck.error("ground_truth.params", f"is {_describe(gt.get('params'))}", "an object")
        twin = gt.get("noise_twin")  # the pair photos rendered again with another seed (facelight_addon.synth)
        if twin is not None and ck.obj("ground_truth.noise_twin", twin, ("images",), ("seed", "samples")):
            if isinstance(twin.get("images"), dict):
                for name, imgs in twin["images"].items():
                    p = f"ground_truth.noise_twin.images.{name}"
                    if not ck.refer(p, name, "frame", "a frame of the capture"):
                        continue
                    _check_image_map(ck, p, imgs, cameras, files)
            elif "images" in twin:
                ck.error("ground_truth.noise_twin.images", f"is {_describe(twin['images'])}",
                         "an object mapping frame names to camera image maps")

    problems = ck.problems
    if not check_files:
        return order_problems(problems)
    for json_path, rel, cam in files:
        problems += _check_file(root, label, json_path, rel, cam, deep, "image")
    for json_path, rel in other_files:
        problems += _check_file(root, label, json_path, rel, None, deep, "other")
    if mesh is not None:
        mp = Path(native_path(root, mesh))
        if not mp.is_file():
            problems.append(Problem(label, "mesh", f"file {mesh!r} not found", "an OBJ file"))
        else:
            try:
                m = load_obj(mp)
                problems += [Problem(label, "mesh", f"{mesh}: {msg}") for msg in m.validate()]
            except FaceLightError as err:
                problems.append(Problem(label, "mesh", str(err)))
    if annotations_rel is not None:
        ap = Path(native_path(root, annotations_rel))
        if ap.is_file():
            problems += validate_annotations(ap, cameras, bar_names, label=str(root / annotations_rel), refs=ck.refs)
        else:
            problems.append(Problem(label, "mirror_sphere.annotations", f"file {annotations_rel!r} not found",
                                    "an existing annotations file, or null"))
    return order_problems(problems)


def capture_file(path: str | Path) -> Path:
    """`capture.json` of a capture folder, or the file itself."""
    path = Path(path)
    return path / CAPTURE_FILE if path.is_dir() or path.suffix != ".json" else path


def validate_capture(path: str | Path, deep: bool = True) -> list[Problem]:
    """All problems of a capture (errors and warnings). `deep` also reads every image's pixels."""
    f = capture_file(path)
    label = str(f)
    if not f.parent.is_dir():
        return [Problem(str(f.parent), "", "capture folder not found")]
    doc, problems = _load_json(f, label)
    if doc is None:
        return problems
    return validate_document(doc, f.parent, label, deep=deep)


def _posix_paths(doc: dict) -> dict:
    """A copy of a valid capture document with every path in its normalised `/` form: what
    `Capture` holds and `save_capture` writes, whichever OS or tool wrote the paths."""
    doc = copy.deepcopy(doc)

    def fix(images: dict) -> dict:
        return {k: capture_relpath(v).as_posix() for k, v in images.items()}

    doc["mesh"] = capture_relpath(doc["mesh"]).as_posix()
    ms = doc.get("mirror_sphere")
    if ms:
        ms["images"] = fix(ms["images"])
        if ms.get("annotations") is not None:
            ms["annotations"] = capture_relpath(ms["annotations"]).as_posix()
    for f in doc["frames"]:
        f["images"] = fix(f["images"])
    gt = doc.get("ground_truth")
    if gt:
        gt["lights"], gt["maps"] = capture_relpath(gt["lights"]).as_posix(), fix(gt["maps"])
        if gt.get("noise_twin"):
            gt["noise_twin"]["images"] = {n: fix(i) for n, i in gt["noise_twin"]["images"].items()}
    return doc


def _build(doc: dict, root: Path, problems: list[Problem]) -> Capture:
    doc = _posix_paths(doc)
    cams = [
        Camera(
            name=c["name"], width=c["width"], height=c["height"], K=c["K"],
            world_to_camera=c["world_to_camera"], distortion=c.get("distortion") or np.zeros(5),
            polarizer_angle_deg=None if c.get("polarizer") is None else float(c["polarizer"]["angle_deg"]),
        )
        for c in doc["cameras"]
    ]
    bars = [Bar(b["name"], float(b["width"]), float(b["height"]), b.get("polarizer_axis")) for b in doc["bars"]]
    ms = doc.get("mirror_sphere")
    sphere = MirrorSphere(float(ms["radius"]), dict(ms["images"]), ms.get("annotations")) if ms else None
    frames = [Frame(f["name"], f["lights_on"] if f["lights_on"] == "all" else list(f["lights_on"]), dict(f["images"]))
              for f in doc["frames"]]
    return Capture(root, cams, bars, sphere, doc["mesh"], frames, doc.get("ground_truth"), problems)


def load_capture(path: str | Path, deep: bool = False) -> Capture:
    """Typed capture; raises CaptureInvalid listing every error. Images are checked for size
    (header) always and for NaN pixels only with `deep` (reading them later checks anyway)."""
    f = capture_file(path)
    problems = validate_capture(f, deep=deep)
    if any(p.severity == "error" for p in problems):
        raise CaptureInvalid(problems)
    doc = json.loads(f.read_text(encoding="utf-8"))
    return _build(doc, f.parent, problems)


def save_capture(data: dict | Capture, folder: str | Path) -> Path:
    """Write capture.json atomically (after checking the document's structure, not its files),
    every path `/`-separated whichever OS runs this."""
    folder = Path(folder)
    doc = data.to_dict() if isinstance(data, Capture) else data
    label = str(folder / CAPTURE_FILE)
    errors = [p for p in validate_document(doc, folder, label, check_files=False) if p.severity == "error"]
    if errors:
        raise CaptureInvalid(errors)
    return write_json_atomic(folder / CAPTURE_FILE, _posix_paths(doc))
