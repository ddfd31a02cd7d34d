"""`python -m facelight_addon COMMAND ...`: the headless entry point (docs/cli.md).

Every command prints progress on stderr, exits 0 on success, and on bad input prints one line
`facelight: error: ...` and exits 1 (2 for usage errors), never a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from .appearance.fit import FitOptions, run_fit
from .base.atomic import write_json_atomic
from .base.blender_side import import_blender_side
from .base.errors import FaceLightError
from .base.process import PARENT_ENV, exit_with_parent
from .base.progress import Stage, Step, json_line
from .batch import run_batch
from .bench.fit import run_bench_fit
from .bench.lights import run_bench_lights
from .bench.lights_matrix import run_matrix
from .io.cameras import load_cameras
from .io.capture import count_errors, validate_capture
from .lights.calibrate import CalibrateOptions, run_calibrate
from .report import write_report
from .synth import run_synth

#: how progress is printed: "text" (a line a person reads) or "json" (`--progress json`: one JSON object
#: a line, `facelight-progress {"stage": ..., "text": ..., "fraction": ..., <figures>}`, for tools)
PROGRESS_FORMAT = {"format": "text"}


def progress(message, fraction: float | None = None) -> None:
    if PROGRESS_FORMAT["format"] == "json":
        print(json_line(message, fraction), file=sys.stderr, flush=True)
        return
    text = str(message) if fraction is None else f"{100 * fraction:5.1f} % {message}"
    print(f"facelight: {text}", file=sys.stderr, flush=True)


def parse_floats(text: str, count: int, what: str) -> list[float]:
    """`count` comma-separated finite numbers, or a one-line error naming the option."""
    try:
        vals = [float(v) for v in str(text).split(",")]
    except ValueError:
        vals = []
    if len(vals) != count or not all(v == v and abs(v) != float("inf") for v in vals):
        raise FaceLightError(f"{what} must be {count} comma-separated finite numbers (got {text!r})")
    return vals


# --- commands --------------------------------------------------------------------------------
def cmd_validate(args) -> int:
    t0 = time.perf_counter()
    problems = validate_capture(args.capture, deep=not args.quick)
    errors = [p for p in problems if p.severity == "error"]
    for p in problems:  # structural errors first, consequences after the rest, warnings last
        print(p)
    dt = time.perf_counter() - t0
    if errors:
        progress(f"{count_errors(problems)} in {args.capture} ({dt:.1f} s)")
        return 1
    progress(f"{args.capture} is a valid capture ({len(problems)} warnings, {dt:.1f} s)")
    return 0


def cmd_synth(args) -> int:
    record = run_synth(Path(args.out), preset=args.preset, seed=args.seed, progress=progress,
                       noise_twin=not args.no_noise_twin, skin=args.skin, roughness=args.roughness,
                       subsurface_scale=args.subsurface_scale)
    summary = getattr(record, "summary", None)
    progress(summary() if callable(summary) else f"wrote {args.out}")
    return 0


def cmd_calibrate(args) -> int:
    if not (args.disagreement_limit > 0 and args.disagreement_limit < float("inf")):
        raise FaceLightError(f"--disagreement-limit: a positive percentage (got {args.disagreement_limit})")
    opts = CalibrateOptions(detect=args.detect, points_per_bar=args.points, outline=not args.no_outline,
                            faces=not args.no_faces, disagreement_percent=args.disagreement_limit)
    opts.fit.normal_prior_deg = args.normal_prior_deg or None
    if args.aim_point:
        opts.fit.aim_point = tuple(parse_floats(args.aim_point, 3, "--aim-point"))
    record = run_calibrate(args.capture, out=args.out, options=opts, preview=args.preview, progress=progress)
    progress(record.summary())
    return 0


def cmd_fit(args) -> int:
    opts = FitOptions(model=args.model, resolution=args.resolution, sss=not args.no_sss,
                      holdout=[h for h in (args.holdout or "").split(",") if h],
                      frames=[f for f in args.frames.split(",") if f] if args.frames else None,
                      shadow_samples=args.shadow_samples, normal_prior=args.normal_prior, smoothness=args.smoothness,
                      normal_prior_deg=None if args.normal_prior_deg == 0 else args.normal_prior_deg, alternate=args.alternate,
                      fresnel_per_light=not args.fresnel_per_bar, separation_fresnel=args.separation_fresnel,
                      specular_smoothness=args.specular_smoothness, albedo_smoothness=args.albedo_smoothness,
                      noise_twin=args.noise_twin, indirect_rays=args.indirect_rays,
                      indirect_threshold=args.indirect_threshold, indirect_refreshes=args.indirect_refreshes,
                      indirect_bounces=args.indirect_bounces, indirect_normals=args.indirect_normals,
                      sss_scale=_number_or_estimate(args.sss_scale, "--sss-scale", "a positive number",
                                                    {"auto": "auto", "estimate": None}),
                      specular_prior_sigma=None if args.specular_prior_sigma == 0 else args.specular_prior_sigma)
    opts.roughness = _number_or_estimate(args.roughness, "--roughness", "a number in (0, 1]")
    state = {"last": -1.0}

    def report(fraction, message):  # every tile and bake, else every 2 %
        if fraction - state["last"] >= 0.02 or getattr(message, "stage", None) in (Stage.TERMS,
                                                                                    Stage.BAKE_VISIBILITY):
            state["last"] = fraction
            progress(message, fraction)

    result = run_fit(args.capture, args.lights, opts, args.out, progress=report)
    r = result.report
    progress(f"{r['model']} at {r['resolution']}^2: {r['solved_texels']} texels fitted, re-render error "
             f"{100 * (r['fit_rel_rmse'] or 0):.1f} % (fit frames), "
             + (f"{100 * r['holdout_rel_rmse']:.1f} % (held out), " if r["holdout_rel_rmse"] is not None else "")
             + (f"{100 * r['holdout_rel_rmse_denoised']:.1f} % (held out, photo noise removed), "
                if r.get("holdout_rel_rmse_denoised") is not None else "")
             + _specular_summary(r) + _sss_summary(r)
             + f"{r['total_seconds']:.1f} s, peak {r['peak_memory_bytes'] / 2**30:.2f} GiB; wrote {result.out_dir}")
    return 0


def _number_or_estimate(text, flag: str, expected: str, keywords: dict | None = None):
    """--roughness, --sss-scale: a keyword (`keywords`: word -> option value; by default
    "estimate" -> None, the fit searches the value) or a number (fixed; FitOptions.check tests its
    range). `expected` says which numbers, for the error."""
    keywords = {"estimate": None} if keywords is None else keywords
    word = "estimate" if text is None else str(text).strip().lower()
    if word in keywords:
        return keywords[word]
    try:
        return float(text)
    except ValueError:
        *head, last = [f"'{k}'" for k in keywords]
        raise FaceLightError(f"{flag} must be {', '.join([expected, *head])} or {last} (got {text!r})") from None


def _sss_summary(r: dict) -> str:
    """The CLI's words for a searched subsurface scale ('' when fixed or off)."""
    d = r.get("sss_scale") or {}
    if not d.get("estimated"):
        return ""
    best = d.get("best_scale")
    kept = "" if d.get("taken") or best in (None, 1.0) else f"; {best:.3g} scored best, without evidence"
    return f"SSS scale {d['value']:.3g} (searched on the {d.get('scored_on')}{kept}, {d.get('seconds', 0):.1f} s), "


