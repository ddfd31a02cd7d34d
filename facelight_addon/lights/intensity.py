"""Intensities of the L point lights of each LED bar: two calibrations (docs/lights.md).

Positions come from `Rectangle.sample_points(L)` (the cell centres of an n_w x n_h grid on the
reconstructed rectangle). An intensity is radiant intensity along the bar normal in photo units
(lights.py): a point at distance d lit head-on receives irradiance I / d², with a cosine fall-off
about the normal. For a Lambertian emitter of radiance L the point standing for a cell of area A
has I = L A.

(a) `calibrate_from_mirror`: the HDR mirror-sphere photo (paper, Sec. 4). Each sphere pixel's
    camera ray is reflected (mirror_sphere.reflected_rays); pixels brighter than a threshold
    whose reflected ray passes within `margin_rad` of a rectangle belong to the nearest
    rectangle, and inside it to the point whose cell the ray crosses (the point nearest to the
    ray where it meets the bar's plane). Each adds  L_pix / reflectance · dω · d² / cos θ_emit:
    dω = the solid angle of the pixel's reflected rays (the spherical quadrilateral spanned by
    the reflected directions at the pixel's four corners, i.e. finite differences between
    neighbouring pixel positions), d = distance from the sphere point to the point light,
    θ_emit = angle at the light between its normal and the direction to the sphere. Since
    dω = dA cos θ / d², the sum is ∫ L dA over the cell = the point's radiant intensity.
    Several cameras are averaged, each point over the cameras whose photo shows its whole cell.

(b) `calibrate_from_faces`: inverse rendering of cross-polarized face views (paper, Sec. 4,
    last paragraph). See that function for the model, the albedo elimination and the masks.

Both return an `IntensityCalibration` (the scipy-style result record); `compare` gives their
per-bar disagreement and `apply_to_lights` writes one into a `Lights`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
from scipy.ndimage import gaussian_filter
from scipy.optimize import minimize_scalar, nnls
from scipy.sparse.csgraph import connected_components

from ..base.errors import FaceLightError
from ..base.vectors import unit
from ..geometry.camera import Camera
from ..geometry.mesh import Mesh
from ..geometry.raycast import Hits, RayCaster
from ..io.exr import read_exr
from ..io.obj import load_obj
from ..optics.polarization import fresnel_amplitudes
from .envmap import default_camera
from .mirror_pixels import as_image, bar_assignment, pixel_footprints, plane_coords, sphere_box
from .mirror_sphere import mirror_points, reflected_rays
from .model import BarLight, Lights, Rectangle, grid_columns
from .outline import BLUR_MIN_PX, BLUR_TRUNCATE, cell_coverage, cells_per_pixel

DEFAULT_POINTS = 10
#: a pixel belongs to a bar if its reflected ray passes this close to the rectangle (radians);
#: bars of a pair 0.1 m apart at 1 m leave a ~2.3° gap, so 1.5° cannot steal from the neighbour
DEFAULT_MARGIN_RAD = np.deg2rad(1.5)
#: default brightness threshold: this fraction of the 99.9th percentile of the sphere's pixels
DEFAULT_THRESHOLD_FRACTION = 0.01
#: pixels whose reflected ray leaves a light this close to its plane are not trusted (cos θ_emit)
MIN_EMIT_COS = 0.05


# --- records --------------------------------------------------------------------------------
@dataclass
class IntensityCalibration:
    """Point-light intensities of every bar from one calibration.

    positions (B, L, 3), intensities (B, L, 3) RGB; `seen` (B, L) whether any data constrained
    the point; `diagnostics` per-method numbers (pixels used, residuals, masks, timings, scale).
    """

    method: str
    names: list[str]
    positions: np.ndarray
    intensities: np.ndarray
    seen: np.ndarray
    diagnostics: dict = field(default_factory=dict)
    success: bool = True
    message: str = ""

    def totals(self) -> np.ndarray:
        """Per-bar total intensity (B, 3)."""
        return self.intensities.sum(axis=1)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise FaceLightError(f"calibration {self.method!r} has no bar named {name!r}") from None

    def to_dict(self) -> dict:
        return {"method": self.method, "success": self.success, "message": self.message,
                "bars": {n: {"total": self.totals()[b].tolist(), "points": self.intensities[b].tolist(),
                             "seen": self.seen[b].tolist()} for b, n in enumerate(self.names)},
                "diagnostics": _jsonable(self.diagnostics)}


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x




def _check_rects(names: Sequence[str], rects: Sequence[Rectangle]) -> None:
    if len(names) != len(rects):
        raise FaceLightError(f"{len(names)} bar names for {len(rects)} rectangles")
    if len(set(names)) != len(names):
        raise FaceLightError("bar names are not unique")
    for n, r in zip(names, rects):
        if not (r.width > 0 and r.height > 0):
            raise FaceLightError(f"bar {n!r}: width and height must be positive (got {r.width}, {r.height})")
        if not (np.all(np.isfinite(r.center)) and np.all(np.isfinite(r.rotation))):
            raise FaceLightError(f"bar {n!r}: centre or rotation is NaN/inf")


def point_positions(rects: Sequence[Rectangle], points_per_bar: int = DEFAULT_POINTS) -> np.ndarray:
    """(B, L, 3) point-light positions, `Rectangle.sample_points` of each bar."""
    return np.stack([r.sample_points(points_per_bar) for r in rects]) if rects else np.zeros((0, points_per_bar, 3))


#: the ring around a bar's assigned pixels whose median is its background: this many pixel
#: footprints beyond the assignment margin
RING_FOOTPRINTS = 3.0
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


def _ring_background(p, r, omega, val, valid, rects, margin_rad, reach: float = 1.5) -> np.ndarray:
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


def _cells_seen(cam: Camera, center, radius, rects, count, max_normal_deg=80.0) -> np.ndarray:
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


def _bar_contributions(rects, bar, cover, pv, rv, wv, pc, rc, iy, ix, pos, footprint: str, radiance, Lv,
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


def calibrate_from_mirror(cameras: Sequence[Camera], images: Sequence, names: Sequence[str],
                          rects: Sequence[Rectangle], sphere_center, sphere_radius: float,
                          points_per_bar: int = DEFAULT_POINTS, reflectance=1.0,
                          threshold: float | None = None, margin_rad: float = DEFAULT_MARGIN_RAD,
                          footprint: str = "exact", blur_px: Mapping[str, float] | None = None) -> IntensityCalibration:
    """Calibration (a) from HDR mirror-sphere photos (module docstring).

    `images[i]` is the photo of `cameras[i]`, (H, W) or (H, W, 3) linear; `reflectance` the
    mirror's (scalar or RGB); `threshold` an absolute brightness (mean of RGB) below which
    pixels are background, default `DEFAULT_THRESHOLD_FRACTION` of the 99.9th percentile of the
    sphere's pixels. A pixel belongs to the rectangle its reflected ray passes nearest, if within
    `margin_rad` plus 1.5 pixel footprints (sqrt dω: edge pixels of a thin bar's reflection are
    only partly covered, their centre ray misses).

    `blur_px` (camera name -> Gaussian sigma in px, lights.outline's estimate; sharp where not
    given or below BLUR_MIN_PX): a blurred view's pixels near a pair hold both bars' light. There
    the reach grows by BLUR_SPREAD x the blur, the bars' radiances and the studio come from a
    least-squares fit of their blurred coverage (blurred_radiances, with the blur itself refined
    by fit_blur), and each pixel's light is shared among the bars in proportion to radiance x
    blurred coverage (pixel_shares). At 1 px on 1.9 px reflections the nearest-ray split was off
    by up to 4-6 % per bar, opposite within a pair; shared, 1.1 % (docs/lights.md).

    footprint:
      "point": the textbook sum  L · dω · d² / cos θ_emit  with d, θ_emit measured from the
          pixel's sphere point to its nearest point light. It assumes the pixel's reflected rays
          leave one point; a convex mirror spreads them as if from a virtual point ~R/2 behind
          its surface, so the area they cover at distance d is (1 + ~R/(2d))² larger:
          measured -5 % for R = 5 cm at 1 m (docs/lights.md).
      "exact" (default): the area on the bar's plane covered by the pixel, from the four
          corner rays, each leaving its own sphere point (= dω · d² / cos θ with the true
          ray-bundle geometry); the pixel's energy L · area is shared among the cells its
          footprint overlaps (edge cells extended outwards), not given whole to one point.
    """
    _check_rects(names, rects)
    if footprint not in ("exact", "point"):
        raise FaceLightError(f"mirror calibration: footprint must be 'exact' or 'point' (got {footprint!r})")
    if len(cameras) != len(images) or not cameras:
        raise FaceLightError(f"mirror calibration needs one photo per camera (got {len(cameras)} cameras, "
                             f"{len(images)} photos)")
    center = np.asarray(sphere_center, dtype=np.float64).reshape(3)
    if not (np.isfinite(sphere_radius) and sphere_radius > 0):
        raise FaceLightError(f"sphere radius must be positive (got {sphere_radius})")
    refl = np.broadcast_to(np.asarray(reflectance, dtype=np.float64).ravel(), (3,)) \
        if np.size(reflectance) in (1, 3) else None
    if refl is None or not np.all(refl > 0):
        raise FaceLightError(f"mirror reflectance must be positive, one value or RGB (got {reflectance!r})")
    B, L = len(rects), points_per_bar
    pos = point_positions(rects, L)
    acc = np.zeros((B, L, 3))
    views = np.zeros((B, L))
    per_cam = {}
    for cam, img in zip(cameras, images):
        img = as_image(img, cam, "mirror photo")
        box = sphere_box(cam, center, sphere_radius)
        if box is None:
            per_cam[cam.name] = {"pixels": 0, "note": "sphere not in view"}
            continue
        x0, y0, x1, y1 = box
        p, r, omega, valid, pc, rc = pixel_footprints(cam, box, center, sphere_radius)
        val = img[y0:y1, x0:x1] / refl
        if not np.all(np.isfinite(val[valid])):
            raise FaceLightError(f"mirror photo of camera {cam.name!r} has NaN/inf pixels on the sphere")
        lum = val.mean(axis=2)
        thr = threshold
        if thr is None:
            ref = np.percentile(lum[valid], 99.9) if valid.any() else 0.0
            thr = DEFAULT_THRESHOLD_FRACTION * ref
        bright = valid & (lum > thr)
        iy, ix = np.nonzero(bright)
        pv, rv, wv, Lv = p[iy, ix], r[iy, ix], omega[iy, ix], val[iy, ix]
        blur = max(float((blur_px or {}).get(cam.name, 0.0)), 0.0)
        blur = blur if blur >= BLUR_MIN_PX else 0.0  # as the outline stage: below it a view is sharp
        reach = 1.5 + BLUR_SPREAD * blur
        bar, _ = bar_assignment(pv, rv, rects, margin_rad + reach * np.sqrt(wv))
        background = _ring_background(p, r, omega, val, valid, rects, margin_rad, reach)
        cover, radiance, studio = None, None, background  # sharp: nearest ray, ring-median studio
        pixel_studio = background[np.maximum(bar, 0)] if B else np.zeros((len(wv), 3))
        fitted, note = None, ""
        if blur > 0 and B:  # blurred: shares by the bars' blurred coverage, the studio fitted with them
            fine = fine_coverage(cam, box, center, sphere_radius, rects, cells_per_pixel(blur))
            fitted, coverage, (radiance_b, studio_b, near, _), note = fit_blur(fine, val, valid, blur)
            if note:
                # the photo's blur is outside the search: the given one is far off (a sharp view
                # given 0.4 px was 6 % off shared, 0.4 % by nearest ray), so nearest ray it is
                note += ", shared by nearest ray"
            else:
                radiance, studio = radiance_b, studio_b
                cover = coverage[:, iy, ix].T  # (M, B)
                pixel_studio = np.where((near[iy, ix] >= 0)[:, None], studio[np.maximum(near[iy, ix], 0)],
                                        pixel_studio)
        contrib, given, fallback = _bar_contributions(rects, bar, cover, pv, rv, wv, pc, rc, iy, ix, pos, footprint,
                                                      radiance, Lv, pixel_studio, studio, B, L)
        used = int(np.count_nonzero(given > 0))
        seen = _cells_seen(cam, center, sphere_radius, rects, L) if B else np.zeros((0, L), bool)
        acc += np.where(seen[..., None], contrib, 0.0)
        views += seen
        energy_all = float((Lv.mean(axis=1) * wv).sum())
        energy_used = float((Lv.mean(axis=1) * wv * given).sum())
        per_cam[cam.name] = {"pixels": used, "bright_pixels": int(bright.sum()), "threshold": float(thr),
                             "unassigned_energy_fraction": 1.0 - energy_used / energy_all if energy_all > 0 else 0.0,
                             "footprint_fallback_pixels": fallback, "cells_seen": int(seen.sum()),
                             "blur_px": blur, "blur_fitted_px": fitted,
                             "shared_by": "blurred coverage" if cover is not None else "nearest ray",
                             **({"blur_note": note} if note else {})}
    seen_any = views > 0
    inten = np.where(seen_any[..., None], acc / np.maximum(views, 1)[..., None], 0.0)
    n_unseen = int(np.sum(~seen_any))
    msg = "" if n_unseen == 0 else f"{n_unseen} point lights were seen by no camera (intensity 0)"
    return IntensityCalibration("mirror", list(names), pos, inten, seen_any,
                                {"cameras": per_cam, "views_per_point": views.astype(int),
                                 "points_per_bar": L, "margin_rad": float(margin_rad), "footprint": footprint,
                                 "reflectance": refl.tolist()},
                                success=n_unseen == 0, message=msg)


# --- (b) inverse rendering of face views ------------------------------------------------------
@dataclass
class FaceView:
    """One cross-polarized camera and its photos of the face, by frame name."""

    camera: Camera
    images: Mapping[str, np.ndarray]


@dataclass
class FaceFitOptions:
    points_per_bar: int = DEFAULT_POINTS
    samples_per_view: int = 6000  # about this many pixels per view (a regular stride grid)
    min_view_cos: float = 0.3  # drop samples seen at grazing angles (n . v)
    grazing_cos: float = 0.15  # light terms with 0 < n . l < this are unreliable (terminator)
    unreliable_share: float = 0.05  # drop (sample, frame) whose unreliable light share exceeds it
    specular_cone_deg: float = 25.0  # light terms within this of the mirror direction are unreliable
    boundary_jump: float = 0.3  # grid-neighbour visibility change marking a shadow boundary
    saturation: float | None = None  # pixel value at which the sensor clips (None: no clipping)
    transmission_ior: float | None = 1.4  # IOR of the diffuse modulation 1 - s0 (None: off)
    #: "half_vector": the paper's 1 - s0, s0 the Fresnel gain of the specular reflection of the
    #: light into the view (microfacet normal = half vector of l and v; what synth renders);
    #: "normal": Fresnel transmission at the macro normal (n . l), view-independent
    transmission_model: str = "half_vector"
    smoothness: float = 1e-2  # second-difference penalty along each bar, relative to the data term
    reference_prior: float = 1e-2  # pull of tied bars' split (always lit together) towards the reference
    polish_iterations: int = 5  # alternating (albedo, intensities) steps after the linear solve
    #: weights of the alternating steps: "relative" = 1 / predicted² per (sample, frame) (noise
    #: proportional to the signal, re-weighted each step from the model, not the photo);
    #: "frame" = 1 / the (view, frame) median pixel
    polish_weights: str = "relative"
    #: "gauss_newton" (albedo eliminated by its Schur complement) or "alternating" (albedo, then I)
    polish_method: str = "gauss_newton"
    weight_floor: float = 0.05  # "relative": predictions below this x the sample's brightest frame count as that
    tolerance: float = 1e-6
    trim_sigma: float = 4.0  # robust trimming of relative residuals, in MAD sigmas
    trim_rounds: int = 2
    min_samples_per_point: int = 30
    seed: int = 0


def _frame_bars(frames, names) -> tuple[list[str], np.ndarray]:
    idx = {n: i for i, n in enumerate(names)}
    fnames, S = [], []
    for fname, bars_on in frames:
        on = list(names) if bars_on == "all" else list(bars_on)
        row = np.zeros(len(names), bool)
        for b in on:
            if b not in idx:
                raise FaceLightError(f"frame {fname!r}: lights_on names bar {b!r} which has no rectangle")
            row[idx[b]] = True
        if not row.any():
            raise FaceLightError(f"frame {fname!r}: no bar is on")
        fnames.append(str(fname))
        S.append(row)
    return fnames, np.array(S).reshape(len(fnames), len(names))


def _view_samples(rc, mesh, vnormals, cam: Camera, target: int, opt: FaceFitOptions):
    """Regular-grid samples of the mesh in one view, about `target` of them.

    The image is cut into stride x stride blocks; a sample is the mesh point seen through the
    block's centre (a pixel centre for an odd stride, the corner between the four middle pixels
    for an even one), and its observation is the mean of the block's pixels (noise in rendered
    or real photos drops by the stride). The model point must sit at the block's centre: half a
    pixel off, the shading gradient across the face biases each frame by an amount that depends
    on where its light comes from (measured on the sample capture: lights on the left +1..+4 %,
    on the right -0.2..-2.8 %, which the per-sample albedo cannot absorb). A block counts only if every pixel of it and
    of a one-pixel ring around it sees the mesh within 3 pixel footprints of the sample's
    tangent plane (no silhouette, no depth step) and the view is not grazing.
    Returns pixel coords (gh, gw, 2), points, shading normals, geometric normals (towards the
    camera), directions to the camera, the mask, the stride and the block pixels (gh, gw, s²)
    as flat image indices.
    """
    W, H = cam.width, cam.height
    full = rc.intersect(*cam.rays(cam.pixel_grid()))  # one ray per pixel: cheap next to shadows
    stride = max(1, int(np.floor(np.sqrt(int(full.hit.sum()) / max(target, 1)))))
    vs = np.arange(stride // 2, H, stride)
    us = np.arange(stride // 2, W, stride)
    uv = np.stack(np.meshgrid(us, vs), -1).astype(np.float64)  # (gh, gw, 2)
    iu, iv = uv[..., 0].astype(np.int64), uv[..., 1].astype(np.int64)
    lo = -(stride // 2) - 1  # the block's pixels: offsets lo + 1 .. lo + stride from (iu, iv)
    centre = lo + 0.5 * (stride + 1)  # the block's centre, in pixels from (iu, iv): 0 or -1/2
    if centre == 0.0:
        hit = full.hit[iv, iu]
        t = full.t[iv, iu]
        o, d = cam.rays(uv)
        tri = np.where(hit, full.triangle[iv, iu], 0)

        sub = Hits(t, tri, full.u[iv, iu], full.v[iv, iu], hit)
    else:
        o, d = cam.rays(uv + centre)
        sub = rc.intersect(o, d)
        hit, t = sub.hit, sub.t
        tri = np.where(hit, sub.triangle, 0)
    x = o + np.where(hit, t, 0.0)[..., None] * d
    fn = mesh.face_normals()[tri]
    n = unit(sub.interpolate(mesh, vnormals))
    # orient towards the camera (meshes may be wound either way; shading normal follows)
    flip = np.einsum("...i,...i->...", fn, d) > 0
    fn = np.where(flip[..., None], -fn, fn)
    n = np.where((np.einsum("...i,...i->...", n, fn) < 0)[..., None], -n, n)
    view_cos = -np.einsum("...i,...i->...", n, d)
    ok = hit & (view_cos > opt.min_view_cos) & np.all(np.isfinite(n), axis=-1)
    # the block plus a one-pixel ring: all on the mesh, near the tangent plane
    ring = np.arange(lo, lo + stride + 2)
    dv, du = np.meshgrid(ring, ring, indexing="ij")
    pu = iu[..., None] + du.ravel()
    pv = iv[..., None] + dv.ravel()
    inside = (pu >= 0) & (pu < W) & (pv >= 0) & (pv < H)
    pu_c, pv_c = np.clip(pu, 0, W - 1), np.clip(pv, 0, H - 1)
    pts = full.points(mesh)
    off = np.abs(np.einsum("...ki,...i->...k", np.nan_to_num(pts[pv_c, pu_c] - x[..., None, :]), fn))
    foot = np.where(hit, t, 0.0) / float(cam.K[0, 0])
    reach = 3.0 * foot[..., None] * (1.0 + np.hypot(du, dv).ravel() / 2.0)
    good_px = inside & full.hit[pv_c, pu_c] & (off < reach / np.maximum(view_cos, 0.1)[..., None])
    ok &= good_px.all(axis=-1)
    inner = (du.ravel() >= lo + 1) & (du.ravel() < lo + 1 + stride) & (dv.ravel() >= lo + 1) & (dv.ravel() < lo + 1 + stride)
    block = (pv_c * W + pu_c)[..., inner]
    return uv, x, n, fn, -d, ok, stride, block


def _one_minus_s0(l, m, ref, ior: float, polarizer_axes) -> np.ndarray:
    """1 − s0 for light arriving from unit directions l (N, P, 3): s0 is the Fresnel gain at the
    normal m (N, P, 3) for light linearly polarized along each point's polarizer axis (P, 3),
    projected across the beam (rows of NaN, or None = unpolarized: (r_s + r_p)/2). The plane of
    incidence is spanned by l and `ref` (N, P, 3): e_s = unit(l × ref), e_p = (−l) × e_s; where
    l is parallel to ref the incidence is normal and r_s = r_p."""

    cos_i = np.clip(np.einsum("npi,npi->np", l, m), 0.0, 1.0)
    a_s, a_p = fresnel_amplitudes(cos_i, ior)
    r_s, r_p = np.abs(a_s) ** 2, np.abs(a_p) ** 2
    unpol = 0.5 * (r_s + r_p)
    if polarizer_axes is None:
        return 1.0 - unpol
    a = np.asarray(polarizer_axes, dtype=np.float64)
    polarized = np.all(np.isfinite(a), axis=1)
    a = np.where(polarized[:, None], a, 0.0)
    a = unit(a[None] - np.einsum("npi,pi->np", l, a)[..., None] * l)  # across the beam
    es = np.cross(l, ref)
    es_n = np.linalg.norm(es, axis=-1, keepdims=True)
    normal_inc = es_n[..., 0] < 1e-9
    es = es / np.where(es_n > 0, es_n, 1.0)
    ep = np.cross(-l, es)
    s0 = r_s * np.einsum("npi,npi->np", a, es) ** 2 + r_p * np.einsum("npi,npi->np", a, ep) ** 2
    s0 = np.where(normal_inc | ~polarized[None, :], unpol, s0)
    return 1.0 - s0


def entrance_transmission(n, l, ior: float, polarizer_axes=None) -> np.ndarray:
    """Fresnel transmission into the skin of light arriving from unit directions l (N, P, 3)
    at normals n (N, 3): 1 − s0 with s0 = r_s (a·e_s)² + r_p (a·e_p)² for light linearly
    polarized along a (the bar's polarizer axis projected across the beam; `polarizer_axes`
    (P, 3), rows of NaN or None = unpolarized: 1 − (r_s + r_p)/2). e_s = unit(l × n) is the
    normal of the plane of incidence, e_p = (−l) × e_s (physics.md, Jones form)."""
    l = np.asarray(l, dtype=np.float64)
    n = np.broadcast_to(np.asarray(n, dtype=np.float64)[:, None, :], l.shape)
    return _one_minus_s0(l, n, n, ior, polarizer_axes)


def diffuse_modulation(l, v, ior: float, polarizer_axes=None) -> np.ndarray:
    """The paper's diffuse modulation 1 − s0 (Sec. 5) for light arriving from unit directions
    l (N, P, 3) and seen from unit directions v (N, 3): s0 is the Fresnel gain of the specular
    reflection that takes the light into the view, i.e. at the microfacet whose normal is the
    half vector h = unit(l + v), cos θ_i = h·l. For light linearly polarized along a (the bar's
    polarizer axis projected across the beam; `polarizer_axes` (P, 3), rows of NaN or None =
    unpolarized: s0 = (r_s + r_p)/2) s0 = r_s (a·e_s)² + r_p (a·e_p)², e_s = unit(l × v) the
    normal of the plane of incidence, e_p = (−l) × e_s. The macro normal does not enter. This is
    the factor the synthetic captures apply (synth/compose.py, s0_free) and the same s0 as
    polarization.specular_gains(...).free."""
    l = np.asarray(l, dtype=np.float64)
    v = np.broadcast_to(np.asarray(v, dtype=np.float64)[:, None, :], l.shape)
    return _one_minus_s0(l, unit(l + v), v, ior, polarizer_axes)


def _geometry(rc, x, n, fn, pos, pnorm, ior, pol_axes=None, to_view=None, model="half_vector"):
    """Light transport terms for N samples and P points: A (N, P) = 0.5/π · V · cos_i · cos_e
    / d² (· T), the same without visibility (A_free), cos_i = n·l (signed), V and l. T is the
    diffuse modulation 1 − s0: `diffuse_modulation(l, to_view)` (model "half_vector") or
    `entrance_transmission(n, l)` (model "normal"); none when `ior` is None."""
    N, P = len(x), len(pos)
    lvec = pos[None, :, :] - x[:, None, :]  # (N, P, 3)
    d2 = np.einsum("npi,npi->np", lvec, lvec)
    dist = np.sqrt(d2)
    l = lvec / dist[..., None]
    cos_i = np.einsum("npi,ni->np", l, n)
    cos_e = -np.einsum("npi,pi->np", l, pnorm)
    geo = 0.5 / np.pi * np.maximum(cos_i, 0.0) * np.maximum(cos_e, 0.0) / d2
    if ior is not None:
        if model == "half_vector":
            if to_view is None:
                raise FaceLightError("the half-vector diffuse modulation needs the view directions")
            geo = geo * diffuse_modulation(l, to_view, ior, pol_axes)
        elif model == "normal":
            geo = geo * entrance_transmission(n, l, ior, pol_axes)
        else:
            raise FaceLightError(f"unknown transmission_model {model!r} (expected 'half_vector' or 'normal')")
    start = np.broadcast_to(rc.offset_points(x, fn)[:, None, :], (N, P, 3))
    need = (geo > 0) & (np.einsum("npi,ni->np", l, fn) > 0)
    vis = np.zeros((N, P), bool)
    if need.any():
        vis[need] = ~rc.occluded(start[need], l[need], tfar=dist[need] - rc.epsilon)
    return geo * vis, geo, cos_i, vis, l


def _grid_neighbour_jump(frac: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(gh, gw, B) max |frac - frac(neighbour)| over the 8 grid neighbours that are valid."""
    gh, gw = frac.shape[:2]
    out = np.zeros_like(frac)
    pad = np.pad(frac, ((1, 1), (1, 1), (0, 0)), mode="edge")
    vpad = np.pad(valid, ((1, 1), (1, 1)), mode="constant")
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy == 0 and dx == 0:
                continue
            nb = pad[1 + dy:1 + dy + gh, 1 + dx:1 + dx + gw]
            nv = vpad[1 + dy:1 + dy + gh, 1 + dx:1 + dx + gw]
            out = np.maximum(out, np.where(nv[..., None], np.abs(frac - nb), 0.0))
    return out


