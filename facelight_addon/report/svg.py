"""Static SVG figures for the report: no plotting library (the extension bundles none, and the
report runs inside Blender too). Each function returns the text of one standalone SVG with its
own width and height, so a browser's <img> sizes it like a PNG."""

from __future__ import annotations

import math
from html import escape

import numpy as np

#: one colour and marker per lighting model (the report's and bench fit's plots agree)
MODEL_STYLE = {"baseline": ("#7f7f7f", "circle"), "positional": ("#1f77b4", "square"),
               "polarized": ("#d62728", "triangle"), "full": ("#2ca02c", "diamond")}
FONT = "font-family='DejaVu Sans, Helvetica, Arial, sans-serif'"


def _num(x: float) -> str:
    return f"{x:.2f}".rstrip("0").rstrip(".")


def _svg(width: int, height: int, body: list[str], title: str = "") -> str:
    head = (f"<svg xmlns='http://www.w3.org/2000/svg' width='{width}' height='{height}' "
            f"viewBox='0 0 {width} {height}' {FONT} font-size='11'>")
    t = f"<title>{escape(title)}</title>" if title else ""
    return "\n".join([head, t, f"<rect width='{width}' height='{height}' fill='white'/>", *body, "</svg>"]) + "\n"


def nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    """About n round tick values covering [lo, hi]."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return [lo]
    raw = (hi - lo) / max(n, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = min((m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw), default=10 * mag)
    first = math.ceil(lo / step - 1e-9) * step
    return [first + k * step for k in range(int((hi - first) / step + 1e-9) + 1)]


def _marker(shape: str, x: float, y: float, colour: str, r: float = 4.5) -> str:
    if shape == "square":
        return (f"<rect x='{_num(x - r)}' y='{_num(y - r)}' width='{_num(2 * r)}' height='{_num(2 * r)}' "
                f"fill='{colour}'/>")
    if shape == "triangle":
        pts = f"{_num(x)},{_num(y - r * 1.2)} {_num(x - r)},{_num(y + r)} {_num(x + r)},{_num(y + r)}"
        return f"<polygon points='{pts}' fill='{colour}'/>"
    if shape == "diamond":
        pts = (f"{_num(x)},{_num(y - r * 1.3)} {_num(x + r)},{_num(y)} {_num(x)},{_num(y + r * 1.3)} "
               f"{_num(x - r)},{_num(y)}")
        return f"<polygon points='{pts}' fill='{colour}'/>"
    return f"<circle cx='{_num(x)}' cy='{_num(y)}' r='{_num(r)}' fill='{colour}'/>"


def scatter_plot(series: list[dict], xlabel: str, ylabel: str, title: str = "", logx: bool = False,
                 hline: tuple[float, str] | None = None, width: int = 540, height: int = 320) -> str:
    """Points joined per series: series = [{label, colour, marker, points: [(x, y, note)]}];
    `hline` (y, label) a dashed reference line (for example the photos' own noise)."""
    pts = [(x, y) for s in series for x, y, _ in s["points"] if x is not None and y is not None]
    left, right, top, bottom = 62, 104, 28, 46  # the legend in the right margin
    W, H = width - left - right, height - top - bottom
    if not pts:
        return _svg(width, height, [f"<text x='{width / 2}' y='{height / 2}' text-anchor='middle'>no data</text>"],
                    title)
    xs = np.array([p[0] for p in pts], float)
    ys = np.array([p[1] for p in pts] + ([hline[0]] if hline else []), float)
    logx = logx and xs.min() > 0 and xs.max() > 8 * xs.min()
    fx = (lambda v: math.log10(v)) if logx else (lambda v: v)
    x0, x1 = fx(xs.min()), fx(xs.max())
    pad = 0.08 * (x1 - x0) if x1 > x0 else (0.5 if logx else max(abs(x0) * 0.1, 1.0))
    x0, x1 = x0 - pad, x1 + pad
    y0, y1 = float(ys.min()), float(ys.max())
    ypad = 0.1 * (y1 - y0) if y1 > y0 else max(abs(y0) * 0.1, 1e-3)
    y0, y1 = max(0.0, y0 - ypad) if y0 >= 0 else y0 - ypad, y1 + ypad

    def px(v):
        return left + (fx(v) - x0) / (x1 - x0) * W

    def py(v):
        return top + (1 - (v - y0) / (y1 - y0)) * H

    body = [f"<text x='{width / 2}' y='16' text-anchor='middle' font-size='12'>{escape(title)}</text>"]
    for t in nice_ticks(y0, y1):
        y = py(t)
        body.append(f"<line x1='{left}' x2='{left + W}' y1='{_num(y)}' y2='{_num(y)}' stroke='#e5e5e5'/>")
        body.append(f"<text x='{left - 6}' y='{_num(y + 4)}' text-anchor='end'>{t:g}</text>")
    if logx:
        xt = [10 ** e * m for e in range(math.floor(x0), math.ceil(x1) + 1) for m in (1, 2, 5)
              if x0 <= e + math.log10(m) <= x1]
    else:
        xt = nice_ticks(x0, x1)
    for t in xt:
        x = px(t)
        body.append(f"<line x1='{_num(x)}' x2='{_num(x)}' y1='{top}' y2='{top + H}' stroke='#e5e5e5'/>")
        body.append(f"<text x='{_num(x)}' y='{top + H + 15}' text-anchor='middle'>{t:g}</text>")
    body.append(f"<rect x='{left}' y='{top}' width='{W}' height='{H}' fill='none' stroke='#444'/>")
    body.append(f"<text x='{left + W / 2}' y='{height - 8}' text-anchor='middle'>{escape(xlabel)}"
                f"{' (log scale)' if logx else ''}</text>")
    body.append(f"<text transform='translate(14 {top + H / 2}) rotate(-90)' text-anchor='middle'>"
                f"{escape(ylabel)}</text>")
    if hline:
        y = py(hline[0])
        body.append(f"<line x1='{left}' x2='{left + W}' y1='{_num(y)}' y2='{_num(y)}' stroke='#000' "
                    f"stroke-dasharray='5 4'/>")
        body.append(f"<text x='{left + W - 4}' y='{_num(y - 4)}' text-anchor='end' font-size='10'>"
                    f"{escape(hline[1])}</text>")
    for k, s in enumerate(series):
        p = [(x, y, n) for x, y, n in s["points"] if x is not None and y is not None]
        if len(p) > 1:
            path = " ".join(f"{_num(px(x))},{_num(py(y))}" for x, y, _ in sorted(p))
            body.append(f"<polyline points='{path}' fill='none' stroke='{s['colour']}' stroke-width='1.5'/>")
        for x, y, note in p:
            body.append(_marker(s.get("marker", "circle"), px(x), py(y), s["colour"]))
            if note:
                body.append(f"<text x='{_num(px(x) + 6)}' y='{_num(py(y) - 6)}' font-size='9'>{escape(note)}</text>")
        ly = top + 12 + 15 * k
        body.append(_marker(s.get("marker", "circle"), left + W + 14, ly - 4, s["colour"], 4))
        body.append(f"<text x='{left + W + 24}' y='{ly}'>{escape(s['label'])}</text>")
    return _svg(width, height, body, title)


def bar_chart(labels: list[str], values: list[float], ylabel: str, title: str = "",
              flag: list[bool] | None = None, width: int | None = None, height: int = 240) -> str:
    """Vertical bars, one per label; bars with `flag` True are drawn in red (for example a bar of
    the rig held by its prior)."""
    n = max(len(labels), 1)
    width = width or max(360, 70 + 22 * n)
    left, right, top, bottom = 62, 12, 28, 58
    W, H = width - left - right, height - top - bottom
    vals = np.array([v if v is not None and math.isfinite(v) else 0.0 for v in values], float)
    vmax = float(vals.max()) if vals.size and vals.max() > 0 else 1.0
    body = [f"<text x='{width / 2}' y='16' text-anchor='middle' font-size='12'>{escape(title)}</text>"]
    for t in nice_ticks(0.0, vmax * 1.05):
        y = top + (1 - t / (vmax * 1.05)) * H
        body.append(f"<line x1='{left}' x2='{left + W}' y1='{_num(y)}' y2='{_num(y)}' stroke='#e5e5e5'/>")
        body.append(f"<text x='{left - 6}' y='{_num(y + 4)}' text-anchor='end'>{t:g}</text>")
    bw = W / n
    for k, (lab, v) in enumerate(zip(labels, vals)):
        h = v / (vmax * 1.05) * H
        colour = "#d62728" if flag and flag[k] else "#1f77b4"
        x = left + k * bw
        body.append(f"<rect x='{_num(x + 0.15 * bw)}' y='{_num(top + H - h)}' width='{_num(0.7 * bw)}' "
                    f"height='{_num(h)}' fill='{colour}'><title>{escape(lab)}: {v:.4g}</title></rect>")
        body.append(f"<text transform='translate({_num(x + 0.5 * bw + 3)} {top + H + 6}) rotate(60)' "
                    f"font-size='9'>{escape(lab)}</text>")
    body.append(f"<rect x='{left}' y='{top}' width='{W}' height='{H}' fill='none' stroke='#444'/>")
    body.append(f"<text transform='translate(14 {top + H / 2}) rotate(-90)' text-anchor='middle'>"
                f"{escape(ylabel)}</text>")
    return _svg(width, height, body, title)


def colour_bar(stops: np.ndarray, lo: float, hi: float, label: str, width: int = 520, height: int = 56) -> str:
    """A horizontal colour bar of display-RGB `stops` (K, 3) spread evenly from lo to hi."""
    left, right = 36, 36
    W = width - left - right
    grad = "".join(f"<stop offset='{k / (len(stops) - 1):.3f}' stop-color='rgb({int(round(255 * c[0]))},"
                   f"{int(round(255 * c[1]))},{int(round(255 * c[2]))})'/>" for k, c in enumerate(stops))
    body = [f"<defs><linearGradient id='g'>{grad}</linearGradient></defs>",
            f"<rect x='{left}' y='8' width='{W}' height='16' fill='url(#g)' stroke='#444'/>"]
    for frac, v in ((0.0, lo), (0.5, 0.5 * (lo + hi)), (1.0, hi)):
        x = left + frac * W
        body.append(f"<line x1='{_num(x)}' x2='{_num(x)}' y1='24' y2='29' stroke='#444'/>")
        body.append(f"<text x='{_num(x)}' y='40' text-anchor='middle'>{v:+.3g}</text>")
    body.append(f"<text x='{width / 2}' y='53' text-anchor='middle' font-size='10'>{escape(label)}</text>")
    return _svg(width, height, body, label)


def rig_views(bars: list[dict], sphere: dict | None, cameras: list[dict], head: dict | None,
              size: int = 360) -> str:
    """Two panels: the rig from above and from the front (along the cameras' mean viewing
    direction). bars: {name, corners (4, 3), flagged}; sphere: {center, radius}; cameras:
    {name, position, forward, up, cross}; head: {center, radius}. The up axis is the cameras'
    mean image-up direction, so the plot holds for any world convention."""
    fwd = unit_mean([c["forward"] for c in cameras]) if cameras else np.array([0.0, 0.0, -1.0])
    up = unit_mean([c["up"] for c in cameras]) if cameras else np.array([0.0, 1.0, 0.0])
    up = up - fwd * float(up @ fwd)
    up /= max(np.linalg.norm(up), 1e-12)
    side = np.cross(fwd, up)
    pts = [np.asarray(b["corners"], float) for b in bars] + [np.asarray([c["position"]], float) for c in cameras]
    if sphere:
        pts.append(np.asarray([sphere["center"]], float))
    if head:
        pts.append(np.asarray([head["center"]], float))
    allp = np.concatenate(pts) if pts else np.zeros((1, 3))
    panels = [("from above (cameras' mean view upwards)", side, -fwd), ("from the front (as the cameras see it)",
                                                                        side, up)]
    body = []
    for k, (name, ax, ay) in enumerate(panels):
        ox = k * (size + 10)
        u, v = allp @ ax, allp @ ay
        c = np.array([0.5 * (u.min() + u.max()), 0.5 * (v.min() + v.max())])
        half = 0.55 * max(u.max() - u.min(), v.max() - v.min(), 1e-3)
        s = (size - 40) / (2 * half)

        def P(p, ax=ax, ay=ay, c=c, s=s, ox=ox):
            p = np.asarray(p, float)
            return ox + size / 2 + (p @ ax - c[0]) * s, 22 + (size - 40) / 2 - (p @ ay - c[1]) * s

        body.append(f"<text x='{ox + size / 2}' y='14' text-anchor='middle' font-size='11'>{escape(name)}</text>")
        body.append(f"<rect x='{ox + 1}' y='20' width='{size - 2}' height='{size - 20}' fill='none' stroke='#ccc'/>")
        for b in bars:
            q = [P(p) for p in np.asarray(b["corners"], float)]
            colour = "#d62728" if b.get("flagged") else "#ff9f1c"
            body.append("<polygon points='" + " ".join(f"{_num(x)},{_num(y)}" for x, y in q) +
                        f"' fill='{colour}' fill-opacity='0.8' stroke='#8a5a00' stroke-width='0.8'>"
                        f"<title>{escape(b['name'])}</title></polygon>")
        if head:
            x, y = P(head["center"])
            body.append(f"<circle cx='{_num(x)}' cy='{_num(y)}' r='{_num(head['radius'] * s)}' fill='#f1d3c0' "
                        f"stroke='#a67c65'><title>face</title></circle>")
        if sphere:
            x, y = P(sphere["center"])
            body.append(f"<circle cx='{_num(x)}' cy='{_num(y)}' r='{_num(max(sphere['radius'] * s, 2))}' "
                        f"fill='#9ecae1' stroke='#3182bd'><title>mirror sphere</title></circle>")
        for cam in cameras:
            x, y = P(cam["position"])
            f = np.asarray(cam["forward"], float)
            dx, dy = float(f @ ax), -float(f @ ay)
            n = math.hypot(dx, dy)
            colour = "#6a3d9a" if cam.get("cross") else "#333333"
            if n > 0.15:
                dx, dy = dx / n * 12, dy / n * 12
                body.append(f"<line x1='{_num(x)}' y1='{_num(y)}' x2='{_num(x + dx)}' y2='{_num(y + dy)}' "
                            f"stroke='{colour}' stroke-width='1.5'/>")
            body.append(f"<circle cx='{_num(x)}' cy='{_num(y)}' r='3.5' fill='{colour}'>"
                        f"<title>{escape(cam['name'])}{' (cross-polarized)' if cam.get('cross') else ''}</title>"
                        f"</circle>")
    ly = size + 14
    legend = [("#ff9f1c", "LED bar"), ("#d62728", "bar flagged (prior, outlier)"), ("#9ecae1", "mirror sphere"),
              ("#333333", "camera"), ("#6a3d9a", "cross-polarized camera"), ("#f1d3c0", "face")]
    x = 8
    for colour, lab in legend:
        body.append(f"<rect x='{x}' y='{ly - 9}' width='10' height='10' fill='{colour}'/>")
        body.append(f"<text x='{x + 14}' y='{ly}' font-size='10'>{escape(lab)}</text>")
        x += 16 + 6.2 * len(lab)
    return _svg(2 * size + 10, size + 24, body, "the rig")


def unit_mean(vectors) -> np.ndarray:
    v = np.mean(np.asarray(vectors, float), axis=0)
    n = np.linalg.norm(v)
    return v / n if n > 0 else np.array([0.0, 0.0, 1.0])
