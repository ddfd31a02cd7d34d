"""The specular's face-wide parameters in the appearance fit: one roughness for the whole face,
estimated in an outer 1-D search, and a Gaussian prior that holds rho_s where no camera sees a
highlight.

Why a prior. A texel's rho_s is measured only where the highlight of some light reaches some
camera; elsewhere its Gauss-Newton curvature (its *information*, 1 / variance in the chi^2 units
of the noise-weighted cost; here with the albedo and the normal profiled out,
appearance.solver.rho_s_information) is near zero, and an unregularised solve runs it to 0 or to
`specular_max` on photo noise and model error. So such texels get rho_s ~ N(mu, sigma^2):

- sigma = SPECULAR_PRIOR_SIGMA = 0.3 in rho_s units (rho_s = 1: a plain dielectric of the fit's
  IOR). Reason: skin's specular intensity differs between face regions (oilier T-zone, drier
  cheeks, lips) by tens of per cent of a dielectric's (the synthetic head's map,
  synth/maps.py, spans 0.6-1.3 over the skin): a prior narrower than that would flatten real
  regional differences, a wider one would let the noise through where the data are blind.
- Where it acts: the smooth linear solve ties each texel's rho_s to its 4-neighbours, so a texel
  with little information of its own is still determined when its neighbourhood sees highlights.
  `pooled_precision` gives each texel the precision its data and the smoothness bring it
  (Gaussian belief propagation); the prior's weight is 1 / sigma^2 where that is zero and fades
  linearly to 0 where it reaches 1 / sigma^2 (SpecularPrior.weights). A prior on every texel would
  add up over a weakly observed region and pull its mean as hard as its data push (on the sample
  capture: specular error 10 -> 30 %).
- "Well observed": pooled information >= 1 / sigma^2, i.e. the standard error of rho_s is at
  most sigma (confidence >= 0.5); in the seed subset, whose texels are not neighbours, the
  texel's own information.
- mu: the median of rho_s over the well-observed texels of a seeded subset of the coarsest level
  (robust to the few texels where a highlight is mis-modelled); with fewer than MIN_WELL_OBSERVED
  of them, the information-weighted mean of the subset's rho_s.
- Confidence: P / (P + 1 / sigma^2), P the pooled information, in [0, 1]: the data's share of
  each texel's posterior precision (specular_confidence.exr).

Why a search for the roughness. The lobe's width is shared by every texel while rho_s scales each
texel's lobe on its own, so the roughness is a global parameter seen through the shape of the
highlights: profile it. For each candidate r the specular is expanded with alpha = r^2 at the
prior's normals and each texel's (rho_d, rho_s, normal) re-solved (LM, the normal prior on, the
rho_s prior off, the seed fit's robust weights held fixed), expanded again at the new normals and
solved again; the profiled cost is the sum of the texels' optimal costs. Golden-section /
Brent (scipy.optimize) over ROUGHNESS_RANGE after a coarse grid; the uncertainty from the
profile's curvature, sigma_r = sqrt(2 / c'') (a chi^2 profile: Delta chi^2 = 1 at 1 sigma).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
from scipy import optimize

from ..base.errors import FaceLightError
from ..base.progress import Stage, Step
from ..optics import reflectance as rf
from . import solver as fs
from . import terms as ft

__all__ = ["SPECULAR_PRIOR_SIGMA", "ROUGHNESS_RANGE", "ROUGHNESS_START", "SpecularPrior", "RoughnessEstimate",
           "specular_prior", "pooled_precision", "seed_fit", "search_roughness", "estimate_specular"]

#: the prior's standard deviation on rho_s (rho_s units; the module docstring gives the reason)
SPECULAR_PRIOR_SIGMA = 0.3
#: the physical range of the search (Blender-style roughness, GGX alpha = r^2: 0.04 .. 0.64): wider
#: than skin's lobes (physics.md: roughness ~0.3, as alpha r ~ 0.55; the synthetic head's 0.45) on
#: both sides, so a value at a bound says the data want a lobe skin does not have
ROUGHNESS_RANGE = (0.2, 0.8)
#: the seed fit's roughness (the previous fixed default; only the seed fit and the start use it)
ROUGHNESS_START = 0.45
#: the search stops when the bracket is this narrow (roughness units)
ROUGHNESS_XTOL = 0.005
#: the half-width of the second difference that gives the curvature (roughness units)
CURVATURE_STEP = 0.03
#: grid points over the range before the bracketed search (its step 0.15 brackets one minimum)
GRID_POINTS = 5
#: specular expansions per profile evaluation: the specular is linear about the normal it was
#: expanded at, so a second expansion at the LM's normals gives each candidate the cost of its own
#: normals (the fit's tile loop re-expands for the same reason)
PROFILE_EXPANSIONS = 2
#: belief-propagation sweeps of `pooled_precision`: information reaches 16 texels away (1/16 of a
#: 256^2 map; the smoothness' reach in a blind region, where it is a membrane between its borders)
POOL_SWEEPS = 16
#: fewer well-observed texels than this: no median worth the name; the prior sits at the start
#: value and the search uses every texel of the subset (the median's standard error is then
#: ~1.25 sigma / sqrt(100) = 0.04)
MIN_WELL_OBSERVED = 100


@dataclass
class SpecularPrior:
    """rho_s ~ N(mean, sigma^2) per texel; measured on `texels` texels of the subset, `well_observed`
    of them with information >= 1 / sigma^2."""

    mean: float
    sigma: float
    texels: int
    well_observed: int
    source: str

    @property
    def weight(self) -> float:
        """1 / sigma^2: the prior's information, in the data cost's chi^2 units."""
        return 1.0 / (self.sigma * self.sigma)

    def confidence(self, information) -> np.ndarray:
        """information / (information + 1 / sigma^2): 0 where only the prior speaks, -> 1 where the
        data alone decide (0.5: both weigh the same)."""
        info = np.maximum(np.nan_to_num(np.asarray(information, np.float64), nan=0.0), 0.0)
        return info / (info + self.weight)

    def weights(self, pooled) -> np.ndarray:
        """Per texel, the prior's weight given the texel's pooled precision (`pooled_precision`):
        1 / sigma^2 where the texel and its neighbourhood are blind, falling linearly to 0 where
        they hold 1 / sigma^2 between them (well observed: there the smooth solve's own answer
        stands; a prior on every texel would add up over a weakly observed region and pull its mean
        as hard as the data push, however many texels share them)."""
        P = np.maximum(np.nan_to_num(np.asarray(pooled, np.float64), nan=0.0), 0.0)
        return self.weight * np.clip(1.0 - P / self.weight, 0.0, 1.0)

    def to_dict(self) -> dict:
        return {"mean": round(self.mean, 5), "sigma": self.sigma, "weight": round(self.weight, 4),
                "well_observed_threshold": "information >= 1 / sigma^2 (the data's standard error <= sigma)",
                "subset_texels": self.texels, "subset_well_observed": self.well_observed, "source": self.source}


def specular_prior(rho_s, information, sigma: float = SPECULAR_PRIOR_SIGMA, fallback: float = 0.5) -> SpecularPrior:
    """The prior from a subset's solved rho_s and information (T,): mean = the median of the
    well-observed texels' rho_s (information >= 1 / sigma^2); when fewer than MIN_WELL_OBSERVED
    are, the information-weighted mean of every texel's (the maximum-likelihood common value), and
    `fallback` (the fit's start value) when even their summed information is below 1 / sigma^2."""
    if not (np.isfinite(sigma) and sigma > 0):
        raise FaceLightError(f"specular_prior_sigma must be a positive number of rho_s units (got {sigma})")
    rho_s = np.asarray(rho_s, np.float64)
    info = np.nan_to_num(np.asarray(information, np.float64), nan=0.0)
    well = (info >= 1.0 / sigma ** 2) & np.isfinite(rho_s)
    n = int(well.sum())
    if n >= MIN_WELL_OBSERVED:
        return SpecularPrior(float(np.median(rho_s[well])), float(sigma), int(rho_s.size), n,
                             "median of the well-observed texels of the subset")
    ok = np.isfinite(rho_s) & (info > 0)
    total = float(info[ok].sum())
    if total >= 1.0 / sigma ** 2:  # together the texels see rho_s at least as well as one well-observed texel
        return SpecularPrior(float(np.sum(info[ok] * rho_s[ok]) / total), float(sigma), int(rho_s.size), n,
                             f"only {n} well-observed texels (< {MIN_WELL_OBSERVED}): the information-weighted "
                             f"mean of the subset's rho_s")
    return SpecularPrior(float(fallback), float(sigma), int(rho_s.size), n,
                         f"only {n} well-observed texels (< {MIN_WELL_OBSERVED}) and little specular information "
                         f"in all: the start value")


@dataclass
class RoughnessEstimate:
    """The roughness the fit uses, and how it was found (`estimated` False: fixed by the user)."""

    roughness: float
    estimated: bool
    sigma: float | None = None  # from the profiled chi^2's curvature: the photos' noise alone
    sigma_model: float | None = None  # the same scaled by sqrt(chi^2 / dof): residuals taken as noise
    chi2_per_dof: float | None = None
    bounds: tuple = ROUGHNESS_RANGE
    at_bound: bool = False
    texels: int = 0
    residuals: int = 0
    candidates: list = field(default_factory=list)  # {"roughness", "cost", "seconds"} in evaluation order
    seconds: dict = field(default_factory=dict)
    curvature_step: float | None = None

    def to_dict(self) -> dict:
        r = lambda x, k=5: None if x is None else round(float(x), k)  # noqa: E731
        return {"value": r(self.roughness), "estimated": self.estimated, "sigma": r(self.sigma, 6),
                "sigma_model": r(self.sigma_model, 6), "chi2_per_dof": r(self.chi2_per_dof, 4),
                "range": list(self.bounds), "at_bound": self.at_bound, "texels": self.texels,
                "residuals": self.residuals, "curvature_step": self.curvature_step,
                "candidates": [{"roughness": r(c["roughness"], 6), "cost": float(c["cost"]),
                                "seconds": round(c["seconds"], 3)} for c in self.candidates],
                "evaluations": len(self.candidates),
                "seconds": {k: round(v, 3) for k, v in self.seconds.items()}}


def pooled_precision(information, neighbours, pair_weight: float, sweeps: int = POOL_SWEEPS) -> np.ndarray:
    """Each texel's precision of rho_s under its own data (`information` (T,)) and the first-
    difference smoothness of weight `pair_weight` to its 4-neighbours (`neighbours` (T, 4) local
    indices, -1: none): Gaussian belief propagation's precision messages on the texel graph,
    m_j->i = w a / (w + a), a = j's precision without i's message (exact on a chain; on the grid
    close, the system being diagonally dominant). `sweeps` sweeps: information travels one texel
    per sweep. The texels whose neighbourhood sees the specular get what the smooth solve will
    give them; a blind region keeps its own (near zero) precision."""
    I = np.maximum(np.nan_to_num(np.asarray(information, np.float64), nan=0.0), 0.0)
    if neighbours is None or not pair_weight > 0 or len(I) < 2:
        return I
    nb = np.asarray(neighbours, np.int64)
    ok = nb >= 0
    j = np.maximum(nb, 0)
    back = np.argmax(nb[j] == np.arange(len(I))[:, None, None], axis=2)  # i's slot in j's list
    ok &= np.take_along_axis(nb[j], back[..., None], axis=2)[..., 0] == np.arange(len(I))[:, None]
    m = np.zeros(nb.shape)
    w = float(pair_weight)
    for _ in range(int(sweeps)):
        a = (I + m.sum(axis=1))[j] - np.take_along_axis(m[j], back[..., None], axis=2)[..., 0]
        m = np.where(ok, w * a / (w + np.maximum(a, 0.0)), 0.0)
    return I + m.sum(axis=1)


def seed_fit(terms: ft.Terms, lightset: ft.LightSet, hint, lobe, sopt: fs.SolverOptions, prior, outer: int,
             start=(0.5, 0.5), reweight=None, cancel=None) -> fs.SolverState:
    """The tile loop's solve on a subset, without the smoothness (its texels are not neighbours):
    LM, then the specular re-expanded at the new normals (`reweight(terms, state)` -> new weights
    between outer iterations: the robust weights), then the bounded linear solve; each texel's
    rho_s information (appearance.solver.rho_s_information: albedo and normal profiled out) is left in
    `state.specular_information`. The terms must be expanded at the starting normals with `lobe`
    already."""
    T = len(hint)
    state = fs.SolverState(np.zeros((T, 2)), np.full((T, 3), float(start[0])), np.full(T, float(start[1])), [])
    Z = None
    for oi in range(max(1, int(outer))):
        if oi:
            ft.expand_specular(terms, lightset, fs.normal_of(terms, state.ab)[0], hint, lobe, cancel=cancel)
            state.ab = np.zeros((T, 2))
            if reweight is not None:
                terms.w = reweight(terms, state)
        Z = fs.data_moments(terms)
        fs.solve_texels(terms, state, sopt, prior=prior, moments=Z, cancel=cancel, label="specular seed")
    fs.solve_albedo(terms, state, sopt, moments=Z)
    state.specular_information = fs.rho_s_information(terms, state, sopt, prior, Z)
    return state


def _residual_count(terms: ft.Terms) -> int:
    return int(np.count_nonzero(terms.w > 0)) * 3 - 6 * (len(terms.texel_start) - 1)


def search_roughness(profile, bounds=ROUGHNESS_RANGE, xtol: float = ROUGHNESS_XTOL, grid: int = GRID_POINTS,
                     step: float = CURVATURE_STEP) -> tuple[float, list, float | None]:
    """Minimise `profile(r)` -> cost over r in `bounds`: `grid` evenly spaced candidates, then
    Brent's method in the bracket about the best of them (a bounded golden-section search when the
    best is at a bound). Returns (r*, the candidates in evaluation order {roughness, cost, seconds},
    the curvature c'' of the cost at r* from a second difference of half-width `step`, None when
    not positive). Costs are cached by r (Brent re-evaluates its bracket)."""

    lo, hi = float(bounds[0]), float(bounds[1])
    if not (0 < lo < hi):
        raise FaceLightError(f"roughness_range must be two increasing positive values (got {bounds})")
    cache, order = {}, []

    def f(r):
        r = float(np.clip(r, lo, hi))
        key = round(r, 9)
        if key not in cache:
            t = time.perf_counter()
            c = float(profile(r))
            if not np.isfinite(c):
                raise FaceLightError(f"roughness search: the profiled cost at r = {r:.4f} is not finite")
            cache[key] = c
            order.append({"roughness": r, "cost": c, "seconds": time.perf_counter() - t})
        return cache[key]

    xs = np.linspace(lo, hi, max(int(grid), 3))
    cs = [f(x) for x in xs]
    k = int(np.argmin(cs))
    if 0 < k < len(xs) - 1:
        optimize.minimize_scalar(f, bracket=(xs[k - 1], xs[k], xs[k + 1]), method="brent",
                                 options={"xtol": xtol / max(xs[k], 1e-9), "maxiter": 40})
    else:
        a, b = (xs[0], xs[1]) if k == 0 else (xs[-2], xs[-1])
        optimize.minimize_scalar(f, bounds=(a, b), method="bounded", options={"xatol": xtol, "maxiter": 40})
    best = min(order, key=lambda c: c["cost"])["roughness"]  # the cache holds every evaluation
    h = min(step, 0.5 * (hi - lo))
    if best - h < lo:  # one-sided second difference at a bound
        pts = (best, best + h, best + 2 * h)
    elif best + h > hi:
        pts = (best - 2 * h, best - h, best)
    else:
        pts = (best - h, best, best + h)
    c0, c1, c2 = (f(p) for p in pts)
    curv = (c0 - 2 * c1 + c2) / (h * h)
    return best, order, (curv if curv > 0 else None)


def _profile_evaluator(terms, lightset, normal, hint, lobe_kind, sopt, prior, start: fs.SolverState, cancel,
                       outer: int = PROFILE_EXPANSIONS):
    """profile(r) for search_roughness: from the seed's normals and values, `outer` rounds of
    (expand the specular with alpha = r^2 at the current normals, LM); the cost is the last LM's
    (data + normal prior). Keeps the best candidate's state and moments."""
    best = {"cost": np.inf}

    def profile(r):
        lobe = rf.make_lobe(lobe_kind, r)
        T = len(hint)
        n = normal
        state = fs.SolverState(np.zeros((T, 2)), start.albedo.copy(), start.rho_s.copy(), [])
        for _ in range(max(1, int(outer))):
            ft.expand_specular(terms, lightset, n, hint, lobe, cancel=cancel)
            state.ab = np.zeros((T, 2))
            Z = fs.data_moments(terms)
            fs.solve_texels(terms, state, sopt, prior=prior, moments=Z, cancel=cancel, label=f"roughness {r:.4f}")
            n = fs.normal_of(terms, state.ab)[0]
        cost = state.history[-1]["cost"]
        if cost < best["cost"]:
            best.update(cost=cost, roughness=r, state=state, moments=Z)
        return cost

    return profile, best


def estimate_specular(terms: ft.Terms, lightset: ft.LightSet, hint, prior_normal, sopt: fs.SolverOptions, *,
                      lobe_kind: str = "ggx", roughness: float | None = None, start_roughness: float = ROUGHNESS_START,
                      bounds=ROUGHNESS_RANGE, xtol: float = ROUGHNESS_XTOL, prior_sigma: float | None = SPECULAR_PRIOR_SIGMA,
                      outer: int = 2, start=(0.5, 0.5), reweight=None, cancel=None, say=None):
    """The fit's specular pass on a subset of texels (terms of the fit frames only, weighted, expanded
    at `prior_normal` with the lobe of `roughness` or, when it is None, of `start_roughness`):

    1. the seed fit (`seed_fit`) at that roughness: normals, rho_s and each texel's information;
    2. with `roughness` None: the search (`search_roughness`) on the texels the seed finds well
       observed (all of them when fewer than MIN_WELL_OBSERVED are), each candidate solved from
       `prior_normal` with the seed's robust weights held fixed (one cost function of r);
    3. the prior (`specular_prior`, `prior_sigma` None: none) from rho_s and the information at the
       roughness found.

    Returns (RoughnessEstimate, SpecularPrior or None)."""
    say = say or (lambda m: None)
    t0 = time.perf_counter()
    r0 = float(start_roughness if roughness is None else roughness)
    seed = seed_fit(terms, lightset, hint, rf.make_lobe(lobe_kind, r0), sopt, prior_normal, outer, start,
                    reweight, cancel)
    seconds = {"seed_fit": time.perf_counter() - t0}
    rho_s, info = seed.rho_s, seed.specular_information
    if roughness is not None:
        est = RoughnessEstimate(float(roughness), False, texels=len(hint), seconds=seconds)
    else:
        t = time.perf_counter()
        thr = 1.0 / prior_sigma ** 2 if prior_sigma else 0.0
        keep = np.flatnonzero(info >= thr) if thr > 0 else np.arange(len(hint))
        if keep.size < MIN_WELL_OBSERVED:
            keep = np.arange(len(hint))
        sub = ft.select_texels(terms, keep)
        # every candidate starts from the prior's normals, not the seed's: those absorb the seed
        # roughness' error (truth 0.3 from a 0.45 seed: 0.35 from them, 0.30 from the mesh normal)
        n_start = prior_normal[keep]
        start_state = fs.SolverState(np.zeros((keep.size, 2)), seed.albedo[keep], seed.rho_s[keep], [])
        sopt_s = replace(sopt, tolerance=0.0, specular_prior_mean=None, specular_prior_weight=0.0)
        profile, best = _profile_evaluator(sub, lightset, n_start, hint[keep], lobe_kind, sopt_s, prior_normal[keep],
                                           start_state, cancel)
        say(Step(f"roughness search on {keep.size} texels over {bounds[0]:.2f}..{bounds[1]:.2f}", Stage.SPECULAR_PASS,
                 texels=int(keep.size), low=float(bounds[0]), high=float(bounds[1])))
        r_best, cands, curv = search_roughness(profile, bounds, xtol)
        seconds["search"] = time.perf_counter() - t
        dof = max(_residual_count(sub), 1)
        chi2 = best["cost"] / dof
        sig = float(np.sqrt(2.0 / curv)) if curv else None
        est = RoughnessEstimate(float(best["roughness"]), True, sig, None if sig is None else sig * np.sqrt(max(chi2, 1.0)),
                                float(chi2), tuple(bounds), bool(min(r_best - bounds[0], bounds[1] - r_best) < xtol),
                                int(keep.size), int(dof), cands, seconds, CURVATURE_STEP)
        # rho_s and its information at the roughness found, for the prior (the subset's other texels
        # keep the seed's: they are poorly observed at any roughness)
        st = best["state"]
        fs.solve_albedo(sub, st, sopt_s, moments=best["moments"])
        rho_s, info = rho_s.copy(), info.copy()
        rho_s[keep] = st.rho_s
        info[keep] = fs.rho_s_information(sub, st, sopt_s, prior_normal[keep], best["moments"])
    prior = None
    if prior_sigma is not None:
        prior = specular_prior(rho_s, info, prior_sigma, fallback=start[1])
    seconds["total"] = time.perf_counter() - t0
    est.seconds = seconds
    return est, prior
