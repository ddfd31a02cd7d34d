"""One mirror photo's detection (`detect_view`): the sphere circle, the bright components split
and fitted by quads, touching ones refitted jointly, thin ones widened in a blurred view."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ...base.errors import FaceLightError
from ...geometry.camera import Camera
from ..mirror_sphere import sphere_image_circle
from .blur import DEBLUR_MIN_PX, deblur_widths, view_blur
from .circle import detect_sphere_circle
from .options import DetectOptions
from .quads import Quad, Reject, fit_quad, thin_quad
from .touching import refit_touching, split_merged, split_thin_pairs


def _luminance(img: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(img, dtype=np.float64)
    if a.ndim == 3 and a.shape[2] in (1, 3, 4):
        a = a[..., :3].mean(axis=2) if a.shape[2] >= 3 else a[..., 0]
    if a.ndim != 2:
        raise FaceLightError(f"mirror image {name}: expected an (H, W) or (H, W, C) array, got shape {np.shape(img)}")
    if not np.all(np.isfinite(a)):
        raise FaceLightError(f"mirror image {name}: has NaN or infinite pixels")
    return a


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
        raise FaceLightError(f"mirror image {name}: is {lum.shape[1]}x{lum.shape[0]}, "
                             f"camera is {cam.width}x{cam.height}")
    ref = float(ndimage.median_filter(lum, size=3).max())
    if not ref > 0:
        raise FaceLightError(f"mirror image {name}: is black (no bar reflections)")
    bright = lum > opts.detect_fraction * ref
    hint = _hint_circle(cam, sphere_hint, sphere_radius)
    circle = detect_sphere_circle(lum, bright, None if hint is None else hint[:2],
                                  "hint" if hint is None else hint[2])
    lab, n = ndimage.label(bright)
    lab, n = split_merged(lum, lab, n, opts)
    lab, n = split_thin_pairs(lum, lab, n, opts)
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
            corners, rms, a_px = fit_quad(patch, member, opts, valid, state)
        except Reject as err:
            try:  # a reflection too thin for the contour's sides: its corners from moments
                corners, rms, a_px = thin_quad(patch, member, opts, state)
                rec["method"] = "moments (thin reflection: " + str(err).split(" (")[0] + ")"
            except Reject as thin_err:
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
    refit_touching(lum, lab, states, quads, opts, opts.touching_rounds)
    blur = view_blur(lum, quads)
    if blur is not None and blur >= DEBLUR_MIN_PX:
        deblur_widths(lum, lab, states, quads, blur)
    return ViewDetection(name, circle, quads, blobs, time.perf_counter() - t0, ref, blur)
