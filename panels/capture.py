"""The capture panels: status and import in the 3D viewport sidebar, photos in the Image Editor."""

from __future__ import annotations

from pathlib import Path

import bpy

from ..blender_render import images as photos
from ..operators import status
from .common import ViewPanel

#: Cameras listed with a "look through" button before the list is cut short.
MAX_CAMERAS_LISTED = 16


def _yes_no(layout, label: str, value: bool, missing: str = "missing") -> None:
    row = layout.split(factor=0.5)
    row.label(text=label)
    row.label(text="yes" if value else missing, icon="CHECKMARK" if value else "X")


def short_path(path: str, parts: int = 2) -> str:
    """The last `parts` components of a path ("…/captures/tiny"), for a label of the sidebar's width."""
    pieces = Path(path).parts
    return str(Path(*pieces[-parts:])) if len(pieces) <= parts else "…/" + "/".join(pieces[-parts:])


class FACELIGHT_PT_capture(ViewPanel, bpy.types.Panel):
    bl_idname = "FACELIGHT_PT_capture"
    bl_label = "Capture"

    def draw(self, context):
        layout = self.layout
        props = context.scene.facelight
        layout.operator("facelight.import_capture", icon="IMPORT",
                        text="Import Capture" if not props.capture_path else "Import Another")
        if not props.capture_path:
            layout.label(text=props.status, icon="INFO")
            return

        box = layout.box()
        box.label(text=props.capture_name, icon="OUTLINER_COLLECTION")
        box.label(text=short_path(props.capture_path), icon="FILE_FOLDER")
        box.label(text=f"{props.status} in {props.import_seconds:.2f} s", icon="BLANK1")

        col = layout.column(align=True)
        col.label(text=f"Cameras: {props.n_cameras} ({props.n_polarized} X-pol)", icon="CAMERA_DATA")
        col.label(text=f"LED bars: {props.n_bars}", icon="LIGHT_AREA")
        col.label(text=f"Frames: {props.n_frames} ({props.n_photos} photos)", icon="IMAGE_DATA")
        col.label(text=f"Mirror photos: {props.n_mirror_photos}", icon="SHADING_RENDERED")
        col.label(text=f"Mesh: {props.n_vertices} vertices", icon="MESH_DATA")

        files = status.capture_files(props.capture_path)  # the disk, now (not the flags of the import)
        col = layout.column(align=True)
        if files.annotations_named:
            _yes_no(col, "Annotations", files.has_annotations)
        else:
            _yes_no(col, "Annotations", False, "not named")
        _yes_no(col, "Lights", files.has_lights, "not yet")
        _yes_no(col, "Maps", files.has_maps, "not yet")
        layout.operator("facelight.refresh_status", icon="FILE_REFRESH", text="Refresh Status")

        root = props.collection
        cams = next((c for c in root.children if c.name.split(".")[0] == "Cameras"), None) if root else None
        if cams is not None and cams.objects:
            sub = layout.box()
            sub.label(text="Look through", icon="VIEW_CAMERA")
            grid = sub.grid_flow(row_major=True, columns=2, even_columns=True, align=True)
            active = context.scene.camera
            for obj in list(cams.objects)[:MAX_CAMERAS_LISTED]:
                text = obj.name + ("  (X-pol)" if obj.get("facelight_cross_polarized") else "")
                op = grid.operator("facelight.view_camera", text=text, depress=obj == active,
                                   icon="OUTLINER_OB_CAMERA")
                op.camera = obj.name
            if len(cams.objects) > MAX_CAMERAS_LISTED:
                sub.label(text=f"... {len(cams.objects) - MAX_CAMERAS_LISTED} more in the Outliner")


class FACELIGHT_PT_photos(bpy.types.Panel):
    bl_idname = "FACELIGHT_PT_photos"
    bl_label = "Capture Photos"
    bl_space_type = "IMAGE_EDITOR"
    bl_region_type = "UI"
    bl_category = "FaceLight"

    def draw(self, context):
        layout = self.layout
        props = context.scene.facelight
        if not props.capture_path:
            layout.label(text="No capture imported", icon="INFO")
            layout.operator("facelight.import_capture", icon="IMPORT")
            return
        layout.label(text=props.capture_name, icon="OUTLINER_COLLECTION")
        col = layout.column(align=True)
        col.prop(props, "photo_camera")
        col.prop(props, "photo_frame")
        shown = getattr(context.space_data, "image", None)
        listed = [img for img in photos.capture_photos(props.capture_path)
                  if img[photos.PROP_CAMERA] == props.photo_camera]
        box = layout.box()
        box.label(text=f"Photos of {props.photo_camera}")
        for img in listed:
            frame = img[photos.PROP_FRAME]
            op = box.operator("facelight.show_photo", depress=img == shown, icon="IMAGE_DATA",
                              text="Mirror sphere" if frame == photos.MIRROR_FRAME else frame)
            op.camera, op.frame = img[photos.PROP_CAMERA], frame
        if shown is not None and shown.get(photos.PROP_CAPTURE) == props.capture_path:
            w, h = shown.size
            col = layout.column(align=True)
            col.label(text=f"{shown.name}: {w} x {h}", icon="IMAGE_DATA")
            col.label(text=shown[photos.PROP_RELPATH], icon="BLANK1")


classes = (FACELIGHT_PT_capture, FACELIGHT_PT_photos)
