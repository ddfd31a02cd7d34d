"""One bar reflection's quad (step 2 of lights.detect): the half-level contour split into 4 sides
fitted by low-order polynomials, the sides refined by exact pixel-coverage samples and the ends by
a small pixel-model fit; thin reflections from the light's moments; the quad's ends and width."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from ...base.vectors import unit
from .contour import horner, inside_polygon, iso_contour_points, pad, polyfit
from .options import DetectOptions

_COS30 = np.cos(np.radians(30.0))


class Reject(Exception):
    """A blob that is not one clean bar reflection (the message is the report's reason)."""


@dataclass
class Quad:
    """One bar reflection in one view: 4 corners in cyclic order around the outline (not yet the
    bar's corner order), plus diagnostics."""

    corners: np.ndarray  # (4, 2) pixels
    centroid: np.ndarray
    area_px: float
    side_rms_px: np.ndarray  # (4,) long-, end+, long+, end- in corner-cycle order
    blob: int


#: a blob whose light spreads across its centre line by more than this standard deviation (px)
#: is not thin: a strip W px wide under a 1 px box filter has sd sqrt((W^2 + 1) / 12), so this
#: is a strip ~3.3 px wide
THIN_SD_PX = 1.0


def centre_line(pix: np.ndarray, w: np.ndarray):
    """A thin blob's light (pixel centres (n, 2), weights (n,)) about its centre line: the light's
    mean m, principal axis a and its normal b, each pixel's offset s along a and dt across the line
    (a quadratic in s through the light, a line for blobs under 6 px long), the line's
    coefficients and the light's spread sd across it."""
    m = (pix * w[:, None]).sum(0) / w.sum()
    _, evecs = np.linalg.eigh(np.cov((pix - m).T, aweights=w))
    a = evecs[:, 1]
    b = np.array([-a[1], a[0]])
    s, t = (pix - m) @ a, (pix - m) @ b
    bend = (np.polyfit(s, t, 2, w=np.sqrt(w)) if np.ptp(s) > 6
            else np.array([0.0, np.polyfit(s, t, 1, w=np.sqrt(w))[0], 0.0]))
    dt = t - np.polyval(bend, s)
    return m, a, b, s, dt, bend, float(np.sqrt(np.sum(w * dt * dt) / w.sum()))


def thin_quad(patch: np.ndarray, member: np.ndarray, opts: DetectOptions,
              state: dict | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """Corners of a reflection too thin for `fit_quad`'s contour sides (1-3 px wide: no plateau,
    the half-level contour is mostly rounded corners), from the light's moments: the centre line
    (a quadratic fitted through the light across the principal axis), the width from the light's
    spread across it (W^2 = 12 sd^2 - 1 for a 1 px box filter), the length from the light's mass
    over the cross-section's (its median per pixel of length over the middle half), centred on
    the light's mean along the axis. Same return as `fit_quad` (the side RMS is the centre
    line's). Good to a fraction of a pixel: the outline stage of the light fit refines it."""
    ring = ndimage.binary_dilation(member, iterations=3) & ~ndimage.binary_dilation(member, iterations=1)
    B = float(np.median(patch[ring])) if ring.any() else 0.0
    yy, xx = np.nonzero(ndimage.binary_dilation(member, iterations=1))
    w = np.clip(patch[yy, xx] - B, 0.0, None)
    if not w.sum() > 0:
        raise Reject("no light above the background")
    pix = np.stack([xx, yy], axis=1).astype(np.float64)
    m, a, b, s, dt, bend, sd = centre_line(pix, w)
    if sd > THIN_SD_PX:
        raise Reject(f"too wide for the thin-reflection moments (spread {sd:.2f} px > {THIN_SD_PX} px)")
    width = float(np.sqrt(max(12.0 * sd * sd - 1.0, 0.04)))
    lo = np.floor(s.min())
    mass = np.bincount((s - lo).astype(int), w)
    core = mass[len(mass) // 4 : max(3 * len(mass) // 4, len(mass) // 4 + 1)]
    per_px = float(np.median(core)) if core.size else 0.0
    if not per_px > 0:
        raise Reject("no cross-section in the middle of the reflection")
    length = float(w.sum() / per_px)
    if length < 3.0 * width:
        raise Reject(f"not elongated (length {length:.1f} px, width {width:.1f} px)")
    if core.size >= 4 and np.std(core) > 0.35 * per_px:
        raise Reject("its cross-section varies along it (merged or occluded)")
    sm = float((w * s).sum() / w.sum())
    corners = []
    for se, side in ((sm - 0.5 * length, -1), (sm + 0.5 * length, -1), (sm + 0.5 * length, 1),
                     (sm - 0.5 * length, 1)):
        tc = np.polyval(bend, se)
        slope = 2 * bend[0] * se + bend[1]
        nrm = np.array([-slope, 1.0]) / np.hypot(slope, 1.0)  # across the centre line, in (s, t)
        st = np.array([se, tc]) + side * 0.5 * width * nrm
        corners.append(m + st[0] * a + st[1] * b)
    corners = np.array(corners)
    rms = sd  # the centre line's fit RMS is the light's spread about it
    if state is not None:
        state.update(B=B, P=B + per_px / max(width, 1e-6), outline=corners.copy())
    return corners, np.full(4, rms), length * width


def _blob_outline(patch: np.ndarray, member: np.ndarray, opts: DetectOptions):
    """A component's local background B (median of a ring around it), plateau P, its half-level
    contour (points and outward normals, `iso_contour_points`) and its light's area in pixels."""
    ring = ndimage.binary_dilation(member, iterations=3) & ~ndimage.binary_dilation(member, iterations=1)
    B = float(np.median(patch[ring])) if ring.any() else 0.0
    vals = patch[member]
    P = float(np.percentile(vals, 90))
    P = float(np.median(vals[vals >= B + 0.8 * (P - B)]))
    if not P > B:
        raise Reject("no plateau above the background")
    level = B + opts.iso_fraction * (P - B)
    pts, nrm = iso_contour_points(patch, level, opts.upsample)
    if len(pts) < 16:
        raise Reject("outline too short")
    area = float(np.clip((patch - B) / (P - B), 0.0, 1.0)[ndimage.binary_dilation(member, iterations=2)].sum())
    return B, P, pts, nrm, area


def _blob_frame(patch: np.ndarray, member: np.ndarray, B: float, pts: np.ndarray, nrm: np.ndarray):
    """The component's frame: its light's mean m and weighted principal axes a (long) and b, the
    contour points' coordinates (s, t) in it, and the contour's first split into the 4 sides
    (long-, end+, long+, end-) by their normals against the bent centre line's tangent."""
    yy, xx = np.nonzero(member)
    w = np.clip(patch[yy, xx] - B, 0, None)
    pix = np.stack([xx, yy], axis=1).astype(np.float64)
    m = (pix * w[:, None]).sum(0) / w.sum()
    cov = np.cov((pix - m).T, aweights=w)
    evals, evecs = np.linalg.eigh(cov)
    a = evecs[:, 1]
    b = np.array([-a[1], a[0]])
    ps, pt = (pix - m) @ a, (pix - m) @ b
    bend = np.polyfit(ps, pt, 2, w=np.sqrt(w)) if np.ptp(ps) > 6 else np.array([0.0, 0.0, 0.0])
    s, t = (pts - m) @ a, (pts - m) @ b
    ns, nt = nrm @ a, nrm @ b
    slope = 2 * bend[0] * s + bend[1]
    T = unit(np.stack([np.ones_like(s), slope], axis=1))  # local tangent in (s, t)
    cT = ns * T[:, 0] + nt * T[:, 1]
    cB = -ns * T[:, 1] + nt * T[:, 0]
    groups = [cB < -_COS30, cT > _COS30, cB > _COS30, cT < -_COS30]  # long-, end+, long+, end-
    return m, a, b, s, t, groups


def _fit_sides(s: np.ndarray, t: np.ndarray, sel: list, opts: DetectOptions) -> list:
    """Each side's polynomial fit (`polyfit`: coefficients, RMS, inliers) to its contour points
    `sel`: the long sides t = f(s), the ends s = g(t)."""
    fits = []
    for k, g in enumerate(sel):
        if k % 2 == 0 and g.sum() < 6:
            raise Reject("a long side of the outline has too few points (not a quadrilateral: merged, "
                         "occluded or too small)")
        if k % 2 == 1 and g.sum() < 2:
            # a short end (a pointed tip on a sheared reflection): start from the outline's
            # extreme; the pixel-model fit of the end (`_fit_end_model`) places it
            fits.append((np.array([s.max() if k == 1 else s.min()]), 0.0, None))
            continue
        if k % 2 == 0:  # long side: t = f(s)
            deg = opts.long_degree if np.ptp(s[g]) > 12 else min(opts.long_degree, 2 if np.ptp(s[g]) > 5 else 1)
            fits.append(polyfit(s[g], t[g], deg))
        else:  # end: s = g(t)
            deg = opts.end_degree if np.ptp(t[g]) > 0.6 else 0
            fits.append(polyfit(t[g], s[g], deg))
    return fits


def _side_corners(fits: list) -> np.ndarray:
    """The 4 corners (s, t) where adjacent sides meet."""
    # corner k joins side k and side k+1 (cyclic): (long-, end+), (end+, long+), (long+, end-),
    # (end-, long-); solve s = g(f(s)) by Newton for the 4 corners at once
    lf = pad([fits[k if k % 2 == 0 else (k + 1) % 4][0] for k in range(4)])
    ef = pad([fits[(k + 1) % 4 if k % 2 == 0 else k][0] for k in range(4)])
    dl, de = pad([np.polyder(c) for c in lf]), pad([np.polyder(c) for c in ef])
    ss = horner(ef, np.zeros(4))
    for _ in range(30):
        tt = horner(lf, ss)
        ds = (ss - horner(ef, tt)) / (1.0 - horner(de, tt) * horner(dl, ss))
        ss = ss - ds
        if np.all(np.abs(ds) < 1e-10):
            break
    return np.stack([ss, horner(lf, ss)], axis=1)  # (s, t)


def _reassign_sides(s: np.ndarray, t: np.ndarray, fits: list, cst: np.ndarray, opts: DetectOptions):
    """Every contour point given to the side it lies on, between that side's two corners and away
    from the corners: the sides' new point sets, and the share of the outline on no side."""
    d_corner = np.min(np.hypot(s[:, None] - cst[None, :, 0], t[:, None] - cst[None, :, 1]), axis=1)
    dist = np.stack([np.abs(t - np.polyval(fits[k][0], s)) if k % 2 == 0 else np.abs(s - np.polyval(fits[k][0], t))
                     for k in range(4)], axis=1)
    # a point belongs to a side only between that side's two corners
    span = np.empty((len(s), 4), bool)
    for k in range(4):
        c0, c1 = cst[(k - 1) % 4], cst[k]
        if k % 2 == 0:
            lo, hi = sorted((c0[0], c1[0]))
            span[:, k] = (s > lo) & (s < hi)
        else:
            lo, hi = sorted((c0[1], c1[1]))
            span[:, k] = (t > lo) & (t < hi)
    dist = np.where(span, dist, np.inf)
    best = np.argmin(dist, axis=1)
    near = dist[np.arange(len(s)), best] < 0.75
    far_from_corner = d_corner > opts.corner_margin_px
    unexplained = float(np.mean(~near & (d_corner > 2.0 * opts.corner_margin_px + 0.5)))
    return [near & far_from_corner & (best == k) for k in range(4)], unexplained


def _quad_outline(fits: list, cst: np.ndarray) -> np.ndarray:
    """The fitted curved quad's outline (s, t): each side sampled between its corners."""
    poly = []
    for k in range(4):
        c0, c1 = cst[(k - 1) % 4], cst[k]
        if k % 2 == 0:
            ss = np.linspace(c0[0], c1[0], 24)
            poly.append(np.stack([ss, np.polyval(fits[k][0], ss)], axis=1))
        else:
            tt = np.linspace(c0[1], c1[1], 8)
            poly.append(np.stack([np.polyval(fits[k][0], tt), tt], axis=1))
    return np.concatenate(poly)


def fit_quad(patch: np.ndarray, member: np.ndarray, opts: DetectOptions,
             valid: np.ndarray | None = None, state: dict | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """Corners (4, 2) (patch pixel coordinates, cyclic), side RMS (4,), blob area of one component.
    `valid`: pixels free of other reflections (None: all); the end fits use only these (a pixel
    next to the pair's other bar holds some of its light too). `state`, when given, receives the
    background B, plateau P and the fitted outline polygon (patch coordinates) for the second,
    joint pass over touching reflections (`_neighbour_coverage`).

    Steps: the half-level contour (`_blob_outline`) in the blob's frame (`_blob_frame`), split
    into 4 sides fitted by polynomials (`_fit_sides`) that meet at the corners (`_side_corners`),
    its points reassigned to the sides twice (`_reassign_sides`); the sides refined by exact
    coverage samples (`_refine_sides_by_area`), the ends by a pixel model (`_fit_end_model`); the
    fit rejected when the outline is not a clean quad or its area is not the blob's."""
    B, P, pts, nrm, area = _blob_outline(patch, member, opts)
    m, a, b, s, t, groups = _blob_frame(patch, member, B, pts, nrm)
    fits = _fit_sides(s, t, groups, opts)
    cst = _side_corners(fits)
    for _ in range(2):
        groups, unexplained = _reassign_sides(s, t, fits, cst, opts)
        fits = _fit_sides(s, t, groups, opts)
        cst = _side_corners(fits)
    contour_rms = np.array([f[1] for f in fits])
    fits, refined = _refine_sides_by_area(patch, B, P, m, a, b, fits, cst, [nrm[g] for g in groups], opts)
    cst = _side_corners(fits)
    for k in (1, 3):  # ends: a short, sparse edge; fit its line to the pixels around it
        fits[k] = _fit_end_model(patch, B, P, m, a, b, fits, k, max(opts.end_degree, 1), valid=valid)
        refined[k] = True
    cst = _side_corners(fits)
    rms = np.array([f[1] if r else c for f, r, c in zip(fits, refined, contour_rms)])
    if unexplained > opts.max_unexplained:
        raise Reject(f"{100 * unexplained:.0f}% of the outline lies on no side (not a quadrilateral: merged or "
                     "occluded reflection)")
    if rms.max() > opts.max_side_rms_px:
        raise Reject(f"a side is not smooth (fit RMS {rms.max():.2f} px > {opts.max_side_rms_px} px)")
    # area of the fitted curved quad (sides sampled between their corners) against the blob's
    poly = _quad_outline(fits, cst)
    quad_area = 0.5 * abs(np.dot(poly[:, 0], np.roll(poly[:, 1], -1)) - np.dot(poly[:, 1], np.roll(poly[:, 0], -1)))
    if not quad_area > 0 or abs(area / quad_area - 1.0) > opts.max_area_mismatch:
        raise Reject(f"blob area {area:.0f} px disagrees with its fitted quad ({quad_area:.0f} px): merged or "
                     "occluded reflection")
    if state is not None:
        state.update(B=B, P=P, outline=m + poly[:, :1] * a + poly[:, 1:] * b)
    # corner k sits between side k and side k+1; reorder to start at (end-, long-) for readability
    xy = m + cst[:, :1] * a + cst[:, 1:] * b
    xy = np.roll(xy, 1, axis=0)  # (end-, long-), (long-, end+), (end+, long+), (long+, end-)
    return xy, rms, area


def _side_polyline(k, fits, cst, m, a, b, ext=0.0, step=0.1):
    """Side k of a fitted quad sampled from corner k-1 to corner k (extended by `ext` px), in
    patch pixel coordinates."""
    c0, c1 = cst[(k - 1) % 4], cst[k]
    j = 0 if k % 2 == 0 else 1  # long sides are parameterized by s, ends by t
    u0, u1 = c0[j], c1[j]
    n = max(int(abs(u1 - u0 + 2 * ext * np.sign(u1 - u0)) / step), 2)
    u = np.linspace(u0 - ext * np.sign(u1 - u0), u1 + ext * np.sign(u1 - u0), n)
    v = np.polyval(fits[k][0], u)
    st = np.stack([u, v], axis=1) if j == 0 else np.stack([v, u], axis=1)
    return m + st[:, :1] * a + st[:, 1:] * b


def _refine_sides_by_area(patch, B, P, m, a, b, fits, cst, side_normals, opts, valid=None):
    """Exact edge samples from pixel coverage: along a pixel row (or column) that crosses only one
    side, the normalized intensities of the pixels from fully outside to fully inside sum to the
    covered length, so the edge position on that line is m +- (1/2 - sum): exact for a straight
    edge under a box filter whatever its slope (the half-level crossing of the bilinear surface
    errs by up to ~0.08 px with the sub-pixel phase). Sides with too few clean lines (a reflection
    narrower than ~2.5 px) keep their contour fit. Returns (fits, refined flags)."""

    norm = (patch - B) / (P - B)
    H, W = patch.shape
    polys = [_side_polyline(k, fits, cst, m, a, b) for k in range(4)]
    outline = np.concatenate(polys)
    new_fits, refined = list(fits), [False] * 4
    for k in range(4):
        pk = polys[k]
        if len(side_normals[k]) == 0:
            continue
        nk = side_normals[k].mean(axis=0)
        ax = 0 if abs(nk[0]) >= abs(nk[1]) else 1  # solve for x along rows, or y along columns
        q, e = pk[:, 1 - ax], pk[:, ax]
        order = np.argsort(q)
        q, e = q[order], e[order]
        if np.any(np.diff(q) <= 0) or q[-1] - q[0] < 1.0:
            continue
        lines = np.arange(np.ceil(q[0]), np.floor(q[-1]) + 1)
        ec = np.interp(lines, q, e)
        tan = np.clip(np.abs(np.interp(lines, q, np.gradient(e, q))), 0.0, 1.0)
        sigma = -np.sign(nk[ax]) or 1.0  # inward along the line
        h = 0.5 * (1.0 + tan) + 0.05
        inner = np.where(sigma > 0, np.ceil(ec + h), np.floor(ec - h))
        outer = np.where(sigma > 0, np.floor(ec - h - 1.0), np.ceil(ec + h + 1.0))
        count = (np.abs(inner - outer) + 1).astype(int)
        off = np.arange(count.max())
        coord = inner[:, None] - sigma * off[None, :]  # window pixels, inner first
        used = off[None, :] < count[:, None]
        line = np.broadcast_to(lines[:, None], coord.shape)
        xy = np.stack([coord, line], axis=-1) if ax == 0 else np.stack([line, coord], axis=-1)
        in_patch = (xy[..., 0] >= 0) & (xy[..., 0] <= W - 1) & (xy[..., 1] >= 0) & (xy[..., 1] <= H - 1)
        ok = np.all(in_patch | ~used, axis=1)
        # no pixel box of the window may touch another side (incl. 1.5 px past the corners)
        others = np.concatenate([_side_polyline(j, fits, cst, m, a, b, ext=1.5) for j in range(4) if j != k])
        dist, _ = cKDTree(others).query(xy.reshape(-1, 2))
        ok &= np.all((dist.reshape(coord.shape) >= np.sqrt(0.5) + 0.05) | ~used, axis=1)
        ok &= inside_polygon(xy[:, 0, :], outline)  # the innermost pixel is inside the quad
        if ok.sum() == 0:
            continue
        xi = np.clip(xy[..., 0], 0, W - 1).astype(int)
        yi = np.clip(xy[..., 1], 0, H - 1).astype(int)
        S = np.sum(np.where(used, norm[yi, xi], 0.0), axis=1)
        edge = inner + sigma * (0.5 - S)
        pts = np.stack([edge, lines], axis=1) if ax == 0 else np.stack([lines, edge], axis=1)
        pts = pts[ok]
        s_, t_ = (pts - m) @ a, (pts - m) @ b
        if k % 2 == 0:
            deg = fits[k][0].size - 1
            if len(pts) >= deg + 3:
                new_fits[k] = polyfit(s_, t_, deg)
                refined[k] = True
        else:
            deg = fits[k][0].size - 1
            if len(pts) >= deg + 2:
                new_fits[k] = polyfit(t_, s_, deg)
                refined[k] = True
            elif len(pts) >= 1:  # keep the contour's slope, move it onto the exact samples
                c = fits[k][0].copy()
                c[-1] += float(np.mean(s_ - np.polyval(c, t_)))
                new_fits[k] = (c, fits[k][1], fits[k][2])
                refined[k] = True
    return new_fits, refined


def _fit_end_model(patch, B, P, m, a, b, fits, k, degree=1, sub=8, reach=2.5, valid=None):
    """Refit end k (a line s = g(t) in the blob frame) to the pixels within `reach` px of it:
    each pixel is modelled as B + (P - B) x its box-filtered coverage by the quad, the long sides
    held at their (exact-sample) fits, the coverage integrated on a sub x sub grid with a linear
    ramp of one sub-cell per sample (continuous in the parameters). An end is only ~2-6 px long,
    too few lines for the coverage sums, so its slope comes from this small 2-D fit."""
    H, W = patch.shape
    yy, xx = np.mgrid[0:H, 0:W]
    pix = np.stack([xx.ravel(), yy.ravel()], axis=1).astype(np.float64)
    s0, t0 = (pix - m) @ a, (pix - m) @ b
    g = np.concatenate([np.zeros(max(0, degree + 1 - fits[k][0].size)), fits[k][0]])  # the contour may give a constant
    f_lo, f_hi = fits[0][0], fits[2][0]
    near = (np.abs(s0 - np.polyval(g, t0)) < reach) & (t0 > np.polyval(f_lo, s0) - 1.5) & \
        (t0 < np.polyval(f_hi, s0) + 1.5)
    if valid is not None:
        near &= valid.ravel()
    if near.sum() < 6:
        return fits[k]
    offs = (np.arange(sub) + 0.5) / sub - 0.5
    ox, oy = np.meshgrid(offs, offs)
    sp = pix[near][:, None, :] + np.stack([ox.ravel(), oy.ravel()], axis=1)[None]  # (N, S, 2)
    ss, tt = (sp - m) @ a, (sp - m) @ b
    delta = 1.0 / sub

    def ramp(d):
        return np.clip(0.5 + d / delta, 0.0, 1.0)

    sides = ramp(tt - np.polyval(f_lo, ss)) * ramp(np.polyval(f_hi, ss) - tt)
    sign = 1.0 if k == 1 else -1.0  # end+ bounds s from above, end- from below
    data = patch.ravel()[near]

    def resid(c):
        cover = np.mean(sides * ramp(sign * (np.polyval(c, tt) - ss)), axis=1)
        return B + (P - B) * cover - data

    sol = least_squares(resid, g.copy(), method="lm", x_scale=np.maximum(np.abs(g), 0.1), diff_step=1e-4)
    s_end = np.polyval(g, 0.0)
    t_mid = 0.5 * (np.polyval(f_lo, s_end) + np.polyval(f_hi, s_end))  # the end's middle (t = 0 may be off a bent bar)
    if not np.all(np.isfinite(sol.x)) or abs(np.polyval(sol.x, t_mid) - np.polyval(g, t_mid)) > 2.0:
        return fits[k]
    rms = float(np.sqrt(np.mean(sol.fun ** 2)) / (P - B))
    return sol.x, rms, fits[k][2]


def quad_ends(corners: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
    """(k, midpoint of end side (k, k+1), midpoint of end side (k+2, k+3)): the ends are the
    shorter pair of opposite sides."""
    side = np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1)
    k = 0 if side[0] + side[2] < side[1] + side[3] else 1
    return k, 0.5 * (corners[k] + corners[(k + 1) % 4]), 0.5 * (corners[(k + 2) % 4] + corners[(k + 3) % 4])


def perpendicular_width(corners: np.ndarray) -> tuple[float, np.ndarray]:
    """(the quad's mean width across its centre line, that line's unit normal)."""
    k, m0, m1 = quad_ends(corners)
    a = (m1 - m0) / max(float(np.linalg.norm(m1 - m0)), 1e-9)
    n = np.array([-a[1], a[0]])
    w = 0.5 * (abs((corners[(k + 1) % 4] - corners[k]) @ n) + abs((corners[(k + 3) % 4] - corners[(k + 2) % 4]) @ n))
    return float(w), n