def _second_differences(rects, count: int) -> np.ndarray:
    """(P, P) block-diagonal DᵀD of second differences along each bar's grid of points (along
    the height for every column and along the width for every row, where there are >= 3)."""
    B = len(rects)
    Q = np.zeros((B * count, B * count))
    for b, rect in enumerate(rects):
        n_w = grid_columns(count, rect.width, rect.height)
        n_h = count // n_w
        rows = []
        idx = np.arange(count).reshape(n_h, n_w)
        for line in [idx[:, j] for j in range(n_w)] + [idx[i, :] for i in range(n_h)]:
            for k in range(len(line) - 2):
                r = np.zeros(count)
                r[line[k]], r[line[k + 1]], r[line[k + 2]] = 1.0, -2.0, 1.0
                rows.append(r)
        if rows:
            D = np.array(rows)
            Q[b * count:(b + 1) * count, b * count:(b + 1) * count] = D.T @ D
    return Q


def _nnls_normal(H: np.ndarray, g: np.ndarray, active: np.ndarray) -> np.ndarray:
    """argmin_{I >= 0} ½ IᵀHI − gᵀI over the active unknowns (others 0), via NNLS on the
    Cholesky factor of H (a tiny ridge keeps it positive definite)."""
    out = np.zeros(len(g))
    a = np.flatnonzero(active)
    if a.size == 0:
        return out
    Ha = H[np.ix_(a, a)]
    ridge = 1e-12 * max(np.trace(Ha) / a.size, 1e-300)
    R = np.linalg.cholesky(Ha + ridge * np.eye(a.size)).T  # Ha = Rᵀ R
    z = np.linalg.solve(R.T, g[a])
    sol, _ = nnls(R, z, maxiter=50 * a.size)
    out[a] = sol
    return out


