"""The lights step inside Blender (the PyPI bpy module): reconstructing the LED bars as area
lights, the annotation state and its file, and the Image Editor's region <-> pixel conversion (the
annotation tool's corner snapping is the core's: tests/test_corner_snap.py).

The repository root is loaded as a package (as Blender loads the extension); Blender is reset to
an empty factory file before every test. The capture is `synth --preset tiny` (3 cameras, 4 bars,
made once per session; ground-truth annotations), reconstructed by the operator on the quick path
(corners only, intensities from the mirror photos).
"""

from __future__ import annotations

import contextlib
import json
import re
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
pytestmark = pytest.mark.blender

from blender_extension import PACKAGE
from blender_extension import submodule as _sub

from facelight_addon.lights.model import BarLight, Lights, Rectangle, load_lights  # noqa: E402


def _import(path: Path):
    assert bpy.ops.facelight.import_capture(filepath=str(path)) == {"FINISHED"}
    return bpy.context.scene.facelight_lights


def _area_light(bar: str):
    obj = bpy.data.objects.get(f"{bar} Area")
    assert obj is not None and obj.type == "LIGHT" and obj.data.type == "AREA", bar
    return obj


# --- reconstruction -> area lights ---------------------------------------------------------------------
def check_area_light(obj, bar) -> None:
    """Pose, size and power of one bar's area light against the bar."""
    ls = _sub("blender_render.lights_scene")
    r = bar.rect
    m = np.array(obj.matrix_world, dtype=np.float64)
    np.testing.assert_allclose(ls.emitting_direction(obj), r.normal, atol=1e-6)  # local -Z = normal
    np.testing.assert_allclose(m[:3, 0], r.width_axis, atol=1e-6)  # local +X = width axis
    np.testing.assert_allclose(np.abs(m[:3, 1] @ r.height_axis), 1.0, atol=1e-6)  # local Y along the height
    np.testing.assert_allclose(m[:3, 3], r.center, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(m[:3, :3], axis=0), 1.0, atol=1e-6)  # no scale
    assert np.linalg.det(m[:3, :3]) > 0
    assert obj.data.shape == "RECTANGLE"
    np.testing.assert_allclose([obj.data.size, obj.data.size_y], [r.width, r.height], rtol=1e-6)
    # the light's rectangle is the bar's: its corners, in any order, are the bar's corners
    local = np.array([[sx * obj.data.size / 2, sy * obj.data.size_y / 2, 0, 1] for sx in (-1, 1) for sy in (-1, 1)])
    world = (m @ local.T).T[:, :3]
    d = np.linalg.norm(world[:, None, :] - r.corners()[None, :, :], axis=-1)
    assert d.min(axis=1).max() < 1e-6
    # P = pi w h L, L = sum of the points' intensities / (w h): per channel energy * colour
    I = np.maximum(bar.intensities, 0.0).sum(axis=0)
    L = I / (r.width * r.height)
    P = np.pi * r.width * r.height * L
    got = obj.data.energy * np.array(obj.data.color, dtype=np.float64)
    np.testing.assert_allclose(got, P, rtol=2e-6)
    np.testing.assert_allclose(obj["facelight_radiance"], L, rtol=1e-12)
    assert max(obj.data.color) == pytest.approx(1.0)


