"""`python -m facelight_addon bench fit`: accuracy, re-render error, run time and memory of the
appearance fit against a synthetic capture's ground truth (docs/fit.md "Benchmark").

What runs (exactly; `plan` in the record says the same for a given run):
- Capture: `--capture`, default `sample_scenes/sample`. It must have ground-truth maps
  (`ground_truth.maps`: diffuse, specular, normal, optionally mask).
- Lights: `--lights`, else CAPTURE/lights.json (the calibrated lights), else the ground truth's
  lights (`ground_truth.lights`, said so in the plan).
- One fit per model (`--models`) x resolution (`--resolutions`), each in a fresh subprocess
  `python -m facelight_addon fit CAPTURE --lights L --model M --resolution R --holdout H
  [--no-sss] [--noise-twin] --out RUNS/M_R[_sss]/maps`, so that fit.json's peak_memory_bytes (peak
  RSS of the process) belongs to that fit alone. H = pair03,pair07,pair11,pair15 (those the
  capture has). Subsurface scattering (`--sss auto|on|off|both`, default auto): the fit's
  texture-space SSS on when the capture was rendered with subsurface scattering
  (ground_truth.params.subsurface, synth --skin principled-sss), --no-sss when not (the facelight
  route's captures have none); both: each fit with the capture's own setting first (the reference
  for the plan check, the targets and the time exponents) and again with the other.
  --noise-twin when the capture's ground_truth.noise_twin has every held-out frame.
- Plan check, at the smallest resolution (or the smallest one a check applies to) on the
  reference model (polarized if run, else the first model): one extra fit per switchable work-saving decision (PLAN_CHECKS: shadow_samples 0
  instead of 1; fresnel_cells 10 instead of the default 5; the specular gain per bar centre
  instead of per point; and, at the smallest benchmarked resolution of two or more levels
  (512), 4 specular re-expansions at the first level instead of 2 and every shadow ray at the finer
  levels instead of only near the coarser level's shadows; all but the first through
  `python -m facelight_addon.bench.fit fit-options`), reporting the time saved and how much the
  maps change.
- Runs already finished in RUNS (same command line, fit sources, capture.json and lights.json,
  exit 0, a fit.json) are
  reused, not re-run; each row records the commit and the fit sources' blob hashes it ran with.
  Environment: FACELIGHT_BENCH_COMMIT=<commit> runs the fits from a `git archive` of that commit
  (not the working tree, which may be mid-edit); FACELIGHT_BENCH_FRESH=1 re-runs everything;
  FACELIGHT_BENCH_NO_RUN=1 only scores the finished runs (the others are listed as not run).

Errors over the observed skin texels (fit mask.exr > 0.5 and ground-truth mask coverage >= 0.5),
the ground-truth maps area-averaged down to the fit resolution (block means weighted by the
ground-truth mask; normals renormalized): albedo RMSE over texels and RGB, its signed bias per
channel, and the scale-corrected RMSE (each channel of the fitted albedo times its least-squares
factor against the ground truth, sum f g / sum f^2, then the RMSE; the factors are reported: what
an albedo that is right up to one exposure or colour scale per channel scores); specular relative error
mean |fit - gt| / mean gt (and the signed bias mean fit / mean gt - 1); normal angular error mean
and median in degrees. Re-render errors: fit.json fit_rel_rmse (fit frames) and holdout_rel_rmse
(held-out frames), their sums over UV cells, and with the noise twin the held-out errors with the
photos' noise taken out (holdout_rel_rmse_denoised, per cell too); lower / upper views: the cameras split at the largest gap in their centres' z,
the mean over a group of the per-view rel. RMSE. Time: fit.json total_seconds and its stages; the
time exponent per model: log(t_max / t_min) / log(texels_max / texels_min), texels = R^2.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import subprocess
import sys
import tarfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter

from ..appearance import indirect as ind
from ..appearance.fit import FitOptions, run_fit
from ..appearance.fit.plan import Decision
from ..appearance.fit.texel_maps import sample_coarser_map
from ..appearance.texels import bake, check_resolution
from ..base.atomic import write_json_atomic, write_text_atomic
from ..base.errors import FaceLightError
from ..geometry.raycast import RayCaster
from ..io.capture import load_capture
from ..io.exr import read_exr
from ..io.obj import load_obj
from .common import CORE_DIR, REPO_ROOT, default_capture_path, parse_list, table_cell

HOLDOUT = ("pair03", "pair07", "pair11", "pair15")
MODELS = ("baseline", "positional", "polarized", "full")
TARGET_RES = 512
GB = 1e9
FIT_SOURCES = tuple(f"appearance/fit/{m}.py" for m in ("__init__", "options", "photos", "texel_maps", "weights", "plan",
                                                        "report", "maps", "run")) + (
    "appearance/terms.py", "appearance/solver.py", "appearance/specular.py", "appearance/texels/__init__.py",
    "appearance/texels/bake.py", "appearance/texels/visibility.py", "appearance/texels/shadows.py",
    "appearance/texels/sampling.py",
    "appearance/specular_kernel.py", "optics/reflectance.py", "optics/polarization.py", "geometry/raycast.py",
    "optics/sss.py", "appearance/indirect/__init__.py", "appearance/indirect/samples.py",
    "appearance/indirect/radiance.py", "appearance/fit/indirect_pass.py",
    "appearance/fit/sss_scale.py")  # relative to facelight_addon/
#: switchable work-saving decisions: key -> (the plan decision it switches (fit.json plan `id`), FitOptions
#: overrides, label)
PLAN_CHECKS = {
    "shadow0": (Decision.SHADOW_RAYS, {"shadow_samples": 0}, "shadow_samples 0 (no shadow rays) vs 1"),
    "fresnel10": (Decision.FRESNEL_LATTICE, {"fresnel_cells": 10}, "fresnel_cells 10 (11^3 lattice nodes) vs 5 (6^3)"),
    "gain_per_bar": (Decision.NEAR_FIELD_POINTS, {"fresnel_per_light": False},
                     "specular gain per bar centre vs per light point"),
    "start_outer4": (Decision.START_EXPANSIONS, {"start_outer_iterations": 4},
                     "4 specular re-expansions at the first level of a multi-level fit vs 2"),
    "shadow_full": (Decision.SHADOW_REUSE, {"shadow_reuse": False},
                    "every shadow ray at the finer levels vs only near the coarser level's shadows"),
}
#: the fit.json stage each decision's own work is timed in
PLAN_CHECK_STAGE = {"shadow0": "shadows", "fresnel10": "fresnel_grid", "gain_per_bar": "terms",
                    "start_outer4": "level 256", "shadow_full": "shadows"}
#: checks that need a resolution of at least this (the smallest benchmarked one that is; none: skipped)
PLAN_CHECK_MIN_RES = {"start_outer4": 512, "shadow_full": 512}
#: checks whose switched run does less work than the reference (the reference is the costly side)
CHEAPER_SWITCH = {"shadow0": "shadows", "gain_per_bar": "the specular gain per point"}
#: what the saving of a check whose switched run does more work means
COSTLIER_NOTE = {"fresnel10": "the saving is what the default lattice saves against the finer one",
                 "start_outer4": "the saving is what the 2 re-expansions save against 4 at the first level",
                 "shadow_full": "the saving is what the coarser level's shadows save against casting every ray"}


def plan_check_resolution(key, resolutions):
    """The resolution a plan check runs at: the smallest benchmarked one it applies to (None: none)."""
    ok = [R for R in sorted(resolutions) if R >= PLAN_CHECK_MIN_RES.get(key, 0)]
    return ok[0] if ok else None


SSS_CHOICES = ("auto", "on", "off", "both")


def capture_has_sss(capture) -> bool:
    """Whether a synthetic capture was rendered with subsurface scattering: its
    ground_truth.params.subsurface has a weight > 0 (synth --skin principled-sss)."""
    sub = ((capture.ground_truth or {}).get("params") or {}).get("subsurface") or {}
    return isinstance(sub, dict) and isinstance(sub.get("weight"), (int, float)) and sub["weight"] > 0


def sss_settings(choice, has_sss: bool) -> list[bool]:
    """The fits' SSS settings, the reference (the capture's own with auto and both) first."""
    choice = choice or "auto"
    if choice not in SSS_CHOICES:
        raise FaceLightError(f"--sss must be one of {', '.join(SSS_CHOICES)} (got {choice!r})")
    return {"auto": [has_sss], "on": [True], "off": [False], "both": [has_sss, not has_sss]}[choice]


SSS_RUN_TEXT = {True: "the fit's texture-space SSS", False: "--no-sss"}


def run_key(model, R, sss: bool, check=None) -> str:
    """A run's folder name: M_R (SSS off, as before the option existed), M_R_sss, and _<check>."""
    return f"{model}_{R}" + ("_sss" if sss else "") + (f"_{check}" if check else "")


def _f(x, fmt="{:.3f}", none="–"):
    return table_cell(x, fmt, none)


