"""Shared pytest set-up: the repository root on sys.path so `facelight_addon` (core) and the
bpy-side packages (`blender_render`, `operators`, `panels`) import as top-level packages, the
markers, and the fixtures several test modules use:

* `tiny_master` (session): `synth --preset tiny --seed 0`, made once; read it, never write it;
* `tiny`: a fresh copy of it per test, for tests that write into the capture;
* `ext`: empty factory Blender with the extension registered (tests/blender_extension.py loads the
  repository root as the extension package); skips without the bpy module.
"""

import importlib.util
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
from cli_helpers import report_cli, report_ok

ROOT = Path(__file__).resolve().parents[1]
# Blender (the bpy module) reads and writes its user folder on import: give the test run its
# own, before any test imports bpy, so a developer's preferences never leak in or get changed.
os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="facelight-blender-user-"))
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def pytest_configure(config):
    config.addinivalue_line("markers", "blender: needs Blender (the bpy module, or the real Blender in its chroot)")
    # measured: the tests over 10 s (their call) in a full `--durations=0` run on the 2-core machine
    config.addinivalue_line("markers", "slow: over 10 s on the 2-core machine; -m 'not slow' is the quick loop")


@pytest.fixture
def repo_root() -> Path:
    return ROOT


@pytest.fixture(scope="session")
def tiny_master(tmp_path_factory) -> Path:
    """`synth --preset tiny --seed 0` (3 cameras, 4 bars, ground-truth annotations and maps), made
    once per session; tests copy it before changing anything."""
    if importlib.util.find_spec("bpy") is None:
        pytest.skip("the tiny synthetic capture is rendered with Cycles (the bpy module)")
    out = tmp_path_factory.mktemp("tiny_master") / "tiny"
    subprocess.run([sys.executable, "-m", "facelight_addon", "synth", str(out), "--preset", "tiny", "--seed", "0"],
                   cwd=ROOT, check=True, capture_output=True)
    return out


@pytest.fixture
def tiny(tiny_master, tmp_path) -> Path:
    """A fresh copy of the tiny capture per test (tests write into it)."""
    dst = tmp_path / "tiny"
    shutil.copytree(tiny_master, dst)
    return dst


@pytest.fixture
def ext():
    """Empty factory Blender with the extension registered (and unregistered afterwards)."""
    bpy = pytest.importorskip("bpy")
    from blender_extension import load_extension

    bpy.ops.wm.read_factory_settings(use_empty=True)
    mod = load_extension()
    mod.register()
    try:
        yield mod
    finally:
        if hasattr(bpy.types.Scene, "facelight"):
            mod.unregister()


@pytest.fixture(scope="session")
def reported(tiny_master, tmp_path_factory):
    """The tiny capture through calibrate --preview, positional (maps_positional/) and polarized
    (maps/) fits at 256^2 holding pair12 out, a compare of the held-out frame, then report."""
    cap = tmp_path_factory.mktemp("report") / "tiny"
    shutil.copytree(tiny_master, cap)
    report_ok(report_cli("calibrate", cap, "--preview"))
    for model, out in (("positional", cap / "maps_positional"), ("polarized", cap / "maps")):
        report_ok(report_cli("fit", cap, "--model", model, "--resolution", 256, "--holdout", "pair12", "--out", out))
    report_ok(report_cli("compare", cap, "--frame", "pair12", "--samples", 8))
    proc = report_ok(report_cli("report", cap))
    return cap, proc
