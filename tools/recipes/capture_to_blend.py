"""Recipe: a capture to lights to maps to a .blend, headless in Blender (docs/batch.md).

    blender --background --factory-startup --python-exit-code 1 \\
        --python tools/recipes/capture_to_blend.py -- CAPTURE OUT.blend [--model polarized] [--resolution 256]
        [--holdout pair12] [--lights LIGHTS.json]

With the FaceLight extension installed and enabled in that Blender's user folder
(BLENDER_USER_RESOURCES chooses it). Runs the extension's own command line inside this Blender:
`calibrate` (unless --lights), then `fit` into CAPTURE/maps, then imports the capture with the
area lights (File > Import > FaceLight Capture), builds the fitted material on the face (Load
Maps) and saves OUT.blend. Exits non-zero with one line on any failure.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

import bpy

sys.path.insert(0, str(Path(__file__).resolve().parent))  # Blender runs this file as a script
from recipe_log import fail, say, script_args  # noqa: E402


def extension_core():
    """The installed extension's command line (bl_ext.<repo>.facelight.facelight_addon.cli),
    enabling the extension when it is installed but not enabled (--factory-startup enables none)."""
    names = [n for n in bpy.context.preferences.addons.keys() if n.endswith(".facelight")]
    if not names:
        for repo in bpy.context.preferences.extensions.repos:
            if (Path(repo.directory) / "facelight" / "blender_manifest.toml").is_file():
                name = f"bl_ext.{repo.module}.facelight"
                bpy.ops.preferences.addon_enable(module=name)
                names = [name]
                break
    if not names:
        fail("the FaceLight extension is not installed in this Blender's user folder (docs/blender.md)")
    return importlib.import_module(f"{names[0]}.facelight_addon.cli")


def main():
    argv = script_args()
    ap = argparse.ArgumentParser(prog="capture_to_blend.py")
    ap.add_argument("capture")
    ap.add_argument("blend")
    ap.add_argument("--model", default="polarized")
    ap.add_argument("--resolution", default="256")
    ap.add_argument("--holdout", default="")
    ap.add_argument("--lights", default=None)
    a = ap.parse_args(argv)
    capture, blend = Path(a.capture).resolve(), Path(a.blend).resolve()
    cli = extension_core()
    lights = Path(a.lights).resolve() if a.lights else capture / "lights.json"
    if not a.lights:
        say("calibrate")
        if cli.main(["calibrate", str(capture), "--out", str(lights)]) != 0:
            fail("calibrate failed")
    say(f"fit {a.model} at {a.resolution}^2")
    args = ["fit", str(capture), "--lights", str(lights), "--model", a.model, "--resolution", a.resolution]
    if a.holdout:
        args += ["--holdout", a.holdout]
    if cli.main(args) != 0:
        fail("fit failed")
    say("import the capture, build the material")
    for obj in list(bpy.data.objects):  # the start-up scene's cube, light and camera would shadow the head
        bpy.data.objects.remove(obj)
    if bpy.ops.facelight.import_capture(filepath=str(capture / "capture.json"), load_photos=False) != {"FINISHED"}:
        fail("import failed")
    scene = bpy.context.scene
    scene.facelight_fit.lights_path = str(lights)
    if bpy.ops.facelight.load_maps(directory=str(capture / "maps")) != {"FINISHED"}:
        fail("load maps failed")
    lights_n = sum(o.type == "LIGHT" for o in scene.objects)
    mats = [m.name for m in bpy.data.materials if m.users]
    blend.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    say(f"saved {blend}: {lights_n} area lights, materials {mats}")


main()
