"""What the panels of the 3D viewport's FaceLight tab share: where they are, text that fits the
sidebar, and the rows of an operator that runs a job in the background (`operators.worker`)."""

from __future__ import annotations

#: Blender's default sidebar width (UI_SIDEBAR_PANEL_WIDTH, pixels at UI scale 1). Panels are laid
#: out to read in full at this width.
SIDEBAR_PX = 220
#: Characters of the UI font per wrapped line at that width (about 5.5 px a character at 11 px,
#: inside a box, with an icon's room left).
WRAP_CHARS = 34


class ViewPanel:
    """Mixin for a bpy.types.Panel in the 3D viewport sidebar's FaceLight tab."""

    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "FaceLight"


def wrap(text: str, width: int = WRAP_CHARS) -> list[str]:
    """`text` in lines of at most `width` characters: the parts of a progress line (" · ") each on
    lines of their own, words kept whole."""
    out = []
    for part in text.split(" · "):
        lines, line = [], ""
        for word in part.split():
            if line and len(line) + 1 + len(word) > width:
                lines.append(line)
                line = word
            else:
                line = f"{line} {word}".strip()
        out += lines + ([line] if line else [])
    return out


def wrapped(layout, text: str, icon: str = "NONE", alert: bool = False, scale: float = 0.8) -> None:
    """`text` as wrapped labels (the icon on the first line, the others indented like it)."""
    col = layout.column(align=True)
    col.scale_y = scale
    col.alert = alert
    for i, line in enumerate(wrap(text)):
        col.label(text=line, icon=icon if i == 0 else ("BLANK1" if icon != "NONE" else "NONE"))


def draw_job(box, state, jobs, operator: str, icon: str, kept: str, cancel_operator: str | None = None,
             stopping: str | None = None, why: str | None = None) -> None:
    """While the operator's job runs: its progress bar (the percentage), what it is doing (wrapped)
    and how to cancel it (Esc, and the `cancel_operator` button if any); else the button that starts
    it, `why` it is greyed out (the reason its tooltip gives) and the last run's outcome, or
    `stopping` while a cancelled run is still stopping (if given). `kept`: what a cancel keeps."""
    if jobs.active is not None and state.running:
        box.progress(factor=state.progress, type="BAR", text=f"{100 * state.progress:.0f} %")
        wrapped(box, state.progress_text or "starting")
        text = f"Esc cancels, keeps the {kept}"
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
    elif why:
        wrapped(box, why, icon="INFO")
    elif state.progress_text:
        wrapped(box, state.progress_text, icon="INFO")
