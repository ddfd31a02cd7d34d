"""What the panels of the 3D viewport's FaceLight tab share: where they are, and the rows of an
operator that runs a job in the background (`operators.worker`)."""

from __future__ import annotations


class ViewPanel:
    """Mixin for a bpy.types.Panel in the 3D viewport sidebar's FaceLight tab."""

    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "FaceLight"


def draw_job(box, state, jobs, operator: str, icon: str, kept: str, cancel_operator: str | None = None,
             stopping: str | None = None) -> None:
    """While the operator's job runs: its progress bar and how to cancel it (Esc, and the
    `cancel_operator` button if any); else the button that starts it and the last run's outcome, or
    `stopping` while a cancelled run is still stopping (if given). `kept`: what a cancel keeps."""
    if jobs.active is not None and state.running:
        box.progress(factor=state.progress, type="BAR", text=state.progress_text or "running")
        text = f"Esc cancels (earlier {kept} are kept)"
        if cancel_operator:
            row = box.row()
            row.label(text=text, icon="CANCEL")
            row.operator(cancel_operator, text="", icon="X")
        else:
            box.label(text=text, icon="CANCEL")
        return
    box.operator(operator, icon=icon)
    if stopping and jobs.stopping:
        box.label(text=stopping, icon="SORTTIME")
    elif state.progress_text:
        box.label(text=state.progress_text, icon="INFO")
