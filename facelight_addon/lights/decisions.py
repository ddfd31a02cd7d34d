"""Named calibration decisions: lights.json's `calibration.decisions` are sentences a person reads,
and `calibration.decision_ids` names each with a stable id (`LightDecision`), in the same order.
Tools and tests match on the id; `LIGHT_DECISIONS` is the one table of what each id records.

A `Decided` is a `str` (its words) that carries its id, so lists of decisions stay lists of text.
"""

from __future__ import annotations

from enum import StrEnum


class LightDecision(StrEnum):
    CORNER_NOISE = "corner_noise"
    NO_NORMAL_PRIOR = "no_normal_prior"
    NORMAL_PRIOR = "normal_prior"
    PRIOR_HOLDS_BARS = "prior_holds_bars"
    PRIOR_SETS_TILT = "prior_sets_tilt"
    OUTLINE_DROPPED = "outline_dropped"
    OUTLINES_OFF = "outlines_off"
    BARS_LEFT_OUT = "bars_left_out"
    NAMED_BY_POSITION = "named_by_position"
    CORNERS_DETECTED = "corners_detected"
    MIRROR_BLURRED_SHARES = "mirror_blurred_shares"
    MIRROR_BLUR_NOTE = "mirror_blur_note"
    FACE_FRAMES_LEFT_OUT = "face_frames_left_out"
    FACE_CALIBRATION_SKIPPED = "face_calibration_skipped"
    FACE_CALIBRATION_FAILED = "face_calibration_failed"
    NO_FACE_CALIBRATION = "no_face_calibration"
    DISTANT_BASELINE = "distant_baseline"


#: id -> what the decision records (its sentence in lights.json gives the run's figures)
LIGHT_DECISIONS: dict[LightDecision, str] = {
    LightDecision.CORNER_NOISE: "the corner noise the corners are weighed by, and where it came from",
    LightDecision.NO_NORMAL_PRIOR: "no normal prior: every bar's orientation from its corners (and outlines)",
    LightDecision.NORMAL_PRIOR: "the normal prior's width and aim point, and where the aim came from",
    LightDecision.PRIOR_HOLDS_BARS: "bars the data alone leave free, held by the normal prior",
    LightDecision.PRIOR_SETS_TILT: "bars whose tilt is mostly the normal prior's (their predicted error is recorded)",
    LightDecision.OUTLINE_DROPPED: "bars whose outline stage contradicted their corners: corners-only geometry",
    LightDecision.OUTLINES_OFF: "the outline refinement switched off: geometry from corners only",
    LightDecision.BARS_LEFT_OUT: "bars never annotated or detected, left out of lights.json",
    LightDecision.NAMED_BY_POSITION: "no frame lights a subset of the bars: detected bars named by position order",
    LightDecision.CORNERS_DETECTED: "corners detected automatically and written beside lights.json for review",
    LightDecision.MIRROR_BLURRED_SHARES: "calibration (a) shared blurred views' pixels among bars by their coverage",
    LightDecision.MIRROR_BLUR_NOTE: "what calibration (a) did with one blurred view",
    LightDecision.FACE_FRAMES_LEFT_OUT: "face frames left out of calibration (b): they light bars no frame separates",
    LightDecision.FACE_CALIBRATION_SKIPPED: "calibration (b) skipped: no face frame lights a subset of the bars",
    LightDecision.FACE_CALIBRATION_FAILED: "calibration (b) failed: intensities from the mirror photo",
    LightDecision.NO_FACE_CALIBRATION: "no calibration (b) (no separating cross-polarized frame, or switched off)",
    LightDecision.DISTANT_BASELINE: "the distant baseline's env map: its directions and its camera",
}


class Decided(str):
    """A decision's words, carrying its `id` (a LightDecision)."""

    id: LightDecision

    def __new__(cls, decision: LightDecision, text: str):
        self = super().__new__(cls, text)
        self.id = LightDecision(decision)
        return self


def decision_ids(decisions) -> list[str]:
    """The ids of a list of decisions, in order (None for a plain sentence without one)."""
    return [str(d.id) if isinstance(d, Decided) else None for d in decisions]
