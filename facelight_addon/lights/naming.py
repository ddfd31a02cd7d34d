"""Names for automatically detected bars from the shading they cast on the face (docs/corner-detection.md,
"Naming from face frames").

The corner detector (lights.detect.detect_corners) finds every bar's reflection but not which of the
capture's bars it is: it names bars from partial annotations ("annotation") or else by a documented
position order ("position-order"). A capture whose face frames light single bars or pairs (design.md:
`frames[].lights_on`) says more: a bar lights the face in exactly the frames that list it.

`name_bars_from_frames(capture, detection, sphere_center)`:
1. Emitters. Each detected bar becomes an approximate emitter: its 4 corners along the mean reflected
   rays of its corners over its views (from their mean reflection points on the sphere, which sits
   where the face sits), at a distance d = the capture's bar height / (2 tan(alpha / 2)), alpha the
   bar's angular height (or `NamingOptions.distance`; 1 m when the angle is degenerate), sampled by
   `points_along` points along its height, emitting with a cosine about the normal towards the sphere.
   "Phantom" emitters (a spherical grid, 8 degrees apart, 8-30 degrees from every detected bar) stand
   for bars the detector missed, so that their light is not pinned on a detected neighbour.
2. Face samples. Visible mesh points of the cross-polarized views (all views when none is), on a
   regular grid of pixel blocks (`samples_per_view` per view), each observed as its block's mean;
   blocks at silhouettes or depth steps and grazing views are dropped.
3. Predicted shading. Per sample x and emitter k: A_xk = sum over its points of max(0, n.l)
   max(0, cos_emit) / d^2, zero where the mesh shadows the point (raycast.RayCaster).
4. Frame weights. The albedo is unknown, so every frame is divided by the all-on frame (or, when the
   capture has none, by the sum of its other frames): r_f(x) = Y_f(x) / Y_ref(x). The model is
   r_f(x) = sum_k c_fk s_xk (+ phantoms) with s_xk = A_xk / sum_j A_xj over the detected bars, and
   non-negative weights c_fk (scipy.optimize.nnls): c = 1 for a bar that is on (at the average
   intensity), 0 for one that is off. Weights are divided by the typical on-weight (the median over
   frames of the mean of each frame's |lights_on| largest weights). A bar is on in a frame when its
   weight there is at least `on_threshold` (0.5) x its largest weight over the frames and at least
   `min_weight` (0.2). One refinement pass weights the shares by the intensities the first pass read.
5. Names. A detected bar's candidate names are the capture's bars listed in exactly the frames where
   it is on. A signature shared by one detected bar and one free name (after annotation anchors):
   "frame-shading". Several detected bars with as many free names (the two bars of a pair no frame
   separates): named within the group by the documented position order (lights.detect's rule),
   "frame-shading+position". Refused, with the reason recorded, and named by position order among the
   names left where that is certain (lights.detect.names_by_position; "position-order", or
   "elimination" for the last bar; else left unnamed): a margin (weakest on-weight - strongest off-weight) / strongest
   on-weight below `min_margin` (0.3), a signature that no capture bar has, or a group whose size
   differs from its free names. Bars named by "annotation" are never renamed.

`apply_names(detection, naming)` renames the detection's bars, its annotations document's corner keys
and its report consistently (a permutation applied at once, so no key is overwritten).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import nnls

from ..base.errors import FaceLightError
from ..base.progress import Stage, step
from ..base.vectors import unit
from ..geometry.raycast import RayCaster
from ..io.exr import read_exr
from ..io.obj import load_obj
from .detect import names_by_position, position_key
from .mirror_sphere import reflected_rays

SOURCES = ("annotation", "frame-shading", "frame-shading+position", "position-order", "elimination")


@dataclass
class NamingOptions:
    distance: float | None = None  # metres from the sphere centre to every bar; None: from the bar height
    default_distance: float = 1.0  # when the angular height is degenerate
    points_along: int = 6  # emitter points along each bar's height
    samples_per_view: int = 1500  # about this many face samples per view
    max_views: int | None = None  # use at most this many face views (evenly picked); None: all
    use_all_views: bool = False  # also views without a polarizer (specular highlights leak into them)
    min_view_cos: float = 0.3  # drop samples seen at grazing angles
    min_reference_fraction: float = 0.02  # drop samples darker than this x the reference's 95th percentile
    on_threshold: float = 0.5  # on in a frame: weight >= this x the bar's largest weight over the frames
    min_weight: float = 0.2  # ... and >= this x the typical on-weight
    min_margin: float = 0.3  # (weakest on-weight - strongest off-weight) / strongest on-weight below this: refused
    ridge: float = 0.0  # pull of the weights towards 0, relative to the mean squared share column
    phantoms: bool = True  # extra emitters where undetected bars may be (their light is not pinned on detected ones)
    phantom_spacing_deg: float = 8.0
    phantom_exclude_deg: float = 8.0  # no phantom this close to a detected bar
    phantom_reach_deg: float = 30.0  # ... nor farther than this from every detected bar
    phantom_points: int = 2
    refine: bool = True  # second pass with the shares weighted by the bars' intensities from the first
    row_gap_deg: float = 8.0  # position order rows (as lights.detect.DetectOptions.row_gap_deg)


@dataclass
class BarNaming:
    index: int  # into detection.bars
    name: str | None
    source: str | None  # one of SOURCES, or None (not named)
    margin: float | None  # weakest on-weight minus strongest off-weight (normalized); None: not measured
    frames_on: list[str] = field(default_factory=list)  # the frames in which the bar was found on
    candidates: list[str] = field(default_factory=list)  # capture names with that frame signature
    previous: tuple[str | None, str | None] = (None, None)  # (name, naming) before
    distance_m: float | None = None  # the emitter distance used
    reason: str | None = None  # why frames did not name it (when refused or unidentified)

    def to_dict(self) -> dict:
        return {"name": self.name, "source": self.source,
                "margin": None if self.margin is None else round(float(self.margin), 4),
                "frames_on": list(self.frames_on), "candidates": list(self.candidates),
                "previous": {"name": self.previous[0], "source": self.previous[1]},
                "distance_m": None if self.distance_m is None else round(float(self.distance_m), 4),
                **({"reason": self.reason} if self.reason else {})}


@dataclass
class NamingResult:
    bars: dict[int, BarNaming]  # detected index -> naming
    frames: dict[str, dict]  # per partial frame: lights_on, normalized weights, bars found on
    reference: str  # "all_on frame <name>" or "sum of the partial frames"
    views: list[str]
    samples: int
    on_scale: float  # the typical on-weight the weights are divided by
    warnings: list[str] = field(default_factory=list)
    time_s: float = 0.0
    timings: dict = field(default_factory=dict)

    @property
    def mapping(self) -> dict[int, tuple[str | None, str | None, float | None]]:
        """detected index -> (name, source, margin)."""
        return {i: (b.name, b.source, b.margin) for i, b in self.bars.items()}

    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for b in self.bars.values():
            out[b.source or "unnamed"] = out.get(b.source or "unnamed", 0) + 1
        return out

    def to_dict(self) -> dict:
        """The record for lights.json / the calibration report (JSON-ready)."""
        return {"method": "frame shading: NNLS weights of every detected bar's predicted Lambert+shadow "
                          "share of the reference light, per frame",
                "reference": self.reference, "views": list(self.views), "samples": int(self.samples),
                "on_scale": round(float(self.on_scale), 5), "counts": self.counts(),
                "bars": {str(b.name if b.name else f"#{i}"): {"detected_index": i, **b.to_dict()}
                         for i, b in sorted(self.bars.items())},
                "frames": self.frames, "warnings": list(self.warnings), "time_s": round(self.time_s, 3),
                "timings_s": {k: round(v, 3) for k, v in self.timings.items()}}

    def summary(self) -> str:
        c = self.counts()
        named = [b.margin for b in self.bars.values() if b.source and b.source.startswith("frame") and b.margin is not None]
        m = f", smallest margin {min(named):.2f}" if named else ""
        return (f"bar names: {', '.join(f'{v} {k}' for k, v in sorted(c.items()))} ({self.samples} face samples in "
                f"{len(self.views)} views, reference {self.reference}{m}; {self.time_s:.1f} s)")


# --- geometry ---------------------------------------------------------------------------------


def _angle(a, b):
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def bar_emitter(directions: np.ndarray, sphere_center, bar_height: float, points_along: int = 6,
                distance: float | None = None, default_distance: float = 1.0, origins=None):
    """Approximate emitter of a detected bar: points (P, 3), its normal (towards the sphere) and the
    distance used. `directions` (4, 3): corner directions in the lights.CORNER_SIGNS order (corners
    0-1 and 3-2 are the short ends, 0-3 and 1-2 the long sides), from the sphere centre or, better,
    from `origins` (4, 3): the mean reflection points of each corner's rays on the sphere (a 7.5 cm
    sphere's reflection points sit up to ~4 degrees of parallax off the centre at 1 m)."""
    r = unit(np.asarray(directions, dtype=np.float64).reshape(4, 3))
    c = np.asarray(sphere_center, dtype=np.float64) if origins is None else np.asarray(origins, dtype=np.float64)
    if distance is None:
        alpha = 0.5 * (_angle(r[0], r[3]) + _angle(r[1], r[2]))  # angular height
        distance = bar_height / (2.0 * np.tan(alpha / 2.0)) if alpha > 1e-4 else default_distance
        if not np.isfinite(distance) or not 0.05 < distance < 50.0:
            distance = default_distance
    X = c + distance * r  # corners on the sphere of radius d: the bar is small against d
    m = unit(r.mean(axis=0))
    t = (np.arange(points_along) + 0.5) / points_along
    bottom = 0.5 * (X[0] + X[1])
    top = 0.5 * (X[3] + X[2])
    pts = bottom[None] + t[:, None] * (top - bottom)[None]
    return pts, -m, float(distance)


