"""The annotations file's merge and save (facelight_addon.io.annotation_file): a save applies only
what the editor changed, keeps everything else of the file (sphere circles, other cameras and
bars, unknown keys), keeps the previous file as annotations.json.bak, and never replaces the file
with something invalid or unreadable."""

from __future__ import annotations

import copy
import json

import pytest
from capture_fixtures import make_capture

from facelight_addon.base.errors import FaceLightError
from facelight_addon.io.annotation_file import backup_path, merge_annotations, save_annotations

DISK = {
    "version": 1,
    "notes": {"by": "another tool", "units": "px"},  # unknown to FaceLight: kept
    "sphere": {"camA": {"center": [15.0, 11.0], "radius": 8.0}, "camB": {"center": [16.5, 11.25], "radius": 8.5}},
    "corners": {"camA": {"bar00": [[10.0, 5.0], [12.0, 5.0], [12.0, 9.0], [10.0, 9.0]],
                         "bar01": [[20.0, 5.0], [22.0, 5.0], [22.0, 9.0], [20.0, 9.0]]},
                "camB": {"bar00": [[11.0, 6.0], [13.0, 6.0], [13.0, 10.0], [11.0, 10.0]]}},
}
CAMERAS = {"camA": {"width": 32, "height": 24}, "camB": {"width": 32, "height": 24}}
BARS = {"bar00", "bar01"}


def _editor_view(doc: dict) -> dict:
    """What the Blender state holds after loading `doc`: version, circles and quads only."""
    return {"version": doc["version"], "sphere": copy.deepcopy(doc["sphere"]), "corners": copy.deepcopy(doc["corners"])}


def test_an_edit_of_one_corner_changes_only_that_corner():
    edited = _editor_view(DISK)
    edited["corners"]["camA"]["bar01"][2] = [22.25, 9.125]
    merged, m = merge_annotations(DISK, DISK, edited)
    expected = copy.deepcopy(DISK)
    expected["corners"]["camA"]["bar01"][2] = [22.25, 9.125]
    assert merged == expected and list(merged) == list(DISK)  # same keys, same order
    assert m.set_quads == [("camA", "bar01")] and not m.removed_quads and not m.set_circles


def test_an_editor_that_started_empty_adds_without_dropping():
    """A state holding one quad and no circles adds that quad to the file: the circles, notes and
    other quads on disk stay."""
    edited = {"version": 1, "corners": {"camB": {"bar01": [[1.0, 2.0], [3.0, 2.0], [3.0, 4.0], [1.0, 4.0]]}}}
    merged, m = merge_annotations(DISK, None, edited)
    assert merged["sphere"] == DISK["sphere"] and merged["notes"] == DISK["notes"]
    assert merged["corners"]["camA"] == DISK["corners"]["camA"]
    assert merged["corners"]["camB"] == {**DISK["corners"]["camB"], "bar01": edited["corners"]["camB"]["bar01"]}
    assert m.set_quads == [("camB", "bar01")]


def test_circles_are_never_removed_and_quads_only_on_purpose():
    edited = _editor_view(DISK)
    del edited["sphere"]  # e.g. a detection that saw no outline
    del edited["corners"]["camA"]["bar01"]  # removed in the editor
    del edited["corners"]["camB"]["bar00"]  # being placed again (incomplete): in keep
    merged, m = merge_annotations(DISK, DISK, edited, keep={("camB", "bar00")})
    assert merged["sphere"] == DISK["sphere"]
    assert "bar01" not in merged["corners"]["camA"] and m.removed_quads == [("camA", "bar01")]
    assert merged["corners"]["camB"] == DISK["corners"]["camB"] and m.kept == [("camB", "bar00")]


