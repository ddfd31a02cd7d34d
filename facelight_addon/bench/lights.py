"""`python -m facelight_addon bench lights`: accuracy and run time of the light reconstruction
against a synthetic capture's ground truth (docs/lights.md "Geometry fit: accuracy").

What runs (exactly; `plan` in the record says the same for a given run):
- Capture: `--capture`, default `sample_scenes/sample` (rendered with `synth --preset sample
  --seed 0` when missing, ~6 min). It must have `ground_truth.lights` and ground-truth
  annotations (the synth writes the exact projected corners and sphere circles).
- Annotation noise: for each σ in `--sigmas`, every annotated corner of every view gets
  σ · z, z ~ N(0, 1) per coordinate, drawn once from `--seed` in a fixed (camera, bar, corner)
  order, so the σ levels are nested (the same error pattern scaled) and a view subset sees the
  same noise on its corners as the full set. The sphere's outline circles stay exact (in
  practice they are fitted to hundreds of outline pixels, far better than a clicked corner).
- View subsets (`--views`): the rig's cameras come as triplets (a cross-polarized camera between
  two plain ones, 5 cm apart). Depth comes mostly from the spread between triplets, so a subset
  keeps every triplet direction: n = 4: the middle camera of each triplet; n = 8: the two outer
  cameras of each triplet; n = 12: all. Other n: whole triplets when n is a multiple of 3 (spread
  over the rig), else ceil/floor(n / triplets) cameras per triplet, middle camera first. The
  subset decides which views' annotations (stage 1) and mirror photos (stage 2) the geometry
  sees. Intensities and the env map always use the whole capture's photos (calibration (a): the
  most frontal plain camera's mirror photo; (b): every cross-polarized face view), on the
  subset's geometry: their columns show what the geometry error does to them.
- Stages: stage 1 (corners, `fit_lights`) for every (views, σ). Stage 2 (outlines,
  `refine_with_outlines`, ~100 s per fit on 2 cores) by default for every σ at the largest view
  count and for σ = 0.5 (the σ nearest 0.5) at the other view counts; `--quick`: none.
- Intensities: calibration (a) (mirror, ~1 s) on the final geometry of every row; calibration
  (b) (faces, ~25 s) once per view count, at σ = 0.5, on that count's final geometry.
- Distant baseline, once per view count at σ = 0.5: the env map `calibrate` writes
  (`envmap_from_mirror`, 450 directions, the fitted sphere centre) and the ground truth's own
  env map (gt/lights.json, traced from the true centre), each against the ground-truth near
  lights over the face mesh's frontal vertices (`distant_model_errors`, no shadows).

Errors: corner position = each fitted rectangle's corners against the ground-truth ones under
the best of the rectangle's four symmetries (identity, half turn, the two mirror flips), RMS
over all corners of all bars; normal = angle between fitted and true normals (signed: a flipped
normal counts 180°); sphere = |c - c_gt|; intensity = per-bar total (sum of its points, mean of
RGB) against the ground truth's, 100 (T - T_gt) / T_gt, no rescaling beyond what the
calibration itself does. σ/ρ: the noise over the sphere's image radius (px / px = rad).
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..base.atomic import write_json_atomic, write_text_atomic
from ..base.errors import FaceLightError
from ..io.capture import load_capture
from ..io.exr import read_exr
from ..io.obj import load_obj
from ..lights.calibrate import lights_from_fit
from ..lights.envmap import default_camera, distant_model_errors, envmap_from_mirror, frontal_axis
from ..lights.intensity import calibrate_capture
from ..lights.model import load_lights
from ..lights.outline import OutlineOptions, refine_with_outlines
from ..lights.solve import CornerObservations, LightFitOptions, fit_lights
from ..synth import run_synth
from .common import default_capture_path, parse_list
from .common import table_cell as _f

#: targets from the issue, checked at σ = 0.5 px with 12 views (stat: which number is compared)
TARGETS = [
    {"metric": "corner_rms_mm", "limit": 5.0, "stat": "RMS over all corners", "label": "corner RMS ≤ 5 mm"},
    {"metric": "normal_mean_deg", "limit": 1.0, "stat": "mean over bars", "label": "normal ≤ 1°"},
    {"metric": "sphere_mm", "limit": 1.0, "stat": "centre distance", "label": "sphere centre ≤ 1 mm"},
    {"metric": "faces_max_pct", "limit": 3.0, "stat": "max over bars of the abs. per-bar total error, calibration (b)",
     "label": "per-bar total intensity ≤ 3 % (b)"},
]
TARGET_SIGMA = 0.5
TARGET_VIEWS = 12

#: the rectangle's symmetries as corner permutations (annotation order, lights.CORNER_SIGNS)
RECT_SYMMETRIES = ((0, 1, 2, 3), (2, 3, 0, 1), (1, 0, 3, 2), (3, 2, 1, 0))


# --- pieces (tested alone) --------------------------------------------------------------------
def triplets_of(cameras) -> list[list]:
    """The rig's camera triplets: consecutive cameras in threes (synth's rig: camNN, NN = 3 t + k)."""
    cams = list(cameras)
    if len(cams) % 3:
        return [[c] for c in cams]
    return [cams[i:i + 3] for i in range(0, len(cams), 3)]


def view_subset(cameras, n: int) -> list:
    """The n cameras of a view subset (module docstring): every triplet direction kept."""
    cams = list(cameras)
    if not 1 <= n <= len(cams):
        raise FaceLightError(f"--views: {n} views asked for, the capture has {len(cams)} cameras")
    if n == len(cams):
        return cams
    groups = triplets_of(cams)
    T = len(groups)
    size = len(groups[0])
    if size == 3 and n % 3 == 0:
        k = n // 3
        picks = sorted({int(round(i * (T - 1) / max(k - 1, 1))) for i in range(k)}) if k > 1 else [0]
        chosen = [c for g in picks for c in groups[g]]
    else:
        # middle first, then the outer pair (widest baseline inside the triplet)
        order = [1, 0, 2] if size == 3 else list(range(size))
        base, extra = divmod(n, T)
        chosen = []
        for g, grp in enumerate(groups):
            k = base + (1 if g < extra else 0)
            if size == 3 and k == 2:
                idx = [0, 2]
            else:
                idx = order[:k]
            chosen += [grp[i] for i in sorted(idx)]
    names = {c.name for c in chosen}
    return [c for c in cams if c.name in names]


def unit_noise(annotations: dict, seed: int) -> dict:
    """z ~ N(0, 1) of shape (4, 2) per (camera, bar), in sorted order from one seeded generator."""
    rng = np.random.default_rng(seed)
    out = {}
    for cam in sorted(annotations.get("corners") or {}):
        for bar in sorted(annotations["corners"][cam]):
            out[(cam, bar)] = rng.normal(size=(4, 2))
    return out


def noisy_corners(annotations: dict, sigma: float, noise: dict, cameras=None) -> dict:
    """The annotated corners plus σ · noise, for the given camera names (default all)."""
    keep = None if cameras is None else set(cameras)
    out = {}
    for cam, per_bar in (annotations.get("corners") or {}).items():
        if keep is not None and cam not in keep:
            continue
        out[cam] = {bar: (np.asarray(q, dtype=np.float64) + sigma * noise[(cam, bar)]).tolist()
                    for bar, q in per_bar.items()}
    return out


def rectangle_errors(fitted: dict, truth: dict) -> dict:
    """Per bar: corner RMS (m) under the best rectangle symmetry, the max corner error (m), the
    normal angle (deg) and the centre distance (m). `fitted`, `truth`: name -> Rectangle."""
    out = {}
    for name, rect in fitted.items():
        if name not in truth:
            continue
        gt = truth[name]
        C, G = rect.corners(), gt.corners()
        best = min((np.linalg.norm(C[list(p)] - G, axis=1) for p in RECT_SYMMETRIES),
                   key=lambda e: float(np.sum(e ** 2)))
        cosang = float(np.clip(rect.normal @ gt.normal, -1.0, 1.0))
        out[name] = {"corner_rms_m": float(np.sqrt(np.mean(best ** 2))), "corner_max_m": float(best.max()),
                     "normal_deg": math.degrees(math.acos(cosang)),
                     "center_m": float(np.linalg.norm(rect.center - gt.center))}
    return out


def summarize_geometry(per_bar: dict) -> dict:
    if not per_bar:
        return {}
    rms = np.array([v["corner_rms_m"] for v in per_bar.values()])
    mx = np.array([v["corner_max_m"] for v in per_bar.values()])
    nd = np.array([v["normal_deg"] for v in per_bar.values()])
    worst = max(per_bar, key=lambda k: per_bar[k]["corner_rms_m"])
    return {"corner_rms_mm": 1e3 * float(np.sqrt(np.mean(rms ** 2))), "corner_max_mm": 1e3 * float(mx.max()),
            "normal_mean_deg": float(nd.mean()), "normal_max_deg": float(nd.max()), "worst_bar": worst,
            "bars": len(per_bar)}


def bar_totals(lights) -> dict:
    """name -> per-bar total intensity (sum of points, mean of RGB)."""
    return {b.name: float(np.asarray(b.intensities, dtype=np.float64).sum(axis=0).mean()) for b in lights.bars}


def calibration_totals(calib) -> dict:
    T = calib.totals()
    return {n: float(np.mean(T[b])) for b, n in enumerate(calib.names)}


def intensity_errors(totals: dict, truth: dict) -> dict:
    """Per-bar % error of totals against the truth; mean |.|, max |.|, the worst bar."""
    per = {n: 100.0 * (t - truth[n]) / truth[n] for n, t in totals.items() if n in truth and truth[n] > 0}
    if not per:
        return {"per_bar_percent": {}}
    a = np.abs(np.array(list(per.values())))
    worst = max(per, key=lambda k: abs(per[k]))
    return {"per_bar_percent": per, "mean_abs_pct": float(a.mean()), "rms_pct": float(np.sqrt(np.mean(a ** 2))),
            "max_abs_pct": float(a.max()), "worst_bar": worst}


def face_samples(mesh, cameras, center, min_cos: float = 0.3, max_points: int = 6000):
    """Frontal vertices of the face mesh and their normals: vertex normal within acos(min_cos)
    of the frontal axis (sphere centre towards the cameras) and in front of the mesh's centre;
    a regular stride keeps at most `max_points`."""

    axis = frontal_axis(cameras, center)
    v = np.asarray(mesh.vertices, dtype=np.float64)
    n = mesh.vertex_normals()
    front = (n @ axis > min_cos) & ((v - v.mean(axis=0)) @ axis > 0)
    idx = np.flatnonzero(front)
    if idx.size == 0:
        raise FaceLightError("bench: the face mesh has no vertex facing the cameras")
    stride = max(1, int(math.ceil(idx.size / max_points)))
    idx = idx[::stride]
    return v[idx], n[idx]


def distant_summary(res: dict) -> dict:
    t = res.get("total", {})
    per = [b for b in res.get("bars", {}).values() if "direction_error_deg" in b]
    out = {"direction_mean_deg": t.get("direction_error_deg_mean"),
           "bar_irradiance_rms_pct": t.get("bar_irradiance_error_percent_rms"),
           "all_on_irradiance_rms_pct": (t.get("irradiance_error_percent") or {}).get("rms"),
           "all_on_irradiance_max_pct": (t.get("irradiance_error_percent") or {}).get("max_abs")}
    if per:
        out["direction_max_deg"] = float(max(b["direction_error_deg"]["max"] for b in per))
        out["bar_irradiance_max_pct"] = float(max(b["irradiance_error_percent"]["max_abs"] for b in per))
    return out


# --- the record -------------------------------------------------------------------------------
@dataclass
class BenchLightsRecord:
    capture: str
    seed: int
    quick: bool
    sigmas: list
    views: list
    plan: list = field(default_factory=list)
    rows: list = field(default_factory=list)  # one per (views, σ, stages)
    distant: list = field(default_factory=list)  # one per view count (+ the ground truth's env map)
    targets: list = field(default_factory=list)
    scaling: dict = field(default_factory=dict)
    failures: list = field(default_factory=list)
    environment: dict = field(default_factory=dict)
    time_s: float = 0.0

    def to_dict(self) -> dict:
        return {"benchmark": "lights", "capture": self.capture, "seed": self.seed, "quick": self.quick,
                "sigmas_px": self.sigmas, "views": self.views, "plan": self.plan, "rows": self.rows,
                "distant": self.distant, "targets": self.targets, "scaling": self.scaling,
                "failures": self.failures, "environment": self.environment, "time_s": self.time_s}

    def markdown(self) -> str:
        L = [f"Capture `{self.capture}`, noise seed {self.seed}{', --quick (corners only)' if self.quick else ''}; "
             f"total {self.time_s:.0f} s.", ""]
        L += ["| views | σ px | σ/ρ mrad | stages | corner RMS mm | corner max mm | normal mean ° | normal max ° "
              "| sphere mm | (a) mirror mean/max % | (b) faces mean/max % | outliers | stage 1 s | stage 2 s | (a) s | (b) s |",
              "|" + "---|" * 16]
        for r in self.rows:
            g = r.get("geometry", {})
            a, b = r.get("mirror") or {}, r.get("faces") or {}
            t = r.get("time_s", {})
            L.append(f"| {r['views']} | {r['sigma_px']:g} | {_f(r.get('sigma_over_rho_mrad'), '{:.2f}')} | {r['stages']} "
                     f"| {_f(g.get('corner_rms_mm'))} | {_f(g.get('corner_max_mm'))} | {_f(g.get('normal_mean_deg'))} "
                     f"| {_f(g.get('normal_max_deg'))} | {_f(r.get('sphere_mm'), '{:.3f}')} "
                     f"| {_f(a.get('mean_abs_pct'))} / {_f(a.get('max_abs_pct'))} "
                     f"| {(_f(b.get('mean_abs_pct')) + ' / ' + _f(b.get('max_abs_pct'))) if b else '–'} "
                     f"| {r.get('outliers', 0)} | {_f(t.get('stage1'), '{:.1f}')} | {_f(t.get('stage2'), '{:.1f}')} "
                     f"| {_f(t.get('mirror'), '{:.1f}')} | {_f(t.get('faces'), '{:.1f}')} |")
        if self.failures:
            L += ["", "Runs that stopped:", ""] + [f"- {f['views']} views, σ {f['sigma_px']:g} px, {f['stage']}: "
                                                   f"{f['error']}" for f in self.failures]
        if self.scaling:
            s = self.scaling
            L += ["", f"Corner error against σ/ρ ({s['views']} views, {s['stages']}): "
                  + ", ".join(f"σ {p['sigma_px']:g} px → {p['corner_rms_mm']:.2f} mm ({_f(p.get('mm_per_mrad'))} mm per mrad)"
                              for p in s["points"])
                  + (f"; least-squares slope {s['slope_mm_per_mrad']:.2f} mm per mrad of σ/ρ, intercept "
                     f"{s['intercept_mm']:.2f} mm" if s.get("slope_mm_per_mrad") is not None else "") + "."]
        if self.distant:
            L += ["", "Distant baseline (450 directions) against the ground-truth near lights over the face "
                  "(frontal vertices, no shadows):", "",
                  "| env map | sphere centre from | points | direction mean ° | direction max ° | per-bar irradiance rms % "
                  "| per-bar irradiance max % | all on rms % | all on max % |", "|" + "---|" * 9]
            for d in self.distant:
                s = d["summary"]
                L.append(f"| {d['envmap']} | {d['centre']} | {d['points']} | {_f(s.get('direction_mean_deg'))} "
                         f"| {_f(s.get('direction_max_deg'))} | {_f(s.get('bar_irradiance_rms_pct'))} "
                         f"| {_f(s.get('bar_irradiance_max_pct'))} | {_f(s.get('all_on_irradiance_rms_pct'))} "
                         f"| {_f(s.get('all_on_irradiance_max_pct'))} |")
        if self.targets:
            L += ["", f"Targets (σ = {TARGET_SIGMA} px, {TARGET_VIEWS} views):", "",
                  "| target | checked on | measured | verdict |", "|---|---|---|---|"]
            for t in self.targets:
                L.append(f"| {t['label']} | {t['stat']} ({t['row']}) | {_f(t.get('measured'))}"
                         f"{' (' + t['also'] + ')' if t.get('also') else ''} "
                         f"| {t['verdict']} |")
        L += ["", "What ran:", ""] + [f"- {p}" for p in self.plan]
        return "\n".join(L) + "\n"

    def summary(self) -> str:
        verdicts = ", ".join(f"{t['label']}: {t['verdict']} ({_f(t.get('measured'))})" for t in self.targets)
        return (f"bench lights: {len(self.rows)} rows on {self.capture} in {self.time_s:.0f} s"
                + (f"; {len(self.failures)} runs stopped" if self.failures else "")
                + (f"; {verdicts}" if verdicts else ""))


# --- the run ----------------------------------------------------------------------------------
def _load(path: Path, progress):
    if not (path / "capture.json").exists() and not (path.is_file() and path.suffix == ".json"):
        if path.resolve() != default_capture_path().resolve():
            raise FaceLightError("no capture here (capture.json missing)", str(path))

        progress(f"{path} is missing: rendering the sample synthetic capture (synth --preset sample --seed 0, ~6 min)")
        run_synth(path, preset="sample", seed=0, progress=progress)
    capture = load_capture(path)
    gt = capture.ground_truth or {}
    if not gt.get("lights"):
        raise FaceLightError("bench lights needs a synthetic capture with ground truth (ground_truth.lights)",
                             str(capture.path("capture.json")))
    ms = capture.mirror_sphere
    if ms is None or not ms.annotations:
        raise FaceLightError("bench lights needs the ground-truth annotations (mirror_sphere.annotations)",
                             str(capture.path("capture.json")))
    truth = load_lights(capture.path(gt["lights"]))
    try:
        annotations = json.loads(capture.path(ms.annotations).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as err:
        raise FaceLightError(f"cannot read the annotations: {err}", str(capture.path(ms.annotations))) from None
    return capture, truth, annotations


def _nearest(values, target):
    return min(values, key=lambda v: (abs(v - target), v))


@dataclass
class _Bench:
    """What every cell of the benchmark shares: the capture, its truth and the noise draw."""
    capture: object
    truth: object
    annotations: dict
    rec: BenchLightsRecord
    progress: object
    noise: dict
    images_all: dict
    face_x: np.ndarray = None
    face_n: np.ndarray = None

    def __post_init__(self):
        self.cams_all = self.capture.cameras
        self.names = [b.name for b in self.capture.bars]
        self.sizes = [(b.width, b.height) for b in self.capture.bars]
        self.radius = self.capture.mirror_sphere.radius
        self.gt_rects = {b.name: b.rect for b in self.truth.bars}
        self.gt_totals = bar_totals(self.truth)
        self.gt_center = np.asarray(self.truth.sphere_center, dtype=np.float64)
        self.circles_all = self.annotations.get("sphere") or {}


def _plan_lines(sigmas, views, quick, v_max, s_mid, cams_all) -> list[str]:
    return [
        f"stage 1 (corners) for every σ in {sigmas} px × views {views}",
        ("stage 2 (outlines): none (--quick)" if quick else
         f"stage 2 (outlines) for every σ at {v_max} views and for σ = {s_mid:g} px at the other view counts; "
         "the other rows are stage 1 only"),
        "calibration (a) (mirror photo of the most frontal plain camera of the whole capture) on every row's final geometry",
        f"calibration (b) (cross-polarized face frames of the whole capture) once per view count at σ = {s_mid:g} px, "
        "on that count's final geometry",
        f"distant baseline once per view count at σ = {s_mid:g} px (fitted sphere centre) and once for the ground "
        "truth's env map",
        "view subsets: " + "; ".join(f"{n}: {', '.join(c.name for c in view_subset(cams_all, n))}" for n in views),
        "noise: corners only (sphere circles exact), nested σ levels from one seeded N(0, 1) draw",
    ]


def _geometry_row(b: _Bench, fit, nv, sigma, stages, t_stage) -> dict:
    per_bar = rectangle_errors(fit.rectangles, b.gt_rects)
    g = summarize_geometry(per_bar)
    rho = float(fit.image_radius_px)
    return {"views": nv, "sigma_px": sigma, "stages": stages, "rho_px": rho,
            "sigma_over_rho_mrad": 1e3 * sigma / rho if rho > 0 else None,
            "geometry": g, "per_bar": per_bar,
            "sphere_mm": 1e3 * float(np.linalg.norm(fit.sphere_center - b.gt_center)),
            "condition": float(fit.condition), "success": bool(fit.success),
            "converged": bool(getattr(fit, "converged", True)), "message": fit.message,
            "outliers": len(fit.outliers), "outlier_list": [list(o) for o in fit.outliers],
            "fit": {"sphere_center": fit.sphere_center.tolist(), "stages": list(fit.stages),
                    "rectangles": {n: {"center": r.center.tolist(), "rotation": r.rotation.tolist()}
                                   for n, r in fit.rectangles.items()}},
            "skipped_bars": list(fit.skipped_bars), "corner_residual_rms_px":
                float(np.sqrt(np.mean(fit.residuals_px ** 2))) if len(fit.residuals_px) else 0.0,
            "time_s": dict(t_stage)}


def _intensities(b: _Bench, row, fit, with_faces):
    """Calibration (a) on the row's geometry, and (b) when `with_faces`: their per-bar errors."""
    lights = lights_from_fit(fit, b.capture, 10)
    t = time.perf_counter()
    blur = fit.blur_px  # as calibrate passes it: the outline stage's estimate
    rep = calibrate_capture(b.capture, lights, points_per_bar=10, faces=False, blur_px=blur)
    row["time_s"]["mirror"] = time.perf_counter() - t
    row["mirror"] = intensity_errors(calibration_totals(rep.mirror), b.gt_totals)
    if with_faces:
        t = time.perf_counter()
        try:
            rep = calibrate_capture(b.capture, lights, points_per_bar=10, faces=True, blur_px=blur)
        except Exception as err:  # a benchmark reports a crash and goes on; the error is kept verbatim
            b.rec.failures.append({"views": row["views"], "sigma_px": row["sigma_px"], "stage": "intensity (b)",
                                   "error": f"{type(err).__name__}: {err}"})
            row["faces"] = {"error": f"{type(err).__name__}: {err}"}
            b.progress(f"  calibration (b) failed: {type(err).__name__}: {err}")
            return lights
        row["time_s"]["faces"] = time.perf_counter() - t
        if rep.faces is None:
            row["faces"] = {"note": "the capture has no cross-polarized face frames"}
        else:
            row["faces"] = intensity_errors(calibration_totals(rep.faces), b.gt_totals)
            row["faces"]["mirror_vs_faces_percent"] = {k: v for k, v in
                                                       (rep.to_dict()["disagreement_percent"] or {}).items()}
    return lights