def _mean_rays(bar, cams: dict, center, radius):
    """Mean reflection points and directions (4, 3) of a detected bar's corner rays over its views,
    or (None, None) when the sphere radius or the cameras are unknown."""

    if radius is None:
        return None, None
    P, D = [], []
    for v, q in bar.corners.items():
        if v not in cams:
            continue
        p, _, r, hit = reflected_rays(cams[v], np.asarray(q, dtype=np.float64), center, radius)
        if np.all(hit):
            P.append(p)
            D.append(r)
    if not P:
        return None, None
    return np.mean(P, axis=0), unit(np.mean(D, axis=0))


def _face_samples(rc, mesh, vnormals, cam, target: int, min_cos: float):
    """Points, normals (towards the camera), offset ray origins and pixel blocks (flat indices) of a
    regular grid of blocks wholly on the mesh, without depth steps, not grazing."""
    H, W = cam.height, cam.width
    full = rc.intersect(*cam.rays(cam.pixel_grid()))
    nhit = int(full.hit.sum())
    if nhit == 0:
        return None
    s = max(1, int(np.floor(np.sqrt(nhit / max(target, 1)))))
    vs = np.arange(0, H - s + 1, s)
    us = np.arange(0, W - s + 1, s)
    dv, du = np.meshgrid(np.arange(s), np.arange(s), indexing="ij")
    pv = vs[:, None, None, None] + dv[None, None]  # (gh, 1, s, s)
    pu = us[None, :, None, None] + du[None, None]  # (1, gw, s, s)
    pv, pu = np.broadcast_arrays(pv, pu)
    hit = full.hit[pv, pu].reshape(len(vs), len(us), -1)
    t = np.where(full.hit, full.t, 0.0)[pv, pu].reshape(len(vs), len(us), -1)
    ok = hit.all(axis=-1)
    tc = np.median(t, axis=-1)
    step = np.abs(t - tc[..., None]).max(axis=-1)  # depth step within the block (meaningful where ok)
    foot = tc / float(cam.K[0, 0])  # pixel footprint at the block
    ok &= step < 4.0 * s * foot / min_cos
    cu = us + (s - 1) / 2.0
    cv = vs + (s - 1) / 2.0
    uv = np.stack(np.meshgrid(cu, cv), -1)  # (gh, gw, 2) block centres
    o, d = cam.rays(uv)
    hc = rc.intersect(o, d)
    ok &= hc.hit
    x = hc.points(mesh)
    n = unit(hc.interpolate(mesh, vnormals))
    fn = mesh.face_normals()[np.where(hc.hit, hc.triangle, 0)]
    fn = np.where((np.einsum("...i,...i->...", fn, d) > 0)[..., None], -fn, fn)
    n = np.where((np.einsum("...i,...i->...", n, fn) < 0)[..., None], -n, n)
    cosv = -np.einsum("...i,...i->...", n, d)
    ok &= np.all(np.isfinite(n), axis=-1) & (np.nan_to_num(cosv) > min_cos)
    sel = np.flatnonzero(ok.reshape(-1))
    blocks = (pv * W + pu).reshape(len(vs) * len(us), -1)[sel]
    return x.reshape(-1, 3)[sel], n.reshape(-1, 3)[sel], fn.reshape(-1, 3)[sel], blocks