def test_changes_made_by_others_since_the_load_are_kept():
    base = copy.deepcopy(DISK)
    disk = copy.deepcopy(DISK)
    disk["corners"]["camB"]["bar01"] = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]  # another tool, later
    disk["sphere"]["camA"]["radius"] = 8.25
    edited = _editor_view(base)
    edited["corners"]["camA"]["bar00"][0] = [10.5, 5.5]
    merged, m = merge_annotations(disk, base, edited)
    assert merged["corners"]["camB"]["bar01"] == disk["corners"]["camB"]["bar01"]
    assert merged["sphere"]["camA"]["radius"] == 8.25  # not edited here: the file's value
    assert merged["corners"]["camA"]["bar00"][0] == [10.5, 5.5] and m.set_quads == [("camA", "bar00")]


@pytest.fixture
def ann_file(tmp_path):
    cap = make_capture(tmp_path / "cap")
    path = cap / "mirror" / "annotations.json"
    path.write_text(json.dumps(DISK, indent=2))  # another tool's formatting
    return path


def test_save_keeps_a_backup_and_writes_atomically(ann_file):
    old = ann_file.read_bytes()
    edited = _editor_view(DISK)
    edited["corners"]["camB"]["bar00"][1] = [13.5, 6.0]
    saved = save_annotations(ann_file, edited, DISK, CAMERAS, BARS)
    assert saved.written and saved.backup == backup_path(ann_file) == ann_file.with_name("annotations.json.bak")
    assert saved.backup.read_bytes() == old
    now = json.loads(ann_file.read_text())
    assert now == saved.document and now["corners"]["camB"]["bar00"][1] == [13.5, 6.0]
    assert {k: v for k, v in now.items() if k != "corners"} == {k: v for k, v in DISK.items() if k != "corners"}
    assert sorted(p.name for p in ann_file.parent.iterdir() if p.name.startswith(".")) == []  # no temporary left
    # one generation: the next save moves this file to .bak
    second = ann_file.read_bytes()
    edited2 = copy.deepcopy(edited)
    edited2["corners"]["camB"]["bar00"][1] = [13.75, 6.0]
    save_annotations(ann_file, edited2, saved.document, CAMERAS, BARS)
    assert backup_path(ann_file).read_bytes() == second


def test_a_save_that_changes_nothing_writes_nothing(ann_file):
    old = ann_file.read_bytes()
    backup_path(ann_file).write_bytes(b"an older generation")
    saved = save_annotations(ann_file, _editor_view(DISK), DISK, CAMERAS, BARS)
    assert not saved.written and "nothing to save" in saved.summary()
    assert ann_file.read_bytes() == old and backup_path(ann_file).read_bytes() == b"an older generation"


def test_a_refused_save_leaves_the_file_and_its_backup(ann_file):
    old = ann_file.read_bytes()
    edited = _editor_view(DISK)
    edited["corners"]["camA"]["bar77"] = [[1.0, 1.0]] * 4
    with pytest.raises(FaceLightError, match=r"annotations not saved: .*corners\.camA\.bar77: names no bar"):
        save_annotations(ann_file, edited, DISK, CAMERAS, BARS)
    assert ann_file.read_bytes() == old and not backup_path(ann_file).exists()
    assert [p.name for p in ann_file.parent.iterdir() if "annotations" in p.name] == ["annotations.json"]


def test_an_unreadable_file_is_never_replaced(ann_file):
    ann_file.write_text('{"version": 1, "corners": {')
    with pytest.raises(FaceLightError, match=r"^annotations not saved: .*annotations\.json: line 1 column 28: "
                                             r"invalid JSON.*kept as it is"):
        save_annotations(ann_file, _editor_view(DISK), None, CAMERAS, BARS)
    assert ann_file.read_text() == '{"version": 1, "corners": {' and not backup_path(ann_file).exists()


def test_a_save_where_there_is_no_file_writes_it_whole_without_a_backup(tmp_path):
    path = tmp_path / "mirror" / "annotations.json"
    edited = {"version": 1, "sphere": DISK["sphere"], "corners": DISK["corners"]}
    saved = save_annotations(path, edited, None, CAMERAS, BARS)
    assert saved.written and saved.backup is None and json.loads(path.read_text()) == edited