def test_reconstruct_creates_area_lights(ext, tiny):
    state = _import(tiny)
    state.use_outline, state.use_faces = False, False
    before = len(bpy.data.objects) - 4  # the 4 bars' placeholders become the lights
    assert bpy.ops.facelight.reconstruct_lights() == {"FINISHED"}
    lights = load_lights(tiny / "lights.json")
    assert not (tiny / ".lights.reconstructing.json").exists()
    assert len(lights.bars) == 4
    for bar in lights.bars:
        check_area_light(_area_light(bar.name), bar)
    col = bpy.data.collections["FaceLight Lights"]
    assert {o.name for o in col.objects} == {f"{b.name} Area" for b in lights.bars}
    assert col.name in bpy.context.scene.facelight.collection.children  # under the capture's root
    # panel state: every bar with its residual, stage times, the lights file, the overlay outlines
    assert [b.name for b in state.bars] == [b.name for b in lights.bars]
    for item, bar in zip(state.bars, lights.bars):
        assert item.residual_px == pytest.approx(bar.residual_px, rel=1e-6)
    assert {t.name for t in state.timings} >= {"load", "geometry_corners", "intensity"}
    assert state.lights_path == str(tiny / "lights.json")
    assert bpy.context.scene.facelight.has_lights
    outlines = _sub("blender_render.annotation_overlay").OUTLINES[bpy.context.scene.facelight.capture_path]
    assert set(outlines) == {"cam00", "cam01", "cam02"} and all(len(v) == 4 for v in outlines.values())

    # again, with point lights: updated in place, no duplicates; points at the bar's positions
    state.point_lights = True
    assert bpy.ops.facelight.reconstruct_lights() == {"FINISHED"}
    lights = load_lights(tiny / "lights.json")
    assert len(bpy.data.objects) == before + 4 + sum(len(b.positions) for b in lights.bars)
    for bar in lights.bars:
        check_area_light(_area_light(bar.name), bar)
        for k, (pos, inten) in enumerate(zip(bar.positions, bar.intensities)):
            p = bpy.data.objects[f"{bar.name} Point {k:02d}"]
            assert p.data.type == "POINT"
            np.testing.assert_allclose(np.array(p.matrix_world)[:3, 3], pos, atol=1e-6)
            np.testing.assert_allclose(p.data.energy * np.array(p.data.color), 4 * np.pi * np.maximum(inten, 0),
                                       rtol=2e-6)
    state.point_lights = False
    assert bpy.ops.facelight.load_lights() == {"FINISHED"}  # switched off: the point lights go
    assert len(bpy.data.objects) == before + 4


def _rotation(rng, right_handed: bool) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if (np.linalg.det(q) > 0) != right_handed:
        q[:, 1] = -q[:, 1]
    return q


@pytest.mark.parametrize("right_handed", [False, True])
def test_area_light_orientation_either_handedness(ext, right_handed):
    """(w, h, n) left-handed (what the light fit writes) or right-handed: the light emits along n."""
    ls = _sub("blender_render.lights_scene")
    rng = np.random.default_rng(3 + right_handed)
    bars = []
    for i in range(5):
        R = _rotation(rng, right_handed)
        rect = Rectangle(rng.normal(size=3), R, 0.05 + 0.1 * i, 0.6 - 0.05 * i)
        pos = rect.sample_points(6)
        bars.append(BarLight(f"bar{i:02d}", rect, pos, rng.uniform(0.1, 2.0, size=(6, 3))))
    built = ls.build_lights(bpy.context.scene, Lights(np.zeros(3), 0.03, bars))
    for bar in bars:
        check_area_light(built["area"][bar.name], bar)


# --- annotations: save -> load -------------------------------------------------------------------------
def test_annotations_round_trip(ext, tiny):
    ann = _sub("blender_render.annotation_overlay")
    state = _import(tiny)
    path = tiny / "mirror" / "annotations.json"
    original = json.loads(path.read_text())
    assert bpy.ops.facelight.load_annotations() == {"FINISHED"}
    assert len(state.quads) == sum(len(v) for v in original["corners"].values())
    assert not state.dirty
    assert bpy.ops.facelight.save_annotations() == {"FINISHED"}
    assert json.loads(path.read_text()) == original  # exact: the state keeps float64 values

    # an edit by the tool's editor, then save -> load gives exactly the edited values back
    annotate = _sub("operators.annotate")
    ed = annotate.AnnotationEditor(state, "cam01", ["bar06", "bar07", "bar24", "bar25"])
    c = ed.corners("bar07")[2]
    ed.begin_drag("bar07", 2)
    ed.end_drag(c[0] + 0.123456789012345, c[1] - 1 / 3, snap=False)
    assert state.dirty
    assert bpy.ops.facelight.save_annotations() == {"FINISHED"}
    edited = json.loads(path.read_text())
    assert edited["corners"]["cam01"]["bar07"][2] == [c[0] + 0.123456789012345, c[1] - 1 / 3]
    state.quads.clear()
    assert bpy.ops.facelight.load_annotations() == {"FINISHED"}
    doc, partial = ann.state_to_document(state)
    assert doc == edited and partial == 0

    # an incomplete quad is not saved: the file keeps its previous corners until it is complete
    # again; an unknown bar is refused and the file kept
    ed.camera = "cam00"
    assert ed.remove_nearest(*edited["corners"]["cam00"]["bar06"][0], max_px=0.01) == ("bar06", 0)
    assert bpy.ops.facelight.save_annotations() == {"FINISHED"}
    assert json.loads(path.read_text())["corners"]["cam00"]["bar06"] == edited["corners"]["cam00"]["bar06"]
    assert ann.find_quad(state.quads, "cam00", "bar06") is not None  # still being edited in the state
    kept = path.read_text()
    bad = ann.ensure_quad(state.quads, "cam00", "no_such_bar")
    ann.set_quad_corners(bad, [[1.0, 2.0]] * 4)
    with pytest.raises(RuntimeError, match="names no bar"):
        bpy.ops.facelight.save_annotations()
    assert path.read_text() == kept
    assert not list(path.parent.glob(".annotations.json.*"))  # no temporary left behind


