"""What the report says, gathered from a capture folder's files into one JSON-ready dict
(report.json): the capture, the lights (lights.json and, for a synthetic capture, its ground truth),
every fit (fit.json and its maps; with ground truth, the maps' errors), the Cycles compare
(renders/compare.json), and numerical health. Nothing is computed here that the files do not
hold, except the ground-truth errors, which need the maps and the truth."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..base.errors import FaceLightError
from ..bench import fit as bench_fit

#: a fit's last LM iteration lowering its cost by more than this share counts as not converged
CONVERGED_SHARE = 1e-3
#: a bar's condition number above this is reported (the light fit's own warning level)
BAR_CONDITION_WARN = 1e4


def read_json(path: Path, what: str) -> dict:
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FaceLightError(f"report: no {what}", str(path)) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise FaceLightError(f"report: {what} is not valid JSON ({e})", str(path)) from None


def find_fits(root: Path, extra: list | None = None) -> list[Path]:
    """The fit folders: CAPTURE/maps and CAPTURE/maps_* holding a fit.json, then `extra`."""
    found = [p for p in [root / "maps", *sorted(root.glob("maps_*"))] if (p / "fit.json").is_file()]
    for p in extra or []:
        p = Path(p)
        if not (p / "fit.json").is_file():
            raise FaceLightError("report: the fit folder has no fit.json", str(p / "fit.json"))
        if p.resolve() not in {f.resolve() for f in found}:
            found.append(p)
    return found


def capture_summary(cap, mesh) -> dict:
    cams = [{"name": c.name, "width": int(c.width), "height": int(c.height),
             "cross_polarized": c.polarizer_angle_deg is not None} for c in cap.cameras]
    frames = [{"name": f.name, "lights_on": "all" if f.lights_on == "all" else len(f.lights_on)} for f in cap.frames]
    gt = cap.ground_truth or None
    params = (gt or {}).get("params") or {}
    return {"path": str(cap.root), "cameras": cams, "n_cameras": len(cams),
            "n_cross_polarized": sum(c["cross_polarized"] for c in cams), "n_bars": len(cap.bars),
            "frames": frames, "n_frames": len(frames),
            "mirror_sphere": cap.mirror_sphere is not None and bool(cap.mirror_sphere.images),
            "mesh": {"file": cap.mesh, "vertices": int(len(mesh.vertices)), "faces": int(mesh.n_faces)},
            "ground_truth": gt is not None,
            "synthetic": {k: params[k] for k in ("preset", "seed", "skin", "roughness") if k in params} or None}


def _bar_corners(b: dict) -> np.ndarray:
    c, u, v = (np.asarray(b[k], float) for k in ("center", "width_axis", "height_axis"))
    hw, hh = 0.5 * float(b["width"]), 0.5 * float(b["height"])
    return np.array([c - hw * u - hh * v, c + hw * u - hh * v, c + hw * u + hh * v, c - hw * u + hh * v])


def _total_intensity(b: dict) -> float:
    return float(sum(np.mean(p["intensity"]) for p in b.get("points", [])))


def lights_section(cap, lights_path: Path | None) -> dict | None:
    """lights.json's bars, residuals and decisions; with the capture's ground-truth lights, each
    bar's centre (mm), normal (degrees) and total intensity errors."""
    if lights_path is None or not Path(lights_path).is_file():
        return None
    doc = read_json(lights_path, "lights.json")
    cal = doc.get("calibration") or {}
    truth = {}
    gt_path = cap.root / "gt" / "lights.json"
    if gt_path.is_file():
        truth = {b["name"]: b for b in read_json(gt_path, "ground-truth lights").get("bars", [])}
    outliers = {str(o.get("bar", o)) if isinstance(o, dict) else str(o) for o in cal.get("outliers") or []}
    bars = []
    for b in doc.get("bars", []):
        prior = b.get("prior") or {}
        unc = b.get("uncertainty") or {}
        row = {"name": b["name"], "width_m": float(b["width"]), "height_m": float(b["height"]),
               "residual_px": b.get("residual_px"), "condition": b.get("condition"),
               "corner_mm": unc.get("corner_mm"), "normal_deg": unc.get("normal_deg"),
               "held_by_prior": bool(prior.get("held_by_prior", False)), "outline_stage": b.get("outline_stage"),
               "intensity_source": b.get("intensity_source"), "outlier": b["name"] in outliers,
               "corners": _bar_corners(b).tolist()}
        t = truth.get(b["name"])
        if t is not None:
            row["truth_centre_mm"] = 1000.0 * float(np.linalg.norm(np.subtract(b["center"], t["center"])))
            cosang = abs(float(np.dot(b["normal"], t["normal"])))
            row["truth_normal_deg"] = math.degrees(math.acos(min(1.0, cosang)))
            ti = _total_intensity(t)
            row["truth_intensity_percent"] = 100.0 * (_total_intensity(b) / ti - 1.0) if ti > 0 else None
        bars.append(row)
    sphere = doc.get("sphere")
    return {"file": str(lights_path), "n_bars": len(bars), "bars": bars, "sphere": sphere,
            "condition": cal.get("condition"), "corners": cal.get("corners"), "stages": cal.get("stages"),
            "decisions": [{"id": i, "decision": d} for i, d in zip(cal.get("decision_ids") or [],
                                                                   cal.get("decisions") or [])],
            "warnings": list(cal.get("warnings") or []), "outliers": sorted(outliers),
            "skipped_bars": list(cal.get("skipped_bars") or []), "timings_s": cal.get("timings_s") or {},
            "ground_truth": bool(truth),
            "truth_summary": _truth_summary(bars) if truth else None}


