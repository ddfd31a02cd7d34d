"""The corner-annotation overlay of the Image Editor, and what the annotation tool computes.

Three parts, stated once here:

1. **Coordinates.** The Image Editor's `region.view2d` works in normalized image coordinates:
   (0, 0) is the bottom-left corner of the image, (1, 1) its top-right corner. Annotations use
   OpenCV pixels (design.md): pixel centres at integers, u right, v down, so the image spans
   u, v in [-0.5, W - 0.5] x [-0.5, H - 0.5]. Hence

       u = x W - 0.5          v = (1 - y) H - 0.5
       x = (u + 0.5) / W      y = 1 - (v + 0.5) / H

   (`view_to_pixel`, `pixel_to_view`; `region_to_pixel`, `pixel_to_region` go through view2d,
   using only `region_to_view`, which is sub-pixel: `view_to_region` rounds to whole pixels).
2. **Snapping** (`snap_corner`, numpy only): the sub-pixel corner of the bright bar reflection
   nearest a click. In a window around the click: the half level between the local background
   and the reflection's plateau; the reflection under the click (connected component of the
   window, bilinearly upsampled, above the half level); its iso-contour points; the two straight
   edges meeting at the corner (a line through most contour points, then the best line at a clear
   angle to it, plus the parallel edge on the far side of a thin bar); the corner is the
   intersection nearest the click, refined by total least squares on each edge's points away from
   the rounded tip of the contour.
3. **Drawing** (`draw_overlay`, a `SpaceImageEditor` POST_PIXEL handler): on a capture's
   mirror-sphere photo, every annotated quad of that camera with its bar name and corner indices,
   the sphere circle, and after a reconstruction the reprojected rectangles (the reflections of
   the fitted bars, `lights.preview.reprojected_outline`) in another colour (the paper's
   Fig. 2). Labels avoid each other and the corner markers (`place_labels`): the active bar's name
   first, then the other bars' names, then corner indices, each at the first free spot around its
   point; one that finds none is left out (a small photo shows fewer corner indices, never a pile
   of text).

The annotation state lives on the scene (`scene.facelight_lights.quads`, operators/lights.py):
one item per (camera, bar) whose `data` is JSON of 4 entries, each `[u, v]` (float64, exact) or
null for a corner not placed yet. The helpers here read and write that state.
"""

from __future__ import annotations

import json

import numpy as np

from .core import module

ANNOTATIONS_VERSION = module("io.capture").ANNOTATIONS_VERSION
#: Corners per bar (annotation order: lights.CORNER_SIGNS).
N_CORNERS = 4
#: Line hypotheses (pairs of contour points) tried by `snap_corner`.
MAX_HYPOTHESES = 2500
#: Reflections (nearest the click first) whose corners `snap_corner` considers.
MAX_COMPONENTS = 3


# --- 1. coordinates -----------------------------------------------------------------------------
def view_to_pixel(x, y, width: int, height: int):
    """Normalized image-editor view coordinates (origin bottom-left) -> OpenCV pixel (u, v)."""
    return np.asarray(x, dtype=np.float64) * width - 0.5, (1.0 - np.asarray(y, dtype=np.float64)) * height - 0.5


def pixel_to_view(u, v, width: int, height: int):
    """OpenCV pixel (u, v) -> normalized view coordinates (origin bottom-left, y up)."""
    return (np.asarray(u, dtype=np.float64) + 0.5) / width, 1.0 - (np.asarray(v, dtype=np.float64) + 0.5) / height


def region_to_pixel(view2d, rx: float, ry: float, width: int, height: int) -> tuple[float, float]:
    """Region pixel (mouse) -> OpenCV image pixel of the image the editor shows."""
    x, y = view2d.region_to_view(rx, ry)
    u, v = view_to_pixel(x, y, width, height)
    return float(u), float(v)


