"""`run_fit`: the stages of one fit. `load_run` reads the capture and plans the run; a `LevelFit`
per resolution level (coarse to fine) bakes the texels, prepares each tile (shadow rays, photo
samples, lighting terms) and solves it; the report and the maps come last."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from ...base.errors import FaceLightError
from ...base.progress import Stage, restep, step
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
from .indirect_pass import IndirectPass, measure_openness
from .maps import write_maps
from .options import COARSEST, FitCancelled, FitOptions, FitResult, levels_for
from .photos import Photos, frame_noise, load_twin_photos, sample_photos, tile_observations, views_per_texel
from .plan import (
    indirect_decision,
    input_decisions,
    noise_decision,
    noise_twin_decision,
    plan_lights,
    sss_scale_decision,
    work_decisions,
)
from .report import ERROR_CELLS, StageClock, accumulate_errors, error_cell, fit_report, merge_history, specular_report
from .sss_scale import SSSScale, fixed_scale, kappa_for, search_sss_scale
from .texel_maps import (
    SurelyLit,
    fill_nearest,
    neighbour_values_mean,
    sample_coarser_map,
    tile_boundary,
    tile_neighbours,
    unshadowed_irradiance,
)
from .weights import (
    PreparedTile,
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


@dataclass
class FitRun:
    """One fit's inputs, shared by its levels, and what each level hands on to the next."""

    opts: FitOptions
    capture: object
    lights: object
    frames: list  # the fit frames, then the held-out ones
    frame_names: list
    fit_mask: np.ndarray  # (F,) bool: fitted (else held out)
    cams: list
    views: list
    mesh: object
    rc: RayCaster
    ls: object  # terms.LightSet
    model: rf.Model  # its lobe takes the roughness the specular pass finds
    photos: Photos
    twin_photos: Photos | None
    twin_cols: np.ndarray | None
    fresnel: object
    levels: list
    plan: list
    clock: StageClock
    say: Callable
    check_cancel: Callable
    # the specular pass (appearance.specular) at the first level: the roughness when it is
    # estimated, and the prior on rho_s; the prior needs a chi^2 cost, so noise weights
    prior_on: bool = False
    # handed on from level to level
    prev: tuple | None = None  # (geom, normal, albedo, rho_s) of the coarser level
    lit_prev: SurelyLit | None = None  # its surely-lit (texel, light) pairs (shadow rays near shadows only)
    spec_est: object = None
    spec_prior: object = None
    frame_scale: np.ndarray | None = None  # the first tile's (every tile's noise weights use it)
    noise: np.ndarray | None = None  # (V, F) relative photo noise
    openness: tuple | None = None  # (geometry, openness) of the first level's texels (the full model)
    indirect_stats: dict | None = None  # the final level's indirect pass (the full model)
    sss_scale: SSSScale | None = None  # the subsurface profile's scale (searched at the first level)
    iterations: list = field(default_factory=list)
    level_stats: list = field(default_factory=list)


def select_frames(capture, opts) -> tuple[list, list]:
    """(fit frame names, every frame name: the fit ones first, then the held-out ones)."""
    names = [f.name for f in capture.frames]
    for n in list(opts.holdout) + list(opts.frames or []):
        if n not in names:
            raise FaceLightError(f"no frame named {n!r} (the capture has {', '.join(names)})",
                                 str(capture.root / "capture.json"))
    fit_names = [n for n in (opts.frames or names) if n not in set(opts.holdout)]
    if not fit_names:
        raise FaceLightError("no frame left to fit (every frame is held out)")
    return fit_names, fit_names + [n for n in opts.holdout if n not in fit_names]


