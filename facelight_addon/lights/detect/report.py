"""What the detector writes: design.md's annotations document of the named bars and the report
(per view: circle, blobs, rejections, time, blur; per bar: views, naming, dropped views)."""

from __future__ import annotations

import time

import numpy as np

from ...base.vectors import unit
from ...geometry.camera import Camera
from .crossview import DetectedBar
from .names import NAMING_RULE
from .options import DetectOptions

ANNOTATIONS_VERSION = 1


def annotations_document(bars: list[DetectedBar], views: dict, cameras: list[Camera], ann_corners: dict,
                         opts: DetectOptions) -> dict:
    """design.md's annotations document of the named bars (annotated pairs the detector did not
    see copied through)."""
    ann = {"version": ANNOTATIONS_VERSION,
           "sphere": {n: {"center": [float(x) for x in v.circle["center"]], "radius": float(v.circle["radius"])}
                      for n, v in views.items() if v.circle["source"] in ("outline", "hint")},
           "corners": {}}
    for b in bars:
        if b.name is None or len(b.corners) < opts.min_views:
            continue
        for v, q in b.corners.items():
            ann["corners"].setdefault(v, {})[b.name] = [[float(x), float(y)] for x, y in q]
    for cam, per_bar in ann_corners.items():  # annotated (cam, bar) pairs the detector did not see
        for bname, quad in (per_bar or {}).items():
            if bname not in ann["corners"].get(cam, {}):
                ann["corners"].setdefault(cam, {})[bname] = [[float(x), float(y)] for x, y in quad]
    ann["corners"] = {c.name: ann["corners"][c.name] for c in cameras if c.name in ann["corners"]}
    return ann


def detection_report(bars: list[DetectedBar], views: dict, bar_names: list[str], report_bars_extra: dict,
                     opts: DetectOptions, warnings: list, c_sphere, t0: float) -> dict:
    """The report: per view (circle, blobs, rejections, time, blur), per bar (views, naming,
    dropped views), the unnamed and the missing, the warnings."""
    rep_views = {}
    for n, v in views.items():
        rej = [b for b in v.blobs if b["status"] != "accepted"]
        rep_views[n] = {"sphere": v.circle, "blobs_found": len(v.blobs), "accepted": len(v.quads) - sum(
            1 for b in v.blobs if b["status"] != "accepted" and "misses the sphere" in b["reason"]),
            "rejected": [{"blob": b["blob"], "centroid": b["centroid"], "area_px": b["area_px"], "reason": b["reason"]}
                         for b in rej], "time_s": v.time_s, "blur_px": v.blur_px}
    rep_bars = {}
    unnamed = []
    for bi, b in enumerate(bars):
        entry = {"views": sorted(b.corners), "naming": b.naming, "corner_order": b.corner_order,
                 "dropped_views": b.dropped, **report_bars_extra.get(bi, {})}
        if b.name is None:
            entry["index"] = bi
            entry["directions"] = np.round(unit(b.directions.mean(axis=0)), 4).tolist() if b.corners else None
            if len(b.corners) < opts.min_views:
                entry["not_written"] = f"seen in {len(b.corners)} view(s) < min_views {opts.min_views}"
            elif b.unplaced:
                entry["not_written"] = b.unplaced
            unnamed.append(entry)
            continue
        rep_bars[b.name] = entry
    rep_bars = {n: rep_bars[n] for n in bar_names if n in rep_bars}
    missing = [n for n in bar_names if n not in rep_bars]
    report = {"views": rep_views, "bars": rep_bars, "unnamed": unnamed, "missing": missing, "warnings": warnings,
              "sphere_center": [float(x) for x in c_sphere], "naming_rule": NAMING_RULE,
              "time_s": time.perf_counter() - t0}
    return report
