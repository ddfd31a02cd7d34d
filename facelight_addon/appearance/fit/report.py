"""fit.json's figures: stage times, re-render errors per view, frame and UV cell, the specular report."""

from __future__ import annotations

import time
from dataclasses import asdict

import numpy as np
from scipy import sparse

from ...base.process import peak_rss_bytes
from .. import specular as fsp
from .plan import level_work_decisions, roughness_decision, specular_prior_decision
from .weights import rerender


class StageClock:
    def __init__(self):
        self.t0 = time.perf_counter()
        self.stages = []

    def add(self, name, seconds, **extra):
        self.stages.append({"name": name, "seconds": round(float(seconds), 4), **extra})

    def elapsed(self):
        return time.perf_counter() - self.t0


def peak_bytes() -> int:
    return peak_rss_bytes()


def specular_report(opts, est, prior, prior_on, information, solved, plan, R0):
    """fit.json's `roughness` and `specular_prior` and their plan decisions, and the confidence
    map's values (N,): P / (P + 1 / sigma^2) on the solved texels, 0 elsewhere, P = `information`,
    each texel's rho_s information (albedo and normal profiled out) pooled over its neighbourhood
    by the smoothness (appearance.specular.pooled_precision)."""
    if est is None:  # roughness fixed and no prior: no specular pass ran
        est = fsp.RoughnessEstimate(float(opts.roughness), False)
    roughness_decision(plan, est, R0)
    sigma = prior.sigma if prior is not None else (opts.specular_prior_sigma or fsp.SPECULAR_PRIOR_SIGMA)
    w = 1.0 / sigma ** 2
    info = np.maximum(np.nan_to_num(information, nan=0.0), 0.0)
    confidence = np.where(solved, info / (info + w), 0.0)
    n_solved = int(solved.sum())
    fallback = int(np.count_nonzero(solved & (confidence < 0.5)))
    share = fallback / max(n_solved, 1)
    doc = {"sigma": sigma, "weight": round(w, 4), "applied": prior is not None,
           "fallback_texels": fallback, "solved_texels": n_solved, "fallback_share": round(share, 5),
           "confidence": "P / (P + 1 / sigma^2), P = the texel's rho_s information (albedo and normal profiled "
                         "out) pooled over its neighbourhood by the smoothness (specular_confidence.exr; < 0.5: "
                         "the prior holds it)"}
    if prior is not None:
        doc.update(prior.to_dict())
        doc.update({"fallback_texels": fallback, "fallback_share": round(share, 5)})
    specular_prior_decision(plan, opts, prior, sigma, share)
    return {"roughness": est.to_dict(), "specular_prior": doc}, confidence


ERROR_CELLS = 32  # the UV map is cut into 32 x 32 cells for the lighting-scale re-render error