def load_run(capture_path, lights_path, opts, clock, say, check_cancel) -> FitRun:
    """The `load` and `fresnel_grid` stages: the capture, its lights, mesh and photos, the light
    set and model the plan chooses, and the plan's decisions made before the first level."""
    capture = load_capture(capture_path)
    lights_path = Path(lights_path) if lights_path is not None else capture.root / "lights.json"
    lights = load_lights(lights_path)
    fit_names, frame_names = select_frames(capture, opts)
    frames = [capture.frame(n) for n in frame_names]
    fit_mask = np.array([n in fit_names for n in frame_names])
    cams = capture.cameras
    views = [rf.View.from_camera(c) for c in cams]
    mesh = load_obj(capture.path(capture.mesh))
    rc = RayCaster(mesh)
    plan = []
    ls, model = plan_lights(capture, lights, opts, frame_names, plan, mesh)
    input_decisions(plan, opts, frame_names, fit_names)
    clock.add(Stage.LOAD, clock.elapsed())
    photos = Photos(capture, frames, opts.image_cache_bytes)
    twin_photos, twin_cols = load_twin_photos(capture, frames, fit_mask, opts.image_cache_bytes) if opts.noise_twin \
        else (None, None)
    if twin_photos is not None:
        noise_twin_decision(plan, [frames[f].name for f in twin_cols])
    t = time.perf_counter()
    fresnel = ft.FresnelGrid(mesh.vertices, views, ls, model, cells=opts.fresnel_cells,
                             per_light_gain=opts.fresnel_per_light)
    clock.add(Stage.FRESNEL_GRID, time.perf_counter() - t)
    levels = levels_for(opts.resolution, opts.coarse_to_fine)
    work_decisions(plan, opts, fresnel, ft.specular_kernel_for(model.lobe), levels)
    return FitRun(opts, capture, lights, frames, frame_names, fit_mask, cams, views, mesh, rc, ls, model, photos,
                  twin_photos, twin_cols, fresnel, levels, plan, clock, say, check_cancel,
                  prior_on=opts.specular_prior_sigma is not None and opts.noise_weights)


