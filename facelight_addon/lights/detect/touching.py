"""Reflections that touch (the two bars of a pair, < 1-2 px apart): components bridged by mixed
pixels or made of two thin strips are split before the quad fits, and touching quads are refitted
jointly, each on the photo minus its neighbours' modelled light."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from .options import DetectOptions
from .quads import Quad, Reject, centre_line, fit_quad


def refit_touching(lum, lab, states: dict, quads: list, opts: DetectOptions, rounds: int = 2) -> None:
    """Second pass over reflections that touch another one (the two bars of a pair, < 1-2 px
    apart): the territory mask of the first pass gives each mixed pixel wholly to one bar, which
    moves the corner where the two come closest by up to ~1.2 px. Here each such bar is refitted
    on the photo minus the other accepted reflections' modelled light (plateau above background
    times their fitted outline's box-filtered coverage), so mixed pixels keep their own share;
    the neighbours' models are updated in turn (`rounds` Gauss-Seidel passes). A refit that is
    rejected or moves a corner by more than 2 px keeps the first-pass quad."""
    touching = [k for k, st in states.items() if st["touching"]]
    if not touching:
        return
    for _ in range(rounds):
        for k in touching:
            st = states[k]
            y0, y1, x0, x1 = st["box"]
            patch = lum[y0:y1, x0:x1].copy()
            sub_lab = lab[y0:y1, x0:x1]
            member = sub_lab == k
            origin = np.array([x0, y0])
            modelled = np.zeros(patch.shape, bool)
            for j, other in states.items():
                if j == k:
                    continue
                poly = other["outline"] - origin
                lo, hi = poly.min(axis=0), poly.max(axis=0)
                if hi[0] < -2 or hi[1] < -2 or lo[0] > patch.shape[1] + 1 or lo[1] > patch.shape[0] + 1:
                    continue
                patch -= (other["P"] - other["B"]) * _neighbour_coverage(patch.shape, poly)
                modelled |= sub_lab == j
            # components without a model (rejected blobs) are masked as in the first pass
            unmodelled = (sub_lab > 0) & ~member & ~modelled
            if unmodelled.any():
                d_own = ndimage.distance_transform_edt(~member)
                d_other = ndimage.distance_transform_edt(~unmodelled)
                ring = ~ndimage.binary_dilation(member, iterations=2) & ~unmodelled
                patch[d_own > d_other] = np.median(patch[ring]) if ring.any() else 0.0
            new_state = {}
            try:
                corners, rms, a_px = fit_quad(patch, member, opts, None, new_state)
            except (Reject, np.linalg.LinAlgError, ValueError):
                continue
            corners = corners + origin
            q = quads[st["quad"]]
            if np.max(np.linalg.norm(corners - q.corners, axis=1)) > 2.0:
                continue
            quads[st["quad"]] = Quad(corners, q.centroid, a_px, rms, q.blob)
            st["rec"]["side_rms_px"] = [float(v) for v in rms]
            st["rec"]["refit"] = "jointly with the touching reflections"
            st.update(B=new_state["B"], P=new_state["P"], outline=new_state["outline"] + origin)


def _neighbour_coverage(shape, poly: np.ndarray, sub: int = 16) -> np.ndarray:
    """Box-filtered coverage (H, W) of the pixels of a patch (pixel-centre coordinates) by a
    closed polygon, on a sub x sub grid per pixel (scanlines: even-odd crossings per sub-row)."""
    H, W = shape
    cover = np.zeros((H, W))
    xa, ya = np.maximum(np.floor(poly.min(axis=0)).astype(int) - 1, 0)
    xb, yb = np.minimum(np.ceil(poly.max(axis=0)).astype(int) + 2, [W, H])
    if xa >= xb or ya >= yb:
        return cover
    ys = ya - 0.5 + (np.arange((yb - ya) * sub) + 0.5) / sub
    xs = xa - 0.5 + (np.arange((xb - xa) * sub) + 0.5) / sub
    p0, p1 = poly, np.roll(poly, -1, axis=0)
    crosses = (p0[None, :, 1] > ys[:, None]) != (p1[None, :, 1] > ys[:, None])  # (rows, edges)
    dy = np.where(p1[:, 1] != p0[:, 1], p1[:, 1] - p0[:, 1], 1e-30)
    xi = np.where(crosses, p0[None, :, 0] + (ys[:, None] - p0[None, :, 1]) * ((p1[:, 0] - p0[:, 0]) / dy)[None], np.inf)
    n = max(int(crosses.sum(axis=1).max()), 1)
    xi = np.sort(xi, axis=1)[:, :n]
    count = np.zeros((ys.size, xs.size), np.int32)
    for c in range(n):
        count += xi[:, c:c + 1] < xs[None, :]
    inside = (count % 2 == 1).reshape(yb - ya, sub, xb - xa, sub)
    cover[ya:yb, xa:xb] = inside.mean(axis=(1, 3))
    return cover


def split_merged(lum: np.ndarray, lab: np.ndarray, n: int, opts: DetectOptions) -> tuple[np.ndarray, int]:
    """Split components that are two reflections joined by mixed pixels (the two bars of a pair,
    < 1 px apart in the image, bridged by pixels above the detection threshold that each bar
    covers partly): within a component, the pixels above half its plateau (the cores) fall
    apart into separate pieces (at 0.5, else 0.65 or 0.8 of the plateau); every pixel of the
    component then goes to its nearest core."""
    out = lab.copy()
    nxt = n + 1
    for k, sl in enumerate(ndimage.find_objects(lab), start=1):
        if sl is None:
            continue
        member = lab[sl] == k
        if member.sum() < 2 * opts.min_area_px:
            continue
        vals = lum[sl][member]
        P = float(np.percentile(vals, 90))
        # a bridge pixel shared by two touching bars can exceed half the plateau: try higher
        # levels; each piece must be a sizeable part of the component (not noise on a plateau)
        for frac in (0.5, 0.65, 0.8):
            core = member & (lum[sl] > frac * P)
            clab, nc = ndimage.label(core)
            sizes = ndimage.sum(core, clab, index=np.arange(1, nc + 1)) if nc else np.zeros(0)
            big = np.nonzero(sizes >= max(opts.min_area_px, 0.15 * member.sum()))[0] + 1
            if big.size >= 2:
                break
        if big.size < 2:
            continue
        seeds = np.isin(clab, big)
        _, (iy, ix) = ndimage.distance_transform_edt(~seeds, return_indices=True)
        owner = clab[iy, ix]
        sub = out[sl]
        for j, c in enumerate(big):
            sub[member & (owner == c)] = k if j == 0 else nxt
            nxt += 0 if j == 0 else 1
    return out, nxt - 1


#: a merged blob is split as two thin strips only when its light spreads across its centre line
#: by more than PAIR_MIN_SD_PX (one 2 px strip spreads by 0.65 px; two 0.9 px strips 1.7 px apart,
#: a pair on a 40 px sphere, by 0.95 px) and no more than PAIR_SD_PX (two 2.5 px strips 1 px
#: apart); the dip between the two modes tells a pair from one wide strip
PAIR_MIN_SD_PX = 0.75


PAIR_SD_PX = 2.5


def split_thin_pairs(lum: np.ndarray, lab: np.ndarray, n: int, opts: DetectOptions) -> tuple[np.ndarray, int]:
    """Split components that are two parallel thin reflections side by side (the two bars of a
    pair, 1-2.5 px wide and < 1 px apart): no pixel reaches a plateau, so split_merged's cores
    never fall apart. A component is split when its light spreads across its centre line by more
    than one thin strip does (PAIR_MIN_SD_PX) and its cross-section dips between two modes (a
    2-means split of the light's offsets across the line, the density midway < 80 % of that at
    the modes: one wide strip is flat there); each pixel goes to the nearer mode."""
    out = lab.copy()
    nxt = n + 1
    for k, sl in enumerate(ndimage.find_objects(lab), start=1):
        if sl is None:
            continue
        sl = (slice(max(sl[0].start - 4, 0), sl[0].stop + 4), slice(max(sl[1].start - 4, 0), sl[1].stop + 4))
        member = lab[sl] == k
        if member.sum() < 2 * opts.min_area_px:
            continue
        ring = ndimage.binary_dilation(member, iterations=3) & ~ndimage.binary_dilation(member, iterations=1)
        ring &= lab[sl] == 0
        sub_lum = lum[sl]
        yy, xx = np.nonzero(member)
        B = float(np.median(sub_lum[ring])) if ring.any() else 0.0
        w = np.clip(sub_lum[yy, xx] - B, 0.0, None)
        if not w.sum() > 0:
            continue
        pix = np.stack([xx, yy], axis=1).astype(np.float64)
        _, _, _, s_, dt, _, sd = centre_line(pix, w)
        if np.ptp(s_) < 8:
            continue
        if not PAIR_MIN_SD_PX < sd <= PAIR_SD_PX or np.ptp(s_) < 6 * sd:
            continue
        c = np.array([-sd, sd])
        for _ in range(20):  # weighted 2-means on the offsets across the line
            near = np.abs(dt[:, None] - c[None]).argmin(axis=1)
            new = np.array([np.sum(w * dt * (near == j)) / max(np.sum(w * (near == j)), 1e-300) for j in (0, 1)])
            if np.allclose(new, c, atol=1e-4):
                break
            c = new
        mid, gap = 0.5 * (c[0] + c[1]), abs(c[1] - c[0])
        if gap < 1.2:
            continue
        band = 0.2 * gap

        def density(x0):
            sel = np.abs(dt - x0) < band
            return float(w[sel].mean()) if sel.sum() >= 3 else 0.0

        if not density(mid) < 0.8 * min(density(c[0]), density(c[1])):
            continue
        side = dt > mid
        if min(w[side].sum(), w[~side].sum()) < 0.3 * w.sum():
            continue
        sub = out[sl]
        sub[yy[side], xx[side]] = nxt
        nxt += 1
    return out, nxt - 1