# --- pieces (tested alone) --------------------------------------------------------------------
def area_average(img, R, weight=None):
    """(G, G[, C]) image -> (R, R[, C]) block means (weighted by `weight` (G, G) when given) and
    the weight's coverage per block. R > G: each ground-truth texel repeated (nearest)."""
    img = np.asarray(img, np.float64)
    G = img.shape[0]
    w = np.ones(img.shape[:2]) if weight is None else np.asarray(weight, np.float64)
    if R >= G:
        if R % G:
            raise FaceLightError(f"fit resolution {R} is not a multiple of the ground truth's {G}")
        k = R // G
        rep = lambda a: np.repeat(np.repeat(a, k, axis=0), k, axis=1)  # noqa: E731
        return rep(img), rep(w)
    if G % R:
        raise FaceLightError(f"ground-truth resolution {G} is not a multiple of the fit's {R}")
    k = G // R
    x = img if img.ndim == 3 else img[..., None]
    wx = w[..., None]
    num = (x * wx).reshape(R, k, R, k, -1).sum(axis=(1, 3))
    den = w.reshape(R, k, R, k).sum(axis=(1, 3))
    out = num / np.maximum(den, 1e-300)[..., None]
    return (out if img.ndim == 3 else out[..., 0]), den / (k * k)


def map_errors(fit: dict, gt: dict, mesh_normal=None, openness=None) -> dict:
    """Errors of fitted maps against ground truth (dicts of diffuse, specular, normal, mask images;
    gt at its own resolution, area-averaged here). `mesh_normal` (R, R, 3): the mesh's own
    normals, scored over the same texels (the fit's starting point and prior: a fit that adds
    nothing scores the same). `openness` (R, R): the texels' openness; the albedo RMSE is also
    given over the concave texels (openness < CONCAVE_OPENNESS) and the open ones, and the albedo
    error's high-frequency energy (`high_frequency_rms`)."""
    R = fit["diffuse"].shape[0]
    gmask = gt.get("mask")
    gmask = np.ones(gt["diffuse"].shape[:2]) if gmask is None else (np.asarray(gmask) > 0.5).astype(np.float64)
    if gmask.ndim == 3:
        gmask = gmask[..., 0]
    d, cover = area_average(gt["diffuse"][..., :3], R, gmask)
    s, _ = area_average(gt["specular"] if gt["specular"].ndim == 2 else gt["specular"][..., 0], R, gmask)
    n, _ = area_average(gt["normal"][..., :3], R, gmask)
    fm = fit["mask"] if fit["mask"].ndim == 2 else fit["mask"][..., 0]
    sel = (fm > 0.5) & (cover >= 0.5)
    out = {"texels": int(sel.sum())}
    if not sel.any():
        return out
    fd = np.asarray(fit["diffuse"], np.float64)[..., :3][sel]
    fs_ = np.asarray(fit["specular"], np.float64)
    fs_ = (fs_ if fs_.ndim == 2 else fs_[..., 0])[sel]
    fn = np.asarray(fit["normal"], np.float64)[..., :3][sel]
    gd, gs, gn = d[sel], s[sel], n[sel]
    out["albedo_rmse"] = float(np.sqrt(np.mean((fd - gd) ** 2)))
    out["albedo_bias_rgb"] = [float(v) for v in (fd - gd).mean(axis=0)]
    factors, rmse = scale_corrected_rmse(fd, gd)
    out["albedo_scale_factors_rgb"] = [float(v) for v in factors]
    out["albedo_rmse_scale_corrected"] = rmse
    out["albedo_gt_mean_rgb"] = [float(v) for v in gd.mean(axis=0)]
    out["albedo_high_frequency_rms"] = high_frequency_rms(np.asarray(fit["diffuse"], np.float64)[..., :3] - d, sel)
    if openness is not None:
        op = np.asarray(openness, np.float64)[sel]
        out["albedo_high_frequency_rms_concave"] = high_frequency_rms(
            np.asarray(fit["diffuse"], np.float64)[..., :3] - d, sel & (np.asarray(openness) < CONCAVE_OPENNESS))
        for name, part in (("concave", op < CONCAVE_OPENNESS), ("open", op >= CONCAVE_OPENNESS)):
            out[f"{name}_texels"] = int(part.sum())
            out[f"albedo_rmse_{name}"] = float(np.sqrt(np.mean((fd[part] - gd[part]) ** 2))) if part.any() else None
            out[f"albedo_bias_{name}"] = float(np.mean(fd[part] - gd[part])) if part.any() else None
    out["specular_rel_error"] = float(np.mean(np.abs(fs_ - gs)) / max(float(np.mean(gs)), 1e-300))
    out["specular_bias"] = float(np.mean(fs_) / max(float(np.mean(gs)), 1e-300) - 1.0)
    out["specular_gt_mean"] = float(np.mean(gs))
    ang = angles_deg(fn, gn)
    out["normal_mean_deg"] = float(np.mean(ang))
    out["normal_median_deg"] = float(np.median(ang))
    out["normal_p95_deg"] = float(np.percentile(ang, 95))
    if mesh_normal is not None:
        out["mesh_normal_mean_deg"] = float(np.mean(angles_deg(np.asarray(mesh_normal, np.float64)[sel], gn)))
    return out


#: texels below this openness count as concave in the benchmark's split (issue 15's definition: nose
#: sides, eye sockets, under the chin, mouth corners)
CONCAVE_OPENNESS = 0.8
#: the Gaussian (texels) whose blur the high-frequency part of an error map is taken against
HIGH_FREQUENCY_SIGMA = 2.0


def high_frequency_rms(err, sel) -> float:
    """RMS over `sel` (R, R) of err (R, R, C) minus its Gaussian blur (sigma HIGH_FREQUENCY_SIGMA
    texels, normalized over `sel`): the texel-to-texel noise of an error map (the sampling noise of
    indirect light, paper Fig. 8), without its smooth part."""
    m = sel.astype(np.float64)
    den = gaussian_filter(m, HIGH_FREQUENCY_SIGMA)
    e = np.where(sel[..., None], err, 0.0)
    blur = np.stack([gaussian_filter(e[..., c], HIGH_FREQUENCY_SIGMA) for c in range(e.shape[2])], -1)
    hf = e - blur / np.maximum(den, 1e-12)[..., None]
    return float(np.sqrt(np.mean(hf[sel] ** 2)))


def openness_image(capture, R, rays: int = 64, base: int = 256) -> np.ndarray:
    """(R, R) each texel's openness (appearance.indirect.openness: 64 rays per texel of a 256^2
    bake, bilinear to R; cached per capture and R): the split of the map errors into concave and
    open texels, the same for every model and resolution."""
    return texel_images(capture, R, rays, base)[1]


def scale_corrected_rmse(fit, gt) -> tuple[np.ndarray, float]:
    """(per-channel factors k, RMSE of k * fit - gt) for (N, C) values: k_c = sum f g / sum f^2
    minimizes sum (k_c f - g)^2 channel by channel. What is left is the albedo's error beyond a
    global scale per channel (the exposure and colour balance of the lights, or a fit's scale bias)."""
    f, g = np.asarray(fit, np.float64), np.asarray(gt, np.float64)
    ff = np.sum(f * f, axis=0)
    k = np.where(ff > 0, np.sum(f * g, axis=0) / np.where(ff > 0, ff, 1.0), 1.0)
    return k, float(np.sqrt(np.mean((k * f - g) ** 2)))


_TEXEL_IMAGES: dict = {}
_BASE_OPENNESS: dict = {}


def mesh_normal_image(capture, R) -> np.ndarray:
    """(R, R, 3) the mesh's interpolated normals baked at R (cached per capture and R)."""
    return texel_images(capture, R)[0]


def texel_images(capture, R, rays: int = 64, base: int = 256) -> tuple:
    """(mesh normals (R, R, 3), openness (R, R)) from one bake at R, the openness measured once per
    capture on a `base`^2 bake (mesh_normal_image, openness_image)."""
    key = (str(capture.root), int(R), int(rays), int(base))
    if key not in _TEXEL_IMAGES:
        mesh = load_obj(capture.path(capture.mesh))
        bkey = (str(capture.root), int(rays), int(base))
        if bkey not in _BASE_OPENNESS:
            g0 = bake(mesh, base)
            _BASE_OPENNESS[bkey] = (g0, ind.openness(g0, RayCaster(mesh), np.arange(g0.n_texels), rays, seed=0))
        g0, op = _BASE_OPENNESS[bkey]
        geom = g0 if R == base else bake(mesh, int(R))
        vals = op if R == base else np.clip(sample_coarser_map(g0, op[:, None], geom)[:, 0], 0.0, 1.0)
        _TEXEL_IMAGES[key] = (geom.to_image(geom.normal), geom.to_image(vals, fill=1.0))
    return _TEXEL_IMAGES[key]


def angles_deg(a, b):
    a = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-300)
    b = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), 1e-300)
    return np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", a, b), -1.0, 1.0)))