def _specular_summary(r: dict) -> str:
    """The CLI's words for fit.json's roughness and rho_s prior."""
    rough, prior = r.get("roughness") or {}, r.get("specular_prior") or {}
    out = []
    if rough.get("value") is not None:
        if rough.get("estimated"):
            sig = rough.get("sigma")
            out.append(f"roughness {rough['value']:.4f}" + (f" +- {sig:.2g}" if sig is not None else "")
                       + f" (estimated, {rough.get('evaluations', 0)} evaluations, "
                         f"{(rough.get('seconds') or {}).get('total', 0.0):.1f} s)")
        else:
            out.append(f"roughness {rough['value']:g} (fixed)")
    if prior.get("applied"):
        out.append(f"rho_s prior {prior['mean']:.3f} +- {prior['sigma']:g} on "
                   f"{100 * prior['fallback_share']:.1f} % of the texels")
    elif prior:
        out.append(f"no rho_s prior ({100 * prior.get('fallback_share', 0):.1f} % of the texels poorly observed)")
    return ", ".join(out) + ", " if out else ""


def cmd_bench(args) -> int:
    if args.what == "lights" and args.matrix:
        record = run_matrix(args, progress=progress)
    elif args.what == "lights":
        record = run_bench_lights(args, progress=progress)
    elif args.what == "fit":
        record = run_bench_fit(args, progress=progress)
    else:  # argparse restricts the choices
        raise FaceLightError(f"unknown benchmark {args.what!r}")
    progress(record.summary())
    return 0