def _albedo(A, S, I, y, W):
    """Closed-form per-sample albedo given intensities, and the frames' light G (N, F)."""
    G = A @ (S.T * I[:, None])
    den = np.sum(W * G * G, axis=1)
    rho = np.where(den > 0, np.sum(W * y * G, axis=1) / np.where(den > 0, den, 1.0), 0.0)
    return rho, G


def _regularized(H, Q, B, L, smoothness, prior=None):
    """H plus the smoothness penalty (relative to each bar's data weight) and the reference
    prior `prior` = (matrix, weight) (relative to the data's trace)."""
    out = H
    if smoothness > 0:
        dH = np.diag(H).reshape(B, L).mean(axis=1)  # data weight of each bar's points
        out = out + smoothness * Q * np.repeat(dH, L)[:, None]
    if prior is not None and prior[1] > 0:
        Qp, w = prior
        # per group: the mean weight of its bars' data (a bar's = the sum over its points). One
        # number per group, so the block keeps its null space (the reference's ratios); scaling
        # entry (i, j) by sqrt(w_i w_j) instead pulled the split to ref_i / ref_j x
        # sqrt(w_j / w_i), ~5 % off on the sample capture
        dbar = np.repeat(np.diag(H).reshape(B, L).sum(axis=1), L)
        member = Qp != 0
        scale = (member @ dbar) / np.maximum(member.sum(axis=1), 1)
        out = out + w * scale[:, None] * Qp
    return out


