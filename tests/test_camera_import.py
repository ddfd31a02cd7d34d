"""Camera importers: COLMAP (txt, bin) and OpenCV (FileStorage YAML, JSON) files written here from
known cameras are read back to 1e-9; malformed files give FaceLightError naming file and line/field.

The writers below follow the formats as their tools write them (COLMAP's format documentation;
cv::FileStorage's YAML and JSON layout) and are independent of the importer: rotations and
quaternions come from scipy's Rotation, not from the importer's own formulas.
"""

import json
import struct
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from facelight_addon.base.errors import FaceLightError  # noqa: E402
from facelight_addon.geometry.camera import Camera, look_at  # noqa: E402
from facelight_addon.io.cameras import load_cameras, load_colmap, load_opencv  # noqa: E402

COLMAP_MODEL_IDS = {"SIMPLE_PINHOLE": 0, "PINHOLE": 1, "SIMPLE_RADIAL": 2, "RADIAL": 3, "OPENCV": 4,
                    "OPENCV_FISHEYE": 5, "FULL_OPENCV": 6}


# --- ground truth -----------------------------------------------------------------------------
def _pose(seed):
    """A random world_to_camera: a camera ~1 m from the origin looking roughly at it, rolled."""
    rng = np.random.default_rng(seed)
    eye = rng.normal(size=3)
    eye *= rng.uniform(0.8, 1.5) / np.linalg.norm(eye)
    w2c = look_at(eye, rng.normal(scale=0.05, size=3), up=(0.0, 0.0, 1.0) if abs(eye[2]) < 1.2 else (0, 1, 0))
    roll = Rotation.from_rotvec([0, 0, rng.uniform(-0.4, 0.4)]).as_matrix()
    w2c[:3, :3] = roll @ w2c[:3, :3]
    w2c[:3, 3] = roll @ w2c[:3, 3]
    return w2c


def _colmap_truth(model, seed, width=2048, height=1536):
    """(model, width, height, COLMAP params) and the Camera FaceLight must produce from them."""
    rng = np.random.default_rng(seed)
    f, f2 = rng.uniform(1500, 3500), rng.uniform(1500, 3500)
    cxc, cyc = width / 2 + rng.uniform(-40, 40), height / 2 + rng.uniform(-40, 40)  # COLMAP convention
    k1, k2, p1, p2 = rng.uniform(-0.3, 0.3), rng.uniform(-0.1, 0.1), rng.uniform(-1e-3, 1e-3), rng.uniform(-1e-3, 1e-3)
    params, fx, fy, dist = {
        "SIMPLE_PINHOLE": ([f, cxc, cyc], f, f, [0, 0, 0, 0, 0]),
        "PINHOLE": ([f, f2, cxc, cyc], f, f2, [0, 0, 0, 0, 0]),
        "SIMPLE_RADIAL": ([f, cxc, cyc, k1], f, f, [k1, 0, 0, 0, 0]),
        "RADIAL": ([f, cxc, cyc, k1, k2], f, f, [k1, k2, 0, 0, 0]),
        "OPENCV": ([f, f2, cxc, cyc, k1, k2, p1, p2], f, f2, [k1, k2, p1, p2, 0]),
    }[model]
    K = [[fx, 0, cxc - 0.5], [0, fy, cyc - 0.5], [0, 0, 1]]  # COLMAP pixel centres are at +0.5
    return (model, width, height, params), K, dist


def _rig(models=("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"), ext=".png"):
    """COLMAP cameras {id: (model, w, h, params)}, images [(id, name, camera_id, w2c)], truth {name: Camera}."""
    cams, images, truth = {}, [], {}
    for n, model in enumerate(models):
        cid = 10 + 3 * n  # ids are not contiguous in COLMAP
        entry, K, dist = _colmap_truth(model, seed=n, width=2048 - 512 * (n % 2), height=1536 + 512 * (n % 2))
        cams[cid] = entry
        for j in range(2):  # two images share each camera's intrinsics
            name = f"cam{n:02d}_{j}"
            w2c = _pose(100 * n + j)
            images.append((1000 - 7 * len(images), name + ext, cid, w2c))
            truth[name] = Camera(name, entry[1], entry[2], K, w2c, dist)
    return cams, images, truth


