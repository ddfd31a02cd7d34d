"""Paths in FaceLight's JSON files (facelight_addon.base.paths): the forms accepted and their
normalised `/` form, the forms refused with their reason, Windows' long-path join (tested on any
OS through ntpath), and a capture whose capture.json was written on Windows."""

from __future__ import annotations

import json
import ntpath
import posixpath
import shutil
from pathlib import Path, PurePosixPath

import numpy as np
import pytest
from capture_fixtures import make_capture

from facelight_addon.base.errors import FaceLightError
from facelight_addon.base.paths import (
    MAX_PATH,
    BadPath,
    capture_relpath,
    file_name_problem,
    file_url,
    foreign_path,
    native_path,
    windows_long_path,
    windows_warnings,
)
from facelight_addon.batch.manifest import load_manifest
from facelight_addon.io.capture import load_capture, save_capture, validate_capture
from facelight_addon.io.exr import read_exr


# --- capture_relpath ---------------------------------------------------------------------------
@pytest.mark.parametrize("value,posix", [
    ("a/b.exr", "a/b.exr"),
    ("a\\b.exr", "a/b.exr"),
    ("./a/b.exr", "a/b.exr"),
    (".\\a\\b.exr", "a/b.exr"),
    ("frames\\pair00/camA.exr", "frames/pair00/camA.exr"),
    ("a/./b", "a/b"),
    ("a//b", "a/b"),
    ("a/../b", "b"),
    ("a\\..\\b\\c.exr", "b/c.exr"),
    ("a/b/", "a/b"),
    ("mesh.obj", "mesh.obj"),
    ("  lead.exr", "  lead.exr"),  # a leading space is a valid name everywhere
    ("..a/b..c.exr", "..a/b..c.exr"),
    ("console.exr", "console.exr"),  # only the exact device names are reserved
    ("COM10.exr", "COM10.exr"),
])
def test_accepted_forms_give_the_normalised_posix_path(value, posix):
    rel = capture_relpath(value)
    assert isinstance(rel, PurePosixPath) and rel.as_posix() == posix
    assert windows_warnings(rel) == []


@pytest.mark.parametrize("value,reason", [
    ("", "is an empty path"),
    ("   ", "is an empty path"),
    ("a\0b.exr", "contains a NUL character"),
    ("/x.exr", "is an absolute path '/x.exr'"),
    ("C:\\x.exr", "is an absolute path 'C:\\\\x.exr' (drive C:)"),
    ("C:/x.exr", "is an absolute path 'C:/x.exr' (drive C:)"),
    ("c:x.exr", "is a drive-relative path 'c:x.exr'"),
    ("\\\\server\\share\\x.exr", "is a network (UNC) path"),
    ("//server/share", "is a network (UNC) path"),
    ("\\\\?\\C:\\x.exr", "is a Windows device or namespace path"),
    ("\\\\.\\COM1", "is a Windows device or namespace path"),
    ("\\x.exr", "is an absolute path"),  # rooted on the current drive on Windows
    ("../x.exr", "leads out of the capture folder"),
    ("a/../../x.exr", "leads out of the capture folder"),
    ("a\\..\\..\\x.exr", "leads out of the capture folder"),
    (".", "names the capture folder itself"),
    ("a/..", "names the capture folder itself"),
    ("a/b.exr:stream", "':' names an NTFS data stream"),
    ("a/b.exr.", "ending in a dot that Windows drops"),
    ("a /b.exr", "ending in a space that Windows drops"),
    ("aux.exr", "a device name on Windows"),
    ("images/CON", "a device name on Windows"),
    ("nul.tar.gz", "a device name on Windows"),
    ("Com1.exr", "a device name on Windows"),
    ("lpt9/x.exr", "a device name on Windows"),
    ("PRN .exr", "a device name on Windows"),
])
def test_refused_forms_name_the_problem(value, reason):
    with pytest.raises(BadPath) as err:
        capture_relpath(value)
    assert reason in err.value.message, err.value.message
    assert "\n" not in str(err.value) and err.value.expected


def test_names_windows_refuses_are_warnings():
    rel = capture_relpath("frames/take?1/cam|A.exr")
    assert rel.as_posix() == "frames/take?1/cam|A.exr"
    warnings = windows_warnings(rel)
    assert len(warnings) == 2 and "'?'" in warnings[0] and "'|'" in warnings[1]
    assert all("cannot be copied" in w for w in warnings)
    assert windows_warnings(capture_relpath('a/"b"<c>*.exr'))