def view2d_affine(view2d) -> tuple[float, float, float, float]:
    """(sx, ox, sy, oy) with view x = sx * region x + ox (y alike), from two `region_to_view`
    calls: floats, unlike `view_to_region`, which rounds to whole region pixels."""
    x0, y0 = view2d.region_to_view(0.0, 0.0)
    x1, y1 = view2d.region_to_view(1000.0, 1000.0)
    return (x1 - x0) / 1000.0, x0, (y1 - y0) / 1000.0, y0


def pixel_to_region(view2d, u, v, width: int, height: int, affine=None):
    """OpenCV image pixel(s) -> region pixel(s), sub-pixel and unclipped (may lie outside the
    region). Pass `affine` (`view2d_affine`) when converting many points."""
    sx, ox, sy, oy = affine or view2d_affine(view2d)
    x, y = pixel_to_view(u, v, width, height)
    rx, ry = (x - ox) / sx, (y - oy) / sy
    if np.ndim(rx) == 0:
        return float(rx), float(ry)
    return rx, ry


# --- 2. snapping --------------------------------------------------------------------------------
def luminance(pixels: np.ndarray) -> np.ndarray:
    """(H, W) float64 luminance (Rec.709 weights) of an (H, W) or (H, W, C) photo."""
    a = np.asarray(pixels)
    if a.ndim == 2:
        return a.astype(np.float64)
    if a.shape[2] >= 3:
        return a[..., 0] * 0.2126 + a[..., 1] * 0.7152 + a[..., 2] * 0.0722
    return a[..., 0].astype(np.float64)


def _upsample(patch: np.ndarray, up: int) -> np.ndarray:
    """Bilinear interpolant of `patch` sampled every 1/up pixel (corners on pixel centres)."""
    def weights(n):
        t = np.arange((n - 1) * up + 1) / up
        i = np.minimum(np.floor(t).astype(int), n - 2)
        return i, t - i

    (ri, rf), (ci, cf) = weights(patch.shape[0]), weights(patch.shape[1])
    rows = patch[ri] * (1 - rf)[:, None] + patch[ri + 1] * rf[:, None]
    return rows[:, ci] * (1 - cf)[None, :] + rows[:, ci + 1] * cf[None, :]


def _components(mask: np.ndarray) -> np.ndarray:
    """4-connected labels of a boolean mask (0 = background), by label propagation."""
    h, w = mask.shape
    lab = np.where(mask, np.arange(1, h * w + 1).reshape(h, w), 0)
    while True:
        m = lab.copy()
        m[1:] = np.maximum(m[1:], lab[:-1])
        m[:-1] = np.maximum(m[:-1], lab[1:])
        m[:, 1:] = np.maximum(m[:, 1:], lab[:, :-1])
        m[:, :-1] = np.maximum(m[:, :-1], lab[:, 1:])
        m = np.where(mask, m, 0)
        if np.array_equal(m, lab):
            return lab
        lab = m


def _crossings(g: np.ndarray, inside: np.ndarray, level: float) -> np.ndarray:
    """Iso-contour points (row, col in grid units) where `g` crosses `level` between neighbours
    of which the one above the level is `inside` (the chosen reflection)."""
    pts = []
    for axis in (0, 1):
        a = g[:-1, :] if axis == 0 else g[:, :-1]
        b = g[1:, :] if axis == 0 else g[:, 1:]
        ia = inside[:-1, :] if axis == 0 else inside[:, :-1]
        ib = inside[1:, :] if axis == 0 else inside[:, 1:]
        cross = ((a > level) != (b > level)) & np.where(a > level, ia, ib)
        r, c = np.nonzero(cross)
        t = (level - a[r, c]) / (b[r, c] - a[r, c])
        pts.append(np.stack([r + t, c], axis=1) if axis == 0 else np.stack([r, c + t], axis=1))
    return np.concatenate(pts)


def _line_tls(p: np.ndarray) -> tuple[np.ndarray, float]:
    """Total least-squares line through points: unit normal n and offset c (n . x = c)."""
    m = p.mean(axis=0)
    _, _, vt = np.linalg.svd(p - m, full_matrices=False)
    n = vt[-1]
    return n, float(n @ m)