def tied_groups(S_bar: np.ndarray) -> list[np.ndarray]:
    """Groups of bars (indices) that are on in exactly the same frames: the photos constrain
    only their sum directly, their split only through subtle shading differences."""
    groups = {}
    for b in range(S_bar.shape[1]):
        groups.setdefault(S_bar[:, b].tobytes(), []).append(b)
    return [np.array(g) for g in groups.values() if len(g) > 1]


def _prior_matrix(ref_totals: np.ndarray, groups, B: int, L: int) -> np.ndarray | None:
    """(P, P) quadratic form of the relative deviations of tied bars' totals from the
    reference's, up to one common factor per group: r = D Cᵀ I (C sums a bar's points, D = 1 /
    reference total), penalty Σ_groups r_gᵀ (Id − 11ᵀ/n_g) r_g. Zero for any multiple of the
    reference's totals within each group, so it decides only the split the photos leave open;
    each group's block is normalized to unit trace."""
    if not groups:
        return None
    C = np.repeat(np.eye(B), L, axis=0)  # (P, B)
    M = np.zeros((B, B))
    for g in groups:
        d = 1.0 / ref_totals[g]
        block = (np.eye(len(g)) - np.ones((len(g), len(g))) / len(g)) * d[:, None] * d[None, :]
        M[np.ix_(g, g)] = block / np.trace(block)
    return C @ M @ C.T


def _ratio_normal_matrix(A, S, y, W):
    """Normal matrix of the albedo-free equations. Each sample x has a reference frame r (its
    brightest usable one); for every other usable frame f, ρ_x cancels in
        y_xf · g_xr(I) − y_xr · g_xf(I) = 0,
    linear and homogeneous in I. Divided by y_xr and weighted by the frame weight, the row is
    w_f · (y_xf / y_xr · A_x∘S_r − A_x∘S_f): the mismatch of the ratio of two photos against
    the ratio of their lights, in units of the brighter one. Returns H = Σ rowᵀ row."""
    N, F = W.shape
    P = A.shape[1]
    usable = W > 0
    ref = np.argmax(np.where(usable, y, -np.inf), axis=1)
    yr = y[np.arange(N), ref]
    keep = (usable.sum(axis=1) >= 2) & (yr > 0)
    H = np.zeros((P, P))
    for r in np.unique(ref[keep]):
        g = np.flatnonzero(keep & (ref == r))
        cr = np.flatnonzero(S[r])
        Ag = A[g]
        c = np.where(usable[g], W[g] * y[g] / yr[g, None], 0.0)  # (n, F)
        e = np.where(usable[g], W[g], 0.0)
        c[:, r] = 0.0
        e[:, r] = 0.0
        Ar = Ag[:, cr]
        H[np.ix_(cr, cr)] += Ar.T @ (Ar * np.sum(c * c, axis=1)[:, None])
        for f in range(F):
            if not np.any(e[:, f] > 0):
                continue
            cf = np.flatnonzero(S[f])
            Af = Ag[:, cf]
            cross = Ar.T @ (Af * (c[:, f] * e[:, f])[:, None])  # (|r|, |f|)
            H[np.ix_(cr, cf)] -= cross
            H[np.ix_(cf, cr)] -= cross.T
            H[np.ix_(cf, cf)] += Af.T @ (Af * (e[:, f] ** 2)[:, None])
    return H, keep


def _solve_homogeneous(H, active):
    """argmin IᵀHI over I >= 0 with Σ I = 1 (scale fixed afterwards): NNLS on the Cholesky
    factor of H with one heavy row for the sum (any weight gives the same direction)."""
    out = np.zeros(H.shape[0])
    a = np.flatnonzero(active)
    if a.size == 0:
        return out
    Ha = H[np.ix_(a, a)]
    Ha = 0.5 * (Ha + Ha.T)
    # a factor with R^T R = H from the symmetric eigendecomposition: H is positive semi-definite
    # in exact arithmetic but can come out slightly indefinite (seen on the tiny capture, where
    # Cholesky failed); eigenvalues below round-off are clamped to zero
    lam, V = np.linalg.eigh(Ha)
    lam = np.maximum(lam, 1e-12 * max(float(lam.max(initial=0.0)), 1e-300))
    R = np.sqrt(lam)[:, None] * V.T
    mu = np.sqrt(max(np.trace(Ha), 1e-300))
    M = np.vstack([R, np.full((1, a.size), mu)])
    rhs = np.zeros(a.size + 1)
    rhs[-1] = mu
    sol, _ = nnls(M, rhs, maxiter=50 * a.size)
    out[a] = sol
    return out


def _frame_normal_matrix(A, S, W, rho, y=None):
    """H = sum_f A_fᵀ diag(W_f ρ²) A_f over each frame's lit columns, and with `y` also
    g = sum_f A_fᵀ (W_f ρ y_f): the intensities' normal equations for fixed albedo ρ."""
    P = A.shape[1]
    H = np.zeros((P, P))
    g = np.zeros(P)
    for f in range(S.shape[0]):
        w = W[:, f] * rho * rho
        sel = np.flatnonzero(w > 0)
        if sel.size == 0:
            continue
        cols = np.flatnonzero(S[f])
        Af = A[np.ix_(sel, cols)]
        H[np.ix_(cols, cols)] += Af.T @ (Af * w[sel, None])
        if y is not None:
            g[cols] += Af.T @ (W[sel, f] * rho[sel] * y[sel, f])
    return H, g


def _als_step(A, S, y, W, I, active, Q, B, L, smoothness, prior=None):
    """One alternating step: albedo in closed form, then the intensities by NNLS."""
    rho, _ = _albedo(A, S, I, y, W)
    H, g = _frame_normal_matrix(A, S, W, rho, y)
    return _nnls_normal(_regularized(H, Q, B, L, smoothness, prior), g, active)


def _objective(A, S, y, W, I, R):
    """Profiled data term (albedo at its optimum) plus the quadratic regularization ½ IᵀRI."""
    rho, G = _albedo(A, S, I, y, W)
    r = y - rho[:, None] * G
    return 0.5 * float(np.sum(W * r * r)) + 0.5 * float(I @ R @ I)


def _gn_step(A, S, y, W, I, active, Q, B, L, smoothness, prior=None):
    """One Gauss-Newton step on the joint problem (albedo ρ_x per sample, intensities I) with
    the albedo eliminated (Schur complement), instead of an alternating step: alternating steps
    crawl along the direction an albedo change almost compensates (e.g. upper against lower
    bars on samples facing up or down). Residuals r = y − ρ G, G = A (S ∘ I); the normal
    matrix of I is H − Cᵀ D⁻¹ C with H = Σ_f w ρ² A_fᵀ A_f, C_x = ρ_x A_x ∘ (Σ_f w G S_f),
    D_x = Σ_f w G². Its null direction (a common scale, which ρ absorbs) is pinned by a ridge
    along I. Backtracks on the objective; returns the new I."""
    rho, G = _albedo(A, S, I, y, W)
    r = y - rho[:, None] * G
    P = A.shape[1]
    H, _ = _frame_normal_matrix(A, S, W, rho)
    Sf = S.astype(float)
    D = np.sum(W * G * G, axis=1)
    use = D > 0
    C = rho[use, None] * A[use] * ((W[use] * G[use]) @ Sf)  # (n, P)
    grad = np.sum(rho[use, None] * A[use] * ((W[use] * r[use]) @ Sf), axis=0)
    Hs = H - C.T @ (C / D[use, None])
    Hs = 0.5 * (Hs + Hs.T)
    Hr = _regularized(H, Q, B, L, smoothness, prior)
    R = Hr - H
    u = I / max(np.linalg.norm(I), 1e-300)
    kappa = max(np.trace(Hs) / P, 1e-300)
    M = Hs + R + kappa * np.outer(u, u)
    # new I: min ½ I'ᵀ(Hs + R)I' − (grad + Hs I)ᵀI' (+ the ridge keeping the scale), I' >= 0
    cand = _nnls_normal(M, grad + Hs @ I + kappa * u * (u @ I), active)
    f0 = _objective(A, S, y, W, I, R)
    step = 1.0
    for _ in range(6):
        new = I + step * (cand - I)
        if _objective(A, S, y, W, new, R) <= f0:
            return new
        step *= 0.5
    return I


def _relative_weights(A, S, y, W, I, floor):
    """Inverse-variance weights for noise proportional to the signal: 1 / μ² per kept (sample,
    frame), μ = the model's prediction ρ G (not the photo: weights from the noisy photo would
    bias the fit), bounded below by `floor` x the sample's brightest prediction; scaled to the
    mean of the kept W so the smoothness and prior terms keep their meaning."""
    rho, G = _albedo(A, S, I, y, W)
    mu = rho[:, None] * G
    kept = W > 0
    top = np.max(np.where(kept, mu, 0.0), axis=1, keepdims=True)
    mu = np.maximum(mu, floor * top)
    Wr = np.where(kept & (mu > 0), 1.0 / np.where(mu > 0, mu, 1.0) ** 2, 0.0)
    m = Wr[kept].mean() if kept.any() else 0.0
    return Wr * (W[kept].mean() / m) if m > 0 else W


