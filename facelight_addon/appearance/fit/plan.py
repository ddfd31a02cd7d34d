"""The fit's plan: every decision the fit takes for a capture (which light and polarization model
it needs, which work it can leave out) with its reason, as fit.json's `plan`.

Each entry has a stable `id` (`Decision`) beside its words. Tools, `bench fit` and the tests match
on the id; the words live once, in `DECISION_TEXT`, and may change without breaking them.
"""

from __future__ import annotations

from enum import StrEnum

import numpy as np

from ...base.errors import FaceLightError
from ...lights.envmap import distant_model_errors
from ...optics import reflectance as rf
from .. import specular as fsp
from .. import terms as ft
from .options import MODELS


class Decision(StrEnum):
    """fit.json plan entries' ids."""

    # the light and polarization model the capture needs
    NO_MUELLER = "no_mueller"
    MUELLER = "mueller"
    SEPARATION = "perfect_separation"
    DISTANT_LIGHTS = "distant_lights"
    NEAR_FIELD_KEPT = "near_field_kept"
    DISTANT_WITHIN_TOLERANCE = "distant_within_tolerance"
    NEAR_FIELD_POINTS = "near_field_points"
    # inputs and model switches
    FRAMES = "frames"
    SSS_ON = "sss_on"
    SSS_OFF = "sss_off"
    SSS_SCALE_ESTIMATED = "sss_scale_estimated"
    SSS_SCALE_FIXED = "sss_scale_fixed"
    SSS_NONE_FITS_BETTER = "sss_none_fits_better"
    NOISE_TWIN = "noise_twin"
    NOISE_WEIGHTS = "noise_weights"
    ROUGHNESS_ESTIMATED = "roughness_estimated"
    ROUGHNESS_FIXED = "roughness_fixed"
    SPECULAR_PRIOR = "specular_prior"
    NO_SPECULAR_PRIOR = "no_specular_prior"
    # work left out or shared
    FRESNEL_LATTICE = "fresnel_lattice"
    SPECULAR_KERNEL = "specular_kernel"
    TILES_OVERLAPPED = "tiles_overlapped"
    TILES_IN_TURN = "tiles_in_turn"
    START_EXPANSIONS = "start_expansions"
    FINAL_LEVEL_ERRORS = "final_level_errors"
    UNLIT_PAIRS = "unlit_pairs"
    NO_LOBE_CULLING = "no_lobe_culling"
    DIFFUSE_PER_LIGHT_GROUP = "diffuse_per_light_group"
    SHADOW_REUSE = "shadow_reuse"
    SHADOW_EVERY_RAY = "shadow_every_ray"
    SHADOW_RAYS = "shadow_rays"
    # the full model
    INDIRECT_CONCAVITIES = "indirect_concavities"
    INDIRECT_EVERY_TEXEL = "indirect_every_texel"