# --- native_path: the join per OS -------------------------------------------------------------
def test_posix_join_has_no_backslash():
    assert native_path("/captures/take01", "images\\cam01\\a.exr", posixpath) == "/captures/take01/images/cam01/a.exr"
    assert native_path("/captures/take01", PurePosixPath("a/b.exr"), posixpath) == "/captures/take01/a/b.exr"
    with pytest.raises(BadPath, match="leads out"):
        native_path("/captures/take01", "../x.exr", posixpath)


def test_windows_join_short_path_is_unchanged():
    assert native_path("C:\\Users\\artist\\", "images/cam01/a.exr", ntpath) == "C:\\Users\\artist\\images\\cam01\\a.exr"
    assert native_path("C:/Users/artist", "a\\b.exr", ntpath) == "C:/Users/artist\\a\\b.exr"  # Win32 reads both


def test_windows_join_long_path_gets_the_prefix():
    root = "C:\\Users\\artist\\"
    rel = "/".join(["a_rather_long_folder_name_%02d" % i for i in range(10)]) + "/cam01.exr"
    out = native_path(root, rel, ntpath)
    assert out.startswith("\\\\?\\C:\\Users\\artist\\a_rather_long_folder_name_00\\")
    assert "/" not in out and out.endswith("\\cam01.exr") and len(out) >= MAX_PATH
    # just below the limit: no prefix; at it: the prefix
    short = "x" * (MAX_PATH - 1 - len("C:\\Users\\artist\\"))
    assert native_path(root, short, ntpath) == root + short
    assert native_path(root, short + "y", ntpath) == "\\\\?\\" + root + short + "y"


def test_windows_long_path_normalises_before_prefixing():
    long = "C:/Users/artist/./caps/../caps/" + "d" * 250 + "/a.exr"
    assert windows_long_path(long) == "\\\\?\\C:\\Users\\artist\\caps\\" + "d" * 250 + "\\a.exr"
    prefixed = "\\\\?\\C:\\" + "d" * 300
    assert windows_long_path(prefixed) == prefixed
    assert windows_long_path("d" * 300) == "d" * 300  # relative: nothing to prefix
    assert windows_long_path("C:" + "d" * 300) == "C:" + "d" * 300  # drive-relative: neither


def test_windows_join_unc_root_gets_the_unc_prefix():
    out = native_path("\\\\server\\share\\captures", "take01/" + "f" * 250 + "/a.exr", ntpath)
    assert out == "\\\\?\\UNC\\server\\share\\captures\\take01\\" + "f" * 250 + "\\a.exr"
    assert native_path("\\\\server\\share\\captures", "a.exr", ntpath) == "\\\\server\\share\\captures\\a.exr"


def test_foreign_path_reads_windows_separators_on_posix():
    assert foreign_path("captures\\take01", posixpath) == "captures/take01"
    assert foreign_path("../shared/take01", posixpath) == "../shared/take01"
    assert foreign_path("D:\\captures\\take01", ntpath) == "D:\\captures\\take01"
    for windows_only in ("D:\\captures", "d:/captures", "\\\\server\\share\\take01"):
        with pytest.raises(BadPath, match="is a Windows path"):
            foreign_path(windows_only, posixpath)


def test_manifest_paths_written_on_windows(tmp_path):
    (tmp_path / "captures" / "take01").mkdir(parents=True)
    m = tmp_path / "manifest.json"
    m.write_text(json.dumps({"captures": [{"path": "captures\\take01", "steps": ["validate"]}]}))
    assert load_manifest(m).captures[0].path == (tmp_path / "captures" / "take01").resolve()
    m.write_text(json.dumps({"captures": [{"path": "D:\\captures\\take01", "steps": ["validate"]}]}))
    with pytest.raises(FaceLightError, match=r"batch manifest: captures\[0\]\.path: is a Windows path") as err:
        load_manifest(m)
    assert str(m) in str(err.value) and "\n" not in str(err.value)


# --- a capture written on Windows ---------------------------------------------------------------
@pytest.fixture(scope="module")
def master(tmp_path_factory) -> Path:
    return make_capture(tmp_path_factory.mktemp("paths") / "cap")