def _solve_channel(A, S, y, W, active, Q, B, L, opt: FaceFitOptions, prior=None, comp_of_bar=None):
    """One colour channel: the linear albedo-free solve, robust trimming of (sample, frame)
    residuals (re-solving each round), then a few polishing steps on the joint (albedo,
    intensities) problem (Gauss-Newton with 1/μ² weights by default) that remove the
    errors-in-variables bias of the ratio equations (noisy photos multiply the unknowns)."""
    W = W.copy()
    trimmed = 0
    for rnd in range(opt.trim_rounds + 1):
        H, keep = _ratio_normal_matrix(A, S, y, W)
        I = _solve_homogeneous(_regularized(H, Q, B, L, opt.smoothness, prior), active)
        rho, G = _albedo(A, S, I, y, W)
        pred = rho[:, None] * G
        ok = (W > 0) & (pred > 0)
        rel = np.where(ok, (y - pred) / np.where(ok, pred, 1.0), 0.0)
        # only samples kept in two or more frames have a residual: in one frame the albedo fits it
        # exactly, and those zeros (most rows when pair frames light disjoint regions) made the
        # spread ~0 and trimmed every row that measures a ratio
        ok = ok & (np.count_nonzero(W > 0, axis=1) >= 2)[:, None]
        vals = rel[ok]
        if rnd == opt.trim_rounds or vals.size == 0:
            break
        sigma = 1.4826 * np.median(np.abs(vals - np.median(vals)))
        if sigma <= 1e-9:
            break
        out = ok & (np.abs(rel) > opt.trim_sigma * sigma)
        if not out.any():
            break
        trimmed += int(out.sum())
        W = np.where(out, 0.0, W)
    its = 0
    Wp = W
    for _ in range(opt.polish_iterations):
        if opt.polish_weights == "relative":
            Wp = _relative_weights(A, S, y, W, I, opt.weight_floor)
        step = _gn_step if opt.polish_method == "gauss_newton" else _als_step
        new = step(A, S, y, Wp, I, active, Q, B, L, opt.smoothness, prior)
        change = np.abs(new / max(new.sum(), 1e-300) - I / max(I.sum(), 1e-300)).sum()
        I = new
        its += 1
        if change < opt.tolerance:
            break
    rho, G = _albedo(A, S, I, y, W)
    pred = rho[:, None] * G
    ok = (W > 0) & (pred > 0)
    rel = np.where(ok, (y - pred) / np.where(ok, pred, 1.0), 0.0)
    return I, {"polish_iterations": its, "trimmed": trimmed,
               "rms_relative_residual": float(np.sqrt(np.mean(rel[ok] ** 2))) if ok.any() else 0.0,
               "covariance": _intensity_covariance(A, S, y, Wp, I, active, Q, B, L, opt.smoothness, prior,
                                                   comp_of_bar)}


def _scale_components(M: np.ndarray, S_bar: np.ndarray, min_samples: int) -> tuple[np.ndarray, list]:
    """Which bars share one scale in the face photos: frames are tied when `min_samples` samples
    are usable in both (their ratio cancels the albedo) or when they light a common bar; the bars
    of each connected group of frames are one component (B,), -1 for bars no frame lights. Each
    component's scale is the albedo's, unknown: only the reference (a) can set it."""

    both = M.T.astype(np.int64) @ M.astype(np.int64)
    shared = (S_bar.astype(np.int64) @ S_bar.T.astype(np.int64)) > 0
    n, comp = connected_components((both >= min_samples) | shared, directed=False)
    of_bar = np.full(S_bar.shape[1], -1)
    for f in range(S_bar.shape[0]):
        of_bar[S_bar[f]] = comp[f]
    groups = [np.flatnonzero(of_bar == k) for k in range(n)]
    return of_bar, [g for g in groups if g.size]


def _intensity_covariance(A, S, y, W, I, active, Q, B, L, smoothness, prior=None, comp_of_bar=None) -> np.ndarray:
    """Covariance (P, P) of the intensities from the photos' noise: s^2 (H_s + R + k sum_c u_c u_c^T)^-1
    over the active points, H_s the Gauss-Newton matrix with the albedos eliminated (as in
    _gn_step), R the regularization, k u_c u_c^T a ridge that pins each scale component's scale
    (_scale_components: which only the reference sets) and s^2 the weighted residuals' variance per
    degree of freedom over the samples usable in two or more frames (the others fit exactly and
    tell nothing). Infinite where no such sample is left: then the photos measured nothing but
    the albedo. It is what the photos' noise leaves of each intensity, not the model's own errors."""
    rho, G = _albedo(A, S, I, y, W)
    r = y - rho[:, None] * G
    P = A.shape[1]
    H, _ = _frame_normal_matrix(A, S, W, rho)
    D = np.sum(W * G * G, axis=1)
    use = D > 0
    C = rho[use, None] * A[use] * ((W[use] * G[use]) @ S.astype(float))
    Hs = H - C.T @ (C / D[use, None])
    M = 0.5 * (Hs + Hs.T) + (_regularized(H, Q, B, L, smoothness, prior) - H)
    kappa = max(np.trace(Hs) / P, 1e-300)
    comp = np.zeros(B, int) if comp_of_bar is None else np.asarray(comp_of_bar)
    point_comp = np.repeat(comp, L)
    for k in np.unique(comp[comp >= 0]):
        u = np.where(point_comp == k, I, 0.0)
        if np.linalg.norm(u) > 0:
            u = u / np.linalg.norm(u)
            M = M + kappa * np.outer(u, u)
    a = np.flatnonzero(active)
    multi = np.count_nonzero(W > 0, axis=1) >= 2
    rows = int(np.count_nonzero(W[multi] > 0))
    dof = rows - int(np.count_nonzero(multi)) - a.size
    cov = np.zeros((P, P))
    if a.size == 0:
        return cov
    if dof < 10:
        cov[np.ix_(a, a)] = np.inf
        return cov
    s2 = float(np.sum((W * r * r)[multi])) / dof
    cov[np.ix_(a, a)] = s2 * np.linalg.pinv(M[np.ix_(a, a)], rcond=1e-12, hermitian=True)
    return cov


