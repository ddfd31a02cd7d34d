"""The report in Blender (the PyPI bpy module): Write Report on a loaded capture runs the core's
`report` and records where index.html is; the fit folders the panel knows go into it; Open Report
opens index.html's file URL (the system browser's launch is the one thing replaced); Write Report
is greyed out, with the reason, while there is nothing to report."""

from __future__ import annotations

import json
import shutil

import pytest

bpy = pytest.importorskip("bpy")
pytestmark = pytest.mark.blender

from blender_extension import submodule as _sub  # noqa: E402


@pytest.fixture
def capture(reported, tmp_path):
    """The reported tiny capture (lights, two fits, a compare) without its report, loaded."""
    cap = tmp_path / "tiny"
    shutil.copytree(reported[0], cap, ignore=shutil.ignore_patterns("report"))
    assert bpy.ops.facelight.import_capture(filepath=str(cap), load_photos=False) == {"FINISHED"}
    return cap


def test_write_report_in_background(ext, capture, capfd):
    ops = _sub("operators.report")
    state = bpy.context.scene.facelight_report
    assert ops.why_not_report(bpy.context) is None
    assert bpy.ops.facelight.write_report() == {"FINISHED"}
    index = capture / "report" / "index.html"
    assert index.is_file() and state.index == str(index)
    doc = json.loads((capture / "report" / "report.json").read_text())
    assert state.fits == len(doc["fits"]) == 2 and state.progress == 1.0 and not state.running
    assert sorted(f["name"] for f in doc["fits"]) == ["maps", "maps_positional"]
    assert any("facelight: report" in ln for ln in capfd.readouterr().out.splitlines())


def test_open_report_hands_the_file_url_to_the_browser(ext, capture, monkeypatch):
    ops = _sub("operators.report")
    assert not bpy.ops.facelight.open_report.poll()  # nothing written yet
    assert bpy.ops.facelight.write_report() == {"FINISHED"}
    opened = []
    monkeypatch.setattr(ops, "open_in_browser", opened.append)  # the system browser: not on a test machine
    assert bpy.ops.facelight.open_report() == {"FINISHED"}
    index = capture / "report" / "index.html"
    assert opened == [index]
    assert ops.report_url(index) == index.resolve().as_uri() and ops.report_url(index).startswith("file:///")


def test_report_needs_something_to_report(ext, reported, tmp_path):
    ops = _sub("operators.report")
    bare = tmp_path / "bare"
    top = reported[0]
    shutil.copytree(top, bare, ignore=lambda d, names: [n for n in names if d == str(top) and (
        n in ("report", "lights.json", "renders") or n.startswith("maps"))])
    assert bpy.ops.facelight.import_capture(filepath=str(bare), load_photos=False) == {"FINISHED"}
    why = ops.why_not_report(bpy.context)
    assert why and "Nothing to report" in why
    assert not bpy.ops.facelight.write_report.poll()
