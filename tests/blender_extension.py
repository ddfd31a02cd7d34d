"""The repository root loaded as the extension package inside the bpy module, for the Blender
tests: one loaded copy, shared by every test module (and by conftest's `ext` fixture, Blender
with the extension registered)."""

from __future__ import annotations

import importlib
import importlib.util
import sys
from pathlib import Path

import pytest

bpy = pytest.importorskip("bpy")

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "facelight_under_test"


def load_extension():
    """The repository root as a package, like Blender's bl_ext.<repo>.facelight."""
    if PACKAGE in sys.modules:
        return sys.modules[PACKAGE]
    spec = importlib.util.spec_from_file_location(PACKAGE, ROOT / "__init__.py",
                                                  submodule_search_locations=[str(ROOT)])
    mod = importlib.util.module_from_spec(spec)
    sys.modules[PACKAGE] = mod
    spec.loader.exec_module(mod)
    return mod


def submodule(name: str):
    """A module of the loaded extension, e.g. "blender_render.lights_scene"."""
    load_extension()
    return importlib.import_module(f"{PACKAGE}.{name}")