def shading_matrix(rc, x, n, fn, emitters) -> np.ndarray:
    """A (N, K): per sample and emitter (points (P, 3), normal) the sum of max(0, n.l) max(0, cos_emit)
    / d^2 over the emitter's points, zero where the mesh occludes the point."""
    A = np.zeros((len(x), len(emitters)))
    start = rc.offset_points(x, fn)
    for k, (pts, normal, _) in enumerate(emitters):
        lv = pts[None, :, :] - x[:, None, :]  # (N, P, 3)
        d2 = np.einsum("npi,npi->np", lv, lv)
        dist = np.sqrt(d2)
        l = lv / dist[..., None]
        g = np.maximum(np.einsum("npi,ni->np", l, n), 0.0) * np.maximum(-(l @ normal), 0.0) / d2
        need = (g > 0) & (np.einsum("npi,ni->np", l, fn) > 0)
        vis = np.zeros(g.shape, bool)
        if need.any():
            so = np.broadcast_to(start[:, None, :], lv.shape)
            vis[need] = ~rc.occluded(so[need], l[need], tfar=dist[need] - rc.epsilon)
        A[:, k] = (g * vis).sum(axis=1)
    return A


# --- names ------------------------------------------------------------------------------------
def _frame_weights(R, Sh, Ph, n_on, ridge):
    """Non-negative weights (F, K) of the detected bars' shares Sh (N, K) and (F, Q) of the phantom
    columns Ph (N, Q) for the ratio images R (N, F), with a ridge pull towards 0 (`ridge` x the mean
    squared column norm: collinear columns, e.g. the two bars of a pair, share a frame's light
    instead of one taking it all); and the typical on-weight (median over frames of the mean of
    each frame's |lights_on| largest detected weights)."""
    F, K = R.shape[1], Sh.shape[1]
    M = np.concatenate([Sh, Ph], axis=1) if Ph is not None and Ph.shape[1] else Sh
    lam = ridge * float(np.mean(np.sum(M ** 2, axis=0))) if ridge > 0 else 0.0
    Z = np.sqrt(lam) * np.eye(M.shape[1])
    C = np.zeros((F, M.shape[1]))
    for f in range(F):
        good = np.isfinite(R[:, f])
        C[f], _ = nnls(np.concatenate([M[good], Z]), np.concatenate([R[good, f], np.zeros(M.shape[1])]),
                       maxiter=50 * M.shape[1])
    tops = [np.sort(C[f, :K])[::-1][:max(n_on[f], 1)].mean() for f in range(F)]
    scale = float(np.median(tops)) if F else 1.0
    return C[:, :K], C[:, K:], (scale if scale > 0 else 1.0)


