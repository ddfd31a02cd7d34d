"""The lights panels: "Lights" in the 3D viewport's FaceLight tab (annotations, reconstruction,
per-bar residuals with outliers flagged, per-stage times) and "Annotate Corners" in the Image
Editor's FaceLight tab (the annotation tool, the bar to click, the quads of the photo shown).
The Image Editor overlay's draw handler lives as long as these panels are registered."""

from __future__ import annotations

import bpy

from ..blender_render import annotation_overlay as overlay
from ..blender_render import images as photos
from ..operators import status
from ..operators.lights import JOBS
from ..operators.progress import stage_label
from ..operators.status import capture_info
from .common import ViewPanel, draw_job, wrapped

#: Bars listed one per row before the list is cut short.
MAX_BARS_LISTED = 40


def _annotation_counts(state) -> tuple[int, int, int]:
    complete, partial, cams = 0, 0, set()
    for q in state.quads:
        c = overlay.quad_corners(q)
        if all(p is not None for p in c):
            complete += 1
            cams.add(q.camera)
        elif any(p is not None for p in c):
            partial += 1
    return complete, partial, len(cams)


def annotation_summary(state, files) -> tuple[str, str, str]:
    """(counts, where they are from, icon) of the annotation state beside the capture's file: a
    check mark only for quads that are in the file as they are shown."""
    complete, partial, cams = _annotation_counts(state)
    if not (complete or partial):
        if files is not None and files.has_annotations:
            return "No quads loaded", f"{files.rel(files.annotations)}: not loaded", "ERROR"
        return "No quads yet", "Detect, or annotate a photo", "INFO"
    counts = f"{complete} quads, {cams} photos" + (f", {partial} partial" if partial else "")
    source = state.annotations_source.lstrip("- ")
    if state.dirty:
        return counts, "Unsaved changes", "ERROR"
    return counts, source, "CHECKMARK"


def draw_annotation_files(layout, state, files=None) -> None:
    counts, source, icon = annotation_summary(state, files)
    box = layout.box()
    col = box.column(align=True)
    col.label(text="Annotations", icon="MOD_MESHDEFORM")
    col.label(text=counts, icon=icon)
    col.label(text=source, icon="BLANK1")
    row = box.row(align=True)
    row.operator("facelight.detect_corners", icon="VIEWZOOM", text="Detect")
    row.operator("facelight.load_annotations", icon="FILE_FOLDER", text="Load")
    row.operator("facelight.save_annotations", icon="FILE_TICK", text="Save")


def draw_reconstruct(layout, state, context) -> None:
    box = layout.box()
    col = box.column(align=True)
    col.prop(state, "use_outline")
    col.prop(state, "use_faces")
    col.prop(state, "point_lights")
    draw_job(box, state, JOBS, "facelight.reconstruct_lights", "LIGHT_AREA", "lights",
             why=status.why_not_reconstruct(context))
    files = status.capture_files(context.scene.facelight.capture_path)
    row = box.row()
    row.enabled = files is not None and files.has_lights  # the tooltip says why not (its description)
    row.operator("facelight.load_lights", icon="IMPORT", text="Load lights.json")