def map_change(a: dict, b: dict) -> dict:
    """How much maps `b` differ from reference maps `a` over the texels both solved."""
    fa = a["mask"] if a["mask"].ndim == 2 else a["mask"][..., 0]
    fb = b["mask"] if b["mask"].ndim == 2 else b["mask"][..., 0]
    sel = (fa > 0.5) & (fb > 0.5)
    if not sel.any():
        return {"texels": 0}
    da, db = a["diffuse"][..., :3][sel].astype(np.float64), b["diffuse"][..., :3][sel].astype(np.float64)
    sa = (a["specular"] if a["specular"].ndim == 2 else a["specular"][..., 0])[sel].astype(np.float64)
    sb = (b["specular"] if b["specular"].ndim == 2 else b["specular"][..., 0])[sel].astype(np.float64)
    ang = angles_deg(a["normal"][..., :3][sel].astype(np.float64), b["normal"][..., :3][sel].astype(np.float64))
    return {"texels": int(sel.sum()),
            "mask_changed_texels": int(((fa > 0.5) != (fb > 0.5)).sum()),
            "albedo_rel_rms": float(np.sqrt(np.mean((db - da) ** 2)) / max(float(np.sqrt(np.mean(da ** 2))), 1e-300)),
            "specular_rel_mean_abs": float(np.mean(np.abs(sb - sa)) / max(float(np.mean(np.abs(sa))), 1e-300)),
            "normal_mean_deg": float(np.mean(ang)), "normal_max_deg": float(np.max(ang)),
            # the normals' change as a fraction: RMS |n_b - n_a| (unit vectors, ~ radians)
            "normal_rel_rms": float(np.sqrt(np.mean((2 * np.sin(np.radians(ang) / 2)) ** 2)))}


def split_views(cameras) -> tuple[list, list]:
    """(upper, lower) camera names: split at the largest gap of the camera centres' z (no split,
    lower empty, when the centres' z spread less than 1 cm)."""
    z = {c.name: float(c.center[2]) for c in cameras}
    vals = sorted(set(z.values()))
    if len(vals) < 2 or vals[-1] - vals[0] < 0.01:
        return list(z), []
    gaps = np.diff(vals)
    cut = vals[int(np.argmax(gaps))] + gaps.max() / 2
    return [n for n in z if z[n] >= cut], [n for n in z if z[n] < cut]


def time_exponent(points):
    """[(R, seconds)] -> log(t_max / t_min) / log(R_max^2 / R_min^2), smallest to largest R."""
    pts = sorted((r, t) for r, t in points if t)
    if len(pts) < 2 or pts[0][0] == pts[-1][0]:
        return None
    (r0, t0), (r1, t1) = pts[0], pts[-1]
    return math.log(t1 / t0) / math.log((r1 / r0) ** 2)


def read_maps(folder: Path) -> dict:
    return {n: np.asarray(read_exr(folder / f"{n}.exr"), np.float64)
            for n in ("diffuse", "specular", "normal", "mask")}


def read_gt(capture) -> dict:
    maps = (capture.ground_truth or {}).get("maps") or {}
    missing = [k for k in ("diffuse", "specular", "normal") if not maps.get(k)]
    if missing:
        raise FaceLightError(f"bench fit needs a synthetic capture with ground-truth maps (no ground_truth.maps."
                             f"{missing[0]})", str(capture.path("capture.json")))
    out = {k: np.asarray(read_exr(capture.path(maps[k])), np.float64) for k in ("diffuse", "specular", "normal")}
    out["mask"] = np.asarray(read_exr(capture.path(maps["mask"])), np.float64) if maps.get("mask") else None
    return out


def export_commit(commit: str, base: Path) -> tuple[Path, str]:
    """`git archive` of facelight_addon/ at `commit` into base/code_<sha>/ (made once); the fits
    then run from there (`python -P` with PYTHONPATH), untouched by edits to the working tree."""

    root = REPO_ROOT
    r = subprocess.run(["git", "rev-parse", "--verify", f"{commit}^{{commit}}"], cwd=root, capture_output=True,
                       text=True)
    if r.returncode != 0:
        raise FaceLightError(f"FACELIGHT_BENCH_COMMIT: no commit {commit!r} in {root}")
    sha = r.stdout.strip()
    dst = Path(base) / f"code_{sha[:12]}"
    if not (dst / "facelight_addon" / "__init__.py").exists():
        tar = subprocess.run(["git", "archive", "--format=tar", sha, "facelight_addon"], cwd=root,
                             capture_output=True, check=True).stdout
        tmp = dst.with_name(dst.name + ".tmp")
        with tarfile.open(fileobj=io.BytesIO(tar)) as t:
            t.extractall(tmp, filter="data")
        tmp.rename(dst)
    return dst, sha


def _sources_hash(code: Path | None = None) -> list:
    here = (Path(code) / "facelight_addon") if code else CORE_DIR
    out = []
    for name in FIT_SOURCES:
        if not (here / name).exists():  # a commit from before the file existed
            out.append(None)
            continue
        data = (here / name).read_bytes()
        out.append(hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest())
    return out


def _git_commit() -> str | None:
    try:
        r = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO_ROOT,
                           capture_output=True, text=True, timeout=10)
        return r.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