class LevelFit:
    """One resolution level: its texels baked and seen, the maps it starts from (the coarser
    level's, or flat), then tile by tile the solve; `finish` hands its maps on."""

    def __init__(self, run: FitRun, li: int):
        self.run, self.li = run, li
        self.R = R = run.levels[li]
        self.last = li == len(run.levels) - 1
        opts, cams = run.opts, run.cams
        self.t0 = time.perf_counter()
        run.say(li / len(run.levels), step(Stage.BAKE_VISIBILITY, f"level {R}: bake", level=R))
        self.geom = geom = ts.bake(run.mesh, R)
        self.vis = ts.visibility(geom, cams, run.rc, max_view_angle_deg=opts.max_view_angle_deg)
        t_geo = time.perf_counter() - self.t0
        n_views = views_per_texel(self.vis)
        inside = np.ones(geom.n_texels, bool)
        if opts.uv_window is not None:
            u0, v0, u1, v1 = opts.uv_window
            uv = geom.uv()
            inside = (uv[:, 0] >= u0) & (uv[:, 0] <= u1) & (uv[:, 1] >= v0) & (uv[:, 1] <= v1)
        self.observed = observed = np.flatnonzero((n_views > 0) & inside)
        if observed.size == 0:
            raise FaceLightError("no texel of the mesh is seen by any camera", str(run.capture.path(run.capture.mesh)))
        self._start_maps()
        self.sums = self._error_sums()
        self.stats = {"resolution": R, "texels": geom.n_texels, "observed_texels": int(observed.size),
                      "observations": int(n_views.sum()), "shadow_rays": 0, "shadow_skipped_pairs": 0,
                      "shadow_assumed_lit": 0, "pairs": 0, "lit_pairs": 0, "texel_light_pairs": 0,
                      "terms_bytes_max": 0, "seconds": {"bake_visibility": t_geo, "shadows": 0.0, "photos": 0.0,
                                                        "terms": 0.0, "specular_reexpand": 0.0, "solve": 0.0}}
        self.level_iters = []
        self.kappa = None
        self.E = None  # the unshadowed irradiance maps the SSS ratio scatters (kept for the scale search)
        # keep this level's surely-lit pairs for the next one (when it may skip rays by them)
        self.lit_now = (SurelyLit(geom, run.ls.n_lights) if opts.shadow_reuse and opts.shadow_samples > 0
                        and not self.last else None)
        if opts.sss:
            t = time.perf_counter()
            self.E = unshadowed_irradiance(geom, run.ls, self.normal0, observed, len(run.frames))
            if run.sss_scale is None:
                run.sss_scale = fixed_scale(opts, run.fit_mask)
            self.kappa = kappa_for(geom, self.E, 1.0 if run.sss_scale is None else run.sss_scale.value)
            if run.sss_scale is not None:
                self.E = None
            self.stats["seconds"]["sss"] = time.perf_counter() - t
        self.tiles = [observed[s:s + opts.tile_texels] for s in range(0, observed.size, opts.tile_texels)]
        self.level_ref = None  # the first tile's data weights scale every tile's smoothness
        self.sopt = self._solver_options()
        self.spec_info = np.zeros(geom.n_texels)  # each texel's rho_s information, pooled (the final level's)
        self.indirect = None
        if opts.model == "full":  # the indirect pass at the final level; the openness once, at the first
            if run.openness is None:
                run.openness = measure_openness(self)
            if self.last:
                self.indirect = IndirectPass(self)

    def _start_maps(self):
        """The maps the level starts from (the coarser level's, sampled at these texels; flat at
        the first level) and the ones it fills."""
        geom, prev = self.geom, self.run.prev
        if prev is None:
            self.normal0 = geom.normal.copy()
            self.albedo0 = np.full((geom.n_texels, 3), 0.5)
            self.rhos0 = np.full(geom.n_texels, 0.5)
        else:
            pg, pn, pa, ps = prev
            normal0 = unit(sample_coarser_map(pg, pn, geom))
            bad = ~np.all(np.isfinite(normal0), axis=1) | (np.linalg.norm(normal0, axis=1) < 0.5)
            normal0[bad] = geom.normal[bad]
            self.normal0 = normal0
            self.albedo0 = sample_coarser_map(pg, pa, geom)
            self.rhos0 = sample_coarser_map(pg, ps[:, None], geom)[:, 0]
        self.normal = geom.normal.copy()
        self.albedo = self.albedo0.copy()
        self.rho_s = self.rhos0.copy()
        self.solved = np.zeros(geom.n_texels, bool)

    def _error_sums(self) -> dict:
        V, F = len(self.run.cams), len(self.run.frames)
        sums = {"view_err": np.zeros((V, F)), "view_ref": np.zeros((V, F)),
                "cell_r": np.zeros((V, F, 3, ERROR_CELLS ** 2)), "cell_y": np.zeros((V, F, 3, ERROR_CELLS ** 2)),
                "view_n": np.zeros((V, F))}
        if self.run.twin_photos is not None:
            sums["view_twin"] = np.zeros((V, F))
            sums["cell_twin"] = np.zeros((V, F, 3, ERROR_CELLS ** 2))
        return sums

    def _solver_options(self) -> fs.SolverOptions:
        opts = self.run.opts
        iters = opts.iterations if self.li == 0 else opts.fine_iterations
        rad = lambda d: None if d is None else float(np.radians(d))  # noqa: E731
        # the first-difference weights are given at 256^2: a texel's data weight falls with its
        # area, a pair's difference does not, so the same physical smoothness needs (R / 256)^2
        smooth_scale = (self.R / COARSEST) ** 2
        return fs.SolverOptions(iterations=iters, normal_prior=opts.normal_prior, smoothness=opts.smoothness,
                                normal_sigma=rad(opts.normal_prior_deg), smoothness_sigma=rad(opts.smoothness_deg),
                                normals_only=opts.alternate,
                                value_smoothness=opts.value_smoothness,
                                albedo_smoothness=opts.albedo_smoothness * smooth_scale,
                                specular_smoothness=opts.specular_smoothness * smooth_scale,
                                **prior_options(self.run.spec_prior))

    def prepare(self, tex, normals=None) -> PreparedTile:
        """Shadow rays, photo samples, lighting terms and the first specular expansion of a tile
        (run in a worker thread for the next tile while this one is solved), about the level's
        starting normals or `normals` (n, 3) (the indirect pass: the fitted ones)."""
        run, opts, geom = self.run, self.run.opts, self.geom
        n0 = self.normal0[tex] if normals is None else normals
        sec = {}
        t = time.perf_counter()
        shadow, rays = None, (0, 0, 0)
        if opts.shadow_samples > 0:
            pts = ts.LightPoints.points(run.ls.shadow_targets)
            if run.ls.kind == "points":
                pts = ts.LightPoints.from_lights(run.lights)
            trace = None if run.lit_prev is None else run.lit_prev.trace(geom, tex)
            lv = ts.light_visibility(geom, pts, run.rc, opts.shadow_samples, texels=tex, trace=trace)
            shadow = lv.fraction()
            rays = (lv.stats["rays"], lv.stats["skipped_pairs"], lv.stats["assumed_lit"])
            if self.lit_now is not None:
                self.lit_now.record(tex, lv.lit == lv.samples)
        sec["shadows"] = time.perf_counter() - t
        run.check_cancel()
        t = time.perf_counter()
        ot, ov, ow = tile_observations(self.vis, tex, np.ones(len(run.cams), bool))
        y, valid = sample_photos(run.photos, run.cams, geom.position[tex], ot, ov)
        twin = (sample_photos(run.twin_photos, run.cams, geom.position[tex], ot, ov)
                if run.twin_photos is not None and self.last else None)
        sec["photos"] = time.perf_counter() - t
        t = time.perf_counter()
        # run.model is read here, at each call: the tiles after the specular pass use its roughness
        terms = ft.build_terms(geom.position[tex], n0, ot, ov, run.views, run.ls, run.model,
                               run.fresnel, shadow, cancel=run.check_cancel)
        del shadow
        if self.kappa is not None:
            terms.M *= self.kappa[tex][terms.obs_texel][..., None].astype(np.float32)
        hint = geom.tangent[tex].astype(np.float64)
        ft.expand_specular(terms, run.ls, n0, hint, run.model.lobe, cancel=run.check_cancel)
        sec["terms"] = time.perf_counter() - t
        return PreparedTile(terms, ot, ov, ow, y, valid, twin, hint, rays, sec)

    def fit_tiles(self):
        """The specular pass (first level) and every tile, the next one prepared while this one
        is solved when tiles overlap."""
        run, opts = self.run, self.run.opts
        n_levels, R, li = len(run.levels), self.R, self.li
        spec_sub = None
        if li == 0 and (opts.roughness is None or run.prior_on or self.E is not None):  # a seeded subset
            rng = np.random.default_rng(0)
            spec_sub = np.sort(rng.choice(self.observed, min(opts.specular_texels, self.observed.size), replace=False))
        tiles = self.tiles
        pool = ThreadPoolExecutor(1) if opts.overlap_tiles and (len(tiles) > 1 or spec_sub is not None) else None
        try:
            first = tiles[0] if spec_sub is None else spec_sub
            nxt = pool.submit(self.prepare, first) if pool else None
            if run.noise is None:  # while the first tile (or the specular subset) is prepared
                t = time.perf_counter()
                run.noise = frame_noise(run.photos, run.cams, opts.noise_weights, run.check_cancel)
                self.stats["seconds"]["photo_noise"] = time.perf_counter() - t
            if spec_sub is not None:
                t = time.perf_counter()
                run.say(li / n_levels, step(Stage.SPECULAR_PASS, f"level {R}: specular pass on {spec_sub.size} texels",
                                            level=R, texels=int(spec_sub.size)))
                packed = nxt.result() if pool else self.prepare(spec_sub)
                self._specular_pass(packed, spec_sub)
                del packed
                self.stats["seconds"]["specular_pass"] = time.perf_counter() - t
                nxt = pool.submit(self.prepare, tiles[0]) if pool else None
            for k, tex in enumerate(tiles):
                run.check_cancel()
                frac0 = (li + k / len(tiles)) / n_levels
                run.say(frac0, step(Stage.TERMS, f"level {R}: tile {k + 1}/{len(tiles)}", level=R, tile=k + 1,
                                    tiles=len(tiles)))
                packed = nxt.result() if pool else self.prepare(tex)
                if pool and k + 1 < len(tiles):
                    nxt = pool.submit(self.prepare, tiles[k + 1])
                self.solve_tile(tex, packed, frac0)
        finally:
            if pool is not None:  # a cancelled or failed tile: the next one's preparation stops too
                pool.shutdown(wait=True, cancel_futures=True)

    def _specular_pass(self, packed, spec_sub):
        """The roughness and the rho_s prior from the specular subset; every tile from here on
        (prepare reads run.model) uses the roughness found."""
        run, opts = self.run, self.run.opts
        # the subset's own frame scale; the tiles keep the first tile's (the weights as before)
        run.spec_est, run.spec_prior = specular_pass(packed, self.normal0[spec_sub], opts, self.sopt, run.ls,
                                                     run.fit_mask, run.noise, frame_scales(packed.y, packed.valid),
                                                     run.prior_on, run.check_cancel, run.say)
        run.model = replace(run.model, lobe=rf.make_lobe(opts.lobe, run.spec_est.roughness))
        self.sopt = replace(self.sopt, **prior_options(run.spec_prior))
        if self.E is not None:  # the subsurface profile's scale, at the roughness found
            run.sss_scale = search_sss_scale(self, packed, spec_sub, self.kappa, opts, self.sopt, run.check_cancel)
            self.kappa = kappa_for(self.geom, self.E, run.sss_scale.value)
            self.E = None

    def _count(self, packed):
        stats, terms = self.stats, packed.terms
        for name, v in packed.seconds.items():
            stats["seconds"][name] += v
        stats["shadow_rays"] += packed.rays[0]
        stats["shadow_skipped_pairs"] += packed.rays[1]
        stats["shadow_assumed_lit"] += packed.rays[2]
        stats["pairs"] += terms.stats["pairs"]
        stats["lit_pairs"] += terms.stats["lit_pairs"]
        stats["texel_light_pairs"] += terms.stats["texel_light_pairs"]
        stats["terms_bytes_max"] = max(stats["terms_bytes_max"], terms.nbytes())

    def solve_tile(self, tex, packed: PreparedTile, frac0: float):
        """Weigh a prepared tile's photos, then solve it: the outer iterations re-expand the
        specular about the current normals, each running the LM solver; a last linear solve for
        albedo and rho_s. Its maps, solved texels and (final level) errors go into the level."""
        run, opts, geom, stats = self.run, self.run.opts, self.geom, self.stats
        n_levels, R, li = len(run.levels), self.R, self.li
        terms, hint = packed.terms, packed.hint
        self._count(packed)
        t = time.perf_counter()
        if run.frame_scale is None:
            run.frame_scale = frame_scales(packed.y, packed.valid)
        base_w, noise_abs = weigh(terms, packed.y, packed.valid, packed.obs_weight, packed.obs_view, run.noise,
                                  run.frame_scale, run.fit_mask)
        stats["seconds"]["terms"] += time.perf_counter() - t
        t = time.perf_counter()
        # texels whose fit frames carry any light and any observation
        sig = reduce_any(terms, (np.abs(terms.M).sum(axis=(2, 3)) * (terms.w > 0)).sum(axis=1) > 0)
        state = fs.SolverState(np.zeros((len(tex), 2)), self.albedo0[tex].copy(), self.rhos0[tex].copy(), [])
        nb = tile_neighbours(geom, tex)
        bi, bj = tile_boundary(geom, tex, self.solved)  # earlier tiles of this level: no seam between tiles
        bnd = (bi, np.concatenate([self.albedo[bj], self.rho_s[bj, None]], axis=1))
        prior = self.normal0[tex].copy()
        outer = (opts.fine_outer_iterations if li else
                 opts.start_outer_iterations if n_levels > 1 else opts.outer_iterations)
        re0 = stats["seconds"]["specular_reexpand"]
        fi = np.flatnonzero(run.fit_mask)
        tf = fit_view(terms, fi)  # the solver sees the fit frames only (held-out ones are only scored)
        Z = None
        sopt = self.sopt
        for oi_ in range(outer):
            if oi_:
                ts_ = time.perf_counter()
                n_now = fs.normal_of(terms, state.ab)[0]
                ft.expand_specular(terms, run.ls, n_now, hint, run.model.lobe, cancel=run.check_cancel)
                state.ab = np.zeros((len(tex), 2))
                tf = fit_view(terms, fi)
                if opts.robust > 0:
                    tf.w = robust_weights(tf, state, base_w[:, fi], noise_abs[:, fi], opts.robust)
                stats["seconds"]["specular_reexpand"] += time.perf_counter() - ts_
            Z = fs.data_moments(tf)
            # the rho_s prior where this tile's texels and their neighbourhood are blind
            sopt_lm, sopt_t = tile_prior(sopt, run.spec_prior, fs.rho_s_information(tf, state, sopt, prior, Z),
                                         fs.specular_information(Z, state.ab), nb, self.level_ref)
            if opts.alternate:
                fs.solve_albedo(tf, state, sopt_t, neighbours=nb, moments=Z, reference=self.level_ref, boundary=bnd)
            smooth = (fs.neighbour_mean(fs.normal_of(terms, state.ab)[0], nb)
                      if opts.smoothness > 0 or opts.smoothness_deg is not None else None)
            vt = neighbour_values_mean(np.concatenate([state.albedo, state.rho_s[:, None]], 1), nb) \
                if opts.value_smoothness > 0 else None
            prog = (lambda f, m, a=frac0, b=1.0 / (n_levels * len(self.tiles)), o=oi_, no=outer:
                    run.say(a + b * (o + f) / no, restep(m, f"level {R}: {m}", level=R, outer=o)))
            fs.solve_texels(tf, state, sopt_lm, prior=prior, smooth_target=smooth, value_target=vt,
                            cancel=run.check_cancel, progress=prog, label=f"{R}/{oi_}", moments=Z)
        fs.solve_albedo(tf, state, sopt_t, neighbours=nb, moments=Z, reference=self.level_ref, boundary=bnd)
        self.level_ref = state.reference if self.level_ref is None else self.level_ref
        if self.last:  # the confidence map: the final level's rho_s information, pooled
            info = fs.rho_s_information(tf, state, sopt, prior, Z)
            self.spec_info[tex] = fsp.pooled_precision(info, nb, pair_weight(state.specular_information, sopt,
                                                                             self.level_ref))
        # the solve's own time: the re-expansions inside the loop are their own stage
        stats["seconds"]["solve"] += time.perf_counter() - t - (stats["seconds"]["specular_reexpand"] - re0)
        self.level_iters.append(state.history)
        self.normal[tex], self.albedo[tex], self.rho_s[tex] = fs.normal_of(terms, state.ab)[0], state.albedo, \
            state.rho_s
        valid, twin = packed.valid, packed.twin
        if self.indirect is not None:  # its sources' radiance; the pass scores its own texels
            self.indirect.record(tex, terms, self.normal[tex])
            keep = self.indirect.error_mask(tex, terms)[:, None]
            valid = valid & keep
            twin = None if twin is None else (twin[0], twin[1] & keep)
        enough = np.add.reduceat((terms.w.sum(axis=1) > 0).astype(np.int64), terms.texel_start[:-1]) >= opts.min_views
        self.solved[tex] = enough & sig
        if self.last:  # the report scores the final level only
            accumulate_errors(terms, state, valid, self.sums, error_cell(geom, tex), twin, run.twin_cols)
        stats["spec_pairs"] = stats.get("spec_pairs", 0) + int(terms.stats.get("spec_pairs", 0))

    def finish(self):
        """Unobserved or unlit texels take the mesh normal and the nearest solved texel's albedo;
        the maps and surely-lit pairs go on to the next level, the stats into the run."""
        run, geom, stats = self.run, self.geom, self.stats
        if self.indirect is not None:
            self.indirect.run()
            stats["indirect"] = self.indirect.stats
            stats["seconds"]["indirect"] = self.indirect.stats["seconds"]["samples"] + \
                self.indirect.stats["seconds"]["pass"]
            run.indirect_stats = self.indirect.stats
        self.normal = np.where(self.solved[:, None], self.normal, geom.normal)
        self.albedo = fill_nearest(geom, self.albedo, self.solved)
        self.rho_s = fill_nearest(geom, self.rho_s, self.solved)
        run.prev = (geom, self.normal, self.albedo, self.rho_s)
        run.lit_prev = self.lit_now
        stats["solved_texels"] = int(self.solved.sum())
        stats["regularized_texels"] = int(self.observed.size - self.solved.sum())
        stats["seconds"]["total"] = time.perf_counter() - self.t0
        run.level_stats.append(stats)
        run.iterations.append(merge_history(self.level_iters))
        run.clock.add(f"level {self.R}", stats["seconds"]["total"],
                      **{k: round(v, 4) for k, v in stats["seconds"].items()})


