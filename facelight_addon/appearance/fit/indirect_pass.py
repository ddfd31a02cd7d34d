"""The `full` model's indirect pass (Xu et al. 2022, section 6) at the final level.

Where the paper puts it: after the level's tiles have fitted the normals (with direct light
only), the albedo and rho_s of the texels in the face's concavities are solved again with the
indirect light their fixed samples bring from the current maps, refreshed between solves
(Jacobi over the texels of a pass tile; the pass tiles in turn, each reading the others' latest
maps). Only texels whose hemisphere is closed enough (openness below `indirect_threshold`) shoot
rays: cost and memory follow the concave texels, not the map.

Openness is measured once, at the first level (`FitRun.openness`), and sampled to the finer
ones. The sources (the texels the rays land on) get their direct radiance from the level's own
solved tiles (`SourceRadiance.record`), so the pass needs no extra shadow rays for them.
"""

from __future__ import annotations

import time

import numpy as np

from ...base.progress import Stage, step
from .. import indirect as ind
from .. import solver as fs
from .report import accumulate_errors, error_cell
from .texel_maps import sample_coarser_map, tile_boundary, tile_neighbours
from .weights import fit_view, robust_weights, tile_prior, weigh

#: occlusion rays per texel of the first level that measure its openness
OPENNESS_RAYS = 32


def measure_openness(level) -> tuple:
    """(geometry, openness (N,)) of the level's observed texels (1 elsewhere)."""
    run = level.run
    t = time.perf_counter()
    op = np.ones(level.geom.n_texels)
    op[level.observed] = ind.openness(level.geom, run.rc, level.observed, OPENNESS_RAYS, seed=run.opts.indirect_seed)
    level.stats["seconds"]["openness"] = time.perf_counter() - t
    return level.geom, op