def cmd_import_cameras(args) -> int:
    cams = load_cameras(args.source)
    out = [c.to_dict() for c in cams]
    if args.out:
        write_json_atomic(args.out, {"cameras": out})
        progress(f"wrote {len(cams)} cameras to {args.out}")
    else:
        print(json.dumps({"cameras": out}, indent=1))
    return 0


def cmd_compare(args) -> int:
    mod = import_blender_side("blender_render.compare_render", "compare")
    record = mod.run_compare(
        Path(args.capture), out=Path(args.out) if args.out else None, cameras=args.camera, frame=args.frame,
        lights=args.lights, maps=args.maps, samples=args.samples, progress=progress,
    )
    summary = getattr(record, "summary", None)
    progress(Step(summary() if callable(summary) else "done", Stage.COMPOSE, done=True))
    return 0


def cmd_report(args) -> int:
    res = write_report(args.capture, out=args.out, fits=args.fits, lights=args.lights, renders=args.renders,
                       progress=progress)
    doc = res.doc
    best = [f for f in doc["fits"] if f.get("holdout_rel_rmse") is not None]
    line = ", ".join(f"{f['name']} {100 * f['holdout_rel_rmse']:.2f} %" for f in best)
    progress(f"report: {res.index} ({len(doc['fits'])} fits" + (f"; held-out error {line}" if line else "")
             + f"; {res.seconds:.1f} s)")
    return 0


def cmd_batch(args) -> int:
    res = run_batch(args.manifest, out=args.out, scheduler=args.scheduler, workers=args.workers,
                    retries=args.retries, progress=progress)
    c = res.summary["counts"]
    progress(f"batch: {c['done']} done, {c['skipped']} skipped (unchanged), {c['failed']} failed, {c['not run']} "
             f"not run; {res.summary['seconds']:.1f} s; wrote {res.out_dir / 'batch.json'}")
    return 1 if c["failed"] else 0