# --- the record -------------------------------------------------------------------------------
@dataclass
class BenchFitRecord:
    capture: str
    lights: str
    models: list
    resolutions: list
    seed: int
    plan: list = field(default_factory=list)
    rows: list = field(default_factory=list)
    plan_checks: list = field(default_factory=list)
    plan_decisions: list = field(default_factory=list)
    exponents: dict = field(default_factory=dict)
    targets: list = field(default_factory=list)
    failures: list = field(default_factory=list)
    views: dict = field(default_factory=dict)
    environment: dict = field(default_factory=dict)
    time_s: float = 0.0
    plot: str | None = None
    sss: list = field(default_factory=lambda: [False])  # the fits' SSS settings, the reference first
    capture_sss: bool = False  # the capture was rendered with subsurface scattering

    def to_dict(self) -> dict:
        return {"benchmark": "fit", "capture": self.capture, "lights": self.lights, "models": self.models,
                "resolutions": self.resolutions, "seed": self.seed, "sss": self.sss[0], "sss_settings": self.sss,
                "capture_sss": self.capture_sss, "plan": self.plan,
                "rows": self.rows, "plan_checks": self.plan_checks, "plan_decisions": self.plan_decisions,
                "time_exponents": self.exponents, "targets": self.targets, "failures": self.failures,
                "views": self.views, "environment": self.environment, "time_s": self.time_s, "plot": self.plot}

    def markdown(self) -> str:
        L = [f"Capture `{self.capture}`, lights `{self.lights}`, {self.sss_text()}; bench total "
             f"{self.time_s:.0f} s.", ""]
        L += ["| model | R | SSS | albedo RMSE | albedo bias R,G,B | albedo RMSE, scale-corrected "
              "| scale factors R,G,B | specular rel. err | specular bias | normal mean ° "
              "| normal median ° | mesh normal ° | re-render fit % | held-out % | held-out photo noise % "
              "| held-out lower views % | held-out upper views % | held-out, cells % | held-out lower, cells % "
              "| time s | peak GiB | commit | fit src |", "|" + "---|" * 23]
        for r in self.rows:
            e, rr = r.get("errors", {}), r.get("rerender", {})
            bias, k = e.get("albedo_bias_rgb"), e.get("albedo_scale_factors_rgb")
            L.append(f"| {r['model']} | {r['resolution']} | {_on(r.get('sss'))} | {_f(e.get('albedo_rmse'), '{:.4f}')} "
                     f"| {', '.join(f'{b:+.3f}' for b in bias) if bias else '–'} "
                     f"| {_f(e.get('albedo_rmse_scale_corrected'), '{:.4f}')} "
                     f"| {', '.join(f'{v:.3f}' for v in k) if k else '–'} "
                     f"| {_f(_pct(e.get('specular_rel_error')), '{:.1f} %')} | {_f(_pct(e.get('specular_bias')), '{:+.1f} %')} "
                     f"| {_f(e.get('normal_mean_deg'), '{:.2f}')} | {_f(e.get('normal_median_deg'), '{:.2f}')} "
                     f"| {_f(e.get('mesh_normal_mean_deg'), '{:.2f}')} "
                     f"| {_f(_pct(rr.get('fit')), '{:.2f}')} | {_f(_pct(rr.get('holdout')), '{:.2f}')} "
                     f"| {_f(_pct(rr.get('holdout_photo_noise')), '{:.1f}')} "
                     f"| {_f(_pct(rr.get('holdout_lower')), '{:.2f}')} | {_f(_pct(rr.get('holdout_upper')), '{:.2f}')} "
                     f"| {_f(_pct(rr.get('holdout_cell')), '{:.2f}')} | {_f(_pct(rr.get('holdout_cell_lower')), '{:.2f}')} "
                     f"| {_f(r.get('total_seconds'), '{:.1f}')} | {_f(_gib(r.get('peak_memory_bytes')), '{:.2f}')} "
                     f"| {(r.get('commit') or '?')[:7]}{'*' if r.get('sources_differ') else ''} "
                     f"| {_src_id(r.get('sources'))} |")
        L += ["", "Albedo RMSE, scale-corrected: each channel of the fitted albedo times its least-squares factor "
              "against the ground truth (the scale factors, sum f g / sum f²), then the RMSE.",
              "", "Mesh normal °: the mesh's own normals (the fit's start and prior) scored over the same texels. "
              "Cells: the re-render residuals and photo values summed over 1/32 x 1/32 cells of the UV map before "
              "the RMS, so the photos' per-pixel noise averages out and a light model's low-frequency shading "
              "error stays."]
        if any(e.get("albedo_rmse_concave") is not None for e in (r.get("errors", {}) for r in self.rows)):
            L += ["", f"Concavities (openness < {CONCAVE_OPENNESS:g}: the cosine-weighted share of a texel's "
                  "hemisphere that sees no mesh, 64 rays per texel of a 256² bake) and open skin; the albedo "
                  f"error's high-frequency RMS (the error minus its Gaussian blur of {HIGH_FREQUENCY_SIGMA:g} "
                  "texels: the texel-to-texel noise); the fit's subsurface profile scale (fit.json sss_scale) "
                  "and its indirect pass (texels that shot rays, seconds):", "",
                  "| model | R | SSS | concave texels | albedo RMSE concave | bias concave | albedo RMSE open "
                  "| bias open | albedo high-frequency RMS | SSS scale | indirect texels | indirect s |",
                  "|" + "---|" * 12]
            for r in self.rows:
                e, ind_ = r.get("errors", {}), r.get("indirect") or {}
                L.append(f"| {r['model']} | {r['resolution']} | {_on(r.get('sss'))} | {e.get('concave_texels', '–')} "
                         f"| {_f(e.get('albedo_rmse_concave'), '{:.4f}')} | {_f(e.get('albedo_bias_concave'), '{:+.4f}')} "
                         f"| {_f(e.get('albedo_rmse_open'), '{:.4f}')} | {_f(e.get('albedo_bias_open'), '{:+.4f}')} "
                         f"| {_f(e.get('albedo_high_frequency_rms'), '{:.4f}')} | {_f(r.get('sss_scale'), '{:.3f}')} "
                         f"| {ind_.get('texels', '–')} | {_f(ind_.get('seconds'), '{:.1f}')} |")
        if any(r.get("sources_differ") for r in self.rows + self.plan_checks):
            L += ["", f"\\* the fit sources ({', '.join(FIT_SOURCES)}) differed from that commit's "
                  "when the run was made (uncommitted changes)."]
        stage_names = []
        for r in self.rows:
            for k in r.get("stage_seconds", {}):
                if k not in stage_names and not k.startswith("level "):  # levels: the parts summed
                    stage_names.append(k)
        if stage_names:
            L += ["", "Run time per stage (seconds; the level stages summed over the coarse-to-fine levels):", "",
                  "| model | R | SSS | levels | " + " | ".join(stage_names) + " | total | wall (process) |",
                  "|" + "---|" * (len(stage_names) + 6)]
            for r in self.rows:
                st = r.get("stage_seconds", {})
                L.append(f"| {r['model']} | {r['resolution']} | {_on(r.get('sss'))} | "
                         f"{','.join(map(str, r.get('levels', [])))} | "
                         + " | ".join(_f(st.get(k), "{:.1f}") for k in stage_names)
                         + f" | {_f(r.get('total_seconds'), '{:.1f}')} | {_f(r.get('wall_s'), '{:.1f}')} |")
        if any(r.get("rerender", {}).get("holdout_denoised") is not None for r in self.rows):
            cols = (("photo noise % (per texel)", "holdout_twin_noise"), ("held-out %", "holdout"),
                    ("noise removed %", "holdout_denoised"), ("lower views, noise removed %", "holdout_lower_denoised"),
                    ("held-out, cells %", "holdout_cell"), ("cells, noise removed %", "holdout_cell_denoised"),
                    ("lower, cells, noise removed %", "holdout_cell_lower_denoised"))
            L += ["", "Held-out re-render errors with the photos' noise taken out (the capture's noise twin: the pair "
                  "frames rendered again with another seed; |R − P|² − |P − Q|²/2 estimates |R − T|² against the "
                  "noise-free image T without bias, facelight_addon.synth):", "",
                  "| model | R | SSS | " + " | ".join(c[0] for c in cols) + " |", "|" + "---|" * (len(cols) + 3)]
            for r in self.rows:
                rr = r.get("rerender", {})
                L.append(f"| {r['model']} | {r['resolution']} | {_on(r.get('sss'))} | "
                         + " | ".join(_f(_pct(rr.get(k)), "{:.2f}") for _, k in cols) + " |")
        if self.exponents:
            L += ["", "Time exponent (log time ratio / log texel ratio, smallest to largest resolution): "
                  + ", ".join(f"{m} {_f(v.get('exponent'), '{:.2f}')} ({v.get('from')}→{v.get('to')})"
                              for m, v in self.exponents.items()) + "."]
        if any(r.get("rerender", {}).get("holdout_photo_noise") for r in self.rows):
            L += ["", "Held-out photo noise: the RMS over the held-out frames of the relative noise the fit "
                  "measured in their photos (fit.json plan, 'frames weighted by their photos' noise'): a re-render "
                  "error against these photos cannot go far below it."]
        if self.views:
            L += ["", f"Views: lower (camera centre z below the largest gap) {', '.join(self.views.get('lower', [])) or 'none'}; "
                  f"upper {', '.join(self.views.get('upper', []))}. Lower/upper errors: mean over the group of the "
                  "per-view held-out rel. RMSE from fit.json."]
        if self.plan_decisions:
            L += ["", "Plan decisions (fit.json \"plan\" of the reference run at the smallest resolution, then "
                  "those only a larger one has):", ""]
            first = self.plan_decisions[0].get("reference") if self.plan_decisions else None
            for d in self.plan_decisions:
                L.append(f"- {d['decision']}"
                         + (f" ({d['reference']})" if d.get("reference") not in (None, first) else "")
                         + f": {d.get('reason', '')}"
                         + (f" (saving: {d['saving']})" if d.get("saving") else "")
                         + f" — {d['switch']}")
        if self.plan_checks:
            L += ["", "Plan check (one extra run per switchable decision, against the reference run):", "",
                  "| decision switched | run | time s | reference s | total Δ s | its stage: reference → run s | saving s "
                  "| saving % of the run "
                  "| albedo Δ rel RMS | specular Δ rel | normal Δ mean ° (max) | normal Δ rel RMS | < 1 % | commit |",
                  "|" + "---|" * 13]
            for c in self.plan_checks:
                ch = c.get("change", {})
                L.append(f"| {c['label']} | {c['key']} | {_f(c.get('seconds'), '{:.1f}')} | {_f(c.get('reference_seconds'), '{:.1f}')} "
                         f"| {_f(c.get('total_saving_s'), '{:+.1f}')} "
                         f"| {c.get('stage', '?')}: {_f(c.get('reference_stage_s'), '{:.2f}')} → {_f(c.get('stage_s'), '{:.2f}')} "
                         f"| {_f(c.get('saving_s'), '{:.2f}')} | {_f(c.get('saving_pct'), '{:.2f} %')} "
                         f"| {_f(_pct(ch.get('albedo_rel_rms')), '{:.3f} %')} | {_f(_pct(ch.get('specular_rel_mean_abs')), '{:.3f} %')} "
                         f"| {_f(ch.get('normal_mean_deg'), '{:.3f}')} ({_f(ch.get('normal_max_deg'), '{:.2f}')}) "
                         f"| {_f(_pct(ch.get('normal_rel_rms')), '{:.3f} %')} | {c.get('below_1pct', '–')} "
                         f"| {(c.get('commit') or '?')[:7]}{'' if c.get('same_sources_as_reference') else ' (fit sources differ from the reference run!)'} |")
            L += ["", "Saving: the time of the decision's own stage (fit.json stages), without the decision minus with "
                  "it, and as a share of that run's total. The totals (and 'total Δ') also move with the load of the "
                  "shared machine between runs, by more than these savings.",
                  "", "Δ: the switched run's maps against the reference's over the texels both solved "
                  "(< 1 %: albedo, specular and normal Δ all below 1 %; normal Δ rel RMS = RMS |n − n_ref|)."]
            L += [f"- {c['key']}: {c['note']}; {c['change'].get('mask_changed_texels', 0)} texels changed their "
                  "solved/unsolved state." for c in self.plan_checks]
        if self.failures:
            L += ["", "Runs that failed or were not run:", ""] + [f"- {f['key']}: {f['error']}" for f in self.failures]
        if self.targets:
            L += ["", "Targets:", "", "| target | checked on | measured | verdict |", "|---|---|---|---|"]
            for t in self.targets:
                L.append(f"| {t['label']} | {t['on']} | {t['measured']} | {t['verdict']} |")
        L += ["", "What ran:", ""] + [f"- {p}" for p in self.plan]
        return "\n".join(L) + "\n"

    def sss_text(self) -> str:
        rendered = "rendered with subsurface scattering" if self.capture_sss else "rendered without it"
        runs = " and ".join(f"{_on(x)} ({SSS_RUN_TEXT[x]})" for x in self.sss)
        return (f"subsurface scattering {runs} (the capture is {rendered}; targets, time exponents and the "
                f"plan check from the {_on(self.sss[0])} runs)")

    def summary(self) -> str:
        v = ", ".join(f"{t['label']}: {t['verdict']}" for t in self.targets)
        return (f"bench fit: {len(self.rows)} fits + {len(self.plan_checks)} plan checks on {self.capture} in "
                f"{self.time_s:.0f} s" + (f"; {len(self.failures)} failed" if self.failures else "")
                + (f"; {v}" if v else ""))


