"""Across views (steps 3-4 of lights.detect): every quad's corners reflected on the sphere,
clustered across views by the point their bar's rays meet, each cluster's corners put in the
CORNER_SIGNS order of the bar's frame and checked for consistency; the compass search that
places a sphere known only from the circles around the reflections."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.optimize import linear_sum_assignment

from ...base.vectors import unit
from ..mirror_sphere import reflected_rays
from ..model import CORNER_SIGNS
from .options import DetectOptions
from .overlaps import FULL_HEIGHT_SHARE, angular_sides, split_side_by_side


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


def quad_rays(cam, corners, center, radius):
    p, _, r, hit = reflected_rays(cam, np.asarray(corners, dtype=np.float64), center, radius)
    return p, r, bool(np.all(hit))


def angle(a, b):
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


#: the sphere placed from the reflections alone is moved in steps of these sizes (m) along the
#: world axes while more views' quads agree (see search_sphere)
SPHERE_SEARCH_STEPS_M = (0.016, 0.008, 0.004, 0.002, 0.001, 0.0005)


def _agreeing_quads(bars: list[DetectedBar], min_views: int) -> int:
    """The (view, bar) quads of the bars that enough views agree on, each bar counted by its
    views squared: one bar split into two clusters of 5 views scores 50, whole 100."""
    return sum(len(b.corners) ** 2 for b in bars if len(b.corners) >= min_views)


def search_sphere(c0: np.ndarray, assemble: Callable, opts: DetectOptions):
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
class CrossViews:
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
        outline are split at it; split_side_by_side)."""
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


def _reflected_quads(scene: "CrossViews", c_sphere, record: bool) -> list[tuple]:
    """Every accepted quad's corners reflected on the sphere at `c_sphere`, two bars side by side
    in one outline split first: [(view, quad index, p (4, 3), r (4, 3), mean direction, corners
    (4, 2))]. `record`: mark the quads whose rays miss the sphere in the views' reports."""
    views, cams, sphere_radius, bar_aspect = scene.views, scene.cams, scene.sphere_radius, scene.bar_aspect
    # reflected directions of every accepted quad
    items = []  # (view, quad index, p (4,3), r (4,3), mean direction, corners (4,2))
    rayed = []
    for vname, vd in views.items():
        for qi, q in enumerate(vd.quads):
            p, r, ok = quad_rays(cams[vname], q.corners, c_sphere, sphere_radius)
            rec = next(b for b in vd.blobs if b["blob"] == q.blob)
            if not ok:
                if record:
                    rec.update(status="rejected", reason="a corner's ray misses the sphere (sphere misplaced?)")
                continue
            rayed.append((vname, qi, q, rec, p, r))
    # a bar's typical angular height: a wide outline that is also short is a piece of a bar
    # (cut by the rim or an occluder), not two bars side by side
    full_height = float(np.median([angular_sides(r)[1] for *_, r in rayed])) if rayed else 0.0
    for vname, qi, q, rec, p, r in rayed:
        halves = None
        if bar_aspect and angular_sides(r)[1] >= FULL_HEIGHT_SHARE * full_height:
            halves = split_side_by_side(q.corners, r, bar_aspect)
        if halves is None:
            items.append((vname, qi, p, r, unit(r.mean(axis=0)), q.corners))
            continue
        if record:
            rec["note"] = "two bars side by side in one outline: split at the bars' known width"
        for half in halves:
            p, r, ok = quad_rays(cams[vname], half, c_sphere, sphere_radius)
            if ok:
                items.append((vname, qi, p, r, unit(r.mean(axis=0)), half))
    return items


def _cluster_quads(scene: "CrossViews", items: list[tuple]) -> list[dict]:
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
            ang = angle(unit(r_[1] + r_[2]), unit(r_[3] + r_[0]))
        else:
            ang = angle(unit(r_[2] + r_[3]), unit(r_[0] + r_[1]))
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
            cost = angle(D[:, None, :], unit(X[None, :, :] - O[:, None, :]))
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


def _bar_of_cluster(scene: "CrossViews", cl: dict, items: list[tuple], c_sphere) -> DetectedBar:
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
        dev = {v: float(np.degrees(np.max(angle(dirs[v], unit(X - origins[v]))))) for v in dirs}
        med = float(np.median(list(dev.values())))
        for v, d in dev.items():
            if d > max(opts.consistency_deg, 4.0 * med):
                dropped[v] = (f"corners disagree with the other views by {d:.2f} deg (occluded or merged "
                              "reflection)")
                per_view.pop(v)
                dirs.pop(v)
    elif len(dirs) == 2:
        a_, b_ = list(dirs.values())
        d = float(np.degrees(np.max(angle(a_, b_))))
        if d > opts.match_gate_deg:
            for v in list(dirs):
                dropped[v] = f"two views disagree by {d:.2f} deg and no third view decides"
                per_view.pop(v)
                dirs.pop(v)
    D = unit(np.sum(list(dirs.values()), axis=0)) if dirs else None
    return DetectedBar(None, per_view, D if D is not None else np.full((4, 3), np.nan), None, "rule", dropped)


def assemble_bars(scene: "CrossViews", c_sphere, record: bool = True) -> list[DetectedBar]:
    """The bars the views' quads make with the sphere at `c_sphere`: every quad's corners
    reflected on it, clustered across views, ordered and checked for consistency (`record`:
    mark the quads whose rays miss the sphere in the views' reports)."""
    items = _reflected_quads(scene, c_sphere, record)
    bars = [_bar_of_cluster(scene, cl, items, c_sphere) for cl in _cluster_quads(scene, items)]
    return [b for b in bars if b.corners or b.dropped]


def _angular_aspect(r: np.ndarray) -> float:
    """Angular width / height of a bar from its ordered corner directions (4, 3)."""
    ang_w = 0.5 * (angle(r[0], r[1]) + angle(r[3], r[2]))
    ang_h = 0.5 * (angle(r[0], r[3]) + angle(r[1], r[2]))
    return float(ang_w / max(ang_h, 1e-12))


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