def _geometry_summary(fit, row) -> str:
    return (f"  {fit.summary()}; corner RMS {row['geometry']['corner_rms_mm']:.2f} mm, normal "
            f"{row['geometry']['normal_mean_deg']:.2f}°, sphere {row['sphere_mm']:.3f} mm")


def _bench_cell(b: _Bench, nv: int, sigma: float, outline: bool, with_faces: bool):
    """One (view count, σ) cell: stage 1, stage 2 where asked, the intensities on the final
    geometry (and (a) on stage 1's), and the distant baseline where the faces are calibrated."""
    rec, progress = b.rec, b.progress
    sub = view_subset(b.cams_all, nv)
    sub_names = [c.name for c in sub]
    circles = {k: v for k, v in b.circles_all.items() if k in sub_names}
    images = {k: v for k, v in b.images_all.items() if k in sub_names}
    corners = noisy_corners(b.annotations, sigma, b.noise, sub_names)
    obs = CornerObservations.from_annotations(corners, sub, b.names)
    label = f"{nv} views, σ {sigma:g} px"
    progress(f"{label}: stage 1 from {len(obs)} corners")
    t = time.perf_counter()
    try:
        fit1 = fit_lights(sub, b.names, b.sizes, b.radius, obs, circles, LightFitOptions())
    except FaceLightError as err:
        rec.failures.append({"views": nv, "sigma_px": sigma, "stage": "corners", "error": str(err)})
        progress(f"  stopped: {err}")
        return
    t1 = time.perf_counter() - t
    row1 = _geometry_row(b, fit1, nv, sigma, "1", {"stage1": t1})
    progress(_geometry_summary(fit1, row1))
    final, final_row = fit1, row1
    rows = [row1]
    if outline:
        progress(f"{label}: stage 2 (outlines in {len(images)} mirror photos)")
        t = time.perf_counter()
        try:
            fit2 = refine_with_outlines(fit1, sub, images, b.radius, circles, OutlineOptions(), LightFitOptions())
        except FaceLightError as err:
            rec.failures.append({"views": nv, "sigma_px": sigma, "stage": "outlines", "error": str(err)})
            progress(f"  stopped: {err}")
            fit2 = None
        if fit2 is not None:
            t2 = time.perf_counter() - t
            row2 = _geometry_row(b, fit2, nv, sigma, "1+2", {"stage1": t1, "stage2": t2})
            progress(_geometry_summary(fit2, row2))
            final, final_row = fit2, row2
            rows.append(row2)
    for r in rows:
        r["final"] = r is final_row
    progress(f"{label}: intensities ((a) mirror{' and (b) faces' if with_faces else ''})")
    if final is not fit1:  # (a) on the stage-1 geometry as well: cheap, shows what stage 2 buys
        _intensities(b, row1, fit1, False)
    _intensities(b, final_row, final, with_faces)
    rec.rows.extend(rows)
    if with_faces:
        _distant_from_fit(b, final, f"fit, {nv} views, σ {sigma:g} px, stages {final_row['stages']}")


