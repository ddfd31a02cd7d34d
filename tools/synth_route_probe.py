"""Per-frame renders or light groups for the principled-sss route? Cost and noise, measured.

    nice -n 10 python tools/synth_route_probe.py [--preset bench] [--camera cam00] [--pair pair06]
        [--samples 16] [--seed 0]

Renders one camera of a synthetic rig with the principled-sss material (synth.principled) in
two ways, each twice with different seeds:
- per-frame: only the pair's bars on, `--samples` spp (what the route does);
- light groups: every bar on, one light group per pair, 16 x `--samples` spp (the same cost per
  pair as 16 per-frame renders), the pair's Combined_<pair> pass.
Per way: seconds per render, and the pair photo's noise per pixel, RMS((P - Q) / sqrt 2) / mean P
over the face pixels (P, Q the two seeds' images; brighter than 5 % of the 99th percentile), so
noise^2 x seconds compares the two at equal cost. Also the per-frame render with and without
`use_persistent_data`. Figures: docs/synthetic-captures.md.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(prog="synth_route_probe.py")
    ap.add_argument("--preset", default="bench")
    ap.add_argument("--camera", default="cam00")
    ap.add_argument("--pair", default="pair06")
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    import bpy

    from blender_render import synth_render as sr
    from blender_render.cameras import apply_render_settings, camera_object
    from facelight_addon.geometry.camera import to_blender
    from facelight_addon.io.exr import read_layers
    from facelight_addon.synth import IOR, ROUGHNESS, SPECULAR_SCALE, head, maps, presets, principled
    from facelight_addon.synth import rig as rig_mod

    p = presets.get_preset(args.preset)
    rig = rig_mod.make_rig(p, args.seed)
    mesh = head.build_head_mesh(head.HeadGrid(*p.head_grid))
    gt = maps.make_maps(p.map_resolution, args.seed)
    level, _ = principled.specular_level(gt.specular, SPECULAR_SCALE)
    cam = next(c for c in rig.cameras if c.name == args.camera)
    pair_bars = dict(rig.pairs)[args.pair]
    tmp = Path(tempfile.mkdtemp(prefix="route_probe_"))

    def scene_with(groups: bool, persistent: bool):
        scene = sr.reset_scene()
        sr.deterministic_cycles(scene, args.samples, args.seed, p.max_bounces, p.diffuse_bounces, p.glossy_bounces)
        obj = sr.mesh_object("head", mesh.vertices, mesh.faces, mesh.uvs, mesh.face_uvs, scene.collection)
        obj.data.materials.append(sr.principled_sss_material(gt.diffuse, level, gt.normal_tangent, ROUGHNESS, IOR,
                                                             principled.skin_subsurface()))
        vl = scene.view_layers[sr.VIEW_LAYER]
        pair_of = {}
        if groups:
            for name, bars in rig.pairs:
                vl.lightgroups.add(name=name)
                pair_of.update({b: name for b in bars})
        lights = {b.name: sr.area_light(b.name, b.width, b.height, b.radiance, b.matrix_world(), scene.collection,
                                        pair_of.get(b.name)) for b in rig.bars}
        if not groups:
            for name, light in lights.items():
                light.hide_render = name not in pair_bars
        scene.render.use_persistent_data = persistent
        scene.camera = camera_object(cam, scene.collection)
        apply_render_settings(scene, to_blender(cam))
        return scene

    def render(scene, spp, seed, tag, layer):
        scene.cycles.samples, scene.cycles.seed = spp, seed
        t0 = time.perf_counter()
        path = sr.render_to(scene, tmp / f"{tag}_{seed}.exr", quiet=True)
        dt = time.perf_counter() - t0
        return read_layers(path, [layer])[layer].astype(np.float64), dt

    def noise(P, Q):
        lum = P.mean(-1)
        face = lum > 0.05 * np.quantile(lum[lum > 0], 0.99)
        return float(np.sqrt(np.mean((P - Q)[face] ** 2) / 2) / P[face].mean())

    rows = []
    for way, groups, spp, layer in (("per-frame", False, args.samples, "ViewLayer.Combined"),
                                    ("light groups", True, 16 * args.samples, f"ViewLayer.Combined_{args.pair}")):
        scene = scene_with(groups, persistent=True)
        (P, t1), (Q, t2) = (render(scene, spp, args.seed + k, way.replace(" ", "_"), layer) for k in (0, 1))
        rows.append((way, spp, (t1 + t2) / 2, noise(P, Q), P.mean()))
    scene = scene_with(False, persistent=False)
    t_np = np.mean([render(scene, args.samples, args.seed + k, "no_persist", "ViewLayer.Combined")[1] for k in (0, 1)])
    print(f"{p.name} {cam.name} {cam.width}x{cam.height}, {args.pair}, {args.samples} spp per frame:")
    for way, spp, t, n, m in rows:
        print(f"  {way:13s} {spp:4d} spp: {t:6.2f} s per render, pair noise {100 * n:5.1f} % per pixel, "
              f"noise^2 x s per pair {n * n * t / (1 if way == 'per-frame' else 16):.4f}, mean {m:.4f}")
    print(f"  per-frame without persistent data: {t_np:.2f} s per render")
    return 0


if __name__ == "__main__":
    sys.exit(main())
