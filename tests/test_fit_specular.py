"""fit_specular's pure parts: the 1-D roughness search and its uncertainty, the rho_s prior's
mean, confidence and fallback rules (the fit-level tests are in test_fit.py, issue 12)."""

from __future__ import annotations

import numpy as np
import pytest

from facelight_addon.appearance import specular as fsp
from facelight_addon.base.errors import FaceLightError


@pytest.mark.parametrize("r_true, sigma", [(0.37, 0.01), (0.62, 0.002), (0.21, 0.02)])
def test_search_finds_the_minimum_and_the_curvature_of_a_chi2_profile(r_true, sigma):
    """A chi^2 profile ((r - r0) / sigma)^2 + c (plus a cubic term that makes it asymmetric): the
    search lands within its tolerance of r0 and the curvature gives sigma back (sqrt(2 / c''))."""
    calls = []

    def profile(r):
        calls.append(r)
        d = (r - r_true) / sigma
        return d * d + 0.02 * d ** 3 * sigma + 1234.5

    best, cands, curv = fsp.search_roughness(profile)
    assert abs(best - r_true) <= fsp.ROUGHNESS_XTOL
    assert np.sqrt(2.0 / curv) == pytest.approx(sigma, rel=0.05)
    assert len(cands) == len(set(calls)) <= 25  # cached: no candidate evaluated twice
    assert all(fsp.ROUGHNESS_RANGE[0] <= c["roughness"] <= fsp.ROUGHNESS_RANGE[1] for c in cands)


def test_search_at_a_bound_stays_in_the_range():
    best, cands, curv = fsp.search_roughness(lambda r: (r - 0.05) ** 2)
    assert best == pytest.approx(fsp.ROUGHNESS_RANGE[0], abs=fsp.ROUGHNESS_XTOL)
    assert min(c["roughness"] for c in cands) >= fsp.ROUGHNESS_RANGE[0]
    with pytest.raises(FaceLightError, match="roughness_range"):
        fsp.search_roughness(lambda r: r, bounds=(0.5, 0.2))
    with pytest.raises(FaceLightError, match="not finite"):
        fsp.search_roughness(lambda r: np.nan)


def test_prior_mean_confidence_and_fallbacks():
    rng = np.random.default_rng(0)
    w = 1.0 / fsp.SPECULAR_PRIOR_SIGMA ** 2
    rho = np.r_[rng.normal(0.9, 0.05, 500), rng.choice([0.0, 4.0], 500)]  # half well observed, half at bounds
    info = np.r_[np.full(500, 20 * w), np.full(500, 0.01 * w)]
    p = fsp.specular_prior(rho, info)
    assert p.mean == pytest.approx(0.9, abs=0.01) and p.well_observed == 500 and p.weight == pytest.approx(w)
    c = p.confidence(info)
    assert np.all((c >= 0) & (c <= 1)) and c[:500].min() > 0.95 and c[500:].max() < 0.01
    assert p.confidence(np.array([w]))[0] == pytest.approx(0.5)  # the threshold: data and prior weigh alike
    # too few well observed: the information-weighted mean; no information at all: the start value
    few = fsp.specular_prior(np.r_[np.full(50, 1.2), np.full(50, 0.2)], np.r_[np.full(50, 0.9 * w), np.full(50, 0.1 * w)])
    assert few.well_observed == 0 and few.mean == pytest.approx((0.9 * 1.2 + 0.1 * 0.2) / 1.0)
    none = fsp.specular_prior(np.full(10, 3.0), np.zeros(10), fallback=0.5)
    assert none.mean == 0.5 and "start value" in none.source
    with pytest.raises(FaceLightError, match="specular_prior_sigma"):
        fsp.specular_prior(rho, info, sigma=0.0)