def calibrate_from_faces(mesh: Mesh, views: Sequence[FaceView], frames: Sequence[tuple[str, object]],
                         names: Sequence[str], rects: Sequence[Rectangle],
                         reference: IntensityCalibration | None = None,
                         options: FaceFitOptions | None = None, raycaster=None,
                         polarizer_axes: Sequence | None = None) -> IntensityCalibration:
    """Calibration (b): point intensities from cross-polarized photos of the face.

    frames: (frame name, bar names on or "all"); every view holds an image for each frame.
    Model, per face sample x (a visible mesh point on a regular pixel grid of each view) and frame
    f with bars S_f on:  y = ρ_x · Σ_{k ∈ S_f} I_k A_xk,
        A_xk = 0.5/π · V_k(x) · max(0, n·l_k) · max(0, n_k·(−l_k)) / d_k² · T_k(x)
    (0.5: the analyzer passes half of the depolarized diffuse light; V by ray casting; n the
    interpolated mesh normal). ρ_x is one unknown per (view, sample, channel): it absorbs every
    factor a sample shares across frames (albedo, the analyzer, vignetting). The one factor that
    differs between lights is the paper's diffuse modulation T = 1 − s0 (Sec. 5): s0 the Fresnel
    gain of the specular reflection that takes the bar's linearly polarized light
    (`polarizer_axes`, world vectors per bar, None = unpolarized) into the view, at η =
    `transmission_ior` (default 1.4), i.e. at the half vector of l and v (`diffuse_modulation`,
    what synth's composition applies). `transmission_model="normal"` uses the Fresnel
    transmission at the macro normal instead (`entrance_transmission`); on the synthetic sample
    capture that one is wrong by up to ±12 % per light and view against the photos' factor.
    `transmission_ior=None` turns T off.

    Albedo elimination: a linear albedo-free start (ratio rows y_xf g_xr − y_xr g_xf = 0, see
    `_ratio_normal_matrix`, weighted per (view, frame) by 1 / the frame's median pixel), robust
    trimming, then `polish_iterations` Gauss-Newton steps on the joint problem with each ρ_x
    eliminated by its Schur complement (`_gn_step`) and inverse-variance weights 1/μ² from the
    model's prediction μ (noise proportional to the signal). The older alternating steps (ρ in
    closed form, then NNLS for I; `polish_method="alternating"`, `polish_weights="frame"`)
    converge slowly along the direction an albedo change nearly compensates (upper against
    lower bars) and are biased by noisy photos: on the sample capture they left upper pairs
    −5 % and lower pairs +5 %. At least one sample must be lit in two frames with different
    bars, else the bars' relative scale is unobservable (the all-on frame provides it).

    Masks: saturated/non-finite pixels; samples seen at grazing angles or at silhouettes; per
    (sample, frame): light near the terminator (0 < n·l < grazing_cos) or on a shadow boundary
    (visibility of a point differs from a grid neighbour's, or within a bar) or within
    `specular_cone_deg` of the mirror direction (the half vector near the normal: specular leak
    through the analyzer), if those terms carry more than `unreliable_share` of the frame's
    unshadowed light (so one highlight among 32 bars on does not discard the all-on frame); then
    `trim_rounds` of robust trimming of relative residuals beyond `trim_sigma` MAD-sigmas
    (highlights, interreflection, noise).

    Scale: with unknown albedo only relative intensities are observable (per channel). With a
    `reference`, each channel is scaled once so that the total over all bars equals the
    reference's total; without one the albedo scale is arbitrary (diagnostics["scale"]).
    """

    opt = options or FaceFitOptions()
    _check_rects(names, rects)
    if not views:
        raise FaceLightError("face calibration needs at least one cross-polarized view")
    if opt.transmission_model not in ("half_vector", "normal"):
        raise FaceLightError(f"unknown transmission_model {opt.transmission_model!r} (expected 'half_vector' or 'normal')")
    if opt.polish_method not in ("gauss_newton", "alternating") or opt.polish_weights not in ("relative", "frame"):
        raise FaceLightError(f"unknown polish_method {opt.polish_method!r} or polish_weights {opt.polish_weights!r}")
    fnames, S_bar = _frame_bars(frames, names)
    F, B, L = len(fnames), len(names), opt.points_per_bar
    if F == 0:
        raise FaceLightError("face calibration needs at least one frame")
    t_start = time.perf_counter()

    rc = raycaster or RayCaster(mesh)
    vnormals = mesh.vertex_normals()
    pos = point_positions(rects, L)  # (B, L, 3)
    P = B * L
    pos_flat = pos.reshape(P, 3)
    pnorm = np.repeat(np.array([r.normal for r in rects]), L, axis=0)
    bar_of = np.repeat(np.arange(B), L)
    S = S_bar[:, bar_of]  # (F, P)
    pol_flat = None
    if polarizer_axes is not None:
        if len(polarizer_axes) != B:
            raise FaceLightError(f"face calibration: {len(polarizer_axes)} polarizer axes for {B} bars")
        pol = np.array([np.full(3, np.nan) if a is None else np.asarray(a, dtype=np.float64).reshape(3)
                        for a in polarizer_axes])
        pol_flat = np.repeat(pol, L, axis=0)

    Ys, As, Ms, view_of = [], [], [], []
    per_view = {}
    for vi, view in enumerate(views):
        cam = view.camera
        missing = [f for f in fnames if f not in view.images]
        if missing:
            raise FaceLightError(f"camera {cam.name!r} has no image for frame {missing[0]!r}")
        uv, x, n, fn, to_cam, ok, stride, block = _view_samples(rc, mesh, vnormals, cam, opt.samples_per_view, opt)
        gh, gw = ok.shape
        flat_ok = ok.reshape(-1)
        idx = np.flatnonzero(flat_ok)
        xs, ns, fns, vs = x.reshape(-1, 3)[idx], n.reshape(-1, 3)[idx], fn.reshape(-1, 3)[idx], to_cam.reshape(-1, 3)[idx]
        A, A_free, cos_i, vis, ldir = _geometry(rc, xs, ns, fns, pos_flat, pnorm, opt.transmission_ior, pol_flat,
                                                vs, opt.transmission_model)
        # --- unreliable light terms: terminator, shadow boundaries -------------------------
        lit_free = A_free > 0
        frac = np.zeros((gh * gw, B))
        cnt = np.zeros((len(idx), B))
        vsum = np.zeros((len(idx), B))
        np.add.at(cnt.T, bar_of, lit_free.T.astype(float))
        np.add.at(vsum.T, bar_of, (vis & lit_free).T.astype(float))
        fr = np.where(cnt > 0, vsum / np.maximum(cnt, 1), 1.0)
        frac[idx] = fr
        jump = _grid_neighbour_jump(frac.reshape(gh, gw, B), ok).reshape(-1, B)[idx]
        boundary_bar = (jump > opt.boundary_jump) | ((fr > 0) & (fr < 1))  # (N, B)
        # --- specular cone: the half vector of light and view close to the normal ---------
        hvec = unit(ldir + vs[:, None, :])
        spec = (np.einsum("npi,ni->np", hvec, ns) > np.cos(np.deg2rad(opt.specular_cone_deg))) & lit_free
        unreliable = (lit_free & boundary_bar[:, bar_of]) | ((cos_i > 0) & (cos_i < opt.grazing_cos)) | spec
        U = A_free * unreliable  # (N, P)
        # --- observations -------------------------------------------------------------------
        blk = block.reshape(-1, block.shape[-1])[idx]  # (N, stride²) flat pixel indices
        Y = np.empty((len(idx), F, 3))
        good = np.ones((len(idx), F), bool)
        for f, fname in enumerate(fnames):
            img = as_image(view.images[fname], cam, f"face photo {fname!r}").reshape(-1, 3)
            vals = img[blk]  # (N, s², 3)
            good[:, f] = np.all(np.isfinite(vals), axis=(1, 2))
            if opt.saturation is not None:
                good[:, f] &= np.all(vals < opt.saturation, axis=(1, 2))
            Y[:, f] = np.where(good[:, f, None], np.nan_to_num(vals).mean(axis=1), 0.0)
        Y = np.where(good[..., None], Y, 0.0)
        Sf = S.astype(float)
        G_free = A_free @ Sf.T  # (N, F): unshadowed light of each frame (intensity-free proxy)
        share = (U @ Sf.T) / np.maximum(G_free, 1e-300)
        lit_f = (A @ Sf.T) > 1e-6 * np.maximum(G_free.max(), 1e-300)
        mask = good & (share <= opt.unreliable_share) & lit_f
        Ys.append(Y)
        Ms.append(mask)
        As.append(A)
        view_of.append(np.full(len(idx), vi))
        per_view[cam.name] = {"stride_px": stride, "samples": int(len(idx)),
                              "rows": int(mask.sum()),
                              "masked_unreliable": int((good & (share > opt.unreliable_share)).sum()),
                              "masked_bad_pixels": int((~good).sum())}
        if not cam.cross_polarized:
            per_view[cam.name]["note"] = "camera has no polarizer: specular light is not suppressed"
    A = np.concatenate(As) if As else np.zeros((0, P))
    Y = np.concatenate(Ys)
    M = np.concatenate(Ms)
    view_of = np.concatenate(view_of)
    N = len(A)
    t_geom = time.perf_counter() - t_start
    if N == 0 or not M.any():
        raise FaceLightError("face calibration: no usable face samples (check the mesh, cameras and frames)")
    # frame weights per (view, frame): 1 / median luminance of the kept pixels
    fw = np.ones((len(views), F))
    lum = Y.mean(axis=2)
    for vi in range(len(views)):
        for f in range(F):
            sel = (view_of == vi) & M[:, f]
            med = np.median(lum[sel, f]) if sel.any() else 0.0
            fw[vi, f] = 1.0 / med if med > 0 else 0.0
    W0 = M * fw[view_of]  # (N, F)
    comp_of_bar, components = _scale_components(M, S_bar, opt.min_samples_per_point)

    # points constrained by the data
    rows_per_point = (M.astype(float) @ S.astype(float)) * (A > 0)
    support = rows_per_point.sum(axis=0) if N else np.zeros(P)
    active = support >= opt.min_samples_per_point

    if reference is not None and (list(reference.names) != list(names) or reference.intensities.shape[1] != L):
        raise FaceLightError("face calibration: the reference calibration has other bars or points per bar")
    Q = _second_differences(rects, L)
    groups = tied_groups(S_bar)
    I = np.zeros((P, 3))
    info = {"polish_iterations": [], "trimmed": [], "rms_relative_residual": []}
    bar_cov = np.zeros((3, B, B))
    C_bar = np.repeat(np.eye(B), L, axis=0)  # (P, B): sums a bar's points
    for ch in range(3):
        prior = None
        if reference is not None and opt.reference_prior > 0 and groups:
            ref_tot = reference.totals()[:, ch]
            if np.all(ref_tot > 0):
                prior = (_prior_matrix(ref_tot, groups, B, L), opt.reference_prior)
        Ic, stats = _solve_channel(A, S, Y[:, :, ch], W0, active, Q, B, L, opt, prior, comp_of_bar)
        I[:, ch] = Ic
        cov = stats.pop("covariance")
        finite = np.isfinite(cov)
        bar_cov[ch] = C_bar.T @ np.where(finite, cov, 0.0) @ C_bar
        bar_cov[ch][(C_bar.T @ (~finite).astype(float) @ C_bar) > 0] = np.inf
        for k in info:
            info[k].append(stats[k])

    inten = I.reshape(B, L, 3)
    seen = active.reshape(B, L)
    scale = np.ones(3)
    scale_note = "arbitrary (albedo scale): no reference calibration"
    if reference is not None:
        both = seen & reference.seen
        scale = np.ones((B, 3))
        for g in components:  # one scale per component: the faces tie nothing across them
            ref_tot = np.where(both[g, :, None], reference.intensities[g], 0.0).sum(axis=(0, 1))
            own_tot = np.where(both[g, :, None], inten[g], 0.0).sum(axis=(0, 1))
            scale[g] = np.where(own_tot > 0, ref_tot / np.where(own_tot > 0, own_tot, 1.0), 1.0)
        scale_note = ("per channel, total over all bars matched to the mirror calibration" if len(components) <= 1
                      else f"per channel and per scale component ({len(components)}: bars the face frames do not tie "
                           "together), its total matched to the mirror calibration")
        inten = inten * scale[:, None, :]
        scale = scale[0] if len(components) <= 1 else scale
        # points the faces cannot see keep the reference's value
        inten = np.where(seen[..., None], inten, reference.intensities)
    n_unseen = int(np.sum(~seen))
    raw_tot = I.reshape(B, L, 3).sum(axis=1)
    inv_tot = np.where(raw_tot > 0, 1.0 / np.where(raw_tot > 0, raw_tot, 1.0), 0.0)  # (B, 3)
    with np.errstate(invalid="ignore"):
        rel_cov = np.mean([bar_cov[ch] * np.outer(inv_tot[:, ch], inv_tot[:, ch]) for ch in range(3)], axis=0)
    rel_cov = np.where(np.isnan(rel_cov), np.inf, rel_cov)
    rel_sigma = np.where(raw_tot.min(axis=1) > 0, np.sqrt(np.maximum(np.diag(rel_cov), 0.0)), np.inf)
    diag = {"views": per_view, "frames": fnames, "samples": int(N), "rows": int(M.sum()),
            "bar_sigma_relative": rel_sigma, "bar_covariance_relative": rel_cov,
            "scale_components": [[names[b] for b in g] for g in components],
            "tied_bars": [[names[b] for b in g] for g in groups],
            "tied_split": ("from the photos' shading, pulled towards the reference's ratios "
                           f"(reference_prior={opt.reference_prior})" if groups and reference is not None
                           else "from the photos' shading alone" if groups else "no tied bars"),
            "points_constrained": int(active.sum()), "scale": scale.tolist(), "scale_note": scale_note,
            "time_geometry_s": t_geom, "time_total_s": time.perf_counter() - t_start, **info}
    msg = "" if n_unseen == 0 else (f"{n_unseen} point lights light no usable face sample "
                                    + ("(kept from the reference)" if reference is not None else "(intensity 0)"))
    return IntensityCalibration("faces", list(names), pos, inten, seen, diag, success=True, message=msg)


