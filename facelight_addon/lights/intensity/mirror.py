"""Calibration (a) from HDR mirror-sphere photos (`calibrate_from_mirror`, see lights.intensity),
and its uncertainty per bar: the spread of the unpolarized cameras' own estimates
(`mirror_uncertainty`)."""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from ...base.errors import FaceLightError
from ...geometry.camera import Camera
from ..mirror_pixels import as_image, bar_assignment, pixel_footprints, sphere_box
from ..model import Rectangle
from ..outline import BLUR_MIN_PX, cells_per_pixel
from .blurred import BLUR_SPREAD, fine_coverage, fit_blur
from .calibration import DEFAULT_POINTS, IntensityCalibration, check_rects, point_positions
from .footprints import bar_contributions, cells_seen, ring_background

#: a pixel belongs to a bar if its reflected ray passes this close to the rectangle (radians);
#: bars of a pair 0.1 m apart at 1 m leave a ~2.3° gap, so 1.5° cannot steal from the neighbour
DEFAULT_MARGIN_RAD = np.deg2rad(1.5)


#: default brightness threshold: this fraction of the 99.9th percentile of the sphere's pixels
DEFAULT_THRESHOLD_FRACTION = 0.01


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
    check_rects(names, rects)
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
        background = ring_background(p, r, omega, val, valid, rects, margin_rad, reach)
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
        contrib, given, fallback = bar_contributions(rects, bar, cover, pv, rv, wv, pc, rc, iy, ix, pos, footprint,
                                                     radiance, Lv, pixel_studio, studio, B, L)
        used = int(np.count_nonzero(given > 0))
        seen = cells_seen(cam, center, sphere_radius, rects, L) if B else np.zeros((0, L), bool)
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


#: (a)'s relative uncertainty per bar: the spread of the unpolarized cameras' own estimates, not
#: below MIRROR_SIGMA_FLOOR (its measured error on exact renders is 0.3-0.4 %, docs/lights.md;
#: the floor leaves room for what renders lack), and MIRROR_SIGMA_ONE_VIEW when one camera alone
#: sees the bar (no spread to measure; the order of (a)'s errors on real photos, paper Sec. 4)
MIRROR_SIGMA_FLOOR = 0.01


MIRROR_SIGMA_ONE_VIEW = 0.05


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
