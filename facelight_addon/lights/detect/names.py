"""Names of the detected bars (step 5 of lights.detect), by precedence: a partial annotations
document, the identify hook (frame shading), the position order where it is certain
(`names_by_position`), elimination."""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from ...base.errors import FaceLightError
from ...base.vectors import unit
from .crossview import DetectedBar, angle, quad_rays
from .options import DetectOptions

NAMING_SOURCES = ("annotation", "frame-shading", "position-order", "elimination")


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
               f"{len(cand)} names {', '.join(cand)}: position order cannot say which bar is missing, so none is "
               "named; annotate one of them")
        refused.update({i: why for i in between})
        warnings.append(why)
    return names, refused, warnings


def name_from_annotations(bars: list[DetectedBar], live: list[int], ann_corners: dict, cams: dict, c_sphere,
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
            p, r, ok = quad_rays(cams[cam], qd, c_sphere, sphere_radius)
            if not ok or not live:
                warnings.append(f"annotation {cam}/{bname}: corners off the sphere's image, ignored")
                continue
            md = unit(r.mean(axis=0))
            ang = np.array([angle(md, unit(bars[i].directions.mean(axis=0))) for i in live])
            j = int(np.argmin(ang))
            if ang[j] > gate:
                warnings.append(f"annotation {cam}/{bname}: matches no detected bar "
                                f"(nearest {np.degrees(ang[j]):.1f} deg)")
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
                extra["conflict"] = ("annotations also call it "
                                     f"{', '.join(n for n in vb if votes[bi].get(n) and n != nm)}")
            # corner order: adopt the annotation's when it is a consistent relabelling
            ra = ann_orders[(bi, nm)]
            dd = angle(bars[bi].directions[:, None, :], ra[None, :, :])
            perm = np.argmin(dd, axis=0)  # annotated corner k <- consensus corner perm[k]
            if sorted(perm.tolist()) == [0, 1, 2, 3] and not np.array_equal(perm, np.arange(4)):
                _reorder(bars[bi], perm)
                bars[bi].corner_order = "annotation"
                extra["corner_order_note"] = ("the annotation's corner order differs from the rule; the annotation's "
                                              "is used")
            report_bars_extra[bi] = extra
        for bname in vb:
            if bname not in used:
                warnings.append(f"annotation of {bname}: its bar is already named by a stronger annotation")
    return used, report_bars_extra


def name_from_identify(bars: list[DetectedBar], live: list[int], identify, name_set: set, used: dict,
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


def name_by_position_order(bars: list[DetectedBar], live: list[int], used: dict, bar_names: list[str], cams: dict,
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


NAMING_RULE = ("names by precedence: 'annotation' (a partially annotated bar names the detected bar its corners "
                "reflect into), 'frame-shading' (the identify hook), 'position-order' (remaining bars in rows by "
                "elevation, top row first, each row by azimuth about +Z counter-clockwise from the cameras' side, "
                "take the remaining capture names in capture order, only between anchors (or ends) where as many "
                "bars as names were found), 'elimination' (the last bar takes the last name)")


def _reorder(bar: DetectedBar, perm: np.ndarray) -> None:
    bar.directions = bar.directions[perm]
    bar.corners = {v: q[perm] for v, q in bar.corners.items()}
