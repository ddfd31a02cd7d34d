"""`report`: one folder a person reads, from a capture's files (collect), with its figures (svg,
images) and pages (page), written atomically: CAPTURE/report/ by default, holding index.html,
report.md, report.json and images/."""

from __future__ import annotations

import datetime
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .. import __version__
from ..base.atomic import atomic_dir, write_json_atomic, write_text_atomic
from ..base.errors import FaceLightError
from ..bench import fit as bench_fit
from ..io.capture import load_capture
from ..io.obj import load_obj
from ..synth.compare import DIVERGING_STOPS
from . import collect, images, page, svg


@dataclass
class ReportResult:
    out_dir: Path
    doc: dict
    seconds: float

    @property
    def index(self) -> Path:
        return self.out_dir / "index.html"


def _rig_figure(cap, mesh, lights: dict) -> str:
    cams = []
    for c in cap.cameras:
        R, t = c.R, c.t
        cams.append({"name": c.name, "position": (-R.T @ t).tolist(), "forward": (R.T @ [0.0, 0.0, 1.0]).tolist(),
                     "up": (-R.T @ [0.0, 1.0, 0.0]).tolist(), "cross": c.polarizer_angle_deg is not None})
    v = np.asarray(mesh.vertices, float)
    head = {"center": v.mean(axis=0).tolist(), "radius": 0.5 * float(np.max(v.max(axis=0) - v.min(axis=0)))}
    bars = [{"name": b["name"], "corners": b["corners"], "flagged": b["held_by_prior"] or b["outlier"]}
            for b in lights["bars"]]
    return svg.rig_views(bars, lights.get("sphere"), cams, head)


def _error_vs_time(fits: list[dict]) -> list[tuple[str, str]]:
    """(file stem, svg) per panel: held-out error, and with ground truth the albedo errors."""
    panels = [("holdout", "held-out re-render error (%)", lambda f: None if f["holdout_rel_rmse"] is None
               else 100 * f["holdout_rel_rmse"])]
    if any(f.get("holdout_rel_rmse_denoised") is not None for f in fits):
        panels.append(("holdout_denoised", "held-out error, photo noise removed (%)",
                       lambda f: None if f.get("holdout_rel_rmse_denoised") is None
                       else 100 * f["holdout_rel_rmse_denoised"]))
    if any(f.get("truth") for f in fits):
        panels += [("albedo", "diffuse albedo RMSE", lambda f: (f.get("truth") or {}).get("albedo_rmse")),
                   ("albedo_concave", "albedo RMSE, concave texels", lambda f: (f.get("truth") or {}).get(
                       "albedo_rmse_concave"))]
    out = []
    models = list(dict.fromkeys(f["model"] for f in fits))
    for stem, label, get in panels:
        series = []
        for m in models:
            colour, marker = svg.MODEL_STYLE.get(m, ("#9467bd", "circle"))
            pts = [(f["total_seconds"], get(f), f"{f['resolution']}²") for f in fits if f["model"] == m]
            series.append({"label": m, "colour": colour, "marker": marker, "points": pts})
        out.append((stem, svg.scatter_plot(series, "fit run time (s)", label, title=label, logx=True)))
    return out