def _intersect(l1, l2):
    A = np.array([l1[0], l2[0]])
    if abs(np.linalg.det(A)) < 1e-9:
        return None
    return np.linalg.solve(A, np.array([l1[1], l2[1]]))


def _fit_wedge(patch, comp, lines, lo, hi, corner, ss: int = 8, reach: float = 4.5, iterations: int = 15):
    """Fit lines [(n, c)] (inside: n . p > c) so that lo + (hi - lo) * coverage of their half-planes'
    intersection, box-filtered over each pixel, matches `patch` near `corner` (u, v in the patch);
    returns the fitted lines, or None."""
    h, w = patch.shape
    other = (patch > 0.5 * (lo + hi)) & ~comp
    grow = comp.copy()
    for _ in range(2):
        g = grow.copy()
        g[1:] |= grow[:-1]
        g[:-1] |= grow[1:]
        g[:, 1:] |= grow[:, :-1]
        g[:, :-1] |= grow[:, 1:]
        grow = g
    bad = other.copy()
    bad[1:] |= other[:-1]
    bad[:-1] |= other[1:]
    bad[:, 1:] |= other[:, :-1]
    bad[:, :-1] |= other[:, 1:]
    vv, uu = np.mgrid[0:h, 0:w]
    near = np.hypot(uu - corner[0], vv - corner[1]) <= reach
    sel = grow & ~bad & near
    if sel.sum() < 2 * len(lines) + 3:
        return None
    ys, xs = np.nonzero(sel)
    o = (np.arange(ss) + 0.5) / ss - 0.5
    su, sv = np.meshgrid(o, o)
    pts = np.stack([xs, ys], axis=1)[:, None, :] + np.stack([su.ravel(), sv.ravel()], axis=1)[None]
    obs = patch[ys, xs]
    params = np.array([v for nl, cl in lines for v in (np.arctan2(nl[1], nl[0]), cl)] + [lo, hi])
    nl = len(lines)

    def model(p):
        cov = np.ones(pts.shape[:2])
        for k in range(nl):
            n = np.array([np.cos(p[2 * k]), np.sin(p[2 * k])])
            cov *= np.clip(0.5 + (pts @ n - p[2 * k + 1]) * ss, 0.0, 1.0)
        return p[-2] + (p[-1] - p[-2]) * cov.mean(axis=1)

    scale = max(hi - lo, 1e-30)
    steps = np.array([1e-3, 1e-3] * nl + [1e-3 * scale, 1e-3 * scale])
    lam = 1e-3
    r = model(params) - obs
    cost = r @ r
    for _ in range(iterations):
        J = np.stack([(model(params + e) - model(params - e)) / (2 * e.sum()) for e in np.diag(steps)], axis=1)
        A = J.T @ J
        g = J.T @ r
        while True:
            try:
                dp = -np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), g)
            except np.linalg.LinAlgError:
                return None
            trial = params + dp
            rt = model(trial) - obs
            if rt @ rt < cost:
                params, r, cost, lam = trial, rt, rt @ rt, lam * 0.3
                break
            lam *= 10.0
            if lam > 1e8:
                break
        if lam > 1e8 or np.abs(dp[: 2 * nl]).max() < 1e-5:
            break
    return [(np.array([np.cos(params[2 * k]), np.sin(params[2 * k])]), params[2 * k + 1]) for k in range(nl)]


def snap_corner(lum: np.ndarray, u: float, v: float, radius: int = 7, upsample: int = 4,
                tol: float = 0.12) -> tuple[float, float] | None:
    """The sub-pixel corner of the bright reflection nearest pixel (u, v) of the (H, W)
    luminance `lum`, in OpenCV pixels; None if there is no clear corner within `radius`.

    Found in a window around the click, then again in a window centred on that first estimate
    (so both edges are seen in full however far off the click was)."""
    first = _snap_once(lum, u, v, radius, upsample, tol)
    if first is None:
        return None
    again = _snap_once(lum, first[0], first[1], radius, upsample, tol)
    if again is not None and np.hypot(again[0] - first[0], again[1] - first[1]) < 1.5:
        return again
    return first