#: decisions of fit.json's plan (by `id`) that are not work-saving switches, and what does switch them
OTHER_SWITCHES = {
    Decision.SSS_ON: "a model choice (--no-sss), not a work saving: not checked",
    Decision.SSS_OFF: "a model choice (--no-sss), not a work saving: not checked",
    Decision.NOISE_WEIGHTS: "an accuracy choice (FitOptions.noise_weights, robust), not a work saving: not checked",
    Decision.FRAMES: "the input (--holdout, --frames): not checked",
    Decision.NOISE_TWIN: "scoring only (--noise-twin): the maps do not depend on it: not checked",
    Decision.SEPARATION: "a model choice (--separation-fresnel), not a work saving: not checked",
    Decision.MUELLER: "follows from the capture and --model: not checked",
    Decision.NO_MUELLER: "follows from the capture: not checked",
    Decision.DISTANT_LIGHTS: "follows from --model: not checked",
    Decision.NEAR_FIELD_KEPT: "follows from the capture's rig (FitOptions.distant_tolerance): not checked",
    Decision.DISTANT_WITHIN_TOLERANCE: "follows from the capture's rig (FitOptions.distant_tolerance): not checked",
    Decision.ROUGHNESS_ESTIMATED: "a model parameter (estimated, or fixed by --roughness): not checked",
    Decision.ROUGHNESS_FIXED: "a model parameter (estimated, or fixed by --roughness): not checked",
    Decision.SPECULAR_PRIOR: "an accuracy choice (FitOptions.specular_prior_sigma), not a work saving: not checked",
    Decision.NO_SPECULAR_PRIOR: "an accuracy choice (FitOptions.specular_prior_sigma): not checked",
}


def _other_switch(decision_id: str | None) -> str:
    return OTHER_SWITCHES.get(decision_id, "no FitOptions switch: not checked")


def _src_id(sources):
    """A short id of the fit sources' blob hashes (FIT_SOURCES; None: a file that commit did not have)."""
    return hashlib.sha1(" ".join(map(str, sources)).encode()).hexdigest()[:7] if sources else "?"


def _on(sss) -> str:
    return "on" if sss else "off"


def _pct(x):
    return None if x is None else 100.0 * x


def _gib(x):
    return None if x is None else x / 2 ** 30


# --- running one fit --------------------------------------------------------------------------
def fit_argv(capture, lights, model, R, holdout, out, overrides=None, noise_twin=False, sss=False) -> list:
    """The command line (after the interpreter) of one benchmark fit (`noise_twin`: also score the
    held-out frames against the capture's noise twin; `sss`: the fit's texture-space SSS on)."""
    overrides = dict(overrides or {})
    if set(overrides) - {"shadow_samples"}:
        opts = {"model": model, "resolution": R, "sss": bool(sss), "holdout": list(holdout), **overrides,
                **({"noise_twin": True} if noise_twin else {})}
        return ["-m", "facelight_addon.bench.fit", "fit-options", json.dumps(opts), str(capture), str(lights), str(out)]
    argv = ["-m", "facelight_addon", "fit", str(capture), "--lights", str(lights), "--model", model,
            "--resolution", str(R)]
    if holdout:
        argv += ["--holdout", ",".join(holdout)]
    argv += ([] if sss else ["--no-sss"]) + (["--noise-twin"] if noise_twin else [])
    if "shadow_samples" in overrides:
        argv += ["--shadow-samples", str(overrides["shadow_samples"])]
    return argv + ["--out", str(out)]


def _inputs_hash(argv) -> str | None:
    """sha1 of the capture.json and lights.json a fit command line reads (a re-rendered capture
    with the same paths must not reuse old runs)."""
    h = hashlib.sha1()
    try:
        if argv[1] == "facelight_addon.bench.fit":  # fit-options OPTS CAPTURE LIGHTS OUT
            files = [Path(argv[4]), Path(argv[5])]
        else:  # fit CAPTURE --lights LIGHTS ...
            files = [Path(argv[argv.index("fit") + 1])]
            if "--lights" in argv:
                files.append(Path(argv[argv.index("--lights") + 1]))
        files = [f / "capture.json" if f.is_dir() else f for f in files]
        for f in files:
            h.update(f.read_bytes())
    except (ValueError, IndexError, OSError):
        return None
    return h.hexdigest()


def run_one(key, argv, run_dir: Path, progress, reuse=True, code=None) -> dict:
    """Run (or reuse) one fit in a fresh process; returns run.json's content plus 'report'.
    `code`: (folder holding an exported facelight_addon, its commit) to run the fit from."""
    run_dir = Path(run_dir)
    maps, info_path = run_dir / "maps", run_dir / "run.json"
    sources = _sources_hash(code[0] if code else None)
    inputs = _inputs_hash(argv)
    if reuse and info_path.exists() and (maps / "fit.json").exists():
        try:
            info = json.loads(info_path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError):
            info = {}
        if (info.get("argv") == argv and info.get("rc") == 0 and info.get("sources") == sources
                and info.get("inputs") == inputs):
            info["report"] = json.loads((maps / "fit.json").read_text(encoding="utf-8"))
            info["reused"] = True
            progress(f"{key}: reusing the finished run in {run_dir} (commit {str(info.get('commit'))[:7]})")
            return info
    if os.environ.get("FACELIGHT_BENCH_NO_RUN", "") not in ("", "0"):
        return {"argv": argv, "error": "not run (FACELIGHT_BENCH_NO_RUN: score finished runs only)"}
    run_dir.mkdir(parents=True, exist_ok=True)
    info = {"argv": argv, "commit": code[1] if code else _git_commit(), "sources": sources, "inputs": inputs,
            "code": str(code[0]) if code else None}
    snap = run_dir / "sources"  # the fit sources as they were at the start (they may be uncommitted)
    snap.mkdir(exist_ok=True)
    src = (Path(code[0]) / "facelight_addon") if code else CORE_DIR
    for name in FIT_SOURCES:
        if (src / name).exists():
            (snap / name).parent.mkdir(parents=True, exist_ok=True)
            (snap / name).write_bytes((src / name).read_bytes())
    progress(f"{key}: {' '.join(['python'] + argv)}" + (f" (code of {code[1][:7]})" if code else ""))
    env, cmd = None, [sys.executable] + argv
    if code:
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(code[0])] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
        cmd = [sys.executable, "-P"] + argv
    t0 = time.perf_counter()
    with open(run_dir / "log.txt", "w", encoding="utf-8") as log:
        rc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=os.getcwd(), env=env).returncode
    info["wall_s"] = time.perf_counter() - t0
    info["rc"] = rc
    info_path.write_text(json.dumps(info, indent=1), encoding="utf-8")
    if rc != 0 or not (maps / "fit.json").exists():
        lines = (run_dir / "log.txt").read_text(encoding="utf-8", errors="replace").strip().splitlines()
        info["error"] = (lines[-1] if lines else f"exit code {rc}")[:300]
        progress(f"{key}: failed ({info['error']})")
        return info
    info["report"] = json.loads((maps / "fit.json").read_text(encoding="utf-8"))
    progress(f"{key}: {info['report'].get('total_seconds', 0):.1f} s")
    return info


def stage_seconds(report) -> dict:
    """fit.json stages -> {name: seconds}, the per-level parts summed over the levels (and each
    level's total under its own name, "level 256")."""
    out = {}
    for st in report.get("stages", []):
        name = st["name"]
        if name.startswith("level "):
            out[name] = float(st["seconds"])
            for k, v in st.items():
                if k in ("name", "seconds", "total"):
                    continue
                if isinstance(v, (int, float)):
                    out[k] = out.get(k, 0.0) + float(v)
        else:
            out[name] = out.get(name, 0.0) + float(st["seconds"])
    return out


