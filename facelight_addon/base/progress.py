"""Named progress stages. The core reports progress as text a person reads ("level 256: tile 2/4");
each message is also a `Step` that says which `Stage` it belongs to and carries its figures, so
the Blender side and batch tools follow a run by id instead of parsing sentences.

A `Step` is a `str` (its text), so printing and logging it is unchanged. The stage ids are the
names fit.json's `stages` and lights.json's `calibration.timings_s` use for the same work;
`STAGE_WORDS` is the one table of the words shown for each.
"""

from __future__ import annotations

import json
from enum import StrEnum


class Stage(StrEnum):
    # the appearance fit (fit.json "stages", and the parts of a "level R" stage)
    LOAD = "load"
    FRESNEL_GRID = "fresnel_grid"
    BAKE_VISIBILITY = "bake_visibility"
    SPECULAR_PASS = "specular_pass"
    SSS = "sss"
    PHOTO_NOISE = "photo_noise"
    SHADOWS = "shadows"
    PHOTOS = "photos"
    TERMS = "terms"
    SPECULAR_REEXPAND = "specular_reexpand"
    SOLVE = "solve"
    INDIRECT = "indirect"  # the full model's indirect pass (its samples and solves)
    WRITE = "write"
    TOTAL = "total"
    # the light reconstruction (lights.json calibration.timings_s, without "_s")
    DETECT = "detect"
    NAMING = "naming"
    GEOMETRY_CORNERS = "geometry_corners"
    GEOMETRY_OUTLINES = "geometry_outlines"
    INTENSITY = "intensity"
    ENVMAP = "envmap"
    PREVIEW = "preview"
    OVERLAY = "overlay"  # the add-on's own last step: the reprojected bars for the overlay
    # the comparison (compare.json "seconds" keys)
    START = "start"
    SCENE = "scene"
    RENDER_DIFFUSE = "render_diffuse"
    RENDER_SPECULAR = "render_specular"
    COMPOSE = "compose"


#: Stage -> the words shown for it (progress lines, the panels' stage-time lists)
STAGE_WORDS: dict[Stage, str] = {
    Stage.LOAD: "loading",
    Stage.FRESNEL_GRID: "Fresnel lattice",
    Stage.BAKE_VISIBILITY: "baking texels",
    Stage.SPECULAR_PASS: "roughness",
    Stage.SSS: "subsurface",
    Stage.PHOTO_NOISE: "photo noise",
    Stage.SHADOWS: "shadow rays",
    Stage.PHOTOS: "photo samples",
    Stage.TERMS: "lighting terms",
    Stage.SPECULAR_REEXPAND: "re-expansion",
    Stage.SOLVE: "solving",
    Stage.INDIRECT: "indirect light",
    Stage.WRITE: "writing maps",
    Stage.TOTAL: "total",
    Stage.DETECT: "corner detection",
    Stage.NAMING: "bar naming",
    Stage.GEOMETRY_CORNERS: "bars from corners",
    Stage.GEOMETRY_OUTLINES: "outline refinement",
    Stage.INTENSITY: "intensities",
    Stage.ENVMAP: "env map",
    Stage.PREVIEW: "previews",
    Stage.OVERLAY: "overlay outlines",
    Stage.START: "starting Blender",
    Stage.SCENE: "building the scene",
    Stage.RENDER_DIFFUSE: "diffuse render",
    Stage.RENDER_SPECULAR: "specular render",
    Stage.COMPOSE: "composing",
}


class Step(str):
    """A progress message: its text, the `stage` it belongs to and its figures (`info`: level,
    tile, iteration, ...). `result` marks a stage's result line, `warning` a warning."""

    stage: Stage | None
    info: dict

    def __new__(cls, text: str, stage: Stage | None = None, **info):
        self = super().__new__(cls, text)
        self.stage = Stage(stage) if stage is not None else None
        self.info = info
        return self

    def to_dict(self) -> dict:
        """The machine-readable form (`--progress json`)."""
        return {"stage": None if self.stage is None else str(self.stage), "text": str(self), **self.info}


def step(stage: Stage, text: str, **info) -> Step:
    return Step(text, stage, **info)


def restep(message, text: str, **more) -> Step:
    """`text` for a message passed on (e.g. prefixed with its level), keeping its stage and figures."""
    stage = getattr(message, "stage", None)
    info = dict(getattr(message, "info", {}) or {})
    info.update(more)
    return Step(text, stage, **info)


#: how a `--progress json` line starts: then one JSON object (stage, text, fraction, figures)
JSON_LINE_PREFIX = "facelight-progress "


def _json_plain(value):
    """A figure JSON cannot write as it is: a numpy scalar as its number, else its text."""
    item = getattr(value, "item", None)
    return item() if callable(item) else str(value)


def json_line(message, fraction: float | None = None) -> str:
    """A progress message as a `--progress json` line (a plain str: its text, stage null)."""
    doc = message.to_dict() if isinstance(message, Step) else {"stage": None, "text": str(message)}
    if fraction is not None:
        doc["fraction"] = round(float(fraction), 4)
    return JSON_LINE_PREFIX + json.dumps(doc, default=_json_plain)


def step_of_line(line: str) -> Step | None:
    """The Step a `--progress json` line holds (None: not such a line). A stage this build does not
    know gives the text alone."""
    if not line.startswith(JSON_LINE_PREFIX):
        return None
    try:
        doc = json.loads(line[len(JSON_LINE_PREFIX):])
    except ValueError:
        return None
    if not isinstance(doc, dict):
        return None
    stage = doc.pop("stage", None)
    text = str(doc.pop("text", ""))
    doc.pop("fraction", None)
    try:
        return Step(text, stage, **doc)
    except ValueError:
        return Step(text)