def _on_matrix(Wn: np.ndarray, opt) -> np.ndarray:
    """A bar is on in a frame when its normalized weight there is at least `on_threshold` x its
    largest weight over the frames and at least `min_weight` (collinear neighbours, e.g. the two bars
    of one pair, split a frame's light unevenly, so an absolute threshold would drop the weaker)."""
    top = Wn.max(axis=0, keepdims=True)
    return (Wn >= opt.on_threshold * top) & (Wn >= opt.min_weight)


def phantom_directions(bar_dirs: np.ndarray, spacing_deg: float = 7.0, exclude_deg: float = 6.0,
                       reach_deg: float = 40.0) -> np.ndarray:
    """Unit directions (Q, 3) on a near-uniform spherical grid (`spacing_deg`) at least `exclude_deg`
    from every detected bar and within `reach_deg` of one: where an undetected bar may be."""
    n = int(np.ceil(41253.0 / spacing_deg ** 2))
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (1.0 + 5.0 ** 0.5) * i
    g = np.stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z], axis=1)
    ang = np.degrees(np.arccos(np.clip(g @ np.asarray(bar_dirs).T, -1.0, 1.0)))
    near = ang.min(axis=1)
    return g[(near >= exclude_deg) & (near <= reach_deg)]


def _phantom_emitter(m, like: np.ndarray, center, distance: float, points: int):
    """A bar of the angular size of `like` (4, 3 corner directions) at direction m, height along
    world Z as far as it can be (a vertical bar)."""
    like = unit(like)
    a_h = 0.5 * (_angle(like[0], like[3]) + _angle(like[1], like[2]))
    z = np.array([0.0, 0.0, 1.0])
    h = z - (z @ m) * m
    h = unit(h) if np.linalg.norm(h) > 1e-6 else unit(np.cross(m, [1.0, 0.0, 0.0]))
    t = (np.arange(points) + 0.5) / points - 0.5
    pts = np.asarray(center) + distance * unit(m[None] + np.tan(a_h / 2) * 2 * t[:, None] * h[None])
    return pts, -m, float(distance)


def _naming_views(capture, partial: list, all_frames: list, opt: NamingOptions, warnings: list) -> list:
    """The cameras whose images of every frame the naming reads: the cross-polarized ones (their
    highlights are filtered out), else all; at most `opt.max_views`, spread over the list."""
    with_all = [c for c in capture.cameras if all(c.name in f.images for f in partial + all_frames[:1])]
    views = [c for c in with_all if c.cross_polarized] or []
    if not views or opt.use_all_views:
        if not views:
            warnings.append("no cross-polarized view has every frame: using unpolarized views (highlights)")
        views = with_all
    if opt.max_views and len(views) > opt.max_views:
        pick = np.unique(np.round(np.linspace(0, len(views) - 1, opt.max_views)).astype(int))
        views = [views[i] for i in pick]
    return views