def _row(key, model, R, info, gt, upper, lower, mesh_normal=None, openness=None):
    rep = info["report"]
    row = {"key": key, "model": model, "resolution": R, "commit": info.get("commit"),
           "sources": info.get("sources"), "reused": bool(info.get("reused")),
           "sources_differ": bool(info.get("sources")) and info.get("sources") != _committed_sources(info.get("commit")),
           "levels": rep.get("levels"), "total_seconds": rep.get("total_seconds"), "wall_s": info.get("wall_s"),
           "peak_memory_bytes": rep.get("peak_memory_bytes"), "stage_seconds": stage_seconds(rep),
           "solved_texels": rep.get("solved_texels"), "maps": str(Path(info["argv"][-1]))}
    views = rep.get("views", {})

    def group(names, what):
        vals = [views[n][what] for n in names if n in views and views[n].get(what) is not None]
        return float(np.mean(vals)) if vals else None

    row["rerender"] = {"fit": rep.get("fit_rel_rmse"), "holdout": rep.get("holdout_rel_rmse"),
                       "fit_lower": group(lower, "fit_rel_rmse"), "fit_upper": group(upper, "fit_rel_rmse"),
                       "holdout_lower": group(lower, "holdout_rel_rmse"),
                       "holdout_upper": group(upper, "holdout_rel_rmse"),
                       "holdout_cell": rep.get("holdout_cell_rel_rmse"), "fit_cell": rep.get("fit_cell_rel_rmse"),
                       "holdout_cell_lower": group(lower, "holdout_cell_rel_rmse"),
                       "holdout_cell_upper": group(upper, "holdout_cell_rel_rmse"),
                       # with the photos' noise taken out (the noise twin; None without one)
                       "holdout_twin_noise": rep.get("holdout_twin_noise"),
                       "holdout_denoised": rep.get("holdout_rel_rmse_denoised"),
                       "holdout_cell_denoised": rep.get("holdout_cell_rel_rmse_denoised"),
                       "holdout_lower_denoised": group(lower, "holdout_rel_rmse_denoised"),
                       "holdout_cell_lower_denoised": group(lower, "holdout_cell_rel_rmse_denoised"),
                       "per_view": {n: {k: v.get(k) for k in ("fit_rel_rmse", "holdout_rel_rmse",
                                                              "holdout_rel_rmse_denoised")}
                                    for n, v in views.items()}}
    # the photos' own noise (fit.json's plan, when the fit measured it): the floor of a re-render error
    noise = next((d.get("relative_noise") for d in rep.get("plan", []) if isinstance(d.get("relative_noise"), dict)), None)
    if noise:
        frames = rep.get("frames", {})
        held = [noise[n] for n, f in frames.items() if not f.get("fit") and n in noise]
        row["rerender"]["holdout_photo_noise"] = float(np.sqrt(np.mean(np.square(held)))) if held else None
        row["rerender"]["photo_noise"] = dict(noise)
    row["errors"] = map_errors(read_maps(Path(info["argv"][-1])), gt, mesh_normal, openness)
    row["sss_scale"] = (rep.get("sss_scale") or {}).get("value")
    ind_ = next((st.get("indirect") for st in rep.get("level_stats", []) if st.get("indirect")), None)
    if ind_:
        row["indirect"] = {"texels": ind_.get("texels"), "observed_texels": ind_.get("observed_texels"),
                           "threshold": ind_.get("threshold"), "rays_per_texel": ind_.get("rays_per_texel"),
                           "seconds": sum(ind_.get("seconds", {}).get(k, 0.0) for k in ("samples", "pass"))}
    return row


_COMMITTED = {}


def _committed_sources(commit):
    """Blob hashes of the fit sources at `commit` (None when git cannot say)."""
    if not commit:
        return None
    if commit not in _COMMITTED:
        root = REPO_ROOT
        try:
            out = []
            for name in FIT_SOURCES:
                r = subprocess.run(["git", "rev-parse", f"{commit}:facelight_addon/{name}"], cwd=root,
                                   capture_output=True, text=True, timeout=10)
                out.append(r.stdout.strip() if r.returncode == 0 else None)  # None: not in that commit
            _COMMITTED[commit] = out
        except (OSError, subprocess.SubprocessError):
            _COMMITTED[commit] = None
    return _COMMITTED[commit]


# --- targets ----------------------------------------------------------------------------------
def _pick(rows, model, R):
    for r in rows:
        if r["model"] == model and r["resolution"] == R:
            return r
    return None


def _cmp_res(rows, models):
    """TARGET_RES when every model in `models` ran there, else the largest resolution where they all did."""
    common = None
    for m in models:
        rs = {r["resolution"] for r in rows if r["model"] == m and r.get("errors", {}).get("texels")}
        common = rs if common is None else common & rs
    if not common:
        return None
    return TARGET_RES if TARGET_RES in common else max(common)


def targets(rows) -> list:
    out = []

    def add(label, on, measured, ok):
        out.append({"label": label, "on": on, "measured": measured,
                    "verdict": "NOT RUN" if ok is None else ("PASS" if ok else "FAIL")})

    p512 = _pick(rows, "polarized", TARGET_RES)
    e = (p512 or {}).get("errors", {})
    on = f"polarized {TARGET_RES}²" if p512 else f"polarized {TARGET_RES}² (not run)"
    for label, k, lim, fmt in (("albedo RMSE ≤ 0.02", "albedo_rmse", 0.02, "{:.4f}"),
                               ("specular rel. error ≤ 15 %", "specular_rel_error", 0.15, None),
                               ("normal mean ≤ 3°", "normal_mean_deg", 3.0, "{:.2f}°")):
        v = e.get(k)
        txt = "–" if v is None else (f"{100 * v:.1f} %" if fmt is None else fmt.format(v))
        add(label, on, txt, None if v is None else v <= lim)
    # against the photos, at the lighting scale (UV cells: the photo noise averaged out), and both
    # with the photos' noise taken out (the noise twin)
    R = _cmp_res(rows, ["positional", "baseline"])
    if R is None:
        add("positional beats baseline on held-out re-render error by ≥ 25 %", "not run", "–", None)
    for what, label in (("holdout", ""), ("holdout_cell", ", at the lighting scale (1/32 UV cells)"),
                        ("holdout_denoised", ", photo noise removed"),
                        ("holdout_cell_denoised", ", cells, photo noise removed")):
        if R is None:
            break
        b, p = (_pick(rows, m, R)["rerender"].get(what) for m in ("baseline", "positional"))
        if b is None and p is None and what.endswith("denoised"):
            continue  # no noise twin
        gain = None if (b is None or p is None or b <= 0) else (b - p) / b
        add(f"positional beats baseline on held-out re-render error by ≥ 25 %{label}",
            f"{R}²", "–" if gain is None else f"baseline {100 * b:.2f} %, positional {100 * p:.2f} %: {100 * gain:.1f} % lower",
            None if gain is None else gain >= 0.25)
    R = _cmp_res(rows, ["polarized", "positional"])
    if R is None:
        add("polarized beats positional on specular error", "not run", "–", None)
        add("polarized beats positional on the lower views' held-out re-render error", "not run", "–", None)
    else:
        po, pz = _pick(rows, "positional", R), _pick(rows, "polarized", R)
        a, b = po["errors"].get("specular_rel_error"), pz["errors"].get("specular_rel_error")
        add("polarized beats positional on specular error", f"{R}²",
            f"positional {100 * a:.1f} %, polarized {100 * b:.1f} %", b < a)
        for what, label in (("holdout_lower", ""), ("holdout_cell_lower", ", at the lighting scale"),
                            ("holdout_lower_denoised", ", photo noise removed"),
                            ("holdout_cell_lower_denoised", ", cells, photo noise removed")):
            a, b = po["rerender"].get(what), pz["rerender"].get(what)
            if a is None and b is None and what.endswith("denoised"):
                continue
            add(f"polarized beats positional on the lower views' held-out re-render error{label}", f"{R}²",
                "–" if a is None or b is None else f"positional {100 * a:.2f} %, polarized {100 * b:.2f} %",
                None if a is None or b is None else b < a)
    for R, lim in ((512, 60.0), (1024, 240.0)):
        r = _pick(rows, "polarized", R)
        t = None if r is None else r.get("total_seconds")
        add(f"polarized {R}² ≤ {lim:.0f} s", f"polarized {R}²" + ("" if r else " (not run)"),
            "–" if t is None else f"{t:.1f} s", None if t is None else t <= lim)
    full_targets(rows, add)
    peaks = [(r["model"], r["peak_memory_bytes"]) for r in rows if r["resolution"] == 1024 and r.get("peak_memory_bytes")]
    if peaks:
        m, v = max(peaks, key=lambda x: x[1])
        add("peak memory ≤ 6 GB at 1024²", f"max over {len(peaks)} models at 1024² ({m})",
            f"{v / GB:.2f} GB ({v / 2 ** 30:.2f} GiB)", v <= 6 * GB)
    else:
        add("peak memory ≤ 6 GB at 1024²", "1024² not run", "–", None)
    return out


#: "does not raise" the open skin's albedo RMSE: within this of polarized's (the third digit)
OPEN_SKIN_TOLERANCE = 5e-4


def full_targets(rows, add) -> None:
    """Issue 15's targets for the full model against polarized at each resolution both ran: the
    concave texels' albedo RMSE >= 30 % lower, the open skin's not higher (OPEN_SKIN_TOLERANCE),
    the held-out re-render error lower (with the photos' noise removed when there is a twin), and
    at 512^2 and 1024^2 <= 20 % more fit time and <= 25 % more peak memory."""
    both = sorted({r["resolution"] for r in rows if r["model"] == "full"} &
                  {r["resolution"] for r in rows if r["model"] == "polarized"})
    if not both:
        add("full lowers the concave texels' albedo RMSE by ≥ 30 % against polarized", "not run", "–", None)
        return
    for R in both:
        pz, fu = _pick(rows, "polarized", R), _pick(rows, "full", R)
        a, b = pz["errors"].get("albedo_rmse_concave"), fu["errors"].get("albedo_rmse_concave")
        gain = None if a is None or b is None or a <= 0 else (a - b) / a
        add("full lowers the concave texels' albedo RMSE by ≥ 30 % against polarized", f"{R}²",
            "–" if gain is None else f"polarized {a:.4f}, full {b:.4f}: {100 * gain:.1f} % lower",
            None if gain is None else gain >= 0.30)
        a, b = pz["errors"].get("albedo_rmse_open"), fu["errors"].get("albedo_rmse_open")
        add("full does not raise the open skin's albedo RMSE", f"{R}²",
            "–" if a is None or b is None else f"polarized {a:.4f}, full {b:.4f}",
            None if a is None or b is None else b <= a + OPEN_SKIN_TOLERANCE)
        what = "holdout_denoised" if pz["rerender"].get("holdout_denoised") is not None else "holdout"
        a, b = pz["rerender"].get(what), fu["rerender"].get(what)
        add("full lowers the held-out re-render error" + (", photo noise removed" if what.endswith("denoised") else ""),
            f"{R}²", "–" if a is None or b is None else f"polarized {100 * a:.3f} %, full {100 * b:.3f} %",
            None if a is None or b is None else b < a)
        if R in (512, 1024):
            ta, tb = pz.get("total_seconds"), fu.get("total_seconds")
            add("full costs ≤ 20 % more fit time than polarized", f"{R}²",
                "–" if not ta or not tb else f"polarized {ta:.1f} s, full {tb:.1f} s: {100 * (tb / ta - 1):+.1f} %",
                None if not ta or not tb else tb <= 1.2 * ta)
            ma, mb = pz.get("peak_memory_bytes"), fu.get("peak_memory_bytes")
            add("full costs ≤ 25 % more peak memory than polarized", f"{R}²",
                "–" if not ma or not mb else f"polarized {_gib(ma):.2f} GiB, full {_gib(mb):.2f} GiB: "
                                            f"{100 * (mb / ma - 1):+.1f} %",
                None if not ma or not mb else mb <= 1.25 * ma)


