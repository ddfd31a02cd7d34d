"""What the corner detector can be told: thresholds, fit degrees, gates (`DetectOptions`)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class DetectOptions:
    detect_fraction: float = 0.25  # blob mask: pixels above this fraction of the robust maximum
    iso_fraction: float = 0.5  # contour level between a blob's background and plateau
    min_area_px: int = 8  # components smaller than this are noise or specks (a 0.9 x 12 px reflection has ~10)
    upsample: int = 4  # contour sampling density (per pixel) on the bilinear surface
    corner_margin_px: float = 1.25  # contour points this close to a corner are not fitted (rounding)
    long_degree: int = 3  # polynomial degree of the long sides (curved on the sphere)
    end_degree: int = 1  # polynomial degree of the short ends
    max_side_rms_px: float = 0.2  # a side fitting worse than this is not a clean edge
    max_unexplained: float = 0.08  # fraction of contour points on no side (away from corners)
    max_area_mismatch: float = 0.15  # |blob area / fitted quad area - 1|
    rim_margin_px: float = 2.0  # a blob this close to the sphere's outline is cut by the rim
    match_gate_deg: float = 3.0  # same bar across views: mean reflected directions this close
    consistency_deg: float = 1.0  # a view's corner ray missing the cluster's corner by more is dropped
    horizontal_deg: float = 5.0  # bars closer than this to horizontal use the Z x m rule
    row_gap_deg: float = 8.0  # position order: a gap in elevation this large starts a new row
    min_views: int = 2  # bars seen in fewer views are reported, not written
    aspect_tolerance: float = 1.6  # angular width/height vs the bar's width/height (bar sizes known)
    touching_rounds: int = 2  # joint passes over touching reflections (0: territory mask only)