#: id -> the decision in words, as fit.json's `decision` (`str.format` fields filled by `decide`)
DECISION_TEXT: dict[Decision, str] = {
    Decision.NO_MUELLER: "no Mueller work",
    Decision.MUELLER: "Mueller model",
    Decision.SEPARATION: "perfect separation, {fresnel} Fresnel in the unfiltered views",
    Decision.DISTANT_LIGHTS: "distant lights",
    Decision.NEAR_FIELD_KEPT: "near-field lights kept",
    Decision.DISTANT_WITHIN_TOLERANCE: "distant model within tolerance",
    Decision.NEAR_FIELD_POINTS: "near-field point lights",
    Decision.FRAMES: "frames",
    Decision.SSS_ON: "subsurface scattering on",
    Decision.SSS_OFF: "subsurface scattering off",
    Decision.SSS_SCALE_ESTIMATED: "subsurface profile scaled by {scale:.3f}",
    Decision.SSS_SCALE_FIXED: "subsurface profile scale fixed: {scale:g}",
    Decision.SSS_NONE_FITS_BETTER: "subsurface scattering dropped: no scattering fits the photos better",
    Decision.NOISE_TWIN: "held-out frames scored against the noise twin too",
    Decision.NOISE_WEIGHTS: "frames weighted by their photos' noise",
    Decision.ROUGHNESS_ESTIMATED: "roughness estimated: {roughness:.4f} +- {sigma}",
    Decision.ROUGHNESS_FIXED: "roughness fixed: {roughness:g}",
    Decision.SPECULAR_PRIOR: "rho_s shrunk towards the face's median {mean:.3f} (sigma {sigma:g}) where it is "
                             "unobserved: {share:.1f} % of the texels fell back to it",
    Decision.NO_SPECULAR_PRIOR: "no prior on rho_s",
    Decision.FRESNEL_LATTICE: "Fresnel terms on a coarse lattice",
    Decision.SPECULAR_KERNEL: "specular expansion: {kernel} kernel",
    Decision.TILES_OVERLAPPED: "tiles overlapped",
    Decision.TILES_IN_TURN: "tiles one after the other",
    Decision.START_EXPANSIONS: "fewer specular re-expansions at the first level: {start} at {level}^2, not {outer}",
    Decision.FINAL_LEVEL_ERRORS: "re-render errors scored at the final level only",
    Decision.UNLIT_PAIRS: "lights below the horizon, behind their bar or shadowed carry zero irradiance",
    Decision.NO_LOBE_CULLING: "specular lobe evaluated for every lit pair (no lobe culling)",
    Decision.DIFFUSE_PER_LIGHT_GROUP: "diffuse per texel and light group, not per view",
    Decision.SHADOW_REUSE: "finer levels: shadow rays only near the coarser level's shadows and horizons",
    Decision.SHADOW_EVERY_RAY: "finer levels: every shadow ray (shadow_reuse off)",
    Decision.SHADOW_RAYS: "shadow rays only above the horizon and in front of the bar",
    Decision.INDIRECT_CONCAVITIES: "indirect light in the concavities only: {texels} of {observed} texels "
                                   "(openness < {threshold:g}) shoot {rays} rays each",
    Decision.INDIRECT_EVERY_TEXEL: "indirect light at every texel: {texels} texels shoot {rays} rays each",
}


def decide(plan: list, decision: Decision, reason: str, words: dict | None = None, **fields) -> dict:
    """Append one plan entry: its id, its words (DECISION_TEXT filled with `words`), the reason,
    and any further fields (saving, counts, ...)."""
    entry = {"id": str(decision), "decision": DECISION_TEXT[decision].format(**(words or {})), "reason": reason,
             **fields}
    plan.append(entry)
    return entry


def frame_bars(capture):
    bars = capture.bars

    def bars_of(name):
        return capture.frame(name).bars_on(bars)

    return bars_of


def plan_distance(lights, mesh, opts, plan, samples: int = 2000):
    """Would the distant model do? The per-bar irradiance error of the ideal env map of these
    lights (seen from the sphere centre) over the face's vertices, against `distant_tolerance`."""

    rng = np.random.default_rng(0)
    V = np.asarray(mesh.vertices, dtype=np.float64)
    Nv = mesh.vertex_normals()
    pick = rng.choice(len(V), min(samples, len(V)), replace=False)
    err = distant_model_errors(V[pick], Nv[pick], lights)["total"].get("bar_irradiance_error_percent_rms")
    if err is None:
        return
    near = err > 100 * opts.distant_tolerance
    decide(plan, Decision.NEAR_FIELD_KEPT if near else Decision.DISTANT_WITHIN_TOLERANCE,
           f"the distant model's per-bar irradiance error over the face is {err:.2f} % rms "
           f"({'>' if near else '<='} {100 * opts.distant_tolerance:.1f} %)",
           distant_irradiance_error_percent_rms=round(float(err), 3),
           note=None if near else "the point lights are evaluated all the same (the distant model saves nothing "
                                  "in this implementation: both are per texel x light)")