def _emitters(capture, detection, live: list[int], cams: dict, center, opt: NamingOptions) -> tuple[list, list]:
    """(bar-shaped emitters of the live detected bars, phantom emitters for bars the detector
    missed): see the module docstring, step 1."""
    height = float(np.median([b.height for b in capture.bars]))
    emitters = []
    for i in live:
        o, r = _mean_rays(detection.bars[i], cams, center, capture.mirror_sphere.radius if capture.mirror_sphere else None)
        emitters.append(bar_emitter(r if r is not None else detection.bars[i].directions, center, height,
                                    opt.points_along, opt.distance, opt.default_distance, origins=o))
    phantoms = []
    if opt.phantoms:
        mdirs = np.stack([unit(detection.bars[i].directions.mean(axis=0)) for i in live])
        pd = phantom_directions(mdirs, opt.phantom_spacing_deg, opt.phantom_exclude_deg, opt.phantom_reach_deg)
        dist0 = float(np.median([e[2] for e in emitters]))
        near = np.argmax(pd @ mdirs.T, axis=1) if len(pd) else []
        phantoms = [_phantom_emitter(m, detection.bars[live[j]].directions, center, dist0, opt.phantom_points)
                    for m, j in zip(pd, near)]
    return emitters, phantoms


def _frame_records(partial: list, live: list[int], detection, on, Sh, C, Cp, Pd, R, Wn, n_on: list,
                   warnings: list) -> dict:
    """Per partial frame: its lights_on, the phantoms' share of the modelled light, the ratio
    fit's relative residual, the bars found on and their largest weights."""
    frames_rec = {}
    for fi, f in enumerate(partial):
        found = [k for k in range(len(live)) if on[fi, k]]
        model_det = Sh @ C[fi]
        model_ph = Pd @ Cp[fi] if Cp.shape[1] else np.zeros(len(R))
        frames_rec[f.name] = {"lights_on": list(f.lights_on),
                              "phantom_share": round(float(model_ph.sum() / max(model_det.sum() + model_ph.sum(), 1e-300)), 4),
                              "rms_relative_residual": round(float(np.sqrt(np.mean((R[:, fi] - model_det - model_ph) ** 2))
                                                                   / max(np.mean(np.abs(R[:, fi])), 1e-300)), 4),
                              "found_on": [detection.bars[live[k]].name for k in found],
                              "weights": {detection.bars[live[k]].name: round(float(Wn[fi, k]), 3)
                                          for k in np.argsort(-Wn[fi])[:max(2 * n_on[fi], 4)]}}
        if len(found) != n_on[fi]:
            frames_rec[f.name]["note"] = f"{len(found)} bars found on, the frame lists {n_on[fi]}"
            warnings.append(f"frame {f.name}: {len(found)} detected bars found on, lights_on lists {n_on[fi]}")
    return frames_rec


def _face_observations(rc, mesh, views: list, emitters: list, phantoms: list, partial: list, all_frames: list,
                       image, opt: NamingOptions, warnings: list):
    """Face samples of every view: (shading by the detected bars' emitters, by the phantoms, each
    partial frame's block means, the reference frame's), or None when no view sees the mesh."""
    vnormals = mesh.vertex_normals()
    As, Ps, Ys, Yref = [], [], [], []
    for cam in views:
        got = _face_samples(rc, mesh, vnormals, cam, opt.samples_per_view, opt.min_view_cos)
        if got is None:
            warnings.append(f"{cam.name}: sees no mesh")
            continue
        x, n, fn, blocks = got
        As.append(shading_matrix(rc, x, n, fn, emitters))
        Ps.append(shading_matrix(rc, x, n, fn, phantoms))
        Y = np.stack([image(f, cam.name).reshape(-1)[blocks].mean(axis=1) for f in partial], axis=1)
        if all_frames:
            ref = image(all_frames[0], cam.name).reshape(-1)[blocks].mean(axis=1)
        else:
            ref = Y.sum(axis=1)
        Ys.append(Y)
        Yref.append(ref)
    if not As:
        return None
    return np.concatenate(As), np.concatenate(Ps), np.concatenate(Ys), np.concatenate(Yref)