def error_cell(geom, texels):
    """The UV cell (0 .. ERROR_CELLS^2 - 1) of each texel of the tile."""
    k = max(geom.resolution // ERROR_CELLS, 1)
    r = np.minimum(geom.rows[texels].astype(np.int64) // k, ERROR_CELLS - 1)
    c = np.minimum(geom.cols[texels].astype(np.int64) // k, ERROR_CELLS - 1)
    return r * ERROR_CELLS + c


def accumulate_errors(terms, state, valid, sums, cell, twin=None, twin_cols=None):
    """Per view and frame: the squared re-render residuals and photo values (per observation), and
    per UV cell the summed residuals and values (`cell`: the tile texels' cells). The cell sums
    give the lighting-scale error: photo noise, independent per pixel, averages out over the
    ~64 texels of a cell, a wrong light model's low-frequency shading error does not.
    `twin` (y, valid) of the frames `twin_cols`: the same sums of photo - twin, whose halved
    squares are the photos' own noise (facelight_addon.synth's docstring)."""

    res = rerender(terms, state)
    res -= terms.y
    res *= valid[..., None]  # (O, F, 3) float32
    yv = terms.y * valid[..., None]
    V, F = sums["view_err"].shape
    nc = ERROR_CELLS ** 2
    O = terms.n_obs
    # sums over observations as products with one-hot (observation -> view, view x cell) matrices
    # (float64 accumulation)
    ones = np.ones(O)
    by_view = sparse.csr_matrix((ones, (terms.obs_view, np.arange(O))), shape=(V, O))
    by_cell = sparse.csr_matrix((ones, (terms.obs_view * nc + cell[terms.obs_texel], np.arange(O))), shape=(V * nc, O))
    sq = lambda a: np.einsum("ofc,ofc->of", a, a, dtype=np.float64)  # noqa: E731
    sums["view_err"] += by_view @ sq(res)
    sums["view_ref"] += by_view @ sq(yv)
    sums["view_n"] += by_view @ valid.astype(np.float64)
    for name, x in (("cell_r", res), ("cell_y", yv)):
        acc = by_cell @ x.reshape(O, F * 3).astype(np.float64)  # (V nc, F 3)
        sums[name] += acc.reshape(V, nc, F, 3).transpose(0, 2, 3, 1)
    if twin is not None:
        y2, valid2 = twin
        Ft = len(twin_cols)
        d = (terms.y[:, twin_cols] - y2) * (valid[:, twin_cols] & valid2)[..., None]
        sums["view_twin"][:, twin_cols] += by_view @ sq(d)
        acc = by_cell @ d.reshape(O, Ft * 3).astype(np.float64)
        sums["cell_twin"][:, twin_cols] += acc.reshape(V, nc, Ft, 3).transpose(0, 2, 3, 1)


def merge_history(tile_histories):
    """Per (outer iteration, LM iteration) of a level: the cost summed over tiles, the mean share
    of accepted steps and the solver seconds summed over tiles."""
    keys, acc = [], {}
    for h in tile_histories:
        for e in h:
            k = (e["level"], e["iteration"])
            if k not in acc:
                keys.append(k)
                acc[k] = {"level": e["level"], "iteration": e["iteration"], "cost": 0.0, "accepted": [], "seconds": 0.0}
            acc[k]["cost"] += e["cost"]
            acc[k]["accepted"].append(e["accepted"])
            acc[k]["seconds"] += e["seconds"]
    out = []
    for k in keys:
        e = acc[k]
        out.append({**e, "accepted": float(np.mean(e["accepted"])), "seconds": round(e["seconds"], 4)})
    return out


def _rel(err, ref):
    return float(np.sqrt(err / ref)) if ref > 0 else None


def _denoised(err, noise, ref):
    """The relative RMS error with the photos' noise power taken out (0 where the estimate of that
    power exceeds the error: the model is within the noise's own sampling error of exact)."""
    return float(np.sqrt(max(err - noise, 0.0) / ref)) if ref > 0 else None


def _twin_report(sums, fit_mask, ce, cr):
    """fit.json's noise-twin figures of the held-out frames, overall and per view ({} and [] without
    a twin): the photos' relative noise and the re-render errors without it, per texel and per UV
    cell (`ce`, `cr`: fit_report's squared cell sums of residuals and photo values, (V, F))."""
    if "view_twin" not in sums:
        return {}, []
    e, r, h = sums["view_err"], sums["view_ref"], ~fit_mask
    n = sums["view_twin"] / 2  # E|P - Q|^2 / 2 = the photos' noise power
    cn = (sums["cell_twin"] ** 2).sum(axis=(2, 3)) / 2

    def figures(v):
        return {"holdout_twin_noise": _rel(n[v, h].sum(), r[v, h].sum()),
                "holdout_rel_rmse_denoised": _denoised(e[v, h].sum(), n[v, h].sum(), r[v, h].sum()),
                "holdout_cell_twin_noise": _rel(cn[v, h].sum(), cr[v, h].sum()),
                "holdout_cell_rel_rmse_denoised": _denoised(ce[v, h].sum(), cn[v, h].sum(), cr[v, h].sum())}

    return figures(slice(None)), [figures(v) for v in range(e.shape[0])]


def fit_report(opts, model, plan, clock, level_stats, iterations, sums, cams, frame_names, fit_mask):
    last = level_stats[-1]
    e, r = sums["view_err"], sums["view_ref"]
    ce = (sums["cell_r"] ** 2).sum(axis=(2, 3))  # (V, F): the cells' summed residuals, squared
    cr = (sums["cell_y"] ** 2).sum(axis=(2, 3))
    views = {}
    for v, cam in enumerate(cams):
        views[cam.name] = {"fit_rel_rmse": _rel(e[v, fit_mask].sum(), r[v, fit_mask].sum()),
                           "holdout_rel_rmse": _rel(e[v, ~fit_mask].sum(), r[v, ~fit_mask].sum()),
                           "fit_cell_rel_rmse": _rel(ce[v, fit_mask].sum(), cr[v, fit_mask].sum()),
                           "holdout_cell_rel_rmse": _rel(ce[v, ~fit_mask].sum(), cr[v, ~fit_mask].sum()),
                           "cross_polarized": cam.polarizer_angle_deg is not None}
    twin, twin_views = _twin_report(sums, fit_mask, ce, cr)
    for v, extra in enumerate(twin_views):
        views[cams[v].name].update(extra)
    frames = {n: {"rel_rmse": _rel(e[:, f].sum(), r[:, f].sum()), "cell_rel_rmse": _rel(ce[:, f].sum(), cr[:, f].sum()),
                  "fit": bool(fit_mask[f])} for f, n in enumerate(frame_names)}
    plan = list(plan)
    level_work_decisions(plan, opts, model, level_stats)
    return {
        "version": 1,
        "model": opts.model,
        "resolution": opts.resolution,
        "levels": [s["resolution"] for s in level_stats],
        "options": {k: v for k, v in asdict(opts).items() if k not in ("image_cache_bytes",)},
        "model_params": {"roughness": opts.roughness, "ior": opts.ior, "lobe": opts.lobe,
                         "polarization": model.polarization},
        "plan": plan,
        "stages": clock.stages,
        "level_stats": level_stats,
        "iterations": [it for lev in iterations for it in lev],
        "views": views,
        "frames": frames,
        "fit_rel_rmse": _rel(e[:, fit_mask].sum(), r[:, fit_mask].sum()),
        "holdout_rel_rmse": _rel(e[:, ~fit_mask].sum(), r[:, ~fit_mask].sum()),
        # the same at the lighting scale: residuals summed over 1/32 x 1/32 cells of the UV map
        "error_cells": ERROR_CELLS,
        "fit_cell_rel_rmse": _rel(ce[:, fit_mask].sum(), cr[:, fit_mask].sum()),
        "holdout_cell_rel_rmse": _rel(ce[:, ~fit_mask].sum(), cr[:, ~fit_mask].sum()),
        **twin,
        "solved_texels": last["solved_texels"],
        "regularized_texels": last["regularized_texels"],
        "peak_memory_bytes": peak_bytes(),
    }
