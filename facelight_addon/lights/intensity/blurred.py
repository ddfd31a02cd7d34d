"""Blurred mirror photos, for calibration (a): each bar's reflection as fine cells of coverage,
blurred by the view's Gaussian and binned to pixels; the bars' radiances and the studio by least
squares on that coverage, the view's blur by a 1-D search, and each pixel's light shared among the
bars in proportion to radiance x blurred coverage."""

from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.ndimage import gaussian_filter
from scipy.optimize import minimize_scalar

from ...geometry.camera import Camera
from ..mirror_sphere import reflected_rays
from ..model import Rectangle
from ..outline import BLUR_MIN_PX, BLUR_TRUNCATE, cell_coverage

#: a view blurred by a Gaussian of b px (lights.outline's estimate) spreads a bar's energy about
#: this many b beyond its reflection: the assignment and the ring reach that much further
BLUR_SPREAD = 3.0


#: a pixel is a candidate of a bar whose blurred coverage of it is above this (the Gaussian's
#: tail beyond ~3.7 sigma, which holds < 0.01 % of the energy, is not looked at)
COVERAGE_FLOOR = 1e-4


#: (a) fits each blurred view's blur within this fraction of the outline stage's estimate; a fit
#: within BLUR_BOUND_MARGIN of the search's width from either end means the estimate was far off
BLUR_SEARCH = 0.5


BLUR_BOUND_MARGIN = 0.02


def fine_coverage(cam: Camera, box, center, radius: float, rects: Sequence[Rectangle], cells: int) -> np.ndarray:
    """(B, cells h, cells w): the share of each cell (`cells` x `cells` per pixel of a sphere box)
    that each rectangle's reflection covers, from the reflected rays at the cells' corners."""
    x0, y0, x1, y1 = box
    hh, ww = y1 - y0, x1 - x0
    m = cells
    stride = m * ww + 1
    gv, gu = np.mgrid[0:m * hh + 1, 0:m * ww + 1].astype(np.float64)
    P, _, R, on = reflected_rays(cam, np.stack([x0 - 0.5 + gu / m, y0 - 0.5 + gv / m], -1).reshape(-1, 2),
                                 center, radius)
    on &= np.isfinite(P).all(axis=1) & np.isfinite(R).all(axis=1)
    P, R = np.where(on[:, None], P, 0.0), np.where(on[:, None], R, 0.0)
    k = (np.arange(m * hh)[:, None] * stride + np.arange(m * ww)[None, :]).ravel()
    corners = np.stack([k, k + 1, k + 1 + stride, k + stride], axis=1)
    return np.stack([cell_coverage(P, R, on, corners, (r.center, r.rotation), r.width, r.height)
                     .reshape(m * hh, m * ww) for r in rects]) if rects else np.zeros((0, m * hh, m * ww))


def blurred_coverage(fine: np.ndarray, valid: np.ndarray, blur_px: float) -> np.ndarray:
    """(B, h, w): `fine_coverage` blurred by the view's Gaussian of `blur_px` (sigma, pixels) and
    binned to pixels: what a bar of unit radiance adds to each pixel of a blurred photo. Optics
    blur before the pixels integrate, so the blur acts on the finer cells (on the pixel grid
    itself a 0.5 px blur left the pair's studio fit 3 % off)."""
    B, mh, mw = fine.shape
    hh, ww = valid.shape
    m = mh // hh
    out = fine
    if blur_px >= BLUR_MIN_PX:
        out = gaussian_filter(fine, (0.0, blur_px * m, blur_px * m), mode="constant", truncate=BLUR_TRUNCATE)
    return np.where(valid[None], out.reshape(B, hh, m, ww, m).mean(axis=(2, 4)), 0.0)