def _add_fit_parser(sub) -> None:
    """`fit`: its options (docs/fit.md)."""
    p = sub.add_parser("fit", help="fit the appearance maps (diffuse, specular, normals) by inverse rendering",
                       description="Bake the mesh into UV texels and fit diffuse albedo, specular intensity and "
                                   "normals to every photo under the lights; writes maps/*.exr and fit.json.")
    p.add_argument("capture")
    p.add_argument("--lights", default=None, help="lights.json (default CAPTURE/lights.json)")
    p.add_argument("--model", default="polarized", choices=("baseline", "positional", "polarized", "full"))
    p.add_argument("--resolution", type=int, default=512, help="map resolution, 256..4096 (default 512)")
    p.add_argument("--out", default=None, help="maps folder (default CAPTURE/maps; replaced atomically)")
    p.add_argument("--holdout", default="", help="comma-separated frames to leave out of the fit and score")
    p.add_argument("--frames", default=None, help="comma-separated frames to fit (default: all not held out)")
    p.add_argument("--no-sss", action="store_true", help="switch subsurface scattering off")
    p.add_argument("--sss-scale", default="auto",
                   help="the subsurface profile's scale (its distances times this; 1: d'Eon and Luebke's measured "
                        "skin); 'estimate' searches it over 1/4..4 and 0 at the coarsest level, scored on the "
                        "--holdout frames; 'auto' (default): estimate when frames are held out, else 1")
    p.add_argument("--shadow-samples", type=int, default=1, help="shadow rays per light point (0: no shadows)")
    p.add_argument("--roughness", default="estimate",
                   help="global specular roughness (GGX alpha = r^2): a number in (0, 1] fixes it; 'estimate' "
                        "(the default) searches it over 0.2..0.8 at the coarsest level")
    p.add_argument("--specular-prior-sigma", type=float, default=0.3,
                   help="standard deviation (rho_s units) of the Gaussian prior that holds rho_s at the face's median "
                        "where no highlight is seen (0.3; 0: no prior)")
    p.add_argument("--normal-prior", type=float, default=0.03,
                   help="relative pull of normals towards the mesh's, used without --normal-prior-deg (0.03)")
    p.add_argument("--normal-prior-deg", type=float, default=2.0,
                   help="standard deviation in degrees of the normals' Gaussian prior about the mesh's (2; 0: "
                        "the relative --normal-prior instead)")
    p.add_argument("--smoothness", type=float, default=0.1, help="pull of normals towards their neighbours' (0.1)")
    p.add_argument("--fresnel-per-bar", action="store_true",
                   help="specular Fresnel gain at each bar's centre instead of per light point (faster, less exact)")
    p.add_argument("--separation-fresnel", choices=("p", "unpolarized"), default="p",
                   help="baseline and positional: the Fresnel curve of the views without an analyzer (default p: "
                        "the p-polarized curve, as the paper describes the Riviere et al. baseline; unpolarized: "
                        "ordinary unpolarized Fresnel)")
    p.add_argument("--noise-twin", action="store_true",
                   help="also score the held-out frames against the capture's noise twin (a synthetic capture's "
                        "ground_truth.noise_twin): fit.json's holdout_*_denoised errors, the photos' noise removed")
    p.add_argument("--alternate", action="store_true",
                   help="alternate the smooth linear solve of albedo and rho_s with LM on the normals only "
                        "(default: LM on normals and values together, then the smooth linear solve)")
    p.add_argument("--indirect-rays", type=int, default=FitOptions.indirect_rays,
                   help=f"full: rays per texel of the texture-space indirect light ({FitOptions.indirect_rays})")
    p.add_argument("--indirect-threshold", type=float, default=FitOptions.indirect_threshold,
                   help="full: only texels whose openness (the share of the hemisphere that sees no mesh) is below "
                        f"this shoot rays ({FitOptions.indirect_threshold:g}; 1: every texel)")
    p.add_argument("--indirect-refreshes", type=int, default=FitOptions.indirect_refreshes,
                   help=f"full: refreshes of the indirect light between solves ({FitOptions.indirect_refreshes})")
    p.add_argument("--indirect-bounces", type=int, default=FitOptions.indirect_bounces,
                   help=f"full: bounces of indirect light ({FitOptions.indirect_bounces}; 2 adds the sources' own)")
    p.add_argument("--no-indirect-normals", dest="indirect_normals", action="store_false",
                   help="full: the indirect pass solves albedo and rho_s only, as the paper does (default: it moves "
                        "the normals too, measured better: docs/fit.md)")
    p.add_argument("--specular-smoothness", type=float, default=10.0, help="first-difference penalty on rho_s (10)")
    p.add_argument("--albedo-smoothness", type=float, default=0.1, help="first-difference penalty on albedo (0.1)")
    p.set_defaults(func=cmd_fit)


