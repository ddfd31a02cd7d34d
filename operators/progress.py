"""Progress an artist reads, made from the core's progress callbacks in this one place.

The core reports progress as text: `fit.run_fit(progress=f)` calls f(fraction, message) with
messages such as "level 256: tile 2/4" or "level 256: 256/0 iteration 5: cost 2.65468e+06";
`calibrate.run_calibrate(progress=f)` calls f(message) ("geometry from 96 corners in 3 views").
`compare_render.run_compare(progress=f)` (the `compare` command's stderr, "facelight: " cut off)
says "compare: render cam00 diffuse (120x160, 32 spp)".
Here each message becomes a `Progress`: the fraction done, the stage id and a line such as

    Fitting 256² (level 1 of 2) · tile 2 of 4 · solving, iteration 5 · 40 %
    Reconstructing (step 2 of 3) · outline refinement · 6 %

Stage ids are the names the command line's outputs use for the same stages: fit.json's `stages`
and a level's parts (`bake_visibility`, `specular_pass`, `terms`, `solve`, ...), lights.json's
`calibration.timings_s` keys without `_s` (`detect`, `geometry_corners`, `geometry_outlines`,
`intensity`, ...). `STAGES` gives each its words; the panels' stage-time lists use the same.
No bpy here: the readers run in the worker thread.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

#: Stage id -> the words shown for it (the progress line and the panels' stage times).
STAGES = {
    # the appearance fit (fit.json "stages", and the parts of a "level R" stage)
    "load": "loading",
    "fresnel_grid": "Fresnel lattice",
    "bake_visibility": "baking texels",
    "specular_pass": "roughness",
    "sss": "subsurface",
    "photo_noise": "photo noise",
    "shadows": "shadow rays",
    "photos": "photo samples",
    "terms": "lighting terms",
    "specular_reexpand": "re-expansion",
    "solve": "solving",
    "write": "writing maps",
    "total": "total",
    # the light reconstruction (lights.json calibration.timings_s)
    "detect": "corner detection",
    "naming": "bar naming",
    "geometry_corners": "bars from corners",
    "geometry_outlines": "outline refinement",
    "intensity": "intensities",
    "envmap": "env map",
    "preview": "previews",
    "overlay": "overlay outlines",  # the add-on's own last step: the reprojected bars for the overlay
    # the comparison (compare.json "seconds" keys)
    "start": "starting Blender",
    "scene": "building the scene",
    "render_diffuse": "diffuse render",
    "render_specular": "specular render",
    "compose": "composing",
}


def stage_label(stage_id: str) -> str:
    """The words for a stage id ("level 512" -> "level 512²"); an unknown id as it is."""
    m = re.fullmatch(r"level (\d+)", stage_id)
    if m:
        return f"level {m.group(1)}²"
    return STAGES.get(stage_id, stage_id.replace("_", " "))


@dataclass(frozen=True)
class Progress:
    fraction: float  # 0..1, never less than the one before
    stage: str | None  # a STAGES id (None: a message this module does not know)
    text: str  # the line without the percentage

    def line(self) -> str:
        """The whole line, with the percentage (status bar, background mode's output)."""
        return f"{self.text} · {100 * self.fraction:.0f} %"


def _plural(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


class FitProgress:
    """Reads run_fit's (fraction, message) calls for a fit of `levels` (fit.levels_for)."""

    _LEVEL = re.compile(r"level (\d+): (.*)")
    _TILE = re.compile(r"tile (\d+)/(\d+)")
    _SPECULAR = re.compile(r"specular pass on (\d+) texels")
    _ITERATION = re.compile(r"\d+/(\d+) iteration (\d+): cost .*")
    _SEARCH = re.compile(r"roughness search on (\d+) texels over ([0-9.]+)\.\.([0-9.]+)")

    def __init__(self, levels):
        self.levels = [int(r) for r in levels] or [0]
        self.level = self.levels[0]
        self.tile = ""
        self.fraction = 0.0

    def start(self) -> Progress:
        return Progress(0.0, "load", "Fitting · loading the capture")

    def update(self, fraction: float, message: str) -> Progress:
        self.fraction = max(self.fraction, min(max(float(fraction), 0.0), 1.0))
        stage, detail = None, message.strip()
        m = self._LEVEL.fullmatch(detail)
        if m:
            level, detail = int(m.group(1)), m.group(2)
            if level != self.level:
                self.level, self.tile = level, ""
        m_tile, m_spec = self._TILE.fullmatch(detail), self._SPECULAR.fullmatch(detail)
        m_iter, m_search = self._ITERATION.fullmatch(detail), self._SEARCH.fullmatch(detail)
        if detail == "bake":
            stage, detail = "bake_visibility", STAGES["bake_visibility"]
        elif m_spec:
            stage, detail = "specular_pass", f"specular pass on {m_spec.group(1)} texels"
        elif m_search:
            stage = "specular_pass"
            detail = f"searching the roughness {m_search.group(2)}-{m_search.group(3)}"
        elif m_tile:
            self.tile = f"tile {m_tile.group(1)} of {m_tile.group(2)}"
            stage, detail = "terms", f"{self.tile} · {STAGES['terms']}"
        elif m_iter:
            pass_no, it = int(m_iter.group(1)) + 1, int(m_iter.group(2))
            step = f"solving, pass {pass_no} iteration {it}" if pass_no > 1 else f"solving, iteration {it}"
            stage, detail = "solve", f"{self.tile} · {step}" if self.tile else step
        n = len(self.levels)
        k = self.levels.index(self.level) + 1 if self.level in self.levels else 1
        head = f"Fitting {self.level}²" + (f" (level {k} of {n})" if n > 1 else "")
        return Progress(self.fraction, stage, f"{head} · {detail}")


class CalibrateProgress:
    """Reads run_calibrate's progress messages, for a run with the stages `options` enables
    (calibrate.CalibrateOptions: `detect`, `outline`)."""

    #: (stage id, how the core's message starts, share of the run time on the sample capture).
    #: The outline refinement dominates; the share sets the progress bar at each stage's start.
    _STEPS = (("detect", "detecting bar corners", 0.05), ("geometry_corners", "geometry from", 0.06),
              ("geometry_outlines", "refining against the reflections' outlines", 0.72),
              ("intensity", "calibrating point-light intensities", 0.17))

    def __init__(self, options):
        self.steps = [(sid, start, w) for sid, start, w in self._STEPS
                      if (sid != "geometry_outlines" or options.outline) and (sid != "detect" or options.detect)]
        self.stage = None
        self.fraction = 0.0

    def start(self) -> Progress:
        return Progress(0.0, "load", "Reconstructing · loading the capture")

    def _at(self, stage: str) -> Progress:
        ids = [s for s, _, _ in self.steps]
        if stage in ids:
            k = ids.index(stage)
            total = sum(w for _, _, w in self.steps)
            self.fraction = max(self.fraction, sum(w for _, _, w in self.steps[:k]) / total)
            head = f"Reconstructing (step {k + 1} of {len(ids)})"
        else:
            head = "Reconstructing"
        return Progress(self.fraction, stage, f"{head} · {STAGES.get(stage, stage)}")

    def update(self, message: str) -> Progress:
        text = message.strip()
        for sid, start, _ in self.steps:
            if text.startswith(start):
                self.stage = sid
                return self._at(sid)
        if text.startswith("frame naming"):
            self.stage = "naming"
            return self._at("naming")
        if self.stage is not None and (message.startswith("  ") or text.startswith("warning:")):
            return self._at(self.stage)  # a stage's result or warning: the stage goes on
        return Progress(self.fraction, None, f"Reconstructing · {text}")

    def overlay(self) -> Progress:
        """The add-on's last step after the core's run."""
        self.fraction = max(self.fraction, 0.99)
        return Progress(self.fraction, "overlay", f"Reconstructing · {STAGES['overlay']}")


class CompareProgress:
    """Reads the `compare` command's progress messages (run_compare's, one camera)."""

    _RENDER = re.compile(r"compare: render (\S+) (diffuse|specular) \((\d+x\d+), (\d+) spp\)")
    _RESULT = re.compile(r"compare: (\S+): RMSE ([0-9.]+) % of the photo mean, bias ([-+0-9.]+) %.*")
    #: Share of the run done when each stage starts (the two renders take nearly all of it).
    _AT = {"start": 0.0, "scene": 0.05, "render_diffuse": 0.1, "render_specular": 0.5, "compose": 0.9}

    def __init__(self):
        self.fraction = 0.0

    def _at(self, stage: str, detail: str, fraction: float | None = None) -> Progress:
        self.fraction = max(self.fraction, self._AT.get(stage, 0.0) if fraction is None else fraction)
        return Progress(self.fraction, stage, f"Comparing · {detail}")

    def start(self) -> Progress:
        return self._at("start", STAGES["start"])

    def update(self, message: str) -> Progress:
        text = message.strip()
        if text.startswith("compare: building the scene"):
            return self._at("scene", STAGES["scene"])
        m = self._RENDER.fullmatch(text)
        if m:
            stage = f"render_{m.group(2)}"
            return self._at(stage, f"{m.group(1)} {STAGES[stage]} ({m.group(3)}, {m.group(4)} samples)")
        m = self._RESULT.fullmatch(text)
        if m:
            return self._at("compose", f"{m.group(1)}: RMSE {m.group(2)} %, bias {m.group(3)} %", 0.95)
        if text.startswith("compared "):
            return self._at("compose", "done", 1.0)
        return Progress(self.fraction, None, f"Comparing · {text}")
