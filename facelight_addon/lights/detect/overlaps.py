"""Outlines and bars that are not one to one: an outline around two bars side by side (their gap
blurred shut) is split at the bars' known width; a quad overlapping another bar's in its view is
a second outline of that light and is dropped there."""

from __future__ import annotations

import numpy as np

from .quads import perpendicular_width, quad_ends

#: an outline at least this many times as wide (angularly, for its height) as one bar holds two
#: bars side by side (a pair with its gap blurred shut: 3.7-4.5x on the rig matrix's 1 px blur
#: row; one blurred bar comes to 1.6-2x)
SIDE_BY_SIDE_ASPECT = 2.5


#: only an outline at least this share of the bars' median angular height is split
FULL_HEIGHT_SHARE = 0.75


def angular_sides(r: np.ndarray) -> tuple[float, float, int]:
    """(mean chord of the ends, mean chord of the long sides, k) of a quad's reflected
    directions r (4, 3) in cyclic order; its ends are sides k -> k+1 and k+2 -> k+3."""
    side = np.linalg.norm(np.roll(r, -1, axis=0) - r, axis=1)
    k = 0 if side[0] + side[2] < side[1] + side[3] else 1
    return 0.5 * (side[k] + side[(k + 2) % 4]), 0.5 * (side[(k + 1) % 4] + side[(k + 3) % 4]), k


def split_side_by_side(corners: np.ndarray, r: np.ndarray, bar_aspect: float) -> list[np.ndarray] | None:
    """Two quads for an outline around two bars side by side (corners (4, 2) in the image, r
    their reflected directions), or None for an outline of one bar. Each bar keeps one outer
    long side of the outline and is one bar's width across, the width a share of the outline's
    (the bars' known aspect over the outline's angular aspect), taken along both ends."""
    across, along, k = angular_sides(r)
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
    if perpendicular_width(qa)[0] < perpendicular_width(qb)[0]:
        qa, qb = qb, qa
    k, m0, m1 = quad_ends(qa)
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


def drop_overlapping_quads(bars: list, min_overlap_px: float = OVERLAP_PX) -> list[str]:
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
