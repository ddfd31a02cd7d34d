"""Recipe: a Cycles lookdev render of a fitted head (the .blend capture_to_blend.py saved), under
an HDRI or the capture's own lights, headless (docs/batch.md).

    blender --background --factory-startup --python-exit-code 1 FITTED.blend \\
        --python tools/recipes/lookdev_render.py -- OUT.png [--hdri FILE.hdr|.exr] [--camera cam00]
        [--samples 32] [--size 384x512]

Without --hdri the capture's area lights light the head (what the photos saw); with it, the
HDRI lights it and the capture's lights are hidden from the render. The capture camera named by
--camera frames it (default: the first). Writes OUT.png (8-bit, Filmic-free Standard view) and
prints the mean of the face pixels, so a batch can check the render is not black.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import bpy

sys.path.insert(0, str(Path(__file__).resolve().parent))  # Blender runs this file as a script
from recipe_log import fail, say, script_args  # noqa: E402


def main():
    argv = script_args()
    ap = argparse.ArgumentParser(prog="lookdev_render.py")
    ap.add_argument("out")
    ap.add_argument("--hdri", default=None)
    ap.add_argument("--camera", default=None)
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--size", default=None, help="WxH (default: the capture camera's own)")
    a = ap.parse_args(argv)
    scene = bpy.context.scene
    cams = [o for o in scene.objects if o.type == "CAMERA" and o.get("facelight_K") is not None]
    if not cams:
        fail("no capture camera in this .blend (save it with capture_to_blend.py)")
    cam = next((c for c in cams if c.name == a.camera), None) if a.camera else sorted(cams, key=lambda c: c.name)[0]
    if cam is None:
        fail(f"no capture camera {a.camera!r} (the .blend has {', '.join(sorted(c.name for c in cams))})")
    scene.camera = cam
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = a.samples
    scene.cycles.seed = 0
    scene.cycles.use_denoising = False  # a build without OpenImageDenoise refuses to render otherwise
    scene.view_settings.view_transform = "Standard"
    if a.size:
        w, h = (int(v) for v in a.size.lower().split("x"))
        scene.render.resolution_x, scene.render.resolution_y = w, h
    scene.render.resolution_percentage = 100
    if a.hdri:
        hdri = Path(a.hdri).resolve()
        if not hdri.is_file():
            fail(f"no HDRI at {hdri}")
        world = bpy.data.worlds.new("FaceLight lookdev") if scene.world is None else scene.world
        scene.world = world
        world.use_nodes = True
        nt = world.node_tree
        nt.nodes.clear()
        env = nt.nodes.new("ShaderNodeTexEnvironment")
        env.image = bpy.data.images.load(str(hdri))
        bg = nt.nodes.new("ShaderNodeBackground")
        out = nt.nodes.new("ShaderNodeOutputWorld")
        nt.links.new(env.outputs["Color"], bg.inputs["Color"])
        nt.links.new(bg.outputs["Background"], out.inputs["Surface"])
        for o in scene.objects:
            if o.type == "LIGHT":
                o.hide_render = True
        lit = f"HDRI {hdri.name}"
    else:
        lit = f"{sum(o.type == 'LIGHT' and not o.hide_render for o in scene.objects)} capture lights"
    out = Path(a.out).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    scene.render.image_settings.file_format = "PNG"
    scene.render.filepath = str(out)
    say(f"render {cam.name} {scene.render.resolution_x}x{scene.render.resolution_y}, {a.samples} spp, {lit}")
    bpy.ops.render.render(write_still=True)
    img = bpy.data.images.load(str(out))
    px = list(img.pixels)
    lum = [0.2126 * px[i] + 0.7152 * px[i + 1] + 0.0722 * px[i + 2] for i in range(0, len(px), 4)]
    lit_px = [v for v in lum if v > 0.02]
    share = len(lit_px) / max(len(lum), 1)
    mean = sum(lit_px) / max(len(lit_px), 1)
    say(f"wrote {out}: {100 * share:.1f} % of the pixels lit, mean {mean:.3f}")
    if share < 0.01:
        fail("the render is black")


main()