def run_fit(capture_path, lights_path=None, options: FitOptions | None = None, out_dir=None,
            progress=None, cancel=None) -> FitResult:
    """Fit the maps and write them with fit.json to `out_dir` (default CAPTURE/maps), atomically.
    `progress(fraction, message)`, the message a base.progress.Step; `cancel()` -> True stops the
    fit with FitCancelled."""

    opts = options or FitOptions()
    opts.check()
    clock = StageClock()
    say = progress or (lambda f, m: None)

    def check_cancel():
        if cancel is not None and cancel():
            raise FitCancelled("fit cancelled; the previous maps were kept")

    run = load_run(capture_path, lights_path, opts, clock, say, check_cancel)
    out_dir = Path(out_dir) if out_dir is not None else run.capture.root / "maps"
    level = None
    for li in range(len(run.levels)):
        check_cancel()
        level = LevelFit(run, li)
        level.fit_tiles()
        level.finish()
    if run.noise is not None:
        noise_decision(run.plan, opts, run.noise, run.frames)
    if run.indirect_stats is not None:
        indirect_decision(run.plan, run.indirect_stats)
    if run.sss_scale is not None:
        sss_scale_decision(run.plan, run.sss_scale)
    check_cancel()
    spec_doc, confidence = specular_report(opts, run.spec_est, run.spec_prior, run.prior_on, level.spec_info,
                                           level.solved, run.plan, run.levels[0])
    report = fit_report(opts, run.model, run.plan, clock, run.level_stats, run.iterations, level.sums, run.cams,
                        run.frame_names, run.fit_mask)
    report["model_params"]["roughness"] = spec_doc["roughness"]["value"]
    report.update(spec_doc)
    if run.sss_scale is not None:
        report["sss_scale"] = run.sss_scale.to_dict()
    t = time.perf_counter()
    maps = write_maps(out_dir, level.geom, level.normal, level.albedo, level.rho_s, level.solved, report, clock, t,
                      confidence)
    return FitResult(out_dir, report, maps)
