"""The batch manifest (JSON or TOML): which captures, and what to run on each. A malformed entry
is refused with one line naming the file and the entry (`captures[2].fits[0].model`).

    version = 1
    [defaults]                      # every capture's, unless it says otherwise
    steps = ["validate", "calibrate", "fit", "compare", "report"]
    fits = [{model = "polarized", resolution = 256}]
    holdout = ["pair12"]
    [[lights]]                      # a calibration shared by a day of captures under one rig
    name = "day1"
    capture = "captures/take01"     # calibrated once, from this capture's mirror photos
    [[captures]]
    path = "captures/take01"        # relative to the manifest
    lights = "day1"                 # or "calibrate" (its own, the default) or a lights.json path
    [[captures]]
    path = "captures/take02"
    lights = "day1"
    fits = [{model = "full", resolution = 512}]

Folder and file paths are relative to the manifest or absolute, and read as this OS reads them;
on Linux and macOS a `\\` is the separator it is on Windows, and a Windows drive or UNC path is
refused (base.paths.foreign_path: the manifest may come from a Windows machine).
"""

from __future__ import annotations

import json
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from ..appearance.fit.options import MODELS
from ..base.errors import FaceLightError
from ..base.paths import BadPath, file_name_problem, foreign_path

STEPS = ("validate", "calibrate", "fit", "compare", "report")
NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


@dataclass(frozen=True)
class FitSpec:
    model: str
    resolution: int
    holdout: tuple[str, ...] = ()

    @property
    def key(self) -> str:
        return f"{self.model}_{self.resolution}"


@dataclass(frozen=True)
class CaptureSpec:
    name: str
    path: Path
    steps: tuple[str, ...]
    lights: str  # "calibrate", a shared calibration's name, or a lights.json path
    fits: tuple[FitSpec, ...]
    compare_frame: str | None = None
    samples: int = 16


@dataclass(frozen=True)
class SharedLights:
    name: str
    capture: Path


@dataclass
class Manifest:
    path: Path
    captures: list[CaptureSpec] = field(default_factory=list)
    lights: dict[str, SharedLights] = field(default_factory=dict)


def _bad(path, where: str, what: str) -> FaceLightError:
    return FaceLightError(f"batch manifest: {where}: {what}", str(path))


def _read(path: Path) -> dict:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FaceLightError("batch manifest: no such file", str(path)) from None
    except (OSError, UnicodeDecodeError) as e:
        raise FaceLightError(f"batch manifest: cannot read it ({e})", str(path)) from None
    try:
        doc = tomllib.loads(text) if path.suffix.lower() == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
        raise FaceLightError(f"batch manifest: not valid {'TOML' if path.suffix.lower() == '.toml' else 'JSON'} "
                             f"({e})", str(path)) from None
    if not isinstance(doc, dict):
        raise _bad(path, "top level", "must be a table/object")
    return doc


def _local(path, where: str, base: Path, value: str) -> Path:
    """A path of the manifest, resolved against its folder (`foreign_path`)."""
    try:
        return (base / foreign_path(value)).resolve()
    except BadPath as e:
        raise _bad(path, where, str(e)) from None


def _fits(path, where, value, holdout) -> tuple[FitSpec, ...]:
    if not isinstance(value, list) or not value:
        raise _bad(path, where, "must be a non-empty list of {model, resolution}")
    out = []
    for i, f in enumerate(value):
        w = f"{where}[{i}]"
        if not isinstance(f, dict):
            raise _bad(path, w, "must be a table/object with model and resolution")
        unknown = set(f) - {"model", "resolution", "holdout"}
        if unknown:
            raise _bad(path, f"{w}.{sorted(unknown)[0]}", "unknown field (model, resolution, holdout)")
        model = f.get("model", "polarized")
        if model not in MODELS:
            raise _bad(path, f"{w}.model", f"{model!r} is not a model ({', '.join(MODELS)})")
        R = f.get("resolution", 512)
        if not isinstance(R, int) or isinstance(R, bool) or R < 256 or R > 4096 or R & (R - 1):
            raise _bad(path, f"{w}.resolution", f"{R!r} is not a power of two in 256..4096")
        ho = f.get("holdout", holdout)
        if not isinstance(ho, list) or not all(isinstance(x, str) for x in ho):
            raise _bad(path, f"{w}.holdout", "must be a list of frame names")
        out.append(FitSpec(model, R, tuple(ho)))
    keys = [f.key for f in out]
    if len(set(keys)) != len(keys):
        raise _bad(path, where, "two fits with the same model and resolution")
    return tuple(out)