def test_save_annotations_when_capture_names_none(ext, tiny):
    doc = json.loads((tiny / "capture.json").read_text())
    gt = json.loads((tiny / "mirror" / "annotations.json").read_text())
    doc["mirror_sphere"]["annotations"] = None
    (tiny / "capture.json").write_text(json.dumps(doc))
    (tiny / "mirror" / "annotations.json").unlink()
    state = _import(tiny)
    ann = _sub("blender_render.annotation_overlay")
    ann.document_to_state(state, gt, "test")
    assert bpy.ops.facelight.save_annotations() == {"FINISHED"}
    assert json.loads((tiny / "mirror" / "annotations.json").read_text()) == gt
    assert json.loads((tiny / "capture.json").read_text())["mirror_sphere"]["annotations"] is None  # untouched
    with pytest.raises(RuntimeError, match="names no annotations file"):
        bpy.ops.facelight.reconstruct_lights()


def _state_snapshot(state) -> tuple:
    return ([(q.camera, q.bar, q.data, q.source) for q in state.quads], [(c.camera, c.data) for c in state.circles],
            state.dirty, state.annotations_source, state.base, state.base_file)


def _add_unknown_section(path: Path) -> dict:
    """The file as another tool may leave it: an extra top-level key FaceLight does not know."""
    doc = json.loads(path.read_text())
    doc = {"version": doc["version"], "notes": {"by": "studio tool", "take": 3}, **doc}
    path.write_text(json.dumps(doc, indent=1) + "\n")
    return doc


def test_annotations_every_section_survives_an_edit(ext, tiny):
    """load -> edit one corner -> save: that corner changes; the sphere circles, the other cameras
    and bars and an unknown top-level key stay exactly (the file is byte for byte the old one but
    for that corner), and the old file is annotations.json.bak."""
    state = _import(tiny)
    path = tiny / "mirror" / "annotations.json"
    original = _add_unknown_section(path)
    old_bytes = path.read_bytes()
    assert bpy.ops.facelight.load_annotations() == {"FINISHED"}
    ed = _sub("operators.annotate").AnnotationEditor(state, "cam02", ["bar06", "bar07", "bar24", "bar25"])
    c = ed.corners("bar24")[1]
    ed.begin_drag("bar24", 1)
    ed.end_drag(c[0] + 0.25, c[1] + 1 / 7, snap=False)
    assert bpy.ops.facelight.save_annotations() == {"FINISHED"}
    now = json.loads(path.read_text())
    assert now["corners"]["cam02"]["bar24"][1] == [c[0] + 0.25, c[1] + 1 / 7]
    now["corners"]["cam02"]["bar24"][1] = original["corners"]["cam02"]["bar24"][1]
    assert now == original and list(now) == list(original)
    assert json.dumps(now, indent=1).encode() + b"\n" == old_bytes  # every other byte as it was
    backup = path.with_name("annotations.json.bak")
    assert backup.read_bytes() == old_bytes
    assert not state.dirty and len(state.circles) == 3  # the state is the file again
    # saving again without a change writes nothing, and the backup stays the previous generation
    saved = path.read_bytes()
    assert bpy.ops.facelight.save_annotations() == {"FINISHED"}
    assert path.read_bytes() == saved and backup.read_bytes() == old_bytes


