"""The corner-annotation tool of the Image Editor (`facelight.annotate_corners`, modal).

On a capture camera's mirror-sphere photo: click to place the next corner of the bar picked in
the panel (corner indices 0..3 in the annotation order; the bar advances to the next one once its
4 corners are placed), snapped to the sub-pixel corner of the bright reflection nearest the click
(the core's `lights.corner_snap`; Shift: no snapping); drag a corner to move it (snapped on
release; while a bar's corners are being placed only its own corners are grabbed, since
neighbouring reflections can touch: Ctrl grabs any); right mouse during a drag puts the corner
back; X / Delete removes the corner nearest the mouse, Shift X / Shift Delete the whole quad;
Ctrl Z undoes the tool's own steps; Enter or Esc finishes (one Blender undo step for the whole
session). Middle mouse and the wheel still pan and zoom; clicks on the sidebar and header go to
them.

`AnnotationEditor` holds the logic without events (tested directly); the operator maps events
to it. The state is `scene.facelight_lights.quads` (operators/props.py).
"""

from __future__ import annotations

import bpy
import numpy as np

from ..blender_render import annotation_overlay as overlay
from ..blender_render import images as photos
from ..blender_render.core import module
from .lights import redraw_editors
from .status import capture_info

#: A press this close to a corner (screen pixels) grabs it instead of placing a new one.
PICK_PX = 9.0
#: X / Delete act on the nearest corner or quad within this distance (screen pixels).
REMOVE_PX = 25.0
#: Undo steps kept by the tool.
MAX_UNDO = 200


class AnnotationEditor:
    """Edits the quads of one camera in the annotation state; every change can be undone."""

    def __init__(self, state, camera: str, bars: list[str], lum: np.ndarray | None = None):
        self.state, self.camera, self.bars, self.lum = state, camera, list(bars), lum
        self.undo_stack: list = []
        self.drag = None  # (bar, corner index) being dragged
        self.changes = 0

    # -- state snapshots (the tool's own undo) --
    def _snapshot(self):
        return [(q.camera, q.bar, q.data, q.source) for q in self.state.quads]

    def push(self) -> None:
        self.undo_stack.append(self._snapshot())
        del self.undo_stack[:-MAX_UNDO]

    def undo(self) -> bool:
        if not self.undo_stack:
            return False
        snap = self.undo_stack.pop()
        self.state.quads.clear()
        for cam, bar, data, source in snap:
            q = self.state.quads.add()
            q.camera, q.bar, q.data, q.source = cam, bar, data, source
        self.drag = None
        self.changes += 1
        self.state.dirty = True
        return True

    # -- queries --
    def corners(self, bar: str) -> list:
        item = overlay.find_quad(self.state.quads, self.camera, bar)
        return overlay.quad_corners(item) if item else [None] * overlay.N_CORNERS

    def complete(self, bar: str) -> bool:
        return all(c is not None for c in self.corners(bar))

    def nearest_corner(self, u: float, v: float, max_px: float, bar: str | None = None):
        """(bar, corner index, distance) of the placed corner nearest (u, v) within max_px (of
        `bar` only, if given)."""
        best = None
        for q in self.state.quads:
            if q.camera != self.camera or (bar is not None and q.bar != bar):
                continue
            for k, c in enumerate(overlay.quad_corners(q)):
                if c is None:
                    continue
                d = float(np.hypot(c[0] - u, c[1] - v))
                if d <= max_px and (best is None or d < best[2]):
                    best = (q.bar, k, d)
        return best

    def next_bar(self, after: str | None = None) -> str | None:
        """The first bar (in capture order, starting after `after`) without 4 corners here."""
        order = self.bars
        if after in order:
            i = order.index(after)
            order = order[i + 1:] + order[:i + 1]
        return next((b for b in order if not self.complete(b)), None)

    # -- edits --
    def snap(self, u: float, v: float, radius: int = 7) -> tuple[float, float]:
        if self.lum is None:
            return u, v
        s = module("lights.corner_snap").snap_corner(self.lum, u, v, radius=radius)
        return s if s is not None else (u, v)

    def place(self, bar: str, u: float, v: float, snap: bool = True, radius: int = 7):
        """Place the first missing corner of `bar`; returns (bar, index, (u, v)) or None if the
        bar already has 4 corners."""
        corners = self.corners(bar)
        if all(c is not None for c in corners):
            return None
        k = corners.index(None)
        pos = self.snap(u, v, radius) if snap else (u, v)
        self.push()
        item = overlay.ensure_quad(self.state.quads, self.camera, bar)
        corners[k] = [float(pos[0]), float(pos[1])]
        overlay.set_quad_corners(item, corners)
        item.source = "clicked"
        self.changes += 1
        self.state.dirty = True
        return bar, k, pos

    def begin_drag(self, bar: str, k: int) -> None:
        self.push()
        self.drag = (bar, k)

    def move_drag(self, u: float, v: float) -> None:
        if self.drag is None:
            return
        bar, k = self.drag
        item = overlay.find_quad(self.state.quads, self.camera, bar)
        if item is None:
            self.drag = None
            return
        corners = overlay.quad_corners(item)
        corners[k] = [float(u), float(v)]
        overlay.set_quad_corners(item, corners)
        item.source = "clicked"
        self.changes += 1
        self.state.dirty = True

    def end_drag(self, u: float, v: float, snap: bool = True, radius: int = 7) -> None:
        if self.drag is None:
            return
        pos = self.snap(u, v, radius) if snap else (u, v)
        self.move_drag(*pos)
        self.drag = None

    def remove_nearest(self, u: float, v: float, max_px: float, whole_quad: bool = False):
        """Remove the corner nearest (u, v) (or its whole quad); returns (bar, index) or None."""
        hit = self.nearest_corner(u, v, max_px)
        if hit is None:
            return None
        bar, k, _ = hit
        self.push()
        item = overlay.find_quad(self.state.quads, self.camera, bar)
        corners = overlay.quad_corners(item)
        corners[k] = None
        if whole_quad or all(c is None for c in corners):
            overlay.remove_quad(self.state.quads, self.camera, bar)
        else:
            overlay.set_quad_corners(item, corners)
        self.changes += 1
        self.state.dirty = True
        return bar, (None if whole_quad else k)