def _snap_once(lum, u, v, radius, upsample, tol):
    H, W = lum.shape
    cu, cv = int(round(u)), int(round(v))
    c0, c1 = max(cu - radius, 0), min(cu + radius + 1, W)
    r0, r1 = max(cv - radius, 0), min(cv + radius + 1, H)
    if c1 - c0 < 4 or r1 - r0 < 4:
        return None
    patch = np.asarray(lum[r0:r1, c0:c1], dtype=np.float64)
    lo = float(np.percentile(patch, 10))
    top = float(patch.max())
    if not np.isfinite(top) or top - lo <= 1e-6 * max(abs(top), 1e-30):
        return None
    hi = float(np.median(patch[patch >= lo + 0.8 * (top - lo)]))  # the reflection's plateau
    level = 0.5 * (lo + hi)
    g = _upsample(patch, upsample)
    lab = _components(g > level)
    if not lab.any():
        return None
    click = np.array([(v - r0) * upsample, (u - c0) * upsample])  # (row, col) in grid units
    # the reflections near the click (bars can lie a pixel apart): the nearest corner of any
    rr, cc = np.nonzero(lab)
    d2 = (rr - click[0]) ** 2 + (cc - click[1]) ** 2
    near = {}
    for label, dist in zip(lab[rr, cc], d2):
        near[label] = min(near.get(label, np.inf), dist)
    best = None
    for label in sorted(near, key=near.get)[:MAX_COMPONENTS]:
        if near[label] > (radius * upsample) ** 2:
            break
        x = _component_corner(patch, g, lab == label, level, lo, hi, u - c0, v - r0, radius, upsample, tol)
        if x is not None and (best is None or np.hypot(*(x - [u - c0, v - r0])) < np.hypot(*(best - [u - c0, v - r0]))):
            best = x
    if best is None:
        return None
    return float(best[0] + c0), float(best[1] + r0)


def _component_corner(patch, g, inside, level, lo, hi, qu, qv, radius, upsample, tol):
    """The corner of one reflection (`inside`: its samples on the upsampled grid `g`) nearest
    (qu, qv), in pixels relative to the window, or None."""
    P = _crossings(g, inside, level) / upsample  # pixels, relative to (r0, c0), (row, col)
    if len(P) < 8:
        return None
    P = P[:, ::-1]  # (col, row) = (u, v) order
    q = np.array([qu, qv])

    # hypotheses: lines through pairs of contour points at least a pixel apart
    rng = np.random.default_rng(0)
    n = len(P)
    if n * (n - 1) // 2 <= MAX_HYPOTHESES:
        i, j = np.triu_indices(n, 1)
    else:
        i, j = rng.integers(0, n, MAX_HYPOTHESES), rng.integers(0, n, MAX_HYPOTHESES)
    d = P[j] - P[i]
    length = np.linalg.norm(d, axis=1)
    keep = length >= 1.0
    i, d, length = i[keep], d[keep], length[keep]
    if not len(i):
        return None
    nrm = np.stack([-d[:, 1], d[:, 0]], axis=1) / length[:, None]
    off = np.einsum("ij,ij->i", nrm, P[i])
    inl = np.abs(nrm @ P.T - off[:, None]) < tol  # (hyp, points)
    score = inl.sum(axis=1)

    def best(mask):
        if not mask.any():
            return None
        s = np.where(mask, score, -1)
        h = int(np.argmax(s))
        return h if s[h] >= 4 else None

    def angle_to(h):
        return np.abs(nrm @ nrm[h])

    a = best(np.ones(len(score), bool))
    if a is None:
        return None
    ca = angle_to(a)
    b = best(ca < np.cos(np.radians(35.0)))
    if b is None:
        return None
    comp = inside[::upsample, ::upsample]
    centre = np.argwhere(comp)[:, ::-1].mean(axis=0)  # (u, v) of the reflection's pixels in the window

    def signed(h, pts):  # distance to line h, positive on the reflection's side
        s = np.sign(nrm[h] @ centre - off[h]) or 1.0
        return s * (pts @ nrm[h] - off[h])

    families = []
    for h in (a, b):
        # the far side of a thin reflection: a line nearly parallel to h, whose points lie well
        # inside the reflection's side of h (not the rounded tip next to the corner)
        side = (inl @ signed(h, P)) / np.maximum(score, 1)  # mean signed distance of each line's points
        partner = best((angle_to(h) > np.cos(np.radians(15.0))) & (score >= max(5, 0.5 * score[h])) & (side > 1.5))
        families.append([h] + ([partner] if partner is not None else []))

    candidates = []
    for ha in families[0]:
        for hb in families[1]:
            x = _intersect((nrm[ha], off[ha]), (nrm[hb], off[hb]))
            if x is None:
                continue
            near = np.min(np.linalg.norm(P - x, axis=1))
            if near < 1.5:  # a corner of this reflection, not a crossing of extended edges
                candidates.append((float(np.linalg.norm(x - q)), ha, hb, x))
    if not candidates:
        return None
    _, ha, hb, x = min(candidates, key=lambda c: c[0])

    # the window's pixels as the box-filtered image of the reflection: the intersection of the
    # half-planes of the corner's two edges (and the far side of a thin bar), fitted to the pixels
    # around the corner (coverage, not the iso-contour, so no interpolation bias)
    lines = [(nrm[ha], off[ha]), (nrm[hb], off[hb])]
    lines += [(nrm[h], off[h]) for fam, h0 in zip(families, (ha, hb)) for h in fam if h != h0]
    lines = [(nl, cl) if nl @ centre - cl > 0 else (-nl, -cl) for nl, cl in lines]
    fitted = _fit_wedge(patch, comp, lines, lo, hi, x)
    if fitted is not None:
        y = _intersect(fitted[0], fitted[1])
        if y is not None and np.linalg.norm(y - x) < 1.5:
            x = y
    if np.linalg.norm(x - q) > 1.5 * radius:
        return None
    return x


