"""`calibrate`: from a capture's mirror-sphere photos to `lights.json` (design.md data flow).

Steps, each timed in the record:
1. corners: the capture's annotations, or detected (`--detect`; the capture's own annotations, if
   any, anchor the names of the bars they cover);
2. geometry stage 1: the sphere centre and every annotated bar from corners (lights.solve);
3. geometry stage 2: the sphere and bars refined against the reflections' outlines in every HDR
   mirror photo (lights.outline);
4. point lights (L per bar) and their intensities, by both calibrations (lights.intensity):
   (a) the mirror photo, (b) inverse rendering of the cross-polarized face frames, for the bars
   the frames can tell apart; each bar takes (a), or both weighted by their uncertainties, and a
   bar whose two disagree by more than 15 % takes (a) with a warning (combine_calibrations);
5. the distant baseline: 450 directions from one camera's mirror photo (envmap).
The result is written atomically; a failure leaves an earlier lights.json as it was.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..base.atomic import write_json_atomic
from ..base.errors import FaceLightError
from ..base.progress import Stage, Step, step
from ..io.capture import Capture, load_capture
from ..io.exr import read_exr
from .decisions import Decided, decision_ids
from .decisions import LightDecision as D
from .detect import detect_corners
from .envmap import default_camera, envmap_from_mirror, frontal_axis
from .intensity import BLUR_SPREAD, calibrate_capture
from .model import BarLight, Lights, save_lights
from .naming import apply_names, name_bars_from_frames
from .outline import OutlineOptions, refine_with_outlines
from .preview import write_previews
from .solve import PRIOR_HELD_SHARE, CornerObservations, LightFitOptions, LightFitResult, fit_lights


@dataclass
class CalibrateOptions:
    detect: bool = False  # detect corners in the photos instead of reading annotations
    points_per_bar: int = 10
    outline: bool = True  # stage 2: refine against the reflections' outlines
    faces: bool = True  # intensity calibration (b) from cross-polarized face frames
    disagreement_percent: float = 15.0  # a bar whose (a) and (b) differ by more keeps (a)
    envmap_directions: int = 450
    fit: LightFitOptions = field(default_factory=LightFitOptions)
    outline_options: OutlineOptions = field(default_factory=OutlineOptions)


@dataclass
class CalibrationRecord:
    """What `calibrate` did: the lights, each stage's result, timings and decisions."""

    lights: Lights
    geometry: LightFitResult
    corners_source: str  # "annotations" or "detected"
    naming: dict  # bar -> how its name was assigned
    intensity: dict  # both calibrations and their disagreement
    timings: dict = field(default_factory=dict)
    decisions: list[str] = field(default_factory=list)
    outputs: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)  # what a user must look at (CLI and Blender show them)

    def summary(self) -> str:
        g = self.geometry
        rms = float(np.sqrt(np.mean(g.residuals_px ** 2))) if len(g.residuals_px) else 0.0
        total = sum(self.timings.values())
        return (f"{len(self.lights.bars)} bars ({self.corners_source} corners, stages {'+'.join(g.stages)}): corner RMS "
                f"{rms:.3f} px, condition {g.condition:.3g}, intensities from {self.intensity.get('chosen')}; "
                f"{total:.1f} s; wrote {self.outputs.get('lights')}")


def _mirror_images(capture: Capture) -> dict:
    ms = capture.mirror_sphere
    if ms is None or not ms.images:
        raise FaceLightError("the capture has no mirror-sphere photos to calibrate lights from",
                             str(capture.path("capture.json")) + ": mirror_sphere")
    return {cam: read_exr(capture.path(rel)) for cam, rel in ms.images.items()}


def _read_annotations(capture: Capture) -> dict | None:
    ms = capture.mirror_sphere
    if ms is None or not ms.annotations:
        return None
    return json.loads(capture.path(ms.annotations).read_text(encoding="utf-8"))


