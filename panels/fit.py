"""The "Appearance" panel in the 3D viewport's FaceLight tab: the fit's model, resolution, inputs and
output, the Fit button (progress while it runs), the fitted result (errors and per-stage times from
fit.json), the held-out error of the last fit of each model, and Load Maps for any existing maps
folder."""

from __future__ import annotations

from pathlib import Path

import bpy

from ..operators import compare as compare_ops
from ..operators import report as report_ops
from ..operators import status
from ..operators.fit import JOBS, lights_file, maps_folder, model_refusal, output_folder, why_not_fit
from ..operators.progress import stage_label
from ..operators.props import MODELS
from .common import ViewPanel, draw_job, wrap, wrapped

MODEL_NAMES = {value: name for value, name, _ in MODELS}
#: Share of the result box's rows the label takes (the value, e.g. "0.4483 ± 0.00041", the rest).
RESULT_SPLIT = 0.44


def _error(value: float) -> str:
    return f"{value:.4f}" if value >= 0 else "-"


def result_rows(state) -> list[tuple[str, str]]:
    """(label, value) rows of the result box, from fit.json (what the panel shows)."""
    rows = []
    if state.fitted_model:
        rows.append(("Fitted", f"{MODEL_NAMES.get(state.fitted_model, state.fitted_model)} "
                               f"{state.fitted_resolution}²"))
    if state.fitted_roughness:  # "0.4483 +- 0.00041 (estimated)" -> "0.4483 ± 0.00041", "0.45 (fixed)" -> "0.45 fixed"
        text = state.fitted_roughness.replace(" +- ", " ± ").replace(" (estimated)", "").replace(" (fixed)", " fixed")
        rows.append(("Roughness", text))
    if state.error_label:
        label = "Error, fitted" if state.error_label.startswith("relative RMSE") else state.error_label.capitalize()
        rows.append((label, f"{state.final_error:.4f}" if state.final_error >= 1e-3 else f"{state.final_error:.3g}"))
    if state.holdout_error >= 0:
        rows.append(("Error, held out", _error(state.holdout_error)))
    if state.peak_memory_mb:
        rows.append(("Peak memory", f"{state.peak_memory_mb:.0f} MB"))
    return rows


def model_rows(state) -> list[tuple[str, str]]:
    """(model and size, held-out error) of the last fit of each model (fit.json holdout_rel_rmse;
    "-" when that fit held no frame out)."""
    return [(f"{MODEL_NAMES.get(r.name, r.name)} {r.resolution}²", _error(r.holdout_error)) for r in state.records]