def _qvec(R):
    x, y, z, w = Rotation.from_matrix(R).as_quat()  # scipy: scalar last
    return [w, x, y, z]


# --- COLMAP writers ---------------------------------------------------------------------------
def write_colmap_txt(folder: Path, cams, images, points=True):
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["# Camera list with one line of data per camera:",
             "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]", f"# Number of cameras: {len(cams)}"]
    for cid, (model, w, h, params) in cams.items():
        lines.append(" ".join([str(cid), model, str(w), str(h)] + [repr(float(p)) for p in params]))
    (folder / "cameras.txt").write_text("\n".join(lines) + "\n")
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)", f"# Number of images: {len(images)}, mean observations: 1"]
    for k, (iid, name, cid, w2c) in enumerate(images):
        vals = _qvec(w2c[:3, :3]) + list(w2c[:3, 3])
        lines.append(" ".join([str(iid)] + [repr(float(v)) for v in vals] + [str(cid), name]))
        # COLMAP writes an empty POINTS2D line for images without observations
        lines.append("" if (k % 2 or not points) else "1024.5 768.25 -1 12.0 13.0 7")
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    (folder / "points3D.txt").write_text("# 3D point list with one line of data per point:\n")


def write_colmap_bin(folder: Path, cams, images):
    folder.mkdir(parents=True, exist_ok=True)
    b = bytearray(struct.pack("<Q", len(cams)))
    for cid, (model, w, h, params) in cams.items():
        b += struct.pack("<iiQQ", cid, COLMAP_MODEL_IDS[model], w, h)
        b += struct.pack(f"<{len(params)}d", *params)
    (folder / "cameras.bin").write_bytes(bytes(b))
    b = bytearray(struct.pack("<Q", len(images)))
    for k, (iid, name, cid, w2c) in enumerate(images):
        b += struct.pack("<I4d3dI", iid, *_qvec(w2c[:3, :3]), *w2c[:3, 3], cid)
        b += name.encode() + b"\0"
        npts = k % 3
        b += struct.pack("<Q", npts)
        for p in range(npts):
            b += struct.pack("<ddq", 10.5 * p, 20.25, -1 if p else 42)
    (folder / "images.bin").write_bytes(bytes(b))
    (folder / "points3D.bin").write_bytes(struct.pack("<Q", 0))


# --- OpenCV writers (cv::FileStorage layout) ----------------------------------------------------
def _yaml_matrix(key, M, indent=""):
    M = np.atleast_2d(np.asarray(M, dtype=np.float64))
    vals = [f"{v:.16e}" for v in M.ravel()]
    rows = [", ".join(vals[i:i + 3]) for i in range(0, len(vals), 3)]  # OpenCV wraps long data
    data = (",\n" + indent + "       ").join(rows)
    return [f"{indent}{key}: !!opencv-matrix", f"{indent}   rows: {M.shape[0]}", f"{indent}   cols: {M.shape[1]}",
            f"{indent}   dt: d", f"{indent}   data: [ {data} ]"]


def _camera_fields_yaml(cam, indent, pose="R", names=("camera_matrix", "distortion_coefficients"), size="wh"):
    out = []
    if size == "wh":
        out += [f"{indent}image_width: {cam.width}", f"{indent}image_height: {cam.height}"]
    elif size == "size":
        out += [f"{indent}image_size: [ {cam.width}, {cam.height} ]"]
    out += _yaml_matrix(names[0], cam.K, indent)
    out += _yaml_matrix(names[1], cam.distortion.reshape(1, 5), indent)
    if pose == "R":
        out += _yaml_matrix("R", cam.R, indent) + _yaml_matrix("T", cam.t.reshape(3, 1), indent)
    elif pose == "rvec":
        rvec = Rotation.from_matrix(cam.R).as_rotvec()
        out += _yaml_matrix("rvec", rvec.reshape(3, 1), indent) + _yaml_matrix("tvec", cam.t.reshape(3, 1), indent)
    return out