# --- plot -------------------------------------------------------------------------------------
def plot(rows, path: Path, title: str) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker  # noqa: F401

    denoised = any(r["rerender"].get("holdout_denoised") is not None for r in rows)
    concave = any(r["errors"].get("albedo_rmse_concave") is not None for r in rows)
    n = 2 + denoised + concave
    fig, axes = plt.subplots(1, n, figsize=(5.4 * n, 4.2))
    panels = [(axes[0], lambda r: _pct(r["rerender"].get("holdout"))),
              (axes[1], lambda r: r["errors"].get("albedo_rmse"))]
    if denoised:
        panels.append((axes[2], lambda r: _pct(r["rerender"].get("holdout_denoised"))))
    if concave:
        panels.append((axes[-1], lambda r: r["errors"].get("albedo_rmse_concave")))
    marks = {"baseline": ("o", "tab:gray"), "positional": ("s", "tab:blue"), "polarized": ("^", "tab:red"),
             "full": ("D", "tab:green")}
    for model, sss in dict.fromkeys((r["model"], bool(r.get("sss"))) for r in rows):
        rs = sorted((r for r in rows if r["model"] == model and bool(r.get("sss")) == sss and r.get("total_seconds")),
                    key=lambda r: r["resolution"])
        mk, col = marks.get(model, ("d", None))
        style = {"ls": "--", "mfc": "none"} if sss else {}
        label = f"{model}, SSS" if sss else model
        for ax, get in panels:
            pts = [(r["total_seconds"], get(r), r["resolution"]) for r in rs if get(r) is not None]
            if not pts:
                continue
            ax.plot([p[0] for p in pts], [p[1] for p in pts], marker=mk, color=col, label=label, **style)
            for x, y, R in pts:
                ax.annotate(f"{R}²", (x, y), textcoords="offset points", xytext=(5, 4), fontsize=8)
    # the floor of the raw error: the photos' noise per texel sample (the noise twin's), else the
    # fit's per-pixel estimate (above the per-texel one: a sample averages ~4 pixels)
    twin = [r["rerender"].get("holdout_twin_noise") for r in rows if r["rerender"].get("holdout_twin_noise")]
    noise = twin or [r["rerender"].get("holdout_photo_noise") for r in rows if r["rerender"].get("holdout_photo_noise")]
    if noise:
        axes[0].axhline(100 * float(np.mean(noise)), color="k", ls="--", lw=0.8,
                        label="held-out photos' own noise" + (" (per texel, noise twin)" if twin else " (per pixel)"))
    axes[0].set_ylabel("held-out re-render rel. RMSE (%)")
    ts = [r["total_seconds"] for r in rows if r.get("total_seconds")]
    axes[1].set_ylabel("diffuse albedo RMSE")
    if denoised:
        axes[2].set_ylabel("held-out re-render rel. RMSE, photo noise removed (%)")
    if concave:
        axes[-1].set_ylabel(f"diffuse albedo RMSE, concave texels (openness < {CONCAVE_OPENNESS:g})")
    for ax in axes:
        ax.set_xlabel("fit run time (s)")
        if ts and max(ts) > 8 * min(ts):  # log time axis only when the times span a decade
            ax.set_xscale("log")
            ax.xaxis.set_major_locator(matplotlib.ticker.LogLocator(subs=(1.0, 2.0, 5.0)))
            ax.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())  # no "3x10^1" labels
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# --- the run ----------------------------------------------------------------------------------
def _resolve_lights(capture, args, plan):
    if getattr(args, "lights", None):
        plan.append(f"lights: {args.lights} (--lights)")
        return Path(args.lights)
    own = capture.root / "lights.json"
    if own.exists():
        plan.append(f"lights: {own} (the calibrated lights)")
        return own
    gt = (capture.ground_truth or {}).get("lights")
    if gt and capture.path(gt).exists():
        plan.append(f"lights: {capture.path(gt)} (ground truth: the capture has no calibrated lights.json)")
        return capture.path(gt)
    raise FaceLightError("no lights: the capture has no lights.json (run calibrate) and no ground-truth lights",
                         str(capture.root))


def _paths_of(args, capture):
    out = getattr(args, "out", None)
    if out:
        out = Path(out)
        if out.is_dir() or not out.suffix:
            out = out / "bench_fit.json"
    else:
        out = capture.root / "report" / "bench_fit.json"
    return out, out.parent / "runs"


def run_bench_fit(args, progress=lambda m: None) -> BenchFitRecord:
    t_all = time.perf_counter()
    models = parse_list(getattr(args, "models", None) or ",".join(MODELS), str, "models")
    bad = [m for m in models if m not in MODELS]
    if bad:
        raise FaceLightError(f"--models: unknown model {bad[0]!r} (expected {', '.join(MODELS)})")
    resolutions = sorted(set(parse_list(getattr(args, "resolutions", None) or "256,512,1024", int, "resolutions")))
    for R in resolutions:
        check_resolution(R)
    seed = int(getattr(args, "seed", 0) or 0)
    path = Path(getattr(args, "capture", None) or default_capture_path())
    if not (path / "capture.json").exists() and not (path.is_file() and path.suffix == ".json"):
        raise FaceLightError("no capture here (capture.json missing; make one with `synth`)", str(path))
    capture = load_capture(path)
    gt = read_gt(capture)
    plan = []
    lights = _resolve_lights(capture, args, plan)
    out, runs = _paths_of(args, capture)
    names = [f.name for f in capture.frames]
    holdout = [h for h in HOLDOUT if h in names]
    if len(holdout) == len(names):
        holdout = holdout[:-1]
    upper, lower = split_views(capture.cameras)
    # score against the noise twin when the capture has one for every held-out frame
    twin_images = ((capture.ground_truth or {}).get("noise_twin") or {}).get("images") or {}
    twin = bool(holdout) and all(h in twin_images for h in holdout)
    do_checks = bool(getattr(args, "plan_checks", True))
    ref_model = "polarized" if "polarized" in models else models[0]
    R0 = resolutions[0]
    has_sss = capture_has_sss(capture)
    settings = sss_settings(getattr(args, "sss", None), has_sss)
    rec = BenchFitRecord(str(path), str(lights), models, resolutions, seed, sss=settings, capture_sss=has_sss)
    rec.views = {"upper": upper, "lower": lower,
                 "z": {c.name: round(float(c.center[2]), 4) for c in capture.cameras}}
    plan += [
        f"fits: models {', '.join(models)} x resolutions {', '.join(map(str, resolutions))}"
        f"{' x SSS ' + ' and '.join(_on(x) for x in settings) if len(settings) > 1 else ''}, each in a fresh process "
        f"(`python -m facelight_addon fit ...{'' if settings[0] else ' --no-sss'}`), coarse to fine from 256",
        "subsurface scattering " + " and ".join(f"{_on(x)} ({SSS_RUN_TEXT[x]})" for x in settings)
        + (": the capture is rendered with it (ground_truth.params.subsurface)" if has_sss else
           ": the synthetic capture is rendered without it"),
        f"held out: {', '.join(holdout) or 'none'} (only re-rendered and scored); fitted: the other "
        f"{len(names) - len(holdout)} frames",
        "held-out frames also scored against the capture's noise twin (--noise-twin): the errors with the photos' "
        "noise removed" if twin else "no noise twin in the capture (or not of every held-out frame): raw held-out "
        "errors only",
        f"ground truth: {', '.join(f'{k} {v.shape[1]}x{v.shape[0]}' for k, v in gt.items() if v is not None)}, "
        "area-averaged to each fit resolution",
        f"views: lower {', '.join(lower) or 'none'} / upper {', '.join(upper)} (split at the largest gap of the camera centres' z)",
        (f"plan check: {ref_model} with each switchable decision flipped: "
         + "; ".join(f"{v[2]} (at {plan_check_resolution(k, resolutions) or 'no benchmarked resolution: skipped'})"
                     for k, v in PLAN_CHECKS.items())) if do_checks else "plan check: skipped",
        f"runs in {runs}; a finished run with the same command line is reused",
    ]
    for p in plan:
        progress(p)
    rec.plan = plan
    rec.environment = {"cpus": os.cpu_count(), "python": sys.version.split()[0],
                       "load_average_at_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
                       "commit_at_start": _git_commit()}
    reuse = os.environ.get("FACELIGHT_BENCH_FRESH", "") in ("", "0")
    code = None
    if os.environ.get("FACELIGHT_BENCH_COMMIT"):
        code = export_commit(os.environ["FACELIGHT_BENCH_COMMIT"], runs.parent)
        rec.plan.append(f"fits run from `git archive` of commit {code[1][:12]} ({code[0]}), FACELIGHT_BENCH_COMMIT")
        progress(rec.plan[-1])
    rec.environment["fit_code_commit"] = code[1] if code else None

    # the reference model first at each resolution, the plan checks right after the smallest one
    order = [ref_model] + [m for m in models if m != ref_model]
    jobs = []
    for R in resolutions:
        for sss in settings:
            jobs += [(run_key(m, R, sss), m, R, None, sss) for m in order]
            if do_checks and sss == settings[0]:
                jobs += [(run_key(ref_model, R, sss, k), ref_model, R, k, sss) for k in PLAN_CHECKS
                         if plan_check_resolution(k, resolutions) == R]
    infos = {}
    for ji, (key, m, R, check, sss) in enumerate(jobs):
        if ji:  # the record so far, so a stopped bench still leaves every finished run's figures
            _finish(rec, infos, models, ref_model, R0, do_checks, path, out, t_all, progress, final=False)
        argv = fit_argv(path, lights, m, R, holdout, runs / key / "maps",
                        PLAN_CHECKS[check][1] if check else None, noise_twin=twin, sss=sss)
        info = run_one(key, argv, runs / key, progress, reuse=reuse, code=code)
        infos[key] = info
        if "report" not in info:
            rec.failures.append({"key": key, "error": info.get("error", "no fit.json")})
            continue
        if check is None:
            try:
                rec.rows.append(dict(_row(key, m, R, info, gt, upper, lower, mesh_normal_image(capture, R),
                                         openness_image(capture, R)),
                                     sss=sss))
            except FaceLightError as err:
                rec.failures.append({"key": key, "error": f"scoring: {err}"})
    return _finish(rec, infos, models, ref_model, R0, do_checks, path, out, t_all, progress, final=True)


