"""Snapping a click of the corner-annotation tool to the sub-pixel corner of the bright bar reflection
nearest it (`snap_corner`; the tool is blender_render.annotation_overlay and operators/annotate.py).

In a window around the click: the half level between the local background and the reflection's
plateau; the reflection under the click (4-connected component of the window, bilinearly
upsampled, above the half level); its iso-contour points; the two straight edges meeting at the
corner (a line through most contour points, then the best line at a clear angle to it, plus the
parallel edge on the far side of a thin bar); the corner is the intersection nearest the click,
refined by fitting the box-filtered image of the edges' half-planes to the pixels around it (away
from the rounded tip of the contour). Pixels are OpenCV pixels (centres at integers, u right, v
down), as in the annotations.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

#: Line hypotheses (pairs of contour points) tried by `snap_corner`.
MAX_HYPOTHESES = 2500
#: Reflections (nearest the click first) whose corners `snap_corner` considers.
MAX_COMPONENTS = 3


def luminance(pixels: np.ndarray) -> np.ndarray:
    """(H, W) float64 luminance (Rec.709 weights) of an (H, W) or (H, W, C) photo."""
    a = np.asarray(pixels)
    if a.ndim == 2:
        return a.astype(np.float64)
    if a.shape[2] >= 3:
        return a[..., 0] * 0.2126 + a[..., 1] * 0.7152 + a[..., 2] * 0.0722
    return a[..., 0].astype(np.float64)


def bilinear_upsample(patch: np.ndarray, up: int) -> np.ndarray:
    """Bilinear interpolant of `patch` sampled every 1/up pixel (corners on pixel centres)."""
    def weights(n):
        t = np.arange((n - 1) * up + 1) / up
        i = np.minimum(np.floor(t).astype(int), n - 2)
        return i, t - i

    (ri, rf), (ci, cf) = weights(patch.shape[0]), weights(patch.shape[1])
    rows = patch[ri] * (1 - rf)[:, None] + patch[ri + 1] * rf[:, None]
    return rows[:, ci] * (1 - cf)[None, :] + rows[:, ci + 1] * cf[None, :]


def _crossings(g: np.ndarray, inside: np.ndarray, level: float) -> np.ndarray:
    """Iso-contour points (row, col in grid units) where `g` crosses `level` between neighbours
    of which the one above the level is `inside` (the chosen reflection)."""
    pts = []
    for axis in (0, 1):
        a = g[:-1, :] if axis == 0 else g[:, :-1]
        b = g[1:, :] if axis == 0 else g[:, 1:]
        ia = inside[:-1, :] if axis == 0 else inside[:, :-1]
        ib = inside[1:, :] if axis == 0 else inside[:, 1:]
        cross = ((a > level) != (b > level)) & np.where(a > level, ia, ib)
        r, c = np.nonzero(cross)
        t = (level - a[r, c]) / (b[r, c] - a[r, c])
        pts.append(np.stack([r + t, c], axis=1) if axis == 0 else np.stack([r, c + t], axis=1))
    return np.concatenate(pts)


def _intersect(l1, l2):
    A = np.array([l1[0], l2[0]])
    if abs(np.linalg.det(A)) < 1e-9:
        return None
    return np.linalg.solve(A, np.array([l1[1], l2[1]]))


def _fit_wedge(patch, comp, lines, lo, hi, corner, ss: int = 8, reach: float = 4.5, iterations: int = 15):
    """Fit lines [(n, c)] (inside: n . p > c) so that lo + (hi - lo) * coverage of their half-planes'
    intersection, box-filtered over each pixel, matches `patch` near `corner` (u, v in the patch);
    returns the fitted lines, or None."""
    h, w = patch.shape
    other = (patch > 0.5 * (lo + hi)) & ~comp
    grow = comp.copy()
    for _ in range(2):
        g = grow.copy()
        g[1:] |= grow[:-1]
        g[:-1] |= grow[1:]
        g[:, 1:] |= grow[:, :-1]
        g[:, :-1] |= grow[:, 1:]
        grow = g
    bad = other.copy()
    bad[1:] |= other[:-1]
    bad[:-1] |= other[1:]
    bad[:, 1:] |= other[:, :-1]
    bad[:, :-1] |= other[:, 1:]
    vv, uu = np.mgrid[0:h, 0:w]
    near = np.hypot(uu - corner[0], vv - corner[1]) <= reach
    sel = grow & ~bad & near
    if sel.sum() < 2 * len(lines) + 3:
        return None
    ys, xs = np.nonzero(sel)
    o = (np.arange(ss) + 0.5) / ss - 0.5
    su, sv = np.meshgrid(o, o)
    pts = np.stack([xs, ys], axis=1)[:, None, :] + np.stack([su.ravel(), sv.ravel()], axis=1)[None]
    obs = patch[ys, xs]
    params = np.array([v for nl, cl in lines for v in (np.arctan2(nl[1], nl[0]), cl)] + [lo, hi])
    nl = len(lines)

    def model(p):
        cov = np.ones(pts.shape[:2])
        for k in range(nl):
            n = np.array([np.cos(p[2 * k]), np.sin(p[2 * k])])
            cov *= np.clip(0.5 + (pts @ n - p[2 * k + 1]) * ss, 0.0, 1.0)
        return p[-2] + (p[-1] - p[-2]) * cov.mean(axis=1)

    scale = max(hi - lo, 1e-30)
    steps = np.array([1e-3, 1e-3] * nl + [1e-3 * scale, 1e-3 * scale])
    lam = 1e-3
    r = model(params) - obs
    cost = r @ r
    for _ in range(iterations):
        J = np.stack([(model(params + e) - model(params - e)) / (2 * e.sum()) for e in np.diag(steps)], axis=1)
        A = J.T @ J
        g = J.T @ r
        while True:
            try:
                dp = -np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), g)
            except np.linalg.LinAlgError:
                return None
            trial = params + dp
            rt = model(trial) - obs
            if rt @ rt < cost:
                params, r, cost, lam = trial, rt, rt @ rt, lam * 0.3
                break
            lam *= 10.0
            if lam > 1e8:
                break
        if lam > 1e8 or np.abs(dp[: 2 * nl]).max() < 1e-5:
            break
    return [(np.array([np.cos(params[2 * k]), np.sin(params[2 * k])]), params[2 * k + 1]) for k in range(nl)]


def snap_corner(lum: np.ndarray, u: float, v: float, radius: int = 7, upsample: int = 4,
                tol: float = 0.12) -> tuple[float, float] | None:
    """The sub-pixel corner of the bright reflection nearest pixel (u, v) of the (H, W)
    luminance `lum`, in OpenCV pixels; None if there is no clear corner within `radius`.

    Found in a window around the click, then again in a window centred on that first estimate
    (so both edges are seen in full however far off the click was)."""
    first = _snap_once(lum, u, v, radius, upsample, tol)
    if first is None:
        return None
    again = _snap_once(lum, first[0], first[1], radius, upsample, tol)
    if again is not None and np.hypot(again[0] - first[0], again[1] - first[1]) < 1.5:
        return again
    return first


def _snap_once(lum, u, v, radius, upsample, tol):
    H, W = lum.shape
    cu, cv = int(round(u)), int(round(v))
    c0, c1 = max(cu - radius, 0), min(cu + radius + 1, W)
    r0, r1 = max(cv - radius, 0), min(cv + radius + 1, H)
    if c1 - c0 < 4 or r1 - r0 < 4:
        return None
    patch = np.asarray(lum[r0:r1, c0:c1], dtype=np.float64)
    lo = float(np.percentile(patch, 10))
    top = float(patch.max())
    if not np.isfinite(top) or top - lo <= 1e-6 * max(abs(top), 1e-30):
        return None
    hi = float(np.median(patch[patch >= lo + 0.8 * (top - lo)]))  # the reflection's plateau
    level = 0.5 * (lo + hi)
    g = bilinear_upsample(patch, upsample)
    lab, _ = ndimage.label(g > level)  # 4-connected (the default structure)
    if not lab.any():
        return None
    click = np.array([(v - r0) * upsample, (u - c0) * upsample])  # (row, col) in grid units
    # the reflections near the click (bars can lie a pixel apart): the nearest corner of any
    rr, cc = np.nonzero(lab)
    d2 = (rr - click[0]) ** 2 + (cc - click[1]) ** 2
    near = {}
    for label, dist in zip(lab[rr, cc], d2):
        near[label] = min(near.get(label, np.inf), dist)
    best = None
    for label in sorted(near, key=near.get)[:MAX_COMPONENTS]:
        if near[label] > (radius * upsample) ** 2:
            break
        x = _component_corner(patch, g, lab == label, level, lo, hi, u - c0, v - r0, radius, upsample, tol)
        if x is not None and (best is None or np.hypot(*(x - [u - c0, v - r0])) < np.hypot(*(best - [u - c0, v - r0]))):
            best = x
    if best is None:
        return None
    return float(best[0] + c0), float(best[1] + r0)


def _component_corner(patch, g, inside, level, lo, hi, qu, qv, radius, upsample, tol):
    """The corner of one reflection (`inside`: its samples on the upsampled grid `g`) nearest
    (qu, qv), in pixels relative to the window, or None."""
    P = _crossings(g, inside, level) / upsample  # pixels, relative to (r0, c0), (row, col)
    if len(P) < 8:
        return None
    P = P[:, ::-1]  # (col, row) = (u, v) order
    q = np.array([qu, qv])

    # hypotheses: lines through pairs of contour points at least a pixel apart
    rng = np.random.default_rng(0)
    n = len(P)
    if n * (n - 1) // 2 <= MAX_HYPOTHESES:
        i, j = np.triu_indices(n, 1)
    else:
        i, j = rng.integers(0, n, MAX_HYPOTHESES), rng.integers(0, n, MAX_HYPOTHESES)
    d = P[j] - P[i]
    length = np.linalg.norm(d, axis=1)
    keep = length >= 1.0
    i, d, length = i[keep], d[keep], length[keep]
    if not len(i):
        return None
    nrm = np.stack([-d[:, 1], d[:, 0]], axis=1) / length[:, None]
    off = np.einsum("ij,ij->i", nrm, P[i])
    inl = np.abs(nrm @ P.T - off[:, None]) < tol  # (hyp, points)
    score = inl.sum(axis=1)

    def best(mask):
        if not mask.any():
            return None
        s = np.where(mask, score, -1)
        h = int(np.argmax(s))
        return h if s[h] >= 4 else None

    def angle_to(h):
        return np.abs(nrm @ nrm[h])

    a = best(np.ones(len(score), bool))
    if a is None:
        return None
    ca = angle_to(a)
    b = best(ca < np.cos(np.radians(35.0)))
    if b is None:
        return None
    comp = inside[::upsample, ::upsample]
    centre = np.argwhere(comp)[:, ::-1].mean(axis=0)  # (u, v) of the reflection's pixels in the window

    def signed(h, pts):  # distance to line h, positive on the reflection's side
        s = np.sign(nrm[h] @ centre - off[h]) or 1.0
        return s * (pts @ nrm[h] - off[h])

    families = []
    for h in (a, b):
        # the far side of a thin reflection: a line nearly parallel to h, whose points lie well
        # inside the reflection's side of h (not the rounded tip next to the corner)
        side = (inl @ signed(h, P)) / np.maximum(score, 1)  # mean signed distance of each line's points
        partner = best((angle_to(h) > np.cos(np.radians(15.0))) & (score >= max(5, 0.5 * score[h])) & (side > 1.5))
        families.append([h] + ([partner] if partner is not None else []))

    candidates = []
    for ha in families[0]:
        for hb in families[1]:
            x = _intersect((nrm[ha], off[ha]), (nrm[hb], off[hb]))
            if x is None:
                continue
            near = np.min(np.linalg.norm(P - x, axis=1))
            if near < 1.5:  # a corner of this reflection, not a crossing of extended edges
                candidates.append((float(np.linalg.norm(x - q)), ha, hb, x))
    if not candidates:
        return None
    _, ha, hb, x = min(candidates, key=lambda c: c[0])

    # the window's pixels as the box-filtered image of the reflection: the intersection of the
    # half-planes of the corner's two edges (and the far side of a thin bar), fitted to the pixels
    # around the corner (coverage, not the iso-contour, so no interpolation bias)
    lines = [(nrm[ha], off[ha]), (nrm[hb], off[hb])]
    lines += [(nrm[h], off[h]) for fam, h0 in zip(families, (ha, hb)) for h in fam if h != h0]
    lines = [(nl, cl) if nl @ centre - cl > 0 else (-nl, -cl) for nl, cl in lines]
    fitted = _fit_wedge(patch, comp, lines, lo, hi, x)
    if fitted is not None:
        y = _intersect(fitted[0], fitted[1])
        if y is not None and np.linalg.norm(y - x) < 1.5:
            x = y
    if np.linalg.norm(x - q) > 1.5 * radius:
        return None
    return x