def plan_lights(capture, lights, opts, frames, plan, mesh=None):
    """The LightSet and reflectance Model of the chosen variant, with their plan decisions."""
    kind, mode = MODELS[opts.model]
    polarized_views = [c.name for c in capture.cameras if c.polarizer_angle_deg is not None]
    axes = {b.name: b.polarizer_axis for b in capture.bars}
    polarized_bars = [n for n, a in axes.items() if a]
    if mode == "mueller" and not polarized_views and not polarized_bars:
        mode = "none"
        decide(plan, Decision.NO_MUELLER, "no camera has an analyzer and no bar a polarizer: the Mueller chain "
               "reduces to unpolarized Fresnel", saving="Stokes/Mueller terms")
    elif mode == "mueller":
        decide(plan, Decision.MUELLER, f"{len(polarized_views)} cross-polarized views, "
               f"{len(polarized_bars)} polarized bars")
    lobe = rf.make_lobe(opts.lobe, fsp.ROUGHNESS_START if opts.roughness is None else opts.roughness)
    model = rf.Model(lobe=lobe, ior=opts.ior, polarization=mode, separation_fresnel=opts.separation_fresnel)
    if mode == "separation":
        decide(plan, Decision.SEPARATION,
               "the baseline's polarization model: cross-polarized views purely diffuse, the others "
               + ("ordinary unpolarized Fresnel (physics.md's wording; --separation-fresnel unpolarized)"
                  if opts.separation_fresnel == "unpolarized"
                  else "the p-polarized Fresnel curve (the paper's description of Riviere et al. 2020: with the "
                       "bars' light polarized along their width, the closer curve)"),
               {"fresnel": opts.separation_fresnel})
    bars_of = frame_bars(capture)
    if kind == "envmap":
        if lights.envmap is None:
            raise FaceLightError("the baseline needs the distant env map: lights.json has no 'envmap' "
                                 "(run calibrate again)")
        ls = ft.light_set_from_envmap(lights.envmap, lights, frames, bars_of)
        decide(plan, Decision.DISTANT_LIGHTS, f"the baseline model: {ls.n_lights} env-map directions")
    else:
        missing = [b.name for b in capture.bars if b.name not in {x.name for x in lights.bars}]
        if missing:
            raise FaceLightError(f"lights.json has no bar {missing[0]} of the capture")
        ls = ft.light_set_from_bars(lights, frames, bars_of, axes if mode == "mueller" else None)
        if mesh is not None:
            plan_distance(lights, mesh, opts, plan)
        decide(plan, Decision.NEAR_FIELD_POINTS,
               f"{len(lights.bars)} bars x {ls.n_lights // max(len(lights.bars), 1)} points",
               transmission_per_bar=True, specular_gain_per_point=bool(opts.fresnel_per_light),
               saving=f"diffuse transmission evaluated for {len(lights.bars)} bar centres instead of "
                      f"{ls.n_lights} points (1 - s0 is within a few % of 1 and varies smoothly over a bar); the "
                      "specular gain is " + ("per point (it turns with the plane of incidence along the bar)"
                                             if opts.fresnel_per_light else "per bar centre (--fresnel-per-bar)"))
    return ls, model


def input_decisions(plan, opts, frame_names, fit_names):
    """The frames fitted and held out, and whether subsurface scattering is on."""
    decide(plan, Decision.FRAMES, f"fit {len(fit_names)}, held out {len(frame_names) - len(fit_names)}",
           fit=fit_names, holdout=[n for n in frame_names if n not in fit_names])
    if opts.sss:
        decide(plan, Decision.SSS_ON, "texture-space sum-of-Gaussians diffusion of each frame's irradiance")
    else:
        decide(plan, Decision.SSS_OFF, "switched off (--no-sss)")


def noise_twin_decision(plan, frame_names):
    decide(plan, Decision.NOISE_TWIN,
           "the capture's photos rendered again with another seed (ground_truth.noise_twin): |photo - twin|^2 / 2 "
           "is the photos' own noise power, taken out of the re-render errors (holdout_*_denoised); sampled at the "
           "final level only", frames=list(frame_names))