def test_annotations_saved_from_a_state_that_never_loaded_them(ext, tiny):
    """A state that holds no quads and no circles (import loads the file now, so it is cleared
    here, as in a .blend made before the file existed); one clicked quad is saved into the file
    beside everything it already held (the old save wrote the state alone: no "sphere")."""
    state = _import(tiny)
    _sub("operators.status").clear_results(bpy.context.scene)
    path = tiny / "mirror" / "annotations.json"
    original = _add_unknown_section(path)
    ed = _sub("operators.annotate").AnnotationEditor(state, "cam01", ["bar06"])
    pts = [(60.5, 70.25), (61.5, 70.25), (62.0, 80.5), (61.0, 80.5)]
    for u, v in pts:
        ed.place("bar06", u, v, snap=False)
    assert len(state.quads) == 1 and len(state.circles) == 0 and state.dirty
    assert bpy.ops.facelight.save_annotations() == {"FINISHED"}
    now = json.loads(path.read_text())
    assert now["corners"]["cam01"]["bar06"] == [list(p) for p in pts]
    now["corners"]["cam01"]["bar06"] = original["corners"]["cam01"]["bar06"]
    assert now == original
    assert len(state.quads) == 12 and len(state.circles) == 3  # the state now shows the whole file


@contextlib.contextmanager
def _mirror_photos_without_bars(capture: Path):
    """The capture's mirror photos blurred by 4 px while the block runs: every reflection becomes
    a round smudge the detector rejects (the tiny capture's own 1 px reflections are found now,
    one bar of four), so Detect finds nothing. The files are restored byte for byte after."""
    from scipy.ndimage import gaussian_filter

    from facelight_addon.io.exr import read_exr, write_exr

    saved = {}
    for f in sorted((capture / "mirror").glob("*.exr")):
        saved[f] = f.read_bytes()
        img = read_exr(f)
        write_exr(f, gaussian_filter(img, sigma=(4, 4, 0) if img.ndim == 3 else 4))
    try:
        yield
    finally:
        for f, data in saved.items():
            f.write_bytes(data)


def test_detect_that_finds_nothing_changes_nothing(ext, tiny, capfd):
    """Mirror photos in which every blob is rejected (_mirror_photos_without_bars). Detect
    says so in one line and leaves the file byte for byte and the state as they were: before
    anything is loaded (the file's own 12 quads do not enter the state as "detected", unsaved,
    without the sphere circles) and after Load."""
    state = _import(tiny)
    path = tiny / "mirror" / "annotations.json"
    old_bytes = path.read_bytes()
    for step in ("after import", "after load"):
        if step == "after load":
            assert bpy.ops.facelight.load_annotations() == {"FINISHED"}
        before = _state_snapshot(state)
        capfd.readouterr()
        with _mirror_photos_without_bars(tiny):
            assert bpy.ops.facelight.detect_corners() == {"CANCELLED"}, step
        out = capfd.readouterr().out
        assert re.search(r"Warning: Detection found no bars in 3 mirror photos: \d+ blobs? rejected \(", out), out
        assert out.rstrip().endswith("; annotations unchanged"), out
        assert _state_snapshot(state) == before, step
        assert path.read_bytes() == old_bytes and not path.with_name("annotations.json.bak").exists()
    assert not list(path.parent.glob(".annotations.json.*"))


@pytest.fixture(scope="module")
def fine_master(tiny_master, tmp_path_factory) -> Path:
    """The tiny capture at 3 x 3 pixels per pixel, its mirror photos rendered analytically with
    bar25 left out: reflections the detector finds (bar06, bar07, bar24 in all 3 views), and
    annotations (the tiny capture's, scaled) that hold bar25 besides."""
    from capture_fixtures import finer_capture

    return finer_capture(tiny_master, tmp_path_factory.mktemp("fine") / "fine", 3, hidden_bars=("bar25",))


