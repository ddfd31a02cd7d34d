"""Second stage of the light fit: refine the sphere centre and every bar against the whole outline
of its reflection in the HDR mirror photos, not just four clicked corners.

Every pixel in a band around a bar's predicted outline is a measurement. With a box pixel filter,
a pixel at a straight edge shows the fraction of its square that the bar's reflection covers.
That fraction has a closed form (`light_fit.pixel_coverage`) in the pixel centre's signed distance
to the outline and the outline's direction, both read off three reflected rays per pixel. It is
compared to the pixel's value divided by the bar's plateau radiance in that view. There is no
contour interpolation, so there is no interpolation bias, and reflections a few pixels wide still
count. Pixels near a corner (where the edge is not straight at the pixel scale) and pixels another
bar's reflection could reach are left out. Corner annotations stay in as weak residuals, and so do
the normal prior and the sphere's outline circles. Every reconstructed bar is refined in every view
that shows it, annotated there or not.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .camera import Camera
from .errors import FaceLightError
from .light_fit import BarData, LightFitOptions, LightFitResult, LightModel, finish_fit, solve_fit
from .lights import Rectangle
from .mirror_sphere import project_reflection


@dataclass
class OutlineOptions:
    band_px: float = 1.5  # pixels within this distance of a predicted outline are measurements
    corner_exclusion_px: float = 2.0  # ... unless they are this close to a predicted corner
    corner_weight: float = 0.05  # weight of the clicked/detected corners (pixels) against edge pixels
    normal_weight: float = 0.01  # the prior, weaker than in stage 1 (the outlines constrain pitch and yaw)
    loss: str = "soft_l1"
    f_scale: float = 0.2  # coverage residual where the robust loss starts to flatten
    max_nfev: int = 100  # per block solve
    block_sweeps: int = 1  # block sweeps before the joint solve (all of them with joint=False: see LightFitOptions)
    boundary_samples: int = 24  # per edge, for the predicted outline polygon


@dataclass
class EdgeData:
    """Edge pixels of every bar in every view, one row each."""

    cam: np.ndarray  # camera index
    slot: np.ndarray  # bar slot (index into the refined bars)
    uv: np.ndarray  # (K, 2) pixel centres
    value: np.ndarray  # (K,) pixel / the bar's plateau radiance in that view
    per_view: dict  # (camera, bar) -> pixel count


def _boundary_3d(rect: Rectangle, n: int) -> np.ndarray:
    c = rect.corners()
    t = np.linspace(0.0, 1.0, n, endpoint=False)[:, None]
    return np.concatenate([c[k] + t * (c[(k + 1) % 4] - c[k]) for k in range(4)])


def _polyline_distance(pts: np.ndarray, poly: np.ndarray, closed: bool = True) -> np.ndarray:
    """Distance from points (K, 2) to a polyline (N, 2), closed or open."""
    a = poly if closed else poly[:-1]
    ab = (np.roll(poly, -1, axis=0) if closed else poly[1:]) - a
    t = np.einsum("knj,nj->kn", pts[:, None, :] - a[None], ab) / np.maximum(np.einsum("nj,nj->n", ab, ab), 1e-30)
    proj = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]
    return np.min(np.linalg.norm(pts[:, None, :] - proj, axis=2), axis=1)


def _inside_polygon(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd rule, vectorized over points."""
    x, y = pts[:, 0:1], pts[:, 1:2]
    nxt = np.roll(poly, -1, axis=0)
    x0, y0, x1, y1 = poly[None, :, 0], poly[None, :, 1], nxt[None, :, 0], nxt[None, :, 1]
    dy = np.where(y1 != y0, y1 - y0, 1e-30)
    crosses = ((y0 > y) != (y1 > y)) & (x < (x1 - x0) * (y - y0) / dy + x0)
    return (np.count_nonzero(crosses, axis=1) % 2) == 1