def compare_rows(state) -> list[tuple[str, str]]:
    """(label, value) rows of the last comparison (compare.json's relative errors)."""
    return [("Compared", f"{state.compared_frame}/{state.camera}"),
            ("RMSE", f"{100 * state.rmse_rel:.1f} %"), ("Bias", f"{100 * state.bias_rel:+.1f} %")]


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
        grid = col.grid_flow(row_major=True, columns=2, even_columns=True, align=True)
        for value, name, _ in MODELS:  # a model the core refuses is drawn greyed out
            sub = grid.row(align=True)
            sub.enabled = not model_refusal(value)
            sub.prop_enum(state, "model", value, text=name)
        why = model_refusal(state.model)
        if why:
            wrapped(col, f"'{state.model}' is not available: {why}", icon="ERROR", alert=True)
        col = box.column(align=True)
        col.prop(state, "resolution", text="Texels")
        if state.model in ("baseline", "positional"):  # the separation model's Fresnel curve
            col.prop(state, "separation_fresnel")
        if state.model == "full":  # the indirect light's rays and where they are shot
            col.prop(state, "indirect_rays")
            col.prop(state, "indirect_threshold")
        col.prop(state, "sss")
        col.prop(state, "estimate_roughness")
        if not state.estimate_roughness:
            col.prop(state, "roughness")
        col.prop(state, "apply_material")
        col = box.column(align=True)
        col.prop(state, "holdout", text="Hold Out")
        if not state.holdout:
            wrapped(col, "none: frames " + ", ".join(status.frame_names(capture)), icon="BLANK1", scale=0.7)
        col = box.column(align=True)
        col.prop(state, "lights_path", text="Lights")
        lights = lights_file(state, capture)
        if not state.lights_path:
            col.label(text=f"{lights.name} (capture)" + ("" if lights.is_file() else ": missing"),
                      icon="CHECKMARK" if lights.is_file() else "ERROR")
        col.prop(state, "out_dir", text="Output")
        if not state.out_dir:
            col.label(text=f"{output_folder(state, capture).name}/ (capture)", icon="FILE_FOLDER")

        draw_job(box, state, JOBS, "facelight.fit_appearance", "SHADING_TEXTURE", "maps",
                 cancel_operator="facelight.cancel_fit", stopping="Stopping the cancelled fit ...",
                 why=why_not_fit(scene))

        self.draw_result(layout, state)
        self.draw_models(layout, state)
        self.draw_load(layout, state, capture)
        self.draw_compare(layout, context)
        self.draw_report(layout, context)

    @staticmethod
    def draw_compare(layout, context):
        """Render Comparison: the active camera, the frame and samples, the button (progress while it
        runs) and the last comparison's error."""
        scene = context.scene
        state = scene.facelight_compare
        box = layout.box()
        box.label(text="Comparison (Cycles)", icon="RENDER_STILL")
        col = box.column(align=True)
        camera = compare_ops.active_camera(scene)
        col.label(text=f"Camera: {camera}" if camera else "Camera: none active", icon="CAMERA_DATA")
        col.prop(state, "frame")
        col.prop(state, "samples")
        draw_job(box, state, compare_ops.JOBS, "facelight.render_comparison", "RENDER_RESULT", "renders",
                 stopping="Stopping the cancelled comparison ...", why=compare_ops.why_not_compare(context))
        if state.rmse_rel >= 0 and not state.running:
            for label, value in compare_rows(state):
                row = box.split(factor=RESULT_SPLIT)
                row.label(text=label)
                row.label(text=value)

    @staticmethod
    def draw_report(layout, context):
        """Write Report (progress while it runs), where it goes, Open Report."""
        state = context.scene.facelight_report
        capture = context.scene.facelight.capture_path
        box = layout.box()
        box.label(text="Report", icon="TEXT")
        box.prop(state, "open_browser")
        draw_job(box, state, report_ops.JOBS, "facelight.write_report", "URL", "report",
                 why=report_ops.why_not_report(context))
        if not state.running:
            folder = report_ops.report_folder(capture)
            has = (folder / "index.html").is_file()
            box.label(text=f"{folder.name}/index.html (capture)" + ("" if has else ": none yet"),
                      icon="CHECKMARK" if has else "BLANK1")
            box.operator("facelight.open_report", icon="WORLD")

    @staticmethod
    def draw_result(layout, state):
        if not (len(state.stages) or state.fitted_model or state.loaded_maps):
            return
        box = layout.box()
        col = box.column(align=True)
        for label, value in result_rows(state):
            row = col.split(factor=RESULT_SPLIT)
            row.label(text=label)
            row.label(text=value)
        if len(state.stages):
            box.label(text=f"Stage times ({state.total_seconds:.1f} s)", icon="TIME")
            col = box.column(align=True)
            for st in state.stages:
                row = col.split(factor=0.65)
                if st.depth:
                    row.scale_y = 0.8
                row.label(text=("   " * st.depth) + stage_label(st.name))
                row.label(text=f"{st.seconds:.2f} s")
        col = box.column(align=True)
        col.scale_y = 0.8
        if state.material_summary:
            for i, line in enumerate(l for text in state.material_summary.split("\n") for l in wrap(text)):
                col.label(text=line, icon="MATERIAL" if i == 0 else "BLANK1")
            col.label(text=f"from {Path(state.loaded_maps).name}/", icon="FILE_FOLDER")
        else:
            col.label(text="Material: not loaded (Load Maps)", icon="MATERIAL")

    @staticmethod
    def draw_models(layout, state):
        rows = model_rows(state)
        if not rows:
            return
        box = layout.box()
        box.label(text="Held-out error per model", icon="SORTSIZE")
        col = box.column(align=True)
        for label, value in rows:
            row = col.split(factor=0.6)
            row.label(text=label)
            row.label(text=value)
        if any(v == "-" for _, v in rows):
            wrapped(box, "-: no frame held out (Hold Out)", scale=0.7)

    @staticmethod
    def draw_load(layout, state, capture):
        box = layout.box()
        col = box.column(align=True)
        col.prop(state, "maps_dir", text="Maps")
        folder = maps_folder(state, capture) if (capture or state.maps_dir) else None
        if capture and not state.maps_dir:
            has = (folder / "diffuse.exr").is_file()
            col.label(text=f"{folder.name}/ (capture)" + ("" if has else ": none yet"),
                      icon="CHECKMARK" if has else "BLANK1")
            gt = Path(capture) / "gt"
            if (gt / "diffuse.exr").is_file():
                op = box.operator("facelight.load_maps", text="Load Ground Truth", icon="IMPORT")
                op.directory = str(gt)
        row = box.row()
        row.enabled = folder is None or status.why_no_maps(folder) is None  # the tooltip says why not
        row.operator("facelight.load_maps", icon="IMPORT")


classes = (FACELIGHT_PT_fit,)