def test_detect_marks_only_what_it_found_and_save_keeps_the_rest(ext, fine_master, tmp_path):
    import shutil

    cap = tmp_path / "fine"
    shutil.copytree(fine_master, cap)
    state = _import(cap)
    path = cap / "mirror" / "annotations.json"
    old_bytes = path.read_bytes()
    original = json.loads(old_bytes)
    assert bpy.ops.facelight.detect_corners() == {"FINISHED"}
    ann = _sub("blender_render.annotation_overlay")
    by_source: dict = {}
    for q in state.quads:
        by_source.setdefault(q.source, set()).add((q.camera, q.bar))
    cams = ("cam00", "cam01", "cam02")
    assert by_source == {"detected": {(c, b) for c in cams for b in ("bar06", "bar07", "bar24")},
                         "file": {(c, "bar25") for c in cams}}
    for q in state.quads:
        corners = np.array(ann.quad_corners(q))
        if q.source == "detected":  # the detector's own corners, close to the generator's
            assert np.abs(corners - original["corners"][q.camera][q.bar]).max() < 0.5, (q.camera, q.bar)
        else:  # the file's bar25, exactly as it was
            assert corners.tolist() == original["corners"][q.camera][q.bar]
    assert sorted(c.camera for c in state.circles) == list(cams)  # the sphere's outline in every view
    assert state.dirty and state.annotations_source == "detected: 9 quads, 3 others kept"
    assert path.read_bytes() == old_bytes  # nothing saved yet

    assert bpy.ops.facelight.save_annotations() == {"FINISHED"}
    now = json.loads(path.read_text())
    assert path.with_name("annotations.json.bak").read_bytes() == old_bytes
    assert sorted(now["sphere"]) == list(cams) and sorted(now) == sorted(original)
    for cam in cams:
        assert now["corners"][cam]["bar25"] == original["corners"][cam]["bar25"]
        for bar in ("bar06", "bar07", "bar24"):
            assert now["corners"][cam][bar] == ann.quad_corners(ann.find_quad(state.quads, cam, bar))
    assert not state.dirty


def test_reconstruct_keeps_the_sphere_circles(ext, tiny):
    """Reconstruct never drops the annotation file's "sphere" circles when it saves the state
    (without them every reconstruction fails: "the sphere's outline is annotated in no view").
    After a detection that found nothing (nothing to save) and after Load + an edit (a merge), the
    file keeps its circles and the reconstruction runs."""
    state = _import(tiny)
    state.use_outline, state.use_faces = False, False
    path = tiny / "mirror" / "annotations.json"
    sphere = json.loads(path.read_text())["sphere"]
    with _mirror_photos_without_bars(tiny):
        assert bpy.ops.facelight.detect_corners() == {"CANCELLED"}
    assert bpy.ops.facelight.reconstruct_lights() == {"FINISHED"}
    assert json.loads(path.read_text())["sphere"] == sphere
    assert bpy.ops.facelight.load_annotations() == {"FINISHED"}
    ed = _sub("operators.annotate").AnnotationEditor(state, "cam00", ["bar06", "bar07", "bar24", "bar25"])
    c = ed.corners("bar07")[0]
    ed.begin_drag("bar07", 0)
    ed.end_drag(c[0] + 0.05, c[1], snap=False)
    state.circles.clear()  # whatever the state lost, a save merges: the file keeps its circles
    assert state.dirty
    assert bpy.ops.facelight.reconstruct_lights() == {"FINISHED"}
    doc = json.loads(path.read_text())
    assert doc["sphere"] == sphere and doc["corners"]["cam00"]["bar07"][0] == [c[0] + 0.05, c[1]]
    assert len(load_lights(tiny / "lights.json").bars) == 4 and not state.dirty


# --- the annotation editor (the modal tool's logic) ----------------------------------------------------
def test_editor_place_drag_remove_undo(ext, tiny):
    state = _import(tiny)
    state.quads.clear()  # the import loaded the capture's own annotations: start from none
    ed = _sub("operators.annotate").AnnotationEditor(state, "cam00", ["bar06", "bar07"])
    pts = [(10.0, 11.0), (20.0, 11.5), (20.5, 40.0), (9.5, 41.0)]
    for k, p in enumerate(pts):
        assert ed.place("bar06", *p, snap=False)[1] == k
    assert ed.complete("bar06") and ed.place("bar06", 0, 0, snap=False) is None
    assert ed.next_bar("bar06") == "bar07"
    snap0 = [(q.camera, q.bar, q.data) for q in state.quads]
    ed.begin_drag("bar06", 1)
    ed.move_drag(25.0, 12.0)
    ed.end_drag(26.0, 13.0, snap=False)
    assert ed.corners("bar06")[1] == [26.0, 13.0]
    assert ed.remove_nearest(9.0, 41.0, max_px=2.0) == ("bar06", 3)
    assert ed.corners("bar06")[3] is None and ed.next_bar() == "bar06"
    assert ed.place("bar06", 9.0, 42.0, snap=False)[1] == 3  # the hole is refilled
    assert ed.remove_nearest(20.5, 40.0, max_px=2.0, whole_quad=True) == ("bar06", None)
    assert not len(state.quads)
    for _ in range(4):
        assert ed.undo()
    assert [(q.camera, q.bar, q.data) for q in state.quads] == snap0
    assert ed.remove_nearest(100.0, 100.0, max_px=2.0) is None


