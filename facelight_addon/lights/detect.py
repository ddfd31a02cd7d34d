"""Automatic LED-bar corners on mirror-sphere photos: the annotations the paper clicks by hand.

Per view (`detect_view`):
1. The sphere's image circle: radial edge profiles around a first guess (the filled dim disc of
   the image, or `sphere_hint`), sub-pixel crossings of the half level between the sphere's
   inside and outside, robust circle fit. A sphere that shows nothing but the bars (a black
   synthetic render) has no outline: then the hint's circle is used, or, with no hint, the
   smallest circle around the reflections (a lower bound, flagged in the report).
2. Bar reflections: pixels above `detect_fraction` of the image's robust maximum, connected
   components (`scipy.ndimage.label`), tiny ones dropped. Per component: its plateau P and local
   background B, the sub-pixel iso-contour of the bilinear interpolant at B + (P - B)/2 (on a
   grid upsampled by `upsample`, exact for the bilinear surface), the contour points split into 4
   sides by their outward normals against the component's (bent) long axis, each side fitted by a
   low-order polynomial (long sides cubic, ends linear) away from the rounded corners, adjacent
   sides intersected. A component whose outline does not fit 4 smooth sides, or whose area
   disagrees with the fitted quad, is rejected with the reason (merged, occluded, cut by the rim).

Across views (`detect_corners`):
3. Sphere centre from the circles (`lights.solve.fit_sphere_center`); every quad's corners reflected
   on it; an outline SIDE_BY_SIDE_ASPECT times as wide for its height as a bar split into two
   bars of the known width (a blurred pair whose gap filled in); quads clustered across views by
   mean reflected direction (Hungarian assignment per view, gate `match_gate_deg`): the same bar
   reflects in nearly the same direction from every camera. A quad overlapping another bar's in
   its view by more than OVERLAP_PX is a second outline of that light and is dropped there.
4. Corner order per cluster in the bar's frame from the sphere: height axis along the long side,
   towards world +Z (or, for a bar within `horizontal_deg` of horizontal, along Z x m, m the
   direction from the sphere to the bar: to the right as seen from the cameras); normal n = -m
   (towards the sphere); width axis w = h x n, so (w, h, n) is right-handed. Corners follow
   lights.CORNER_SIGNS: (-w/2,-h/2), (+w/2,-h/2), (+w/2,+h/2), (-w/2,+h/2). A view whose corners
   disagree with the others' (rays missing the cluster's triangulated corners) is dropped.
5. Names, in this order of precedence: "annotation" (a partial annotations document: an annotated
   bar names the cluster its corners reflect into), "frame-shading" (the `identify` hook),
   "position-order" (the remaining clusters in rows by elevation, top row first, each row by
   azimuth about +Z counter-clockwise from the cameras' side, take the remaining capture names in
   their capture order), but only where that is certain (names_by_position: a missing bar would
   shift every later name, so a stretch of the order short of bars is left unnamed and said so),
   "elimination" (the one bar left takes the one name left).

Output: `DetectionResult.annotations` in design.md's annotations format (version 1, sphere
circles, corners per camera per bar) and `DetectionResult.report` (per view: circle, blobs found,
rejected and why, timing; per bar: views, naming source, dropped views). docs/corner-detection.md.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import partial
from typing import Callable

import numpy as np
from scipy import ndimage
from scipy.optimize import brentq, least_squares, linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.special import ndtr

from ..base.errors import FaceLightError
from ..base.vectors import unit
from ..geometry.camera import Camera
from .mirror_sphere import fit_circle, reflected_rays, sphere_image_circle
from .model import CORNER_SIGNS
from .solve import fit_sphere_center

ANNOTATIONS_VERSION = 1
NAMING_SOURCES = ("annotation", "frame-shading", "position-order", "elimination")
_COS30 = np.cos(np.radians(30.0))


@dataclass
class DetectOptions:
    detect_fraction: float = 0.25  # blob mask: pixels above this fraction of the robust maximum
    iso_fraction: float = 0.5  # contour level between a blob's background and plateau
    min_area_px: int = 8  # components smaller than this are noise or specks (a 0.9 x 12 px reflection has ~10)
    upsample: int = 4  # contour sampling density (per pixel) on the bilinear surface
    corner_margin_px: float = 1.25  # contour points this close to a corner are not fitted (rounding)
    long_degree: int = 3  # polynomial degree of the long sides (curved on the sphere)
    end_degree: int = 1  # polynomial degree of the short ends
    max_side_rms_px: float = 0.2  # a side fitting worse than this is not a clean edge
    max_unexplained: float = 0.08  # fraction of contour points on no side (away from corners)
    max_area_mismatch: float = 0.15  # |blob area / fitted quad area - 1|
    rim_margin_px: float = 2.0  # a blob this close to the sphere's outline is cut by the rim
    match_gate_deg: float = 3.0  # same bar across views: mean reflected directions this close
    consistency_deg: float = 1.0  # a view's corner ray missing the cluster's corner by more is dropped
    horizontal_deg: float = 5.0  # bars closer than this to horizontal use the Z x m rule
    row_gap_deg: float = 8.0  # position order: a gap in elevation this large starts a new row
    min_views: int = 2  # bars seen in fewer views are reported, not written
    aspect_tolerance: float = 1.6  # angular width/height vs the bar's width/height (bar sizes known)
    touching_rounds: int = 2  # joint passes over touching reflections (0: territory mask only)


class _Reject(Exception):
    """A blob that is not one clean bar reflection (the message is the report's reason)."""


# --- small helpers ---------------------------------------------------------------------------
def _luminance(img: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(img, dtype=np.float64)
    if a.ndim == 3 and a.shape[2] in (1, 3, 4):
        a = a[..., :3].mean(axis=2) if a.shape[2] >= 3 else a[..., 0]
    if a.ndim != 2:
        raise FaceLightError(f"mirror image {name}: expected an (H, W) or (H, W, C) array, got shape {np.shape(img)}")
    if not np.all(np.isfinite(a)):
        raise FaceLightError(f"mirror image {name}: has NaN or infinite pixels")
    return a




def _interp_matrix(n: int, up: int) -> np.ndarray:
    """Linear interpolation from n samples to (n - 1) * up + 1 samples (exact sub-grid)."""
    x = np.arange((n - 1) * up + 1) / up
    i0 = np.minimum(np.floor(x).astype(int), n - 2) if n > 1 else np.zeros(x.size, int)
    f = x - i0
    M = np.zeros((x.size, n))
    M[np.arange(x.size), i0] = 1.0 - f
    if n > 1:
        M[np.arange(x.size), i0 + 1] += f
    return M


def _bilinear_upsample(patch: np.ndarray, up: int) -> np.ndarray:
    """The bilinear interpolant of `patch` on a grid `up` times denser (tensor product)."""
    return _interp_matrix(patch.shape[0], up) @ patch @ _interp_matrix(patch.shape[1], up).T


def iso_contour_points(patch: np.ndarray, level: float, up: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Points (x, y) where the bilinear interpolant of `patch` crosses `level` along the lines of
    a grid `up` times denser (pixel-centre coordinates of the patch), and the outward unit normal
    there (towards lower values). Along a grid line the bilinear surface is linear inside each
    cell, so the crossings are exact for it."""
    z = _bilinear_upsample(patch, up) - level
    gy, gx = np.gradient(z)
    pts, nrm = [], []
    # crossings along rows (between (i, j) and (i, j + 1)), then along columns
    for axis in (1, 0):
        a = z[:, :-1] if axis == 1 else z[:-1, :]
        b = z[:, 1:] if axis == 1 else z[1:, :]
        i, j = np.nonzero((a >= 0) != (b >= 0))
        fa, fb = a[i, j], b[i, j]
        f = fa / (fa - fb)
        if axis == 1:
            x, y = j + f, i.astype(np.float64)
            g = np.stack([(1 - f) * gx[i, j] + f * gx[i, j + 1], (1 - f) * gy[i, j] + f * gy[i, j + 1]], axis=1)
        else:
            x, y = j.astype(np.float64), i + f
            g = np.stack([(1 - f) * gx[i, j] + f * gx[i + 1, j], (1 - f) * gy[i, j] + f * gy[i + 1, j]], axis=1)
        pts.append(np.stack([x, y], axis=1) / up)
        nrm.append(-unit(g))
    return np.concatenate(pts), np.concatenate(nrm)


def _polyfit(x, y, deg, iterations=3):
    """Least-squares polynomial with trimming of gross outliers; returns (coeffs, rms, inliers)."""
    deg = int(min(deg, max(x.size - 1, 0)))
    keep = np.ones(x.size, bool)
    for _ in range(iterations):
        c = np.polyfit(x[keep], y[keep], deg)
        r = y - np.polyval(c, x)
        rms = float(np.sqrt(np.mean(r[keep] ** 2)))
        new = np.abs(r) <= max(3.0 * rms, 0.15)
        if new.sum() <= deg or np.array_equal(new, keep):
            break
        keep = new
    return c, rms, keep


def _pad(coeffs) -> np.ndarray:
    """Polynomial coefficient vectors (highest power first) padded to one (n, deg + 1) array."""
    n = max(max(len(c) for c in coeffs), 1)
    out = np.zeros((len(coeffs), n))
    for i, c in enumerate(coeffs):
        if len(c):
            out[i, n - len(c):] = c
    return out


def _horner(C: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Row i of C evaluated at x[i]."""
    v = np.zeros_like(x, dtype=np.float64)
    for j in range(C.shape[1]):
        v = v * x + C[:, j]
    return v


# --- sphere circle ---------------------------------------------------------------------------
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


# --- bar quads -------------------------------------------------------------------------------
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


def _centre_line(pix: np.ndarray, w: np.ndarray):
    """A thin blob's light (pixel centres (n, 2), weights (n,)) about its centre line: the light's
    mean m, principal axis a and its normal b, each pixel's offset s along a and dt across the line
    (a quadratic in s through the light, a line for blobs under 6 px long), the line's
    coefficients and the light's spread sd across it."""
    m = (pix * w[:, None]).sum(0) / w.sum()
    _, evecs = np.linalg.eigh(np.cov((pix - m).T, aweights=w))
    a = evecs[:, 1]
    b = np.array([-a[1], a[0]])
    s, t = (pix - m) @ a, (pix - m) @ b
    bend = np.polyfit(s, t, 2, w=np.sqrt(w)) if np.ptp(s) > 6 else np.array([0.0, np.polyfit(s, t, 1, w=np.sqrt(w))[0], 0.0])
    dt = t - np.polyval(bend, s)
    return m, a, b, s, dt, bend, float(np.sqrt(np.sum(w * dt * dt) / w.sum()))


def _thin_quad(patch: np.ndarray, member: np.ndarray, opts: DetectOptions,
               state: dict | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """Corners of a reflection too thin for `_fit_quad`'s contour sides (1-3 px wide: no plateau,
    the half-level contour is mostly rounded corners), from the light's moments: the centre line
    (a quadratic fitted through the light across the principal axis), the width from the light's
    spread across it (W^2 = 12 sd^2 - 1 for a 1 px box filter), the length from the light's mass
    over the cross-section's (its median per pixel of length over the middle half), centred on
    the light's mean along the axis. Same return as `_fit_quad` (the side RMS is the centre
    line's). Good to a fraction of a pixel: the outline stage of the light fit refines it."""
    ring = ndimage.binary_dilation(member, iterations=3) & ~ndimage.binary_dilation(member, iterations=1)
    B = float(np.median(patch[ring])) if ring.any() else 0.0
    yy, xx = np.nonzero(ndimage.binary_dilation(member, iterations=1))
    w = np.clip(patch[yy, xx] - B, 0.0, None)
    if not w.sum() > 0:
        raise _Reject("no light above the background")
    pix = np.stack([xx, yy], axis=1).astype(np.float64)
    m, a, b, s, dt, bend, sd = _centre_line(pix, w)
    if sd > THIN_SD_PX:
        raise _Reject(f"too wide for the thin-reflection moments (spread {sd:.2f} px > {THIN_SD_PX} px)")
    width = float(np.sqrt(max(12.0 * sd * sd - 1.0, 0.04)))
    lo = np.floor(s.min())
    mass = np.bincount((s - lo).astype(int), w)
    core = mass[len(mass) // 4 : max(3 * len(mass) // 4, len(mass) // 4 + 1)]
    per_px = float(np.median(core)) if core.size else 0.0
    if not per_px > 0:
        raise _Reject("no cross-section in the middle of the reflection")
    length = float(w.sum() / per_px)
    if length < 3.0 * width:
        raise _Reject(f"not elongated (length {length:.1f} px, width {width:.1f} px)")
    if core.size >= 4 and np.std(core) > 0.35 * per_px:
        raise _Reject("its cross-section varies along it (merged or occluded)")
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


def _fit_quad(patch: np.ndarray, member: np.ndarray, opts: DetectOptions,
              valid: np.ndarray | None = None, state: dict | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """Corners (4, 2) (patch pixel coordinates, cyclic), side RMS (4,), blob area of one component.
    `valid`: pixels free of other reflections (None: all); the end fits use only these (a pixel
    next to the pair's other bar holds some of its light too). `state`, when given, receives the
    background B, plateau P and the fitted outline polygon (patch coordinates) for the second,
    joint pass over touching reflections (`_neighbour_coverage`)."""
    ring = ndimage.binary_dilation(member, iterations=3) & ~ndimage.binary_dilation(member, iterations=1)
    B = float(np.median(patch[ring])) if ring.any() else 0.0
    vals = patch[member]
    P = float(np.percentile(vals, 90))
    P = float(np.median(vals[vals >= B + 0.8 * (P - B)]))
    if not P > B:
        raise _Reject("no plateau above the background")
    level = B + opts.iso_fraction * (P - B)
    pts, nrm = iso_contour_points(patch, level, opts.upsample)
    if len(pts) < 16:
        raise _Reject("outline too short")
    area = float(np.clip((patch - B) / (P - B), 0.0, 1.0)[ndimage.binary_dilation(member, iterations=2)].sum())

    # frame: weighted principal axes of the component, bent centreline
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

    def fit_sides(sel):
        fits = []
        for k, g in enumerate(sel):
            if k % 2 == 0 and g.sum() < 6:
                raise _Reject("a long side of the outline has too few points (not a quadrilateral: merged, "
                              "occluded or too small)")
            if k % 2 == 1 and g.sum() < 2:
                # a short end (a pointed tip on a sheared reflection): start from the outline's
                # extreme; the pixel-model fit of the end (`_fit_end_model`) places it
                fits.append((np.array([s.max() if k == 1 else s.min()]), 0.0, None))
                continue
            if k % 2 == 0:  # long side: t = f(s)
                deg = opts.long_degree if np.ptp(s[g]) > 12 else min(opts.long_degree, 2 if np.ptp(s[g]) > 5 else 1)
                fits.append(_polyfit(s[g], t[g], deg))
            else:  # end: s = g(t)
                deg = opts.end_degree if np.ptp(t[g]) > 0.6 else 0
                fits.append(_polyfit(t[g], s[g], deg))
        return fits

    def corners_of(fits):
        # corner k joins side k and side k+1 (cyclic): (long-, end+), (end+, long+), (long+, end-),
        # (end-, long-); solve s = g(f(s)) by Newton for the 4 corners at once
        lf = _pad([fits[k if k % 2 == 0 else (k + 1) % 4][0] for k in range(4)])
        ef = _pad([fits[(k + 1) % 4 if k % 2 == 0 else k][0] for k in range(4)])
        dl, de = _pad([np.polyder(c) for c in lf]), _pad([np.polyder(c) for c in ef])
        ss = _horner(ef, np.zeros(4))
        for _ in range(30):
            tt = _horner(lf, ss)
            ds = (ss - _horner(ef, tt)) / (1.0 - _horner(de, tt) * _horner(dl, ss))
            ss = ss - ds
            if np.all(np.abs(ds) < 1e-10):
                break
        return np.stack([ss, _horner(lf, ss)], axis=1)  # (s, t)

    fits = fit_sides(groups)
    cst = corners_of(fits)
    for _ in range(2):
        # reassign every contour point to the side it lies on, away from the corners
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
        groups = [near & far_from_corner & (best == k) for k in range(4)]
        fits = fit_sides(groups)
        cst = corners_of(fits)
    contour_rms = np.array([f[1] for f in fits])
    fits, refined = _refine_sides_by_area(patch, B, P, m, a, b, fits, cst, [nrm[g] for g in groups], opts)
    cst = corners_of(fits)
    for k in (1, 3):  # ends: a short, sparse edge; fit its line to the pixels around it
        fits[k] = _fit_end_model(patch, B, P, m, a, b, fits, k, max(opts.end_degree, 1), valid=valid)
        refined[k] = True
    cst = corners_of(fits)
    rms = np.array([f[1] if r else c for f, r, c in zip(fits, refined, contour_rms)])
    if unexplained > opts.max_unexplained:
        raise _Reject(f"{100 * unexplained:.0f}% of the outline lies on no side (not a quadrilateral: merged or "
                      "occluded reflection)")
    if rms.max() > opts.max_side_rms_px:
        raise _Reject(f"a side is not smooth (fit RMS {rms.max():.2f} px > {opts.max_side_rms_px} px)")
    # area of the fitted curved quad (sides sampled between their corners) against the blob's
    poly = []
    for k in range(4):
        c0, c1 = cst[(k - 1) % 4], cst[k]
        if k % 2 == 0:
            ss = np.linspace(c0[0], c1[0], 24)
            poly.append(np.stack([ss, np.polyval(fits[k][0], ss)], axis=1))
        else:
            tt = np.linspace(c0[1], c1[1], 8)
            poly.append(np.stack([np.polyval(fits[k][0], tt), tt], axis=1))
    poly = np.concatenate(poly)
    quad_area = 0.5 * abs(np.dot(poly[:, 0], np.roll(poly[:, 1], -1)) - np.dot(poly[:, 1], np.roll(poly[:, 0], -1)))
    if not quad_area > 0 or abs(area / quad_area - 1.0) > opts.max_area_mismatch:
        raise _Reject(f"blob area {area:.0f} px disagrees with its fitted quad ({quad_area:.0f} px): merged or "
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


def _inside_polygon(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd rule, vectorized over points and polygon edges."""
    x0, y0 = poly[:, 0], poly[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    px, py = pts[:, :1], pts[:, 1:]
    crosses = (y0 > py) != (y1 > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        xi = x0 + (py - y0) * (x1 - x0) / (y1 - y0)
    return np.sum(crosses & (px < xi), axis=1) % 2 == 1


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
        ok &= _inside_polygon(xy[:, 0, :], outline)  # the innermost pixel is inside the quad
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
                new_fits[k] = _polyfit(s_, t_, deg)
                refined[k] = True
        else:
            deg = fits[k][0].size - 1
            if len(pts) >= deg + 2:
                new_fits[k] = _polyfit(t_, s_, deg)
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


@dataclass
class ViewDetection:
    camera: str
    circle: dict
    quads: list[Quad]
    blobs: list[dict]  # one record per component: id, centroid, area, status, reason
    time_s: float
    reference_level: float
    blur_px: float | None = None  # the blur the reflections' ends show (None: too few ends to tell)


def _hint_circle(cam: Camera | None, sphere_hint, sphere_radius: float | None):
    """(centre, radius, source) for this view from a sphere_hint, or None."""
    if sphere_hint is None or cam is None:
        return None
    if isinstance(sphere_hint, dict) and "center" in sphere_hint and np.size(sphere_hint["center"]) == 3:
        if not sphere_radius:
            raise FaceLightError("sphere_hint gives a world centre but the sphere radius is unknown")
        c, r = sphere_image_circle(cam, np.asarray(sphere_hint["center"], dtype=np.float64), sphere_radius)
        if not np.isfinite(r):
            return None
        return c, r, "prior"
    if isinstance(sphere_hint, dict) and cam.name in sphere_hint:
        h = sphere_hint[cam.name]
        try:
            c = np.asarray(h["center"], dtype=np.float64).reshape(2)
            r = float(h["radius"])
        except (KeyError, TypeError, ValueError):
            raise FaceLightError(f"sphere_hint.{cam.name} must be {{'center': [u, v], 'radius': r}}") from None
        if not (np.all(np.isfinite(c)) and r > 0):
            raise FaceLightError(f"sphere_hint.{cam.name} has a non-finite centre or a radius <= 0")
        return c, r, "hint"
    return None


def detect_view(img: np.ndarray, cam: Camera | None = None, *, name: str | None = None, sphere_hint=None,
                sphere_radius: float | None = None, options: DetectOptions | None = None) -> ViewDetection:
    """Sphere circle and bar-reflection quads of one mirror photo (see the module docstring)."""
    opts = options or DetectOptions()
    name = name or (cam.name if cam is not None else "image")
    t0 = time.perf_counter()
    lum = _luminance(img, name)
    if cam is not None and lum.shape != (cam.height, cam.width):
        raise FaceLightError(f"mirror image {name}: is {lum.shape[1]}x{lum.shape[0]}, camera is {cam.width}x{cam.height}")
    ref = float(ndimage.median_filter(lum, size=3).max())
    if not ref > 0:
        raise FaceLightError(f"mirror image {name}: is black (no bar reflections)")
    bright = lum > opts.detect_fraction * ref
    hint = _hint_circle(cam, sphere_hint, sphere_radius)
    circle = detect_sphere_circle(lum, bright, None if hint is None else hint[:2],
                                  "hint" if hint is None else hint[2])
    lab, n = ndimage.label(bright)
    lab, n = _split_merged(lum, lab, n, opts)
    lab, n = _split_thin_pairs(lum, lab, n, opts)
    slices = ndimage.find_objects(lab)
    quads, blobs, states = [], [], {}
    cc, rr = np.asarray(circle["center"]), circle["radius"]
    H, W = lum.shape
    for k, sl in enumerate(slices, start=1):
        y0, y1 = max(sl[0].start - 4, 0), min(sl[0].stop + 4, H)
        x0, x1 = max(sl[1].start - 4, 0), min(sl[1].stop + 4, W)
        member = lab[y0:y1, x0:x1] == k
        area = int(member.sum())
        yy, xx = np.nonzero(member)
        cen = [float(xx.mean() + x0), float(yy.mean() + y0)]
        rec = {"blob": k, "centroid": cen, "area_px": area, "status": "rejected", "reason": ""}
        blobs.append(rec)
        if area < opts.min_area_px:
            rec["reason"] = f"tiny ({area} px < {opts.min_area_px})"
            continue
        if sl[0].start == 0 or sl[1].start == 0 or sl[0].stop == H or sl[1].stop == W:
            rec["reason"] = "touches the image border"
            continue
        if circle["source"] in ("outline", "hint", "prior"):
            d = np.hypot(xx + x0 - cc[0], yy + y0 - cc[1]).max()
            if d > rr - opts.rim_margin_px:
                rec["reason"] = "cut by the sphere's outline (reflection at the rim)"
                continue
        patch = lum[y0:y1, x0:x1].copy()
        keep = ndimage.binary_dilation(member, iterations=2)
        others = (lab[y0:y1, x0:x1] > 0) & ~member
        touching = bool(np.any(keep & ndimage.binary_dilation(others, iterations=2)))
        if touching:
            # a neighbour close by (the other bar of a pair, often < 2 px away): each pixel goes to
            # the nearer component (Euclidean), so this bar keeps its own edge pixels
            d_own = ndimage.distance_transform_edt(~member)
            d_other = ndimage.distance_transform_edt(~others)
            keep &= d_own <= d_other
            valid = d_other > 1.0  # not next to a pixel of the other reflection
        else:
            valid = None
        ring_level = np.median(patch[~ndimage.binary_dilation(member, iterations=2) & ~others]) if np.any(
            ~keep) else 0.0
        patch[~keep] = ring_level
        state = {}
        try:
            corners, rms, a_px = _fit_quad(patch, member, opts, valid, state)
        except _Reject as err:
            try:  # a reflection too thin for the contour's sides: its corners from moments
                corners, rms, a_px = _thin_quad(patch, member, opts, state)
                rec["method"] = "moments (thin reflection: " + str(err).split(" (")[0] + ")"
            except _Reject as thin_err:
                rec["reason"] = f"{err}; {thin_err}"
                continue
        except (np.linalg.LinAlgError, ValueError) as err:
            rec["reason"] = f"quad fit failed ({type(err).__name__})"
            continue
        corners = corners + np.array([x0, y0])
        rec["status"] = "accepted"
        rec["side_rms_px"] = [float(v) for v in rms]
        quads.append(Quad(corners, np.array(cen), a_px, rms, k))
        state.update(box=(y0, y1, x0, x1), touching=touching, rec=rec, quad=len(quads) - 1,
                     outline=state["outline"] + np.array([x0, y0]))
        states[k] = state
    _refit_touching(lum, lab, states, quads, opts, opts.touching_rounds)
    blur = view_blur(lum, quads)
    if blur is not None and blur >= DEBLUR_MIN_PX:
        _deblur_widths(lum, lab, states, quads, blur)
    return ViewDetection(name, circle, quads, blobs, time.perf_counter() - t0, ref, blur)


def _refit_touching(lum, lab, states: dict, quads: list, opts: DetectOptions, rounds: int = 2) -> None:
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
                corners, rms, a_px = _fit_quad(patch, member, opts, None, new_state)
            except (_Reject, np.linalg.LinAlgError, ValueError):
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


def _quad_ends(corners: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
    """(k, midpoint of end side (k, k+1), midpoint of end side (k+2, k+3)): the ends are the
    shorter pair of opposite sides."""
    side = np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1)
    k = 0 if side[0] + side[2] < side[1] + side[3] else 1
    return k, 0.5 * (corners[k] + corners[(k + 1) % 4]), 0.5 * (corners[(k + 2) % 4] + corners[(k + 3) % 4])


def _end_spread(lum: np.ndarray, corners: np.ndarray) -> list[float]:
    """How far each end's light falls off along the reflection (px): the photo on the centre line
    from 4 px inside to 4 px beyond the end, fitted by B + A Phi(-(s - s0) / spread). Blur and the
    pixels' box filter add in quadrature (a blurred box-filtered step); the end's rounding by a
    thin bar's width does not enter, as it would across the reflection."""
    _, m0, m1 = _quad_ends(corners)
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


def _perpendicular_width(corners: np.ndarray) -> tuple[float, np.ndarray]:
    """(the quad's mean width across its centre line, that line's unit normal)."""
    k, m0, m1 = _quad_ends(corners)
    a = (m1 - m0) / max(float(np.linalg.norm(m1 - m0)), 1e-9)
    n = np.array([-a[1], a[0]])
    w = 0.5 * (abs((corners[(k + 1) % 4] - corners[k]) @ n) + abs((corners[(k + 3) % 4] - corners[(k + 2) % 4]) @ n))
    return float(w), n


#: an outline at least this many times as wide (angularly, for its height) as one bar holds two
#: bars side by side (a pair with its gap blurred shut: 3.7-4.5x on the rig matrix's 1 px blur
#: row; one blurred bar comes to 1.6-2x)
SIDE_BY_SIDE_ASPECT = 2.5


#: only an outline at least this share of the bars' median angular height is split
FULL_HEIGHT_SHARE = 0.75


def _angular_sides(r: np.ndarray) -> tuple[float, float, int]:
    """(mean chord of the ends, mean chord of the long sides, k) of a quad's reflected
    directions r (4, 3) in cyclic order; its ends are sides k -> k+1 and k+2 -> k+3."""
    side = np.linalg.norm(np.roll(r, -1, axis=0) - r, axis=1)
    k = 0 if side[0] + side[2] < side[1] + side[3] else 1
    return 0.5 * (side[k] + side[(k + 2) % 4]), 0.5 * (side[(k + 1) % 4] + side[(k + 3) % 4]), k


def _split_side_by_side(corners: np.ndarray, r: np.ndarray, bar_aspect: float) -> list[np.ndarray] | None:
    """Two quads for an outline around two bars side by side (corners (4, 2) in the image, r
    their reflected directions), or None for an outline of one bar. Each bar keeps one outer
    long side of the outline and is one bar's width across, the width a share of the outline's
    (the bars' known aspect over the outline's angular aspect), taken along both ends."""
    across, along, k = _angular_sides(r)
    aspect = across / max(along, 1e-12)
    if aspect < SIDE_BY_SIDE_ASPECT * bar_aspect:
        return None
    f = bar_aspect / aspect
    q = np.roll(np.asarray(corners, dtype=np.float64), -k, axis=0)  # ends: 0 -> 1 and 2 -> 3
    first = np.array([q[0], q[0] + f * (q[1] - q[0]), q[3] + f * (q[2] - q[3]), q[3]])
    second = np.array([q[1] + f * (q[0] - q[1]), q[1], q[2], q[2] + f * (q[3] - q[2])])
    return [first, second]


def _strip_overlap(qa: np.ndarray, qb: np.ndarray) -> tuple[float, float]:
    """How two quads of one view overlap: (across the wider one's centre line, px; along it, as
    a share of the shorter one's length). Two bars' reflections never share pixels beyond their
    edges' rounding; touching ones overlap by about 0 px."""
    if _perpendicular_width(qa)[0] < _perpendicular_width(qb)[0]:
        qa, qb = qb, qa
    k, m0, m1 = _quad_ends(qa)
    length = float(np.linalg.norm(m1 - m0))
    a = (m1 - m0) / max(length, 1e-9)
    n = np.array([-a[1], a[0]])
    pa, pb = (qa - m0) @ n, (qb - m0) @ n
    across = float(min(pa.max(), pb.max()) - max(pa.min(), pb.min()))
    sa, sb = (qa - m0) @ a, (qb - m0) @ a
    along = float(min(sa.max(), sb.max()) - max(sa.min(), sb.min()))
    return across, along / max(min(np.ptp(sa), np.ptp(sb)), 1e-9)


#: quads of one view overlapping by more than this across are two outlines of one light: the
#: sample's touching pairs come to -0.19 px at most, the matrix's merged outlines to 0.56-0.73 px
OVERLAP_PX = 0.25


def _drop_overlapping_quads(bars: list, min_overlap_px: float = OVERLAP_PX) -> list[str]:
    """A quad that shares pixels with another bar's quad in the same view is a second outline of
    light already claimed (seen on the rig matrix's 1 px blur row: a pair's merged outline, 1.6 to
    2.9 px from both of the pair's own quads in two views, clustered into a 33rd "bar" that then
    took a position name and shifted every name after it). Of two overlapping quads the one of
    the bar seen in fewer views is dropped there; returns the report's lines."""
    notes = []
    views = sorted({v for b in bars for v in b.corners})
    for v in views:
        held = sorted((i for i, b in enumerate(bars) if v in b.corners), key=lambda i: -len(bars[i].corners))
        for x, i in enumerate(held):
            for j in held[x + 1:]:
                if v not in bars[i].corners or v not in bars[j].corners:
                    continue
                across, along = _strip_overlap(bars[i].corners[v], bars[j].corners[v])
                if across > min_overlap_px and along > 0.5:
                    bars[j].corners.pop(v)
                    bars[j].dropped[v] = (f"overlaps the quad of a bar seen in {len(bars[i].corners)} views by "
                                          f"{across:.1f} px (a second outline of that light)")
                    notes.append(f"{v}: a quad overlapping another bar's by {across:.1f} px was dropped")
    return notes


def _widened(corners: np.ndarray, width: float) -> np.ndarray:
    """The quad with each end scaled about its midpoint to `width` across the centre line."""
    k, m0, m1 = _quad_ends(corners)
    w, _ = _perpendicular_width(corners)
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


def _deblur_widths(lum, lab, states: dict, quads: list, blur: float) -> None:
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
        contour, n = _perpendicular_width(q.corners)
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
        *_, sd = _centre_line(pix, w)
        gap = None
        if st["touching"]:  # the nearest other reflection beside this one, across its centre line
            _, m0, m1 = _quad_ends(q.corners)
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


def _split_merged(lum: np.ndarray, lab: np.ndarray, n: int, opts: DetectOptions) -> tuple[np.ndarray, int]:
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


def _split_thin_pairs(lum: np.ndarray, lab: np.ndarray, n: int, opts: DetectOptions) -> tuple[np.ndarray, int]:
    """Split components that are two parallel thin reflections side by side (the two bars of a
    pair, 1-2.5 px wide and < 1 px apart): no pixel reaches a plateau, so _split_merged's cores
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
        _, _, _, s_, dt, _, sd = _centre_line(pix, w)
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


# --- across views: clusters, corner order, names ------------------------------------------
@dataclass
class DetectedBar:
    """One bar found across views: its corners per camera in the annotation order."""

    name: str | None
    corners: dict[str, np.ndarray]  # camera -> (4, 2) pixels, corner i = CORNER_SIGNS[i]
    directions: np.ndarray  # (4, 3) consensus reflected directions of the corners (from the sphere)
    naming: str | None  # "annotation", "frame-shading", "position-order" or None (unnamed)
    corner_order: str  # "rule" (height up, right-handed) or "annotation"
    dropped: dict[str, str] = field(default_factory=dict)  # camera -> why its quad was not used
    unplaced: str | None = None  # why position order left it unnamed (names_by_position)


@dataclass
class DetectionResult:
    annotations: dict  # design.md annotations format (version 1)
    report: dict
    bars: list[DetectedBar]
    views: dict[str, ViewDetection]
    sphere_center: np.ndarray


def _quad_rays(cam, corners, center, radius):
    p, _, r, hit = reflected_rays(cam, np.asarray(corners, dtype=np.float64), center, radius)
    return p, r, bool(np.all(hit))


def _angle(a, b):
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def _order_quad(r: np.ndarray, w: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, float]:
    """Permutation of a quad's 4 cyclic corners (reflected directions r (4, 3)) into the
    CORNER_SIGNS order of the frame (w, h), and its score margin (best vs second best, 0..2)."""
    loc = np.stack([r @ w, r @ h], axis=1)
    loc = loc - loc.mean(axis=0)
    loc = loc / np.maximum(np.abs(loc).max(axis=0), 1e-12)
    perms = [np.roll(np.arange(4), -k) for k in range(4)] + [np.roll(np.arange(4)[::-1], -k) for k in range(4)]
    score = np.array([np.sum(loc[p] * CORNER_SIGNS * 2) for p in perms]) / 4.0
    order = np.argsort(score)[::-1]
    return perms[order[0]], float(score[order[0]] - score[order[1]])


def _bar_frame(m: np.ndarray, h_hint: np.ndarray, horizontal_deg: float):
    """(w, h, n) of a bar seen in direction m from the sphere: n = -m; h along the long side,
    towards +Z, or along Z x m for a bar within horizontal_deg of horizontal; w = h x n."""
    n = -m
    h = h_hint - (h_hint @ n) * n
    h /= np.linalg.norm(h)
    z = np.array([0.0, 0.0, 1.0])
    ref = z if abs(h @ z) > np.sin(np.radians(horizontal_deg)) else np.cross(z, m)
    if h @ ref < 0:
        h = -h
    w = np.cross(h, n)
    w /= np.linalg.norm(w)
    return w, np.cross(n, w), n


def position_key(ms: np.ndarray, cam_dir: np.ndarray, row_gap_deg: float) -> np.ndarray:
    """Position order of directions ms (K, 3): rows by elevation (top first, a new row at a gap
    of row_gap_deg), each row by azimuth about +Z counter-clockwise from the cameras' side."""
    ref = np.array([cam_dir[0], cam_dir[1], 0.0])
    ref = ref / np.linalg.norm(ref) if np.linalg.norm(ref) > 1e-9 else np.array([0.0, -1.0, 0.0])
    left = np.cross([0.0, 0.0, 1.0], ref)
    az = np.degrees(np.arctan2(ms @ left, ms @ ref))
    el = np.degrees(np.arcsin(np.clip(ms[:, 2], -1, 1)))
    by_el = np.argsort(-el)
    row = np.zeros(len(ms), int)
    gaps = np.diff(-el[by_el]) > row_gap_deg
    row[by_el] = np.concatenate([[0], np.cumsum(gaps)])
    return np.lexsort((az, row))  # indices in position order


def names_by_position(dirs: np.ndarray, anchors: dict[int, str], bar_names: list[str], cam_dir: np.ndarray,
                      row_gap_deg: float) -> tuple[dict[int, tuple[str, str]], dict[int, str], list[str]]:
    """Position-order names for the bars of directions `dirs` (K, 3) that `anchors` ({index:
    name}, named by annotation or frame shading) leaves unnamed, only where the names are certain.

    The rule (position_key) names bar j of the position order bar_names[j] only if every bar is
    found: one bar missing anywhere before j shifts every later name by one, silently. So the
    anchors and the two ends of the order cut it into intervals; in an interval holding as many
    bars as names the bars take them in order, and in one holding fewer bars than names (a bar
    missing, but not known where) they are refused. An interval with more bars than names (the
    capture's bar list does not follow the rule) refuses every position name. A single bar left with a
    single name left takes it by elimination. Returns ({index: (name, "position-order" or
    "elimination")}, {index: why refused}, warnings); a bar named when it is the only one left
    beside anchors is "elimination"."""
    K = len(dirs)
    free = [i for i in range(K) if i not in anchors]
    if not free:
        return {}, {}, []
    q_of = {n: q for q, n in enumerate(bar_names)}
    anchored = set(anchors.values())
    names_left = [n for n in bar_names if n not in anchored]
    source = "elimination" if len(free) == 1 and anchors else "position-order"
    if len(free) == 1 and len(names_left) == 1:
        return {free[0]: (names_left[0], source)}, {}, []
    order = position_key(np.asarray(dirs, dtype=np.float64), cam_dir, row_gap_deg)
    pos = np.empty(K, int)
    pos[order] = np.arange(K)
    cuts = [(-1, -1, "the start")] + sorted((int(pos[i]), q_of[n], n) for i, n in anchors.items()) + \
        [(K, len(bar_names), "the end")]
    bad = [(a[2], b[2]) for a, b in zip(cuts, cuts[1:]) if b[1] - a[1] < b[0] - a[0]]
    if bad:
        why = (f"the bars named by annotation or frame shading contradict the position order (more bars than names "
               f"between {bad[0][0]} and {bad[0][1]}): the capture's bar list is not in position order (or a "
               "detected bar is a piece of one), so no bar is named by position")
        return {}, {i: why for i in free}, [why]
    names: dict[int, tuple[str, str]] = {}
    refused: dict[int, str] = {}
    warnings = []
    for a, b in zip(cuts, cuts[1:]):
        between = [int(order[j]) for j in range(a[0] + 1, b[0])]
        if not between:
            continue
        if b[1] - a[1] == b[0] - a[0]:
            for j, i in zip(range(a[0] + 1, b[0]), between):
                names[i] = (bar_names[a[1] + j - a[0]], source)
            continue
        cand = bar_names[a[1] + 1:b[1]]
        why = (f"only {len(between)} bars found between {a[2]} and {b[2]} of the position order for the "
               f"{len(cand)} names {', '.join(cand)}: position order cannot say which bar is missing, so none is named; "
               "annotate one of them")
        refused.update({i: why for i in between})
        warnings.append(why)
    return names, refused, warnings


def _sphere_hint_check(sphere_hint, cameras):
    if sphere_hint is None:
        return
    if not isinstance(sphere_hint, dict):
        raise FaceLightError("sphere_hint must be {'center': [x, y, z]} (world) or {camera: {'center': [u, v], "
                             "'radius': r}}")
    if "center" in sphere_hint:
        c = np.asarray(sphere_hint["center"], dtype=np.float64)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise FaceLightError("sphere_hint.center must be 3 finite numbers (world metres)")
    else:
        names = {c.name for c in cameras}
        unknown = [k for k in sphere_hint if k not in names]
        if unknown:
            raise FaceLightError(f"sphere_hint names camera {unknown[0]!r}, which the capture lacks")


#: the sphere placed from the reflections alone is moved in steps of these sizes (m) along the
#: world axes while more views' quads agree (see _search_sphere)
SPHERE_SEARCH_STEPS_M = (0.016, 0.008, 0.004, 0.002, 0.001, 0.0005)


def _agreeing_quads(bars: list[DetectedBar], min_views: int) -> int:
    """The (view, bar) quads of the bars that enough views agree on, each bar counted by its
    views squared: one bar split into two clusters of 5 views scores 50, whole 100."""
    return sum(len(b.corners) ** 2 for b in bars if len(b.corners) >= min_views)


def _search_sphere(c0: np.ndarray, assemble: Callable, opts: DetectOptions):
    """The sphere centre near `c0` at which the most views' quads agree across views, by a
    compass search along the world axes (SPHERE_SEARCH_STEPS_M, each step kept while it gains
    quads). With no outline the circles around the reflections place the sphere several mm off
    (on the rig matrix's dark studio 7 mm, and 5 mm of error already cost 5 of 32 bars): the
    reflected quads then miss each other across views. The count of agreeing quads is the
    measure (_agreeing_quads, which also prefers one cluster per bar to two), as the quads'
    corners themselves are good to a tenth of a pixel. On the dark studio the sphere lands
    0.35 mm from the truth and every bar is found (23 of 32 before), in 49 trials, +13 s. Returns
    the centre, its bars and a line for the report."""
    c = np.asarray(c0, dtype=np.float64).copy()
    bars = assemble(c, record=False)
    best = start = _agreeing_quads(bars, opts.min_views)
    evaluations = 1
    for step in SPHERE_SEARCH_STEPS_M:
        moved = True
        while moved:
            moved = False
            for axis in range(3):
                for sign in (1.0, -1.0):
                    trial = c.copy()
                    trial[axis] += sign * step
                    b = assemble(trial, record=False)
                    evaluations += 1
                    score = _agreeing_quads(b, opts.min_views)
                    if score > best:
                        c, bars, best, moved = trial, b, score, True
    bars = assemble(c)
    shift = 1e3 * float(np.linalg.norm(c - c0))
    return c, bars, (f"the sphere was then moved {shift:.1f} mm to where the most views' quads agree across views "
                     f"(agreement {start} -> {best}, the sum over bars of their views squared; {evaluations} trials)")


@dataclass
class _CrossViews:
    """What the cross-view stage works on: every view's quads, the cameras, the sphere's radius
    and the bars' sizes, with the gates derived from them."""

    views: dict
    cams: dict
    sphere_radius: float
    bar_sizes: list | None
    opts: DetectOptions

    @property
    def gate(self) -> float:
        return float(np.radians(self.opts.match_gate_deg))

    @property
    def bar_aspect(self) -> float | None:
        """One bar's width/height, when every bar has about the same (two side by side in one
        outline are split at it; _split_side_by_side)."""
        if self.bar_sizes is None:
            return None
        ar = np.array([float(w_) / float(h_) for w_, h_ in self.bar_sizes])
        return float(np.median(ar)) if ar.max() <= 1.2 * ar.min() else None

    @property
    def aspect_range(self) -> tuple[float, float] | None:
        if self.bar_sizes is None:
            return None
        ar = [float(w_) / float(h_) for w_, h_ in self.bar_sizes]
        return (min(ar), max(ar))


def _reflected_quads(scene: "_CrossViews", c_sphere, record: bool) -> list[tuple]:
    """Every accepted quad's corners reflected on the sphere at `c_sphere`, two bars side by side
    in one outline split first: [(view, quad index, p (4, 3), r (4, 3), mean direction, corners
    (4, 2))]. `record`: mark the quads whose rays miss the sphere in the views' reports."""
    views, cams, sphere_radius, bar_aspect = scene.views, scene.cams, scene.sphere_radius, scene.bar_aspect
    # reflected directions of every accepted quad
    items = []  # (view, quad index, p (4,3), r (4,3), mean direction, corners (4,2))
    rayed = []
    for vname, vd in views.items():
        for qi, q in enumerate(vd.quads):
            p, r, ok = _quad_rays(cams[vname], q.corners, c_sphere, sphere_radius)
            rec = next(b for b in vd.blobs if b["blob"] == q.blob)
            if not ok:
                if record:
                    rec.update(status="rejected", reason="a corner's ray misses the sphere (sphere misplaced?)")
                continue
            rayed.append((vname, qi, q, rec, p, r))
    # a bar's typical angular height: a wide outline that is also short is a piece of a bar
    # (cut by the rim or an occluder), not two bars side by side
    full_height = float(np.median([_angular_sides(r)[1] for *_, r in rayed])) if rayed else 0.0
    for vname, qi, q, rec, p, r in rayed:
        halves = None
        if bar_aspect and _angular_sides(r)[1] >= FULL_HEIGHT_SHARE * full_height:
            halves = _split_side_by_side(q.corners, r, bar_aspect)
        if halves is None:
            items.append((vname, qi, p, r, unit(r.mean(axis=0)), q.corners))
            continue
        if record:
            rec["note"] = "two bars side by side in one outline: split at the bars' known width"
        for half in halves:
            p, r, ok = _quad_rays(cams[vname], half, c_sphere, sphere_radius)
            if ok:
                items.append((vname, qi, p, r, unit(r.mean(axis=0)), half))
    return items


def _cluster_quads(scene: "_CrossViews", items: list[tuple]) -> list[dict]:
    """The reflected quads clustered across views: [{"sum": (3,), "members": {view: item
    index}, "point": (3,)}]."""
    views, bar_sizes, gate = scene.views, scene.bar_sizes, scene.gate
    # clusters: views with the most quads first, Hungarian assignment of each view's quads. A
    # cluster is a point in space (its quads' centre rays intersected, or one ray at the depth
    # where the bar's height subtends the quad's length): the same bar's mean reflected direction
    # differs between views by the parallax over the sphere (~1.4° for a 5 cm sphere at 1 m),
    # about half the angle between the two bars of a pair, so directions alone mixed up pairs
    bar_height = float(np.median([max(w_, h_) for w_, h_ in bar_sizes])) if bar_sizes else None

    def centre_ray(it):
        p_, r_ = it[2], it[3]
        e = np.linalg.norm(np.roll(r_, -1, axis=0) - r_, axis=1)
        if e[0] + e[2] > e[1] + e[3]:
            ang = _angle(unit(r_[1] + r_[2]), unit(r_[3] + r_[0]))
        else:
            ang = _angle(unit(r_[2] + r_[3]), unit(r_[0] + r_[1]))
        depth = bar_height / max(float(ang), 1e-6) if bar_height else 1.0
        return p_.mean(axis=0), it[4], depth

    def cluster_point(cl):
        rays = [centre_ray(items[i]) for i in cl["members"].values()]
        if len(rays) == 1:
            o, d, depth = rays[0]
            return o + depth * d
        # nearly parallel rays (the sphere is a short baseline) leave the depth loose: a weak pull
        # towards the depths the bar's height gives holds it
        prior = np.mean([o + depth * d for o, d, depth in rays], axis=0)
        A = 0.05 * len(rays) * np.eye(3)
        b = A @ prior
        for o, d, _ in rays:
            Pm = np.eye(3) - np.outer(d, d)
            A += Pm
            b += Pm @ o
        return np.linalg.solve(A, b)

    clusters: list[dict] = []  # {"sum": (3,), "members": {view: item index}, "point": (3,)}
    order_views = sorted(views, key=lambda v: -len(views[v].quads))
    for vname in order_views:
        idx = [i for i, it in enumerate(items) if it[0] == vname]
        if not idx:
            continue
        if clusters:
            X = np.stack([c["point"] for c in clusters])
            O = np.stack([items[i][2].mean(axis=0) for i in idx])
            D = np.stack([items[i][4] for i in idx])
            cost = _angle(D[:, None, :], unit(X[None, :, :] - O[:, None, :]))
            rows, cols = linear_sum_assignment(np.where(cost < gate, cost, 1e3))
            taken = {}
            for r_, c_ in zip(rows, cols):
                if cost[r_, c_] < gate:
                    taken[r_] = c_
        else:
            taken = {}
        for j, i in enumerate(idx):
            if j in taken:
                cl = clusters[taken[j]]
                cl["members"][vname] = i
                cl["sum"] = cl["sum"] + items[i][4]
            else:
                cl = {"sum": items[i][4].copy(), "members": {vname: i}}
                clusters.append(cl)
            cl["point"] = cluster_point(cl)
    return clusters


def _bar_of_cluster(scene: "_CrossViews", cl: dict, items: list[tuple], c_sphere) -> DetectedBar:
    """One cluster as a bar: its frame from the sphere, each view's corners in the CORNER_SIGNS
    order, and the views dropped (ambiguous order, wrong aspect, disagreeing corners) with why."""
    opts, aspect_range = scene.opts, scene.aspect_range
    m = unit(cl["sum"])
    # height axis hint: from one end's middle to the other's, along the quad's longer sides
    hs = []
    for vname, i in cl["members"].items():
        r = items[i][3]
        e = np.linalg.norm(np.roll(r, -1, axis=0) - r, axis=1)  # side k: corner k -> k+1
        if e[0] + e[2] > e[1] + e[3]:  # sides 0 and 2 are the long ones: ends are sides 1 and 3
            h = 0.5 * (r[1] + r[2]) - 0.5 * (r[3] + r[0])
        else:
            h = 0.5 * (r[2] + r[3]) - 0.5 * (r[0] + r[1])
        if hs and h @ hs[0] < 0:
            h = -h
        hs.append(h)
    w_ax, h_ax, n_ax = _bar_frame(m, np.sum(hs, axis=0), opts.horizontal_deg)
    per_view, dirs, origins, dropped = {}, {}, {}, {}
    for vname, i in cl["members"].items():
        perm, margin = _order_quad(items[i][3], w_ax, h_ax)
        if margin < 0.2:
            dropped[vname] = "corner order ambiguous (square-looking reflection)"
            continue
        rk = items[i][3][perm]
        if aspect_range is not None:
            ratio = _angular_aspect(rk)
            lo_r, hi_r = aspect_range[0] / opts.aspect_tolerance, aspect_range[1] * opts.aspect_tolerance
            if not (lo_r <= ratio <= hi_r):
                dropped[vname] = (f"angular width/height {ratio:.3f} far from the bars' "
                                  f"{aspect_range[0]:.3f}..{aspect_range[1]:.3f} (merged or cut reflection)")
                continue
        per_view[vname] = items[i][5][perm]
        dirs[vname], origins[vname] = rk, items[i][2][perm]
    # consistency: each view's corner rays against the corners triangulated from all views
    if len(dirs) >= 3:
        X = _triangulate_corners(origins, dirs, c_sphere)
        dev = {v: float(np.degrees(np.max(_angle(dirs[v], unit(X - origins[v]))))) for v in dirs}
        med = float(np.median(list(dev.values())))
        for v, d in dev.items():
            if d > max(opts.consistency_deg, 4.0 * med):
                dropped[v] = (f"corners disagree with the other views by {d:.2f} deg (occluded or merged "
                              "reflection)")
                per_view.pop(v)
                dirs.pop(v)
    elif len(dirs) == 2:
        a_, b_ = list(dirs.values())
        d = float(np.degrees(np.max(_angle(a_, b_))))
        if d > opts.match_gate_deg:
            for v in list(dirs):
                dropped[v] = f"two views disagree by {d:.2f} deg and no third view decides"
                per_view.pop(v)
                dirs.pop(v)
    D = unit(np.sum(list(dirs.values()), axis=0)) if dirs else None
    return DetectedBar(None, per_view, D if D is not None else np.full((4, 3), np.nan), None, "rule", dropped)


def _assemble(scene: "_CrossViews", c_sphere, record: bool = True) -> list[DetectedBar]:
    """The bars the views' quads make with the sphere at `c_sphere`: every quad's corners
    reflected on it, clustered across views, ordered and checked for consistency (`record`:
    mark the quads whose rays miss the sphere in the views' reports)."""
    items = _reflected_quads(scene, c_sphere, record)
    bars = [_bar_of_cluster(scene, cl, items, c_sphere) for cl in _cluster_quads(scene, items)]
    return [b for b in bars if b.corners or b.dropped]


def _name_from_annotations(bars: list[DetectedBar], live: list[int], ann_corners: dict, cams: dict, c_sphere,
                           sphere_radius: float, name_set: set, gate: float,
                           warnings: list) -> tuple[dict[str, int], dict[int, dict]]:
    """Names from a partial annotations document: an annotated bar names the detected bar its
    corners reflect into (votes resolved by assignment), whose corner order follows the
    annotation's when that is a relabelling. Returns ({name: bar index}, {bar index: report
    extras})."""
    used: dict[str, int] = {}
    report_bars_extra: dict[int, dict] = {}
    votes: dict[int, dict[str, int]] = {}
    ann_orders: dict[tuple[int, str], np.ndarray] = {}
    for cam, per_bar in ann_corners.items():
        if cam not in cams:
            raise FaceLightError(f"annotations name camera {cam!r}, which the capture lacks")
        for bname, quad in (per_bar or {}).items():
            if bname not in name_set:
                raise FaceLightError(f"annotations name bar {bname!r}, which the capture lacks")
            qd = np.asarray(quad, dtype=np.float64)
            if qd.shape != (4, 2) or not np.all(np.isfinite(qd)):
                raise FaceLightError(f"annotations corners.{cam}.{bname} must be 4 finite [u, v] pairs")
            p, r, ok = _quad_rays(cams[cam], qd, c_sphere, sphere_radius)
            if not ok or not live:
                warnings.append(f"annotation {cam}/{bname}: corners off the sphere's image, ignored")
                continue
            md = unit(r.mean(axis=0))
            ang = np.array([_angle(md, unit(bars[i].directions.mean(axis=0))) for i in live])
            j = int(np.argmin(ang))
            if ang[j] > gate:
                warnings.append(f"annotation {cam}/{bname}: matches no detected bar (nearest {np.degrees(ang[j]):.1f} deg)")
                continue
            votes.setdefault(live[j], {}).setdefault(bname, 0)
            votes[live[j]][bname] += 1
            ann_orders[(live[j], bname)] = r
    if votes:
        vb = sorted({n for v in votes.values() for n in v})
        ci = sorted(votes)
        V = np.array([[votes[c].get(n, 0) for n in vb] for c in ci], dtype=float)
        rr, cc = linear_sum_assignment(-V)
        for r_, c_ in zip(rr, cc):
            if V[r_, c_] <= 0:
                continue
            bi, nm = ci[r_], vb[c_]
            bars[bi].name, bars[bi].naming = nm, "annotation"
            used[nm] = bi
            extra = {}
            if V[r_].sum() > V[r_, c_]:
                extra["conflict"] = f"annotations also call it {', '.join(n for n in vb if votes[bi].get(n) and n != nm)}"
            # corner order: adopt the annotation's when it is a consistent relabelling
            ra = ann_orders[(bi, nm)]
            dd = _angle(bars[bi].directions[:, None, :], ra[None, :, :])
            perm = np.argmin(dd, axis=0)  # annotated corner k <- consensus corner perm[k]
            if sorted(perm.tolist()) == [0, 1, 2, 3] and not np.array_equal(perm, np.arange(4)):
                _reorder(bars[bi], perm)
                bars[bi].corner_order = "annotation"
                extra["corner_order_note"] = "the annotation's corner order differs from the rule; the annotation's is used"
            report_bars_extra[bi] = extra
        for bname in vb:
            if bname not in used:
                warnings.append(f"annotation of {bname}: its bar is already named by a stronger annotation")
    return used, report_bars_extra


def _name_from_identify(bars: list[DetectedBar], live: list[int], identify, name_set: set, used: dict,
                        warnings: list) -> None:
    """Names from the identify hook (frame shading) for the bars still unnamed."""
    for bi in live:
        if bars[bi].name is not None:
            continue
        nm = identify(bars[bi].directions.copy())
        if nm is None:
            continue
        if nm not in name_set:
            warnings.append(f"identify returned {nm!r}, not a bar of the capture: ignored")
        elif nm in used:
            warnings.append(f"identify returned {nm!r} for two bars: the second is ignored")
        else:
            bars[bi].name, bars[bi].naming = nm, "frame-shading"
            used[nm] = bi


def _name_by_position_order(bars: list[DetectedBar], live: list[int], used: dict, bar_names: list[str], cams: dict,
                            views: dict, c_sphere, opts: DetectOptions, warnings: list) -> None:
    """Position-order names for the bars still unnamed, where they are certain
    (names_by_position); the rest are marked `unplaced` with the reason."""
    cam_dir = unit(np.mean([unit(cams[v].center - c_sphere) for v in views], axis=0))
    rest = [bi for bi in live if bars[bi].name is None]
    n_free = len([n for n in bar_names if n not in used])
    if len(rest) > n_free:  # more bars than names: the ones seen in the fewest views are pieces
        by_views = sorted(rest, key=lambda bi: -len(bars[bi].corners))
        rest, surplus = sorted(by_views[:n_free]), by_views[n_free:]
        warnings.append(f"{len(surplus)} detected bars more than bar names left: those seen in the fewest views "
                        f"({', '.join(str(len(bars[bi].corners)) for bi in surplus)}) are left unnamed")
    if rest:
        placed = [bi for bi in live if bars[bi].name is not None] + rest
        anchors = {k: bars[bi].name for k, bi in enumerate(placed) if bars[bi].name is not None}
        got, refused, notes = names_by_position(
            np.stack([unit(bars[bi].directions.mean(axis=0)) for bi in placed]), anchors, bar_names, cam_dir,
            opts.row_gap_deg)
        for k, (nm, src) in got.items():
            bars[placed[k]].name, bars[placed[k]].naming = nm, src
        for k, why in refused.items():
            bars[placed[k]].unplaced = why
        warnings.extend(dict.fromkeys(notes))


def _annotations_document(bars: list[DetectedBar], views: dict, cameras: list[Camera], ann_corners: dict,
                          opts: DetectOptions) -> dict:
    """design.md's annotations document of the named bars (annotated pairs the detector did not
    see copied through)."""
    ann = {"version": ANNOTATIONS_VERSION,
           "sphere": {n: {"center": [float(x) for x in v.circle["center"]], "radius": float(v.circle["radius"])}
                      for n, v in views.items() if v.circle["source"] in ("outline", "hint")},
           "corners": {}}
    for b in bars:
        if b.name is None or len(b.corners) < opts.min_views:
            continue
        for v, q in b.corners.items():
            ann["corners"].setdefault(v, {})[b.name] = [[float(x), float(y)] for x, y in q]
    for cam, per_bar in ann_corners.items():  # annotated (cam, bar) pairs the detector did not see
        for bname, quad in (per_bar or {}).items():
            if bname not in ann["corners"].get(cam, {}):
                ann["corners"].setdefault(cam, {})[bname] = [[float(x), float(y)] for x, y in quad]
    ann["corners"] = {c.name: ann["corners"][c.name] for c in cameras if c.name in ann["corners"]}
    return ann


def _detection_report(bars: list[DetectedBar], views: dict, bar_names: list[str], report_bars_extra: dict,
                      opts: DetectOptions, warnings: list, c_sphere, t0: float) -> dict:
    """The report: per view (circle, blobs, rejections, time, blur), per bar (views, naming,
    dropped views), the unnamed and the missing, the warnings."""
    rep_views = {}
    for n, v in views.items():
        rej = [b for b in v.blobs if b["status"] != "accepted"]
        rep_views[n] = {"sphere": v.circle, "blobs_found": len(v.blobs), "accepted": len(v.quads) - sum(
            1 for b in v.blobs if b["status"] != "accepted" and "misses the sphere" in b["reason"]),
            "rejected": [{"blob": b["blob"], "centroid": b["centroid"], "area_px": b["area_px"], "reason": b["reason"]}
                         for b in rej], "time_s": v.time_s, "blur_px": v.blur_px}
    rep_bars = {}
    unnamed = []
    for bi, b in enumerate(bars):
        entry = {"views": sorted(b.corners), "naming": b.naming, "corner_order": b.corner_order,
                 "dropped_views": b.dropped, **report_bars_extra.get(bi, {})}
        if b.name is None:
            entry["index"] = bi
            entry["directions"] = np.round(unit(b.directions.mean(axis=0)), 4).tolist() if b.corners else None
            if len(b.corners) < opts.min_views:
                entry["not_written"] = f"seen in {len(b.corners)} view(s) < min_views {opts.min_views}"
            elif b.unplaced:
                entry["not_written"] = b.unplaced
            unnamed.append(entry)
            continue
        rep_bars[b.name] = entry
    rep_bars = {n: rep_bars[n] for n in bar_names if n in rep_bars}
    missing = [n for n in bar_names if n not in rep_bars]
    report = {"views": rep_views, "bars": rep_bars, "unnamed": unnamed, "missing": missing, "warnings": warnings,
              "sphere_center": [float(x) for x in c_sphere], "naming_rule": _NAMING_RULE,
              "time_s": time.perf_counter() - t0}
    return report


def detect_corners(images: dict, cameras: list[Camera], sphere_radius: float, bar_names: list[str], *,
                   bar_sizes: list[tuple[float, float]] | None = None, sphere_hint=None, annotations: dict | None = None,
                   identify: Callable[[np.ndarray], str | None] | None = None,
                   options: DetectOptions | None = None) -> DetectionResult:
    """Detect every bar's corners in the mirror photos `images` ({camera name: (H, W[, C]) array})
    and name them; see the module docstring. `annotations`: a partial annotations document
    (design.md format, or just its "corners" mapping) whose bars name the clusters they reflect
    into. `identify(directions)`: called with a cluster's (4, 3) consensus corner directions from
    the sphere centre (world, unit, annotation order); returns a bar name or None."""

    opts = options or DetectOptions()
    t0 = time.perf_counter()
    if not sphere_radius or not sphere_radius > 0:
        raise FaceLightError(f"the mirror sphere's radius must be positive (got {sphere_radius!r})")
    if len(set(bar_names)) != len(bar_names):
        raise FaceLightError("bar names are not unique")
    if bar_sizes is not None and len(bar_sizes) != len(bar_names):
        raise FaceLightError(f"{len(bar_sizes)} bar sizes for {len(bar_names)} bars")
    cams = {c.name: c for c in cameras}
    unknown = [k for k in images if k not in cams]
    if unknown:
        raise FaceLightError(f"mirror image for camera {unknown[0]!r}, which the capture lacks")
    if not images:
        raise FaceLightError("no mirror-sphere images to detect corners in")
    _sphere_hint_check(sphere_hint, cameras)
    ann_corners = (annotations or {}).get("corners", annotations or {}) if isinstance(annotations or {}, dict) else None
    if ann_corners is None:
        raise FaceLightError("annotations must be an annotations document or its 'corners' mapping")
    ann_corners = {k: v for k, v in ann_corners.items() if k not in ("version", "sphere")}

    views: dict[str, ViewDetection] = {}
    for name in [c.name for c in cameras if c.name in images]:
        views[name] = detect_view(images[name], cams[name], sphere_hint=sphere_hint, sphere_radius=sphere_radius,
                                  options=opts)
    # the sphere: outlines (and per-view hint circles) of every view; else the world prior; else
    # (a warning) the circles around the reflections
    circles = {n: {"center": v.circle["center"], "radius": v.circle["radius"]} for n, v in views.items()
               if v.circle["source"] in ("outline", "hint")}
    warnings = []
    placed_from_reflections = False
    if not circles and isinstance(sphere_hint, dict) and "center" in sphere_hint:
        c_sphere = np.asarray(sphere_hint["center"], dtype=np.float64)
        warnings.append("no view shows the sphere's outline: the sphere_hint centre is used, and the annotations "
                        "carry no sphere circles (give the light fit sphere_init=result.sphere_center)")
    else:
        if not circles:
            circles = {n: {"center": v.circle["center"], "radius": v.circle["radius"]} for n, v in views.items()}
            warnings.append("no view shows the sphere's outline and no sphere_hint was given: the sphere is placed "
                            "from circles around the reflections (too small: give a sphere_hint)")
            placed_from_reflections = True
        c_sphere, _ = fit_sphere_center([cams[n] for n in circles], circles, sphere_radius)

    gate = np.radians(opts.match_gate_deg)
    scene = _CrossViews(views, cams, sphere_radius, bar_sizes, opts)
    assemble = partial(_assemble, scene)

    if placed_from_reflections:  # the search assembles at its start and, recording, at its end
        c_sphere, bars, search = _search_sphere(c_sphere, assemble, opts)
        warnings.append(search)
    else:
        bars = assemble(c_sphere)
    overlaps = _drop_overlapping_quads(bars)
    if overlaps:
        warnings.append(f"{len(overlaps)} quads overlapping another bar's quad in their view were dropped "
                        f"({overlaps[0]})")

    # names
    name_set = set(bar_names)
    # only bars seen in enough views take names (a stray piece seen once must not shift the order)
    live = [i for i, b in enumerate(bars) if len(b.corners) >= opts.min_views]
    used, report_bars_extra = _name_from_annotations(bars, live, ann_corners, cams, c_sphere, sphere_radius, name_set,
                                                     gate, warnings)
    if identify is not None:
        _name_from_identify(bars, live, identify, name_set, used, warnings)
    _name_by_position_order(bars, live, used, bar_names, cams, views, c_sphere, opts, warnings)
    ann = _annotations_document(bars, views, cameras, ann_corners, opts)
    report = _detection_report(bars, views, bar_names, report_bars_extra, opts, warnings, c_sphere, t0)
    return DetectionResult(ann, report, bars, views, c_sphere)


_NAMING_RULE = ("names by precedence: 'annotation' (a partially annotated bar names the detected bar its corners "
                "reflect into), 'frame-shading' (the identify hook), 'position-order' (remaining bars in rows by "
                "elevation, top row first, each row by azimuth about +Z counter-clockwise from the cameras' side, "
                "take the remaining capture names in capture order, only between anchors (or ends) where as many "
                "bars as names were found), 'elimination' (the last bar takes the last name)")


def _angular_aspect(r: np.ndarray) -> float:
    """Angular width / height of a bar from its ordered corner directions (4, 3)."""
    ang_w = 0.5 * (_angle(r[0], r[1]) + _angle(r[3], r[2]))
    ang_h = 0.5 * (_angle(r[0], r[3]) + _angle(r[1], r[2]))
    return float(ang_w / max(ang_h, 1e-12))


def _reorder(bar: DetectedBar, perm: np.ndarray) -> None:
    bar.directions = bar.directions[perm]
    bar.corners = {v: q[perm] for v, q in bar.corners.items()}


def _triangulate_corners(origins: dict, dirs: dict, center) -> np.ndarray:
    """Least-squares points of each corner's reflected rays across views, with a weak pull to
    1 m along the bar's direction (the rays are nearly parallel: depth is poorly fixed, the
    angular residuals we need are not)."""
    views = list(dirs)
    X = np.empty((4, 3))
    for k in range(4):
        A = np.zeros((3, 3))
        rhs = np.zeros(3)
        for v in views:
            d = dirs[v][k]
            P = np.eye(3) - np.outer(d, d)
            A += P
            rhs += P @ origins[v][k]
        lam = 1e-3 * len(views)
        X0 = np.asarray(center) + 1.0 * unit(np.mean([dirs[v][k] for v in views], axis=0))
        X[k] = np.linalg.solve(A + lam * np.eye(3), rhs + lam * X0)
    return X
