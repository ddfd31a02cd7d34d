"""The corner-annotation overlay of the Image Editor, and the annotation tool's state.

Three parts, stated once here:

1. **Coordinates.** The Image Editor's `region.view2d` works in normalized image coordinates:
   (0, 0) is the bottom-left corner of the image, (1, 1) its top-right corner. Annotations use
   OpenCV pixels (design.md): pixel centres at integers, u right, v down, so the image spans
   u, v in [-0.5, W - 0.5] x [-0.5, H - 0.5]. Hence

       u = x W - 0.5          v = (1 - y) H - 0.5
       x = (u + 0.5) / W      y = 1 - (v + 0.5) / H

   (`view_to_pixel`, `pixel_to_view`; `region_to_pixel`, `pixel_to_region` go through view2d,
   using only `region_to_view`, which is sub-pixel: `view_to_region` rounds to whole pixels).
2. **State** (`scene.facelight_lights.quads`, operators/props.py): one item per (camera, bar)
   whose `data` is JSON of 4 entries, each `[u, v]` (float64, exact) or null for a corner not
   placed yet; the helpers here read and write it, and turn it into the annotations document and
   back. A click is snapped to the reflection's corner by the core
   (`facelight_addon.lights.corner_snap.snap_corner`, numpy and scipy: imported on first use).
3. **Drawing** (`draw_overlay`, a `SpaceImageEditor` POST_PIXEL handler): on a capture's
   mirror-sphere photo, every annotated quad of that camera with its bar name and corner indices,
   the sphere circle, and after a reconstruction the reprojected rectangles (the reflections of
   the fitted bars, `lights.preview.reprojected_outline`) in another colour (the paper's
   Fig. 2). Labels avoid each other and the corner markers (`place_labels`): the active bar's name
   first, then the other bars' names, then corner indices, each at the first free spot around its
   point; one that finds none is left out (a small photo shows fewer corner indices, never a pile
   of text).
"""

from __future__ import annotations

import json

import numpy as np

from .core import module

ANNOTATIONS_VERSION = module("io.capture").ANNOTATIONS_VERSION
#: Corners per bar (annotation order: lights.CORNER_SIGNS).
N_CORNERS = 4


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


# --- 2. state <-> annotations document ----------------------------------------------------------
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