def load_manifest(path) -> Manifest:
    """The manifest at `path`, checked; capture paths resolved against its folder."""
    path = Path(path)
    doc = _read(path)
    base = path.parent
    unknown = set(doc) - {"version", "defaults", "lights", "captures"}
    if unknown:
        raise _bad(path, sorted(unknown)[0], "unknown field (version, defaults, lights, captures)")
    if doc.get("version", 1) != 1:
        raise _bad(path, "version", f"{doc.get('version')!r}: this FaceLight reads version 1")
    d = doc.get("defaults", {})
    if not isinstance(d, dict):
        raise _bad(path, "defaults", "must be a table/object")
    m = Manifest(path.resolve())
    for i, s in enumerate(doc.get("lights", []) or []):
        w = f"lights[{i}]"
        if not isinstance(s, dict) or not isinstance(s.get("name"), str) or not NAME.match(s["name"]):
            raise _bad(path, f"{w}.name", "each shared calibration needs a name (letters, digits, _ . -)")
        if not isinstance(s.get("capture"), str):
            raise _bad(path, f"{w}.capture", "the capture whose mirror photos calibrate it")
        if problem := file_name_problem(s["name"]):  # its calibration gets a folder of that name
            raise _bad(path, f"{w}.name", problem)
        if any(n.casefold() == s["name"].casefold() for n in m.lights):
            raise _bad(path, f"{w}.name", f"{s['name']!r} is defined twice (names are compared ignoring case: "
                                          "one folder on Windows and macOS)")
        m.lights[s["name"]] = SharedLights(s["name"], _local(path, f"{w}.capture", base, s["capture"]))
    caps = doc.get("captures")
    if not isinstance(caps, list) or not caps:
        raise _bad(path, "captures", "must be a non-empty list")
    names = set()
    for i, c in enumerate(caps):
        w = f"captures[{i}]"
        if not isinstance(c, dict):
            raise _bad(path, w, "must be a table/object with a path")
        unknown = set(c) - {"name", "path", "steps", "lights", "fits", "holdout", "compare_frame", "samples"}
        if unknown:
            raise _bad(path, f"{w}.{sorted(unknown)[0]}", "unknown field")
        if not isinstance(c.get("path"), str) or not c["path"]:
            raise _bad(path, f"{w}.path", "the capture folder (relative to the manifest)")
        cpath = _local(path, f"{w}.path", base, c["path"])
        name = c.get("name", cpath.name)
        if not isinstance(name, str) or not NAME.match(name):
            raise _bad(path, f"{w}.name", f"{name!r}: letters, digits, _ . - only")
        if problem := file_name_problem(name):  # OUT/NAME is its folder
            raise _bad(path, f"{w}.name", problem)
        if name.casefold() in names:
            raise _bad(path, f"{w}.name", f"{name!r} is used twice (name the captures; names are compared "
                                          "ignoring case: one folder on Windows and macOS)")
        names.add(name.casefold())
        steps = c.get("steps", d.get("steps", list(STEPS)))
        if not isinstance(steps, list) or not steps or any(s not in STEPS for s in steps):
            bad = next((s for s in steps if s not in STEPS), steps) if isinstance(steps, list) else steps
            raise _bad(path, f"{w}.steps", f"{bad!r} is not a step ({', '.join(STEPS)})")
        lights = c.get("lights", d.get("lights", "calibrate"))
        if not isinstance(lights, str):
            raise _bad(path, f"{w}.lights", "'calibrate', a shared calibration's name or a lights.json path")
        if lights != "calibrate" and lights not in m.lights:
            lp = _local(path, f"{w}.lights", base, lights)
            if not lp.is_file():
                raise _bad(path, f"{w}.lights", f"{lights!r} is neither a shared calibration "
                                                f"({', '.join(m.lights) or 'none defined'}) nor a lights.json file")
            lights = str(lp)
        holdout = c.get("holdout", d.get("holdout", []))
        fits = _fits(path, f"{w}.fits", c.get("fits", d.get("fits", [{"model": "polarized", "resolution": 512}])),
                     holdout)
        samples = c.get("samples", d.get("samples", 16))
        if not isinstance(samples, int) or samples < 1:
            raise _bad(path, f"{w}.samples", "Cycles samples per pixel of the compare: a positive integer")
        frame = c.get("compare_frame", d.get("compare_frame"))
        m.captures.append(CaptureSpec(name, cpath, tuple(s for s in STEPS if s in steps), lights, fits,
                                      frame, samples))
    return m