def _finish(rec, infos, models, ref_model, R0, do_checks, path, out, t_all, progress, final):
    """Plan checks, exponents, targets, plot and the files, from the runs finished so far."""
    ref_sss = rec.sss[0]
    rec.rows.sort(key=lambda r: (r["resolution"], r.get("sss") != ref_sss, models.index(r["model"])))
    ref_rows = [r for r in rec.rows if r.get("sss", False) == ref_sss]
    rec.plan_decisions, rec.plan_checks, rec.exponents = [], [], {}
    # the plan decisions of the reference run at R0, then those only a check's larger reference has
    seen = set()
    resolutions = [R0] + sorted({plan_check_resolution(k, rec.resolutions) for k in PLAN_CHECKS} - {None, R0})
    for R in resolutions:
        info = infos.get(run_key(ref_model, R, ref_sss), {})
        for d in info.get("report", {}).get("plan", []):
            if d.get("decision") in seen:
                continue
            seen.add(d.get("decision"))
            sw = [k for k, v in PLAN_CHECKS.items() if d.get("id") == v[0]]
            rec.plan_decisions.append({
                "id": d.get("id"), "decision": d.get("decision"), "reason": d.get("reason"), "saving": d.get("saving"),
                "reference": run_key(ref_model, R, ref_sss),
                "switch": (f"switchable: checked below ({sw[0]})" if sw and do_checks else
                           "switchable" if sw else _other_switch(d.get("id")))})
    if do_checks:
        for k, (dec, over, label) in PLAN_CHECKS.items():
            Rk = plan_check_resolution(k, rec.resolutions)
            ref_key = run_key(ref_model, Rk, ref_sss)
            info = infos.get(run_key(ref_model, Rk, ref_sss, k), {})
            if Rk is None or "report" not in info or "report" not in infos.get(ref_key, {}):
                continue
            ref_rep = infos[ref_key]["report"]
            ref_maps = read_maps(Path(infos[ref_key]["argv"][-1]))
            t_ref, t = ref_rep.get("total_seconds"), info["report"].get("total_seconds")
            ch = map_change(ref_maps, read_maps(Path(info["argv"][-1])))
            # the saving of the decision: time without it minus time with it
            off_is_ref = k in CHEAPER_SWITCH  # e.g. shadows off is cheaper: the reference is the costly side
            total_saving = (t - t_ref) if not off_is_ref else (t_ref - t)
            st_ref = stage_seconds(ref_rep).get(PLAN_CHECK_STAGE.get(k), 0.0)
            st = stage_seconds(info["report"]).get(PLAN_CHECK_STAGE.get(k), 0.0)
            # the saving: the decision's own stage (the totals also move with the machine's load)
            saving = (st - st_ref) if not off_is_ref else (st_ref - st)
            base = t if not off_is_ref else t_ref
            below = all(ch.get(x, 1.0) < 0.01 for x in ("albedo_rel_rms", "specular_rel_mean_abs", "normal_rel_rms"))
            rec.plan_checks.append({
                "key": run_key(ref_model, Rk, ref_sss, k), "reference": ref_key, "decision": dec, "label": label,
                "options": over,
                "seconds": t, "reference_seconds": t_ref, "saving_s": saving, "total_saving_s": total_saving,
                "saving_pct": 100.0 * saving / base if base else None, "change": ch,
                "below_1pct": "yes" if below else "no", "commit": info.get("commit"),
                "sources_differ": bool(info.get("sources")) and info.get("sources") != _committed_sources(info.get("commit")),
                "same_sources_as_reference": info.get("sources") == infos[ref_key].get("sources"),
                "stage": PLAN_CHECK_STAGE.get(k),
                "stage_s": stage_seconds(info["report"]).get(PLAN_CHECK_STAGE.get(k), 0.0),
                "reference_stage_s": stage_seconds(ref_rep).get(PLAN_CHECK_STAGE.get(k), 0.0),
                "stage_seconds": stage_seconds(info["report"]),
                "reference_stage_seconds": stage_seconds(ref_rep),
                "note": (f"the saving is what turning {CHEAPER_SWITCH[k]} off would save (the reference has it); "
                         f"the maps' change is what {CHEAPER_SWITCH[k]} contributes"
                         if off_is_ref else COSTLIER_NOTE.get(k, "the saving is the reference's against the switched run"))})

    for m in models:
        pts = [(r["resolution"], r["total_seconds"]) for r in ref_rows if r["model"] == m]
        if len(pts) >= 2:
            pts.sort()
            rec.exponents[m] = {"exponent": time_exponent(pts), "from": pts[0][0], "to": pts[-1][0],
                                "seconds": dict((str(a), b) for a, b in pts)}
    rec.targets = targets(ref_rows)
    rec.time_s = time.perf_counter() - t_all
    if hasattr(os, "getloadavg"):
        rec.environment["load_average_at_end"] = list(os.getloadavg())

    if rec.rows:
        commits = sorted({(r.get("commit") or "?")[:7] for r in rec.rows})
        rec.plot = str(plot(rec.rows, out.with_suffix(".png"),
                            f"{path.name}: error against fit run time (SSS {' and '.join(map(_on, rec.sss))}; "
                            f"commit {', '.join(commits)})"))
    md = rec.markdown()
    write_json_atomic(out, dict(rec.to_dict(), complete=final))
    write_text_atomic(out.with_suffix(".md"), "# bench fit\n\n" + ("" if final else "(partial: the bench is still "
                      "running)\n\n") + md)
    if final:
        print(md)
        progress(f"wrote {out}, {out.with_suffix('.md')}" + (f" and {rec.plot}" if rec.plot else ""))
    return rec


# --- `python -m facelight_addon.bench.fit fit-options OPTIONS_JSON CAPTURE LIGHTS OUT` ----------
def _fit_options_main(argv) -> int:
    """One fit with FitOptions fields the fit CLI has no switch for (the plan check), in its own
    process like the CLI's, printing the same one-line summary."""

    if len(argv) != 4:
        print("usage: python -m facelight_addon.bench.fit fit-options OPTIONS_JSON CAPTURE LIGHTS OUT", file=sys.stderr)
        return 2
    try:
        opts = FitOptions(**json.loads(argv[0]))
        r = run_fit(argv[1], argv[2], opts, argv[3],
                    progress=lambda f, m: print(f"facelight: {100 * f:5.1f} % {m}", file=sys.stderr, flush=True)).report
    except FaceLightError as err:
        print(f"facelight: error: {err}", file=sys.stderr)
        return 1
    print(f"facelight: {r['model']} at {r['resolution']}^2: {r['total_seconds']:.1f} s, peak "
          f"{r['peak_memory_bytes'] / 2 ** 30:.2f} GiB", file=sys.stderr)
    return 0


if __name__ == "__main__":
    if len(sys.argv) >= 2 and sys.argv[1] == "fit-options":
        sys.exit(_fit_options_main(sys.argv[2:]))
    print("usage: python -m facelight_addon.bench.fit fit-options OPTIONS_JSON CAPTURE LIGHTS OUT", file=sys.stderr)
    sys.exit(2)
