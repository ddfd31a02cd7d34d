"""A mirror photo's blur from its reflections' ends (`view_blur`), and thin reflections' widths in a
blurred view from the light's spread across their centre line (`deblur_widths`)."""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.optimize import brentq, least_squares
from scipy.special import ndtr

from .quads import Quad, centre_line, perpendicular_width, quad_ends

#: a sharp photo's reflection end as `_end_spread` measures it (px): the pixels' box filter and
#: the bilinear profile (0.50-0.52 on box-filtered steps at any angle and width; 0.45 on the
#: matrix's sharp renders). A view's blur is what its ends spread beyond this, in quadrature
#: (measured on the matrix: 1.00-1.02 px at 1 px of blur, 0.42 at 0.5 px)
END_SPREAD_SHARP_PX = 0.5


#: a view whose ends show less blur than this (px) keeps the contour's widths: there the
#: contour's own widening (about 0.2 px at 0.5 px of blur on 1.9 px reflections) is below the
#: spread width's error in a pair (0.4 px); on the matrix's 0.5 px row the spread widths lost 4 %
#: of the (view, bar) quads (93 -> 88 %), on its 1 px row they won 21 % (44 -> 65 %)
DEBLUR_MIN_PX = 0.75


#: a reflection wider than this (px) keeps the contour's width: a plateau's half-level edge does
#: not move under blur, a thin reflection's does (its blurred peak is below the bar's radiance)
DEBLUR_MAX_WIDTH_PX = 6.0


def _end_spread(lum: np.ndarray, corners: np.ndarray) -> list[float]:
    """How far each end's light falls off along the reflection (px): the photo on the centre line
    from 4 px inside to 4 px beyond the end, fitted by B + A Phi(-(s - s0) / spread). Blur and the
    pixels' box filter add in quadrature (a blurred box-filtered step); the end's rounding by a
    thin bar's width does not enter, as it would across the reflection."""
    _, m0, m1 = quad_ends(corners)
    length = float(np.linalg.norm(m1 - m0))
    if length < 10.0:
        return []
    a = (m1 - m0) / length
    s = np.linspace(-4.0, 4.0, 65)
    H, W = lum.shape
    out = []
    for end, sign in ((m0, -1.0), (m1, 1.0)):
        p = end + np.outer(sign * s, a)
        if p.min() < 0 or p[:, 0].max() > W - 1 or p[:, 1].max() > H - 1:
            continue
        v = ndimage.map_coordinates(lum, [p[:, 1], p[:, 0]], order=1)
        if not v[0] > v[-1]:
            continue
        sol = least_squares(lambda x: x[0] + x[1] * ndtr(-(s - x[2]) / max(abs(x[3]), 1e-3)) - v,
                            [v[-1], v[0] - v[-1], 0.0, 0.7])
        if sol.success and abs(sol.x[2]) < 2.0 and 0.05 < abs(sol.x[3]) < 4.0:
            out.append(abs(float(sol.x[3])))
    return out


def view_blur(lum: np.ndarray, quads: list) -> float | None:
    """The Gaussian blur (px) of a mirror photo from its reflections' ends (`_end_spread`, median
    over the view's ends, less END_SPREAD_SHARP_PX in quadrature); None with fewer than 4 ends."""
    spreads = [v for q in quads for v in _end_spread(lum, q.corners)]
    if len(spreads) < 4:
        return None
    return float(np.sqrt(max(np.median(spreads) ** 2 - END_SPREAD_SHARP_PX ** 2, 0.0)))


def _widened(corners: np.ndarray, width: float) -> np.ndarray:
    """The quad with each end scaled about its midpoint to `width` across the centre line."""
    k, m0, m1 = quad_ends(corners)
    w, _ = perpendicular_width(corners)
    f = width / max(w, 1e-9)
    out = corners.copy()
    for i, mid in ((k, m0), ((k + 1) % 4, m0), ((k + 2) % 4, m1), ((k + 3) % 4, m1)):
        out[i] = mid + f * (corners[i] - mid)
    return out