def write_opencv_yaml(path: Path, cams, layout="nested", pose="R"):
    lines = ["%YAML:1.0", "---", 'calibration_time: "Mon 03 Mar 2025 10:12:13 CET"  # written by the test']
    if layout == "single":
        lines += _camera_fields_yaml(cams[0], "", pose)
    elif layout == "nested":
        for n, cam in enumerate(cams):
            lines.append(f"{cam.name}:")
            lines += _camera_fields_yaml(cam, "   ", pose, size="size" if n % 2 else "wh",
                                         names=("K", "D") if n % 2 else ("camera_matrix", "distortion_coefficients"))
    elif layout == "list":
        lines.append("cameras:")
        for cam in cams:
            lines.append("   -")
            lines.append(f'      name: "{cam.name}"')
            lines += _camera_fields_yaml(cam, "      ", pose)
    lines.append("avg_reprojection_error: 2.1e-01")
    path.write_text("\n".join(lines) + "\n")


def _json_matrix(M):
    M = np.atleast_2d(np.asarray(M, dtype=np.float64))
    return {"type_id": "opencv-matrix", "rows": M.shape[0], "cols": M.shape[1], "dt": "d",
            "data": [float(v) for v in M.ravel()]}


def write_opencv_json(path: Path, cams, style="filestorage"):
    doc = {}
    for cam in cams:
        if style == "filestorage":
            entry = {"image_width": cam.width, "image_height": cam.height, "camera_matrix": _json_matrix(cam.K),
                     "distortion_coefficients": _json_matrix(cam.distortion), "R": _json_matrix(cam.R),
                     "T": _json_matrix(cam.t.reshape(3, 1))}
        else:  # plain nested lists, Rodrigues vector
            entry = {"image_size": [cam.width, cam.height], "K": cam.K.tolist(), "D": cam.distortion.tolist(),
                     "rvec": Rotation.from_matrix(cam.R).as_rotvec().tolist(), "tvec": cam.t.tolist()}
        doc[cam.name] = entry
    path.write_text(json.dumps(doc, indent=4))


# --- comparisons ------------------------------------------------------------------------------
def _assert_same(got, truth, tol=1e-9):
    assert got.name == truth.name
    assert (got.width, got.height) == (truth.width, truth.height)
    assert np.max(np.abs(got.K - truth.K)) / truth.K[0, 0] < tol, (got.K, truth.K)
    assert np.max(np.abs(got.distortion - truth.distortion)) < tol
    assert np.max(np.abs(got.world_to_camera - truth.world_to_camera)) < tol


def _assert_rig(cams, truth):
    assert [c.name for c in cams] == sorted(truth)
    for c in cams:
        _assert_same(c, truth[c.name])


def _opencv_rig(n=3):
    rng = np.random.default_rng(7)
    out = []
    for k in range(n):
        fx = rng.uniform(1500, 3000)
        K = [[fx, 0, rng.uniform(900, 1100)], [0, fx * rng.uniform(0.98, 1.02), rng.uniform(700, 800)], [0, 0, 1]]
        dist = [rng.uniform(-0.3, 0.1), rng.uniform(-0.1, 0.2), rng.uniform(-1e-3, 1e-3), rng.uniform(-1e-3, 1e-3),
                rng.uniform(-0.1, 0.1)]
        out.append(Camera(f"cam{k:02d}", 2048 - 256 * k, 1536 + 128 * k, K, _pose(50 + k), dist))
    return out


# --- COLMAP -----------------------------------------------------------------------------------
def test_colmap_txt_round_trip(tmp_path):
    cams, images, truth = _rig()
    write_colmap_txt(tmp_path / "sparse", cams, images)
    _assert_rig(load_colmap(tmp_path / "sparse"), truth)
    # any file of the model, the project folder (sparse/0 below it) and the dispatcher agree
    _assert_rig(load_colmap(tmp_path / "sparse" / "images.txt"), truth)
    _assert_rig(load_cameras(tmp_path / "sparse" / "cameras.txt"), truth)


def test_colmap_bin_round_trip(tmp_path):
    cams, images, truth = _rig(ext=".jpg")
    write_colmap_bin(tmp_path / "sparse" / "0", cams, images)
    _assert_rig(load_colmap(tmp_path / "sparse" / "0"), truth)
    _assert_rig(load_cameras(tmp_path), truth)  # finds sparse/0