def write_report(capture, out=None, fits=None, lights=None, renders=None,
                 progress: Callable[[str], None] | None = None) -> ReportResult:
    """Write the report of `capture` (a folder or its capture.json) to `out` (default
    CAPTURE/report). `fits`: extra fit folders (CAPTURE/maps and CAPTURE/maps_* are found
    anyway); `lights`: lights.json (default CAPTURE/lights.json); `renders`: the compare folder
    (default CAPTURE/renders)."""
    say = progress or (lambda m: None)
    t0 = time.perf_counter()
    cap = load_capture(capture)
    root = cap.root
    out = Path(out) if out is not None else root / "report"
    lights_path = Path(lights) if lights is not None else root / "lights.json"
    if lights is not None and not lights_path.is_file():
        raise FaceLightError("report: no lights.json there", str(lights_path))
    folders = collect.find_fits(root, fits)
    gt = bench_fit.read_gt(cap) if (cap.ground_truth or {}).get("maps") else None
    mesh = load_obj(cap.path(cap.mesh))
    with atomic_dir(out) as tmp:
        img = tmp / "images"
        img.mkdir()
        doc = {"version": __version__, "generated": datetime.datetime.now(datetime.timezone.utc).strftime(
            "%Y-%m-%d %H:%M UTC"), "capture": collect.capture_summary(cap, mesh),
            "display": {"specular_max": images.SPECULAR_DISPLAY_MAX, "albedo_error": images.ALBEDO_ERROR_DISPLAY},
            "figures": {}}
        say("report: lights")
        L = doc["lights"] = collect.lights_section(cap, lights_path if lights_path.is_file() else None)
        if L is not None:
            (img / "rig.svg").write_text(encoding="utf-8", newline="\n", data=_rig_figure(cap, mesh, L))
            doc["figures"]["rig"] = ["images/rig.svg"]
            names = [b["name"] for b in L["bars"]]
            flag = [b["held_by_prior"] or b["outlier"] for b in L["bars"]]
            (img / "bar_residuals.svg").write_text(encoding="utf-8", newline="\n", data=svg.bar_chart(
                names, [b["residual_px"] for b in L["bars"]], "corner residual (px)",
                "per-bar reprojection residual (red: held by the prior or an outlier)", flag))
            doc["figures"]["bar_residuals"] = ["images/bar_residuals.svg"]
            if L.get("ground_truth"):
                (img / "bar_truth.svg").write_text(encoding="utf-8", newline="\n", data=svg.bar_chart(
                    names, [b.get("truth_centre_mm") for b in L["bars"]], "centre error (mm)",
                    "per-bar centre error against the ground truth", flag))
                doc["figures"]["bar_residuals"].append("images/bar_truth.svg")
            prev = sorted((root / "preview").glob("*.png")) if (root / "preview").is_dir() else []
            for p in prev:
                shutil.copy2(p, img / f"preview_{p.name}")
            doc["figures"]["previews"] = [f"images/preview_{p.name}" for p in prev]
        rows, cache = [], {}
        for i, folder in enumerate(folders):
            say(f"report: fit {folder.name}")
            maps = bench_fit.read_maps(folder)
            row = collect.fit_section(folder, folder.name, maps, gt, cap, cache)
            stem = f"fit{i}_{folder.name}"
            row["images"] = {k: f"images/{v}" for k, v in images.map_images(maps, img, stem).items()}
            if gt is not None:
                row["images"]["albedo error"] = "images/" + images.albedo_error_image(
                    maps, gt["diffuse"], img, f"{stem}_albedo_error.png")
            rows.append(row)
        order = list(svg.MODEL_STYLE)  # baseline, positional, polarized, full; then by resolution
        rows.sort(key=lambda f: (order.index(f["model"]) if f["model"] in order else len(order),
                                 f["resolution"] or 0, f["name"]))
        doc["fits"] = rows
        if gt is not None:
            doc["figures"]["truth_maps"] = {k: f"images/{v}" for k, v in images.map_images(gt, img, "truth").items()}
        figs = []
        for stem, text in _error_vs_time(rows) if rows else []:
            (img / f"error_vs_time_{stem}.svg").write_text(encoding="utf-8", newline="\n", data=text)
            figs.append(f"images/error_vs_time_{stem}.svg")
        doc["figures"]["error_vs_time"] = figs
        say("report: compare")
        cmp_ = doc["compare"] = collect.compare_section(Path(renders) if renders is not None else root / "renders")
        if cmp_ is not None:
            base = Path(cmp_["file"]).parent
            for i, r in enumerate(cmp_["results"]):
                src = base / (r.get("compare_png") or "")
                r["image"] = None
                if r.get("compare_png") and src.is_file():
                    shutil.copy2(src, img / f"compare_{i}.png")
                    r["image"] = f"images/compare_{i}.png"
                scale = r.get("error_scale") or 1.0
                (img / f"compare_{i}_colour_bar.svg").write_text(encoding="utf-8", newline="\n", data=svg.colour_bar(
                    DIVERGING_STOPS, -scale, scale,
                    f"render minus photo luminance (photo units); full colour at ±"
                    f"{100 * (r.get('error_scale_rel') or 0):.0f} % of the photo's mean"))
                r["colour_bar"] = f"images/compare_{i}_colour_bar.svg"
        doc["health"] = collect.health(L, rows)
        doc["seconds"] = round(time.perf_counter() - t0, 3)
        write_json_atomic(tmp / "report.json", doc)
        write_text_atomic(tmp / "report.md", page.markdown_page(doc))
        write_text_atomic(tmp / "index.html", page.html_page(doc))
    return ReportResult(out, doc, time.perf_counter() - t0)