def _backslashed(doc: dict) -> dict:
    """Every path of the document as a tool on Windows writes it (os.path.join output)."""
    def back(images):
        return {k: ".\\" + v.replace("/", "\\") for k, v in images.items()}

    doc["mesh"] = doc["mesh"].replace("/", "\\")
    doc["mirror_sphere"]["images"] = back(doc["mirror_sphere"]["images"])
    doc["mirror_sphere"]["annotations"] = doc["mirror_sphere"]["annotations"].replace("/", "\\")
    for f in doc["frames"]:
        f["images"] = back(f["images"])
    return doc


@pytest.fixture
def windows_capture(master, tmp_path) -> Path:
    cap = tmp_path / "cap"
    shutil.copytree(master, cap)
    f = cap / "capture.json"
    f.write_text(json.dumps(_backslashed(json.loads(f.read_text()))))
    return cap


def test_backslashed_capture_loads_the_same_images(master, windows_capture):
    def problems(cap):
        return [(p.json_path, p.message, p.severity) for p in validate_capture(cap)]

    assert problems(windows_capture) == problems(master)
    assert not [p for p in validate_capture(windows_capture) if p.severity == "error"]
    ours, theirs = load_capture(master), load_capture(windows_capture)
    assert theirs.to_dict() == ours.to_dict()  # normalised: the same `/` paths
    assert theirs.mesh == "geometry/face.obj" and theirs.mirror_sphere.annotations == "mirror/annotations.json"
    for a, b in zip(ours.frames, theirs.frames):
        for cam in a.images:
            assert "\\" not in str(theirs.path(b.images[cam]).relative_to(windows_capture))
            np.testing.assert_array_equal(read_exr(ours.path(a.images[cam])), read_exr(theirs.path(b.images[cam])))
    # Capture.path normalises what it is given, too
    assert theirs.path("frames\\all_on\\camA.exr") == windows_capture / "frames" / "all_on" / "camA.exr"


def test_save_writes_slashes(windows_capture):
    doc = json.loads((windows_capture / "capture.json").read_text())
    save_capture(doc, windows_capture)
    text = (windows_capture / "capture.json").read_text()
    assert "\\\\" not in text and '"mesh": "geometry/face.obj"' in text


@pytest.mark.parametrize("value,message", [
    ("C:\\captures\\x.exr", "is an absolute path 'C:\\\\captures\\\\x.exr' (drive C:)"),
    ("\\\\server\\share\\x.exr", "is a network (UNC) path '\\\\\\\\server\\\\share\\\\x.exr'"),
    ("frames\\aux.exr", "a device name on Windows"),
])
def test_windows_paths_out_of_the_folder_are_one_line_errors(windows_capture, value, message):
    f = windows_capture / "capture.json"
    doc = json.loads(f.read_text())
    doc["frames"][1]["images"]["camB"] = value
    f.write_text(json.dumps(doc))
    (error,) = [str(p) for p in validate_capture(windows_capture) if p.severity == "error"]
    assert error.startswith(f"{f}: frames[1].images.camB: ") and message in error, error
    assert "\n" not in error and "(expected " in error


def test_case_only_difference_and_windows_names_are_warnings(windows_capture):
    f = windows_capture / "capture.json"
    doc = json.loads(f.read_text())
    doc["frames"][1]["images"]["camB"] = "FRAMES/all_on/camA.exr"
    doc["frames"][0]["images"]["camB"] = "frames/all_on/cam?B.exr"
    f.write_text(json.dumps(doc))
    problems = validate_capture(windows_capture)
    warnings = [str(p) for p in problems if p.severity == "warning"]
    assert any("frames[1].images.camB: warning: 'FRAMES/all_on/camA.exr' and 'frames/all_on/camA.exr' "
               "(frames[0].images.camA) differ only in case" in w for w in warnings), warnings
    assert any("frames[0].images.camB: warning: has 'cam?B.exr', with '?'" in w for w in warnings), warnings
    with pytest.raises(FaceLightError, match="the path is an absolute path"):
        load_capture(make_capture(windows_capture.parent / "plain")).path("/etc/passwd")


