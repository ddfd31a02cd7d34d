"""Sphere pixels' footprints on the bars, for calibration (a): the studio around each bar (a ring
median), the grid of cells a bar's point lights stand for, each pixel's footprint area on the
bar's plane and its share of each cell, and one view's light per bar point from them."""

from __future__ import annotations

import numpy as np

from ...base.vectors import unit
from ...geometry.camera import Camera
from ..mirror_pixels import bar_assignment, plane_coords
from ..mirror_sphere import mirror_points
from ..model import Rectangle, grid_columns
from .blurred import COVERAGE_FLOOR, pixel_shares

#: pixels whose reflected ray leaves a light this close to its plane are not trusted (cos θ_emit)
MIN_EMIT_COS = 0.05


#: the ring around a bar's assigned pixels whose median is its background: this many pixel
#: footprints beyond the assignment margin
RING_FOOTPRINTS = 3.0


def ring_background(p, r, omega, val, valid, rects, margin_rad, reach: float = 1.5) -> np.ndarray:
    """(B, 3) the radiance the sphere shows around each bar: the median of the pixels whose reflected
    ray passes that bar nearest, beyond the assignment margin (margin_rad + `reach` footprints) but
    within RING_FOOTPRINTS more; 0 where fewer than 8 such pixels (a black studio gives ~0 anyway).
    A lit studio's reflection (3 % of a bar's radiance) over the margin around a 2 px wide
    reflection made the totals 5-10 % high."""
    iy, ix = np.nonzero(valid)
    foot = np.sqrt(omega[iy, ix])
    near, miss = bar_assignment(p[iy, ix], r[iy, ix], rects, margin_rad + (reach + RING_FOOTPRINTS) * foot)
    ring = (near >= 0) & (miss > margin_rad + reach * foot)
    out = np.zeros((len(rects), val.shape[-1]))
    for k in range(len(rects)):
        sel = ring & (near == k)
        if np.count_nonzero(sel) >= 8:
            out[k] = np.median(val[iy[sel], ix[sel]], axis=0)
    return out


def _cell_weights(lo, hi, rect: Rectangle, count: int) -> np.ndarray:
    """(M, L) share of each footprint's in-plane box [lo, hi] (M, 2) in each point's cell of
    `rect.sample_points(count)`; the edge cells extend outwards, so the shares sum to 1."""
    n_w = grid_columns(count, rect.width, rect.height)
    n_h = count // n_w

    def overlap(a0, a1, size, n):
        edges = (np.arange(n + 1) / n - 0.5) * size
        e0 = np.concatenate([[-np.inf], edges[1:-1]])
        e1 = np.concatenate([edges[1:-1], [np.inf]])
        width = np.maximum(a1 - a0, 1e-12 * size)
        mid = 0.5 * (a0 + a1)
        a0 = np.where(a1 - a0 > 1e-12 * size, a0, mid - 0.5e-12 * size)
        a1 = a0 + width
        ov = np.clip(np.minimum(a1[:, None], e1) - np.maximum(a0[:, None], e0), 0.0, None)
        return ov / width[:, None]  # (M, n)

    ww = overlap(lo[:, 0], hi[:, 0], rect.width, n_w)
    wh = overlap(lo[:, 1], hi[:, 1], rect.height, n_h)
    return (wh[:, :, None] * ww[:, None, :]).reshape(len(lo), n_h * n_w)


def _cell_index(coords, rect: Rectangle, count: int) -> np.ndarray:
    """Index into `rect.sample_points(count)` of the cell holding in-plane coords (a, b)
    (clamped: a ray just outside belongs to the edge cell). sample_points orders rows of
    constant height, width fastest."""
    n_w = grid_columns(count, rect.width, rect.height)
    n_h = count // n_w
    iw = np.clip(np.floor((coords[:, 0] / rect.width + 0.5) * n_w), 0, n_w - 1).astype(np.int64)
    ih = np.clip(np.floor((coords[:, 1] / rect.height + 0.5) * n_h), 0, n_h - 1).astype(np.int64)
    return ih * n_w + iw


def _cell_corners(rect: Rectangle, count: int) -> np.ndarray:
    """(L, 4, 3) corners of each point's cell."""
    n_w = grid_columns(count, rect.width, rect.height)
    n_h = count // n_w
    pts = rect.sample_points(count) - rect.center
    hw, hh = rect.width / n_w / 2, rect.height / n_h / 2
    s = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64)
    off = s[:, :1] * hw * rect.width_axis + s[:, 1:] * hh * rect.height_axis  # (4, 3)
    return rect.center + pts[:, None, :] + off[None]