def _distant_from_fit(b: _Bench, final, centre: str):
    """The distant baseline as calibrate makes it (env map from the most frontal plain camera's
    mirror photo about the fitted centre), scored over the face against the truth's lights."""
    t = time.perf_counter()
    axis = frontal_axis(b.cams_all, final.sphere_center)
    plain = [c for c in b.cams_all if c.name in b.images_all and not c.cross_polarized] or \
        [c for c in b.cams_all if c.name in b.images_all]
    cam = default_camera(plain, final.sphere_center, axis)
    env = envmap_from_mirror(cam, b.images_all[cam.name], final.sphere_center, b.radius, 450, axis=axis)
    res = distant_model_errors(b.face_x, b.face_n, b.truth, env)
    b.rec.distant.append({"envmap": f"from {cam.name}'s mirror photo (calibrate)", "centre": centre,
                          "points": len(b.face_x), "summary": distant_summary(res), "detail": res,
                          "time_s": time.perf_counter() - t})


def _scaling(rec: BenchLightsRecord, v_max: int):
    """σ/ρ scaling at the largest view count, the best stages available for every σ there."""
    pts = [r for r in rec.rows if r["views"] == v_max and r.get("final")]
    if not pts:
        return
    stages = "+".join(sorted({r["stages"] for r in pts}))
    points = [{"sigma_px": r["sigma_px"], "sigma_over_rho_mrad": r["sigma_over_rho_mrad"],
               "corner_rms_mm": r["geometry"]["corner_rms_mm"],
               "mm_per_mrad": (r["geometry"]["corner_rms_mm"] / r["sigma_over_rho_mrad"]
                               if r["sigma_over_rho_mrad"] else None)} for r in pts]
    rec.scaling = {"views": v_max, "stages": stages, "points": points}
    if len(points) >= 2:
        x = np.array([p["sigma_over_rho_mrad"] for p in points])
        y = np.array([p["corner_rms_mm"] for p in points])
        if np.ptp(x) > 0:
            slope, icpt = np.polyfit(x, y, 1)
            rec.scaling.update({"slope_mm_per_mrad": float(slope), "intercept_mm": float(icpt)})


