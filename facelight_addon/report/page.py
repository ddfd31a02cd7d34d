"""The report's two readable forms, both from report.json's dict: index.html (static: no script,
no server, no network; images beside it in images/) and report.md. Every number the HTML shows is
an element with data-key (its path in report.json, dot-separated) and data-value (the JSON value),
so a test (and a reader's script) can check the page against the JSON."""

from __future__ import annotations

import json
from html import escape

SECTIONS = (("capture", "Capture"), ("lights", "Lights"), ("models", "Models"),
            ("error-vs-time", "Error against run time"), ("compare", "Cycles compare"), ("health", "Numerical health"))

CSS = """
body { font-family: DejaVu Sans, Helvetica, Arial, sans-serif; margin: 24px auto; max-width: 1180px; color: #222;
       line-height: 1.4; padding: 0 16px; }
h1 { font-size: 22px; } h2 { font-size: 18px; border-bottom: 1px solid #ddd; padding-bottom: 4px; margin-top: 32px; }
h3 { font-size: 15px; margin-bottom: 6px; }
table { border-collapse: collapse; margin: 8px 0 16px; font-size: 13px; }
th, td { border: 1px solid #ddd; padding: 3px 8px; text-align: right; }
th { background: #f4f4f4; } td.t, th.t { text-align: left; }
nav a { margin-right: 14px; } .small { font-size: 12px; color: #555; }
.maps { display: flex; flex-wrap: wrap; gap: 12px; } .maps figure { margin: 0; text-align: center; font-size: 12px; }
img { image-rendering: auto; max-width: 100%; } .ok { color: #217a21; } .weak { color: #b36b00; }
.fallback { color: #b3001b; font-weight: bold; } details { margin: 4px 0 12px; }
.maps img { width: 256px; } .maps.previews img { width: 140px; } .maps.plots img { width: auto; }
"""


def fmt(value, kind: str = "g") -> str:
    """How a number reads: pct (x100, %), s (seconds), gib (bytes as GiB), deg, mm, int, or g."""
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if not isinstance(value, (int, float)):
        return str(value)
    return {"pct": lambda v: f"{100 * v:.2f} %", "s": lambda v: f"{v:.1f} s", "gib": lambda v: f"{v / 2 ** 30:.2f} GiB",
            "deg": lambda v: f"{v:.3g}°", "mm": lambda v: f"{v:.3g} mm", "int": lambda v: f"{int(v)}",
            "f4": lambda v: f"{v:.4f}", "pctv": lambda v: f"{v:+.2f} %"}.get(kind, lambda v: f"{v:.4g}")(value)


class Html:
    def __init__(self):
        self.parts: list[str] = []

    def add(self, s: str):
        self.parts.append(s)

    @staticmethod
    def num(key: str, value, kind: str = "g", tag: str = "td") -> str:
        """A number as an element that names its report.json path."""
        if value is None or isinstance(value, bool) or not isinstance(value, (int, float)):
            return f"<{tag}>{escape(fmt(value, kind))}</{tag}>"
        return (f"<{tag} data-key='{escape(key)}' data-value='{escape(json.dumps(value))}'>"
                f"{escape(fmt(value, kind))}</{tag}>")

    @staticmethod
    def text(s, tag: str = "td") -> str:
        return f"<{tag} class='t'>{escape('' if s is None else str(s))}</{tag}>"

    def table(self, head: list[str], rows: list[list[str]]):
        self.add("<table><tr>" + "".join(f"<th class='t'>{escape(h)}</th>" if i == 0 else f"<th>{escape(h)}</th>"
                                         for i, h in enumerate(head)) + "</tr>")
        for r in rows:
            self.add("<tr>" + "".join(r) + "</tr>")
        self.add("</table>")

    def img(self, src: str, alt: str, caption: str | None = None):
        fig = f"<img src='{escape(src)}' alt='{escape(alt)}'>"
        self.add(f"<figure>{fig}<figcaption>{escape(caption)}</figcaption></figure>" if caption else fig)


