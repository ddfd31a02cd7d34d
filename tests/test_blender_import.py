"""The capture import inside Blender (the PyPI bpy module): the extension's register(), the
import operator, the scene it builds, refusals of bad captures, and unregister().

The repository root is loaded as the package `facelight` (as Blender loads the extension, so the
relative imports between operators/, panels/, blender_render/ and facelight_addon/ resolve the
same way); Blender is reset to an empty factory file before every test.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
pytestmark = pytest.mark.blender

from facelight_addon.geometry.camera import Camera, look_at  # noqa: E402
from facelight_addon.geometry.mesh import Mesh
from facelight_addon.io.capture import save_capture  # noqa: E402
from facelight_addon.io.exr import read_exr, write_exr  # noqa: E402
from facelight_addon.io.obj import load_obj, write_obj  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

# --- a small capture written with the core's own writers ------------------------------------
W, H = 40, 30


def _cameras() -> list[Camera]:
    """cam00's Blender parameters are exact in float32 (lens 27 mm, shifts of 1/128, a signed
    permutation pose): it comes back to 1e-9. The others carry Blender's float32 rounding."""
    exact_pose = np.array([[1.0, 0, 0, 0], [0, 0, -1.0, 0], [0, 1.0, 0, 1.0], [0, 0, 0, 1]])  # at (0, -1, 0)
    cams = [Camera("cam00", 64, 48, [[48.0, 0, 32.0], [0, 48.0, 24.0], [0, 0, 1]], exact_pose)]
    for i, (x, pol) in enumerate(((0.0, 90.0), (0.4, None)), start=1):
        K = [[52.0 + 3 * i, 0.0, 19.25 + i], [0.0, 52.0 + 3 * i + 0.5 * (i == 2), 14.75 - 0.5 * i], [0.0, 0.0, 1.0]]
        cams.append(Camera(f"cam{i:02d}", W + 4 * i, H, K, look_at((x, -1.0, 0.1 * i), (0, 0, 0)),
                           [0.01 * i, 0, 0, 0, 0], pol))
    return cams


def _mesh() -> Mesh:
    """A small open box with a UV seam (4 UVs per face), world coordinates as they are."""
    v = np.array([[x, y, z] for z in (-0.1, 0.1) for y in (-0.05, 0.05) for x in (-0.08, 0.08)], dtype=np.float64)
    v += np.array([0.01, 0.02, 0.03])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4)]
    faces, face_uvs, uvs = [], [], []
    for q, quad in enumerate(quads):
        base = len(uvs)
        uvs += [[0.2 * q, 0.0], [0.2 * q + 0.19, 0.0], [0.2 * q + 0.19, 0.9], [0.2 * q, 0.9]]
        faces += [(quad[0], quad[1], quad[2]), (quad[0], quad[2], quad[3])]
        face_uvs += [(base, base + 1, base + 2), (base, base + 2, base + 3)]
    return Mesh(v, np.array(faces), np.array(uvs, dtype=np.float64), np.array(face_uvs))