def gather_edges(cameras: list[Camera], images: dict, center, radius: float, rects: list[Rectangle],
                 names: list[str], opts: OutlineOptions) -> EdgeData:
    """Pixels within `band_px` of each bar's predicted outline (not near its corners, and not
    within reach of another bar's outline), with their value relative to the bar's plateau
    radiance (the median of the pixels well inside the predicted reflection)."""
    cams_out, slots, uvs, values = [], [], [], []
    per_view = {}
    for ci, cam in enumerate(cameras):
        img = images.get(cam.name)
        if img is None:
            continue
        Y = img.mean(axis=2) if img.ndim == 3 else img
        if Y.shape != (cam.height, cam.width):
            raise FaceLightError(f"mirror photo of {cam.name} is {Y.shape[1]}x{Y.shape[0]}, "
                                 f"expected {cam.width}x{cam.height}")
        outlines, boxes, corners = [], [], []
        for rect in rects:
            uv, ok = project_reflection(cam, center, radius, _boundary_3d(rect, opts.boundary_samples))
            cuv, cok = project_reflection(cam, center, radius, rect.corners())
            if not (ok.all() and cok.all()):
                outlines.append(None)
                boxes.append(None)
                corners.append(None)
                continue
            lo = np.maximum(np.floor(uv.min(axis=0) - opts.band_px - 1).astype(int), 0)
            hi = np.minimum(np.ceil(uv.max(axis=0) + opts.band_px + 1).astype(int), [cam.width - 1, cam.height - 1])
            outlines.append(uv)
            boxes.append((lo, hi))
            corners.append(cuv)
        for s, box in enumerate(boxes):
            if box is None:
                continue
            (u0, v0), (u1, v1) = box
            vv, uu = np.mgrid[v0 : v1 + 1, u0 : u1 + 1]
            pix = np.stack([uu.ravel(), vv.ravel()], axis=1).astype(np.float64)
            if pix.shape[0] == 0:
                continue
            dist = _polyline_distance(pix, outlines[s])
            inside = _inside_polygon(pix, outlines[s])
            vals = Y[pix[:, 1].astype(int), pix[:, 0].astype(int)].astype(np.float64)
            interior = inside & (dist > opts.band_px)
            if interior.sum() >= 3:
                plateau = float(np.median(vals[interior]))
            else:  # a reflection thinner than the band: its brightest pixels
                plateau = float(np.percentile(vals[inside], 90)) if inside.any() else 0.0
            if not plateau > 0:
                continue
            near_corner = np.min(np.linalg.norm(pix[:, None] - corners[s][None], axis=2), axis=1)
            # one straight edge per pixel: where a reflection is thin (near the sphere's rim) both
            # long edges come within reach, and the half-plane coverage model no longer holds
            n = opts.boundary_samples
            ring = np.vstack([outlines[s], outlines[s][:1]])
            edge_d = np.sort(np.stack([_polyline_distance(pix, ring[k * n : (k + 1) * n + 1], closed=False)
                                       for k in range(4)]), axis=0)
            keep = (dist <= opts.band_px) & (near_corner > opts.corner_exclusion_px) & (edge_d[1] > opts.band_px + 1.0)
            for o, other in enumerate(outlines):
                if o == s or other is None:
                    continue
                (a0, b0), (a1, b1) = boxes[o]
                if a0 > u1 or a1 < u0 or b0 > v1 or b1 < v0:
                    continue
                keep &= _polyline_distance(pix, other) > opts.band_px + 1.0
            if not keep.any():
                continue
            count = int(keep.sum())
            cams_out.append(np.full(count, ci))
            slots.append(np.full(count, s))
            uvs.append(pix[keep])
            values.append(vals[keep] / plateau)
            per_view[(cam.name, names[s])] = count
    if not uvs:
        raise FaceLightError("no bar reflection outlines found in the mirror photos")
    return EdgeData(np.concatenate(cams_out), np.concatenate(slots), np.concatenate(uvs), np.concatenate(values),
                    per_view)


def refine_with_outlines(first: LightFitResult, cameras: list[Camera], images: dict, radius: float,
                         circles: dict, options: OutlineOptions | None = None,
                         fit_options: LightFitOptions | None = None) -> LightFitResult:
    """Refine a corner-based fit (stage 1) against the reflections' outlines in `images`
    (camera name -> HDR mirror photo (H, W[, 3])), with the same block solver as stage 1."""
    opts = options or OutlineOptions()
    fopts = fit_options or LightFitOptions()
    t0 = time.perf_counter()
    names = list(first.rectangles)
    rects0 = [first.rectangles[n] for n in names]
    c0 = first.sphere_center.copy()
    edges = gather_edges(cameras, images, c0, radius, rects0, names, opts)
    obs = first.observations
    index_of = {n: i for i, n in enumerate(first.bar_names)}
    bars = []
    for j, (name, rect) in enumerate(zip(names, rects0)):
        sel = obs.bar == index_of[name]
        e = edges.slot == j
        bars.append(BarData(name, rect.width, rect.height, rect.rotation, rect.center, obs.cam[sel], obs.corner[sel],
                            obs.uv[sel], opts.corner_weight, edges.cam[e], edges.uv[e], edges.value[e]))
    rho = first.image_radius_px or 150.0
    model = LightModel(cameras, radius, bars, circles if fopts.fit_sphere else {},
                       opts.normal_weight * 0.5 * rho, fopts.circle_weight)
    P0 = np.array([np.concatenate([b.t0, np.zeros(3)]) for b in bars])
    solve_opts = LightFitOptions(**{**fopts.__dict__, "loss": opts.loss, "f_scale_px": opts.f_scale,
                                    "max_nfev": opts.max_nfev})
    if fopts.joint:
        solve_opts.outer_iterations = opts.block_sweeps
    c, P, evals, outer, messages, converged = solve_fit(model, c0, P0, fopts.fit_sphere, solve_opts)
    slot_of_bar = {index_of[n]: j for j, n in enumerate(names)}
    out = finish_fit(model, c, P, fopts.fit_sphere, solve_opts, first, obs, first.bar_names, slot_of_bar, evals,
                     outer, messages, t0, "outlines", rho, first.skipped_bars, converged)
    out.edge_points = {f"{cam}/{bar}": n for (cam, bar), n in edges.per_view.items()}
    return out