def _names_by_signature(result_bars: dict, live: list[int], detection, Wn, on, partial: list, names: list[str],
                        cams: dict, center, opt: NamingOptions, warnings: list) -> dict[int, tuple[str, str]]:
    """Names from the frames each bar is found on in: a signature shared by one detected bar and
    one free name ("frame-shading"), or by as many bars as free names, named within the group by
    position order ("frame-shading+position"). Refusals get their reason. Returns {index:
    (name, source)}."""
    # signatures -> candidate names
    sig_of_name = {nm: tuple(nm in set(f.lights_on) for f in partial) for nm in names}
    anchored = {detection.bars[i].name for i in live if detection.bars[i].naming == "annotation"}
    groups: dict[tuple, list[int]] = {}
    def judge(b, w, on_k, how):
        won, woff = w[on_k], w[~on_k]
        b.frames_on = [partial[fi].name for fi in range(len(partial)) if on_k[fi]]
        b.margin = float((won.min() - (woff.max() if woff.size else 0.0)) / won.max()) if won.size else None
        sig = tuple(bool(v) for v in on_k)
        b.candidates = [nm for nm in names if sig_of_name[nm] == sig]
        if not won.size:
            return None, f"{how}: found on in no frame (too dim on the face, or shadowed everywhere)"
        if b.margin < opt.min_margin:
            return None, (f"{how}: ambiguous, weakest on-weight {won.min():.2f} vs strongest off-weight "
                          f"{(woff.max() if woff.size else 0.0):.2f} (relative margin {b.margin:.2f} < {opt.min_margin})")
        if not b.candidates:
            return None, f"{how}: found on in {b.frames_on}: no bar of the capture is lit in exactly those frames"
        return sig, None

    for k, i in enumerate(live):
        b = result_bars[i]
        sig, why = judge(b, Wn[:, k], on[:, k], "joint fit")
        if detection.bars[i].naming == "annotation":
            b.reason = None
            if b.name not in b.candidates:
                msg = (f"annotated bar {b.name} is found on in {b.frames_on or 'no frame'}, which does not match "
                       f"its lights_on frames: kept (annotations win)")
                b.reason = msg
                warnings.append(msg)
            continue
        if sig is None:
            b.reason = why
            continue
        groups.setdefault(sig, []).append(i)

    cam_dir = unit(np.mean([unit(cams[v].center - center) for v in detection.views if v in cams], axis=0)) \
        if detection.views else np.array([0.0, -1.0, 0.0])
    taken = set(anchored)
    named: dict[int, tuple[str, str]] = {}
    for sig, members in groups.items():
        cand = [nm for nm in names if sig_of_name[nm] == sig and nm not in taken]
        if len(cand) != len(members):
            for i in members:
                result_bars[i].reason = (f"{len(members)} detected bars lit in the frames {result_bars[i].frames_on} "
                                         f"for {len(cand)} free names ({', '.join(cand) or 'none'}): ambiguous")
            continue
        if len(members) == 1:
            named[members[0]] = (cand[0], "frame-shading")
        else:
            dirs = np.stack([unit(detection.bars[i].directions.mean(axis=0)) for i in members])
            order = position_key(dirs, cam_dir, opt.row_gap_deg)
            for j, k in enumerate(order):
                named[members[k]] = (cand[j], "frame-shading+position")
        taken.update(cand)
    return named