class FACELIGHT_PT_lights(ViewPanel, bpy.types.Panel):
    bl_idname = "FACELIGHT_PT_lights"
    bl_label = "Lights"

    def draw(self, context):
        layout = self.layout
        scene = context.scene
        state = scene.facelight_lights
        if not scene.facelight.capture_path:
            layout.label(text="Import a capture first", icon="INFO")
            return
        files = status.capture_files(scene.facelight.capture_path)
        draw_annotation_files(layout, state, files)
        draw_reconstruct(layout, state, context)
        if not len(state.bars):
            return
        if state.summary:
            wrapped(layout, state.summary[:400])
        flagged = sum(1 for b in state.bars if b.outlier)
        box = layout.box()
        col = box.column(align=True)
        col.label(text=f"{len(state.bars)} bars" + (f", {flagged} flagged" if flagged else ""), icon="LIGHT_AREA")
        col.label(text=f"median residual {state.median_residual:.3f} px", icon="BLANK1")
        col = box.column(align=True)
        for b in list(state.bars)[:MAX_BARS_LISTED]:
            row = col.split(factor=0.55, align=True)
            row.alert = b.outlier
            row.label(text=b.name, icon="ERROR" if b.outlier else "LIGHT_AREA")
            row.label(text=f"{b.residual_px:.3f} px")
            if b.outlier:
                wrapped(col, b.reason[:200], icon="BLANK1", alert=True, scale=0.7)
        if len(state.bars) > MAX_BARS_LISTED:
            col.label(text=f"... {len(state.bars) - MAX_BARS_LISTED} more")
        if len(state.timings):
            box = layout.box()
            total = sum(t.seconds for t in state.timings)
            box.label(text=f"Stage times ({total:.1f} s)", icon="TIME")
            col = box.column(align=True)
            for t in state.timings:
                row = col.split(factor=0.65)
                row.label(text=stage_label(t.name))
                row.label(text=f"{t.seconds:.2f} s")


class FACELIGHT_PT_annotate(bpy.types.Panel):
    bl_idname = "FACELIGHT_PT_annotate"
    bl_label = "Annotate Corners"
    bl_space_type = "IMAGE_EDITOR"
    bl_region_type = "UI"
    bl_category = "FaceLight"

    @classmethod
    def register(cls):
        overlay.add_draw_handler()

    @classmethod
    def unregister(cls):
        overlay.remove_draw_handler()

    def draw(self, context):
        layout = self.layout
        scene = context.scene
        state = scene.facelight_lights
        props = scene.facelight
        if not props.capture_path:
            layout.label(text="Import a capture first", icon="INFO")
            return
        img = getattr(context.space_data, "image", None)
        cam = img.get(photos.PROP_CAMERA) if img is not None else None
        mirror = img is not None and img.get(photos.PROP_FRAME) == photos.MIRROR_FRAME
        if not mirror:
            wrapped(layout, "Show a mirror photo (Capture Photos) to annotate it", icon="INFO", scale=1.0)
        col = layout.column(align=True)
        col.prop(state, "active_bar")
        col.operator("facelight.annotate_corners", icon="RESTRICT_SELECT_OFF")
        row = layout.row(align=True)
        row.prop(state, "snap", toggle=True, text="Snap")
        row.prop(state, "snap_radius", text="Radius")
        row = layout.row(align=True)
        row.prop(state, "show_overlay", toggle=True, text="Quads")
        row.prop(state, "show_reprojection", toggle=True, text="Lights")
        if mirror:
            bars = capture_info(props.capture_path)["bars"]
            quads = {q.bar: overlay.quad_corners(q) for q in state.quads if q.camera == cam}
            done = sum(1 for c in quads.values() if all(p is not None for p in c))
            box = layout.box()
            box.label(text=f"{cam}: {done} of {len(bars)} bars", icon="IMAGE_DATA")
            result = next((b for b in state.bars if b.name == state.active_bar), None)
            if result is not None:
                row = box.row()
                row.alert = result.outlier
                row.label(text=f"{result.name}: residual {result.residual_px:.3f} px",
                          icon="ERROR" if result.outlier else "LIGHT_AREA")
            grid = box.grid_flow(row_major=True, columns=3, even_columns=True, align=True)
            for bar in bars[:MAX_BARS_LISTED]:
                c = quads.get(bar)
                n = sum(p is not None for p in c) if c else 0
                icon = "CHECKMARK" if n == 4 else ("DOT" if n else "BLANK1")
                grid.label(text=bar if n in (0, 4) else f"{bar} {n}/4", icon=icon)
        draw_annotation_files(layout, state, status.capture_files(props.capture_path))
        draw_reconstruct(layout, state, context)


classes = (FACELIGHT_PT_lights, FACELIGHT_PT_annotate)
