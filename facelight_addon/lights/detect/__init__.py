"""Automatic LED-bar corners on mirror-sphere photos: the annotations the paper clicks by hand.

Per view (`detect_view`):
1. The sphere's image circle: radial edge profiles around a first guess (the filled dim disc of
   the image, or `sphere_hint`), sub-pixel crossings of the half level between the sphere's
   inside and outside, robust circle fit. A sphere that shows nothing but the bars (a black
   synthetic render) has no outline: then the hint's circle is used, or, with no hint, the
   smallest circle around the reflections (a lower bound, flagged in the report).
2. Bar reflections: pixels above `detect_fraction` of the image's robust maximum, connected
   components (`scipy.ndimage.label`), tiny ones dropped. Per component: its plateau P and local
   background B, the sub-pixel iso-contour of the bilinear interpolant at B + (P - B)/2 (on a
   grid upsampled by `upsample`, exact for the bilinear surface), the contour points split into 4
   sides by their outward normals against the component's (bent) long axis, each side fitted by a
   low-order polynomial (long sides cubic, ends linear) away from the rounded corners, adjacent
   sides intersected. A component whose outline does not fit 4 smooth sides, or whose area
   disagrees with the fitted quad, is rejected with the reason (merged, occluded, cut by the rim).

Across views (`detect_corners`):
3. Sphere centre from the circles (`lights.solve.fit_sphere_center`); every quad's corners reflected
   on it; an outline SIDE_BY_SIDE_ASPECT times as wide for its height as a bar split into two
   bars of the known width (a blurred pair whose gap filled in); quads clustered across views by
   mean reflected direction (Hungarian assignment per view, gate `match_gate_deg`): the same bar
   reflects in nearly the same direction from every camera. A quad overlapping another bar's in
   its view by more than OVERLAP_PX is a second outline of that light and is dropped there.
4. Corner order per cluster in the bar's frame from the sphere: height axis along the long side,
   towards world +Z (or, for a bar within `horizontal_deg` of horizontal, along Z x m, m the
   direction from the sphere to the bar: to the right as seen from the cameras); normal n = -m
   (towards the sphere); width axis w = h x n, so (w, h, n) is right-handed. Corners follow
   lights.CORNER_SIGNS: (-w/2,-h/2), (+w/2,-h/2), (+w/2,+h/2), (-w/2,+h/2). A view whose corners
   disagree with the others' (rays missing the cluster's triangulated corners) is dropped.
5. Names, in this order of precedence: "annotation" (a partial annotations document: an annotated
   bar names the cluster its corners reflect into), "frame-shading" (the `identify` hook),
   "position-order" (the remaining clusters in rows by elevation, top row first, each row by
   azimuth about +Z counter-clockwise from the cameras' side, take the remaining capture names in
   their capture order), but only where that is certain (names_by_position: a missing bar would
   shift every later name, so a stretch of the order short of bars is left unnamed and said so),
   "elimination" (the one bar left takes the one name left).

Output: `DetectionResult.annotations` in design.md's annotations format (version 1, sphere
circles, corners per camera per bar) and `DetectionResult.report` (per view: circle, blobs found,
rejected and why, timing; per bar: views, naming source, dropped views). docs/corner-detection.md.

Modules: options (DetectOptions), contour (sub-pixel outline primitives), circle (step 1),
quads (step 2), touching (pairs of touching reflections), blur (a view's blur, deblurred widths),
view (`detect_view`), overlaps (two bars in one outline, two outlines of one bar), crossview
(steps 3-4), names (step 5), report (annotations and report), corners (`detect_corners`)."""

from __future__ import annotations

from .blur import DEBLUR_MAX_WIDTH_PX, DEBLUR_MIN_PX, END_SPREAD_SHARP_PX, view_blur
from .circle import detect_sphere_circle
from .contour import iso_contour_points
from .corners import DetectionResult, detect_corners
from .crossview import SPHERE_SEARCH_STEPS_M, DetectedBar
from .names import NAMING_SOURCES, names_by_position, position_key
from .options import DetectOptions
from .overlaps import FULL_HEIGHT_SHARE, OVERLAP_PX, SIDE_BY_SIDE_ASPECT
from .quads import THIN_SD_PX, Quad
from .report import ANNOTATIONS_VERSION
from .touching import PAIR_MIN_SD_PX, PAIR_SD_PX
from .view import ViewDetection, detect_view

__all__ = [
    "DetectOptions", "iso_contour_points", "detect_sphere_circle", "THIN_SD_PX", "Quad", "PAIR_MIN_SD_PX",
    "PAIR_SD_PX", "DEBLUR_MAX_WIDTH_PX", "DEBLUR_MIN_PX", "END_SPREAD_SHARP_PX", "view_blur", "ViewDetection",
    "detect_view", "FULL_HEIGHT_SHARE", "OVERLAP_PX", "SIDE_BY_SIDE_ASPECT", "SPHERE_SEARCH_STEPS_M",
    "DetectedBar", "NAMING_SOURCES", "names_by_position", "position_key", "ANNOTATIONS_VERSION",
    "DetectionResult", "detect_corners"
]
