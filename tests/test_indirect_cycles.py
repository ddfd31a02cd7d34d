"""The full model on a Cycles render of a V-groove: a scene FaceLight did not compose.

Two Lambertian walls of albedo 0.5 meet at a right angle (a V-groove along x, open upwards),
under two rectangular area lights, seen by four unfiltered cameras; Cycles renders it with
3 diffuse bounces, so the photos hold the light the walls send each other. The fit's model is
Lambert there (IOR 1: no Fresnel, no specular), so what separates `polarized` from `full` is the
indirect light alone: near the crease, where a wall sees the other over half its hemisphere,
`polarized` puts that light into the albedo (it overshoots), `full` recovers 0.5.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
pytestmark = [pytest.mark.blender, pytest.mark.slow]

from blender_render import synth_render as sr  # noqa: E402
from blender_render.cameras import apply_render_settings, camera_object  # noqa: E402
from facelight_addon.appearance.fit import FitOptions, run_fit  # noqa: E402
from facelight_addon.bench import fit as bf  # noqa: E402
from facelight_addon.geometry.camera import Camera, look_at, to_blender  # noqa: E402
from facelight_addon.geometry.mesh import Mesh  # noqa: E402
from facelight_addon.io.capture import load_capture  # noqa: E402
from facelight_addon.io.exr import read_exr, write_exr  # noqa: E402
from facelight_addon.io.obj import write_obj  # noqa: E402
from facelight_addon.lights.model import BarLight, Lights, Rectangle, save_lights  # noqa: E402

ALBEDO = 0.5
HALF = 0.09  # each wall's length along its slope and the groove's half length along x (m)
RADIANCE = 25.0
PX = 112
SAMPLES = 96


def groove_mesh(n=40) -> Mesh:
    """Two walls from the crease (y = z = 0) up at 45 degrees to either side (each HALF sqrt 2
    along its slope), their geometric normals into the groove; UVs side by side."""
    s = np.linspace(0.0, 1.0, n + 1)
    x = np.linspace(-HALF, HALF, n + 1)
    S, X = np.meshgrid(s, x, indexing="ij")
    verts, uvs, faces = [], [], []
    for side, u0 in ((-1.0, 0.02), (1.0, 0.52)):
        P = np.stack([X, side * S * HALF, S * HALF], -1).reshape(-1, 3)
        UV = np.stack([u0 + 0.46 * (S if side > 0 else 1 - S), 0.02 + 0.96 * (X + HALF) / (2 * HALF)], -1)
        idx = sum(len(v) for v in verts) + np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
        a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
        f = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
        verts.append(P)
        uvs.append(UV.reshape(-1, 2))
        faces.append(f)
    V, U, F = np.concatenate(verts), np.concatenate(uvs), np.concatenate(faces)
    n_f = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    inward = np.stack([np.zeros(len(F)), -np.sign(V[F].mean(axis=1)[:, 1]), np.ones(len(F))], 1)
    flip = np.einsum("ij,ij->i", n_f, inward) < 0
    F[flip] = F[flip][:, ::-1]
    return Mesh(V, F, U, F.copy())


def bar_rects():
    """Two bars 0.5-0.6 m away, aimed at the groove from either side of the x axis."""
    out = []
    for name, c in (("bar00", (-0.25, -0.15, 0.5)), ("bar01", (0.2, 0.25, 0.45))):
        c = np.array(c)
        nrm = -c / np.linalg.norm(c)  # towards the groove
        w = np.cross(nrm, [0.0, 0.0, 1.0])
        w /= np.linalg.norm(w)
        h = np.cross(nrm, w)
        out.append((name, Rectangle(c, np.stack([w, h, nrm], 1), 0.08, 0.4)))
    return out


def cameras():
    K = [[230.0, 0.0, PX / 2 - 0.5], [0.0, 230.0, PX / 2 - 0.5], [0.0, 0.0, 1.0]]
    eyes = [(0.12, -0.18, 0.5), (-0.12, 0.18, 0.5), (-0.2, -0.05, 0.45), (0.2, 0.08, 0.45)]
    return [Camera(f"cam{i:02d}", PX, PX, K, look_at(e, (0.0, 0.0, 0.04))) for i, e in enumerate(eyes)]


def render_capture(root: Path) -> Path:
    """Render every camera and frame with Cycles and write the capture (photos, mesh, lights)."""
    mesh = groove_mesh()
    cams = cameras()
    bars = bar_rects()
    frames = {"all_on": [b for b, _ in bars], "pair00": ["bar00"], "pair01": ["bar01"]}
    images = {f: {} for f in frames}
    for cam in cams:
        for fname, on in frames.items():
            scene = sr.reset_scene()
            sr.deterministic_cycles(scene, SAMPLES, seed=7, max_bounces=4, diffuse_bounces=3, glossy_bounces=0)
            obj = sr.mesh_object("groove", mesh.vertices, mesh.faces, mesh.uvs, mesh.face_uvs, scene.collection)
            mat = bpy.data.materials.new("wall")
            if not mat.node_tree:  # Blender < 5 makes materials without nodes
                mat.use_nodes = True
            nodes, links = mat.node_tree.nodes, mat.node_tree.links
            nodes.clear()
            bsdf = nodes.new("ShaderNodeBsdfDiffuse")
            bsdf.inputs["Color"].default_value = (ALBEDO, ALBEDO, ALBEDO, 1.0)
            out = nodes.new("ShaderNodeOutputMaterial")
            links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
            obj.data.materials.append(mat)
            for name, r in bars:
                if name in on:
                    m = np.eye(4)
                    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = r.width_axis, r.height_axis, -r.normal, r.center
                    sr.area_light(name, r.width, r.height, [RADIANCE] * 3, m, scene.collection)
            cobj = camera_object(cam, scene.collection)
            scene.camera = cobj
            apply_render_settings(scene, to_blender(cam))
            path = sr.render_to(scene, root / "raw" / f"{fname}_{cam.name}.exr", quiet=True)
            img = read_exr(path, ["R", "G", "B"], part="ViewLayer.Combined", layer="ViewLayer.Combined")
            rel = f"frames/{fname}/{cam.name}.exr"
            write_exr(root / rel, np.asarray(img, np.float32))
            images[fname][cam.name] = rel
    mirror = {}
    for cam in cams:  # the fit does not read the mirror photos; the capture format wants them
        rel = f"mirror/{cam.name}.exr"
        write_exr(root / rel, np.zeros((PX, PX, 3), np.float32))
        mirror[cam.name] = rel
    write_obj(root / "geometry/groove.obj", mesh)
    doc = {"format": "facelight-capture", "version": 1, "cameras": [c.to_dict() for c in cams],
           "bars": [{"name": n, "width": r.width, "height": r.height, "polarizer_axis": None} for n, r in bars],
           "mirror_sphere": {"radius": 0.03, "images": mirror},
           "mesh": "geometry/groove.obj",
           "frames": [{"name": f, "lights_on": on if f != "all_on" else "all", "images": images[f]}
                      for f, on in frames.items()],
           "ground_truth": None}
    (root / "capture.json").write_text(json.dumps(doc, indent=1))
    n_pts = 40
    lights = Lights(np.array([0.0, 0.0, 0.05]), 0.03,
                    [BarLight(n, r, r.sample_points(n_pts), np.full((n_pts, 3), RADIANCE * r.width * r.height / n_pts))
                     for n, r in bars])
    save_lights(lights, root / "lights.json")
    return root


@pytest.fixture(scope="module")
def groove(tmp_path_factory):
    return render_capture(tmp_path_factory.mktemp("groove"))


def _fit(capture, model, out, **kw):
    opts = FitOptions(model=model, resolution=256, sss=False, ior=1.0, roughness=0.45, **kw)
    return run_fit(capture, capture / "lights.json", opts, out)


def test_full_recovers_the_albedo_where_polarized_overshoots(groove, tmp_path):
    res = {m: _fit(groove, m, tmp_path / m) for m in ("polarized", "full")}
    maps = {m: bf.read_maps(tmp_path / m) for m in res}
    cap = load_capture(groove)
    op = bf.openness_image(cap, 256)
    mask = maps["full"]["mask"] > 0.5
    mask = mask if mask.ndim == 2 else mask[..., 0]
    near = mask & (op < 0.7)  # near the crease
    far = mask & (op > 0.85)  # the walls' upper parts
    assert near.sum() > 500 and far.sum() > 500, (near.sum(), far.sum())
    mean = {m: {k: float(maps[m]["diffuse"][..., :3][sel].mean()) for k, sel in (("near", near), ("far", far))}
            for m in maps}
    over = mean["polarized"]["near"] - ALBEDO
    left = mean["full"]["near"] - ALBEDO
    assert over > 0.04, mean  # polarized takes the walls' light for albedo
    assert abs(left) < 0.35 * over, mean  # full puts it back where it came from
    assert abs(mean["full"]["far"] - ALBEDO) < 0.03, mean
    for m in maps:
        for k in ("diffuse", "specular", "normal"):
            assert np.all(np.isfinite(maps[m][k])), (m, k)
    plan = {p["id"]: p for p in res["full"].report["plan"]}
    assert plan["indirect_concavities"]["texels"] > 0