def html_page(doc: dict) -> str:
    h = Html()
    cap = doc["capture"]
    h.add(f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>FaceLight report: "
          f"{escape(cap['path'])}</title><style>{CSS}</style></head><body>")
    h.add(f"<h1>FaceLight report</h1><p class='small'>{escape(cap['path'])} · FaceLight {escape(doc['version'])}"
          f" · {escape(doc['generated'])}</p>")
    h.add("<nav>" + "".join(f"<a href='#{i}'>{escape(t)}</a>" for i, t in SECTIONS) + "</nav>")
    _capture_html(h, doc)
    _lights_html(h, doc)
    _models_html(h, doc)
    _time_html(h, doc)
    _compare_html(h, doc)
    _health_html(h, doc)
    h.add("</body></html>")
    return "\n".join(h.parts) + "\n"


def _capture_html(h, doc):
    c = doc["capture"]
    h.add("<section id='capture'><h2>Capture</h2>")
    rows = [[h.text("cameras"), h.num("capture.n_cameras", c["n_cameras"], "int")],
            [h.text("of them cross-polarized"), h.num("capture.n_cross_polarized", c["n_cross_polarized"], "int")],
            [h.text("LED bars"), h.num("capture.n_bars", c["n_bars"], "int")],
            [h.text("frames"), h.num("capture.n_frames", c["n_frames"], "int")],
            [h.text("mesh vertices"), h.num("capture.mesh.vertices", c["mesh"]["vertices"], "int")],
            [h.text("mesh faces"), h.num("capture.mesh.faces", c["mesh"]["faces"], "int")],
            [h.text("mirror-sphere photos"), h.text(fmt(c["mirror_sphere"]))],
            [h.text("ground truth"), h.text(fmt(c["ground_truth"]))]]
    if c.get("synthetic"):
        rows.append([h.text("synthetic"), h.text(", ".join(f"{k} {v}" for k, v in c["synthetic"].items()))])
    h.table(["", "value"], rows)
    h.add("<p class='small'>Cameras: " + ", ".join(
        f"{escape(x['name'])} {x['width']}×{x['height']}{' (cross)' if x['cross_polarized'] else ''}"
        for x in c["cameras"]) + "</p>")
    h.add("<p class='small'>Frames: " + ", ".join(
        f"{escape(f['name'])} ({'all bars' if f['lights_on'] == 'all' else str(f['lights_on']) + ' bars'})"
        for f in c["frames"]) + "</p></section>")


