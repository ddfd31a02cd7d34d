"""Data weights and the rho_s prior of a tile's solve: noise weights, robust reweighting, the prior's
per-texel weights, and the specular pass (roughness and prior) at the first level."""

from __future__ import annotations

from dataclasses import replace
from typing import NamedTuple

import numpy as np

from .. import solver as fs
from .. import specular as fsp


def rerender(terms, state):
    """(O, F, 3) float32: the model's value of every observation and frame at the state."""
    D, S = fs.evaluate(terms, state.ab)
    ti = terms.obs_texel
    D *= state.albedo[ti].astype(np.float32)[:, None, :]
    S *= state.rho_s[ti].astype(np.float32)[:, None, None]
    D += S
    return D


def robust_weights(terms, state, base_w, noise_abs, c):
    """Cauchy IRLS weights: base_w / (1 + (r / (c sigma))^2) per observation and frame, sigma the
    expected noise of the observation (relative photo noise x frame scale)."""
    m = rerender(terms, state)
    m -= terms.y
    r = np.abs(m, out=m).mean(axis=2)
    return base_w / (1.0 + (r / (c * noise_abs)) ** 2)


def frame_scales(y, valid):
    """(F,) each frame's typical photo value: the median over observations of the mean over RGB
    (positive values only; 1 where a frame has none). The noise weights' unit."""
    out = np.ones(y.shape[1])
    for f in range(y.shape[1]):
        vals = y[valid[:, f], f].mean(axis=1)
        vals = vals[vals > 0]
        if vals.size:
            out[f] = float(np.median(vals))
    return out


def weigh(terms, y, valid, ow, ov, noise, frame_scale, fit_mask):
    """Fill the terms' photo values and weights: ow / (relative noise x frame scale)^2 on the fit
    frames' valid samples, 0 elsewhere. Returns (base weights, the expected noise (O, F))."""
    terms.y[...] = np.where(valid[..., None], y, 0.0)
    noise_abs = noise[ov] * frame_scale[None, :]  # (O, F) expected noise of each observation
    base_w = np.where(valid & fit_mask[None, :], ow[:, None] / noise_abs ** 2, 0.0)
    terms.w[...] = base_w
    return base_w, noise_abs


def prior_options(prior):
    """SolverOptions fields of the rho_s prior (appearance.specular.SpecularPrior or None)."""
    if prior is None:
        return {"specular_prior_mean": None, "specular_prior_weight": 0.0}
    return {"specular_prior_mean": prior.mean, "specular_prior_weight": prior.weight}


def pair_weight(information, sopt, reference):
    """The rho_s first-difference weight of solve_albedo (specular_smoothness x the median data
    weight of rho_s, the level's first tile's when given)."""
    med = float(reference[3]) if reference is not None and reference[3] > 0 else 0.0
    if med <= 0:
        pos = information[information > 0]
        med = float(np.median(pos)) if pos.size else 0.0
    return sopt.specular_smoothness * med


def tile_prior(sopt, prior, information, data_weight, neighbours, reference):
    """The solver options of a tile's LM and of its linear solve with the rho_s prior's per-texel
    weights: appearance.specular.SpecularPrior.weights of the `information` (albedo and normal profiled
    out) pooled by the smoothness (pair weight as solve_albedo's: from the data weights
    `data_weight`, A[:, 3, 3], or `reference`). The LM solves rho_s with the normal, so it takes
    them as they are; the linear solve holds the normal fixed, where the data's curvature is
    A[:, 3, 3], so there they are scaled by A[:, 3, 3] / information: the prior weighs against the
    data as in the joint problem (else a texel whose normal took part of the highlight keeps the
    rho_s that normal wants)."""
    if prior is None:
        return sopt, sopt
    pooled = fsp.pooled_precision(information, neighbours, pair_weight(data_weight, sopt, reference))
    w = prior.weights(pooled)
    ratio = np.clip(data_weight / np.maximum(information, 1e-12 * np.maximum(data_weight, 1e-300)), 1.0, 1e6)
    return replace(sopt, specular_prior_weight=w), replace(sopt, specular_prior_weight=w * ratio)


def fit_view(terms, frames):
    """The terms restricted to the given frame indices (the same object when that is all)."""
    if len(frames) == terms.n_frames:
        return terms
    frames = np.asarray(frames)
    if np.array_equal(frames, np.arange(len(frames))):  # fit frames first: views, not copies
        frames = slice(0, len(frames))
    return replace(terms, M=terms.M[:, frames], y=terms.y[:, frames], w=np.ascontiguousarray(terms.w[:, frames]),
                   S0=terms.S0[:, frames], SG=terms.SG[:, frames])


def reduce_any(terms, per_obs_bool):
    return np.add.reduceat(per_obs_bool.astype(np.int64), terms.texel_start[:-1]) > 0


class PreparedTile(NamedTuple):
    """A tile made ready to solve (run.LevelFit.prepare): its terms, observations (texel, view,
    weight), photo samples and their validity, the noise twin's samples, the tangent hints, the
    shadow-ray counts and the seconds of each stage."""
    terms: object
    obs_texel: np.ndarray
    obs_view: np.ndarray
    obs_weight: np.ndarray
    y: np.ndarray
    valid: np.ndarray
    twin: tuple | None
    hint: np.ndarray
    rays: tuple
    seconds: dict


def specular_pass(packed, normal0, opts, sopt, ls, fit_mask, noise, frame_scale, prior_on, check_cancel, say):
    """appearance.specular.estimate_specular on the prepared subset `packed` (a PreparedTile) at the
    coarsest level, on the fit frames only: the roughness (searched, or the fixed one) and the rho_s
    prior (None when off). Returns (RoughnessEstimate, SpecularPrior or None)."""
    terms, ot, ov, ow, y, valid, _, hint, _, _ = packed
    base_w, noise_abs = weigh(terms, y, valid, ow, ov, noise, frame_scale, fit_mask)
    fi = np.flatnonzero(fit_mask)
    tf = fit_view(terms, fi)
    ls_fit = replace(ls, member=ls.member[fi], frame_names=[ls.frame_names[f] for f in fi])
    bw, na = base_w[:, fi], noise_abs[:, fi]
    reweight = (lambda t, st: robust_weights(t, st, bw, na, opts.robust)) if opts.robust > 0 else None
    return fsp.estimate_specular(
        tf, ls_fit, hint, normal0, replace(sopt, **prior_options(None)), lobe_kind=opts.lobe,
        roughness=opts.roughness, bounds=tuple(opts.roughness_range),
        prior_sigma=opts.specular_prior_sigma if prior_on else None, outer=opts.start_outer_iterations,
        reweight=reweight, cancel=check_cancel, say=lambda m: say(0.0, m))