def _targets(rec: BenchLightsRecord):
    tgt = [r for r in rec.rows if r["views"] == TARGET_VIEWS and r["sigma_px"] == TARGET_SIGMA and r.get("final")]
    for t in TARGETS:
        entry = dict(t)
        if not tgt:
            entry.update({"row": "not run", "measured": None,
                          "verdict": f"NOT RUN (needs σ = {TARGET_SIGMA} and {TARGET_VIEWS} views)"})
        else:
            r = tgt[0]
            entry["row"] = f"stages {r['stages']}"
            if t["metric"] == "faces_max_pct":
                m = (r.get("faces") or {}).get("max_abs_pct")
            elif t["metric"] == "sphere_mm":
                m = r["sphere_mm"]
            else:
                m = r["geometry"].get(t["metric"])
            entry["measured"] = m
            if t["metric"] == "faces_max_pct":
                entry["also"] = f"mean {_f((r.get('faces') or {}).get('mean_abs_pct'))} %"
            elif t["metric"] == "normal_mean_deg":
                entry["also"] = f"max {_f(r['geometry'].get('normal_max_deg'))}°"
            elif t["metric"] == "corner_rms_mm":
                entry["also"] = f"max {_f(r['geometry'].get('corner_max_mm'))} mm"
            entry["verdict"] = "NOT RUN" if m is None else ("PASS" if m <= t["limit"] else "FAIL")
        rec.targets.append(entry)


