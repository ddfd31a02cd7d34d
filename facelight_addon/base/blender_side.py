"""Lazy access to the Blender-side modules (blender_render.*) from the core: only commands that
render need bpy, and the core itself never imports it."""

from __future__ import annotations

import importlib

from .errors import FaceLightError


def import_blender_side(module: str, what: str = "this command"):
    """Import `module` (e.g. "blender_render.synth_render") beside the core package: top-level
    when the core is (the repository: CLI, tests), else inside the extension's package."""
    core = __package__.rpartition(".")[0]  # this module's package is <core>.base
    parent = core.rpartition(".")[0]  # "" when facelight_addon is top-level
    name = f"{parent}.{module}" if parent else module
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as err:
        if err.name in ("bpy", "mathutils"):
            raise FaceLightError(f"{what} renders with Cycles and needs Blender: run it with the bpy module "
                                 "installed (make venv) or inside `blender --background`") from None
        raise