def test_colmap_prefers_binary(tmp_path):
    cams, images, truth = _rig(models=("PINHOLE",))
    write_colmap_bin(tmp_path, cams, images)
    other = {cid: (m, w, h, [p * 1.1 for p in params]) for cid, (m, w, h, params) in cams.items()}
    write_colmap_txt(tmp_path, other, images)
    _assert_rig(load_colmap(tmp_path), truth)


def test_colmap_pixel_centre_convention(tmp_path):
    """A COLMAP principal point at (W/2, H/2) is the image centre, OpenCV ((W-1)/2, (H-1)/2); and a
    point COLMAP projects to (uc, vc) is at (uc - 0.5, vc - 0.5) in FaceLight pixels."""
    w, h, f, k = 1000, 800, 1200.0, -0.08
    cams = {1: ("SIMPLE_RADIAL", w, h, [f, w / 2, h / 2, k])}
    w2c = _pose(3)
    write_colmap_txt(tmp_path, cams, [(1, "c.png", 1, w2c)])
    (cam,) = load_colmap(tmp_path)
    assert cam.K[0, 2] == (w - 1) / 2 and cam.K[1, 2] == (h - 1) / 2
    X = cam.center + 1.3 * cam.R[2] + 0.2 * cam.R[0] - 0.15 * cam.R[1]
    Xc = w2c[:3, :3] @ X + w2c[:3, 3]
    x, y = Xc[:2] / Xc[2]
    r2 = x * x + y * y
    u_colmap = np.array([f * x * (1 + k * r2) + w / 2, f * y * (1 + k * r2) + h / 2])  # COLMAP's projection
    assert np.allclose(cam.project(X), u_colmap - 0.5, atol=1e-9)


def test_colmap_names_and_spaces(tmp_path):
    cams, _, _ = _rig(models=("PINHOLE",))
    images = [(5, "left view/cam 01.tif", 10, _pose(1)), (2, "right/cam02.png", 10, _pose(2)), (9, "noext", 10, _pose(3))]
    write_colmap_txt(tmp_path, cams, images)
    assert [c.name for c in load_colmap(tmp_path)] == ["left view/cam 01", "noext", "right/cam02"]


def _err(fn, *args):
    with pytest.raises(FaceLightError) as info:
        fn(*args)
    return info.value


@pytest.mark.parametrize("model", ["FULL_OPENCV", "OPENCV_FISHEYE"])
def test_colmap_unsupported_model_is_named(tmp_path, model):
    n = {"FULL_OPENCV": 12, "OPENCV_FISHEYE": 8}[model]
    cams = {3: (model, 640, 480, [500.0, 500.0, 320.0, 240.0] + [0.01] * (n - 4))}
    write_colmap_txt(tmp_path / "t", cams, [(1, "a.png", 3, np.eye(4))])
    write_colmap_bin(tmp_path / "b", cams, [(1, "a.png", 3, np.eye(4))])
    e = _err(load_colmap, tmp_path / "t")
    assert model in str(e) and e.where == f"{tmp_path / 't' / 'cameras.txt'}:4"
    e = _err(load_colmap, tmp_path / "b")
    assert model in str(e) and "cameras.bin: byte 8" in e.where


def test_colmap_unused_unsupported_camera_is_ignored(tmp_path):
    cams, images, truth = _rig(models=("OPENCV",))
    cams[99] = ("FULL_OPENCV", 640, 480, [500.0] * 12)
    write_colmap_bin(tmp_path, cams, images)
    _assert_rig(load_colmap(tmp_path), truth)


def _colmap_txt_case(tmp_path, edit_cameras=None, edit_images=None):
    cams, images, _ = _rig(models=("PINHOLE", "OPENCV"))
    write_colmap_txt(tmp_path, cams, images)
    for name, edit in (("cameras.txt", edit_cameras), ("images.txt", edit_images)):
        if edit:
            lines = (tmp_path / name).read_text().split("\n")
            edit(lines)
            (tmp_path / name).write_text("\n".join(lines))
    return _err(load_colmap, tmp_path)


