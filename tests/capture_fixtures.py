"""A small valid capture written from scratch (2 cameras, 2 bars, a quad mesh, EXR photos), for
tests that need a capture without rendering one."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from facelight_addon.geometry.camera import Camera, look_at
from facelight_addon.geometry.mesh import Mesh
from facelight_addon.io.exr import write_exr
from facelight_addon.io.obj import write_obj

W, H = 32, 24


def small_cameras() -> list[Camera]:
    K = [[40.0, 0.0, 15.5], [0.0, 40.0, 11.5], [0.0, 0.0, 1.0]]
    a = Camera("camA", W, H, K, look_at([-0.3, -1.0, 0.1], [0, 0, 0]))
    b = Camera("camB", W, H, K, look_at([0.3, -1.0, -0.1], [0, 0, 0]), distortion=[0.01, -0.002, 0.0, 0.0, 0.0],
               polarizer_angle_deg=90.0)
    return [a, b]


def quad_mesh() -> Mesh:
    v = np.array([[-0.1, 0.0, -0.1], [0.1, 0.0, -0.1], [0.1, 0.0, 0.1], [-0.1, 0.0, 0.1]])
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    return Mesh(v, f, uv, f.copy())


def make_capture(folder: Path) -> Path:
    """Write the capture and return its folder."""
    folder = Path(folder)
    cams = small_cameras()
    rng = np.random.default_rng(0)
    images = {}
    for sub in ("mirror", "frames/all_on", "frames/pair00"):
        for c in cams:
            rel = f"{sub}/{c.name}.exr"
            write_exr(folder / rel, rng.uniform(0.0, 2.0, (H, W, 3)).astype(np.float32))
            images.setdefault(sub, {})[c.name] = rel
    write_obj(folder / "geometry/face.obj", quad_mesh())
    (folder / "mirror/annotations.json").write_text(json.dumps({
        "version": 1,
        "sphere": {"camA": {"center": [15.0, 11.0], "radius": 8.0}},
        "corners": {"camA": {"bar00": [[10, 5], [12, 5], [12, 9], [10, 9]]}},
    }))
    doc = {
        "format": "facelight-capture",
        "version": 1,
        "cameras": [c.to_dict() for c in cams],
        "bars": [{"name": "bar00", "width": 0.06, "height": 0.6, "polarizer_axis": "width"},
                 {"name": "bar01", "width": 0.06, "height": 0.6, "polarizer_axis": "width"}],
        "mirror_sphere": {"radius": 0.03, "images": images["mirror"], "annotations": "mirror/annotations.json"},
        "mesh": "geometry/face.obj",
        "frames": [{"name": "all_on", "lights_on": "all", "images": images["frames/all_on"]},
                   {"name": "pair00", "lights_on": ["bar00", "bar01"], "images": images["frames/pair00"]}],
        "ground_truth": None,
    }
    (folder / "capture.json").write_text(json.dumps(doc, indent=1))
    return folder


def finer_capture(src: Path, dst: Path, k: int, hidden_bars: tuple[str, ...] = ()) -> Path:
    """A copy of a synthetic capture (one with gt/lights.json, e.g. `synth --preset tiny`) with
    k x k pixels per pixel: the cameras' K and sizes scaled (pixel centres at integers:
    c' = (c + 1/2) k - 1/2), the mirror photos rendered again analytically (`testing.mirror_render`, a
    dim studio so the sphere's outline shows; the bars of `hidden_bars` left out), every other
    photo repeated k x k, the annotations' corners and circles scaled. Bar reflections a few
    pixels wide: what the corner detector needs, and the tiny capture's 1 px reflections lack."""
    import shutil

    from facelight_addon.io.capture import load_capture
    from facelight_addon.io.exr import read_exr
    from facelight_addon.lights.model import load_lights
    from facelight_addon.testing.mirror_render import render_mirror_sphere

    dst = Path(dst)
    shutil.copytree(src, dst)
    doc = json.loads((dst / "capture.json").read_text())
    cap = load_capture(dst)
    gt = load_lights(cap.path(cap.ground_truth["lights"]))

    def px(p):
        return [(float(x) + 0.5) * k - 0.5 for x in p]

    cams = []
    for c in cap.cameras:
        K = c.K.copy()
        K[0, 0] *= k
        K[1, 1] *= k
        K[0, 2], K[1, 2] = px(K[:2, 2])
        cams.append(Camera(c.name, c.width * k, c.height * k, K, c.world_to_camera, c.distortion,
                           c.polarizer_angle_deg))
    doc["cameras"] = [c.to_dict() for c in cams]
    rects = [b.rect for b in gt.bars if b.name not in hidden_bars]
    for cam in cams:
        img = render_mirror_sphere(cam, gt.sphere_center, gt.sphere_radius, rects, 1.0,
                                   environment=lambda d: 0.03 + 0.02 * d[:, 2])
        write_exr(dst / doc["mirror_sphere"]["images"][cam.name], img)
    photos = [rel for f in doc["frames"] for rel in f["images"].values()]
    twin = (doc.get("ground_truth") or {}).get("noise_twin") or {}
    photos += [rel for per in (twin.get("images") or {}).values() for rel in per.values()]
    for rel in photos:
        write_exr(dst / rel, np.repeat(np.repeat(read_exr(dst / rel), k, axis=0), k, axis=1))
    ann_path = dst / doc["mirror_sphere"]["annotations"]
    ann = json.loads(ann_path.read_text())
    ann["sphere"] = {cam: {"center": px(c["center"]), "radius": c["radius"] * k} for cam, c in ann["sphere"].items()}
    ann["corners"] = {cam: {bar: [px(p) for p in quad] for bar, quad in per.items()}
                      for cam, per in ann["corners"].items()}
    ann_path.write_text(json.dumps(ann, indent=1))
    (dst / "capture.json").write_text(json.dumps(doc, indent=1))
    return dst
