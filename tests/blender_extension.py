"""The repository root loaded as the extension package inside the bpy module, for the Blender
tests (one loaded copy, shared by every test module that imports this), and their fixtures: `ext`
(Blender with the extension registered) and `tiny` (a fresh copy per test of the capture
`synth --preset tiny --seed 0`, made once per session). A test module imports the fixtures it
uses."""

from __future__ import annotations

import importlib
import importlib.util
import shutil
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


@pytest.fixture
def ext():
    """Empty factory Blender with the extension registered (and unregistered afterwards)."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    mod = load_extension()
    mod.register()
    try:
        yield mod
    finally:
        if hasattr(bpy.types.Scene, "facelight"):
            mod.unregister()


def submodule(name: str):
    """A module of the loaded extension, e.g. "blender_render.lights_scene"."""
    load_extension()
    return importlib.import_module(f"{PACKAGE}.{name}")


@pytest.fixture
def tiny(tiny_master, tmp_path) -> Path:
    """A fresh copy of the tiny capture per test (tests write into it)."""
    dst = tmp_path / "tiny"
    shutil.copytree(tiny_master, dst)
    return dst