# --- names that become file names ------------------------------------------------------------------
@pytest.mark.parametrize("name,reason", [
    ("cam:01", "':'"), ("a/b", "path separator"), ("a\\b", "path separator"), ("cam?", "'?'"),
    ("CON", "device name"), ("aux.take", "device name"), ("cam01.", "dot"), ("cam01 ", "space"), ("..", "not a file"),
])
def test_names_that_cannot_be_file_names_everywhere(name, reason):
    assert reason in file_name_problem(name)


@pytest.mark.parametrize("name", ["cam01", "Cam-01_left", "pair 03", "all.on", "COM0", "console"])
def test_ordinary_names_are_file_names(name):
    assert file_name_problem(name) is None


@pytest.mark.parametrize("field,index,value,message", [
    ("cameras", 1, "cam:B", "':', which Windows refuses"),
    ("cameras", 1, "CAMA", "'CAMA' and 'camA' differ only in case"),
    ("frames", 1, "AUX", "a device name on Windows"),
])
def test_camera_and_frame_names_must_be_file_names_everywhere(master, tmp_path, field, index, value, message):
    """Renders and previews are named after cameras and frames: a name Windows cannot hold, or two
    names that differ only in case (one file on Windows and macOS), are errors."""
    cap = tmp_path / "cap"
    shutil.copytree(master, cap)
    f = cap / "capture.json"
    doc = json.loads(f.read_text())
    doc[field][index]["name"] = value
    f.write_text(json.dumps(doc))
    errors = [str(p) for p in validate_capture(cap) if p.severity == "error"]
    hits = [e for e in errors if e.startswith(f"{f}: {field}[{index}].name: ")]
    assert hits and message in hits[0], errors


def test_batch_names_differing_only_in_case_are_refused(tmp_path):
    for take in ("take01", "Take01"):
        (tmp_path / take).mkdir()
    m = tmp_path / "manifest.json"
    m.write_text(json.dumps({"captures": [{"path": "take01"}, {"path": "Take01"}]}))
    with pytest.raises(FaceLightError, match=r"captures\[1\]\.name: 'Take01' is used twice .*ignoring case"):
        load_manifest(m)
    m.write_text(json.dumps({"captures": [{"path": "take01", "name": "aux"}]}))
    with pytest.raises(FaceLightError, match=r"captures\[0\]\.name: .*device name"):
        load_manifest(m)


def test_windows_long_path_margin_covers_a_temporary_sibling():
    """atomic.py writes `.NAME.XXXXXXXX.tmp` beside NAME: with a margin the prefix comes early enough
    for that sibling too; without one a path just under MAX_PATH stays as it is."""
    path = "C:\\" + "d" * (MAX_PATH - 20) + "\\maps.exr"
    assert len(path) < MAX_PATH and windows_long_path(path) == path
    assert windows_long_path(path, margin=16) == "\\\\?\\" + path


@pytest.mark.parametrize("path,windows,url", [
    ("/home/artist/cap/report/index.html", False, "file:///home/artist/cap/report/index.html"),
    ("C:\\Users\\a b\\report\\index.html", True, "file:///C:/Users/a%20b/report/index.html"),
    ("\\\\?\\C:\\Users\\artist\\report\\index.html", True, "file:///C:/Users/artist/report/index.html"),
    ("\\\\?\\UNC\\server\\share\\report\\index.html", True, "file://server/share/report/index.html"),
    ("\\\\server\\share\\report\\index.html", True, "file://server/share/report/index.html"),
])
def test_file_url_opens_in_a_browser(path, windows, url):
    """The report's URL: never `file://%3F/...` from a long-path prefix."""
    assert file_url(path, windows=windows) == url


def test_the_cli_never_fails_on_a_stream_in_a_code_page(tmp_path):
    """Windows writes a redirected stdout in the code page (cp1252), which cannot hold the
    validator's 'RᵀR − I': the CLI writes escapes instead of raising UnicodeEncodeError."""
    import os
    import subprocess
    import sys

    code = ("from facelight_addon.cli import _streams_never_fail; _streams_never_fail(); "
            "print('|R\\u1d40R \\u2212 I| = 0.2, 3\\u00b0')")
    env = dict(os.environ, PYTHONIOENCODING="cp1252", PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, timeout=60)
    assert r.returncode == 0, r.stderr.decode(errors="replace")
    assert r.stdout.strip() == b"|R\\u1d40R \\u2212 I| = 0.2, 3\xb0"