def name_bars_from_frames(capture, detection, sphere_center=None, options: NamingOptions | None = None,
                          frame_images: dict | None = None, mesh=None, raycaster=None,
                          progress=lambda m: None) -> NamingResult:
    """Names for `detection.bars` (lights.detect.DetectionResult) from the capture's face frames.

    capture: capture.Capture (frames, cameras, bars, mesh). sphere_center: world centre the corner
    directions start from (default detection.sphere_center). frame_images: optional
    {frame: {camera: image}} already in memory (else read from the capture). Returns a NamingResult;
    `apply_names(detection, result)` applies it."""
    t0 = time.perf_counter()
    opt = options or NamingOptions()
    names = [b.name for b in capture.bars]
    name_set = set(names)
    center = np.asarray(detection.sphere_center if sphere_center is None else sphere_center, dtype=np.float64)
    warnings: list[str] = []
    # the named bars and those position order could not place (detect_corners' `unplaced`)
    live = [i for i, b in enumerate(detection.bars) if b.name is not None or b.unplaced]
    result_bars = {i: BarNaming(i, detection.bars[i].name, detection.bars[i].naming, None,
                                previous=(detection.bars[i].name, detection.bars[i].naming)) for i in live}

    # frames: the reference (all on) and the partial ones
    all_frames = [f for f in capture.frames if f.lights_on == "all" or set(f.lights_on) >= name_set]
    partial = [f for f in capture.frames if f not in all_frames]
    for f in partial:
        unknown = [b for b in f.lights_on if b not in name_set]
        if unknown:
            raise FaceLightError(f"frame {f.name!r}: lights_on names bar {unknown[0]!r} which the capture lacks")

    def fallback(reason):
        for b in result_bars.values():
            if b.source != "annotation":
                b.reason = reason
        res = NamingResult(result_bars, {}, "none", [], 0, 1.0, warnings + [reason])
        _position_fallback(capture, detection, center, res, opt)
        res.time_s = time.perf_counter() - t0
        return res

    if not partial:
        return fallback("no face frame lights a subset of the bars: names by position order")
    if not live:
        return fallback("no detected bar to name")

    cams = {c.name: c for c in capture.cameras}
    views = _naming_views(capture, partial, all_frames, opt, warnings)
    if not views:
        return fallback("no camera has an image of every face frame: names by position order")
    if mesh is None:
        mesh = load_obj(capture.path(capture.mesh))
    rc = raycaster or RayCaster(mesh)
    emitters, phantoms = _emitters(capture, detection, live, cams, center, opt)
    for i, e in zip(live, emitters):
        result_bars[i].distance_m = e[2]

    def image(frame, cam):
        if frame_images is not None and frame.name in frame_images and cam in frame_images[frame.name]:
            img = frame_images[frame.name][cam]
        else:
            img = read_exr(capture.path(frame.images[cam]))
        a = np.asarray(img, dtype=np.float64)
        return a[..., :3].mean(axis=-1) if a.ndim == 3 else a

    progress(step(Stage.NAMING, f"frame naming: {len(live)} bars, {len(partial)} frames, {len(views)} views, "
                  f"{len(phantoms)} phantoms"))
    timings = {}
    t1 = time.perf_counter()
    got = _face_observations(rc, mesh, views, emitters, phantoms, partial, all_frames, image, opt, warnings)
    if got is None:
        return fallback("no face samples in any view: names by position order")
    A, Pm, Y, ref = got
    reference = f"all_on frame {all_frames[0].name!r}" if all_frames else "sum of the partial frames"
    if not all_frames:
        warnings.append("no all-on frame: the reference is the sum of the partial frames (assumes each bar is "
                        "lit in as many frames)")
    tot = A.sum(axis=1)
    keep = (tot > 0) & np.isfinite(ref) & np.all(np.isfinite(Y), axis=1)
    if keep.any():  # dim in the reference, or barely lit by any detected bar: ratios are noise
        keep &= ref > opt.min_reference_fraction * np.percentile(ref[keep], 95)
        keep &= tot > opt.min_reference_fraction * np.percentile(tot[keep], 95)
    A, Pm, Y, ref = A[keep], Pm[keep], Y[keep], ref[keep]
    if len(A) < 4 * len(live):
        return fallback(f"only {len(A)} usable face samples for {len(live)} bars: names by position order")
    R = Y / ref[:, None]
    timings["samples_and_shading_s"] = time.perf_counter() - t1
    t1 = time.perf_counter()
    n_on = [len(set(f.lights_on)) for f in partial]
    intens = np.ones(len(live))
    for it in range(2 if opt.refine else 1):
        Aw = A * intens[None]
        den = Aw.sum(axis=1, keepdims=True)
        Sh = Aw / den
        C, Cp, scale = _frame_weights(R, Sh, Pm / den, n_on, opt.ridge)
        Wn = C / scale
        on = _on_matrix(Wn, opt)
        if it == 0 and opt.refine:  # intensities from the frames where each bar is on
            est = np.array([Wn[on[:, k], k].mean() if on[:, k].any() else 1.0 for k in range(len(live))])
            intens = intens * np.clip(est, 0.25, 4.0)
            intens /= np.mean(intens)

    timings["weights_s"] = time.perf_counter() - t1
    frames_rec = _frame_records(partial, live, detection, on, Sh, C, Cp, Pm / den, R, Wn, n_on, warnings)

    named = _names_by_signature(result_bars, live, detection, Wn, on, partial, names, cams, center, opt, warnings)
    for i, (nm, src) in named.items():
        result_bars[i].name, result_bars[i].source = nm, src
        result_bars[i].reason = None
    res = NamingResult(result_bars, frames_rec, reference, [c.name for c in views], int(len(A)), scale, warnings,
                       timings=timings)
    _position_fallback(capture, detection, center, res, opt)
    res.time_s = time.perf_counter() - t0
    progress(step(Stage.NAMING, f"  {res.summary()}", result=True))
    return res