def blurred_radiances(coverage: np.ndarray, val: np.ndarray, valid: np.ndarray):
    """Each bar's radiance over the studio it hides (B, 3) and that studio (B, 3), by least
    squares on a blurred photo's sphere box `val` (h, w, 3): y = S_near + sum_k A_k c_k, with c_k
    the bars' blurred coverage (B, h, w), over the pixels some bar's blurred reflection reaches;
    each pixel's studio S is that of the bar whose blurred reflection is strongest there
    (returned per pixel, -1 where none reaches), and the fit's RMS residual. A ring median of
    the studio was 0.5-1 % of a bar's radiance off beside blurred reflections, and an energy sum
    over the blur's reach multiplies that by the reach's area (+-2.5 % per bar at 1 px)."""
    B = coverage.shape[0]
    reach = valid & (coverage.max(axis=0, initial=0.0) > COVERAGE_FLOOR)
    near = np.where(reach, np.argmax(coverage, axis=0), -1) if B else np.full(valid.shape, -1)
    iy, ix = np.nonzero(reach)
    if iy.size == 0:
        return np.zeros((B, 3)), np.zeros((B, 3)), near, 0.0
    X = np.concatenate([coverage[:, iy, ix].T, (near[iy, ix][:, None] == np.arange(B)[None]).astype(np.float64)],
                       axis=1)
    sol, *_ = np.linalg.lstsq(X, val[iy, ix], rcond=None)
    rms = float(np.sqrt(np.mean((val[iy, ix] - X @ sol) ** 2)))
    return sol[:B], sol[B:], near, rms


def fit_blur(fine: np.ndarray, val: np.ndarray, valid: np.ndarray, guess: float):
    """The view's blur (sigma, px) that best explains its photo by `blurred_radiances`, by a
    bounded 1-D search within BLUR_SEARCH of `guess` (the outline stage's estimate), with the
    blurred coverage and that fit, and a note when the search ended within BLUR_BOUND_MARGIN of
    its bounds (the photo's blur lies outside them: `guess` is far off; "" otherwise). With the
    blur 20 % off, the least-squares studio took up the profile's misfit and the totals moved
    7-9 %; the residual has one sharp minimum at the true blur (0.31 against 0.99 at 0.8x, 1 px
    on 1.9 px reflections)."""
    lo, hi = max(BLUR_MIN_PX, guess * (1.0 - BLUR_SEARCH)), guess * (1.0 + BLUR_SEARCH)

    def rms(sigma):
        return blurred_radiances(blurred_coverage(fine, valid, sigma), val, valid)[3]

    best = float(minimize_scalar(rms, bounds=(lo, hi), method="bounded", options={"xatol": 0.005}).x)
    coverage = blurred_coverage(fine, valid, best)
    at_bound = min(best - lo, hi - best) < BLUR_BOUND_MARGIN * (hi - lo)
    note = (f"blur fit at its bound ({best:.3f} px of {lo:.3f}-{hi:.3f}): the given {guess:.3f} px is far off"
            if at_bound else "")
    return best, coverage, blurred_radiances(coverage, val, valid), note


def pixel_shares(hard: np.ndarray, B: int, coverage: np.ndarray | None = None,
                 radiance: np.ndarray | None = None) -> np.ndarray:
    """(M, B, 3) the share of each pixel's light, per channel, that each bar gave. Sharp
    (`coverage` None): all of it to the bar its ray passes nearest (`hard`, -1: none). Blurred:
    in proportion to each bar's radiance (B, 3) times its blurred coverage (M, B); a pixel no
    bar's blurred reflection reaches keeps the nearest bar."""
    M = len(hard)
    onehot = np.zeros((M, B, 1))
    ok = hard >= 0
    onehot[np.flatnonzero(ok), hard[ok], 0] = 1.0
    if coverage is None:
        return np.broadcast_to(onehot, (M, B, 3))
    num = coverage[:, :, None] * np.maximum(radiance, 0.0)[None]
    tot = num.sum(axis=1, keepdims=True)
    reached = tot > 1e-6 * max(float(tot.max(initial=0.0)), 1e-300)
    return np.where(reached, num / np.where(reached, tot, 1.0), onehot)