def geometry_from_annotations(capture: Capture, annotations: dict, images: dict | None,
                              opts: CalibrateOptions, progress=lambda m: None) -> tuple[LightFitResult, dict]:
    """Stages 1 and 2 on a capture; returns the fit and the timings."""
    timings = {}
    names = [b.name for b in capture.bars]
    sizes = [(b.width, b.height) for b in capture.bars]
    radius = capture.mirror_sphere.radius
    circles = annotations.get("sphere") or {}
    obs = CornerObservations.from_annotations(annotations.get("corners") or {}, capture.cameras, names)
    t = time.perf_counter()
    progress(step(Stage.GEOMETRY_CORNERS, f"geometry from {len(obs)} corners in {len(set(obs.cam.tolist()))} views",
                  corners=len(obs)))
    fit = fit_lights(capture.cameras, names, sizes, radius, obs, circles, opts.fit)
    timings["geometry_corners_s"] = time.perf_counter() - t
    progress(step(Stage.GEOMETRY_CORNERS, f"  {fit.summary()}", result=True))
    if opts.outline and images:
        t = time.perf_counter()
        progress(step(Stage.GEOMETRY_OUTLINES, "refining against the reflections' outlines"))
        fit = refine_with_outlines(fit, capture.cameras, images, radius, circles, opts.outline_options, opts.fit)
        timings["geometry_outlines_s"] = time.perf_counter() - t
        progress(step(Stage.GEOMETRY_OUTLINES, f"  {fit.summary()}", result=True))
    return fit, timings


def geometry_decisions(fit: LightFitResult, opts: CalibrateOptions) -> list[Decided]:
    """What the geometry fit decided, in words for lights.json's `decisions`."""
    out = [Decided(D.CORNER_NOISE,
                   f"corner noise {fit.corner_sigma_px:.3g} px ({fit.corner_sigma_source}): the corners weigh by it")]
    if fit.aim_point is None:
        out.append(Decided(D.NO_NORMAL_PRIOR,
                           "no normal prior: every bar's orientation from its corners (and outlines) alone"))
    else:
        p = ", ".join(f"{v:.3f}" for v in fit.aim_point)
        out.append(Decided(D.NORMAL_PRIOR, f"normal prior: {opts.fit.normal_prior_deg:g}° (standard deviation) about "
                                           f"the direction to ({p}) m, {fit.aim_source}"))
        held = [n for n, e in fit.prior.items() if e["held_by_prior"]]
        if held:
            out.append(Decided(D.PRIOR_HOLDS_BARS,
                               f"the prior holds {len(held)} bar(s) the data alone leave free (they would move more "
                               f"than 10 cm or 10° without it): {', '.join(held)}"))
    tilted = prior_tilted_bars(fit)
    if tilted:
        out.append(Decided(D.PRIOR_SETS_TILT,
                           f"the normal prior sets most of the tilt of {len(tilted)} bar(s) (over "
                           f"{100 * PRIOR_HELD_SHARE:.0f} % of its information; their reflections are too thin or too "
                           f"few to tilt them): {', '.join(tilted)}. Their normals are the prior's aim within "
                           f"{opts.fit.normal_prior_deg:g}°; lights.json `uncertainty` gives each bar's predicted "
                           "error"))
    dropped = (fit.outline or {}).get("dropped") or {}
    if dropped:
        out.append(Decided(D.OUTLINE_DROPPED, f"outline stage dropped for {len(dropped)} bar(s) whose corners it "
                                              f"contradicted, corners-only geometry there: {', '.join(dropped)}"))
    return out


def prior_tilted_bars(fit: LightFitResult) -> list[str]:
    """Bars whose normal takes more than PRIOR_HELD_SHARE of its information from the prior."""
    return [n for n, u in fit.uncertainty.items() if (u.get("normal_prior_share") or 0.0) > PRIOR_HELD_SHARE]


#: a bar is flagged when its corner residual is this many times the bars' median
RESIDUAL_OUTLIER_FACTOR = 2.0
#: ... and above this many pixels: below a tenth of a pixel a residual is the corners' own noise
#: (exact or sub-pixel-refined corners), not a misplaced bar. Without it, exact annotations
#: (median residual ~1e-5 px) flagged bars at a few hundredths of a pixel as "46043x the median"
RESIDUAL_OUTLIER_FLOOR_PX = 0.1