def _lights_html(h, doc):
    L = doc.get("lights")
    h.add("<section id='lights'><h2>Lights</h2>")
    if L is None:
        h.add("<p>No lights.json: run <code>python -m facelight_addon calibrate CAPTURE --preview</code>.</p>"
              "</section>")
        return
    h.add(f"<p class='small'>{escape(L['file'])}: {L['n_bars']} bars from the {escape(str(L.get('corners')))} "
          f"corners, stages {escape(', '.join(L.get('stages') or []))}.</p>")
    for f in doc["figures"].get("rig", []):
        h.img(f, "the rig: bars, sphere and cameras")
    rows = [[h.text("corner solve condition number"), h.num("lights.condition", L.get("condition"))]]
    ts = L.get("truth_summary")
    if ts:
        rows += [[h.text("bar centre error against the truth (rms)"),
                  h.num("lights.truth_summary.centre_mm_rms", ts["centre_mm_rms"], "mm")],
                 [h.text("bar normal error against the truth (rms)"),
                  h.num("lights.truth_summary.normal_deg_rms", ts["normal_deg_rms"], "deg")],
                 [h.text("bar intensity error against the truth (rms)"),
                  h.num("lights.truth_summary.intensity_percent_rms", ts["intensity_percent_rms"], "pctv")]]
    h.table(["", "value"], rows)
    for f in doc["figures"].get("bar_residuals", []):
        h.img(f, "per-bar reprojection residuals")
    head = ["bar", "residual (px)", "condition", "corner σ (mm)", "normal σ (°)", "held by prior", "intensity from"]
    if L.get("ground_truth"):
        head += ["centre error", "normal error", "intensity error"]
    rows = []
    for i, b in enumerate(L["bars"]):
        k = f"lights.bars.{i}."
        r = [h.text(b["name"]), h.num(k + "residual_px", b["residual_px"]), h.num(k + "condition", b["condition"]),
             h.num(k + "corner_mm", b["corner_mm"]), h.num(k + "normal_deg", b["normal_deg"]),
             h.text(fmt(b["held_by_prior"])), h.text(b.get("intensity_source"))]
        if L.get("ground_truth"):
            r += [h.num(k + "truth_centre_mm", b.get("truth_centre_mm"), "mm"),
                  h.num(k + "truth_normal_deg", b.get("truth_normal_deg"), "deg"),
                  h.num(k + "truth_intensity_percent", b.get("truth_intensity_percent"), "pctv")]
        rows.append(r)
    h.add("<details><summary>Per bar</summary>")
    h.table(head, rows)
    h.add("</details>")
    if L["decisions"]:
        h.add("<h3>Decisions in lights.json</h3><ul>" + "".join(
            f"<li><code>{escape(d['id'])}</code>: {escape(d['decision'])}</li>" for d in L["decisions"]) + "</ul>")
    if doc["figures"].get("previews"):
        h.add("<h3>Reprojection previews</h3><div class='maps previews'>")
        for f in doc["figures"]["previews"]:
            h.img(f, "reprojection preview", f.split("/")[-1])
        h.add("</div>")
    h.add("</section>")


def _models_html(h, doc):
    h.add("<section id='models'><h2>Models</h2>")
    fits = doc["fits"]
    if not fits:
        h.add("<p>No fits found (CAPTURE/maps or CAPTURE/maps_*): run <code>python -m facelight_addon fit</code>."
              "</p></section>")
        return
    truth = any(f.get("truth") for f in fits)
    denoised = any(f.get("holdout_rel_rmse_denoised") is not None for f in fits)
    head = ["fit", "model", "resolution", "held-out error"] + (["held-out, noise removed"] if denoised else []) + [
        "fit-frame error", "seconds", "peak memory"]
    if truth:
        head += ["albedo RMSE", "concave albedo RMSE", "specular rel. error", "normal error"]
    rows = []
    for i, f in enumerate(fits):
        k = f"fits.{i}."
        r = [h.text(f["name"]), h.text(f["model"]), h.num(k + "resolution", f["resolution"], "int"),
             h.num(k + "holdout_rel_rmse", f["holdout_rel_rmse"], "pct")]
        if denoised:
            r.append(h.num(k + "holdout_rel_rmse_denoised", f.get("holdout_rel_rmse_denoised"), "pct"))
        r += [h.num(k + "fit_rel_rmse", f["fit_rel_rmse"], "pct"), h.num(k + "total_seconds", f["total_seconds"], "s"),
             h.num(k + "peak_memory_bytes", f["peak_memory_bytes"], "gib")]
        if truth:
            t = f.get("truth") or {}
            r += [h.num(k + "truth.albedo_rmse", t.get("albedo_rmse"), "f4"),
                  h.num(k + "truth.albedo_rmse_concave", t.get("albedo_rmse_concave"), "f4"),
                  h.num(k + "truth.specular_rel_error", t.get("specular_rel_error"), "pct"),
                  h.num(k + "truth.normal_mean_deg", t.get("normal_mean_deg"), "deg")]
        rows.append(r)
    h.table(head, rows)
    h.add("<p class='small'>Held-out error: the relative RMSE of the re-rendered held-out frames, texel samples "
          "against the photos (it includes the photos' own noise"
          + ("; noise removed: with the noise a synthetic capture's twin render measures taken out" if denoised
             else "") + "). Maps: albedo (sRGB), rho_s (0 to "
          f"{doc['display']['specular_max']:g} black to white), normals (0.5 n + 0.5)"
          + (f", albedo minus the truth (±{doc['display']['albedo_error']:g} blue to red)" if truth else "")
          + ".</p>")
    if doc["figures"].get("truth_maps"):
        h.add("<h3>Ground truth</h3><div class='maps'>")
        for kind, f in doc["figures"]["truth_maps"].items():
            h.img(f, f"true {kind}", kind)
        h.add("</div>")
    for i, f in enumerate(fits):
        k = f"fits.{i}."
        h.add(f"<h3>{escape(f['name'])}: {escape(str(f['model']))} at {f['resolution']}²</h3><div class='maps'>")
        for kind, src in (f.get("images") or {}).items():
            h.img(src, f"{f['name']} {kind}", kind)
        h.add("</div>")
        st = f["stage_seconds"]
        h.add("<details><summary>Stages</summary>")
        h.table(["stage", "seconds"], [[h.text(n), h.num(k + f"stage_seconds.{n}", v, "s")] for n, v in st.items()])
        h.add("</details><details><summary>Plan decisions</summary>")
        h.table(["id", "decision", "reason", "saving"],
                [[h.text(p["id"]), h.text(p["decision"]), h.text(p.get("reason")), h.text(p.get("saving"))]
                 for p in f["plan"]])
        h.add("</details>")
    h.add("</section>")