def test_colmap_txt_malformed(tmp_path):
    def short_params(lines):  # line 4: first camera, drop a parameter
        lines[3] = lines[3].rsplit(" ", 1)[0]

    e = _colmap_txt_case(tmp_path / "a", edit_cameras=short_params)
    assert e.where.endswith("cameras.txt:4") and "PINHOLE" in str(e) and "4 parameters" in str(e)

    def bad_width(lines):
        tok = lines[4].split()
        tok[2] = "wide"
        lines[4] = " ".join(tok)

    e = _colmap_txt_case(tmp_path / "b", edit_cameras=bad_width)
    assert e.where.endswith("cameras.txt:5") and "WIDTH" in str(e)

    def bad_quaternion(lines):  # line 7: third image line (header 4 lines, 2 lines per image)
        tok = lines[8].split()
        tok[1:5] = ["0", "0", "0", "0"]
        lines[8] = " ".join(tok)

    e = _colmap_txt_case(tmp_path / "c", edit_images=bad_quaternion)
    assert e.where.endswith("images.txt:9") and "QW QX QY QZ" in str(e)

    def nan_translation(lines):
        tok = lines[4].split()
        tok[5] = "x1.0"
        lines[4] = " ".join(tok)

    e = _colmap_txt_case(tmp_path / "d", edit_images=nan_translation)
    assert e.where.endswith("images.txt:5") and "TX TY TZ" in str(e)

    def unknown_camera(lines):
        tok = lines[6].split()
        tok[8] = "4242"
        lines[6] = " ".join(tok)

    e = _colmap_txt_case(tmp_path / "e", edit_images=unknown_camera)
    assert e.where.endswith("images.txt:7") and "4242" in str(e)

    def truncated_image_line(lines):
        lines[4] = " ".join(lines[4].split()[:6])

    e = _colmap_txt_case(tmp_path / "f", edit_images=truncated_image_line)
    assert e.where.endswith("images.txt:5") and "NAME" in str(e)

    def duplicate_name(lines):
        tok = lines[6].split()
        tok[9] = lines[4].split()[9].replace(".png", ".jpg")  # same camera name, other extension
        lines[6] = " ".join(tok)

    e = _colmap_txt_case(tmp_path / "g", edit_images=duplicate_name)
    assert e.where.endswith("images.txt:7") and "cam00_0" in str(e)

    (tmp_path / "h").mkdir()
    (tmp_path / "h" / "cameras.txt").write_text("")
    e = _err(load_colmap, tmp_path / "h")
    assert "images.txt" in str(e) and str(tmp_path / "h") in e.where


def test_colmap_bin_malformed(tmp_path):
    cams, images, _ = _rig(models=("PINHOLE",))
    write_colmap_bin(tmp_path, cams, images)
    good_c, good_i = (tmp_path / "cameras.bin").read_bytes(), (tmp_path / "images.bin").read_bytes()

    (tmp_path / "cameras.bin").write_bytes(good_c[:-5])
    e = _err(load_colmap, tmp_path)
    assert "truncated" in str(e) and "cameras.bin: byte 32" in e.where  # inside camera 10's parameters

    (tmp_path / "cameras.bin").write_bytes(good_c[:12] + struct.pack("<i", 99) + good_c[16:])
    e = _err(load_colmap, tmp_path)
    assert "model id 99" in str(e) and "cameras.bin: byte 8" in e.where

    (tmp_path / "cameras.bin").write_bytes(good_c)
    (tmp_path / "images.bin").write_bytes(good_i + b"\0\0")
    e = _err(load_colmap, tmp_path)
    assert "unexpected bytes" in str(e) and "images.bin" in e.where

    (tmp_path / "images.bin").write_bytes(good_i[:75])  # count (8) + record (64), then cut inside the name
    e = _err(load_colmap, tmp_path)
    assert "name" in str(e) and "images.bin: byte" in e.where

    (tmp_path / "images.bin").write_bytes(struct.pack("<Q", 2 ** 40))
    e = _err(load_colmap, tmp_path)
    assert "image count" in str(e)