# --- annotation state <-> annotations document ---------------------------------------------------
def quad_corners(item) -> list:
    """The 4 corners of a state item: [u, v] lists or None."""
    try:
        data = json.loads(item.data) if item.data else None
    except ValueError:
        data = None
    if not isinstance(data, list) or len(data) != N_CORNERS:
        return [None] * N_CORNERS
    return [list(map(float, c)) if c is not None else None for c in data]


def set_quad_corners(item, corners) -> None:
    item.data = json.dumps([None if c is None else [float(c[0]), float(c[1])] for c in corners])


def find_quad(quads, camera: str, bar: str):
    for item in quads:
        if item.camera == camera and item.bar == bar:
            return item
    return None


def ensure_quad(quads, camera: str, bar: str):
    item = find_quad(quads, camera, bar)
    if item is None:
        item = quads.add()
        item.camera, item.bar = camera, bar
        set_quad_corners(item, [None] * N_CORNERS)
    return item


def remove_quad(quads, camera: str, bar: str) -> bool:
    for k, item in enumerate(quads):
        if item.camera == camera and item.bar == bar:
            quads.remove(k)
            return True
    return False


def state_to_document(state) -> tuple[dict, int]:
    """The annotations document (design.md) of the state's complete quads and sphere circles,
    and how many incomplete quads were left out."""
    corners: dict = {}
    partial = 0
    for item in state.quads:
        c = quad_corners(item)
        if any(p is None for p in c):
            partial += any(p is not None for p in c)
            continue
        corners.setdefault(item.camera, {})[item.bar] = c
    sphere = {}
    for circle in state.circles:
        try:
            sphere[circle.camera] = json.loads(circle.data)
        except ValueError:
            continue
    doc = {"version": ANNOTATIONS_VERSION}
    if sphere:
        doc["sphere"] = sphere
    doc["corners"] = corners
    return doc, partial


def incomplete_quads(state) -> set[tuple[str, str]]:
    """(camera, bar) of the state's quads with a corner not placed (yet, or again)."""
    return {(q.camera, q.bar) for q in state.quads if any(c is None for c in quad_corners(q))}


