"""The "Appearance" panel in the 3D viewport's FaceLight tab: the fit's model, resolution, inputs and
output, the Fit button (progress while it runs), the fitted result (per-stage times from fit.json,
final error) and Load Maps for any existing maps folder."""

from __future__ import annotations

from pathlib import Path

import bpy

from ..operators.fit import JOBS, MODELS, lights_file, maps_folder, model_refusal, output_folder
from .common import ViewPanel, draw_job


def _wrap(text: str, width: int) -> list[str]:
    lines, line = [], ""
    for word in text.split():
        if line and len(line) + 1 + len(word) > width:
            lines.append(line)
            line = word
        else:
            line = f"{line} {word}".strip()
    return lines + ([line] if line else [])


class FACELIGHT_PT_fit(ViewPanel, bpy.types.Panel):
    bl_idname = "FACELIGHT_PT_fit"
    bl_label = "Appearance"

    def draw(self, context):
        layout = self.layout
        scene = context.scene
        state, capture = scene.facelight_fit, scene.facelight.capture_path
        if not capture:
            layout.label(text="Import a capture first", icon="INFO")
            self.draw_load(layout, state, capture)
            return

        box = layout.box()
        col = box.column(align=True)
        col.label(text="Model")
        row = col.row(align=True)
        for value, name, _ in MODELS:  # a model the core refuses is drawn greyed out
            sub = row.row(align=True)
            sub.enabled = not model_refusal(value)
            sub.prop_enum(state, "model", value, text=name)
        why = model_refusal(state.model)
        if why:
            sub = col.column(align=True)
            sub.alert = True
            sub.label(text=f"'{state.model}' is not available:", icon="ERROR")
            for chunk in _wrap(why, 48):
                sub.label(text=chunk, icon="BLANK1")
        col = box.column(align=True)
        col.prop(state, "resolution", text="Texels")
        if state.model in ("baseline", "positional"):  # the separation model's Fresnel curve
            col.prop(state, "separation_fresnel")
        col.prop(state, "sss")
        row = col.row(align=True)
        row.prop(state, "estimate_roughness")
        sub = row.row(align=True)
        sub.enabled = not state.estimate_roughness
        sub.prop(state, "roughness", text="")
        col.prop(state, "apply_material")
        col = box.column(align=True)
        col.prop(state, "lights_path", text="Lights")
        lights = lights_file(state, capture)
        if not state.lights_path:
            col.label(text=f"  {lights.name} of the capture" + ("" if lights.is_file() else " (missing)"),
                      icon="CHECKMARK" if lights.is_file() else "ERROR")
        col.prop(state, "out_dir", text="Output")
        if not state.out_dir:
            col.label(text=f"  {output_folder(state, capture).name}/ of the capture", icon="FILE_FOLDER")

        draw_job(box, state, JOBS, "facelight.fit_appearance", "SHADING_TEXTURE", "maps",
                 cancel_operator="facelight.cancel_fit", stopping="Stopping the cancelled fit ...")

        self.draw_result(layout, state)
        self.draw_load(layout, state, capture)

    @staticmethod
    def draw_result(layout, state):
        if not (len(state.stages) or state.fitted_model or state.loaded_maps):
            return
        box = layout.box()
        if state.fitted_model:
            box.label(text=f"Fitted: {state.fitted_model}, {state.fitted_resolution} x {state.fitted_resolution}",
                      icon="SHADING_TEXTURE")
        if state.fitted_roughness:
            row = box.split(factor=0.68)
            row.label(text="Roughness")
            row.label(text=state.fitted_roughness)
        if state.error_label:
            row = box.split(factor=0.68)
            row.label(text=state.error_label[0].upper() + state.error_label[1:])
            row.label(text=f"{state.final_error:.5g}")
        if state.holdout_error >= 0:
            row = box.split(factor=0.68)
            row.label(text="Relative RMSE (held out)")
            row.label(text=f"{state.holdout_error:.5g}")
        if state.peak_memory_mb:
            row = box.row()
            row.label(text="Peak memory")
            row.label(text=f"{state.peak_memory_mb:.0f} MB")
        if len(state.stages):
            box.label(text=f"Stage times ({state.total_seconds:.1f} s)", icon="TIME")
            col = box.column(align=True)
            for st in state.stages:
                row = col.row()
                if st.depth:
                    row.scale_y = 0.8
                row.label(text=("    " * st.depth) + st.name)
                row.label(text=f"{st.seconds:.2f} s")
        if state.material_summary:
            col = box.column(align=True)
            col.scale_y = 0.8
            for i, line in enumerate(state.material_summary.split("\n")):
                col.label(text=line[:110], icon="MATERIAL" if i == 0 else "BLANK1")
            col.label(text=f"from {state.loaded_maps}"[-110:], icon="FILE_FOLDER")

    @staticmethod
    def draw_load(layout, state, capture):
        box = layout.box()
        col = box.column(align=True)
        col.prop(state, "maps_dir", text="Maps")
        if capture and not state.maps_dir:
            folder = maps_folder(state, capture)
            has = (folder / "diffuse.exr").is_file()
            col.label(text=f"  {folder.name}/ of the capture" + ("" if has else " (none yet)"),
                      icon="CHECKMARK" if has else "BLANK1")
            gt = Path(capture) / "gt"
            if (gt / "diffuse.exr").is_file():
                op = box.operator("facelight.load_maps", text="Load Ground Truth (gt/)", icon="IMPORT")
                op.directory = str(gt)
        box.operator("facelight.load_maps", icon="IMPORT")


classes = (FACELIGHT_PT_fit,)