# --- OpenCV -----------------------------------------------------------------------------------
@pytest.mark.parametrize("layout,pose", [("nested", "R"), ("nested", "rvec"), ("list", "R"), ("list", "rvec")])
def test_opencv_yaml_round_trip(tmp_path, layout, pose):
    rig = _opencv_rig()
    path = tmp_path / "calib.yml"
    write_opencv_yaml(path, rig, layout=layout, pose=pose)
    got = load_opencv(path)
    assert [c.name for c in got] == [c.name for c in rig]
    for g, t in zip(got, rig):
        _assert_same(g, t)
    _assert_rig(load_cameras(path), {c.name: c for c in rig})


def test_opencv_yaml_single_camera_without_pose(tmp_path):
    """The file cv::calibrateCamera samples write: one camera, no extrinsics -> identity pose,
    named after the file."""
    cam = _opencv_rig(1)[0]
    path = tmp_path / "left_cam.yaml"
    write_opencv_yaml(path, [cam], layout="single", pose=None)
    (got,) = load_opencv(path)
    _assert_same(got, Camera("left_cam", cam.width, cam.height, cam.K, np.eye(4), cam.distortion))


def test_opencv_yaml_4_and_8_coefficients(tmp_path):
    text = """%YAML:1.0
---
image_width: 640
image_height: 480
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 5.0e+02, 0., 3.195e+02, 0., 5.0e+02, 2.395e+02, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 8
   dt: d
   data: [ -1.0e-01, 2.0e-02, 1.0e-03, -2.0e-03, 5.0e-03, 0., 0., 0. ]
"""
    (tmp_path / "a.yml").write_text(text)
    (cam,) = load_opencv(tmp_path / "a.yml")
    assert np.array_equal(cam.distortion, [-0.1, 0.02, 0.001, -0.002, 0.005])
    (tmp_path / "b.yml").write_text(text.replace("cols: 8", "cols: 4").replace(", 5.0e-03, 0., 0., 0.", ""))
    (cam,) = load_opencv(tmp_path / "b.yml")
    assert np.array_equal(cam.distortion, [-0.1, 0.02, 0.001, -0.002, 0.0])
    (tmp_path / "c.yml").write_text(text.replace("5.0e-03, 0., 0., 0.", "5.0e-03, 0.3, 0., 0."))
    e = _err(load_opencv, tmp_path / "c.yml")
    assert e.where == f"{tmp_path / 'c.yml'}:10" and "k4" in str(e)


@pytest.mark.parametrize("style", ["filestorage", "plain"])
def test_opencv_json_round_trip(tmp_path, style):
    rig = _opencv_rig()
    path = tmp_path / "calib.json"
    write_opencv_json(path, rig, style=style)
    got = load_cameras(path)
    assert [c.name for c in got] == [c.name for c in rig]
    for g, t in zip(got, rig):
        _assert_same(g, t)


def _yaml_error(tmp_path, edit):
    rig = _opencv_rig(2)
    tmp_path.mkdir()
    path = tmp_path / "calib.yml"
    write_opencv_yaml(path, rig, layout="nested")
    lines = path.read_text().split("\n")
    edit(lines)
    path.write_text("\n".join(lines))
    return _err(load_opencv, path), lines, path


def _line_of(lines, text, start=0):
    return next(i for i in range(start, len(lines)) if text in lines[i]) + 1


