"""The mirror sphere's image circle in one photo (step 1 of lights.detect): radial edge profiles
around a first guess, sub-pixel half-level crossings, a robust circle fit; the hint's circle or the
circle around the reflections when the photo shows no outline."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from ...base.errors import FaceLightError
from ..mirror_sphere import fit_circle


def _otsu(values: np.ndarray, bins: int = 256) -> float:
    lo, hi = np.percentile(values, [0.5, 99.5])
    if not hi > lo:
        return float(hi)
    hist, edges = np.histogram(values, bins=bins, range=(lo, hi))
    mids = 0.5 * (edges[:-1] + edges[1:])
    w0 = np.cumsum(hist)
    w1 = w0[-1] - w0
    m0 = np.cumsum(hist * mids)
    mu0 = m0 / np.maximum(w0, 1)
    mu1 = (m0[-1] - m0) / np.maximum(w1, 1)
    between = w0 * w1 * (mu0 - mu1) ** 2
    return float(mids[int(np.argmax(between))])


def _largest_disc(mask: np.ndarray):
    mask = ndimage.binary_fill_holes(mask)
    lab, n = ndimage.label(mask)
    if n == 0:
        return None
    sizes = ndimage.sum(mask, lab, index=np.arange(1, n + 1))
    k = int(np.argmax(sizes)) + 1
    area = float(sizes[k - 1])
    if area < np.pi * 20 ** 2:
        return None
    cy, cx = ndimage.center_of_mass(lab == k)
    return np.array([cx, cy]), float(np.sqrt(area / np.pi))


def _disc_guess(img: np.ndarray, bright: np.ndarray):
    """First guess of the sphere's disc from the dim image (bars excluded, blurred): pixels clearly
    above the level of the image's border (or, when the border is not background, an Otsu split),
    holes filled, the largest component; None when there is no clear disc (a black sphere)."""
    sm = ndimage.gaussian_filter(img, 3.0)
    edge = np.zeros(img.shape, bool)
    edge[:4], edge[-4:], edge[:, :4], edge[:, -4:] = True, True, True, True
    border = sm[edge & ~bright]
    if border.size > 100:
        bg = float(np.median(border))
        noise = 1.4826 * float(np.median(np.abs(border - bg)))
        floor = 1e-6 * max(float(np.abs(sm).max()), 1e-30)
        thr = bg + max(6.0 * noise, floor)
        guess = _largest_disc((sm > thr) | bright)
        if guess is not None:  # again at 30 % of the way from the background to the disc's level
            c, r = guess
            yy, xx = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
            disc = (np.hypot(xx - c[0], yy - c[1]) < 0.8 * r) & ~bright
            if disc.any():
                thr = max(thr, bg + 0.3 * (float(np.median(sm[disc])) - bg))
                guess = _largest_disc((sm > thr) | bright)
        if guess is not None and 2 * guess[1] < 0.98 * min(img.shape):
            return guess
    vals = sm[~bright]
    if vals.size < 100:
        return None
    thr = _otsu(vals)
    low, high = vals[vals <= thr], vals[vals > thr]
    if high.size < 100 or low.size < 100:
        return None
    noise = 1.4826 * np.median(np.abs(low - np.median(low))) + 1e-12 * max(abs(thr), 1.0)
    if np.median(high) - np.median(low) < 8.0 * noise:
        return None
    return _largest_disc((sm > thr) | bright)


def _edge_points(img, bright, c0, r0, half_width, n_angles, blur=1.0):
    """Sub-pixel sphere-edge points on radial profiles around (c0, r0)."""
    step = 0.25
    radii = np.arange(max(r0 - half_width, 1.0), r0 + half_width + step / 2, step)
    ang = np.linspace(0.0, 2 * np.pi, n_angles, endpoint=False)
    xs = c0[0] + np.cos(ang)[:, None] * radii[None, :]
    ys = c0[1] + np.sin(ang)[:, None] * radii[None, :]
    H, W = img.shape
    inside_img = (xs >= 0) & (xs <= W - 1) & (ys >= 0) & (ys <= H - 1)
    prof = ndimage.map_coordinates(img, [ys.ravel(), xs.ravel()], order=1, mode="nearest").reshape(xs.shape)
    near_bar = ndimage.map_coordinates(ndimage.binary_dilation(bright, iterations=5).astype(np.float64),
                                       [ys.ravel(), xs.ravel()], order=1, mode="constant").reshape(xs.shape) > 0
    ok = inside_img.all(axis=1) & ~near_bar.any(axis=1)
    q = max(radii.size // 5, 2)
    inner = np.median(prof[:, :q], axis=1)
    outer = np.median(prof[:, -q:], axis=1)
    contrast = inner - outer
    noise = 1.4826 * np.median(np.abs(prof[:, -q:] - outer[:, None]), axis=1)
    ok &= np.abs(contrast) > np.maximum(6.0 * noise, 1e-9)
    level = 0.5 * (inner + outer)
    z = (prof - level[:, None]) * np.sign(contrast)[:, None]  # positive inside, negative outside
    # the crossing with the steepest descent (the outline), sub-pixel by linear interpolation
    cross = (z[:, :-1] > 0) & (z[:, 1:] <= 0)
    slope = np.where(cross, z[:, :-1] - z[:, 1:], -np.inf)
    k = np.argmax(slope, axis=1)
    ok &= np.isfinite(slope[np.arange(n_angles), k])
    za, zb = z[np.arange(n_angles), k], z[np.arange(n_angles), k + 1]
    r = radii[k] + step * za / np.where(za - zb != 0, za - zb, 1.0)
    # again with the levels just inside and outside this crossing (the sphere's inside is not flat)
    rows = np.arange(n_angles)

    def lin(rr):  # profile values at radii rr (one per profile), linear interpolation
        x = np.clip((rr - radii[0]) / step, 0.0, radii.size - 1.000001)
        i0 = np.floor(x).astype(int)
        f = x - i0
        return (1 - f) * prof[rows, i0] + f * prof[rows, i0 + 1]

    level = 0.5 * (lin(r - 1.0 - blur) + lin(r + 1.0 + blur))
    z = (prof - level[:, None]) * np.sign(contrast)[:, None]
    cross = (z[:, :-1] > 0) & (z[:, 1:] <= 0) & (np.abs(radii[:-1] - r[:, None]) <= 1.0 + blur)
    slope = np.where(cross, z[:, :-1] - z[:, 1:], -np.inf)
    k = np.argmax(slope, axis=1)
    ok &= np.isfinite(slope[rows, k])
    za, zb = z[rows, k], z[rows, k + 1]
    r = radii[k] + step * za / np.where(za - zb != 0, za - zb, 1.0)
    pts = np.stack([c0[0] + r * np.cos(ang), c0[1] + r * np.sin(ang)], axis=1)
    return pts[ok], n_angles


def _robust_circle(pts):
    c, r = fit_circle(pts)
    keep = np.ones(len(pts), bool)
    for _ in range(4):
        res = np.linalg.norm(pts - c, axis=1) - r
        mad = 1.4826 * np.median(np.abs(res[keep] - np.median(res[keep])))
        new = np.abs(res) <= max(4.0 * mad, 0.3)
        if new.sum() < 10 or np.array_equal(new, keep):
            break
        keep = new
        c, r = fit_circle(pts[keep])
    res = np.linalg.norm(pts[keep] - c, axis=1) - r
    return c, r, float(np.sqrt(np.mean(res ** 2))), int(keep.sum())


def detect_sphere_circle(img: np.ndarray, bright: np.ndarray, hint_circle=None, hint_source: str = "hint") -> dict:
    """The sphere's image circle: {"center", "radius", "source", "edge_points", "rms_px", "note"}.

    source: "outline" (fitted to the image's edge), hint_source ("hint"/"prior", the given
    circle, used when the image shows no outline) or "reflections" (no outline and no hint: the
    smallest circle around the bright reflections; a lower bound only)."""
    # a blur against noise: light first, heavier if the outline is not found (the half-level
    # crossing of a symmetrically blurred edge stays put; the rim's curvature moves it by about
    # blur^2 / (2 radius): 3e-3 px at 1 px blur, 0.03 px at 3 px on a 160 px sphere)
    for blur in (1.0, 3.0):
        sm = ndimage.gaussian_filter(img, blur)
        guess = _disc_guess(sm, bright)
        start = guess
        if hint_circle is not None:
            start = (np.asarray(hint_circle[0], dtype=np.float64), float(hint_circle[1]))
        if start is None:
            continue
        c, r = start
        width = max(0.15 * r, 6.0) if hint_circle is not None else max(0.06 * r, 5.0)
        for half_width in (width, 4.0 + 2.0 * blur):
            n_ang = int(np.clip(2 * np.pi * r / 1.5, 90, 1440))
            pts, n_try = _edge_points(sm, bright, c, r, half_width, n_ang, blur)
            if len(pts) < max(0.25 * n_try, 12):
                break
            c_new, r_new, rms, n_used = _robust_circle(pts)
            if not (np.isfinite(r_new) and abs(r_new - r) < half_width + 1.0):
                break
            c, r = c_new, r_new
        else:
            if rms < 0.5 * blur:
                return {"center": [float(c[0]), float(c[1])], "radius": float(r), "source": "outline",
                        "edge_points": n_used, "rms_px": rms,
                        "note": "" if blur == 1.0 else f"noisy outline: found after a {blur:g} px blur"}
    if hint_circle is not None:
        return {"center": [float(hint_circle[0][0]), float(hint_circle[0][1])], "radius": float(hint_circle[1]),
                "source": hint_source, "edge_points": 0, "rms_px": float("nan"),
                "note": "no sphere outline in the image: the hint's circle is used as given"}
    ys, xs = np.nonzero(bright)
    if xs.size < 3:
        raise FaceLightError("no sphere outline and no bar reflections in the image: cannot place the sphere "
                             "(give a sphere_hint)")
    pts = np.stack([xs, ys], axis=1).astype(np.float64)
    c, r = _enclosing_circle(pts)
    return {"center": [float(c[0]), float(c[1])], "radius": float(r), "source": "reflections",
            "edge_points": 0, "rms_px": float("nan"),
            "note": "no sphere outline and no hint: circle around the reflections (a lower bound; give a sphere_hint)"}


def _enclosing_circle(pts: np.ndarray) -> tuple[np.ndarray, float]:
    """Approximate smallest enclosing circle (iterative farthest-point shrinking; within ~1 %)."""
    c = pts.mean(axis=0)
    for i in range(200):
        d = np.linalg.norm(pts - c, axis=1)
        k = int(np.argmax(d))
        c = c + (pts[k] - c) / (i + 2)
    return c, float(np.linalg.norm(pts - c, axis=1).max())
