"""Intensities of the L point lights of each LED bar: two calibrations (docs/lights.md).

Positions come from `Rectangle.sample_points(L)` (the cell centres of an n_w x n_h grid on the
reconstructed rectangle). An intensity is radiant intensity along the bar normal in photo units
(lights.py): a point at distance d lit head-on receives irradiance I / d², with a cosine fall-off
about the normal. For a Lambertian emitter of radiance L the point standing for a cell of area A
has I = L A.

(a) `calibrate_from_mirror`: the HDR mirror-sphere photo (paper, Sec. 4). Each sphere pixel's
    camera ray is reflected (mirror_sphere.reflected_rays); pixels brighter than a threshold
    whose reflected ray passes within `margin_rad` of a rectangle belong to the nearest
    rectangle, and inside it to the point whose cell the ray crosses (the point nearest to the
    ray where it meets the bar's plane). Each adds  L_pix / reflectance · dω · d² / cos θ_emit:
    dω = the solid angle of the pixel's reflected rays (the spherical quadrilateral spanned by
    the reflected directions at the pixel's four corners, i.e. finite differences between
    neighbouring pixel positions), d = distance from the sphere point to the point light,
    θ_emit = angle at the light between its normal and the direction to the sphere. Since
    dω = dA cos θ / d², the sum is ∫ L dA over the cell = the point's radiant intensity.
    Several cameras are averaged, each point over the cameras whose photo shows its whole cell.

(b) `calibrate_from_faces`: inverse rendering of cross-polarized face views (paper, Sec. 4,
    last paragraph). See that function for the model, the albedo elimination and the masks.

Both return an `IntensityCalibration` (the scipy-style result record); `compare` gives their
per-bar disagreement and `apply_to_lights` writes one into a `Lights`.

Modules: calibration (the result record, point positions, compare, apply_to_lights), blurred and
footprints (the pixels of (a)), mirror (a), face_model and face_solver (the model and solve of
(b)), faces (b), choice (each bar's choice between them, `calibrate_capture`)."""

from __future__ import annotations

from .blurred import (
    BLUR_BOUND_MARGIN,
    BLUR_SEARCH,
    BLUR_SPREAD,
    COVERAGE_FLOOR,
    blurred_coverage,
    blurred_radiances,
    fine_coverage,
    fit_blur,
    pixel_shares,
)
from .calibration import DEFAULT_POINTS, IntensityCalibration, apply_to_lights, compare, point_positions
from .choice import (
    DISAGREEMENT_LIMIT,
    IntensityReport,
    calibrate_capture,
    calibrate_intensities,
    combine_calibrations,
    identifiable_bars,
)
from .face_model import FaceFitOptions, FaceView, diffuse_modulation, entrance_transmission
from .face_solver import tied_groups
from .faces import calibrate_from_faces
from .footprints import MIN_EMIT_COS, RING_FOOTPRINTS
from .mirror import (
    DEFAULT_MARGIN_RAD,
    DEFAULT_THRESHOLD_FRACTION,
    MIRROR_SIGMA_FLOOR,
    MIRROR_SIGMA_ONE_VIEW,
    calibrate_from_mirror,
    mirror_uncertainty,
)

__all__ = [
    "DEFAULT_POINTS", "IntensityCalibration", "apply_to_lights", "compare", "point_positions",
    "BLUR_BOUND_MARGIN", "BLUR_SEARCH", "BLUR_SPREAD", "COVERAGE_FLOOR", "blurred_coverage", "blurred_radiances",
    "fine_coverage", "fit_blur", "pixel_shares", "MIN_EMIT_COS", "RING_FOOTPRINTS", "DEFAULT_MARGIN_RAD",
    "DEFAULT_THRESHOLD_FRACTION", "MIRROR_SIGMA_FLOOR", "MIRROR_SIGMA_ONE_VIEW", "calibrate_from_mirror",
    "mirror_uncertainty", "FaceFitOptions", "FaceView", "diffuse_modulation", "entrance_transmission",
    "tied_groups", "calibrate_from_faces", "DISAGREEMENT_LIMIT", "IntensityReport", "calibrate_capture",
    "calibrate_intensities", "combine_calibrations", "identifiable_bars"
]
