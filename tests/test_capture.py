"""Capture format v1: every kind of bad input gives one clear line; good input round-trips."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from capture_fixtures import H, W, make_capture, quad_mesh

from facelight_addon.base.atomic import atomic_dir, atomic_path, write_json_atomic
from facelight_addon.io.capture import CaptureInvalid, load_capture, save_capture, validate_capture
from facelight_addon.io.exr import write_exr
from facelight_addon.io.obj import load_obj, write_obj

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def capture(tmp_path) -> Path:
    return make_capture(tmp_path / "cap")


def _edit(folder: Path, fn) -> None:
    f = folder / "capture.json"
    doc = json.loads(f.read_text())
    fn(doc)
    f.write_text(json.dumps(doc))


def errors(folder: Path) -> list[str]:
    return [str(p) for p in validate_capture(folder) if p.severity == "error"]


def test_valid_capture_loads_typed(capture):
    assert errors(capture) == []
    cap = load_capture(capture)
    assert [c.name for c in cap.cameras] == ["camA", "camB"]
    assert cap.cameras[1].polarizer_angle_deg == 90.0 and cap.cameras[0].polarizer_angle_deg is None
    assert cap.cameras[1].distortion[0] == pytest.approx(0.01)
    assert [b.name for b in cap.bars] == ["bar00", "bar01"]
    assert cap.frame("pair00").bars_on(cap.bars) == ["bar00", "bar01"]
    assert cap.frame("all_on").bars_on(cap.bars) == ["bar00", "bar01"]
    assert cap.mirror_sphere.radius == 0.03
    assert cap.path(cap.mesh).is_file()


def test_save_load_round_trip(capture, tmp_path):
    cap = load_capture(capture)
    save_capture(cap, capture)
    again = load_capture(capture)
    assert again.to_dict() == cap.to_dict()
    for a, b in zip(cap.cameras, again.cameras):
        np.testing.assert_array_equal(a.K, b.K)
        np.testing.assert_array_equal(a.world_to_camera, b.world_to_camera)


def test_save_refuses_invalid_and_keeps_previous(capture):
    before = (capture / "capture.json").read_bytes()
    doc = json.loads(before)
    doc["cameras"][0]["K"] = [[1, 0], [0, 1]]
    with pytest.raises(CaptureInvalid, match=r"cameras\[0\]\.K"):
        save_capture(doc, capture)
    assert (capture / "capture.json").read_bytes() == before
    assert not [p for p in capture.iterdir() if p.name.startswith(".capture.json")]


def _rot_scale(d):
    d["cameras"][0]["world_to_camera"][0][0] *= 1.01


def _reflection(d):
    m = d["cameras"][0]["world_to_camera"]
    m[0] = [-x for x in m[0][:3]] + [m[0][3]]


BAD_CASES = [
    # (id, mutation, expected substring of one error line)
    ("format", lambda d: d.update(format="other"), 'format: is the string \'other\' (expected "facelight-capture")'),
    ("version-newer", lambda d: d.update(version=2), "version: is 2, newer than this FaceLight reads"),
    ("version-type", lambda d: d.update(version="1"), "version: is the string '1' (expected 1)"),
    ("missing-cameras", lambda d: d.pop("cameras"), "cameras: is missing"),
    ("width-float", lambda d: d["cameras"][0].update(width=32.5), "cameras[0].width: is 32.5 (expected an integer)"),
    ("K-shape", lambda d: d["cameras"][0].update(K=[[1, 0, 0], [0, 1, 0]]), "cameras[0].K: is a list of 2"),
    ("K-nan", lambda d: d["cameras"][0]["K"][0].__setitem__(0, None), "cameras[0].K[0][0]: is null"),
    ("K-lastrow", lambda d: d["cameras"][0]["K"].__setitem__(2, [0, 0, 2]), "cameras[0].K: has last row"),
    ("K-negative-f", lambda d: d["cameras"][0]["K"][0].__setitem__(0, -40.0), "positive focal lengths"),
    ("rotation-scaled", _rot_scale, "cameras[0].world_to_camera: rotation part is not orthonormal"),
    ("rotation-reflection", _reflection, "rotation part is a reflection"),
    ("w2c-lastrow", lambda d: d["cameras"][0]["world_to_camera"].__setitem__(3, [0, 0, 1, 1]),
     "cameras[0].world_to_camera[3]: is [0.0, 0.0, 1.0, 1.0] (expected [0, 0, 0, 1])"),
    ("distortion", lambda d: d["cameras"][0].update(distortion=[0.1, 0.2]), "cameras[0].distortion: is a list of 2"),
    ("polarizer", lambda d: d["cameras"][0].update(polarizer={"angle": 90}), "cameras[0].polarizer.angle_deg: is missing"),
    ("dup-camera", lambda d: d["cameras"][1].update(name="camA"), "cameras[1].name: 'camA' is used by another camera"),
    ("dup-bar", lambda d: d["bars"][1].update(name="bar00"), "bars[1].name: 'bar00' is used by another bar"),
    ("bar-width", lambda d: d["bars"][0].update(width=0), "bars[0].width: is 0 (expected > 0)"),
    ("bar-axis", lambda d: d["bars"][0].update(polarizer_axis="diagonal"), "bars[0].polarizer_axis: is the string"),
    ("unknown-bar", lambda d: d["frames"][1].update(lights_on=["bar00", "bar99"]),
     "frames[1].lights_on[1]: names no bar ('bar99')"),
    ("unknown-camera-image", lambda d: d["frames"][0]["images"].update(camZ="frames/all_on/camA.exr"),
     "frames[0].images.camZ: names no camera ('camZ')"),
    ("dup-frame", lambda d: d["frames"][1].update(name="all_on"), "frames[1].name: 'all_on' is used by another frame"),
    ("absolute-path", lambda d: d.update(mesh="/etc/passwd"), "mesh: is an absolute path '/etc/passwd'"),
    ("escape-path", lambda d: d["mirror_sphere"]["images"].update(camA="../../x.exr"),
     "mirror_sphere.images.camA: leads out of the capture folder"),
    ("missing-image", lambda d: d["frames"][0]["images"].update(camA="frames/none.exr"),
     "frames[0].images.camA: file 'frames/none.exr' not found"),
    ("missing-mesh", lambda d: d.update(mesh="geometry/none.obj"), "mesh: file 'geometry/none.obj' not found"),
    ("sphere-radius", lambda d: d["mirror_sphere"].update(radius=-1), "mirror_sphere.radius: is -1 (expected > 0)"),
    ("missing-annotations", lambda d: d["mirror_sphere"].update(annotations="mirror/none.json"),
     "mirror_sphere.annotations: file 'mirror/none.json' not found"),
]


@pytest.mark.parametrize("case_id,mutate,expected", BAD_CASES, ids=[c[0] for c in BAD_CASES])
def test_bad_capture_reports_one_clear_line(capture, case_id, mutate, expected):
    _edit(capture, mutate)
    errs = errors(capture)
    assert any(expected in e for e in errs), errs
    assert all(e.startswith(str(capture / "capture.json")) or ".json:" in e for e in errs)
    assert all("\n" not in e for e in errs)
    with pytest.raises(CaptureInvalid):
        load_capture(capture)


def test_malformed_json_names_line_and_column(capture):
    (capture / "capture.json").write_text('{"format": "facelight-capture",\n "version": 1,,}')
    (err,) = errors(capture)
    assert "capture.json: line 2 column 15: invalid JSON" in err


def test_image_wrong_size_and_nan_pixels(capture):
    write_exr(capture / "frames/all_on/camA.exr", np.ones((H + 1, W, 3), np.float32))
    img = np.ones((H, W, 3), np.float32)
    img[3, 4, 1] = np.nan
    img[5, 6, 0] = np.inf
    write_exr(capture / "frames/pair00/camB.exr", img, allow_nonfinite=True)
    errs = errors(capture)
    assert any("frames[0].images.camA" in e and f"{W}x{H + 1}" in e and f"{W}x{H}" in e for e in errs), errs
    nan_line = [e for e in errs if "frames[1].images.camB" in e]
    assert nan_line and "2" in nan_line[0] and ("NaN" in nan_line[0] or "non-finite" in nan_line[0]), errs
    # the quick check reads headers only: sizes still checked, pixels not
    quick = [str(p) for p in validate_capture(capture, deep=False) if p.severity == "error"]
    assert any("frames[0].images.camA" in e for e in quick) and not any("frames[1].images.camB" in e for e in quick)


def test_corrupt_image_and_bad_mesh(capture):
    (capture / "mirror/camA.exr").write_bytes(b"not an exr at all")
    (capture / "geometry/face.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 9\n")
    errs = errors(capture)
    assert any("mirror_sphere.images.camA" in e and "mirror/camA.exr" in e for e in errs), errs
    assert any(e.startswith(str(capture / "capture.json") + ": mesh:") and "line 3" in e for e in errs), errs


def test_annotations_checked(capture):
    ann = capture / "mirror/annotations.json"
    ann.write_text(json.dumps({"version": 1, "corners": {"camA": {"bar77": [[0, 0]] * 4, "bar00": [[0, 0]] * 3},
                                                         "camQ": {}}}))
    errs = errors(capture)
    assert any(e.startswith(str(ann)) and "corners.camA.bar77: names no bar" in e for e in errs), errs
    assert any("corners.camA.bar00: is a list of 3" in e for e in errs), errs
    assert any("corners.camQ: names no camera" in e for e in errs), errs


def test_unknown_field_is_a_warning_only(capture):
    _edit(capture, lambda d: d.update(studio="north"))
    problems = validate_capture(capture)
    assert [p.severity for p in problems if p.json_path == "studio"] == ["warning"]
    assert load_capture(capture).problems  # loads, warning kept


def _rename_field(obj: dict, old: str, new: str) -> None:
    obj[new] = obj.pop(old)


def test_a_misspelt_field_is_one_error_with_a_suggestion(capture):
    """A one-letter typo in a camera's field: one structural error with the suggestion, and none of
    the errors that would follow from it (cam "names no camera" in annotations.json although it is
    in the file)."""
    _edit(capture, lambda d: _rename_field(d["cameras"][0], "world_to_camera", "world_to_camra"))
    expected = (f"{capture / 'capture.json'}: cameras[0].world_to_camra: unknown field, did you mean "
                "'world_to_camera'? (expected the required field 'world_to_camera')")
    assert [str(p) for p in validate_capture(capture)] == [expected]
    with pytest.raises(CaptureInvalid) as err:
        load_capture(capture)
    assert str(err.value) == expected
    cli = subprocess.run([sys.executable, "-m", "facelight_addon", "validate", str(capture)], cwd=ROOT,
                         capture_output=True, text=True)
    assert cli.returncode == 1 and cli.stdout.splitlines() == [expected]
    assert "facelight: 1 problem in" in cli.stderr


def test_errors_that_follow_from_another_come_after_it_and_say_so(capture):
    """A misspelt camera name: its error first, then every reference to the camera it names,
    marked as consequences, in the validator's order (capture.json, then annotations.json)."""
    _edit(capture, lambda d: _rename_field(d["cameras"][0], "name", "nmae"))
    problems = validate_capture(capture)
    first, *rest = problems
    assert str(first) == (f"{capture / 'capture.json'}: cameras[0].nmae: unknown field, did you mean 'name'? "
                          "(expected the required field 'name')")
    assert first.structural and first.cause is None
    assert [(Path(p.file).name, p.json_path) for p in rest] == [
        ("capture.json", "mirror_sphere.images.camA"), ("capture.json", "frames[0].images.camA"),
        ("capture.json", "frames[1].images.camA"), ("annotations.json", "sphere.camA"),
        ("annotations.json", "corners.camA")]
    for p in rest:
        assert p.severity == "error" and str(p).endswith("names no camera ('camA') (expected "
                                                         + p.expected + ") (because cameras[0] is invalid)")
    cli = subprocess.run([sys.executable, "-m", "facelight_addon", "validate", str(capture)], cwd=ROOT,
                         capture_output=True, text=True)
    assert cli.stdout.splitlines() == [str(p) for p in problems]
    assert "facelight: 1 problem (and 5 that follow from it) in" in cli.stderr


