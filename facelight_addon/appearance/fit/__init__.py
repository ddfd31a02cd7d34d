"""`fit`: appearance maps (diffuse albedo, specular intensity, normals) in UV texture space by
inverse rendering of every photo of a capture under its reconstructed lights.

Steps per resolution level (coarse to fine, 256 up to the requested resolution): bake the mesh
into texels, find which views see each texel (Embree), then tile by tile: shadow rays towards the
lights, photos sampled at the texels, the lighting terms (`appearance.terms`) and the per-texel solver
(`appearance.solver`). The next level starts from this one's maps. The output folder (`maps/`) is
written atomically: a failed or cancelled run leaves the previous maps exactly as they were.
`fit.json` records the model, the plan (every work-saving decision with its reason and
saving), per-stage timings, per-iteration costs with wall-clock time, per-view and per-frame
re-render errors and the peak memory. docs/fit.md explains the model variants and figures.
"""

from .maps import MAP_FILES
from .options import COARSEST, MODELS, FitCancelled, FitOptions, FitResult, levels_for
from .photos import photo_noise
from .report import ERROR_CELLS
from .run import run_fit

__all__ = ["MODELS", "COARSEST", "MAP_FILES", "ERROR_CELLS", "FitOptions", "FitResult", "FitCancelled", "run_fit",
           "levels_for", "photo_noise"]