def _time_html(h, doc):
    h.add("<section id='error-vs-time'><h2>Error against run time</h2>")
    figs = doc["figures"].get("error_vs_time", [])
    if not figs:
        h.add("<p>No fits.</p>")
    h.add("<div class='maps plots'>")
    for f in figs:
        h.img(f, "error against run time")
    h.add("</div></section>")


def _compare_html(h, doc):
    c = doc.get("compare")
    h.add("<section id='compare'><h2>Cycles compare</h2>")
    if not c or not c["results"]:
        h.add("<p>No renders/compare.json: run <code>python -m facelight_addon compare CAPTURE</code>.</p></section>")
        return
    for i, r in enumerate(c["results"]):
        k = f"compare.results.{i}."
        h.add(f"<h3>{escape(r['camera'])}, frame {escape(r['frame'])}"
              f"{' (cross-polarized)' if r.get('cross_polarized') else ''}</h3>")
        h.add(f"<p class='small'>maps: {escape(str(r.get('maps')))}; lights: {escape(str(r.get('lights')))}. "
              "Photo | Cycles render | signed luminance error (render minus photo).</p>")
        if r.get("image"):
            h.img(r["image"], f"compare {r['camera']} {r['frame']}")
        if r.get("colour_bar"):
            h.img(r["colour_bar"], "error colour bar")
        h.table(["", "value"], [[h.text("relative RMSE"), h.num(k + "rmse_rel", r["rmse_rel"], "pct")],
                                [h.text("relative bias"), h.num(k + "bias_rel", r["bias_rel"], "pct")],
                                [h.text("error at full colour (photo units)"),
                                 h.num(k + "error_scale", r["error_scale"])]])
    h.add("</section>")


def _health_html(h, doc):
    h.add("<section id='health'><h2>Numerical health</h2>")
    rows = []
    for i, x in enumerate(doc["health"]):
        v = x["value"]
        cell = h.num(f"health.{i}.value", v) if isinstance(v, (int, float)) and not isinstance(v, bool) \
            else h.text(fmt(v))
        rows.append([h.text(x["where"]), h.text(x["what"]), cell,
                     f"<td class='t {escape(x['status'])}'>{escape(x['status'])}</td>", h.text(x["meaning"])])
    h.table(["where", "what", "value", "status", "meaning"], rows)
    h.add("</section>")


# --- Markdown ---------------------------------------------------------------------------------
def _md_table(head, rows) -> list[str]:
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join(str(c).replace("|", "/") for c in r) + " |" for r in rows]
    return out + [""]