def test_structural_errors_come_before_value_errors(capture):
    def mutate(d):
        d["bars"][1]["width"] = -1.0  # value errors, earlier in the file than...
        d["frames"][0]["lights_on"] = ["bar00", "bar99"]
        d["frames"][1].pop("lights_on")  # ...a missing field
        _rename_field(d, "mirror_sphere", "mirror_spere")  # and a misspelt optional section
    _edit(capture, mutate)
    errs = errors(capture)
    assert [e.split(": ")[1] for e in errs] == ["mirror_spere", "frames[1].lights_on", "bars[1].width",
                                                "frames[0].lights_on[1]"], errs
    assert "did you mean 'mirror_sphere'? (expected the optional field 'mirror_sphere')" in errs[0]


def test_a_misspelt_optional_field_is_an_error_not_an_ignored_extra(capture):
    """`distorsion` would otherwise leave the camera silently undistorted."""
    _edit(capture, lambda d: _rename_field(d["cameras"][1], "distortion", "Distorsion"))
    (err,) = errors(capture)
    assert err.endswith("cameras[1].Distorsion: unknown field, did you mean 'distortion'? "
                        "(expected the optional field 'distortion')")


def test_cli_validate_exit_codes_and_no_traceback(capture):
    env_cmd = [sys.executable, "-m", "facelight_addon", "validate"]
    ok = subprocess.run(env_cmd + [str(capture)], cwd=ROOT, capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    _edit(capture, lambda d: d["cameras"][0].update(K="nope"))
    bad = subprocess.run(env_cmd + [str(capture)], cwd=ROOT, capture_output=True, text=True)
    assert bad.returncode == 1
    assert "cameras[0].K: is the string 'nope'" in bad.stdout
    assert "Traceback" not in bad.stdout + bad.stderr
    missing = subprocess.run(env_cmd + [str(capture / "nowhere")], cwd=ROOT, capture_output=True, text=True)
    assert missing.returncode == 1 and "Traceback" not in missing.stderr and "not found" in missing.stdout


def test_obj_round_trip_and_triangulation(tmp_path):
    m = quad_mesh()
    write_obj(tmp_path / "m.obj", m)
    back = load_obj(tmp_path / "m.obj")
    np.testing.assert_array_equal(back.vertices, m.vertices)
    np.testing.assert_array_equal(back.uvs, m.uvs)
    np.testing.assert_array_equal(back.faces, m.faces)
    (tmp_path / "q.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
                                    "f 1/1 2/2 3/3 4/4\n")
    q = load_obj(tmp_path / "q.obj")
    assert q.faces.tolist() == [[0, 1, 2], [0, 2, 3]] and q.validate() == []
    np.testing.assert_allclose(q.face_normals(), [[0, 0, 1], [0, 0, 1]])


def test_atomic_outputs_keep_previous_on_failure(tmp_path):
    target = tmp_path / "lights.json"
    write_json_atomic(target, {"v": 1})
    with pytest.raises(ValueError):
        write_json_atomic(target, {"v": float("nan")})  # NaN refused, old file kept
    assert json.loads(target.read_text()) == {"v": 1}
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("cancelled")
    assert json.loads(target.read_text()) == {"v": 1}
    maps = tmp_path / "maps"
    with atomic_dir(maps) as d:
        (d / "a.txt").write_text("first")
    with pytest.raises(RuntimeError):
        with atomic_dir(maps) as d:
            (d / "a.txt").write_text("second")
            raise RuntimeError("cancelled")
    assert (maps / "a.txt").read_text() == "first"
    with atomic_dir(maps) as d:
        (d / "b.txt").write_text("third")
    assert sorted(p.name for p in maps.iterdir()) == ["b.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lights.json", "maps"]


def test_atomic_dir_puts_the_old_folder_back_when_the_new_cannot_move_in(tmp_path, monkeypatch):
    """The rename of the new folder fails (on Windows: another process holds a file in it): the
    earlier folder is moved back whole, and no temporary folder is left beside it."""
    from facelight_addon.base import atomic

    maps = tmp_path / "maps"
    with atomic_dir(maps) as d:
        (d / "a.txt").write_text("first")
    real = os.replace

    def refuse_new(src, dst):
        if str(src).endswith(".tmp"):
            raise PermissionError(13, "The process cannot access the file", str(src))
        real(src, dst)

    monkeypatch.setattr(atomic.os, "replace", refuse_new)
    with pytest.raises(PermissionError):
        with atomic_dir(maps) as d:
            (d / "a.txt").write_text("second")
    monkeypatch.setattr(atomic.os, "replace", real)
    assert (maps / "a.txt").read_text() == "first"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["maps"]


def test_replace_retries_a_sharing_violation_on_windows_only(tmp_path, monkeypatch):
    from facelight_addon.base import atomic

    calls = []
    real = os.replace

    def busy_twice(src, dst):
        calls.append(src)
        if len(calls) <= 2:
            raise PermissionError(13, "The process cannot access the file", str(src))
        real(src, dst)

    (tmp_path / "a").write_text("x")
    monkeypatch.setattr(atomic.os, "replace", busy_twice)
    monkeypatch.setattr(atomic, "_WINDOWS", True)
    monkeypatch.setattr(atomic.time, "sleep", lambda s: None)
    atomic.replace(tmp_path / "a", tmp_path / "b")
    assert len(calls) == 3 and (tmp_path / "b").read_text() == "x"
    calls.clear()
    monkeypatch.setattr(atomic, "_WINDOWS", False)  # a real permission problem: no retry
    with pytest.raises(PermissionError):
        atomic.replace(tmp_path / "b", tmp_path / "c")
    assert len(calls) == 1