def _add_bench_parser(sub) -> None:
    """`bench`: lights, the rig matrix and fit (docs/lights.md, docs/fit.md)."""
    p = sub.add_parser("bench", help="benchmarks that print measured figures (lights, fit)",
                       description="Measure accuracy and run time against a synthetic capture's ground truth.")
    p.add_argument("what", choices=("lights", "fit"))
    p.add_argument("--capture", help="synthetic capture (default: sample_scenes/sample, made if missing)")
    p.add_argument("--sigmas", default="0,0.25,0.5,1", help="annotation noise levels in pixels")
    p.add_argument("--views", default="4,8,12", help="numbers of views")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", help="write the table as JSON (and Markdown beside it)")
    p.add_argument("--quick", action="store_true", help="corners-only geometry (skip the outline stage)")
    p.add_argument("--matrix", action="store_true",
                   help="lights: the rig matrix (FaceLight's own analytic rigs, varying bar width, sphere size, aim, "
                        "offset, blur, pair frames, a dark studio) instead of a capture")
    p.add_argument("--rows", help="lights --matrix: only these rows (names separated by ';' or ',')")
    p.add_argument("--no-detect", action="store_true", help="lights --matrix: skip the corner detector")
    p.add_argument("--models", default="baseline,positional,polarized", help="fit: model variants")
    p.add_argument("--resolutions", default="256,512,1024", help="fit: map resolutions")
    p.add_argument("--lights", default=None, help="fit: lights.json (default: CAPTURE/lights.json)")
    p.add_argument("--sss", default="auto", choices=("auto", "on", "off", "both"),
                   help="fit: the fits' subsurface scattering (auto: on when the capture was rendered with it, "
                        "ground_truth.params.subsurface; both: the capture's own setting, then the other)")
    p.add_argument("--no-plan-check", dest="plan_checks", action="store_false",
                   help="fit: skip the plan check (the extra fits with each work-saving decision switched)")
    p.set_defaults(func=cmd_bench)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m facelight_addon",
                                     description="FaceLight: near-field lights and appearance capture, headless.")
    parser.add_argument("--progress", choices=("text", "json"), default="text",
                        help="progress on stderr as lines to read (text, default) or as JSON objects a line, "
                             "each naming its stage id (json: for pipelines and the add-on)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("validate", help="check a capture folder (format, shapes, files, pixels)",
                       description="Check every field, file and image of a capture; one line per problem.")
    p.add_argument("capture", help="capture folder or its capture.json")
    p.add_argument("--quick", action="store_true", help="check image headers only, not every pixel")
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser("synth", help="render a synthetic capture with ground truth in Cycles",
                       description="Procedural head, ground-truth maps, the paper's rig, rendered by Cycles.")
    p.add_argument("out", help="output capture folder (replaced atomically)")
    p.add_argument("--preset", default="tiny", choices=("tiny", "small", "sample", "bench", "studio"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-noise-twin", action="store_true",
                   help="one face render per camera (half the render time): no noise twin (gt/twin, for fit "
                        "--noise-twin) and the all-on photo the sum of the pair photos, sharing their noise")
    p.add_argument("--skin", default="facelight", choices=("facelight", "principled-sss"),
                   help="facelight (default): FaceLight's own model, diffuse and specular renders composed with "
                        "the (1 - s0) polarization factors; principled-sss: Cycles's own Principled BSDF layering "
                        "and Fresnel with random-walk subsurface scattering, one render per view and frame "
                        "(docs/synthetic-captures.md)")
    p.add_argument("--roughness", type=float, default=0.45,
                   help="Principled Roughness of the skin (GGX alpha = roughness^2; default 0.45), in "
                        "ground_truth.params")
    p.add_argument("--subsurface-scale", type=float, default=1.0,
                   help="principled-sss: Principled's Subsurface Scale on skin's mean free paths (default 1; 2: "
                        "a subject whose skin scatters twice as far), in ground_truth.params")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("calibrate", help="reconstruct the LED bars as near-field lights (lights.json)",
                       description="Fit the mirror sphere and every LED bar's rectangle to the corners annotated "
                                   "(or detected) in the mirror-sphere photos, refine them against the reflections' "
                                   "outlines, calibrate L point lights per bar, and write lights.json with the "
                                   "distant env-map baseline.")
    p.add_argument("capture")
    p.add_argument("--detect", action="store_true", help="detect the bar corners instead of reading annotations")
    p.add_argument("--preview", action="store_true", help="write one PNG per camera with the reprojection overlay")
    p.add_argument("--out", help="lights.json to write (default CAPTURE/lights.json)")
    p.add_argument("--points", type=int, default=10, help="point lights per bar (default 10)")
    p.add_argument("--normal-prior-deg", type=float, default=5.0,
                   help="standard deviation (degrees) of the prior on each bar's normal about the direction to "
                        "the aim point (default 5; 0 switches it off)")
    p.add_argument("--aim-point", metavar="X,Y,Z",
                   help="world point (metres) the bars are aimed at (default: where the cameras' optical axes meet)")
    p.add_argument("--no-outline", action="store_true", help="corners only: skip the outline refinement")
    p.add_argument("--no-faces", action="store_true", help="intensities from the mirror photo only")
    p.add_argument("--disagreement-limit", type=float, default=15.0, metavar="PERCENT",
                   help="a bar whose mirror and face calibrations differ by more keeps the mirror's (default 15)")
    p.set_defaults(func=cmd_calibrate)

    _add_fit_parser(sub)

    _add_bench_parser(sub)

    p = sub.add_parser("import-cameras", help="convert COLMAP or OpenCV calibrations to capture cameras",
                       description="Read a COLMAP model folder (txt/bin) or an OpenCV YAML/JSON calibration and "
                                   "print (or write) capture-format cameras.")
    p.add_argument("source", help="COLMAP sparse model folder, or OpenCV .yml/.yaml/.json file")
    p.add_argument("--out", help="write {'cameras': [...]} to this JSON file")
    p.set_defaults(func=cmd_import_cameras)

    p = sub.add_parser("compare", help="render the capture in Cycles beside its photos",
                       description="Import the capture into Blender, render cameras in Cycles under the lights "
                                   "(lights.json, or the ground truth of a synthetic capture) with the maps, and "
                                   "write renders, photos side by side and signed error images.")
    p.add_argument("capture")
    p.add_argument("--out", help="output folder (default CAPTURE/renders)")
    p.add_argument("--camera", action="append", help="camera name (repeatable; default: the first camera)")
    p.add_argument("--frame", default=None, help="frame name (default: the first frame)")
    p.add_argument("--lights", default=None, help="lights.json (default: CAPTURE/lights.json, else ground truth)")
    p.add_argument("--maps", default=None, help="maps folder (default: CAPTURE/maps, else ground truth)")
    p.add_argument("--samples", type=int, default=32, help="Cycles samples per pixel")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("report", help="write the report a person reads (index.html, report.md, report.json)",
                       description="Gather a capture's lights, fits (CAPTURE/maps and CAPTURE/maps_*) and Cycles "
                                   "compare into CAPTURE/report/: a static index.html with its images, report.md "
                                   "and report.json (docs/report.md).")
    p.add_argument("capture")
    p.add_argument("--out", default=None, help="report folder (default CAPTURE/report; replaced atomically)")
    p.add_argument("--fits", action="append", default=None,
                   help="a fit folder beyond CAPTURE/maps and CAPTURE/maps_* (repeatable)")
    p.add_argument("--lights", default=None, help="lights.json (default CAPTURE/lights.json)")
    p.add_argument("--renders", default=None, help="the compare folder (default CAPTURE/renders)")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("batch", help="run a manifest's captures through the pipeline on Dask distributed",
                       description="Validate, calibrate (or share a day's calibration), fit, compare and report many "
                                   "captures as Dask task chains: resumable by content hash, retried, logged per "
                                   "step, summarized in OUT/batch.json (docs/batch.md).")
    p.add_argument("manifest", help="the manifest (JSON or TOML)")
    p.add_argument("--scheduler", default="local",
                   help="'local' (a LocalCluster on this machine, the default) or a scheduler's address tcp://HOST:PORT")
    p.add_argument("--workers", type=int, default=None,
                   help="local workers (default: the cores, fewer when the largest fit's memory peak does not fit)")
    p.add_argument("--retries", type=int, default=2, help="retries of a failed step before it is marked failed")
    p.add_argument("--out", default=None, help="the batch folder (default: beside the manifest, batch/)")
    p.set_defaults(func=cmd_batch)
    return parser


def _streams_never_fail() -> None:
    """Where stdout or stderr is not UTF-8 (Windows writes a redirected stream in the code page),
    a character it cannot hold ("|RᵀR − I|", "°") is written as an escape instead of raising."""
    for stream in (sys.stdout, sys.stderr):
        encoding = (getattr(stream, "encoding", "") or "").lower().replace("-", "")
        if encoding != "utf8" and hasattr(stream, "reconfigure"):
            stream.reconfigure(errors="backslashreplace")


def main(argv: list[str] | None = None) -> int:
    _streams_never_fail()
    parent = os.environ.pop(PARENT_ENV, "")  # popped: not inherited by this step's own children
    if parent.isdigit():  # a batch step: stop with the worker that started it (base.process)
        exit_with_parent(int(parent))
    parser = build_parser()
    args = parser.parse_args(argv)
    PROGRESS_FORMAT["format"] = args.progress
    try:
        return int(args.func(args) or 0)
    except FaceLightError as err:
        print(f"facelight: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("facelight: error: interrupted; earlier outputs were left as they were", file=sys.stderr)
        return 130