def write_capture(folder: Path, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    cams = _cameras()
    bars = [{"name": f"bar{i:02d}", "width": 0.06, "height": 0.6 - 0.1 * i,
             "polarizer_axis": "width" if i % 2 == 0 else None} for i in range(4)]
    frames = {"all_on": "all", "pair01": ["bar00", "bar01"]}
    mirror, frame_images = {}, {f: {} for f in frames}
    for c in cams:
        rel = f"mirror/{c.name}.exr"
        write_exr(folder / rel, rng.random((c.height, c.width, 3)).astype(np.float32) * 8.0)
        mirror[c.name] = rel
        for f in frames:
            rel = f"frames/{f}/{c.name}.exr"
            # half pixels, a bright top row: row order mistakes cannot hide
            img = rng.random((c.height, c.width, 3))
            img[0] += 5.0
            write_exr(folder / rel, img, half=True)
            frame_images[f][c.name] = rel
    write_obj(folder / "geometry/face.obj", _mesh())
    doc = {
        "format": "facelight-capture", "version": 1,
        "cameras": [c.to_dict() for c in cams],
        "bars": bars,
        "mirror_sphere": {"radius": 0.03, "images": mirror, "annotations": None},
        "mesh": "geometry/face.obj",
        "frames": [{"name": f, "lights_on": on, "images": frame_images[f]} for f, on in frames.items()],
        "ground_truth": None,
    }
    save_capture(doc, folder)
    return folder


@pytest.fixture(scope="session")
def capture_dir(tmp_path_factory) -> Path:
    return write_capture(tmp_path_factory.mktemp("capture") / "subject01")


def _doc(folder: Path) -> dict:
    return json.loads((folder / "capture.json").read_text())


def _state() -> tuple:
    return tuple(sorted(x.name for x in coll) for coll in (
        bpy.data.objects, bpy.data.collections, bpy.data.meshes, bpy.data.cameras, bpy.data.images))


# --- the import ------------------------------------------------------------------------------
def test_import_builds_the_capture(ext, capture_dir):
    from facelight_under_test.blender_render.cameras import read_camera

    t0 = time.perf_counter()
    assert bpy.ops.facelight.import_capture(filepath=str(capture_dir / "capture.json")) == {"FINISHED"}
    seconds = time.perf_counter() - t0
    doc = _doc(capture_dir)
    scene = bpy.context.scene

    root = bpy.data.collections["FaceLight subject01"]
    assert root.name in scene.collection.children
    assert [c.name for c in root.children] == ["Cameras", "Mesh", "Lights", "Mirror Sphere"]
    kids = {c.name: c for c in root.children}

    # cameras: exact intrinsics and pose back through Blender's own camera settings
    assert sorted(o.name for o in kids["Cameras"].objects) == [c["name"] for c in doc["cameras"]]
    for c in doc["cameras"]:
        obj = bpy.data.objects[c["name"]]
        assert obj.type == "CAMERA"
        back = read_camera(obj, scene)
        K = np.array(c["K"])
        # Blender keeps lens, shift and matrix_world in float32: ~1e-7 relative in general,
        # exact (to 1e-9) when those parameters are representable (cam00)
        tol = 1e-9 if c["name"] == "cam00" else 1e-6
        assert np.max(np.abs(back.K - K)) / K[0, 0] < tol, (c["name"], back.K - K)
        np.testing.assert_allclose(back.world_to_camera, np.array(c["world_to_camera"]), atol=1e-6)
        np.testing.assert_array_equal(back.distortion, np.array(c["distortion"]))
        assert (back.width, back.height) == (c["width"], c["height"])
        assert obj["facelight_cross_polarized"] is (c["polarizer"] is not None)
        # all-on photo behind the camera
        assert obj.data.show_background_images
        assert obj.data.background_images[0].image["facelight_frame"] == "all_on"
        assert obj.data.background_images[0].image["facelight_camera"] == c["name"]

    # mesh: the OBJ's vertices in order (float32), triangles, and UVs per corner
    mesh = load_obj(capture_dir / "geometry/face.obj")
    (obj,) = kids["Mesh"].objects
    me = obj.data
    assert len(me.vertices) == mesh.n_vertices and len(me.polygons) == mesh.n_faces
    co = np.empty(3 * len(me.vertices), dtype=np.float32)
    me.vertices.foreach_get("co", co)
    np.testing.assert_array_equal(co.reshape(-1, 3), mesh.vertices.astype(np.float32))
    loops = np.empty(len(me.loops), dtype=np.int32)
    me.loops.foreach_get("vertex_index", loops)
    np.testing.assert_array_equal(loops.reshape(-1, 3), mesh.faces)
    uv = np.empty(2 * len(me.loops), dtype=np.float32)
    me.uv_layers.active.data.foreach_get("uv", uv)
    np.testing.assert_array_equal(uv.reshape(-1, 2), mesh.uvs[mesh.face_uvs].reshape(-1, 2).astype(np.float32))
    assert np.allclose(np.array(obj.matrix_world), np.eye(4))  # no axis conversion

    # LED bars: one uncalibrated placeholder per bar, named by the bar, with its size
    bars = {o.name: o for o in kids["Lights"].objects}
    assert sorted(bars) == [b["name"] for b in doc["bars"]]
    for b in doc["bars"]:
        o = bars[b["name"]]
        assert o.type == "EMPTY" and o["width"] == b["width"] and o["height"] == b["height"]
        assert o["facelight_calibrated"] is False
    xs = [bars[b["name"]].location.x for b in doc["bars"]]
    assert xs == sorted(xs) and len({round(bars[n].location.z, 9) for n in bars}) == 1  # a row
    assert len(kids["Mirror Sphere"].objects) == 0

    # scene status
    props = scene.facelight
    assert props.capture_path == str(capture_dir.resolve()) and props.capture_name == "subject01"
    assert (props.n_cameras, props.n_polarized, props.n_bars, props.n_frames, props.n_mirror_photos) == (3, 1, 4, 2, 3)
    assert props.n_photos == 9 and props.status == "Imported"
    assert not props.has_annotations and not props.has_lights and not props.has_maps
    assert scene.camera.name == "cam00"
    print(f"\nimport of the test capture: {seconds:.3f} s")


def test_photos_match_the_exr_files(ext, capture_dir):
    from facelight_under_test.blender_render import images

    bpy.ops.facelight.import_capture(filepath=str(capture_dir))  # the folder works too
    doc = _doc(capture_dir)
    expected = [("mirror_sphere", cam, rel) for cam, rel in doc["mirror_sphere"]["images"].items()]
    expected += [(f["name"], cam, rel) for f in doc["frames"] for cam, rel in f["images"].items()]
    key = bpy.context.scene.facelight.capture_path
    assert len(images.capture_photos(key)) == len(expected)
    for frame, cam, rel in expected:
        img = images.find_photo(key, cam, frame)
        assert img is not None and img.name == f"{frame}/{cam}"
        ref = read_exr(capture_dir / rel)
        assert tuple(img.size) == (ref.shape[1], ref.shape[0])
        px = images.image_pixels(img)  # row 0 = top, like read_exr
        np.testing.assert_array_equal(px[..., :3], ref)
        np.testing.assert_array_equal(px[..., 3], 1.0)


def test_image_from_array_round_trip(ext):
    from facelight_under_test.blender_render import images

    a = np.random.default_rng(1).random((5, 7, 3)).astype(np.float32)
    img = images.image_from_array("probe", a, non_color=True)
    assert tuple(img.size) == (7, 5) and img.colorspace_settings.name == "Non-Color"
    np.testing.assert_array_equal(images.image_pixels(img)[..., :3], a)


def test_import_again_replaces_the_capture(ext, capture_dir):
    """A scene holds one capture: importing again replaces the tree, with the same names (no .001)
    and no second copy of anything (tests/test_blender_state.py: another capture, results cleared)."""
    assert bpy.ops.facelight.import_capture(filepath=str(capture_dir)) == {"FINISHED"}
    once = _state()
    assert bpy.ops.facelight.import_capture(filepath=str(capture_dir)) == {"FINISHED"}
    assert _state() == once
    roots = [c for c in bpy.data.collections if c.name.startswith("FaceLight subject01")]
    assert [r.name for r in roots] == ["FaceLight subject01"] == [bpy.context.scene.facelight.collection.name]
    assert len(roots[0].children) == 4
    for cam in roots[0].children["Cameras"].objects:  # the backgrounds show the new photos
        assert cam.data.background_images[0].image == bpy.data.images[f"all_on/{cam.name}"]


# --- refusals --------------------------------------------------------------------------------
def _refused(path) -> str:
    before = _state()
    with pytest.raises(RuntimeError) as err:
        bpy.ops.facelight.import_capture(filepath=str(path))
    assert _state() == before, "a refused import must create nothing"
    assert bpy.context.scene.facelight.capture_path == ""
    return str(err.value)


def test_malformed_json_is_refused(ext, capture_dir, tmp_path):
    bad = tmp_path / "broken"
    shutil.copytree(capture_dir, bad)
    (bad / "capture.json").write_text('{"format": "facelight-capture", "version": 1, "cameras": [')
    msg = _refused(bad / "capture.json")
    assert "Capture refused: 1 problem" in msg
    assert "capture.json" in msg and "JSON" in msg.upper()


def test_missing_image_is_refused_with_the_validators_message(ext, capture_dir, tmp_path):
    from facelight_addon.io.capture import validate_capture

    bad = tmp_path / "missing"
    shutil.copytree(capture_dir, bad)
    (bad / "frames/pair01/cam01.exr").unlink()
    problems = [p for p in validate_capture(bad) if p.severity == "error"]
    assert problems
    msg = _refused(bad)
    for p in problems:
        assert str(p) in msg
    assert "frames/pair01/cam01.exr" in msg


def test_every_problem_is_reported_up_to_a_cap(ext, capture_dir, tmp_path):
    bad = tmp_path / "many"
    shutil.copytree(capture_dir, bad)
    for f in (bad / "frames").rglob("*.exr"):
        f.unlink()
    msg = _refused(bad)
    assert "Capture refused: 6 problems" in msg.splitlines()[0]  # the summary comes first
    assert len([line for line in msg.splitlines() if "not found" in line]) == 6  # under the cap: all

    from facelight_under_test.operators.capture import MAX_REPORTED, report_problems

    from facelight_addon.io.capture import Problem

    class Op:
        reports: list = []

        def report(self, kind, text):
            self.reports.append((set(kind), text))

    op = Op()
    report_problems(op, [Problem("capture.json", f"cameras[{i}]", "is wrong") for i in range(30)], "X")
    assert op.reports[0] == ({"ERROR"}, "Capture refused: 30 problems in X")
    assert len(op.reports) == 1 + MAX_REPORTED + 1 and "18 more" in op.reports[-1][1]


def test_skewed_camera_is_refused_and_nothing_is_created(ext, capture_dir, tmp_path):
    bad = tmp_path / "skew"
    shutil.copytree(capture_dir, bad)
    doc = _doc(bad)
    doc["cameras"][1]["K"][0][1] = 0.5
    (bad / "capture.json").write_text(json.dumps(doc))
    msg = _refused(bad)
    assert "skew" in msg and "cameras[1].K" in msg


def test_a_misspelt_field_is_reported_first_and_alone(ext, tmp_path):
    """The artist's typo (`world_to_camra` in a camera of capture.json): the summary, then one
    line with the suggestion; not the annotations file's "names no camera" lines that followed
    from it. A misspelt camera name: its line first, the references to that camera after it,
    each saying why."""
    from capture_fixtures import make_capture

    cap = make_capture(tmp_path / "typo")
    doc = _doc(cap)
    doc["cameras"][0]["world_to_camra"] = doc["cameras"][0].pop("world_to_camera")
    (cap / "capture.json").write_text(json.dumps(doc))
    lines = _refused(cap).splitlines()
    assert lines == [f"Error: Capture refused: 1 problem in {cap}",
                     f"Error: {cap / 'capture.json'}: cameras[0].world_to_camra: unknown field, did you mean "
                     "'world_to_camera'? (expected the required field 'world_to_camera')"], lines

    doc["cameras"][0]["world_to_camera"] = doc["cameras"][0].pop("world_to_camra")
    doc["cameras"][0]["nmae"] = doc["cameras"][0].pop("name")
    (cap / "capture.json").write_text(json.dumps(doc))
    lines = _refused(cap).splitlines()
    assert lines[0] == f"Error: Capture refused: 1 problem (and 5 that follow from it) in {cap}"
    assert lines[1].endswith("cameras[0].nmae: unknown field, did you mean 'name'? (expected the required field "
                             "'name')")
    consequences = [(Path(line.split(": ")[1]).name, line.split(": ")[2]) for line in lines[2:]]
    assert consequences == [("capture.json", "mirror_sphere.images.camA"), ("capture.json", "frames[0].images.camA"),
                            ("capture.json", "frames[1].images.camA"), ("annotations.json", "sphere.camA"),
                            ("annotations.json", "corners.camA")], lines
    assert all("names no camera ('camA')" in line and line.endswith(" (because cameras[0] is invalid)")
               for line in lines[2:]), lines


# --- registration ----------------------------------------------------------------------------
def _facelight_classes() -> list[str]:
    names = []
    for base in (bpy.types.Operator, bpy.types.Panel, bpy.types.PropertyGroup, bpy.types.FileHandler):
        names += [c.__name__ for c in base.__subclasses__() if c.__name__.startswith("FACELIGHT_")
                  and getattr(c, "is_registered", False)]
    return names


def test_register_adds_ui_and_unregister_removes_everything(ext):
    assert hasattr(bpy.types, "FACELIGHT_PT_capture") and hasattr(bpy.types, "FACELIGHT_PT_photos")
    assert bpy.types.FACELIGHT_PT_capture.bl_category == "FaceLight"
    assert bpy.ops.facelight.import_capture.get_rna_type().name == "Import Capture"
    assert _facelight_classes()
    assert ext.menu_import in _import_menu_entries()
    ext.unregister()
    assert not hasattr(bpy.types.Scene, "facelight")
    assert not _facelight_classes()
    assert not [n for n in dir(bpy.types) if n.upper().startswith("FACELIGHT")]
    assert ext.menu_import not in _import_menu_entries()
    for name in ("FACELIGHT_PT_capture", "FACELIGHT_PT_photos", "FACELIGHT_PG_capture",
                 "FACELIGHT_OT_import_capture", "FACELIGHT_FH_capture"):
        assert not hasattr(bpy.types, name)
    assert not hasattr(bpy.ops.facelight, "import_capture") or not _op_exists("facelight.import_capture")
    ext.register()  # and again: register/unregister/register works


def _import_menu_entries() -> list:
    return list(getattr(bpy.types.TOPBAR_MT_file_import.draw, "_draw_funcs", []))


def _op_exists(idname: str) -> bool:
    mod, name = idname.split(".")
    try:
        getattr(getattr(bpy.ops, mod), name).get_rna_type()
        return True
    except KeyError:
        return False


def test_poll_explains_why(ext):
    assert bpy.ops.facelight.import_capture.poll()
    assert not bpy.ops.facelight.refresh_status.poll()
    assert not bpy.ops.facelight.view_camera.poll()


# --- undo, in a real Blender GUI (opt-in) -----------------------------------------------------
# The bpy module and `blender --background` have no undo stack (bpy.ops.ed.undo.poll() is False
# there), so undo is checked in a real Blender with a window: set FACELIGHT_BLENDER_REAL to the
# blender-real tool (../shared/tools/blender-real, needs root) to run it (about 40 s).
UNDO_SCRIPT = r'''
import sys, traceback
import bpy
REPO, CAPTURE, OUT = sys.argv[sys.argv.index("--") + 1:][:3]
log = []

def state():
    return (sorted(c.name for c in bpy.data.collections if c.name.startswith("FaceLight")),
            len(bpy.data.objects), len(bpy.data.images), bpy.context.scene.facelight.capture_name)

def step():
    try:
        win = bpy.context.window_manager.windows[0]
        with bpy.context.temp_override(window=win, area=win.screen.areas[0]):
            bpy.ops.ed.undo_push(message="before import")
            log.append(repr(state()))
            log.append(repr(bpy.ops.facelight.import_capture(filepath=CAPTURE)))
            log.append(repr(state()))
            bpy.ops.ed.undo()
            log.append(repr(state()))
    except Exception:
        log.append("ERROR " + traceback.format_exc().replace("\n", " | "))
    open(OUT, "w").write("\n".join(log) + "\n")
    bpy.ops.wm.quit_blender()

bpy.ops.preferences.extension_repo_add(name="checkout", type="LOCAL", use_custom_directory=True,
                                       custom_directory=REPO)
repo = next(r for r in bpy.context.preferences.extensions.repos if r.directory == REPO)
bpy.ops.preferences.addon_enable(module=f"bl_ext.{repo.module}.facelight")
bpy.app.timers.register(step, first_interval=2.0)
'''


def test_undo_removes_the_import_in_real_blender(tmp_path):
    import os
    import subprocess

    tool = os.environ.get("FACELIGHT_BLENDER_REAL")
    if not tool:
        pytest.skip("set FACELIGHT_BLENDER_REAL=../shared/tools/blender-real to check undo in a real Blender GUI")
    # blender-real shows only its current folder inside its chroot: put everything in tmp_path
    ext_dir = tmp_path / "repo" / "facelight"
    ext_dir.mkdir(parents=True)
    for name in ("__init__.py", "blender_manifest.toml"):
        shutil.copy2(ROOT / name, ext_dir / name)
    for name in ("operators", "panels", "blender_render", "facelight_addon"):
        shutil.copytree(ROOT / name, ext_dir / name, ignore=shutil.ignore_patterns("__pycache__"))
    capture = write_capture(tmp_path / "subject01")
    (tmp_path / "undo.py").write_text(UNDO_SCRIPT)
    out = tmp_path / "undo.txt"
    subprocess.run([tool, "shot", str(tmp_path / "undo.png"), "--factory-startup", "--python",
                    str(tmp_path / "undo.py"), "--", str(tmp_path / "repo"), str(capture), str(out)],
                   cwd=tmp_path, env={**os.environ, "SHOT_WAIT": "30"}, timeout=600, check=True,
                   capture_output=True)
    lines = out.read_text().splitlines()
    assert not any(line.startswith("ERROR") for line in lines), lines
    before, result, after_import, after_undo = (eval(line) for line in lines)  # noqa: S307 (our own file)
    assert result == {"FINISHED"}
    assert after_import[0] == ["FaceLight subject01"] and after_import[3] == "subject01"
    assert after_import[1] == before[1] + 3 + 1 + 4 and after_import[2] == before[2] + 9
    assert after_undo == before, "undo must remove the whole import"
