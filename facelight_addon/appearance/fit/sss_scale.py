"""One global scale of the subsurface scattering profile, searched at the first level.

FaceLight's diffusion profile (d'Eon and Luebke's, optics.sss) is fixed, and real subjects'
skin scatters further or less far: measured on a Cycles random-walk capture, the fit's SSS at
the fixed profile did no better than no SSS (issue 15). So the fit searches one factor s on the
profile's distances (variances times s^2) on the specular pass's seeded subset of texels, after
the roughness: each candidate scatters the level's irradiance maps with the scaled profile, puts
the ratio into the subset's diffuse terms and solves the subset (LM on albedo, rho_s and normals,
the robust weights of the first solve held fixed so that the cost is one function of s); the
cost is the chi^2 of the fit frames. s = 0 (no scattering) is a candidate: when it wins, the fit
runs without SSS and says so.

Candidates: 0, then a log grid 1/4 ... 4 (a quarter to four times the measured profile's
lengths; skin's mean free paths differ between people by less than that), then Brent's method on
log s in the bracket about the best grid point, to 2 % of s.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
from scipy import optimize

from ...optics.sss import SKIN
from .. import solver as fs
from .. import terms as ft
from .texel_maps import sss_ratio
from .weights import fit_view, frame_scales, robust_weights, weigh

#: the log grid of profile scales searched (0, no scattering, is tried too)
SCALE_GRID = (0.25, 0.5, 1.0, 2.0, 4.0)
#: Brent's tolerance on log(scale)
LOG_XTOL = 0.02


@dataclass
class SSSScale:
    """The profile scale the fit used: `value` (0: no scattering), whether it was searched, the
    candidates {scale, cost, seconds} in evaluation order, and the cost of s = 0 against the best."""

    value: float
    estimated: bool
    candidates: list = field(default_factory=list)
    texels: int = 0
    cost_without: float | None = None
    cost_best: float | None = None
    seconds: float = 0.0

    def to_dict(self) -> dict:
        return {"value": self.value, "estimated": self.estimated, "texels": self.texels,
                "candidates": self.candidates, "cost_without_sss": self.cost_without, "cost_best": self.cost_best,
                "seconds": round(self.seconds, 3)}


def kappa_for(geom, E, scale: float):
    """The SSS ratio of the irradiance maps E at a profile scale (None: no scattering)."""
    return None if scale <= 0 else sss_ratio(geom, E, SKIN.scaled(scale))


def search_sss_scale(level, packed, texels, kappa_now, opts, sopt, check_cancel) -> SSSScale:
    """The search on the prepared subset `packed` (its diffuse terms hold `kappa_now`, the
    ratio at the texels of the first scale tried, or None) of the level's `texels`."""
    t0 = time.perf_counter()
    run = level.run
    terms = packed.terms
    ft.expand_specular(terms, run.ls, level.normal0[texels], packed.hint, run.model.lobe, cancel=check_cancel)
    base_w, noise_abs = weigh(terms, packed.y, packed.valid, packed.obs_weight, packed.obs_view, run.noise,
                              frame_scales(packed.y, packed.valid), run.fit_mask)
    fi = np.flatnonzero(run.fit_mask)
    tf = fit_view(terms, fi)
    ot = terms.obs_texel
    M_plain = np.array(tf.M, copy=True)
    if kappa_now is not None:
        M_plain /= kappa_now[texels][ot][:, fi][..., None].astype(np.float32)
    prior = level.normal0[texels]
    sopt_s = replace(sopt, tolerance=0.0, specular_prior_mean=None, specular_prior_weight=0.0)
    T = len(texels)
    fixed_w = {}
    cache, order = {}, []

    def cost(s):
        key = round(float(s), 9)
        if key in cache:
            return cache[key]
        t = time.perf_counter()
        check_cancel()
        k = kappa_for(level.geom, level.E, s)
        tf.M = M_plain if k is None else M_plain * k[texels][ot][:, fi][..., None].astype(np.float32)
        state = fs.SolverState(np.zeros((T, 2)), np.full((T, 3), 0.5), np.full(T, 0.5), [])
        tf.w = fixed_w.get("w", base_w[:, fi])
        Z = fs.data_moments(tf)
        fs.solve_texels(tf, state, sopt_s, prior=prior, moments=Z, cancel=check_cancel, label=f"sss scale {s:.3f}")
        if "w" not in fixed_w and opts.robust > 0:  # the first solve's robust weights, for every candidate
            fixed_w["w"] = robust_weights(tf, state, base_w[:, fi], noise_abs[:, fi], opts.robust)
            tf.w = fixed_w["w"]
            state = fs.SolverState(np.zeros((T, 2)), np.full((T, 3), 0.5), np.full(T, 0.5), [])
            Z = fs.data_moments(tf)
            fs.solve_texels(tf, state, sopt_s, prior=prior, moments=Z, cancel=check_cancel, label=f"sss scale {s:.3f}")
        c = float(state.history[-1]["cost"])
        cache[key] = c
        order.append({"scale": float(s), "cost": c, "seconds": round(time.perf_counter() - t, 3)})
        return c

    cost(1.0)  # the measured profile first: its robust weights hold for every candidate
    grid = list(SCALE_GRID)
    costs = [cost(s) for s in grid]
    c0 = cost(0.0)
    k = int(np.argmin(costs))
    if 0 < k < len(grid) - 1:
        f = lambda x: cost(float(np.exp(x)))  # noqa: E731
        optimize.minimize_scalar(f, bracket=(np.log(grid[k - 1]), np.log(grid[k]), np.log(grid[k + 1])),
                                 method="brent", options={"xtol": LOG_XTOL, "maxiter": 20})
    best = min(order, key=lambda c: c["cost"])
    value = best["scale"] if best["cost"] < c0 else 0.0
    return SSSScale(value, True, order, T, c0, best["cost"], time.perf_counter() - t0)
