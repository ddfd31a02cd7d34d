"""One global scale of the subsurface scattering profile, searched at the first level
(`--sss-scale estimate`; the default keeps the measured profile, scale 1: below).

FaceLight's diffusion profile (d'Eon and Luebke's, optics.sss) is fixed, and real subjects'
skin scatters further or less far: measured on a Cycles random-walk capture, the fit's SSS at
the fixed profile did no better than no SSS (issue 15). So the fit searches one factor s on the
profile's distances (variances times s^2) on the specular pass's seeded subset of texels, after
the roughness: each candidate scatters the level's irradiance maps with the scaled profile, puts
the ratio into the subset's diffuse terms and solves the subset (LM on albedo, rho_s and normals,
the robust weights of the first solve held fixed so that the cost is one function of s); the
cost is the chi^2 of the fit frames. s = 0 (no scattering) is a candidate: when it wins, the fit
runs without SSS and says so.

Candidates: 1, 1/2 and 2, walking outwards on the log grid 1/4 ... 4 while the best is at the
end (a quarter to four times the measured profile's lengths; skin's mean free paths differ
between people by less than that), then two steps of successive parabolic interpolation in log s
through the three best, and 0: about 6 evaluations, ~9 s at 256² on the principled-sss capture
(Brent's method to 2 % took 17 and 34 s).

Why it is not the default: the profiled cost is flat and not smooth near its minimum (on the
principled-sss capture 1.0 and 0.97 differ by 5e-5 of the chi^2, the 0.93 candidate scored
worse than both), and on photos made by the fit's own model at scales 0.5 and 2 it found 0.25
and 1.0 (Brent: 0.25 and 1.29): the fit's SSS ratio is taken from the unshadowed irradiance at
the starting normals, which varies on the profile's scale only at horizons and chart borders, so
the data say little about s; the robust weights of the first candidate (s = 1) favour it; without
them no scattering scored best on photos made with it. A scale the fit measures this poorly is
not one to change the maps by unasked.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from ...optics.sss import SKIN
from .. import solver as fs
from .. import terms as ft
from .texel_maps import sss_ratio
from .weights import fit_view, frame_scales, robust_weights, weigh

#: the log grid of profile scales searched (0, no scattering, is tried too)
SCALE_GRID = (0.25, 0.5, 1.0, 2.0, 4.0)
#: steps of successive parabolic interpolation in log s about the best grid point
PARABOLA_STEPS = 2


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

    # the measured profile first (its robust weights hold for every candidate), then its neighbours
    # on the log grid, walking outwards while the best is at the end; then successive parabolic
    # interpolation in log s through the three best, and no scattering
    grid = list(SCALE_GRID)
    k = grid.index(1.0)
    for j in (k, k - 1, k + 1):
        cost(grid[j])
    while True:
        done = [j for j in range(len(grid)) if round(grid[j], 9) in cache]
        b = min(done, key=lambda j: cache[round(grid[j], 9)])
        nxt = b - 1 if b == min(done) else b + 1 if b == max(done) else None
        if nxt is None or not 0 <= nxt < len(grid):
            break
        cost(grid[nxt])
    if 0 < b < len(grid) - 1:
        for _ in range(PARABOLA_STEPS):
            pts = sorted(((np.log(c["scale"]), c["cost"]) for c in order if c["scale"] > 0), key=lambda p: p[1])[:3]
            (x0, y0), (x1, y1), (x2, y2) = sorted(pts)
            den = (x0 - x1) * (x0 - x2) * (x1 - x2)
            a2 = (x2 * (y1 - y0) + x1 * (y0 - y2) + x0 * (y2 - y1)) / den if den else 0.0
            if not a2 > 0:
                break
            a1 = (x2 ** 2 * (y0 - y1) + x1 ** 2 * (y2 - y0) + x0 ** 2 * (y1 - y2)) / den
            v = float(np.exp(np.clip(-a1 / (2 * a2), np.log(grid[b - 1]), np.log(grid[b + 1]))))
            if min(abs(np.log(v) - np.log(c["scale"])) for c in order if c["scale"] > 0) < 0.01:
                break
            cost(v)
    c0 = cost(0.0)
    best = min(order, key=lambda c: c["cost"])
    value = best["scale"] if best["cost"] < c0 else 0.0
    return SSSScale(value, True, order, T, c0, best["cost"], time.perf_counter() - t0)