def work_decisions(plan, opts, fresnel, kernel, levels):
    """The work the run shares or leaves out, decided before the first level: the Fresnel lattice,
    the specular kernel, tile overlap and (coarse to fine) the first level's savings."""
    decide(plan, Decision.FRESNEL_LATTICE,
           f"t and g vary smoothly over the face: {opts.fresnel_cells + 1}^3 lattice nodes per view and light "
           "group, interpolated trilinearly", evaluations=int(fresnel.t.size))
    compiled = kernel == "compiled"
    decide(plan, Decision.SPECULAR_KERNEL,
           "one compiled pass over the (observation, light) pairs with the light above the horizon and not "
           "shadowed, summed into each light class's own frames (numba)" if compiled else
           "numba is not installed here (or the lobe has no compiled form): array passes over every "
           "(observation, light) pair", {"kernel": kernel},
           saving="the unlit pairs and the (observation x light) temporaries" if compiled else "none")
    decide(plan, Decision.TILES_OVERLAPPED if opts.overlap_tiles else Decision.TILES_IN_TURN,
           "the next tile's shadow rays, photo samples and terms are made in a worker thread while this tile is "
           "solved (its solve needs the earlier tiles' values at its border, its terms do not): the "
           "single-threaded passes of both keep the 2 cores busy; the stage times overlap"
           if opts.overlap_tiles else "FitOptions.overlap_tiles off",
           memory="two tiles' terms at a time" if opts.overlap_tiles else "one tile's terms at a time")
    if len(levels) > 1:
        decide(plan, Decision.START_EXPANSIONS,
               "finer levels follow and re-expand from its maps (the benchmark's plan check measures the maps' "
               "change against 4: docs/fit.md)",
               {"start": opts.start_outer_iterations, "level": levels[0], "outer": opts.outer_iterations},
               saving=f"{opts.outer_iterations - opts.start_outer_iterations} expansions, moment passes and LM "
                      f"solves per tile of the {levels[0]}^2 level")
        decide(plan, Decision.FINAL_LEVEL_ERRORS,
               f"the report gives the {levels[-1]}^2 maps' errors; the coarser levels only start it",
               saving="one model evaluation and residual pass per tile of each coarser level")


def noise_decision(plan, opts, noise, frames):
    decide(plan, Decision.NOISE_WEIGHTS,
           f"weights 1 / (relative noise x frame scale)^2, Cauchy IRLS at {opts.robust} sigma" if opts.robust > 0
           else "weights 1 / noise^2",
           relative_noise={fr.name: round(float(np.median(noise[:, f])), 4) for f, fr in enumerate(frames)})


def level_work_decisions(plan, opts, model, level_stats):
    """What the levels left out, with the counts they measured: unlit pairs, the lobe kept whole,
    the diffuse sums per light group, and the shadow rays skipped."""
    last = level_stats[-1]
    unlit = 100 * (1 - last["lit_pairs"] / max(last["texel_light_pairs"], 1))
    decide(plan, Decision.UNLIT_PAIRS, "they cannot light the texel", texel_light_pairs=last["texel_light_pairs"],
           lit_pairs=last["lit_pairs"],
           saving=f"no shadow ray for them; they are {unlit:.1f} % of the texel-light pairs, "
                  + ("and the compiled specular kernel skips them" if ft.specular_kernel_for(model.lobe) == "compiled"
                     else "but the numpy specular expansion still passes over them (zero weight): a dense float32 "
                          "pass is faster than gathering the lit pairs (a 2D gather costs ~25x a row gather)"))
    lobe = model.lobe
    floor = float(lobe.alpha) ** 4 if isinstance(lobe, rf.GGX) else None
    decide(plan, Decision.NO_LOBE_CULLING,
           f"GGX's D never falls below alpha^4 = {100 * floor:.2f} % of its peak (alpha {lobe.alpha:.4f}), so no "
           f"light is outside the lobe: hundreds of tails sum to a share of the specular" if floor is not None else
           "the lobe's tails over hundreds of lights sum to a share of the specular",
           spec_pairs=last.get("spec_pairs"))
    decide(plan, Decision.DIFFUSE_PER_LIGHT_GROUP,
           "E_j l_j is view-independent; only the bar's transmission t depends on the view",
           saving="the per-light sums are made once per texel, not once per observation")
    if opts.shadow_samples > 0 and len(level_stats) > 1:
        assumed = sum(L.get("shadow_assumed_lit", 0) for L in level_stats)
        cast = sum(L["shadow_rays"] for L in level_stats[1:])
        decide(plan, Decision.SHADOW_REUSE if opts.shadow_reuse else Decision.SHADOW_EVERY_RAY,
               "a (texel, light) pair whose 4 x 4 coarser texels were all fully lit is lit: shadow and horizon "
               "edges move by less than a coarser texel between levels (the benchmark's plan check measures the "
               "maps' change against every ray: docs/fit.md)" if opts.shadow_reuse else "FitOptions.shadow_reuse",
               rays_cast_finer_levels=cast, pairs_taken_as_lit=assumed,
               saving=f"{100 * assumed / max(assumed + cast, 1):.1f} % of the finer levels' shadow rays")
    if opts.shadow_samples > 0:
        decide(plan, Decision.SHADOW_RAYS, "a light below the texel's horizon or behind its bar cannot reach it",
               rays=last["shadow_rays"], skipped_pairs=last["shadow_skipped_pairs"])