def residual_outliers(residuals_px: dict[str, float], factor: float = RESIDUAL_OUTLIER_FACTOR,
                      floor_px: float = RESIDUAL_OUTLIER_FLOOR_PX) -> tuple[float, dict[str, str]]:
    """The bars' median corner residual, and {bar: why} for each bar whose residual is above
    `factor` x that median and above `floor_px`."""
    vals = np.array([float(v) for v in residuals_px.values()], dtype=np.float64)
    med = float(np.median(vals)) if vals.size else 0.0
    limit = max(factor * med, floor_px)
    return med, {n: (f"{v / med:.1f}x the median residual" if med > 0 else f"{v:.2f} px residual")
                 for n, v in residuals_px.items() if float(v) > limit}


def mirror_blur_decisions(mirror) -> list[Decided]:
    """What calibration (a) did with each blurred view it used (its per-camera record)."""
    cams = (mirror.diagnostics or {}).get("cameras") or {}
    shared = sorted(n for n, d in cams.items() if d.get("shared_by") == "blurred coverage")
    out = []
    if shared:
        top = max(float(cams[n].get("blur_fitted_px") or 0.0) for n in shared)
        out.append(Decided(D.MIRROR_BLURRED_SHARES, f"mirror calibration (a) shared each pixel among the bars by their "
                           f"blurred coverage in {', '.join(shared)} (blur up to {top:.2f} px, reaching "
                           f"{BLUR_SPREAD:g} x it further): by nearest ray a pair's blurred light was split up to "
                           "4-6 % wrong"))
    out += [Decided(D.MIRROR_BLUR_NOTE, f"mirror calibration (a), {n}: {d['blur_note']}")
            for n, d in sorted(cams.items()) if d.get("blur_note")]
    return out


def lights_from_fit(fit: LightFitResult, capture: Capture, points_per_bar: int) -> Lights:
    """Bars with L point lights each (intensities zero until calibrated), in capture order."""
    bars = []
    for b in capture.bars:
        rect = fit.rectangles.get(b.name)
        if rect is None:
            continue
        pos = rect.sample_points(points_per_bar)
        extra = {"condition": fit.bar_condition.get(b.name)}
        if b.name in fit.uncertainty:  # null: not fixed by the data
            extra["uncertainty"] = dict(fit.uncertainty[b.name])
        if b.name in fit.edge_rms_px:
            extra["edge_residual"] = fit.edge_rms_px[b.name]
        bars.append(BarLight(b.name, rect, pos, np.zeros((len(pos), 3)), fit.bar_rms_px.get(b.name, 0.0), extra))
    return Lights(fit.sphere_center.copy(), capture.mirror_sphere.radius, bars)


def _detected_corners(capture, images: dict, given: dict | None, out: Path, progress, timings: dict,
                      decisions: list) -> tuple[dict, dict, dict | None, list[str]]:
    """`calibrate --detect`: the corners from the detector, named (the capture's own annotations
    anchor the bars they cover; frames that light subsets name the rest), written beside
    lights.json for review. Returns (annotations, {bar: naming source}, the frame naming record,
    warnings)."""
    frame_naming = None
    naming_warnings: list[str] = []
    t = time.perf_counter()
    progress(step(Stage.DETECT, f"detecting bar corners in {len(images)} mirror photos", photos=len(images)))
    # the capture's own annotations anchor the names of the bars they cover, and their sphere
    # circles help where the photos show no outline (a black synthetic sphere)
    hint = (given or {}).get("sphere") or None
    detection = detect_corners(images, capture.cameras, capture.mirror_sphere.radius,
                               [b.name for b in capture.bars], bar_sizes=[(b.width, b.height) for b in capture.bars],
                               annotations=given, sphere_hint=hint)
    timings["detect_s"] = time.perf_counter() - t
    if not any(len(b.corners) >= 2 for b in detection.bars):
        rejected = sum(len(v.get("rejected", [])) for v in (detection.report.get("views") or {}).values())
        raise FaceLightError(f"--detect found no bar reflections in the {len(images)} mirror photos "
                             f"({rejected} candidate blobs rejected; reflections need to be a few pixels wide): "
                             "annotate the corners in Blender instead")
    if any(f.lights_on != "all" for f in capture.frames):
        t = time.perf_counter()
        names_from_frames = name_bars_from_frames(capture, detection, progress=progress)
        apply_names(detection, names_from_frames)
        frame_naming = names_from_frames.to_dict()
        timings["naming_s"] = time.perf_counter() - t
    else:
        decisions.append(Decided(D.NAMED_BY_POSITION, "no frame lights a subset of the bars: detected bars named by "
                                                      "position order"))
    annotations = detection.annotations
    naming = {bar.name: bar.naming for bar in detection.bars if bar.name}
    unplaced = [bar.unplaced for bar in detection.bars if bar.name is None and bar.unplaced]
    if not naming:
        raise FaceLightError(f"--detect found {len(unplaced)} bars in the mirror photos but could name none of "
                             f"them ({unplaced[0] if unplaced else 'no name left'}): annotate one bar in Blender "
                             "and run again")
    if unplaced:  # a name it cannot be sure of is not written: the bar is left out, and said so
        naming_warnings.append(f"{len(unplaced)} detected bars were left unnamed and out of lights.json: "
                               f"{unplaced[0]}")
    ann_out = out.parent / "annotations.detected.json"
    write_json_atomic(ann_out, annotations)
    decisions.append(Decided(D.CORNERS_DETECTED, f"corners detected automatically; written to {ann_out.name} for "
                                                 "review (the capture's own annotations file is never overwritten)"))
    return annotations, naming, frame_naming, naming_warnings