def _truth_summary(bars) -> dict:
    def rms(k):
        v = [b[k] for b in bars if b.get(k) is not None]
        return float(np.sqrt(np.mean(np.square(v)))) if v else None
    return {"centre_mm_rms": rms("truth_centre_mm"), "normal_deg_rms": rms("truth_normal_deg"),
            "intensity_percent_rms": rms("truth_intensity_percent")}


def _stage_seconds(fit: dict) -> dict:
    out = {}
    for s in fit.get("stages", []):
        if s["name"].startswith("level "):
            for k, v in s.items():
                if k not in ("name", "seconds", "total"):
                    out[k] = out.get(k, 0.0) + float(v)
        else:
            out[s["name"]] = out.get(s["name"], 0.0) + float(s["seconds"])
    return {k: round(v, 3) for k, v in out.items()}


def _convergence(fit: dict) -> list[dict]:
    """Per level and outer iteration: the last LM iteration's share of the cost it removed."""
    by = {}
    for it in fit.get("iterations", []):
        by.setdefault(it["level"], []).append(it)
    out = []
    for level, its in by.items():
        if len(its) < 2:
            continue
        a, b = float(its[-2]["cost"]), float(its[-1]["cost"])
        share = (a - b) / a if a > 0 else 0.0
        out.append({"level": level, "iterations": len(its), "last_share": share,
                    "converged": share <= CONVERGED_SHARE})
    return out


def fit_section(folder: Path, name: str, maps: dict, gt, cap, texel_cache: dict) -> dict:
    """One fit's row of report.json from its fit.json and its `maps` (bench.fit.read_maps)."""
    fit = read_json(folder / "fit.json", "fit.json")
    spec = fit.get("specular_prior") or {}
    rough = fit.get("roughness") or {}
    sss = fit.get("sss_scale") or None
    row = {"name": name, "folder": str(folder), "model": fit.get("model"), "resolution": fit.get("resolution"),
           "total_seconds": fit.get("total_seconds"), "peak_memory_bytes": fit.get("peak_memory_bytes"),
           "fit_rel_rmse": fit.get("fit_rel_rmse"), "holdout_rel_rmse": fit.get("holdout_rel_rmse"),
           "holdout_rel_rmse_denoised": fit.get("holdout_rel_rmse_denoised"),
           "holdout_frames": [f for f, d in (fit.get("frames") or {}).items() if not d.get("fit", True)],
           "solved_texels": fit.get("solved_texels"), "regularized_texels": fit.get("regularized_texels"),
           "roughness": {k: rough.get(k) for k in ("value", "estimated", "sigma", "chi2_per_dof", "at_bound")},
           "specular_prior": {k: spec.get(k) for k in ("applied", "mean", "sigma", "fallback_share")},
           "sss_scale": None if sss is None else {k: sss.get(k) for k in ("value", "estimated", "best_scale", "z",
                                                                          "taken", "scored_on")},
           "stage_seconds": _stage_seconds(fit),
           "plan": [{k: p.get(k) for k in ("id", "decision", "reason", "saving")} for p in fit.get("plan", [])],
           "convergence": _convergence(fit),
           "indirect": _indirect(fit)}
    if gt is not None:
        R = int(fit.get("resolution") or 256)
        if R not in texel_cache:
            texel_cache[R] = bench_fit.texel_images(cap, R)
        mesh_normal, openness = texel_cache[R]
        if maps["diffuse"].shape[0] != R:
            raise FaceLightError(f"report: the maps are {maps['diffuse'].shape[0]}^2, fit.json says {R}^2",
                                 str(folder / "diffuse.exr"))
        e = bench_fit.map_errors(maps, gt, mesh_normal, openness)
        row["truth"] = {k: e.get(k) for k in ("albedo_rmse", "albedo_rmse_concave", "albedo_rmse_open",
                                              "specular_rel_error", "normal_mean_deg", "mesh_normal_mean_deg")}
    return row


