"""The lights panels: "Lights" in the 3D viewport's FaceLight tab (annotations, reconstruction,
per-bar residuals with outliers flagged, per-stage times) and "Annotate Corners" in the Image
Editor's FaceLight tab (the annotation tool, the bar to click, the quads of the photo shown).
The Image Editor overlay's draw handler lives as long as these panels are registered."""

from __future__ import annotations

import bpy

from ..blender_render import annotation_overlay as overlay
from ..blender_render import images as photos
from ..operators.lights import JOBS, capture_info
from .common import ViewPanel, draw_job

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


def draw_annotation_files(layout, state) -> None:
    complete, partial, cams = _annotation_counts(state)
    box = layout.box()
    col = box.column(align=True)
    col.label(text=f"Annotations {state.annotations_source}", icon="MOD_MESHDEFORM")
    col.label(text=f"{complete} quads, {cams} photos" + (f", {partial} incomplete" if partial else ""),
              icon="ERROR" if state.dirty else "CHECKMARK")
    if state.dirty:
        col.label(text="Unsaved changes", icon="BLANK1")
    row = box.row(align=True)
    row.operator("facelight.detect_corners", icon="VIEWZOOM", text="Detect")
    row.operator("facelight.load_annotations", icon="FILE_FOLDER", text="Load")
    row.operator("facelight.save_annotations", icon="FILE_TICK", text="Save")


def draw_reconstruct(layout, state) -> None:
    box = layout.box()
    col = box.column(align=True)
    col.prop(state, "use_outline")
    col.prop(state, "use_faces")
    col.prop(state, "point_lights")
    draw_job(box, state, JOBS, "facelight.reconstruct_lights", "LIGHT_AREA", "lights")
    box.operator("facelight.load_lights", icon="IMPORT", text="Load lights.json")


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
        draw_annotation_files(layout, state)
        draw_reconstruct(layout, state)
        if not len(state.bars):
            return
        if state.summary:
            col = layout.column(align=True)
            col.scale_y = 0.8
            col.label(text=state.summary[:120])
        flagged = sum(1 for b in state.bars if b.outlier)
        box = layout.box()
        box.label(text=f"{len(state.bars)} bars, median residual {state.median_residual:.3f} px"
                       + (f", {flagged} flagged" if flagged else ""), icon="LIGHT_AREA")
        col = box.column(align=True)
        for b in list(state.bars)[:MAX_BARS_LISTED]:
            row = col.row(align=True)
            row.alert = b.outlier
            row.label(text=b.name, icon="ERROR" if b.outlier else "LIGHT_AREA")
            row.label(text=f"{b.residual_px:.3f} px")
            if b.outlier:
                sub = col.row()
                sub.scale_y = 0.7
                sub.label(text="   " + b.reason[:90])
        if len(state.bars) > MAX_BARS_LISTED:
            col.label(text=f"... {len(state.bars) - MAX_BARS_LISTED} more")
        if len(state.timings):
            box = layout.box()
            total = sum(t.seconds for t in state.timings)
            box.label(text=f"Stage times ({total:.1f} s)", icon="TIME")
            col = box.column(align=True)
            for t in state.timings:
                row = col.row()
                row.label(text=t.name)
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
            layout.label(text="Show a mirror-sphere photo to annotate", icon="INFO")
        col = layout.column(align=True)
        col.prop(state, "active_bar")
        col.operator("facelight.annotate_corners", icon="RESTRICT_SELECT_OFF")
        row = layout.row(align=True)
        row.prop(state, "snap", toggle=True)
        row.prop(state, "snap_radius", text="Radius")
        row = layout.row(align=True)
        row.prop(state, "show_overlay", toggle=True, text="Quads")
        row.prop(state, "show_reprojection", toggle=True, text="Reconstruction")
        if mirror:
            bars = capture_info(props.capture_path)["bars"]
            quads = {q.bar: overlay.quad_corners(q) for q in state.quads if q.camera == cam}
            done = sum(1 for c in quads.values() if all(p is not None for p in c))
            box = layout.box()
            box.label(text=f"{cam}: {done} of {len(bars)} bars annotated", icon="IMAGE_DATA")
            result = next((b for b in state.bars if b.name == state.active_bar), None)
            if result is not None:
                row = box.row()
                row.alert = result.outlier
                row.label(text=f"{result.name} reconstructed: residual {result.residual_px:.3f} px",
                          icon="ERROR" if result.outlier else "LIGHT_AREA")
            grid = box.grid_flow(row_major=True, columns=3, even_columns=True, align=True)
            for bar in bars[:MAX_BARS_LISTED]:
                c = quads.get(bar)
                n = sum(p is not None for p in c) if c else 0
                icon = "CHECKMARK" if n == 4 else ("DOT" if n else "BLANK1")
                grid.label(text=bar if n in (0, 4) else f"{bar} {n}/4", icon=icon)
        draw_annotation_files(layout, state)
        draw_reconstruct(layout, state)


classes = (FACELIGHT_PT_lights, FACELIGHT_PT_annotate)