def markdown_page(doc: dict) -> str:
    c = doc["capture"]
    out = [f"# FaceLight report: {c['path']}", "", f"FaceLight {doc['version']}, {doc['generated']}.", "",
           "## Capture", "",
           f"{c['n_cameras']} cameras ({c['n_cross_polarized']} cross-polarized), {c['n_bars']} bars, "
           f"{c['n_frames']} frames, mesh {c['mesh']['vertices']} vertices; ground truth: {fmt(c['ground_truth'])}.",
           ""]
    L = doc.get("lights")
    out += ["## Lights", ""]
    if L is None:
        out += ["No lights.json.", ""]
    else:
        out += [f"![rig]({f})" for f in doc["figures"].get("rig", [])] + [""]
        out += [f"Corner solve condition number {fmt(L.get('condition'))}."]
        ts = L.get("truth_summary")
        if ts:
            out += [f"Against the truth (rms): centre {fmt(ts['centre_mm_rms'], 'mm')}, normal "
                    f"{fmt(ts['normal_deg_rms'], 'deg')}, intensity {fmt(ts['intensity_percent_rms'], 'pctv')}."]
        out += [""] + [f"![residuals]({f})" for f in doc["figures"].get("bar_residuals", [])] + [""]
        out += _md_table(["bar", "residual (px)", "condition", "held by prior"],
                         [[b["name"], fmt(b["residual_px"]), fmt(b["condition"]), fmt(b["held_by_prior"])]
                          for b in L["bars"]])
        out += [f"- `{d['id']}`: {d['decision']}" for d in L["decisions"]] + [""]
    out += ["## Models", ""]
    truth = any(f.get("truth") for f in doc["fits"])
    head = ["fit", "model", "R", "held-out error", "seconds", "peak memory"] + (
        ["albedo RMSE", "concave", "specular", "normal"] if truth else [])
    rows = []
    for f in doc["fits"]:
        t = f.get("truth") or {}
        rows.append([f["name"], f["model"], f["resolution"], fmt(f["holdout_rel_rmse"], "pct")
                     + (f" ({fmt(f['holdout_rel_rmse_denoised'], 'pct')} without noise)"
                        if f.get("holdout_rel_rmse_denoised") is not None else ""),
                     fmt(f["total_seconds"], "s"), fmt(f["peak_memory_bytes"], "gib")]
                    + ([fmt(t.get("albedo_rmse"), "f4"), fmt(t.get("albedo_rmse_concave"), "f4"),
                        fmt(t.get("specular_rel_error"), "pct"), fmt(t.get("normal_mean_deg"), "deg")]
                       if truth else []))
    out += _md_table(head, rows)
    for f in doc["fits"]:
        out += [f"### {f['name']}", ""] + [f"![{k}]({v})" for k, v in (f.get("images") or {}).items()] + [""]
        out += ["Stages: " + ", ".join(f"{n} {v:.1f} s" for n, v in f["stage_seconds"].items()), ""]
        out += [f"- `{p['id']}`: {p['decision']}" + (f" (saving: {p['saving']})" if p.get("saving") else "")
                for p in f["plan"]] + [""]
    out += ["## Error against run time", ""] + [f"![error vs time]({f})"
                                                for f in doc["figures"].get("error_vs_time", [])] + [""]
    out += ["## Cycles compare", ""]
    cmp_ = doc.get("compare")
    for r in (cmp_ or {}).get("results", []):
        out += [f"{r['camera']}, frame {r['frame']}: relative RMSE {fmt(r['rmse_rel'], 'pct')}, bias "
                f"{fmt(r['bias_rel'], 'pct')}.", ""]
        if r.get("image"):
            out += [f"![compare]({r['image']})", ""]
    out += ["## Numerical health", ""]
    out += _md_table(["where", "what", "value", "status"],
                     [[x["where"], x["what"], fmt(x["value"]), x["status"]] for x in doc["health"]])
    return "\n".join(out) + "\n"