def _indirect(fit: dict) -> dict | None:
    for s in fit.get("level_stats", []):
        ind = s.get("indirect")
        if ind:
            return {k: ind.get(k) for k in ("texels", "observed_texels", "rays_per_texel", "threshold")}
    return None


def compare_section(renders: Path) -> dict | None:
    path = renders / "compare.json"
    if not path.is_file():
        return None
    doc = read_json(path, "compare.json")
    rows = []
    for r in doc.get("results", []):
        rows.append({k: r.get(k) for k in ("frame", "camera", "cross_polarized", "rmse_rel", "bias_rel",
                                           "mean_abs_rel_error", "error_scale", "photo_mean", "compare_png")}
                    | {"maps": (r.get("settings") or {}).get("maps"), "lights": (r.get("settings") or {}).get("lights"),
                       "error_scale_rel": (r.get("settings") or {}).get("error_scale_rel")})
    return {"file": str(path), "results": rows}


def health(lights: dict | None, fits: list[dict]) -> list[dict]:
    """Every measured sign that something fell back or is weak, with what the code did about it."""
    out = []

    def add(where, what, value, status, meaning):
        out.append({"where": where, "what": what, "value": value, "status": status, "meaning": meaning})

    if lights is not None:
        add("lights", "condition number of the corner solve", lights.get("condition"), "ok"
            if (lights.get("condition") or 0) < BAR_CONDITION_WARN else "weak",
            "the geometry's sensitivity to corner noise")
        worst = max(lights["bars"], key=lambda b: b.get("condition") or 0, default=None)
        if worst is not None:
            add("lights", f"worst bar condition ({worst['name']})", worst.get("condition"),
                "ok" if (worst.get("condition") or 0) < BAR_CONDITION_WARN else "weak",
                "one bar's sensitivity to its corners")
        held = [b["name"] for b in lights["bars"] if b["held_by_prior"]]
        add("lights", "bars whose orientation the prior holds", len(held), "fallback" if held else "ok",
            "the mirror photos left these bars' normals undetermined; the aim prior set them" if held else
            "every bar's orientation came from the photos")
        add("lights", "outlier bars", len(lights["outliers"]), "fallback" if lights["outliers"] else "ok",
            "left out of the joint fit" if lights["outliers"] else "none")
        add("lights", "skipped bars", len(lights["skipped_bars"]), "fallback" if lights["skipped_bars"] else "ok",
            "not in lights.json" if lights["skipped_bars"] else "none")
        for w in lights["warnings"]:
            add("lights", "warning", w, "weak", "from calibrate")
    for f in fits:
        where = f["name"]
        bad = [c for c in f["convergence"] if not c["converged"]]
        add(where, "LM convergence (last iteration's share of the cost)",
            max((c["last_share"] for c in f["convergence"]), default=0.0), "weak" if bad else "ok",
            f"{len(bad)} of {len(f['convergence'])} solves still moving" if bad else "every solve settled")
        solved, reg = f.get("solved_texels") or 0, f.get("regularized_texels") or 0
        share = reg / (solved + reg) if solved + reg else 0.0
        add(where, "texels filled from neighbours (too few views or no light)", share,
            "fallback" if share > 0 else "ok", "their maps are the nearest solved texel's, their normals the mesh's")
        sp = f["specular_prior"]
        if sp.get("applied"):
            add(where, "texels whose rho_s the prior holds", sp.get("fallback_share"),
                "fallback" if (sp.get("fallback_share") or 0) > 0 else "ok",
                "no highlight observed there: rho_s is the face's median")
        r = f["roughness"]
        if r.get("estimated"):
            add(where, "roughness at a bound of its search", bool(r.get("at_bound")),
                "weak" if r.get("at_bound") else "ok", "the search range did not bracket the optimum"
                if r.get("at_bound") else "bracketed")
        s = f.get("sss_scale")
        if s and s.get("estimated"):
            add(where, "subsurface scale evidence (z against scale 1)", s.get("z"),
                "ok" if s.get("taken") or s.get("best_scale") in (None, 1.0) else "fallback",
                "the best scale lacked evidence: the measured profile was kept"
                if not s.get("taken") and s.get("best_scale") not in (None, 1.0) else "as searched")
    return out
