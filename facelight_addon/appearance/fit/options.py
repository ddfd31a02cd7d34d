"""The fit's options and result: models, resolutions and levels (`FitOptions`, `levels_for`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...base.errors import FaceLightError
from ...optics import reflectance as rf
from .. import specular as fsp
from .. import texels as ts

#: name -> (light model, polarization mode); design.md's table ("full" adds indirect light)
MODELS = {"baseline": ("envmap", "separation"), "positional": ("points", "separation"),
          "polarized": ("points", "mueller"), "full": ("points", "mueller")}


COARSEST = 256


class FitCancelled(FaceLightError):
    """The user stopped the fit; nothing was written."""


@dataclass
class FitOptions:
    model: str = "polarized"
    resolution: int = 512
    sss: bool = True
    frames: list | None = None  # frames to fit (default: every frame not held out)
    holdout: list = field(default_factory=list)  # frames only re-rendered and scored
    # the global specular roughness (alpha = r^2): None estimates it (appearance.specular: a 1-D search over
    # roughness_range at the coarsest level), a number fixes it
    roughness: float | None = None
    roughness_range: tuple = fsp.ROUGHNESS_RANGE
    # Gaussian prior on rho_s about the face's median (appearance.specular), standard deviation in rho_s
    # units; None: no prior (rho_s unregularised where no highlight is seen)
    specular_prior_sigma: float | None = fsp.SPECULAR_PRIOR_SIGMA
    specular_texels: int = 8192  # the seeded subset of the coarsest level's texels the specular pass uses
    # the subsurface profile's scale (optics.sss.DiffusionProfile.scaled): a number fixes it (1:
    # d'Eon and Luebke's measured profile), "estimate" (or None) searches it at the first level
    # (fit.sss_scale), "auto" (the default) searches it when frames are held out to score it on,
    # else keeps 1 (scored on the fit frames the search is less exact: fit.sss_scale)
    sss_scale: float | str | None = "auto"
    ior: float = 1.4
    lobe: str = "ggx"
    shadow_samples: int = 1
    min_views: int = 2
    tile_texels: int = 1 << 15
    coarse_to_fine: bool = True
    iterations: int = 5  # LM iterations per outer iteration at the coarsest level
    fine_iterations: int = 3  # ... at each finer level
    outer_iterations: int = 4  # specular re-expansions at the coarsest level when it is the last
    start_outer_iterations: int = 2  # ... when finer levels follow (they re-expand: maps change < 0.2 %)
    fine_outer_iterations: int = 2  # ... at each finer level
    fresnel_cells: int = 5
    fresnel_per_light: bool = True  # specular gain per light point (False: per bar, at its centre)
    # baseline / positional: the unfiltered views' Fresnel curve, "p" (the p-polarized curve: the
    # paper's description of the Riviere et al. baseline) or "unpolarized" (physics.md's wording)
    separation_fresnel: str = "p"
    normal_prior: float = 0.03  # pull towards the starting normal (mesh, or the coarser level)
    smoothness: float = 0.1  # pull towards the neighbours' mean normal (Jacobi, per outer iteration)
    # absolute priors (degrees; with noise weights the cost is a chi^2, so these are standard
    # deviations): they replace the relative weights above when set
    normal_prior_deg: float | None = 2.0
    smoothness_deg: float | None = None
    alternate: bool = False  # each outer iteration: smooth linear solve of the values, then LM on the normals
    value_smoothness: float = 0.0  # the same for albedo and rho_s inside the LM
    albedo_smoothness: float = 0.1  # first differences in the final linear solve (at 256^2; scaled by (R/256)^2)
    specular_smoothness: float = 10.0  # (the specular is the weakest signal: ~3 % of the light)
    noise_weights: bool = True  # weigh frames by 1 / (their photos' noise)^2
    robust: float = 3.0  # Cauchy scale in noise sigmas (0: plain least squares)
    max_view_angle_deg: float = ts.MAX_VIEW_ANGLE_DEG
    image_cache_bytes: int = 2 << 30
    distant_tolerance: float = 0.01  # the plan's test of the distant model (relative irradiance)
    uv_window: tuple | None = None  # (u0, v0, u1, v1): fit only the texels inside (quick looks, tests)
    overlap_tiles: bool = True  # prepare the next tile (shadows, photos, terms) while this one is solved
    shadow_reuse: bool = True  # finer levels: shadow rays only near the coarser level's shadows and horizons
    # score the held-out frames against the synthetic capture's noise twin too: their re-render
    # errors with the photos' Monte Carlo noise removed (facelight_addon.synth's docstring)
    noise_twin: bool = False
    # the full model's texture-space indirect light (appearance.indirect, fit.indirect_pass): rays per
    # texel, the openness below which a texel shoots them (1: every texel), the refreshes of the
    # indirect light between the pass's solves, the bounces (2: the sources' own indirect light
    # too), whether the pass moves the normals too (the paper solves albedo and rho_s only; with the
    # normals the concavities' normals came out 0.4-0.8 deg better, docs/fit.md), the seed
    indirect_rays: int = 64
    indirect_threshold: float = 0.9
    indirect_refreshes: int = 2
    indirect_bounces: int = 1
    indirect_normals: bool = True
    indirect_seed: int = 0

    def check(self) -> None:
        if self.model not in MODELS:
            raise FaceLightError(f"unknown model {self.model!r} (expected one of {', '.join(MODELS)})")
        for name, lo in (("indirect_rays", 1), ("indirect_refreshes", 1), ("indirect_bounces", 1)):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= lo):
                raise FaceLightError(f"{name} must be an integer >= {lo} (got {v!r})")
        v = self.sss_scale
        if v not in (None, "auto", "estimate") and not (isinstance(v, (int, float)) and not isinstance(v, bool)
                                                         and np.isfinite(v) and v > 0):
            raise FaceLightError(f"sss_scale must be a positive number, 'estimate' or 'auto' (got {v!r})")
        t = self.indirect_threshold
        if not (isinstance(t, (int, float)) and np.isfinite(t) and 0 < t <= 1):
            raise FaceLightError(f"indirect_threshold must be an openness in (0, 1] (1: every texel; got {t!r})")
        ts.check_resolution(self.resolution)
        if self.separation_fresnel not in rf.SEPARATION_FRESNELS:
            raise FaceLightError(f"separation_fresnel must be 'unpolarized' or 'p' (got {self.separation_fresnel!r})")
        if self.shadow_samples < 0:
            raise FaceLightError(f"shadow_samples must be >= 0 (got {self.shadow_samples})")
        for name in ("normal_prior_deg", "smoothness_deg"):
            v = getattr(self, name)
            if v is not None and not (np.isfinite(v) and v > 0):
                raise FaceLightError(f"{name} must be a positive number of degrees, or unset (got {v})")
        r = self.roughness
        if r is not None and not (isinstance(r, (int, float)) and np.isfinite(r) and 0 < r <= 1):
            raise FaceLightError(f"roughness must be in (0, 1], or unset to estimate it (got {r!r})")
        rr = self.roughness_range
        if not (len(rr) == 2 and all(isinstance(x, (int, float)) and np.isfinite(x) for x in rr)
                and 0 < rr[0] < rr[1] <= 1):
            raise FaceLightError(f"roughness_range must be (low, high) with 0 < low < high <= 1 (got {rr!r})")
        v = self.specular_prior_sigma
        if v is not None and not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
            raise FaceLightError(f"specular_prior_sigma must be a positive number of rho_s units, or unset (got {v!r})")
        if not (isinstance(self.specular_texels, int) and self.specular_texels >= 1):
            raise FaceLightError(f"specular_texels must be a positive integer (got {self.specular_texels!r})")


@dataclass
class FitResult:
    out_dir: Path
    report: dict
    maps: dict


def levels_for(resolution: int, coarse_to_fine: bool = True) -> list[int]:
    if not coarse_to_fine or resolution <= COARSEST:
        return [int(resolution)]
    out = [int(resolution)]
    while out[-1] // 2 >= COARSEST:
        out.append(out[-1] // 2)
    return out[::-1]