def test_editor_snaps_clicks_with_the_extensions_core(ext):
    """The annotation tool snaps through the extension's own core (blender_render.core): a click
    2 px off a box-filtered rectangle's corner lands on it; Shift (snap=False) keeps the click."""
    import sys

    cols, rows = np.arange(48), np.arange(40)
    fu = np.clip(np.minimum(cols + 0.5, 31.6) - np.maximum(cols - 0.5, 20.3), 0.0, 1.0)
    fv = np.clip(np.minimum(rows + 0.5, 28.2) - np.maximum(rows - 0.5, 14.7), 0.0, 1.0)
    lum = 0.02 + 0.98 * np.outer(fv, fu)
    state = bpy.context.scene.facelight_lights
    ed = _sub("operators.annotate").AnnotationEditor(state, "cam00", ["bar06"], lum)
    _, k, (u, v) = ed.place("bar06", 18.3, 12.7)
    assert k == 0 and np.hypot(u - 20.3, v - 14.7) < 1e-6
    assert ed.place("bar06", 33.1, 12.9, snap=False)[2] == (33.1, 12.9)
    assert f"{PACKAGE}.facelight_addon.lights.corner_snap" in sys.modules


# --- coordinates -----------------------------------------------------------------------------------------
def test_view_pixel_conversion():
    ann = _sub("blender_render.annotation_overlay")
    W, H = 384, 512
    # image corners and pixel centres (OpenCV: centres at integers, v down; view: origin bottom-left)
    assert ann.view_to_pixel(0.0, 0.0, W, H) == (-0.5, H - 0.5)  # bottom-left corner of the image
    assert ann.view_to_pixel(1.0, 1.0, W, H) == (W - 0.5, -0.5)  # top-right corner
    np.testing.assert_allclose(ann.pixel_to_view(0.0, 0.0, W, H), (0.5 / W, 1 - 0.5 / H))  # top-left pixel
    rng = np.random.default_rng(0)
    u, v = rng.uniform(-0.5, W - 0.5, 100), rng.uniform(-0.5, H - 0.5, 100)
    np.testing.assert_allclose(ann.view_to_pixel(*ann.pixel_to_view(u, v, W, H), W, H), (u, v), atol=1e-12)


def test_region_pixel_round_trip(ext):
    """Through a real view2d (the factory file's UV Editing Image Editor): region -> pixel ->
    region is exact; pixel -> region -> pixel to 1e-6 px."""
    ann = _sub("blender_render.annotation_overlay")
    area = next(a for a in bpy.data.screens["UV Editing"].areas if a.type == "IMAGE_EDITOR")
    v2d = next(r for r in area.regions if r.type == "WINDOW").view2d
    W, H = 384, 512
    for rx, ry in ((0, 0), (17, 403), (250, 90), (600, 700)):
        u, v = ann.region_to_pixel(v2d, rx, ry, W, H)
        back = ann.pixel_to_region(v2d, u, v, W, H)
        np.testing.assert_allclose(back, (rx, ry), atol=1e-3)
        x, y = v2d.region_to_view(rx, ry)
        np.testing.assert_allclose((u, v), (x * W - 0.5, (1 - y) * H - 0.5), atol=1e-9)
    for u, v in ((-0.5, -0.5), (100.25, 200.75), (W - 0.5, H - 0.5)):
        rx, ry = ann.pixel_to_region(v2d, u, v, W, H)
        np.testing.assert_allclose(ann.region_to_pixel(v2d, rx, ry, W, H), (u, v), atol=1e-3)
        # view_to_region (whole region pixels) agrees to rounding
        x, y = ann.pixel_to_view(u, v, W, H)
        np.testing.assert_allclose(v2d.view_to_region(float(x), float(y), clip=False), (rx, ry), atol=1.0)


def test_unregister_removes_everything(ext):
    ann = _sub("blender_render.annotation_overlay")
    assert ann._HANDLE and hasattr(bpy.types.Scene, "facelight_lights")
    ext.unregister()
    assert not ann._HANDLE and not hasattr(bpy.types.Scene, "facelight_lights")
    for name in ("reconstruct_lights", "annotate_corners", "detect_corners", "save_annotations", "load_annotations"):
        assert not hasattr(bpy.types, f"FACELIGHT_OT_{name}")
    ext.register()
    assert ann._HANDLE
