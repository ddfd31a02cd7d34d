"""`python -m facelight_addon bench lights --matrix`: the light reconstruction on rigs FaceLight's
own sample does not hold fixed (facelight_addon.testing.rigs.matrix_specs): bar width 0.03-0.12 m,
the sphere imaged at 40-160 px, bars aimed at the face or the sphere with 0-5° tilts, the sphere
0-3 cm from the face, 0-1 px of blur, 4-16 single-pair frames, a dark studio.

Per row, twice: noiseless (exact corners, exact photos) and at sigma = 0.25 px (corner noise,
nested over the rows' seeds, and 1 % photo noise on the mirror photos):
- geometry: stage 1 (corners) and stages 1+2 (outlines), against the true rectangles under the
  rectangle's symmetries (bench.lights.rectangle_errors) and the true sphere;
- intensities on the final geometry: (a) the most frontal plain camera's mirror photo, (b) the
  cross-polarized face photos of the identifiable bars, and what each bar takes
  (lights.intensity.calibrate_intensities), per-bar totals against the truth after (b)'s own
  common scale;
- detection (noiseless photos only, `--no-detect` skips it): lights.detect.detect_corners on the
  photos, no hint; a bar counts as found when two or more views hold it with its 4 corners within
  1.5 px of the truth (the share of the views that see it whole is reported beside).
Targets (issue 12): noiseless <= 1 mm and <= 0.3°; sigma 0.25 px <= 5 mm; intensity <= 3 %;
every bar detected. sigma/rho is reported per row (the corners' noise over the sphere's image
radius, mrad).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..base.atomic import write_json_atomic, write_text_atomic
from ..base.errors import FaceLightError
from ..lights.detect import detect_corners
from ..lights.envmap import default_camera
from ..lights.intensity import FaceView, calibrate_intensities
from ..lights.mirror_sphere import project_reflection
from ..lights.model import BarLight, Lights
from ..lights.outline import refine_with_outlines
from ..lights.solve import PRIOR_HELD_SHARE, CornerObservations, fit_lights
from ..testing.rigs import add_photo_noise, annotations, face_photos, head_mesh, make_rig, matrix_specs, mirror_photos
from .common import table_cell as _fmt
from .lights import rectangle_errors, summarize_geometry

SIGMA_PX = 0.25
PHOTO_NOISE = 0.01
TARGETS = {"noiseless_corner_mm": 1.0, "noiseless_normal_deg": 0.3, "sigma_corner_mm": 5.0, "intensity_pct": 3.0}
FOUND_PX = 1.5


@dataclass
class MatrixRecord:
    seed: int
    quick: bool
    rows: list = field(default_factory=list)
    targets: list = field(default_factory=list)
    time_s: float = 0.0

    def to_dict(self) -> dict:
        return {"benchmark": "lights matrix", "seed": self.seed, "quick": self.quick, "rows": self.rows,
                "targets": self.targets, "time_s": self.time_s}

    def markdown(self) -> str:
        L = [f"Rig matrix (facelight_addon.testing.rigs), seed {self.seed}"
             f"{', --quick (corners only)' if self.quick else ''}; total {self.time_s:.0f} s.", "",
             "| row | ρ px | reflection px | σ/ρ mrad | noiseless corners mm (1 → 1+2) | noiseless normal ° max | "
             "σ 0.25: corners mm (1 → 1+2) | σ 0.25: predicted corners mm / normals | σ 0.25: centres mm | "
             "σ 0.25: normal ° mean/max | prior-tilted bars | sphere mm | (a) max % | (b) max % (bars) | "
             "chosen max % | detect | blur px | s |", "|" + "---|" * 18]
        for r in self.rows:
            n, s = r.get("noiseless", {}), r.get("sigma", {})
            n1, n2, s1, s2 = n.get("stage1", {}), n.get("final", {}), s.get("stage1", {}), s.get("final", {})
            it = s.get("intensity") or {}
            det = r.get("detect") or {}
            L.append(
                f"| {r['name']} | {_fmt(r.get('rho_px'), '{:.0f}')} | {_fmt(r.get('reflection_px'), '{:.1f}')} "
                f"| {_fmt(r.get('sigma_over_rho_mrad'))} "
                f"| {_fmt(n1.get('corner_rms_mm'))} → {_fmt(n2.get('corner_rms_mm'))} (max {_fmt(n2.get('corner_max_mm'))}) "
                f"| {_fmt(n2.get('normal_max_deg'))} "
                f"| {_fmt(s1.get('corner_rms_mm'))} → {_fmt(s2.get('corner_rms_mm'))} (max {_fmt(s2.get('corner_max_mm'))}) "
                f"| {_fmt(s2.get('predicted_corner_rms_mm'))} / {_fmt(s2.get('predicted_normal_deg'))}° "
                f"| {_fmt(s2.get('centre_rms_mm'))} "
                f"| {_fmt(s2.get('normal_mean_deg'))} / {_fmt(s2.get('normal_max_deg'))} "
                f"| {s2.get('prior_tilted_bars', '–')}/{s2.get('bars', '–')} "
                f"| {_fmt(s.get('sphere_mm'), '{:.3f}')} | {_fmt(it.get('mirror_max_pct'))} "
                f"| {_fmt(it.get('faces_max_pct'))} ({it.get('faces_bars', 0)}) | {_fmt(it.get('chosen_max_pct'))} "
                f"| {det.get('found', '–')}/{det.get('bars', '–')} ({_fmt(100 * det['view_share'], '{:.0f}') if det.get('view_share') is not None else '–'} % views; "
                f"{det.get('wrong_names', '–')} wrong names, {det.get('unnamed', '–')} unnamed) "
                f"| {_fmt(s.get('blur_px'))} "
                f"| {_fmt(r.get('time_s'), '{:.0f}')} |")
        L += ["", "| target | rows passing | worst row (value) | verdict |", "|---|---|---|---|"]
        for t in self.targets:
            L.append(f"| {t['label']} | {t['passing']}/{t['rows']} | {t['worst_row']} ({_fmt(t['worst'])}) "
                     f"| {t['verdict']} |")
        return "\n".join(L) + "\n"

    def summary(self) -> str:
        return (f"bench lights --matrix: {len(self.rows)} rows in {self.time_s:.0f} s; "
                + ", ".join(f"{t['label']}: {t['verdict']}" for t in self.targets))


def _geometry(fit, rig) -> dict:

    per_bar = rectangle_errors(fit.rectangles, dict(zip(rig.names, rig.rects)))
    g = summarize_geometry(per_bar)
    g["sphere_mm"] = 1e3 * float(np.linalg.norm(fit.sphere_center - rig.sphere_center))
    g["centre_rms_mm"] = 1e3 * float(np.sqrt(np.mean([v["center_m"] ** 2 for v in per_bar.values()])))
    u = [fit.uncertainty[n] for n in per_bar if n in fit.uncertainty]
    if u:  # what the fit predicts of its own errors (lights.solve.bar_uncertainty), beside the truth's
        for key, name in (("corner_mm", "predicted_corner_rms_mm"), ("normal_deg", "predicted_normal_deg")):
            vals = [v[key] for v in u if v[key] is not None]
            g[name] = float(np.sqrt(np.mean(np.square(vals)))) if len(vals) == len(u) else None
        g["prior_tilted_bars"] = sum((v["normal_prior_share"] or 0.0) > PRIOR_HELD_SHARE for v in u)
    return g


def _lights(fit, rig):
    bars = [BarLight(n, fit.rectangles[n], fit.rectangles[n].sample_points(10), np.zeros((10, 3)))
            for n in rig.names if n in fit.rectangles]
    return Lights(fit.sphere_center.copy(), rig.sphere_radius, bars)


def _intensities(fit, rig, photos, faces, mesh) -> dict:
    """(a), (b) and the per-bar choice against the truth (% of each bar's total)."""

    lights = _lights(fit, rig)
    plain = [c for c in rig.cameras if not c.cross_polarized]
    front = default_camera(plain, lights.sphere_center)
    face_cams = {c.name: c for c in rig.face_cameras}
    rep = calibrate_intensities(
        lights, [(front, photos[front.name])], [(c, photos[c.name]) for c in plain], rig.frames,
        face_views_of=lambda used: [FaceView(face_cams[n], {f: faces[n][f] for f in used}) for n in face_cams],
        mesh_of=lambda: mesh, polarizer_axes_of=lambda keep: [lights.bar(n).rect.width_axis for n in keep],
        blur_px=fit.blur_px)
    truth = rig.bar_totals()

    def errs(calib_totals):
        e = {n: 100.0 * (t / truth[n] - 1.0) for n, t in calib_totals.items()}
        return (max(abs(v) for v in e.values()) if e else None), e

    a_max, a = errs({n: float(t.mean()) for n, t in zip(rep.mirror.names, rep.mirror.totals())})
    out = {"mirror_max_pct": a_max, "mirror_pct": a}
    if rep.faces is not None:
        b_max, b = errs({n: float(t.mean()) for n, t in zip(rep.faces.names, rep.faces.totals())})
        out.update({"faces_max_pct": b_max, "faces_pct": b, "faces_bars": len(rep.faces.names)})
    c_max, c = errs({b.name: float(b.intensities.sum(axis=0).mean()) for b in rep.lights.bars})
    out.update({"chosen_max_pct": c_max, "chosen_pct": c,
                "sources": {n: ch["source"] for n, ch in rep.choices.items()}, "warnings": rep.warnings,
                "decisions": rep.decisions})
    return out


def _detect(rig, photos, ann) -> dict:
    """Detection on the photos, no hint, no anchors (so names come from position order alone).
    Each quad of every cluster seen in 2 or more views (the detector's min_views), named or not,
    is matched to the nearest true bar in its view; a bar is found when 2 or more views hold a
    quad of it with every corner within FOUND_PX of the truth, and `view_share` is the share of
    (view, bar) pairs the truth sees whole that the detector found so. Names: `wrong_names`
    counts written bars whose name is not the truth's bar of most of their quads (must be 0:
    a wrong name is a silent error), `unnamed` the clusters position order refused to name."""

    t = time.perf_counter()
    res = detect_corners(photos, rig.cameras, rig.sphere_radius, rig.names, bar_sizes=rig.sizes)
    seconds = time.perf_counter() - t
    truth = ann["corners"]
    good = {n: 0 for n in rig.names}
    seen = {n: sum(1 for cam in truth if n in truth[cam]) for n in rig.names}
    errs, wrong, wrong_names, unnamed = [], 0, 0, 0
    for bar in res.bars:
        if len(bar.corners) < 2:
            continue
        unnamed += bar.name is None
        matched = []
        for cam, q in bar.corners.items():
            best, err = None, np.inf
            for n, tq in truth.get(cam, {}).items():
                e = float(np.max(np.linalg.norm(np.asarray(tq) - q, axis=1)))
                if e < err:
                    best, err = n, e
            if best is not None and err <= FOUND_PX:
                good[best] += 1
                errs.append(err)
                matched.append(best)
            else:
                wrong += 1
        if bar.name is not None and matched:
            wrong_names += max(set(matched), key=matched.count) != bar.name
    found = sum(1 for n in rig.names if seen[n] and good[n] >= 2)
    pairs = sum(seen.values())
    rejected = sum(len(v.get("rejected", [])) for v in (res.report.get("views") or {}).values())
    blur = [v["blur_px"] for v in (res.report.get("views") or {}).values() if v.get("blur_px") is not None]
    return {"found": found, "bars": sum(1 for n in rig.names if seen[n]), "seconds": seconds,
            "view_blur_px": [float(np.min(blur)), float(np.max(blur))] if blur else None,
            "view_share": sum(good.values()) / pairs if pairs else None, "wrong_quads": wrong,
            "wrong_names": wrong_names, "unnamed": unnamed,
            "rejected_blobs": rejected, "corner_max_px_median": float(np.median(errs)) if errs else None,
            "missing": [n for n in rig.names if seen[n] and good[n] < 2]}


def run_row(spec, mesh, quick: bool, detect: bool, progress) -> dict:
    t_row = time.perf_counter()
    rig = make_rig(spec)
    row = {"name": spec.name, "spec": spec.to_dict()}
    t = time.perf_counter()
    photos = mirror_photos(rig)
    faces = face_photos(rig, mesh)
    row["render_s"] = time.perf_counter() - t
    cam = rig.cameras[0]
    widths = []
    for rect in rig.rects:
        uv, ok = project_reflection(cam, rig.sphere_center, rig.sphere_radius,
                                    rect.center + np.outer([-0.5, 0.5], rect.width * rect.width_axis))
        if ok.all():
            widths.append(float(np.linalg.norm(uv[1] - uv[0])))
    row["reflection_px"] = float(np.median(widths)) if widths else None
    for label, sigma in (("noiseless", 0.0), ("sigma", SIGMA_PX)):
        images = photos if sigma == 0 else add_photo_noise(photos, rig, PHOTO_NOISE, seed=spec.seed + 2)
        ann = annotations(rig, sigma, seed=spec.seed + 1)
        obs = CornerObservations.from_annotations(ann["corners"], rig.cameras, rig.names)
        part = {}
        t = time.perf_counter()
        try:
            fit = fit_lights(rig.cameras, rig.names, rig.sizes, rig.sphere_radius, obs, ann.get("sphere", {}))
        except FaceLightError as err:
            row[label] = {"error": str(err)}
            progress(f"  {spec.name} {label}: stage 1 stopped: {err}")
            continue
        part["stage1"] = _geometry(fit, rig)
        part["stage1_s"] = time.perf_counter() - t
        part["corner_sigma_px"] = fit.corner_sigma_px
        part["prior_max_shift_mm"] = max((e["shift_without_prior_mm"] for e in fit.prior.values()), default=0.0)
        row["rho_px"] = float(fit.image_radius_px)
        final = fit
        if not quick:
            t = time.perf_counter()
            try:
                final = refine_with_outlines(fit, rig.cameras, images, rig.sphere_radius, ann.get("sphere", {}))
                part["stage2_s"] = time.perf_counter() - t
                part["dropped"] = list(final.outline.get("dropped") or {})
                blur = list(final.blur_px.values())
                part["blur_px"] = float(np.mean(blur)) if blur else None
                part["edge_sigma"] = final.outline.get("edge_sigma")
                part["model_sigma_px"] = final.outline.get("model_sigma_px")
                part["converged"] = bool(final.converged)
            except FaceLightError as err:
                part["stage2_error"] = str(err)
                progress(f"  {spec.name} {label}: stage 2 stopped: {err}")
        part["final"] = _geometry(final, rig)
        part["sphere_mm"] = part["final"]["sphere_mm"]
        t = time.perf_counter()
        try:
            part["intensity"] = _intensities(final, rig, images, faces, mesh)
        except FaceLightError as err:
            part["intensity"] = {"error": str(err)}
        part["intensity_s"] = time.perf_counter() - t
        row[label] = part
        g = part["final"]
        progress(f"  {spec.name} {label}: corners {part['stage1']['corner_rms_mm']:.2f} -> {g['corner_rms_mm']:.2f} mm "
                 f"(max {g['corner_max_mm']:.2f}), normal {g['normal_mean_deg']:.2f}/{g['normal_max_deg']:.2f}°, "
                 f"chosen intensity max {_fmt((part['intensity'] or {}).get('chosen_max_pct'))} %")
        if label == "noiseless" and detect:
            try:
                row["detect"] = _detect(rig, photos, ann)
                progress(f"  {spec.name}: detected {row['detect']['found']}/{row['detect']['bars']} bars")
            except FaceLightError as err:
                row["detect"] = {"error": str(err), "found": 0, "bars": len(rig.names)}
    if row.get("rho_px"):
        row["sigma_over_rho_mrad"] = 1e3 * SIGMA_PX / row["rho_px"]
    row["time_s"] = time.perf_counter() - t_row
    return row


def _targets(rows: list, detect: bool) -> list:
    checks = [
        ("noiseless corners ≤ 1 mm (1+2)", lambda r: (r.get("noiseless") or {}).get("final", {}).get("corner_max_mm"),
         TARGETS["noiseless_corner_mm"]),
        ("noiseless normals ≤ 0.3° (1+2)", lambda r: (r.get("noiseless") or {}).get("final", {}).get("normal_max_deg"),
         TARGETS["noiseless_normal_deg"]),
        ("σ 0.25 px: corner RMS ≤ 5 mm (1+2)", lambda r: (r.get("sigma") or {}).get("final", {}).get("corner_rms_mm"),
         TARGETS["sigma_corner_mm"]),
        ("intensity ≤ 3 % (chosen, σ 0.25 px)",
         lambda r: ((r.get("sigma") or {}).get("intensity") or {}).get("chosen_max_pct"), TARGETS["intensity_pct"]),
    ]
    out = []
    for label, get, limit in checks:
        vals = [(r["name"], get(r)) for r in rows]
        ok = [v is not None and v <= limit for _, v in vals]
        worst = max(vals, key=lambda nv: -1 if nv[1] is None else nv[1])
        out.append({"label": label, "limit": limit, "passing": sum(ok), "rows": len(vals), "worst_row": worst[0],
                    "worst": worst[1], "verdict": "PASS" if all(ok) else "FAIL"})
    if detect:
        vals = [(r["name"], (r.get("detect") or {})) for r in rows]
        ok = [d.get("found") == d.get("bars") and d.get("bars") for _, d in vals]
        worst = min(vals, key=lambda nv: (nv[1].get("found") or 0) - (nv[1].get("bars") or 0))
        out.append({"label": "--detect finds every bar", "limit": None, "passing": sum(bool(o) for o in ok),
                    "rows": len(vals), "worst_row": worst[0],
                    "worst": float((worst[1].get("found") or 0) - (worst[1].get("bars") or 0)),
                    "verdict": "PASS" if all(ok) else "FAIL"})
        wrong = [(n, d.get("wrong_names")) for n, d in vals]
        worst = max(wrong, key=lambda nv: nv[1] or 0)
        out.append({"label": "--detect writes no wrong name", "limit": 0,
                    "passing": sum(1 for _, w in wrong if w == 0), "rows": len(vals), "worst_row": worst[0],
                    "worst": float(worst[1] or 0), "verdict": "PASS" if all(w == 0 for _, w in wrong) else "FAIL"})
    return out


def run_matrix(args, progress=lambda m: None) -> MatrixRecord:
    t0 = time.perf_counter()
    seed = int(getattr(args, "seed", 0) or 0)
    quick = bool(getattr(args, "quick", False))
    detect = not bool(getattr(args, "no_detect", False))
    specs = matrix_specs(seed)
    raw = getattr(args, "rows", None) or ""
    # row names hold commas ("aim face, tilt 5"): ';' separates when given, else ',' with the
    # pieces of a name joined back
    wanted = [s.strip() for s in raw.split(";" if ";" in raw else ",") if s.strip()]
    if ";" not in raw:
        known, out, cur = {s.name for s in specs}, [], ""
        for piece in wanted:
            cur = f"{cur}, {piece}" if cur else piece
            if cur in known or not any(k.startswith(cur) for k in known):
                out.append(cur)
                cur = ""
        wanted = out + ([cur] if cur else [])
    if wanted:
        names = {s.name for s in specs}
        unknown = [w for w in wanted if w not in names]
        if unknown:
            raise FaceLightError(f"--rows: no matrix row named {unknown[0]!r} (rows: {', '.join(sorted(names))})")
        specs = [s for s in specs if s.name in wanted]
    mesh = head_mesh()
    rec = MatrixRecord(seed, quick)
    for spec in specs:
        progress(f"matrix row {spec.name}")
        rec.rows.append(run_row(spec, mesh, quick, detect, progress))
        rec.targets = _targets(rec.rows, detect)
        rec.time_s = time.perf_counter() - t0
        _write(rec, getattr(args, "out", None))
    rec.targets = _targets(rec.rows, detect)
    rec.time_s = time.perf_counter() - t0
    print(rec.markdown())
    _write(rec, getattr(args, "out", None), progress)
    return rec


def _write(rec: MatrixRecord, out, progress=None) -> None:
    if not out:
        return

    out = Path(out)
    if out.is_dir() or not out.suffix:
        out = out / "bench_lights_matrix.json"
    write_json_atomic(out, rec.to_dict())
    write_text_atomic(out.with_suffix(".md"), "# bench lights --matrix\n\n" + rec.markdown())
    if progress:
        progress(f"wrote {out} and {out.with_suffix('.md')}")