def _intensities(capture, lights, fit, images: dict, opts: CalibrateOptions, decisions: list, warnings: list):
    """The point lights' intensities (lights.intensity.calibrate_capture): from the faces where
    frames separate the bars, else the mirror; a face calibration that fails falls back to the
    mirror, recorded and warned."""
    blur = fit.blur_px  # the mirror photos' blur, as the outline stage found it
    try:
        report = calibrate_capture(capture, lights, points_per_bar=opts.points_per_bar, faces=opts.faces,
                                   mirror_images=images, disagreement_limit=opts.disagreement_percent / 100.0,
                                   blur_px=blur)
    except (FaceLightError, np.linalg.LinAlgError) as err:
        if not opts.faces:
            raise
        # the face calibration needs enough lit, unshadowed samples per point: fall back to the
        # mirror calibration rather than fail the whole run, and say so
        decisions.append(Decided(D.FACE_CALIBRATION_FAILED, f"face calibration failed ({str(err)[:120]}); "
                                                            "intensities from the mirror photo"))
        warnings.append(f"the face calibration failed ({str(err)[:120]}): every bar keeps the mirror's intensities")
        report = calibrate_capture(capture, lights, points_per_bar=opts.points_per_bar, faces=False,
                                   mirror_images=images, blur_px=blur)
    return report


