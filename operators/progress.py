"""Progress an artist reads, made from the core's progress callbacks in this one place.

The core reports progress as `facelight_addon.base.progress.Step` messages: text ("level 256: tile
2/4") that also names its `Stage` and carries its figures (level, tile, iteration, ...).
`fit.run_fit(progress=f)` calls f(fraction, step), `calibrate.run_calibrate(progress=f)` calls
f(step). The readers here go by the stage id and the figures, never by the wording. `compare`
runs in a child process and prints its steps as JSON lines (`--progress json`).
Each message becomes a `Progress`: the fraction done, the stage id and a line such as

    Fitting 256² (level 1 of 2) · tile 2 of 4 · solving, iteration 5 · 40 %
    Reconstructing (step 2 of 3) · outline refinement · 6 %

Stage ids are the names the command line's outputs use for the same stages: fit.json's `stages`
and a level's parts (`bake_visibility`, `specular_pass`, `terms`, `solve`, ...), lights.json's
`calibration.timings_s` keys without `_s` (`detect`, `geometry_corners`, `geometry_outlines`,
`intensity`, ...). The core's `STAGE_WORDS` gives each its words; the panels' stage-time lists use
the same. No bpy here: the readers run in the worker thread.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from ..facelight_addon.base.progress import STAGE_WORDS, Stage

#: Stage id -> the words shown for it (the progress line and the panels' stage times)
STAGES = {str(k): v for k, v in STAGE_WORDS.items()}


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
    """Reads run_fit's (fraction, step) calls for a fit of `levels` (fit.levels_for)."""

    def __init__(self, levels):
        self.levels = [int(r) for r in levels] or [0]
        self.level = self.levels[0]
        self.tile = ""
        self.fraction = 0.0

    def start(self) -> Progress:
        return Progress(0.0, "load", "Fitting · loading the capture")

    def update(self, fraction: float, message) -> Progress:
        self.fraction = max(self.fraction, min(max(float(fraction), 0.0), 1.0))
        stage, info = getattr(message, "stage", None), getattr(message, "info", {}) or {}
        level = info.get("level")
        if level is not None and int(level) != self.level:
            self.level, self.tile = int(level), ""
        detail = str(message).strip()
        if stage == Stage.BAKE_VISIBILITY:
            detail = STAGES[stage]
        elif stage == Stage.SPECULAR_PASS and "low" in info:
            detail = f"searching the roughness {info['low']:.2f}-{info['high']:.2f}"
        elif stage == Stage.SPECULAR_PASS:
            detail = f"specular pass on {info['texels']} texels"
        elif stage == Stage.TERMS and "tile" in info:
            self.tile = f"tile {info['tile']} of {info['tiles']}"
            detail = f"{self.tile} · {STAGES[stage]}"
        elif stage == Stage.INDIRECT:
            self.tile = f"tile {info['tile']} of {info['tiles']}"
            detail = f"{STAGES[stage]}, {self.tile} ({info['texels']} concave texels)"
        elif stage == Stage.SOLVE:
            pass_no, it = int(info.get("outer", 0)) + 1, int(info["iteration"])
            step = f"solving, pass {pass_no} iteration {it}" if pass_no > 1 else f"solving, iteration {it}"
            detail = f"{self.tile} · {step}" if self.tile else step
        else:
            stage = None  # a message this reader does not know: said as it is
        n = len(self.levels)
        k = self.levels.index(self.level) + 1 if self.level in self.levels else 1
        head = f"Fitting {self.level}²" + (f" (level {k} of {n})" if n > 1 else "")
        return Progress(self.fraction, None if stage is None else str(stage), f"{head} · {detail}")


class CalibrateProgress:
    """Reads run_calibrate's progress messages, for a run with the stages `options` enables
    (calibrate.CalibrateOptions: `detect`, `outline`)."""

    #: (stage id, share of the run time on the sample capture). The outline refinement dominates;
    #: the share sets the progress bar at each stage's start.
    _STEPS = ((Stage.DETECT, 0.05), (Stage.GEOMETRY_CORNERS, 0.06), (Stage.GEOMETRY_OUTLINES, 0.72),
              (Stage.INTENSITY, 0.17))

    def __init__(self, options):
        off = {Stage.GEOMETRY_OUTLINES} if not options.outline else set()
        off |= {Stage.DETECT} if not options.detect else set()
        self.steps = [(sid, w) for sid, w in self._STEPS if sid not in off]
        self.stage = None
        self.fraction = 0.0

    def start(self) -> Progress:
        return Progress(0.0, "load", "Reconstructing · loading the capture")

    def _at(self, stage: str) -> Progress:
        ids = [s for s, _ in self.steps]
        if stage in ids:
            k = ids.index(stage)
            total = sum(w for _, w in self.steps)
            self.fraction = max(self.fraction, sum(w for _, w in self.steps[:k]) / total)
            head = f"Reconstructing (step {k + 1} of {len(ids)})"
        else:
            head = "Reconstructing"
        return Progress(self.fraction, str(stage), f"{head} · {STAGES.get(stage, stage)}")

    def update(self, message) -> Progress:
        stage, info = getattr(message, "stage", None), getattr(message, "info", {}) or {}
        if stage is not None and not info.get("result"):
            self.stage = stage
            return self._at(stage)
        if self.stage is not None and (stage is not None or info.get("warning")):
            return self._at(self.stage)  # a stage's result or warning: the stage goes on
        return Progress(self.fraction, None, f"Reconstructing · {str(message).strip()}")

    def overlay(self) -> Progress:
        """The add-on's last step after the core's run."""
        self.fraction = max(self.fraction, 0.99)
        return Progress(self.fraction, "overlay", f"Reconstructing · {STAGES['overlay']}")


class CompareProgress:
    """Reads the `compare` command's progress steps (run_compare's, one camera; the child prints
    them with `--progress json`, the core's `step_of_line` turns each line back into a Step)."""

    #: Share of the run done when each stage starts (the two renders take nearly all of it).
    _AT = {"start": 0.0, "scene": 0.05, "render_diffuse": 0.1, "render_specular": 0.5, "compose": 0.9}

    def __init__(self):
        self.fraction = 0.0

    def _at(self, stage: str, detail: str, fraction: float | None = None) -> Progress:
        self.fraction = max(self.fraction, self._AT.get(stage, 0.0) if fraction is None else fraction)
        return Progress(self.fraction, stage, f"Comparing · {detail}")

    def start(self) -> Progress:
        return self._at("start", STAGES["start"])

    def update(self, message) -> Progress:
        stage, info = getattr(message, "stage", None), getattr(message, "info", {}) or {}
        if stage == Stage.SCENE:
            return self._at("scene", STAGES["scene"])
        if stage in (Stage.RENDER_DIFFUSE, Stage.RENDER_SPECULAR):
            return self._at(str(stage), f"{info['camera']} {STAGES[stage]} ({info['width']}x{info['height']}, "
                                        f"{info['samples']} samples)")
        if stage == Stage.COMPOSE and info.get("done"):
            return self._at("compose", "done", 1.0)
        if stage == Stage.COMPOSE and "rmse_pct" in info:
            return self._at("compose", f"{info['camera']}: RMSE {info['rmse_pct']:.1f} %, bias "
                                       f"{info['bias_pct']:+.1f} %", 0.95)
        return Progress(self.fraction, None, f"Comparing · {str(message).strip()}")