def _window_region(area):
    return next((r for r in area.regions if r.type == "WINDOW"), None)


def _mirror_image(context):
    space = getattr(context, "space_data", None)
    if space is None or space.type != "IMAGE_EDITOR":
        return None
    img = space.image
    if img is None or img.get(photos.PROP_FRAME) != photos.MIRROR_FRAME:
        return None
    if img.get(photos.PROP_CAPTURE) != context.scene.facelight.capture_path:
        return None
    return img


class FACELIGHT_OT_annotate_corners(bpy.types.Operator):
    """Click the 4 corners of each LED bar's reflection on the mirror-sphere photo shown
    (snapped to the reflection's corner); drag to move, X removes, Ctrl Z undoes, Enter finishes"""

    bl_idname = "facelight.annotate_corners"
    bl_label = "Annotate Corners"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        if context.scene is None or not context.scene.facelight.capture_path:
            cls.poll_message_set("Import a capture first")
            return False
        if _mirror_image(context) is None:
            cls.poll_message_set("Show a mirror-sphere photo of the capture in this Image Editor")
            return False
        return True

    # -- binding to the photo shown --
    def _bind(self, context) -> bool:
        img = _mirror_image(context)
        if img is None:
            return False
        if getattr(self, "img", None) is not None and img == self.img:
            return True
        self.img = img
        self.W, self.H = img.size
        lum = module("lights.corner_snap").luminance(photos.image_pixels(img)[..., :3])  # scipy: on first use
        bars = capture_info(context.scene.facelight.capture_path)["bars"]
        state = context.scene.facelight_lights
        if getattr(self, "editor", None) is None:
            self.editor = AnnotationEditor(state, img[photos.PROP_CAMERA], bars, lum)
        else:  # keep the undo stack across photos: it holds the whole state
            self.editor.camera, self.editor.bars, self.editor.lum = img[photos.PROP_CAMERA], bars, lum
            self.editor.drag = None
        overlay.HIGHLIGHT.clear()
        overlay.HIGHLIGHT["camera"] = self.editor.camera
        return True

    def invoke(self, context, event):
        if context.area is None or context.area.type != "IMAGE_EDITOR":
            self.report({"ERROR"}, "Run the annotation tool from an Image Editor")
            return {"CANCELLED"}
        self.area = context.area
        self.region = _window_region(context.area)
        self.img = None
        self.editor = None
        if self.region is None or not self._bind(context):
            self.report({"ERROR"}, "Show a mirror-sphere photo of the capture first")
            return {"CANCELLED"}
        state = context.scene.facelight_lights
        if state.active_bar in ("", "NONE") or self.editor.complete(state.active_bar):
            nxt = self.editor.next_bar(state.active_bar if state.active_bar != "NONE" else None)
            if nxt:
                state.active_bar = nxt
        overlay.add_draw_handler()
        context.window_manager.modal_handler_add(self)
        self._header(context)
        return {"RUNNING_MODAL"}

    # -- helpers --
    def _mouse(self, event):
        """(region x, y, inside the image region and not over a sidebar/header)."""
        r = self.region
        x, y = event.mouse_x - r.x, event.mouse_y - r.y
        inside = 0 <= x < r.width and 0 <= y < r.height
        for other in self.area.regions:
            if other.type != "WINDOW" and other.width > 1 and other.height > 1:
                if other.x <= event.mouse_x < other.x + other.width and other.y <= event.mouse_y < other.y + other.height:
                    inside = False
        return x, y, inside

    def _pixel(self, x, y):
        return overlay.region_to_pixel(self.region.view2d, x, y, self.W, self.H)

    def _px_per_screen(self):
        """Image pixels per screen pixel at the current zoom."""
        u0, v0 = self._pixel(0.0, 0.0)
        u1, v1 = self._pixel(100.0, 0.0)
        return max(abs(u1 - u0) / 100.0, 1e-6)

    def _header(self, context, note: str = ""):
        state = context.scene.facelight_lights
        bar = state.active_bar if state.active_bar != "NONE" else "-"
        corners = self.editor.corners(bar) if bar != "-" else []
        nxt = corners.index(None) if None in corners else None
        where = f"{self.editor.camera}: bar {bar}, " + (f"corner {nxt} next" if nxt is not None else "complete")
        text = (f"FaceLight annotate {where}{'  | ' + note if note else ''}  |  click: place (Shift: no snap)  "
                "drag: move (Ctrl: any bar)  X/Del: remove corner, Shift X: quad  Ctrl Z: undo  Enter/Esc: finish")
        self.area.header_text_set(text)
        overlay.HIGHLIGHT["bar"] = None if bar == "-" else bar
        redraw_editors(context)

    def _finish(self, context):
        self.area.header_text_set(None)
        overlay.HIGHLIGHT.clear()
        redraw_editors(context)
        return {"FINISHED"} if self.editor.changes else {"CANCELLED"}

    # -- events --
    def modal(self, context, event):
        state = context.scene.facelight_lights
        if not self._bind(context):  # the photo was switched to something else
            self.report({"INFO"}, "Annotation finished: no mirror-sphere photo shown")
            return self._finish(context)
        ed = self.editor
        if event.type in {"RET", "NUMPAD_ENTER", "ESC"} and event.value == "PRESS":
            return self._finish(context)
        if event.type == "Z" and event.value == "PRESS" and (event.ctrl or event.oskey):
            self._header(context, "undone" if ed.undo() else "nothing to undo")
            return {"RUNNING_MODAL"}
        x, y, inside = self._mouse(event)
        u, v = self._pixel(x, y)
        scale = self._px_per_screen()
        radius = int(state.snap_radius)
        if event.type == "MOUSEMOVE":
            if ed.drag is not None:
                ed.move_drag(u, v)
                redraw_editors(context)
                return {"RUNNING_MODAL"}
            hit = ed.nearest_corner(u, v, PICK_PX * scale) if inside else None
            new = (hit[0], hit[1]) if hit else None
            if new != (overlay.HIGHLIGHT.get("hover_bar"), overlay.HIGHLIGHT.get("corner")):
                overlay.HIGHLIGHT["hover_bar"], overlay.HIGHLIGHT["corner"] = new if new else (None, None)
                redraw_editors(context)
            return {"PASS_THROUGH"}
        if event.type == "LEFTMOUSE":
            if event.value == "PRESS" and inside:
                bar = state.active_bar
                # a press near a corner grabs it; while a bar is being placed, only its own corners
                # (neighbouring bars' reflections can touch), or any with Ctrl
                only = bar if bar not in ("", "NONE") and not ed.complete(bar) and not event.ctrl else None
                hit = ed.nearest_corner(u, v, PICK_PX * scale, only)
                if hit is not None:
                    ed.begin_drag(hit[0], hit[1])
                    state.active_bar = hit[0]
                    return {"RUNNING_MODAL"}
                if bar in ("", "NONE"):
                    self.report({"WARNING"}, "Pick a bar in the panel first")
                    return {"RUNNING_MODAL"}
                if ed.complete(bar):
                    nxt = ed.next_bar(bar)
                    if nxt is None:
                        self._header(context, "every bar has 4 corners in this photo")
                        return {"RUNNING_MODAL"}
                    state.active_bar = bar = nxt
                placed = ed.place(bar, u, v, snap=state.snap and not event.shift, radius=radius)
                note = ""
                if placed is not None:
                    _, k, pos = placed
                    note = f"{bar} corner {k} at ({pos[0]:.2f}, {pos[1]:.2f})"
                    if ed.complete(bar):
                        nxt = ed.next_bar(bar)
                        if nxt is not None:
                            state.active_bar = nxt
                self._header(context, note)
                return {"RUNNING_MODAL"}
            if event.value == "RELEASE" and ed.drag is not None:
                bar, k = ed.drag
                ed.end_drag(u, v, snap=state.snap and not event.shift, radius=radius)
                c = ed.corners(bar)[k]
                self._header(context, f"{bar} corner {k} moved to ({c[0]:.2f}, {c[1]:.2f})")
                return {"RUNNING_MODAL"}
            return {"PASS_THROUGH"}
        if event.type in {"X", "DEL"} and event.value == "PRESS" and inside:
            gone = ed.remove_nearest(u, v, REMOVE_PX * scale, whole_quad=event.shift)
            if gone is None:
                self._header(context, "no corner near the mouse")
            else:
                self._header(context, f"removed {gone[0]}" + ("" if gone[1] is None else f" corner {gone[1]}"))
            return {"RUNNING_MODAL"}
        if event.type == "RIGHTMOUSE" and event.value == "PRESS" and ed.drag is not None:
            ed.undo()  # cancel the drag: back to where the corner was
            self._header(context, "move cancelled")
            return {"RUNNING_MODAL"}
        return {"PASS_THROUGH"}


class FACELIGHT_OT_remove_quad(bpy.types.Operator):
    """Remove one bar's corners from one camera's annotations"""

    bl_idname = "facelight.remove_quad"
    bl_label = "Remove Quad"
    bl_options = {"REGISTER", "UNDO"}

    camera: bpy.props.StringProperty(name="Camera")
    bar: bpy.props.StringProperty(name="Bar")

    def execute(self, context):
        state = context.scene.facelight_lights
        if not overlay.remove_quad(state.quads, self.camera, self.bar):
            self.report({"WARNING"}, f"No corners of {self.bar} in {self.camera}")
            return {"CANCELLED"}
        state.dirty = True
        redraw_editors(context)
        return {"FINISHED"}


classes = (FACELIGHT_OT_annotate_corners, FACELIGHT_OT_remove_quad)
