"""`detect_corners`: every mirror photo's quads (lights.detect.view), the sphere from their
circles, the bars across views (lights.detect.crossview), their names (lights.detect.names), the
annotations and the report (lights.detect.report)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import partial
from typing import Callable

import numpy as np

from ...base.errors import FaceLightError
from ...geometry.camera import Camera
from ..solve import fit_sphere_center
from .crossview import CrossViews, DetectedBar, assemble_bars, search_sphere
from .names import name_by_position_order, name_from_annotations, name_from_identify
from .options import DetectOptions
from .overlaps import drop_overlapping_quads
from .report import annotations_document, detection_report
from .view import ViewDetection, detect_view


@dataclass
class DetectionResult:
    annotations: dict  # design.md annotations format (version 1)
    report: dict
    bars: list[DetectedBar]
    views: dict[str, ViewDetection]
    sphere_center: np.ndarray


def _sphere_hint_check(sphere_hint, cameras):
    if sphere_hint is None:
        return
    if not isinstance(sphere_hint, dict):
        raise FaceLightError("sphere_hint must be {'center': [x, y, z]} (world) or {camera: {'center': [u, v], "
                             "'radius': r}}")
    if "center" in sphere_hint:
        c = np.asarray(sphere_hint["center"], dtype=np.float64)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise FaceLightError("sphere_hint.center must be 3 finite numbers (world metres)")
    else:
        names = {c.name for c in cameras}
        unknown = [k for k in sphere_hint if k not in names]
        if unknown:
            raise FaceLightError(f"sphere_hint names camera {unknown[0]!r}, which the capture lacks")


def detect_corners(images: dict, cameras: list[Camera], sphere_radius: float, bar_names: list[str], *,
                   bar_sizes: list[tuple[float, float]] | None = None, sphere_hint=None,
                   annotations: dict | None = None,
                   identify: Callable[[np.ndarray], str | None] | None = None,
                   options: DetectOptions | None = None) -> DetectionResult:
    """Detect every bar's corners in the mirror photos `images` ({camera name: (H, W[, C]) array})
    and name them; see the module docstring. `annotations`: a partial annotations document
    (design.md format, or just its "corners" mapping) whose bars name the clusters they reflect
    into. `identify(directions)`: called with a cluster's (4, 3) consensus corner directions from
    the sphere centre (world, unit, annotation order); returns a bar name or None."""

    opts = options or DetectOptions()
    t0 = time.perf_counter()
    if not sphere_radius or not sphere_radius > 0:
        raise FaceLightError(f"the mirror sphere's radius must be positive (got {sphere_radius!r})")
    if len(set(bar_names)) != len(bar_names):
        raise FaceLightError("bar names are not unique")
    if bar_sizes is not None and len(bar_sizes) != len(bar_names):
        raise FaceLightError(f"{len(bar_sizes)} bar sizes for {len(bar_names)} bars")
    cams = {c.name: c for c in cameras}
    unknown = [k for k in images if k not in cams]
    if unknown:
        raise FaceLightError(f"mirror image for camera {unknown[0]!r}, which the capture lacks")
    if not images:
        raise FaceLightError("no mirror-sphere images to detect corners in")
    _sphere_hint_check(sphere_hint, cameras)
    ann_corners = (annotations or {}).get("corners", annotations or {}) if isinstance(annotations or {}, dict) else None
    if ann_corners is None:
        raise FaceLightError("annotations must be an annotations document or its 'corners' mapping")
    ann_corners = {k: v for k, v in ann_corners.items() if k not in ("version", "sphere")}

    views: dict[str, ViewDetection] = {}
    for name in [c.name for c in cameras if c.name in images]:
        views[name] = detect_view(images[name], cams[name], sphere_hint=sphere_hint, sphere_radius=sphere_radius,
                                  options=opts)
    # the sphere: outlines (and per-view hint circles) of every view; else the world prior; else
    # (a warning) the circles around the reflections
    circles = {n: {"center": v.circle["center"], "radius": v.circle["radius"]} for n, v in views.items()
               if v.circle["source"] in ("outline", "hint")}
    warnings = []
    placed_from_reflections = False
    if not circles and isinstance(sphere_hint, dict) and "center" in sphere_hint:
        c_sphere = np.asarray(sphere_hint["center"], dtype=np.float64)
        warnings.append("no view shows the sphere's outline: the sphere_hint centre is used, and the annotations "
                        "carry no sphere circles (give the light fit sphere_init=result.sphere_center)")
    else:
        if not circles:
            circles = {n: {"center": v.circle["center"], "radius": v.circle["radius"]} for n, v in views.items()}
            warnings.append("no view shows the sphere's outline and no sphere_hint was given: the sphere is placed "
                            "from circles around the reflections (too small: give a sphere_hint)")
            placed_from_reflections = True
        c_sphere, _ = fit_sphere_center([cams[n] for n in circles], circles, sphere_radius)

    gate = np.radians(opts.match_gate_deg)
    scene = CrossViews(views, cams, sphere_radius, bar_sizes, opts)
    assemble = partial(assemble_bars, scene)

    if placed_from_reflections:  # the search assembles at its start and, recording, at its end
        c_sphere, bars, search = search_sphere(c_sphere, assemble, opts)
        warnings.append(search)
    else:
        bars = assemble(c_sphere)
    overlaps = drop_overlapping_quads(bars)
    if overlaps:
        warnings.append(f"{len(overlaps)} quads overlapping another bar's quad in their view were dropped "
                        f"({overlaps[0]})")

    # names
    name_set = set(bar_names)
    # only bars seen in enough views take names (a stray piece seen once must not shift the order)
    live = [i for i, b in enumerate(bars) if len(b.corners) >= opts.min_views]
    used, report_bars_extra = name_from_annotations(bars, live, ann_corners, cams, c_sphere, sphere_radius, name_set,
                                                    gate, warnings)
    if identify is not None:
        name_from_identify(bars, live, identify, name_set, used, warnings)
    name_by_position_order(bars, live, used, bar_names, cams, views, c_sphere, opts, warnings)
    ann = annotations_document(bars, views, cameras, ann_corners, opts)
    report = detection_report(bars, views, bar_names, report_bars_extra, opts, warnings, c_sphere, t0)
    return DetectionResult(ann, report, bars, views, c_sphere)