# --- comparisons and output ------------------------------------------------------------------
def compare(a: IntensityCalibration, b: IntensityCalibration) -> dict:
    """Per-bar disagreement of b against a, in per cent of a's total (mean over RGB), and the
    per-channel values: {bar: {"percent": x, "percent_rgb": [..], "total_a": .., "total_b": ..}}."""
    out = {}
    ta, tb = a.totals(), b.totals()
    for i, name in enumerate(a.names):
        j = b.index(name)
        with np.errstate(divide="ignore", invalid="ignore"):
            rgb = np.where(ta[i] > 0, 100.0 * (tb[j] - ta[i]) / np.where(ta[i] > 0, ta[i], 1.0), np.nan)
        pct = float(100.0 * (tb[j].mean() - ta[i].mean()) / ta[i].mean()) if ta[i].mean() > 0 else float("nan")
        out[name] = {"percent": pct, "percent_rgb": rgb.tolist(), "total_a": ta[i].tolist(), "total_b": tb[j].tolist()}
    return out


def apply_to_lights(lights: Lights, calib: IntensityCalibration, rects: Sequence[Rectangle] | None = None) -> Lights:
    """A copy of `lights` whose bars carry the calibration's points (positions and intensities);
    bars missing from `lights` are added when `rects` (in the calibration's order) is given."""
    bars = []
    have = {b.name: b for b in lights.bars}
    for i, name in enumerate(calib.names):
        if name in have:
            old = have[name]
            rect = old.rect
            extra = dict(old.extra)
            res = old.residual_px
        elif rects is not None:
            rect, extra, res = rects[i], {}, 0.0
        else:
            raise FaceLightError(f"lights have no bar named {name!r}")
        extra["intensity_method"] = calib.method
        bars.append(BarLight(name, rect, calib.positions[i].copy(), calib.intensities[i].copy(), res, extra))
    names = set(calib.names)
    bars += [b for b in lights.bars if b.name not in names]
    return Lights(lights.sphere_center, lights.sphere_radius, bars, lights.envmap, dict(lights.extra))


# --- a whole capture -------------------------------------------------------------------------
#: a bar whose two calibrations disagree by more than this (relative, after the common scale)
#: takes the mirror's: one of them is wrong there, and (a) measures each bar directly
DISAGREEMENT_LIMIT = 0.15
#: (a)'s relative uncertainty per bar: the spread of the unpolarized cameras' own estimates, not
#: below MIRROR_SIGMA_FLOOR (its measured error on exact renders is 0.3-0.4 %, docs/lights.md;
#: the floor leaves room for what renders lack), and MIRROR_SIGMA_ONE_VIEW when one camera alone
#: sees the bar (no spread to measure; the order of (a)'s errors on real photos, paper Sec. 4)
MIRROR_SIGMA_FLOOR = 0.01
MIRROR_SIGMA_ONE_VIEW = 0.05


def _lit(bars_on, names) -> set:
    return set(names) if bars_on == "all" else set(bars_on)


def identifiable_bars(frames: Sequence[tuple[str, object]], names: Sequence[str]):
    """Which bars the face frames can calibrate, and with which frames.

    A frame that lights a strict subset of the bars separates them from the rest; a bar lit only
    where every bar is lit (the all-on frame) is tied to all the others: the face photos see only
    their sum, and calibration (b) would have to split it by shading alone (on a capture with 4 of
    12 pairs in frames that split was -93 % ... +400 % off). Returns (identifiable bar names, the
    frames whose bars are all identifiable: those (b) uses, the frames it leaves out)."""
    every = set(names)
    ident = set()
    for _, on in frames:
        lit = _lit(on, names)
        if lit != every:
            ident |= lit
    used = [(f, on) for f, on in frames if _lit(on, names) <= ident]
    left = [f for f, on in frames if not _lit(on, names) <= ident]
    return ident, used, left


def mirror_uncertainty(cameras: Sequence[Camera], images: Sequence, names: Sequence[str], rects, center, radius,
                       points_per_bar: int, reflectance=1.0, blur_px: Mapping[str, float] | None = None,
                       known: Mapping[str, tuple[object, IntensityCalibration]] | None = None
                       ) -> tuple[np.ndarray, dict]:
    """(a)'s relative uncertainty per bar (B,): the spread (standard deviation over views) of the
    per-bar totals that each unpolarized camera's mirror photo gives alone, over the views that
    see all of the bar's cells, floored (MIRROR_SIGMA_FLOOR; MIRROR_SIGMA_ONE_VIEW for a bar one
    view sees). Returns it with each view's totals. `known`: camera name -> (photo, its one-view
    calibration) already made with the same arguments, used for that photo instead of a second
    run (a blurred view costs 1-3.5 s)."""
    per_view, totals, seen = {}, [], []
    for cam, img in zip(cameras, images):
        done = (known or {}).get(cam.name)
        c = done[1] if done is not None and done[0] is img else calibrate_from_mirror(
            [cam], [img], names, rects, center, radius, points_per_bar, reflectance, blur_px=blur_px)
        t = c.totals().mean(axis=1)
        totals.append(t)
        seen.append(c.seen.all(axis=1))
        per_view[cam.name] = t.tolist()
    T, V = np.array(totals).reshape(-1, len(names)), np.array(seen).reshape(-1, len(names))
    sigma = np.full(len(names), MIRROR_SIGMA_ONE_VIEW)
    for b in range(len(names)):
        t = T[V[:, b], b]
        if t.size >= 2 and t.mean() > 0:
            sigma[b] = max(float(np.std(t, ddof=1) / t.mean()), MIRROR_SIGMA_FLOOR)
    return sigma, per_view


@dataclass
class IntensityReport:
    """Both calibrations of a capture, their per-bar disagreement (%), what each bar took and why
    (`choices`), the warnings a user must see, and the lights carrying the result. `chosen`:
    "mirror" when no bar took the faces' calibration, else "per bar" (see `choices`)."""

    mirror: IntensityCalibration
    faces: IntensityCalibration | None
    disagreement: dict
    lights: Lights
    chosen: str
    choices: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    decisions: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"chosen": self.chosen, "mirror": self.mirror.to_dict(),
                "faces": self.faces.to_dict() if self.faces is not None else None,
                "disagreement_percent": {k: v["percent"] for k, v in self.disagreement.items()},
                "per_bar": self.choices, "warnings": list(self.warnings), "decisions": list(self.decisions)}


def _polarizer_axes(capture, lights: Lights, names):
    axes = []
    for name in names:
        try:
            kind = capture.bar(name).polarizer_axis
        except FaceLightError:
            kind = None
        rect = lights.bar(name).rect
        axes.append(rect.width_axis if kind == "width" else rect.height_axis if kind == "height" else None)
    return axes


def _subset(calib: IntensityCalibration, keep: Sequence[str]) -> IntensityCalibration:
    idx = [calib.index(n) for n in keep]
    return IntensityCalibration(calib.method, list(keep), calib.positions[idx], calib.intensities[idx],
                                calib.seen[idx], dict(calib.diagnostics), calib.success, calib.message)