def set_circle(state, camera: str, circle: dict) -> None:
    """The sphere circle of one camera in the state (added or replaced)."""
    item = next((c for c in state.circles if c.camera == camera), None)
    if item is None:
        item = state.circles.add()
        item.camera = camera
    item.data = json.dumps(circle)


def sync_state(state, doc: dict, keep: set[tuple[str, str]], source: str = "file") -> None:
    """Make the state's quads and circles the document's (what a save wrote), except the quads in
    `keep` (incomplete ones, left as they are). Quads whose corners are already the document's
    keep their item and its source; the others get `source`."""
    want: dict[tuple[str, str], list] = {}
    for cam, per_bar in (doc.get("corners") or {}).items():
        for bar, quad in (per_bar or {}).items():
            want[(cam, bar)] = quad
    for k in reversed(range(len(state.quads))):
        item = state.quads[k]
        key = (item.camera, item.bar)
        if key in keep:
            continue
        if key not in want:
            state.quads.remove(k)
        elif quad_corners(item) != want[key]:
            set_quad_corners(item, want[key])
            item.source = source
    have = {(q.camera, q.bar) for q in state.quads}
    for (cam, bar), quad in want.items():
        if (cam, bar) not in have:
            item = state.quads.add()
            item.camera, item.bar, item.source = cam, bar, source
            set_quad_corners(item, quad)
    state.circles.clear()
    for cam, circle in (doc.get("sphere") or {}).items():
        set_circle(state, cam, circle)


def document_to_state(state, doc: dict, source: str) -> int:
    """Replace the state's quads and circles by the document's; returns the number of quads."""
    state.quads.clear()
    state.circles.clear()
    n = 0
    for cam, per_bar in (doc.get("corners") or {}).items():
        for bar, quad in per_bar.items():
            item = state.quads.add()
            item.camera, item.bar, item.source = cam, bar, source
            set_quad_corners(item, quad)
            n += 1
    for cam, circle in (doc.get("sphere") or {}).items():
        item = state.circles.add()
        item.camera = cam
        item.data = json.dumps(circle)
    return n


# --- 3. drawing ----------------------------------------------------------------------------------
#: Reprojected outlines of the last reconstruction: {capture folder: {camera: [(bar, (N, 2) px)]}}.
#: Python-side only (recomputed from lights.json when a file is reopened: `outlines_for`).
OUTLINES: dict = {}
_OUTLINE_FAILED: set = set()

COLOR_QUAD = (0.2, 1.0, 0.3, 1.0)
COLOR_PARTIAL = (1.0, 0.65, 0.1, 1.0)
COLOR_ACTIVE = (1.0, 1.0, 0.2, 1.0)
COLOR_REPROJECTED = (1.0, 0.2, 0.9, 1.0)
COLOR_SPHERE = (0.2, 0.85, 1.0, 0.6)
COLOR_HOVER = (1.0, 1.0, 1.0, 1.0)

#: A quad being edited by the tool: the operator publishes (camera, bar, corner index) here so the
#: overlay can highlight it.
HIGHLIGHT: dict = {}


def compute_outlines(capture, lights) -> dict:
    """{camera: [(bar name, closed polyline (N, 2) in pixels)]} of every bar's reflection."""
    reprojected_outline = module("lights.preview").reprojected_outline
    out = {}
    for cam in capture.cameras:
        lines = []
        for bar in lights.bars:
            uv = reprojected_outline(cam, lights, bar)
            if uv is not None:
                lines.append((bar.name, np.asarray(uv, dtype=np.float64)))
        out[cam.name] = lines
    return out


def outlines_for(capture_path: str, lights_path: str) -> dict | None:
    """The cached outlines of a capture, computed once from its lights.json if not cached."""
    if capture_path in OUTLINES:
        return OUTLINES[capture_path]
    key = (capture_path, lights_path)
    if not lights_path or key in _OUTLINE_FAILED:
        return None
    try:
        load_capture, load_lights = module("io.capture").load_capture, module("lights.model").load_lights
        OUTLINES[capture_path] = compute_outlines(load_capture(capture_path), load_lights(lights_path))
    except Exception:  # noqa: BLE001 - drawing must never raise; the panel reports the lights' state
        _OUTLINE_FAILED.add(key)
        return None
    return OUTLINES[capture_path]