def test_opencv_yaml_malformed(tmp_path):
    # missing image size (first camera: drop image_width)
    e, lines, path = _yaml_error(tmp_path / "a", lambda L: L.pop(_line_of(L, "image_width") - 1))
    assert "image size missing" in str(e) and "cam00" in str(e)
    assert e.where == f"{path}:{_line_of(lines, 'camera_matrix')}"

    # data count does not match rows x cols
    def short_data(L):
        k = _line_of(L, "   rows: 3") - 1
        L[k] = L[k].replace("3", "4")

    e, lines, path = _yaml_error(tmp_path / "b", short_data)
    assert "camera_matrix" in str(e) and "data values" in str(e)
    assert e.where == f"{path}:{_line_of(lines, 'camera_matrix')}"

    # unclosed flow sequence
    def unclosed(L):
        k = _line_of(L, " ]", _line_of(L, "distortion_coefficients")) - 1
        L[k] = L[k].replace(" ]", "")

    e, lines, path = _yaml_error(tmp_path / "c", unclosed)
    assert "unclosed '['" in str(e)
    assert e.where == f"{path}:{_line_of(lines, 'data: [', _line_of(lines, 'distortion_coefficients'))}"

    # bad indentation inside a camera
    def indent(L):
        k = _line_of(L, "image_height") - 1
        L[k] = "  " + L[k]

    e, lines, path = _yaml_error(tmp_path / "d", indent)
    assert "indentation" in str(e) and e.where == f"{path}:{_line_of(lines, 'image_height')}"

    # not a rotation
    def scale_R(L):
        k = _line_of(L, "R: !!opencv-matrix") + 3
        L[k] = L[k].replace("data: [ ", "data: [ 2")

    e, lines, path = _yaml_error(tmp_path / "e", scale_R)
    assert "rotation" in str(e) and e.where == f"{path}:{_line_of(lines, 'R: !!opencv-matrix')}"

    # rotation without translation
    def drop_T(L):
        k = _line_of(L, "T: !!opencv-matrix") - 1
        del L[k:k + 5]

    e, lines, path = _yaml_error(tmp_path / "f", drop_T)
    assert "without a translation" in str(e) and e.where == f"{path}:{_line_of(lines, 'R: !!opencv-matrix')}"

    # duplicate key
    def dup(L):
        k = _line_of(L, "image_height") - 1
        L.insert(k, L[k])

    e, lines, path = _yaml_error(tmp_path / "g", dup)
    assert "twice" in str(e) and e.where == f"{path}:{_line_of(lines, 'image_height') + 1}"

    # skewed or non-normalized K is refused where K is defined
    def not_normalized(L):
        k = _line_of(L, "camera_matrix") + 3
        L[k + 2] = L[k + 2].replace("1.0000000000000000e+00 ]", "2.0 ]")

    e, lines, path = _yaml_error(tmp_path / "h", not_normalized)
    assert "camera_matrix" in str(e) and e.where == f"{path}:{_line_of(lines, 'camera_matrix')}"


def test_opencv_json_malformed(tmp_path):
    rig = _opencv_rig(2)
    path = tmp_path / "calib.json"
    write_opencv_json(path, rig)
    doc = json.loads(path.read_text())
    del doc["cam01"]["image_height"]
    path.write_text(json.dumps(doc, indent=2))
    e = _err(load_opencv, path)
    assert "image size missing" in str(e) and "cam01" in str(e) and e.where == f"{path}: cam01.camera_matrix"

    doc = json.loads(path.read_text())
    doc["cam01"]["image_height"] = 1536
    doc["cam00"]["distortion_coefficients"]["cols"] = 4
    path.write_text(json.dumps(doc, indent=2))
    e = _err(load_opencv, path)
    assert "distortion_coefficients" in str(e) and "data values" in str(e)

    path.write_text('{"cam00": {"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],\n "image_width": 10,\n}')
    e = _err(load_opencv, path)
    assert e.where == f"{path}:3" and "JSON" in str(e)

    path.write_text('{"cam00": {"K": [[1, 0, 0], [0, 1, 0]], "image_size": [4, 3]}}')
    e = _err(load_opencv, path)
    assert "3x3" in str(e) and e.where == f"{path}: cam00.K"

    path.write_text('{"cam00": {"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "image_size": [4.5, 3]}}')
    e = _err(load_opencv, path)
    assert "positive integer" in str(e) and e.where == f"{path}: cam00.image_size"

    path.write_text('{"calibration": "none"}')
    e = _err(load_opencv, path)
    assert "no camera found" in str(e) and e.where == str(path)


def test_dispatch_errors(tmp_path):
    e = _err(load_cameras, tmp_path / "missing.yml")
    assert e.where == str(tmp_path / "missing.yml")
    (tmp_path / "c.xml").write_text("<?xml version='1.0'?><opencv_storage></opencv_storage>")
    assert "XML" in str(_err(load_cameras, tmp_path / "c.xml"))
    (tmp_path / "c.txt").write_text("fx = 1000\n")
    assert "not an OpenCV calibration" in str(_err(load_cameras, tmp_path / "c.txt"))
    (tmp_path / "empty").mkdir()
    assert "not a COLMAP sparse model" in str(_err(load_cameras, tmp_path / "empty"))
