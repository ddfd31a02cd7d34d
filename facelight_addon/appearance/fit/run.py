"""`run_fit`: the stages of one fit, level by level."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

from ...base.errors import FaceLightError
from ...base.vectors import unit
from ...geometry.raycast import RayCaster
from ...io.capture import load_capture
from ...io.obj import load_obj
from ...lights.model import load_lights
from ...optics import reflectance as rf
from .. import solver as fs
from .. import specular as fsp
from .. import terms as ft
from .. import texels as ts
from .maps import write_maps
from .options import COARSEST, FitCancelled, FitOptions, FitResult, levels_for
from .photos import Photos, frame_noise, load_twin_photos, sample_photos, tile_observations, views_per_texel
from .plan import plan_lights
from .report import ERROR_CELLS, StageClock, accumulate_errors, error_cell, fit_report, merge_history, specular_report
from .texel_maps import (
    SurelyLit,
    fill_nearest,
    neighbour_values_mean,
    sample_coarser_map,
    sss_ratio,
    tile_boundary,
    tile_neighbours,
)
from .weights import (
    fit_view,
    frame_scales,
    pair_weight,
    prior_options,
    reduce_any,
    robust_weights,
    specular_pass,
    tile_prior,
    weigh,
)


def run_fit(capture_path, lights_path=None, options: FitOptions | None = None, out_dir=None,
            progress=None, cancel=None) -> FitResult:
    """Fit the maps and write them with fit.json to `out_dir` (default CAPTURE/maps), atomically.
    `progress(fraction, message)`; `cancel()` -> True stops the fit with FitCancelled."""

    opts = options or FitOptions()
    opts.check()
    clock = StageClock()
    say = progress or (lambda f, m: None)

    def check_cancel():
        if cancel is not None and cancel():
            raise FitCancelled("fit cancelled; the previous maps were kept")

    capture = load_capture(capture_path)
    lights_path = Path(lights_path) if lights_path is not None else capture.root / "lights.json"
    lights = load_lights(lights_path)
    out_dir = Path(out_dir) if out_dir is not None else capture.root / "maps"
    names = [f.name for f in capture.frames]
    for n in list(opts.holdout) + list(opts.frames or []):
        if n not in names:
            raise FaceLightError(f"no frame named {n!r} (the capture has {', '.join(names)})",
                                 str(capture.root / "capture.json"))
    fit_names = [n for n in (opts.frames or names) if n not in set(opts.holdout)]
    if not fit_names:
        raise FaceLightError("no frame left to fit (every frame is held out)")
    frame_names = fit_names + [n for n in opts.holdout if n not in fit_names]
    frames = [capture.frame(n) for n in frame_names]
    fit_mask = np.array([n in fit_names for n in frame_names])
    cams = capture.cameras
    views = [rf.View.from_camera(c) for c in cams]
    mesh = load_obj(capture.path(capture.mesh))
    rc = RayCaster(mesh)
    plan = []
    ls, model = plan_lights(capture, lights, opts, frame_names, plan, mesh)
    plan.append({"decision": "frames", "reason": f"fit {len(fit_names)}, held out {len(frame_names) - len(fit_names)}",
                 "fit": fit_names, "holdout": [n for n in frame_names if n not in fit_names]})
    if opts.sss:
        plan.append({"decision": "subsurface scattering on",
                     "reason": "texture-space sum-of-Gaussians diffusion of each frame's irradiance"})
    else:
        plan.append({"decision": "subsurface scattering off", "reason": "switched off (--no-sss)"})
    clock.add("load", clock.elapsed())
    photos = Photos(capture, frames, opts.image_cache_bytes)
    twin_photos, twin_cols = load_twin_photos(capture, frames, fit_mask, opts.image_cache_bytes) if opts.noise_twin \
        else (None, None)
    if twin_photos is not None:
        plan.append({"decision": "held-out frames scored against the noise twin too",
                     "reason": "the capture's photos rendered again with another seed (ground_truth.noise_twin): "
                               "|photo - twin|^2 / 2 is the photos' own noise power, taken out of the re-render "
                               "errors (holdout_*_denoised); sampled at the final level only",
                     "frames": [frames[f].name for f in twin_cols]})
    t = time.perf_counter()
    fresnel = ft.FresnelGrid(mesh.vertices, views, ls, model, cells=opts.fresnel_cells,
                             per_light_gain=opts.fresnel_per_light)
    clock.add("fresnel_grid", time.perf_counter() - t)
    plan.append({"decision": "Fresnel terms on a coarse lattice",
                 "reason": f"t and g vary smoothly over the face: {opts.fresnel_cells + 1}^3 lattice nodes per view "
                           f"and light group, interpolated trilinearly",
                 "evaluations": int(fresnel.t.size)})
    kernel = ft.specular_kernel_for(model.lobe)
    plan.append({"decision": f"specular expansion: {kernel} kernel",
                 "reason": "one compiled pass over the (observation, light) pairs with the light above the horizon "
                           "and not shadowed, summed into each light class's own frames (numba)"
                 if kernel == "compiled" else
                 "numba is not installed here (or the lobe has no compiled form): array passes over every "
                 "(observation, light) pair",
                 "saving": "the unlit pairs and the (observation x light) temporaries" if kernel == "compiled"
                 else "none"})
    levels = levels_for(opts.resolution, opts.coarse_to_fine)
    plan.append({"decision": "tiles overlapped" if opts.overlap_tiles else "tiles one after the other",
                 "reason": "the next tile's shadow rays, photo samples and terms are made in a worker thread while "
                           "this tile is solved (its solve needs the earlier tiles' values at its border, its "
                           "terms do not): the single-threaded passes of both keep the 2 cores busy; the stage "
                           "times overlap" if opts.overlap_tiles else "FitOptions.overlap_tiles off",
                 "memory": "two tiles' terms at a time" if opts.overlap_tiles else "one tile's terms at a time"})
    if len(levels) > 1:
        plan.append({"decision": f"fewer specular re-expansions at the first level: {opts.start_outer_iterations} at "
                                 f"{levels[0]}^2, not {opts.outer_iterations}",
                     "reason": "finer levels follow and re-expand from its maps (the benchmark's plan check "
                               "measures the maps' change against 4: docs/fit.md)",
                     "saving": f"{opts.outer_iterations - opts.start_outer_iterations} expansions, moment passes and "
                               f"LM solves per tile of the {levels[0]}^2 level"})
        plan.append({"decision": "re-render errors scored at the final level only",
                     "reason": f"the report gives the {levels[-1]}^2 maps' errors; the coarser levels only start it",
                     "saving": "one model evaluation and residual pass per tile of each coarser level"})
    prev = None
    lit_prev = None  # the coarser level's surely-lit (texel, light) pairs (shadow rays near shadows only)
    # the specular pass (appearance.specular) at the first level: the roughness when it is estimated, and the
    # prior on rho_s; the prior needs a chi^2 cost, so noise weights
    prior_on = opts.specular_prior_sigma is not None and opts.noise_weights
    spec_est, spec_prior = None, None
    frame_scale = None
    noise = None
    iterations = []
    level_stats = []
    n_levels = len(levels)
    for li, R in enumerate(levels):
        check_cancel()
        tl = time.perf_counter()
        say(li / n_levels, f"level {R}: bake")
        geom = ts.bake(mesh, R)
        vis = ts.visibility(geom, cams, rc, max_view_angle_deg=opts.max_view_angle_deg)
        t_geo = time.perf_counter() - tl
        n_views = views_per_texel(vis)
        n_obs_level = int(n_views.sum())
        inside = np.ones(geom.n_texels, bool)
        if opts.uv_window is not None:
            u0, v0, u1, v1 = opts.uv_window
            uv = geom.uv()
            inside = (uv[:, 0] >= u0) & (uv[:, 0] <= u1) & (uv[:, 1] >= v0) & (uv[:, 1] <= v1)
        observed = np.flatnonzero((n_views > 0) & inside)
        if observed.size == 0:
            raise FaceLightError("no texel of the mesh is seen by any camera", str(capture.path(capture.mesh)))
        if prev is None:
            normal0 = geom.normal.copy()
            albedo0 = np.full((geom.n_texels, 3), 0.5)
            rhos0 = np.full(geom.n_texels, 0.5)
        else:
            pg, pn, pa, ps = prev
            normal0 = unit(sample_coarser_map(pg, pn, geom))
            bad = ~np.all(np.isfinite(normal0), axis=1) | (np.linalg.norm(normal0, axis=1) < 0.5)
            normal0[bad] = geom.normal[bad]
            albedo0 = sample_coarser_map(pg, pa, geom)
            rhos0 = sample_coarser_map(pg, ps[:, None], geom)[:, 0]
        normal = geom.normal.copy()
        albedo = albedo0.copy()
        rho_s = rhos0.copy()
        solved = np.zeros(geom.n_texels, bool)
        sums = {"view_err": np.zeros((len(cams), len(frames))), "view_ref": np.zeros((len(cams), len(frames))),
                "cell_r": np.zeros((len(cams), len(frames), 3, ERROR_CELLS ** 2)),
                "cell_y": np.zeros((len(cams), len(frames), 3, ERROR_CELLS ** 2)),
                "view_n": np.zeros((len(cams), len(frames)))}
        if twin_photos is not None:
            sums["view_twin"] = np.zeros((len(cams), len(frames)))
            sums["cell_twin"] = np.zeros((len(cams), len(frames), 3, ERROR_CELLS ** 2))
        stats = {"resolution": R, "texels": geom.n_texels, "observed_texels": int(observed.size),
                 "observations": n_obs_level, "shadow_rays": 0, "shadow_skipped_pairs": 0, "shadow_assumed_lit": 0,
                 "pairs": 0,
                 "lit_pairs": 0, "texel_light_pairs": 0, "terms_bytes_max": 0, "seconds": {"bake_visibility": t_geo,
                 "shadows": 0.0, "photos": 0.0, "terms": 0.0, "specular_reexpand": 0.0, "solve": 0.0}}
        level_iters = []
        kappa = None
        # keep this level's surely-lit pairs for the next one (when it may skip rays by them)
        lit_now = (SurelyLit(geom, ls.n_lights) if opts.shadow_reuse and opts.shadow_samples > 0
                   and li + 1 < n_levels else None)
        if opts.sss:
            t = time.perf_counter()
            kappa = sss_ratio(geom, ls, normal0, observed, len(frames))
            stats["seconds"]["sss"] = time.perf_counter() - t
        tiles = [observed[s:s + opts.tile_texels] for s in range(0, observed.size, opts.tile_texels)]
        level_ref = None  # the first tile's data weights scale every tile's smoothness
        iters = opts.iterations if li == 0 else opts.fine_iterations
        rad = lambda d: None if d is None else float(np.radians(d))  # noqa: E731
        # the first-difference weights are given at 256^2: a texel's data weight falls with its
        # area, a pair's difference does not, so the same physical smoothness needs (R / 256)^2
        smooth_scale = (R / COARSEST) ** 2
        sopt = fs.SolverOptions(iterations=iters, normal_prior=opts.normal_prior, smoothness=opts.smoothness,
                                normal_sigma=rad(opts.normal_prior_deg), smoothness_sigma=rad(opts.smoothness_deg),
                                normals_only=opts.alternate,
                                value_smoothness=opts.value_smoothness,
                                albedo_smoothness=opts.albedo_smoothness * smooth_scale,
                                specular_smoothness=opts.specular_smoothness * smooth_scale,
                                **prior_options(spec_prior))
        spec_info = np.zeros(geom.n_texels)  # each texel's rho_s information, pooled (the final level's)

        def prepare(tex):
            """Shadow rays, photo samples, lighting terms and the first specular expansion of a tile
            (run in a worker thread for the next tile while this one is solved)."""
            sec = {}
            t = time.perf_counter()
            shadow, rays = None, (0, 0, 0)
            if opts.shadow_samples > 0:
                pts = ts.LightPoints.points(ls.shadow_targets)
                if ls.kind == "points":
                    pts = ts.LightPoints.from_lights(lights)
                trace = None if lit_prev is None else lit_prev.trace(geom, tex)
                lv = ts.light_visibility(geom, pts, rc, opts.shadow_samples, texels=tex, trace=trace)
                shadow = lv.fraction()
                rays = (lv.stats["rays"], lv.stats["skipped_pairs"], lv.stats["assumed_lit"])
                if lit_now is not None:
                    lit_now.record(tex, lv.lit == lv.samples)
            sec["shadows"] = time.perf_counter() - t
            check_cancel()
            t = time.perf_counter()
            ot, ov, ow = tile_observations(vis, tex, np.ones(len(cams), bool))
            y, valid = sample_photos(photos, cams, geom.position[tex], ot, ov)
            twin = (sample_photos(twin_photos, cams, geom.position[tex], ot, ov)
                    if twin_photos is not None and li == n_levels - 1 else None)
            sec["photos"] = time.perf_counter() - t
            t = time.perf_counter()
            terms = ft.build_terms(geom.position[tex], normal0[tex], ot, ov, views, ls, model, fresnel, shadow,
                                   cancel=check_cancel)
            del shadow
            if kappa is not None:
                terms.M *= kappa[tex][terms.obs_texel][..., None].astype(np.float32)
            hint = geom.tangent[tex].astype(np.float64)
            ft.expand_specular(terms, ls, normal0[tex], hint, model.lobe, cancel=check_cancel)
            sec["terms"] = time.perf_counter() - t
            return terms, ot, ov, ow, y, valid, twin, hint, rays, sec

        spec_sub = None
        if li == 0 and (opts.roughness is None or prior_on):  # a seeded subset of the level's texels
            rng = np.random.default_rng(0)
            spec_sub = np.sort(rng.choice(observed, min(opts.specular_texels, observed.size), replace=False))
        pool = ThreadPoolExecutor(1) if opts.overlap_tiles and (len(tiles) > 1 or spec_sub is not None) else None
        try:
            first = tiles[0] if spec_sub is None else spec_sub
            nxt = pool.submit(prepare, first) if pool else None
            if noise is None:  # while the first tile (or the specular subset) is prepared
                t = time.perf_counter()
                noise = frame_noise(photos, cams, opts.noise_weights, check_cancel)
                stats["seconds"]["photo_noise"] = time.perf_counter() - t
            if spec_sub is not None:
                t = time.perf_counter()
                say(li / n_levels, f"level {R}: specular pass on {spec_sub.size} texels")
                packed = nxt.result() if pool else prepare(spec_sub)
                # the subset's own frame scale; the tiles keep the first tile's (the weights as before)
                spec_est, spec_prior = specular_pass(packed, normal0[spec_sub], opts, sopt, ls, fit_mask, noise,
                                                      frame_scales(packed[4], packed[5]), prior_on, check_cancel,
                                                      say)
                del packed
                # every tile from here on (prepare reads `model`) uses the roughness found
                model = replace(model, lobe=rf.make_lobe(opts.lobe, spec_est.roughness))
                sopt = replace(sopt, **prior_options(spec_prior))
                stats["seconds"]["specular_pass"] = time.perf_counter() - t
                nxt = pool.submit(prepare, tiles[0]) if pool else None
            for k, tex in enumerate(tiles):
                check_cancel()
                frac0 = (li + k / len(tiles)) / n_levels
                say(frac0, f"level {R}: tile {k + 1}/{len(tiles)}")
                terms, ot, ov, ow, y, valid, twin, hint, rays, sec = nxt.result() if pool else prepare(tex)
                if pool and k + 1 < len(tiles):
                    nxt = pool.submit(prepare, tiles[k + 1])
                for name, v in sec.items():
                    stats["seconds"][name] += v
                stats["shadow_rays"] += rays[0]
                stats["shadow_skipped_pairs"] += rays[1]
                stats["shadow_assumed_lit"] += rays[2]
                t = time.perf_counter()
                stats["pairs"] += terms.stats["pairs"]
                stats["lit_pairs"] += terms.stats["lit_pairs"]
                stats["texel_light_pairs"] += terms.stats["texel_light_pairs"]
                stats["terms_bytes_max"] = max(stats["terms_bytes_max"], terms.nbytes())
                if frame_scale is None:
                    frame_scale = frame_scales(y, valid)
                base_w, noise_abs = weigh(terms, y, valid, ow, ov, noise, frame_scale, fit_mask)
                stats["seconds"]["terms"] += time.perf_counter() - t
                t = time.perf_counter()
                # texels whose fit frames carry any light and any observation
                sig = reduce_any(terms, (np.abs(terms.M).sum(axis=(2, 3)) * (terms.w > 0)).sum(axis=1) > 0)
                state = fs.SolverState(np.zeros((len(tex), 2)), albedo0[tex].copy(), rhos0[tex].copy(), [])
                nb = tile_neighbours(geom, tex)
                bi, bj = tile_boundary(geom, tex, solved)  # earlier tiles of this level: no seam between tiles
                bnd = (bi, np.concatenate([albedo[bj], rho_s[bj, None]], axis=1))
                prior = normal0[tex].copy()
                outer = (opts.fine_outer_iterations if li else
                         opts.start_outer_iterations if n_levels > 1 else opts.outer_iterations)
                re0 = stats["seconds"]["specular_reexpand"]
                fi = np.flatnonzero(fit_mask)
                tf = fit_view(terms, fi)  # the solver sees the fit frames only (held-out ones are only scored)
                Z = None
                for oi_ in range(outer):
                    if oi_:
                        ts_ = time.perf_counter()
                        n_now = fs.normal_of(terms, state.ab)[0]
                        ft.expand_specular(terms, ls, n_now, hint, model.lobe, cancel=check_cancel)
                        state.ab = np.zeros((len(tex), 2))
                        tf = fit_view(terms, fi)
                        if opts.robust > 0:
                            tf.w = robust_weights(tf, state, base_w[:, fi], noise_abs[:, fi], opts.robust)
                        stats["seconds"]["specular_reexpand"] += time.perf_counter() - ts_
                    Z = fs.data_moments(tf)
                    # the rho_s prior where this tile's texels and their neighbourhood are blind
                    sopt_lm, sopt_t = tile_prior(sopt, spec_prior, fs.rho_s_information(tf, state, sopt, prior, Z),
                                                  fs.specular_information(Z, state.ab), nb, level_ref)
                    if opts.alternate:
                        fs.solve_albedo(tf, state, sopt_t, neighbours=nb, moments=Z, reference=level_ref, boundary=bnd)
                    smooth = (fs.neighbour_mean(fs.normal_of(terms, state.ab)[0], nb)
                              if opts.smoothness > 0 or opts.smoothness_deg is not None else None)
                    vt = neighbour_values_mean(np.concatenate([state.albedo, state.rho_s[:, None]], 1), nb) \
                        if opts.value_smoothness > 0 else None
                    prog = (lambda f, m, a=frac0, b=1.0 / (n_levels * len(tiles)), o=oi_, no=outer:
                            say(a + b * (o + f) / no, f"level {R}: {m}"))
                    fs.solve_texels(tf, state, sopt_lm, prior=prior, smooth_target=smooth, value_target=vt,
                                    cancel=check_cancel, progress=prog, label=f"{R}/{oi_}", moments=Z)
                fs.solve_albedo(tf, state, sopt_t, neighbours=nb, moments=Z, reference=level_ref, boundary=bnd)
                level_ref = state.reference if level_ref is None else level_ref
                if li == n_levels - 1:  # the confidence map: the final level's rho_s information, pooled
                    info = fs.rho_s_information(tf, state, sopt, prior, Z)
                    spec_info[tex] = fsp.pooled_precision(info, nb, pair_weight(state.specular_information, sopt,
                                                                                 level_ref))
                # the solve's own time: the re-expansions inside the loop are their own stage
                stats["seconds"]["solve"] += time.perf_counter() - t - (stats["seconds"]["specular_reexpand"] - re0)
                level_iters.append(state.history)
                normal[tex], albedo[tex], rho_s[tex] = fs.normal_of(terms, state.ab)[0], state.albedo, state.rho_s
                enough = np.add.reduceat((terms.w.sum(axis=1) > 0).astype(np.int64), terms.texel_start[:-1]) >= opts.min_views
                solved[tex] = enough & sig
                if li == n_levels - 1:  # the report scores the final level only
                    accumulate_errors(terms, state, valid, sums, error_cell(geom, tex), twin, twin_cols)
                stats["spec_pairs"] = stats.get("spec_pairs", 0) + int(terms.stats.get("spec_pairs", 0))
        finally:
            if pool is not None:  # a cancelled or failed tile: the next one's preparation stops too
                pool.shutdown(wait=True, cancel_futures=True)
        # unobserved or unlit texels: the mesh normal and the nearest solved texel's albedo
        normal = np.where(solved[:, None], normal, geom.normal)
        albedo = fill_nearest(geom, albedo, solved)
        rho_s = fill_nearest(geom, rho_s, solved)
        prev = (geom, normal, albedo, rho_s)
        lit_prev = lit_now
        stats["solved_texels"] = int(solved.sum())
        stats["regularized_texels"] = int(observed.size - solved.sum())
        stats["seconds"]["total"] = time.perf_counter() - tl
        level_stats.append(stats)
        iterations.append(merge_history(level_iters))
        clock.add(f"level {R}", stats["seconds"]["total"], **{k: round(v, 4) for k, v in stats["seconds"].items()})
    if noise is not None:
        plan.append({"decision": "frames weighted by their photos' noise",
                     "reason": "weights 1 / (relative noise x frame scale)^2, Cauchy IRLS at "
                               f"{opts.robust} sigma" if opts.robust > 0 else "weights 1 / noise^2",
                     "relative_noise": {fr.name: round(float(np.median(noise[:, f])), 4)
                                        for f, fr in enumerate(frames)}})
    check_cancel()
    spec_doc, confidence = specular_report(opts, spec_est, spec_prior, prior_on, spec_info, solved, plan,
                                            levels[0])
    report = fit_report(opts, model, plan, clock, level_stats, iterations, sums, cams, frame_names, fit_mask)
    report["model_params"]["roughness"] = spec_doc["roughness"]["value"]
    report.update(spec_doc)
    t = time.perf_counter()
    maps = write_maps(out_dir, geom, normal, albedo, rho_s, solved, report, clock, t, confidence)
    return FitResult(out_dir, report, maps)