def _position_fallback(capture, detection, center, res: NamingResult, opt: NamingOptions) -> None:
    """Bars neither anchored nor named by frames: the names left, by the documented position order
    where it is certain (lights.detect.names_by_position: the anchored bars cut the order, and a
    stretch short of bars is left unnamed rather than shifted)."""

    cams = {c.name: c for c in capture.cameras}
    firm = ("annotation", "frame-shading", "frame-shading+position")
    idx = sorted(res.bars)
    anchors = {k: res.bars[i].name for k, i in enumerate(idx) if res.bars[i].source in firm}
    if len(anchors) == len(idx):
        return
    views = [v for v in detection.views if v in cams]
    cam_dir = unit(np.mean([unit(cams[v].center - center) for v in views], axis=0)) if views else np.array([0.0, -1.0, 0.0])
    dirs = np.stack([unit(detection.bars[i].directions.mean(axis=0)) for i in idx])
    got, refused, notes = names_by_position(dirs, anchors, [b.name for b in capture.bars], cam_dir, opt.row_gap_deg)
    for k, i in enumerate(idx):
        if k in anchors:
            continue
        b = res.bars[i]
        if k in got:
            b.name, b.source = got[k]
        else:
            b.name, b.source = None, None
            b.reason = (b.reason + "; " if b.reason else "") + refused.get(k, "no bar name left")
    res.warnings.extend(w for w in dict.fromkeys(notes) if w not in res.warnings)


def apply_names(detection, naming: NamingResult) -> dict[str, str]:
    """Rename `detection` (bars, annotations corner keys, report) by `naming`; returns {old: new} of the
    names that changed. Annotation-named bars are never renamed."""
    rename: dict[str, str] = {}
    new_names: dict[int, BarNaming] = {}
    for i, b in naming.bars.items():
        bar = detection.bars[i]
        if bar.naming == "annotation" and b.name != bar.name:
            raise FaceLightError(f"apply_names: {bar.name} is named by an annotation and cannot become {b.name}")
        if bar.name is not None and b.name != bar.name:
            rename[bar.name] = b.name
        new_names[i] = b
    finals = [b.name for b in new_names.values() if b.name is not None]
    if len(finals) != len(set(finals)):
        raise FaceLightError("apply_names: the naming gives two detected bars one name")
    # annotations: every camera's corner keys renamed at once
    corners = detection.annotations.get("corners") or {}
    for cam, per in corners.items():
        out = {rename[k]: q for k, q in per.items() if k in rename and rename[k] is not None}
        for k, q in per.items():  # detected corners win over a copied-through annotation of that name
            if k not in rename and k not in out:
                out[k] = q
        corners[cam] = out
    for i, b in new_names.items():
        bar = detection.bars[i]
        if bar.name is None and b.name is not None:  # position order had left it unnamed: now written
            for cam, q in bar.corners.items():
                corners.setdefault(cam, {})[b.name] = [[float(x), float(y)] for x, y in q]
            bar.unplaced = None
        if b.name is None:
            bar.unplaced = b.reason or "not named"
        bar.name, bar.naming = b.name, b.source
    rep = detection.report
    if isinstance(rep, dict) and "bars" in rep:
        old = rep["bars"]
        newbars = {}
        for key, entry in old.items():
            nk = rename.get(key, key)
            if nk is not None:
                newbars[nk] = entry
        for i, b in new_names.items():
            bar = detection.bars[i]
            if b.name is None:  # named before, refused now: listed with the reason
                if b.previous[0] is not None:
                    rep.setdefault("unnamed", []).append({"index": i, "views": sorted(bar.corners), "naming": None,
                                                          "not_written": b.reason})
                continue
            if b.name not in newbars:  # unnamed before
                newbars[b.name] = {"views": sorted(bar.corners), "corner_order": bar.corner_order,
                                   "dropped_views": bar.dropped}
            e = dict(newbars[b.name])
            e["naming"] = b.source
            if b.margin is not None:
                e["naming_margin"] = round(float(b.margin), 4)
            if b.reason:
                e["naming_note"] = b.reason
            newbars[b.name] = e
        rep["bars"] = newbars
        if "missing" in rep:
            rep["missing"] = sorted((set(rep["missing"]) | set(rename)) - set(newbars))
            now_named = {i for i, b in new_names.items() if b.name is not None}
            rep["unnamed"] = [e for e in rep.get("unnamed", []) if e.get("index") not in now_named]
        rep["frame_naming"] = naming.to_dict()
        if rename:
            rep.setdefault("warnings", []).append(
                f"frame shading renamed {sum(1 for o, n in rename.items() if o != n)} position-order names")
    return rename