class IndirectPass:
    """The samples, sources and refreshes of one (final) level; `record` after each direct tile,
    `run` after the last one."""

    def __init__(self, level):
        self.level = level
        run, opts, geom = level.run, level.run.opts, level.geom
        t = time.perf_counter()
        g0, op0 = run.openness
        op = op0 if g0 is geom else np.clip(sample_coarser_map(g0, op0[:, None], geom)[:, 0], 0.0, 1.0)
        self.openness = op
        thr = opts.indirect_threshold
        chosen = level.observed if thr >= 1.0 else level.observed[op[level.observed] < thr]
        self.samples = ind.cast_samples(geom, run.mesh, run.rc, chosen, opts.indirect_rays,
                                        seed=opts.indirect_seed + 7919 * level.li)
        self.sampled = np.zeros(geom.n_texels, bool)
        self.sampled[chosen] = True
        self.row_of = np.full(geom.n_texels, -1, np.int64)
        self.row_of[chosen] = np.arange(len(chosen))
        self.sources = ind.SourceRadiance(self.samples, geom.n_texels, len(run.frames))
        self.a_s = None  # the lobe's a_s, in run(): the roughness is known there (a one-level fit finds it later)
        self.e = np.zeros((len(chosen), len(run.frames), 3), np.float32)  # each sampled texel's indirect / pi
        self.cross = np.array([v.analyzer is not None for v in run.views])
        self.stats = {"threshold": float(thr), "rays_per_texel": int(opts.indirect_rays),
                      "texels": int(len(chosen)), "observed_texels": int(level.observed.size),
                      "openness_mean": float(op[level.observed].mean()) if level.observed.size else 1.0,
                      "openness_rays": OPENNESS_RAYS, "refreshes": int(opts.indirect_refreshes),
                      "bounces": int(opts.indirect_bounces), "normals": bool(opts.indirect_normals),
                      **{k: v for k, v in self.samples.stats.items() if k != "seconds"},
                      "samples_bytes": self.samples.nbytes() + self.sources.irr.nbytes + self.e.nbytes,
                      "seconds": {"samples": time.perf_counter() - t, "pass": 0.0}}

    def record(self, tex, terms, normal):
        """A solved direct tile: its sources' radiance per unit albedo."""
        self.sources.record(tex, terms, normal, self.level.run.fresnel.c_view)

    def error_mask(self, tex, terms):
        """(O,) bool: the direct tile's observations whose re-render error the tile scores (the
        sampled texels are scored by the pass, with their indirect light)."""
        return ~self.sampled[tex][terms.obs_texel]

    def _second(self):
        """Each source's own indirect irradiance (the second bounce), or None."""
        if self.level.run.opts.indirect_bounces < 2:
            return None
        out = np.zeros_like(self.sources.irr)
        r = self.row_of[self.samples.sources]
        out[r >= 0] = self.e[r[r >= 0]]
        return out

    def run(self):
        """Every sampled texel's albedo and rho_s again with its indirect light."""
        level = self.level
        run, opts = level.run, level.run.opts
        t0 = time.perf_counter()
        chosen = self.samples.texels
        self.a_s = self.stats["specular_albedo"] = ind.specular_albedo(run.model.lobe, run.model.ior)
        tiles = [chosen[s:s + opts.tile_texels] for s in range(0, chosen.size, opts.tile_texels)]
        for k, tex in enumerate(tiles):
            run.check_cancel()
            run.say((level.li + 0.99) / len(run.levels),
                    step(Stage.INDIRECT, f"level {level.R}: indirect light, tile {k + 1}/{len(tiles)} "
                                         f"({tex.size} texels)", level=level.R, tile=k + 1, tiles=len(tiles),
                         texels=int(tex.size)))
            self._solve(tex)
        self.stats["seconds"]["pass"] = time.perf_counter() - t0
        self.stats["sources_known"] = int(self.sources.known.sum())
        self.stats["sources"] = int(len(self.sources.known))

    def _solve(self, tex):
        level = self.level
        run, opts, geom = level.run, level.run.opts, level.geom
        packed = level.prepare(tex, normals=level.normal[tex])
        for name, v in packed.seconds.items():
            self.stats["seconds"][name] = self.stats["seconds"].get(name, 0.0) + v
        self.stats["shadow_rays"] = self.stats.get("shadow_rays", 0) + int(packed.rays[0])
        terms = packed.terms
        base_w, noise_abs = weigh(terms, packed.y, packed.valid, packed.obs_weight, packed.obs_view, run.noise,
                                  run.frame_scale, run.fit_mask)
        fi = np.flatnonzero(run.fit_mask)
        state = fs.SolverState(np.zeros((len(tex), 2)), level.albedo[tex].copy(), level.rho_s[tex].copy(), [])
        M0, S00 = terms.M.copy(), terms.S0.copy()
        rows = self.row_of[tex]
        nb = tile_neighbours(geom, tex)
        bi, bj = tile_boundary(geom, tex, level.solved)
        kappa = None if level.kappa is None else level.kappa[tex].astype(np.float32)
        n_e = terms.n_e[terms.obs_texel].astype(np.float32)
        prior = level.normal0[tex].copy()
        sopt = level.sopt
        for r in range(max(1, opts.indirect_refreshes)):
            L = self.sources.outgoing(level.albedo, level.rho_s, self.a_s, self._second())
            normal = fs.normal_of(terms, state.ab)[0]
            kd, ks, e = ind.indirect_terms(self.samples, rows, normal, geom.normal[tex], terms, self.cross,
                                           run.fresnel.c_view, run.model.lobe, run.model.ior, L, kappa)
            np.multiply(kd[..., None], n_e[:, None, None, :], out=terms.M)
            terms.M += M0
            np.add(S00, ks, out=terms.S0)
            tf = fit_view(terms, fi)
            if opts.robust > 0:
                tf.w = robust_weights(tf, state, base_w[:, fi], noise_abs[:, fi], opts.robust)
            Z = fs.data_moments(tf)
            sopt_lm, sopt_t = tile_prior(sopt, run.spec_prior, fs.rho_s_information(tf, state, sopt, prior, Z),
                                         fs.specular_information(Z, state.ab), nb, level.level_ref)
            if opts.indirect_normals:
                fs.solve_texels(tf, state, sopt_lm, prior=prior, cancel=run.check_cancel, label=f"indirect/{r}",
                                moments=Z)
            bnd = (bi, np.concatenate([level.albedo[bj], level.rho_s[bj, None]], axis=1))
            fs.solve_albedo(tf, state, sopt_t, neighbours=nb, moments=Z, reference=level.level_ref, boundary=bnd)
            level.albedo[tex], level.rho_s[tex] = state.albedo, state.rho_s
            self.e[rows] = e
        level.normal[tex] = fs.normal_of(terms, state.ab)[0]
        if level.last:
            accumulate_errors(terms, state, packed.valid, level.sums, error_cell(geom, tex), packed.twin,
                              run.twin_cols)