#: Candidate offsets (text box's lower-left corner from the point, in units of the box's width w and
#: height h, plus pixels) of a bar's name (first: above-right of its top corner) and of a corner index.
BAR_LABEL_SPOTS = ((0, 0, 6, 10), (-1, 0, -6, 10), (0, -1, 6, -8), (-1, -1, -6, -8), (0, 1, 6, 14),
                   (-1, 1, -6, 14), (-0.5, 2, 0, 18), (-0.5, -2, 0, -12))
CORNER_LABEL_SPOTS = ((0, 0, 4, 3), (-1, 0, -4, 3), (0, -1, 4, -3), (-1, -1, -4, -3))


def place_labels(labels, gap: float = 1.0, obstacles=()) -> list:
    """Where to draw each label so that no two overlap, nor cover an obstacle.

    `labels`: [(point (x, y), size (w, h), priority, spots)], `spots` as BAR_LABEL_SPOTS;
    `obstacles`: boxes (x0, y0, x1, y1) no label may cover (the corner markers). In order of
    priority (lower first; ties in the given order) each label takes the first spot whose box,
    grown by `gap` pixels, overlaps no obstacle and no box taken before. Returns per label the
    lower-left corner (x, y) of its text, or None where every spot is taken (the label is left out)."""
    order = sorted(range(len(labels)), key=lambda i: labels[i][2])
    taken: list[tuple[float, float, float, float]] = [tuple(map(float, b)) for b in obstacles]
    out: list = [None] * len(labels)
    for i in order:
        (px, py), (w, h), _, spots = labels[i]
        for fw, fh, dx, dy in spots:
            x, y = px + fw * w + dx, py + fh * h + dy
            box = (x - gap, y - gap, x + w + gap, y + h + gap)
            if all(box[2] <= t[0] or box[0] >= t[2] or box[3] <= t[1] or box[1] >= t[3] for t in taken):
                taken.append(box)
                out[i] = (x, y)
                break
    return out


def _batch_lines(shader, segments, color, region, width=1.5):
    """Draw line segments [(p0, p1), ...] in region pixels."""
    if not segments:
        return
    from gpu_extras.batch import batch_for_shader

    coords = [tuple(map(float, p)) for seg in segments for p in seg]
    batch = batch_for_shader(shader, "LINES", {"pos": coords})
    shader.bind()
    shader.uniform_float("color", color)
    try:
        shader.uniform_float("viewportSize", (region.width, region.height))
        shader.uniform_float("lineWidth", width)
    except ValueError:  # the plain uniform-colour shader has no width
        pass
    batch.draw(shader)


def _polyline(points, closed=True):
    pts = [p for p in points]
    segs = list(zip(pts[:-1], pts[1:]))
    if closed and len(pts) > 2:
        segs.append((pts[-1], pts[0]))
    return segs


def _square(p, r):
    x, y = p
    c = [(x - r, y - r), (x + r, y - r), (x + r, y + r), (x - r, y + r)]
    return _polyline(c)