def cells_seen(cam: Camera, center, radius, rects, count, max_normal_deg=80.0) -> np.ndarray:
    """(B, L): the reflection of every corner of the point's cell is visible in the photo and lies
    away from the sphere's silhouette (sphere normal within `max_normal_deg` of the camera)."""
    corners = np.stack([_cell_corners(r, count) for r in rects])  # (B, L, 4, 3)
    X = corners.reshape(-1, 3)
    P, ok = mirror_points(cam.center, center, radius, X)
    uv = cam.project(P)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= cam.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= cam.height - 1)
    to_cam = unit(cam.center - np.asarray(center, dtype=np.float64))
    ncos = ((P - center) / radius) @ to_cam
    ok &= inside & (ncos >= np.cos(np.deg2rad(max_normal_deg)))
    return ok.reshape(corners.shape[:3]).all(axis=2)


def _footprint_terms(pv, rv, wv, pc, rc, at, rect: Rectangle, points: np.ndarray, footprint: str):
    """For pixels (sphere points pv, reflected rays rv, solid angles wv; `at` their (row, column)
    in the box) given wholly or partly to `rect`: each one's share of each point's cell (n, L),
    its footprint's area on the bar's plane (n,; 0 where untrusted: MIN_EMIT_COS), and how many
    fell back from the exact footprint to the point one (calibrate_from_mirror's `footprint`)."""
    L = len(points)
    ab, _, front = plane_coords(pv, rv, rect)
    cell = _cell_index(ab, rect, L)
    to_sphere = pv - points[cell]
    d2 = np.einsum("ij,ij->i", to_sphere, to_sphere)
    cos_e = (to_sphere @ rect.normal) / np.sqrt(d2)
    good = cos_e > MIN_EMIT_COS
    area_pt = np.where(good, wv * d2 / np.where(good, cos_e, 1.0), 0.0)
    if footprint == "point":
        weights = np.zeros((len(pv), L))
        weights[np.arange(len(pv)), cell] = 1.0
        return weights, area_pt * good, 0
    iy, ix = at
    cab, cfront = [], []
    for (cy, cx) in ((iy, ix), (iy, ix + 1), (iy + 1, ix + 1), (iy + 1, ix)):
        q, _, f_ = plane_coords(pc[cy, cx], rc[cy, cx], rect)
        cab.append(q)
        cfront.append(f_)
    cab = np.stack(cab)  # (4, n, 2)
    ok = np.all(np.stack(cfront), axis=0)
    x_, y_ = cab[..., 0], cab[..., 1]
    shoelace = 0.5 * np.abs(np.sum(x_ * np.roll(y_, -1, axis=0) - np.roll(x_, -1, axis=0) * y_, axis=0))
    ok &= np.isfinite(shoelace) & (shoelace > 0)
    area = np.where(ok, shoelace, area_pt)
    lo = np.where(ok[:, None], cab.min(axis=0), ab)
    hi = np.where(ok[:, None], cab.max(axis=0), ab)
    return _cell_weights(lo, hi, rect, L), area * (good | ok), int(np.sum(~ok))


def bar_contributions(rects, bar, cover, pv, rv, wv, pc, rc, iy, ix, pos, footprint: str, radiance, Lv,
                      pixel_studio, studio, B: int, L: int):
    """One view's light per bar point: each bar's pixels (nearest ray, or its blurred coverage)
    spread over its cells by their footprints, the studio it hides added back. Returns
    (contrib (B, L, 3), the share of each pixel's light some bar took, footprint fallbacks)."""
    terms, fallback = {}, 0
    for k, rect in enumerate(rects):
        near_k = (bar == k) if cover is None else ((bar == k) | (cover[:, k] > COVERAGE_FLOOR))
        sel = np.flatnonzero(near_k)
        if sel.size:
            weights, e, missed = _footprint_terms(pv[sel], rv[sel], wv[sel], pc, rc, (iy[sel], ix[sel]),
                                                  rect, pos[k], footprint)
            terms[k] = (sel, weights, e)
            fallback += missed
    share = pixel_shares(bar, B, cover, radiance)
    contrib = np.zeros((B, L, 3))
    given = np.zeros(len(wv))  # the share of each pixel's light that reaches some bar's total
    for k, (sel, weights, e) in terms.items():
        given[sel] += np.where(e > 0, share[sel, k].mean(axis=1), 0.0)
        # the studio the sphere reflects around the bar is in every assigned pixel too, except
        # where the bar hides it: sum (L - studio) x area, plus the bar's studio over its own
        # area (each cell's share)
        excess = (e[:, None] * share[sel, k]) * (Lv[sel] - pixel_studio[sel])
        contrib[k] = weights.T @ excess + studio[k][None, :] * (rects[k].width * rects[k].height / L)
    return contrib, given, fallback
