"""One global scale of the subsurface scattering profile, searched at the first level
(`--sss-scale estimate`, and `auto`, the default, when frames are held out).

FaceLight's diffusion profile (d'Eon and Luebke's, optics.sss) is fixed, and real subjects'
skin scatters further or less far. So the fit searches one factor s on the profile's distances
(variances times s^2) on the specular pass's seeded subset of texels, after the roughness: each
candidate scatters the level's irradiance maps with the scaled profile, puts the ratio into the
subset's diffuse terms and solves the subset on the fit frames as the tiles do (LM on albedo,
rho_s and normals, then again with the specular re-expanded about the normals found and the
candidate's robust weights). s = 0 (no scattering) is a candidate.

- **Scored on the held-out frames**: the robust (Cauchy, `robust` noise sigmas) cost of the
  residuals of the frames the solve did not see. On photos of the fit's own model at scales 0.5
  and 2 it finds 0.5 and 2.0; scored on the fit frames (all there is when none is held out) it
  finds 0.37 and 2.0, as a fit-frame cost rewards freedom that absorbs a model error. So `auto`
  searches only when frames are held out, and keeps 1 otherwise.
- **The re-expansion matters**: with the specular linearized only about the mesh normals, the
  normals' error outweighed the scattering and the same photos gave 0 and 1.46.
- **Leaving the measured profile needs evidence**: the best candidate replaces s = 1 only when its
  per-texel score beats s = 1's by more than EVIDENCE_SIGMAS standard errors of the paired
  per-texel differences (a one-sided z-test over the subset's texels). On the principled-sss
  capture (Cycles random-walk SSS) the best is 1 itself, the scores of 0.5 ... 2 within 0.07 %.

Candidates: 1, 1/2 and 2, walking outwards on the log grid 1/4 ... 4 while the best is at the
end (a quarter to four times the measured profile's lengths; skin's mean free paths differ
between people by less than that), then two steps of successive parabolic interpolation in log s
through the three best, and 0: 5-7 evaluations, ~10 s at 256^2 on the principled-sss capture.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from ...optics.sss import SKIN
from .. import solver as fs
from .. import terms as ft
from .texel_maps import sss_ratio
from .weights import fit_view, frame_scales, rerender, robust_weights, weigh

#: the log grid of profile scales searched (0, no scattering, is tried too)
SCALE_GRID = (0.25, 0.5, 1.0, 2.0, 4.0)
#: steps of successive parabolic interpolation in log s about the best grid point
PARABOLA_STEPS = 2
#: standard errors of the paired per-texel score differences by which a scale must beat the
#: measured profile's (scale 1) to replace it (one-sided, about 2 sigma)
EVIDENCE_SIGMAS = 2.0
#: specular expansions of each candidate's solve (the first about the starting normals)
SOLVE_EXPANSIONS = 2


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
    scored_on: str | None = None  # searched: "held-out frames", or "fit frames" (none held out)
    best_scale: float | None = None  # the lowest-scoring candidate, whether or not it was taken
    z: float | None = None  # its paired per-texel score difference against scale 1, in standard errors
    taken: bool = False  # it passed the evidence test (else the measured profile was kept)
    why: str = ""  # a fixed scale: why this one

    def to_dict(self) -> dict:
        return {"value": self.value, "estimated": self.estimated, "texels": self.texels,
                "candidates": self.candidates, "cost_without_sss": self.cost_without, "cost_best": self.cost_best,
                "scored_on": self.scored_on, "best_scale": self.best_scale,
                "z": None if self.z is None else round(self.z, 3), "evidence_sigmas": EVIDENCE_SIGMAS,
                "taken": self.taken, "why": self.why, "seconds": round(self.seconds, 3)}


def fixed_scale(opts, fit_mask) -> SSSScale | None:
    """The scale the options fix (with the reason), or None: search it."""
    v = opts.sss_scale
    if v is None or v == "estimate":
        return None
    if v == "auto":
        if (~np.asarray(fit_mask, bool)).any():
            return None
        return SSSScale(1.0, False, why="the measured profile (d'Eon and Luebke's): --sss-scale auto searches a "
                                        "scale only when frames are held out to score it on (--holdout)")
    why = ("the measured profile (d'Eon and Luebke's), --sss-scale 1" if float(v) == 1.0 else "--sss-scale")
    return SSSScale(float(v), False, why=why)


def kappa_for(geom, E, scale: float):
    """The SSS ratio of the irradiance maps E at a profile scale (None: no scattering)."""
    return None if scale <= 0 else sss_ratio(geom, E, SKIN.scaled(scale))


def _texel_scores(terms, state, weight, noise_abs, c, T):
    """(T,) each texel's robust score of its observations' residuals: sum over frames of
    weight * 3 c^2 log(1 + q / (3 c^2)), q = sum over colours (r / sigma)^2 (plain chi^2, q, for c = 0)."""
    r = rerender(terms, state)
    r -= terms.y
    q = np.einsum("ofc,ofc->of", r, r, dtype=np.float64) / np.maximum(noise_abs, 1e-300) ** 2
    if c > 0:
        q = 3.0 * c * c * np.log1p(q / (3.0 * c * c))
    return np.bincount(terms.obs_texel, weights=(weight * q).sum(axis=1), minlength=T)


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
    hi = np.flatnonzero(~run.fit_mask)
    ot = terms.obs_texel
    M_plain = np.array(terms.M, copy=True)
    if kappa_now is not None:
        M_plain /= kappa_now[texels][ot][..., None].astype(np.float32)
    base_expansion = (terms.n_e, terms.t1, terms.t2, terms.S0, terms.SG)
    cols = hi if hi.size else fi
    score_w = np.where(packed.valid[:, cols], packed.obs_weight[:, None], 0.0)  # the score divides by sigma^2
    prior = level.normal0[texels]
    sopt_s = replace(sopt, tolerance=0.0, specular_prior_mean=None, specular_prior_weight=0.0)
    T = len(texels)
    cache, per_texel, order = {}, {}, []

    def view(frames, k):
        v = fit_view(terms, frames)
        v.M = M_plain[:, frames] if k is None else M_plain[:, frames] * k[texels][ot][:, frames][..., None].astype(
            np.float32)
        return v

    def solve(k):
        """The subset's maps at the ratio k: LM from the starting normals' expansion with the noise
        weights, then SOLVE_EXPANSIONS - 1 times re-expanded about the normals found, with the
        candidate's robust weights (the tiles' outer iterations)."""
        terms.n_e, terms.t1, terms.t2, terms.S0, terms.SG = base_expansion
        state = fs.SolverState(np.zeros((T, 2)), np.full((T, 3), 0.5), np.full(T, 0.5), [])
        tf = view(fi, k)
        w = base_w[:, fi]
        for o in range(SOLVE_EXPANSIONS):
            if o:
                n_now = fs.normal_of(tf, state.ab)[0]
                ft.expand_specular(terms, run.ls, n_now, packed.hint, run.model.lobe, cancel=check_cancel)
                state.ab = np.zeros((T, 2))
                tf = view(fi, k)
                if opts.robust > 0:
                    w = robust_weights(tf, state, base_w[:, fi], noise_abs[:, fi], opts.robust)
            tf.w = w
            fs.solve_texels(tf, state, sopt_s, prior=prior, moments=fs.data_moments(tf), cancel=check_cancel,
                            label="sss scale")
        return state, (view(hi, k) if hi.size else tf)

    def cost(s):
        key = round(float(s), 9)
        if key in cache:
            return cache[key]
        t = time.perf_counter()
        check_cancel()
        state, scored = solve(kappa_for(level.geom, level.E, s))
        per_texel[key] = _texel_scores(scored, state, score_w, noise_abs[:, cols], opts.robust, T)
        c = float(per_texel[key].sum())
        cache[key] = c
        order.append({"scale": float(s), "cost": c, "seconds": round(time.perf_counter() - t, 3)})
        return c

    # the measured profile first, then its neighbours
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
    d = per_texel[round(best["scale"], 9)] - per_texel[1.0]
    se = float(np.std(d) / np.sqrt(max(T, 1)))
    z = float(d.mean() / se) if se > 0 else 0.0
    taken = best["scale"] != 1.0 and z < -EVIDENCE_SIGMAS
    return SSSScale(best["scale"] if taken else 1.0, True, order, T, c0, best["cost"], time.perf_counter() - t0,
                    "held-out frames" if hi.size else "fit frames", best["scale"], z, taken)