def draw_overlay():
    """POST_PIXEL draw handler of the Image Editor (see the module docstring)."""
    import bpy

    from . import images as photos

    ctx = bpy.context
    space, region, scene = ctx.space_data, ctx.region, ctx.scene
    state = getattr(scene, "facelight_lights", None) if scene else None
    img = getattr(space, "image", None)
    if state is None or img is None or not state.show_overlay:
        return
    if img.get(photos.PROP_FRAME) != photos.MIRROR_FRAME:
        return
    capture = img.get(photos.PROP_CAPTURE)
    if capture != scene.facelight.capture_path:
        return
    cam = img.get(photos.PROP_CAMERA)
    W, H = img.size
    if not W or not H:
        return
    import blf
    import gpu

    v2d = region.view2d
    affine = view2d_affine(v2d)
    if not all(np.isfinite(affine)) or affine[0] == 0 or affine[2] == 0:
        return

    def to_region(uv):
        return pixel_to_region(v2d, uv[0], uv[1], W, H, affine)

    try:
        shader = gpu.shader.from_builtin("POLYLINE_UNIFORM_COLOR")
    except (ValueError, SystemError):
        shader = gpu.shader.from_builtin("UNIFORM_COLOR")
    gpu.state.blend_set("ALPHA")
    font = 0
    blf.size(font, 12)
    blf.enable(font, blf.SHADOW)
    blf.shadow(font, 3, 0.0, 0.0, 0.0, 1.0)

    def text(p, s, color):
        blf.color(font, *color)
        blf.position(font, p[0], p[1], 0)
        blf.draw(font, s)

    # sphere circle of this camera (from the annotations or the detector)
    for circle in state.circles:
        if circle.camera != cam:
            continue
        try:
            c = json.loads(circle.data)
            t = np.linspace(0, 2 * np.pi, 97)
            ring = np.stack([c["center"][0] + c["radius"] * np.cos(t), c["center"][1] + c["radius"] * np.sin(t)], 1)
        except (ValueError, KeyError, TypeError):
            continue
        _batch_lines(shader, _polyline([to_region(p) for p in ring], closed=False), COLOR_SPHERE, region, 1.0)

    # reprojected rectangles of the last reconstruction
    labels = []
    if state.show_reprojection:
        outlines = outlines_for(capture, state.lights_path) or {}
        for bar, uv in outlines.get(cam, []):
            pts = [to_region(p) for p in uv]
            _batch_lines(shader, _polyline(pts, closed=False), COLOR_REPROJECTED, region, 1.2)

    hl = HIGHLIGHT if HIGHLIGHT.get("camera") == cam else {}
    active = hl.get("bar") or (state.active_bar if state.active_bar not in ("", "NONE") else None)
    for item in state.quads:
        if item.camera != cam:
            continue
        corners = quad_corners(item)
        placed = [(k, to_region(c)) for k, c in enumerate(corners) if c is not None]
        if not placed:
            continue
        complete = len(placed) == N_CORNERS
        color = COLOR_ACTIVE if item.bar == active else (COLOR_QUAD if complete else COLOR_PARTIAL)
        pts = [p for _, p in placed]
        _batch_lines(shader, _polyline(pts, closed=complete), color, region, 2.0 if item.bar == active else 1.5)
        for k, p in placed:
            hot = hl.get("hover_bar") == item.bar and hl.get("corner") == k
            _batch_lines(shader, _square(p, 4.0 if hot else 2.5), COLOR_HOVER if hot else color, region, 1.5)
            labels.append((p, str(k), color, 2, CORNER_LABEL_SPOTS))
        anchor = max(pts, key=lambda p: p[1])  # above the quad
        labels.append((anchor, item.bar, color, 0 if item.bar == active else 1, BAR_LABEL_SPOTS))
    markers = [(p[0] - 3.0, p[1] - 3.0, p[0] + 3.0, p[1] + 3.0) for p, _, _, rank, _ in labels if rank == 2]
    spots = place_labels([(p, blf.dimensions(font, s), rank, cands) for p, s, _, rank, cands in labels],
                         obstacles=markers)
    for (_, s, color, _, _), at in zip(labels, spots):
        if at is not None:
            text(at, s, color)
    blf.disable(font, blf.SHADOW)
    gpu.state.blend_set("NONE")


_HANDLE = []


def add_draw_handler() -> None:
    import bpy

    if not _HANDLE:
        _HANDLE.append(bpy.types.SpaceImageEditor.draw_handler_add(draw_overlay, (), "WINDOW", "POST_PIXEL"))


def remove_draw_handler() -> None:
    import bpy

    while _HANDLE:
        bpy.types.SpaceImageEditor.draw_handler_remove(_HANDLE.pop(), "WINDOW")