def run_bench_lights(args, progress=lambda m: None) -> BenchLightsRecord:
    t_all = time.perf_counter()
    sigmas = parse_list(getattr(args, "sigmas", "0,0.25,0.5,1"), float, "sigmas")
    if any(s < 0 or not math.isfinite(s) for s in sigmas):
        raise FaceLightError(f"--sigmas must be finite and non-negative (got {sigmas})")
    views = parse_list(getattr(args, "views", "4,8,12"), int, "views")
    seed = int(getattr(args, "seed", 0) or 0)
    quick = bool(getattr(args, "quick", False))
    path = Path(getattr(args, "capture", None) or default_capture_path())
    capture, truth, annotations = _load(path, progress)
    for n in views:
        view_subset(capture.cameras, n)  # bad counts fail before any work
    images_all = {cam: read_exr(capture.path(rel)) for cam, rel in capture.mirror_sphere.images.items()}
    rec = BenchLightsRecord(str(path), seed, quick, sigmas, views)
    b = _Bench(capture, truth, annotations, rec, progress, unit_noise(annotations, seed), images_all)

    v_max = max(views)
    s_mid = _nearest(sigmas, TARGET_SIGMA)
    outline_cells = set() if quick else {(v, s) for v in views for s in sigmas if v == v_max or s == s_mid}
    faces_cells = {(v, s_mid) for v in views}
    rec.plan = _plan_lines(sigmas, views, quick, v_max, s_mid, b.cams_all)
    for p in rec.plan:
        progress(p)
    rec.environment = {"cpus": os.cpu_count(),
                       "load_average_at_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}
    mesh = load_obj(capture.path(capture.mesh))
    b.face_x, b.face_n = face_samples(mesh, b.cams_all, b.gt_center)
    for nv in views:
        for sigma in sigmas:
            _bench_cell(b, nv, sigma, (nv, sigma) in outline_cells, (nv, sigma) in faces_cells)
    if truth.envmap is not None:
        res = distant_model_errors(b.face_x, b.face_n, truth, truth.envmap)
        rec.distant.append({"envmap": "ground truth (gt/lights.json, traced)", "centre": "true",
                            "points": len(b.face_x), "summary": distant_summary(res), "detail": res, "time_s": 0.0})
    _scaling(rec, v_max)
    _targets(rec)
    rec.time_s = time.perf_counter() - t_all
    if hasattr(os, "getloadavg"):
        rec.environment["load_average_at_end"] = list(os.getloadavg())
    md = rec.markdown()
    print(md)
    out = getattr(args, "out", None)
    if out:
        out = Path(out)
        if out.is_dir() or not out.suffix:
            out = out / "bench_lights.json"
        write_json_atomic(out, rec.to_dict())
        write_text_atomic(out.with_suffix(".md"), "# bench lights\n\n" + md)
        progress(f"wrote {out} and {out.with_suffix('.md')}")
    return rec