def run_calibrate(capture_path, out=None, options: CalibrateOptions | None = None, preview: bool = False,
                  progress=lambda m: None) -> CalibrationRecord:
    opts = options or CalibrateOptions()
    timings: dict = {}
    decisions: list[str] = []
    t = time.perf_counter()
    capture = load_capture(capture_path)
    out = Path(out) if out else capture.path("lights.json")
    images = _mirror_images(capture)
    timings["load_s"] = time.perf_counter() - t

    given = _read_annotations(capture)
    naming_warnings: list[str] = []
    frame_naming = None
    if opts.detect:
        annotations, naming, frame_naming, naming_warnings = _detected_corners(capture, images, given, out, progress,
                                                                               timings, decisions)
        source = "detected"
    else:
        if given is None:
            raise FaceLightError("the capture has no corner annotations: annotate them in Blender or run "
                                 "`calibrate --detect`", str(capture.path("capture.json")) + ": mirror_sphere.annotations")
        annotations = given
        naming = {bar: "annotation" for per in (given.get("corners") or {}).values() for bar in per}
        source = "annotations"

    fit, t_geo = geometry_from_annotations(capture, annotations, images, opts, progress)
    timings.update(t_geo)
    decisions += geometry_decisions(fit, opts)
    if fit.skipped_bars:
        decisions.append(Decided(D.BARS_LEFT_OUT, f"bars never annotated or detected, left out: "
                                                  f"{', '.join(fit.skipped_bars)}"))
    if not opts.outline:
        decisions.append(Decided(D.OUTLINES_OFF, "outline refinement switched off: geometry from corners only"))
    lights = lights_from_fit(fit, capture, opts.points_per_bar)

    t = time.perf_counter()
    progress(step(Stage.INTENSITY, "calibrating point-light intensities"))
    warnings: list[str] = list(naming_warnings)
    report = _intensities(capture, lights, fit, images, opts, decisions, warnings)
    timings["intensity_s"] = time.perf_counter() - t
    decisions += mirror_blur_decisions(report.mirror)
    lights = report.lights
    decisions += report.decisions
    warnings += report.warnings
    tilted = prior_tilted_bars(fit)
    if tilted:
        warnings.append(f"the normals of {len(tilted)} of {len(fit.rectangles)} bars are mostly the normal prior's "
                        f"({opts.fit.normal_prior_deg:g}° about the aim point, {fit.aim_source}): their reflections "
                        "do not tilt them; set the aim point to where the rig's bars point, or add views")
    dropped = (fit.outline or {}).get("dropped") or {}
    if dropped:
        warnings.insert(0, f"the outline stage contradicted the corners of {', '.join(dropped)}: those bars keep "
                           "their corners-only geometry (check their annotations and mirror photos)")
    if report.faces is None:
        decisions.append(Decided(D.NO_FACE_CALIBRATION, "no face calibration (no cross-polarized frame that separates "
                                                        "bars, or switched off): intensities from the mirror photo"))
    intensity = report.to_dict()
    for w in warnings:
        progress(Step(f"warning: {w}", None, warning=True))

    t = time.perf_counter()
    with_photo = [c for c in capture.cameras if c.name in images and not c.cross_polarized] or \
        [c for c in capture.cameras if c.name in images]
    axis = frontal_axis(capture.cameras, lights.sphere_center)
    cam = default_camera(with_photo, lights.sphere_center, axis)
    info: dict = {}
    lights.envmap = envmap_from_mirror(cam, images[cam.name], lights.sphere_center, lights.sphere_radius,
                                       opts.envmap_directions, axis=axis, info=info)
    timings["envmap_s"] = time.perf_counter() - t
    decisions.append(Decided(D.DISTANT_BASELINE, f"distant baseline: {opts.envmap_directions} directions from "
                                                 f"{cam.name}'s mirror photo"))

    dropped = (fit.outline or {}).get("dropped") or {}
    for b in lights.bars:
        b.extra["name_source"] = naming.get(b.name, "annotation" if source == "annotations" else "position-order")
        choice = report.choices.get(b.name) or {}
        b.extra["intensity_source"] = choice.get("source", "mirror")
        b.extra["intensity_choice"] = choice.get("reason", "")
        if b.name in fit.prior:
            b.extra["prior"] = fit.prior[b.name]
        if "outlines" in fit.stages:
            b.extra["outline_stage"] = "dropped: " + dropped[b.name]["reason"] if b.name in dropped else "used"
    lights.extra["calibration"] = {
        "corners": source,
        "stages": fit.stages,
        "condition": fit.condition,
        "sphere_residual_px": fit.sphere_residual_px,
        "corner_sigma_px": fit.corner_sigma_px,
        "corner_sigma_source": fit.corner_sigma_source,
        "normal_prior": {"sigma_deg": opts.fit.normal_prior_deg,
                         "aim_point": None if fit.aim_point is None else fit.aim_point.tolist(),
                         "aim_source": fit.aim_source},
        "outline": fit.outline or None,
        "outliers": [{"camera": c, "bar": b, "corner": k, "residual_px": r} for c, b, k, r in fit.outliers],
        "skipped_bars": fit.skipped_bars,
        "intensity": {"chosen": intensity["chosen"], "disagreement_percent": intensity["disagreement_percent"],
                      "disagreement_limit_percent": opts.disagreement_percent, "per_bar": intensity["per_bar"]},
        "frame_naming": frame_naming,
        "timings_s": timings,
        "decisions": decisions,
        "decision_ids": decision_ids(decisions),
        "warnings": warnings,
    }
    save_lights(lights, out)
    record = CalibrationRecord(lights, fit, source, naming, intensity, timings, decisions, {"lights": str(out)},
                               warnings)
    if preview:
        t = time.perf_counter()
        record.outputs["previews"] = [str(p) for p in write_previews(capture, images, annotations, lights,
                                                                      out.parent / "preview")]
        timings["preview_s"] = time.perf_counter() - t
    return record