def _territory_spread(width: float, blur: float, near: float, far: float, gap: float | None) -> float:
    """The spread (px) across its centre line of a blurred, box-filtered strip of `width`, as the
    light within [-far, near] of its centre shows it, with an equal strip `gap` px away on the
    near side (None: alone), whose light inside the window counts too (1-D, 0.02 px steps)."""
    st = np.sqrt(blur * blur + 1.0 / 12.0)
    t = np.arange(-far, near, 0.02)
    p = ndtr((t + 0.5 * width) / st) - ndtr((t - 0.5 * width) / st)
    if gap is not None:
        p = p + ndtr((t - gap + 0.5 * width) / st) - ndtr((t - gap - 0.5 * width) / st)
    mean = float(np.sum(p * t) / np.sum(p))
    return float(np.sqrt(np.sum(p * (t - mean) ** 2) / np.sum(p)))


def deblur_widths(lum, lab, states: dict, quads: list, blur: float) -> None:
    """Thin reflections' widths in a blurred view. Their half-level contour lies outside the bar's
    edges (at 1 px of blur 1.1 px too wide, the worst corner 1.0 px off), so the width is taken
    from the light's spread across its centre line instead: each pixel within 3 blurs of the
    reflection that is nearer to it than to another, the local background removed. The width is
    the one whose blurred, box-filtered strip spreads as much in that window
    (`_territory_spread`), with the pair's other bar beside it where the two touch (the window
    then loses this bar's far tail and gains the other's near one). The ends and the centre line
    stay the contour's; a width more than 3 px from the contour's keeps the contour's."""
    pad = int(np.ceil(3.0 * blur + 1.0))
    H, W = lum.shape
    centre = {k: quads[st["quad"]].corners.mean(axis=0) for k, st in states.items()}
    for k, st in states.items():
        q = quads[st["quad"]]
        contour, n = perpendicular_width(q.corners)
        if contour >= DEBLUR_MAX_WIDTH_PX:
            continue
        y0, y1, x0, x1 = st["box"]
        y0, x0, y1, x1 = max(y0 - pad, 0), max(x0 - pad, 0), min(y1 + pad, H), min(x1 + pad, W)
        patch = lum[y0:y1, x0:x1]
        sub = lab[y0:y1, x0:x1]
        member = sub == k
        others = (sub > 0) & ~member
        reach = ndimage.binary_dilation(member, iterations=pad)
        if others.any():
            reach &= ndimage.distance_transform_edt(~member) <= ndimage.distance_transform_edt(~others)
        ring = ndimage.binary_dilation(member, iterations=pad + 2) & ~ndimage.binary_dilation(member, iterations=pad)
        ring &= ~ndimage.binary_dilation(others, iterations=pad)
        B = float(np.median(patch[ring])) if ring.sum() >= 8 else float(st["B"])
        yy, xx = np.nonzero(reach)
        w = np.clip(patch[yy, xx] - B, 0.0, None)
        if not w.sum() > 0:
            continue
        pix = np.stack([xx + x0, yy + y0], axis=1).astype(np.float64)
        *_, sd = centre_line(pix, w)
        gap = None
        if st["touching"]:  # the nearest other reflection beside this one, across its centre line
            _, m0, m1 = quad_ends(q.corners)
            half, a = 0.5 * float(np.linalg.norm(m1 - m0)), np.array([n[1], -n[0]])
            offsets = np.array([centre[j] - centre[k] for j in states if j != k]).reshape(-1, 2)
            across, along = np.abs(offsets @ n), np.abs(offsets @ a)
            beside = across[(across < contour + 2 * pad) & (along < half)]
            gap = float(beside.min()) if beside.size else None
        far = 0.5 * contour + pad  # the window the light was measured in, across the centre line
        near = 0.5 * gap if gap is not None else far
        spread = lambda width: _territory_spread(width, blur, near, far, gap) - sd  # noqa: E731
        lo, hi = 0.2, contour + 3.0
        if not spread(lo) < 0 < spread(hi):
            continue
        width = float(brentq(spread, lo, hi, xtol=1e-3))
        if abs(width - contour) > 3.0:
            continue
        st["rec"]["deblurred"] = {"blur_px": blur, "contour_width_px": contour, "width_px": width,
                                  "beside_px": gap}
        quads[st["quad"]] = Quad(_widened(q.corners, width), q.centroid, q.area_px, q.side_rms_px, q.blob)