def roughness_decision(plan, est, R0):
    """The roughness: estimated (with its search and uncertainty) or fixed."""
    if est.estimated:
        lo, hi = est.bounds
        sig = "–" if est.sigma is None else f"{est.sigma:.4f}"
        decide(plan, Decision.ROUGHNESS_ESTIMATED,
               f"one lobe width for the face, seen through the highlights' shape: Brent's method over {lo:g}..{hi:g} "
               f"(alpha {lo * lo:.2f}..{hi * hi:.2f}) after a {fsp.GRID_POINTS}-point grid, on the {est.texels} "
               f"texels of a seeded subset at {R0}^2 whose rho_s is well observed, profiled over each texel's "
               f"albedo, rho_s and normal; +- from the profiled chi^2's curvature (the photos' noise alone; "
               f"chi^2/dof {(est.chi2_per_dof or 0):.2f}, scaled by its square root where above 1: "
               f"{(est.sigma_model or 0):.4f}; where model errors dominate the residuals neither is a bound on the "
               f"bias)" + ("; at a bound of the range: the bound is used (the data want a lobe outside what skin "
                           "has: a model or light error)" if est.at_bound else ""),
               {"roughness": est.roughness, "sigma": sig},
               cost=f"{len(est.candidates)} profile evaluations, {est.seconds.get('total', 0.0):.1f} s")
    else:
        decide(plan, Decision.ROUGHNESS_FIXED, "FitOptions.roughness (--roughness): not estimated",
               {"roughness": est.roughness})


def specular_prior_decision(plan, opts, prior, sigma, share):
    """The rho_s prior: applied (its mean and how many texels fell back to it), or why not."""
    if prior is not None:
        decide(plan, Decision.SPECULAR_PRIOR,
               "where no highlight reaches a camera rho_s is unobservable and would run to a bound on noise; a "
               "Gaussian prior in both solves, sigma = skin's regional spread of rho_s (docs/fit.md), its weight "
               "fading to 0 where the texel's rho_s information, pooled over its neighbourhood by the smoothness, "
               "reaches 1 / sigma^2; fallen back: below that (the standard error above sigma); the mean: "
               f"{prior.source} ({prior.well_observed} of {prior.texels} texels)",
               {"mean": prior.mean, "sigma": sigma, "share": 100 * share},
               mean=round(prior.mean, 5), sigma=sigma, fallback_share=round(share, 5))
    else:
        why = ("noise weights off (FitOptions.noise_weights): the cost is not a chi^2, so a sigma in rho_s units "
               "has no weight to compare with" if opts.specular_prior_sigma is not None
               else "FitOptions.specular_prior_sigma unset")
        decide(plan, Decision.NO_SPECULAR_PRIOR,
               why + f"; {100 * share:.1f} % of the texels are unobserved (pooled information < 1 / {sigma:g}^2) "
                     "and keep the data's unregularised value")