def combine_calibrations(mirror: IntensityCalibration, mirror_sigma: np.ndarray, faces: IntensityCalibration | None,
                         identifiable: set, limit: float = DISAGREEMENT_LIMIT):
    """Each bar's intensities from the two calibrations (the decision is recorded per bar):
    - not identifiable from the face frames (identifiable_bars), or unseen by them: (a);
    - (a) and (b) disagree by more than `limit` after (b)'s scale: (a), with a warning. The scale
      (one per channel and per scale component of (b): the faces see intensities only up to the
      albedo's scale, and nothing ties bars of different components) is refitted without such
      bars, twice, so a wild one cannot move the others;
    - otherwise both, weighted by their uncertainties, jointly over those bars: the log totals x
      minimize (x - a)^T W_a (x - a) + (x - b)^T W_b (x - b), W_a = diag(1 / sigma_a^2) with (a)'s
      spread over views (`mirror_sigma`), W_b the pseudo-inverse of (b)'s relative covariance
      from the photos' noise (diagnostics["bar_covariance_relative"]) without each component's
      scale direction (only the reference sets those). A pair lit only together is tied in (b): its
      split is weakly seen, its sum well, and the joint weighting keeps the sum from (b) and the
      split from (a). The points keep (b)'s profile along the bar.
    Returns (the combined calibration, per-bar records, warnings)."""
    names = list(mirror.names)
    inten = mirror.intensities.copy()
    choices, warnings = {}, []
    Ta = mirror.totals()
    use, keep, unmeasured = {}, [], {}
    if faces is not None:
        fi = {n: faces.index(n) for n in faces.names}
        Tb = {n: faces.totals()[fi[n]] for n in fi}
        cand = [n for n in names if n in fi and n in identifiable and faces.seen[fi[n]].all()
                and mirror.seen[mirror.index(n)].all() and np.all(Ta[mirror.index(n)] > 0) and np.all(Tb[n] > 0)]
        sig_rel = np.asarray(faces.diagnostics.get("bar_sigma_relative", np.zeros(len(faces.names))), dtype=float)
        unmeasured = {n: float(sig_rel[fi[n]]) for n in cand if not sig_rel[fi[n]] <= limit}
        cand = [n for n in cand if n not in unmeasured]
        groups = faces.diagnostics.get("scale_components") or [list(faces.names)]
        comp = {n: k for k, g in enumerate(groups) for n in g}
        for k in range(len(groups)):  # each scale component's own scale, from its bars that agree
            members = [n for n in cand if comp.get(n) == k]
            agree, d, scale = list(members), {}, np.ones(3)
            for _ in range(3):
                if not agree:
                    break
                scale = (np.sum([Ta[mirror.index(n)] for n in agree], axis=0)
                         / np.maximum(np.sum([Tb[n] for n in agree], axis=0), 1e-300))
                d = {n: float(np.mean(Tb[n] * scale) / np.mean(Ta[mirror.index(n)]) - 1.0) for n in members}
                agree = [n for n in members if abs(d[n]) <= limit]
            use.update({n: (d[n], scale) for n in members})
            keep += agree
    weights = {}
    if keep:
        ia = [mirror.index(n) for n in keep]
        ib = [faces.index(n) for n in keep]
        xa = np.log(Ta[ia].mean(axis=1))
        xb = np.log(np.array([(Tb[n] * use[n][1]).mean() for n in keep]))
        Wa = np.diag(1.0 / np.maximum(np.asarray(mirror_sigma, dtype=np.float64)[ia], 1e-6) ** 2)
        cov_b = np.asarray(faces.diagnostics.get("bar_covariance_relative"), dtype=np.float64)
        k = len(keep)
        if cov_b.ndim == 2 and cov_b.shape[0] == len(faces.names) and np.all(np.isfinite(cov_b[np.ix_(ib, ib)])):
            Pm = np.eye(k)  # without each component's scale (only the reference sets those)
            for g in {comp.get(n) for n in keep}:
                e = np.array([1.0 if comp.get(n) == g else 0.0 for n in keep])
                Pm = Pm - np.outer(e, e) / e.sum()
            Wb = Pm @ np.linalg.pinv(Pm @ cov_b[np.ix_(ib, ib)] @ Pm, rcond=1e-10, hermitian=True) @ Pm
        else:  # the photos measured no ratio between these bars (no sample usable in two frames)
            Wb = np.zeros((k, k))
        M = Wa + Wb
        x = np.linalg.solve(M, Wa @ xa + Wb @ xb)
        share = 1.0 - np.diag(np.linalg.solve(M, Wa))  # how much of each bar's estimate is (b)'s
        for n, xi, xbi, sh in zip(keep, x, xb, share):
            weights[n] = (float(np.exp(xi - xbi)), float(np.clip(sh, 0.0, 1.0)))
    for b, n in enumerate(names):
        rec = {"mirror_total": float(Ta[b].mean()), "mirror_sigma_relative": float(mirror_sigma[b])}
        if n not in use:
            why = ("not identifiable from the face frames (lit only where every bar is lit)" if faces is not None
                   and n not in identifiable else "no face calibration" if faces is None
                   else f"the face frames measure it only to ±{100 * unmeasured[n]:.0f} % (limit {100 * limit:g} %): "
                        "too few samples lit in two or more frames" if n in unmeasured
                   else "the face frames see too little of it")
            rec.update({"source": "mirror", "reason": why})
            choices[n] = rec
            continue
        dis, scale = use[n]
        j = faces.index(n)
        sig_b = faces.diagnostics.get("bar_sigma_relative")
        rec.update({"faces_total": float((Tb[n] * scale).mean()), "disagreement_percent": 100.0 * dis,
                    "faces_sigma_relative": float(np.asarray(sig_b)[j]) if sig_b is not None else None})
        if n not in weights:
            rec.update({"source": "mirror", "reason": f"the mirror and face calibrations disagree by {100 * dis:+.1f} % "
                                                      f"(limit {100 * limit:g} %)"})
            warnings.append(f"{n}: the mirror and face calibrations disagree by {100 * dis:+.1f} % (limit "
                            f"{100 * limit:g} %): it keeps the mirror's intensities; check its face frames and geometry")
            choices[n] = rec
            continue
        factor, fb = weights[n]
        inten[b] = faces.intensities[j] * scale * factor
        rec.update({"source": "faces" if fb >= 0.99 else "mirror" if fb <= 0.01 else "combined",
                    "faces_weight": fb, "total": float(inten[b].sum(axis=0).mean()),
                    "reason": f"both, by their uncertainties (the faces' share {fb:.2f})"})
        choices[n] = rec
    if unmeasured:
        warnings.append(f"{len(unmeasured)} bar(s) are measured by the face frames only to worse than "
                        f"±{100 * limit:g} % (too few samples lit in two or more frames): they keep the mirror's "
                        f"intensities ({', '.join(sorted(unmeasured))})")
    out = IntensityCalibration("combined", names, mirror.positions.copy(), inten, mirror.seen.copy(),
                               {"per_bar": choices}, True, "")
    return out, choices, warnings


def calibrate_intensities(lights: Lights, mirror_views: Sequence, plain_views: Sequence, frames: Sequence,
                          face_views_of=None, mesh_of=None, polarizer_axes_of=None,
                          points_per_bar: int = DEFAULT_POINTS, faces: bool = True,
                          options: FaceFitOptions | None = None, reflectance=1.0,
                          disagreement_limit: float = DISAGREEMENT_LIMIT,
                          blur_px: Mapping[str, float] | None = None) -> IntensityReport:
    """Both calibrations and each bar's choice between them (combine_calibrations), from data in
    memory: `mirror_views` [(camera, mirror photo)] for (a), `plain_views` the same for every
    unpolarized view ((a)'s uncertainty), `frames` [(frame name, bars on or "all")] photographed by
    the cross-polarized cameras, `face_views_of(frame names)` -> [FaceView] of those cameras,
    `mesh_of()` -> the face mesh, `polarizer_axes_of(bar names)` -> each bar's polarizer axis
    (world) or None (the callables are called only when calibration (b) runs); `blur_px` the mirror
    photos' blur per camera (calibrate_from_mirror)."""
    names = [b.name for b in lights.bars]
    rects = [b.rect for b in lights.bars]
    mirror = calibrate_from_mirror([c for c, _ in mirror_views], [i for _, i in mirror_views], names, rects,
                                   lights.sphere_center, lights.sphere_radius, points_per_bar, reflectance,
                                   blur_px=blur_px)
    known = {mirror_views[0][0].name: (mirror_views[0][1], mirror)} if len(mirror_views) == 1 else None
    sigma_a, per_view = mirror_uncertainty([c for c, _ in plain_views], [i for _, i in plain_views], names, rects,
                                           lights.sphere_center, lights.sphere_radius, points_per_bar, reflectance,
                                           blur_px=blur_px, known=known)
    mirror.diagnostics["bar_sigma_relative"] = sigma_a
    mirror.diagnostics["per_view_totals"] = per_view
    face, decisions = None, []
    ident, used, left = identifiable_bars(frames, names)
    if faces and face_views_of is not None and used:
        keep = [n for n in names if n in ident]
        if left:
            decisions.append(f"face calibration (b) without frame(s) {', '.join(left)}: they light bars no other frame "
                             f"separates ({len(names) - len(keep)} bars keep the mirror's intensities)")
        opt = options or FaceFitOptions(points_per_bar=points_per_bar)
        face = calibrate_from_faces(mesh_of(), face_views_of([f for f, _ in used]), used, keep,
                                    [lights.bar(n).rect for n in keep], reference=_subset(mirror, keep), options=opt,
                                    polarizer_axes=polarizer_axes_of(keep) if polarizer_axes_of else None)
    elif faces and face_views_of is not None and frames:
        decisions.append("face calibration (b) skipped: no face frame lights a subset of the bars")
    final, choices, warnings = combine_calibrations(mirror, sigma_a, face, ident, disagreement_limit)
    if face is not None:
        unident = [n for n in names if choices[n]["reason"].startswith("not identifiable")]
        if unident:
            warnings.append(f"{len(unident)} bar(s) are lit only where every bar is lit, so the face frames cannot "
                            f"calibrate them: they keep the mirror's intensities ({', '.join(unident[:8])}"
                            + (", ..." if len(unident) > 8 else "") + ")")
    disagreement = compare(_subset(mirror, face.names), face) if face is not None else {}
    chosen = "per bar" if any(c["source"] != "mirror" for c in choices.values()) else "mirror"
    return IntensityReport(mirror, face, disagreement, apply_to_lights(lights, final), chosen, choices, warnings,
                           decisions)


def calibrate_capture(capture, lights: Lights, points_per_bar: int = DEFAULT_POINTS,
                      mirror_cameras="frontal", faces: bool = True, options: FaceFitOptions | None = None,
                      reflectance=1.0, disagreement_limit: float = DISAGREEMENT_LIMIT,
                      mirror_images: Mapping | None = None,
                      blur_px: Mapping[str, float] | None = None) -> IntensityReport:
    """`calibrate_intensities` for a loaded capture (capture.load_capture) and reconstructed bars.

    mirror_cameras: "frontal" (the paper: the most frontal unpolarized camera), "all" (every
    unpolarized camera with a mirror photo, averaged) or a list of camera names; every
    unpolarized camera's photo measures (a)'s uncertainty. The face calibration uses the
    cross-polarized cameras and the frames that light only identifiable bars
    (identifiable_bars), for those bars only; it is skipped when there are none.
    `mirror_images`: camera name -> mirror photo already read (else read from the capture);
    `blur_px`: camera name -> the mirror photos' blur (the outline stage's estimate).
    """

    ms = capture.mirror_sphere
    if ms is None or not ms.images:
        raise FaceLightError("the capture has no mirror-sphere photos", "capture.json: mirror_sphere")
    with_photo = [c for c in capture.cameras if c.name in ms.images and not c.cross_polarized]
    if not with_photo:
        raise FaceLightError("no unpolarized camera has a mirror-sphere photo", "capture.json: mirror_sphere.images")
    if mirror_cameras == "frontal":
        cams = [default_camera(with_photo, lights.sphere_center)]
    elif mirror_cameras == "all":
        cams = with_photo
    else:
        cams = [capture.camera(n) for n in mirror_cameras]
        for c in cams:
            if c.name not in ms.images:
                raise FaceLightError(f"camera {c.name!r} has no mirror photo", "capture.json: mirror_sphere.images")
    cache = dict(mirror_images or {})

    def photo(cam):
        if cam.name not in cache:
            cache[cam.name] = read_exr(capture.path(ms.images[cam.name]))
        return cache[cam.name]

    cross = [c for c in capture.cameras if c.cross_polarized]
    frames = [f for f in capture.frames if all(c.name in f.images for c in cross)] if cross else []
    return calibrate_intensities(
        lights, [(c, photo(c)) for c in cams], [(c, photo(c)) for c in with_photo],
        [(f.name, f.bars_on(capture.bars)) for f in frames],
        face_views_of=(lambda used: [FaceView(c, {f: read_exr(capture.path(capture.frame(f).images[c.name]))
                                                  for f in used}) for c in cross]) if cross else None,
        mesh_of=lambda: load_obj(capture.path(capture.mesh)),
        polarizer_axes_of=lambda keep: _polarizer_axes(capture, lights, keep),
        points_per_bar=points_per_bar, faces=faces, options=options, reflectance=reflectance,
        disagreement_limit=disagreement_limit, blur_px=blur_px)