def indirect_decision(plan, stats):
    """The full model's indirect pass: how many texels shot rays, and why the others did not."""
    words = {"texels": stats["texels"], "observed": stats["observed_texels"], "threshold": stats["threshold"],
             "rays": stats["rays_per_texel"]}
    counts = {k: stats.get(k, 0) for k in ("rays", "hits", "left_mesh", "below_surface", "own_triangle", "back_face",
                                            "off_chart", "sources", "sources_known")}
    common = dict(texels=stats["texels"], observed_texels=stats["observed_texels"], threshold=stats["threshold"],
                  refreshes=stats["refreshes"], bounces=stats["bounces"], normals=stats["normals"],
                  specular_albedo=round(stats["specular_albedo"], 5), rays=counts,
                  seconds=round(stats["seconds"]["samples"] + stats["seconds"]["pass"], 3))
    solved = "the normals, albedo and rho_s" if stats["normals"] else "the albedo and rho_s"
    reason_tail = (f"{solved} of those texels solved again after the level's direct fit with the light their "
                   f"{stats['rays_per_texel']} fixed rays bring from the current maps, {stats['refreshes']} "
                   f"refreshes (Jacobi), {stats['bounces']} bounce(s); rays that leave the mesh carry nothing "
                   f"(the studio is dark apart from the bars)")
    if stats["threshold"] >= 1.0:
        decide(plan, Decision.INDIRECT_EVERY_TEXEL, "indirect_threshold 1: " + reason_tail, words, **common)
        return
    skipped = stats["observed_texels"] - stats["texels"]
    share = 100.0 * skipped / max(stats["observed_texels"], 1)
    decide(plan, Decision.INDIRECT_CONCAVITIES,
           f"a texel whose hemisphere is more open than {stats['threshold']:g} (the cosine-weighted share that sees "
           f"no mesh, measured with {stats['openness_rays']} occlusion rays per texel at the first level) receives little light from the face: the paper's \"indirect illumination "
           f"only in face concavities\" (threshold measured in docs/fit.md); " + reason_tail, words,
           saving=f"{skipped} texels ({share:.1f} %) shoot no rays and are not solved again", **common)



def sss_scale_decision(plan, scale):
    """The subsurface profile's scale: searched (and what it gained against no scattering) or fixed."""
    if not scale.estimated:
        decide(plan, Decision.SSS_SCALE_FIXED, scale.why or "--sss-scale", {"scale": scale.value}, scale=scale.value)
        return
    fields = dict(scale=scale.value, texels=scale.texels, cost_without_sss=scale.cost_without,
                  cost_best=scale.cost_best, candidates=len(scale.candidates), seconds=round(scale.seconds, 3),
                  scored_on=scale.scored_on, best_scale=scale.best_scale, z=scale.z, taken=scale.taken)
    where = (f"searched over 1/4..4 (and 0) on {scale.texels} texels of the first level, scored by the robust "
             f"cost of the {scale.scored_on}")
    if scale.best_scale in (None, 1.0):
        test = "the measured profile scored best"
    else:
        test = (f"the best, {scale.best_scale:.3g}, beat the measured profile by {-(scale.z or 0.0):.1f} standard "
                f"errors of the per-texel differences")
    if not scale.taken:
        limit = scale.to_dict()["evidence_sigmas"]
        decide(plan, Decision.SSS_SCALE_ESTIMATED,
               f"kept the measured profile (scale 1): {where}; {test}"
               + ("" if scale.best_scale in (None, 1.0) else
                  f", and a scale replaces it only beyond {limit:g} (the photos do not tell the scales apart)"),
               {"scale": scale.value}, **fields)
    elif scale.value <= 0:
        decide(plan, Decision.SSS_NONE_FITS_BETTER,
               f"no scattering: {where}; {test} (score {scale.cost_without:.1f} without scattering)", **fields)
    else:
        decide(plan, Decision.SSS_SCALE_ESTIMATED,
               f"one global factor on d'Eon and Luebke's profile distances, {where}; {test} (score "
               f"{scale.cost_best:.1f} against {scale.cost_without:.1f} without scattering)", {"scale": scale.value},
               **fields)
