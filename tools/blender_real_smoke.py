"""Smoke test of the built FaceLight extension zip inside Blender.

Real Blender (what .ci/run does, through ../shared/tools/blender-real):

    blender --background --factory-startup --python-exit-code 1 \
        --python tools/blender_real_smoke.py -- ZIP WORKDIR [--capture DIR] [--samples N] [--install-only]

The bpy module (what tests/test_extension.py does):

    python tools/blender_real_smoke.py -- ZIP WORKDIR --install-only

Steps: install ZIP with `extensions.package_install_files(repo='user_default',
enable_on_install=True)` under a fresh user resources folder WORKDIR/user (never the user's own
~/.config/blender); check that `bl_ext.user_default.facelight` imports, its operators are
registered, and the bundled scipy, OpenEXR, embreex, numba and llvmlite import from the extension's
wheels (their versions and locations are printed) and work (numba compiles the fit's specular
kernel and it agrees with the same code run as plain Python); then, unless --install-only, import the capture
with `facelight.import_capture`, render one camera with Cycles to WORKDIR/render.exr (32-bit
OpenEXR) and check that the file reads back (with Blender's own reader) as a finite, non-black image.
Exits non-zero with a one-line reason on any failure.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

T0 = time.monotonic()
IN_BLENDER = "bpy" in sys.modules  # real Blender imported bpy before running this script


def say(msg: str) -> None:
    print(f"smoke [{time.monotonic() - T0:6.1f} s] {msg}", flush=True)


def fail(msg: str) -> None:
    print(f"smoke: FAILED: {msg}", file=sys.stderr, flush=True)
    sys.stdout.flush()
    os._exit(1)  # also inside Blender, whatever --python-exit-code says


def parse_args() -> argparse.Namespace:
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    ap = argparse.ArgumentParser(prog="blender_real_smoke.py")
    ap.add_argument("zip")
    ap.add_argument("workdir")
    ap.add_argument("--capture", help="capture folder to import and render (default: none, install checks only)")
    ap.add_argument("--samples", type=int, default=4)
    ap.add_argument("--install-only", action="store_true")
    ap.add_argument("--strict-openexr", action="store_true",
                    help="fail when the bundled OpenEXR binding cannot write+read an EXR inside this Blender")
    return ap.parse_args(argv)


ARGS = parse_args()
ZIP = os.path.abspath(ARGS.zip)
WORK = os.path.abspath(ARGS.workdir)
USER = os.path.join(WORK, "user")

if not os.path.isfile(ZIP):
    fail(f"no such zip: {ZIP}")

if os.environ.get("BLENDER_USER_RESOURCES") != USER:
    import shutil

    shutil.rmtree(USER, ignore_errors=True)  # every run installs into a fresh user folder
    os.makedirs(USER)
    if IN_BLENDER:
        # Blender reads BLENDER_USER_RESOURCES at start-up only: run again with it set, so the
        # install (and the wheels it unpacks into extensions/.local) lands in WORKDIR/user.
        import bpy  # noqa: E402

        if not bpy.app.binary_path:
            fail("bpy.app.binary_path is empty: cannot restart Blender with a temporary user folder")
        env = dict(os.environ, BLENDER_USER_RESOURCES=USER)
        cmd = [bpy.app.binary_path, "--background", "--factory-startup", "--python-exit-code", "1",
               "--python", os.path.abspath(__file__), "--", *sys.argv[sys.argv.index("--") + 1:]]
        say(f"restarting Blender with BLENDER_USER_RESOURCES={USER}")
        sys.stdout.flush()
        rc = subprocess.run(cmd, env=env).returncode
        os._exit(rc)
    os.environ["BLENDER_USER_RESOURCES"] = USER  # the bpy module honours it when set before import

import bpy  # noqa: E402

say(f"Blender {bpy.app.version_string}, Python {sys.version.split()[0]}, "
    f"{'real Blender' if IN_BLENDER else 'bpy module'}; user resources {bpy.utils.resource_path('USER')}")
if os.path.realpath(bpy.utils.resource_path("USER")) != os.path.realpath(USER):
    fail(f"user resources are {bpy.utils.resource_path('USER')}, not {USER}")


def check_install() -> None:
    t = time.monotonic()
    r = bpy.ops.extensions.package_install_files(filepath=ZIP, repo="user_default", enable_on_install=True)
    if r != {"FINISHED"}:
        fail(f"package_install_files returned {r}")
    say(f"installed {os.path.basename(ZIP)} ({time.monotonic() - t:.1f} s)")
    if "bl_ext.user_default.facelight" not in bpy.context.preferences.addons:
        fail("bl_ext.user_default.facelight is not enabled after install; enabled: "
             f"{sorted(a.module for a in bpy.context.preferences.addons)}")
    import importlib

    mod = importlib.import_module("bl_ext.user_default.facelight")
    say(f"bl_ext.user_default.facelight imports from {os.path.dirname(mod.__file__)}")
    ops = sorted(dir(bpy.ops.facelight))
    say(f"bpy.ops.facelight: {', '.join(ops) or '(none)'}")
    print(f"SMOKE_OPERATORS={','.join(ops)}", flush=True)

    ext_local = bpy.utils.user_resource("EXTENSIONS", path=".local")
    import embreex
    import llvmlite
    import numba
    import numpy
    import OpenEXR
    import scipy

    for m in (numpy, scipy, OpenEXR, embreex, numba, llvmlite):
        ver = getattr(m, "__version__", None)
        if ver is None:
            from importlib.metadata import version
            ver = version(m.__name__)
        where = os.path.dirname(m.__file__)
        bundled = os.path.realpath(where).startswith(os.path.realpath(ext_local))
        say(f"  {m.__name__:<8} {ver:<12} {'bundled' if bundled else 'other  '} {where}")
        print(f"SMOKE_MODULE={m.__name__}:{ver}:{'bundled' if bundled else 'other'}", flush=True)
        if m is numpy or bundled:
            continue
        if IN_BLENDER:
            fail(f"{m.__name__} was not imported from the extension's wheels ({ext_local})")
        # the bpy module in a venv that has its own copy finds that one first: check that the
        # install unpacked the wheel all the same
        site = site_packages(ext_local)
        if not os.path.exists(os.path.join(site, m.__name__)) and not any(
                n.startswith(m.__name__) for n in os.listdir(site) if os.path.isdir(site)):
            fail(f"the install did not unpack the {m.__name__} wheel into {site}")
        say(f"  ({m.__name__}: the venv's copy wins on sys.path; the wheel is unpacked in {site})")

    # each bundled library does real work
    import numpy as np
    from embreex import rtcore_scene
    from embreex.mesh_construction import TriangleMesh
    from scipy.spatial import cKDTree

    if cKDTree(np.eye(3)).query([1.0, 0.1, 0.0])[1] != 0:
        fail("scipy cKDTree gave a wrong neighbour")
    scene = rtcore_scene.EmbreeScene()
    tri = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], dtype=np.float32)
    TriangleMesh(scene, tri)
    hit = scene.run(np.array([[0.2, 0.2, 1.0]], np.float32), np.array([[0, 0, -1.0]], np.float32))
    if int(hit[0]) != 0:
        fail(f"embreex missed a triangle straight below the ray: {hit}")
    say("scipy and embreex work")
    kernel = importlib.import_module(mod.__name__ + ".facelight_addon.appearance.specular_kernel")
    t = time.monotonic()
    diff = kernel.self_check()
    if not diff < 1e-6:
        fail(f"numba's compiled specular kernel differs from its plain-Python run by {diff:.3g}")
    say(f"numba compiles the specular kernel ({time.monotonic() - t:.1f} s) and agrees with plain Python ({diff:.1g})")
    check_numba_cache(mod, kernel)
    openexr_probe(site_packages(ext_local), mod)
    check_wheels_survive_a_scene_reset(mod, site_packages(ext_local))


def check_wheels_survive_a_scene_reset(mod, site: str) -> None:
    """A child Blender that resets its scene as the compare and synth do (blender_render's
    reset_scene, in Render Comparison's child), under the same user folder, leaves the
    extension's wheels in place (wm.read_factory_settings would disable the extension and make
    Blender remove them). Real Blender only: the bpy module has no executable to start."""
    if not IN_BLENDER:
        return
    before = sorted(os.listdir(site))
    root = os.path.dirname(mod.__file__)
    code = (f"import sys; sys.path.insert(0, {root!r}); from blender_render.synth_render import reset_scene; "
            "reset_scene(); print('SMOKE_RESET_DONE')")
    r = subprocess.run([bpy.app.binary_path, "--background", "--factory-startup", "--python-exit-code", "1",
                        "--python-expr", code], capture_output=True, text=True, timeout=300)
    if "SMOKE_RESET_DONE" not in r.stdout:
        fail(f"the child Blender's scene reset failed: {(r.stdout + r.stderr).strip()[-500:]}")
    after = sorted(os.listdir(site)) if os.path.isdir(site) else []
    if after != before:
        fail(f"a child Blender's scene reset removed the extension's wheels from {site}: "
             f"{sorted(set(before) - set(after))[:6]}")
    say(f"a child Blender's scene reset leaves the {len(after)} entries of the wheels folder in place")


def check_numba_cache(mod, kernel) -> None:
    """The kernel's numba cache is in the extension's user folder, and nothing is cached in the
    extension's own (possibly read-only) folder."""
    import glob

    user = bpy.utils.extension_path_user(mod.__name__, path="numba")
    if os.environ.get("FACELIGHT_NUMBA_CACHE_DIR") != user or kernel.cache_dir() != user:
        fail(f"the kernel's numba cache is {kernel.cache_dir()!r}, not the extension's user folder {user}")
    cached = glob.glob(os.path.join(user, "**", "*.nbi"), recursive=True)
    if not cached:
        fail(f"numba cached nothing in {user}")
    inside = glob.glob(os.path.join(os.path.dirname(mod.__file__), "**", "*.nbi"), recursive=True)
    if inside:
        fail(f"numba cached {len(inside)} files inside the extension's own folder, e.g. {inside[0]}")
    say(f"numba's cache: {len(cached)} index files in {user}, none in the extension's folder")
    print(f"SMOKE_NUMBA_CACHE={user}", flush=True)


def site_packages(ext_local: str) -> str:
    return os.path.join(ext_local, "lib", f"python{sys.version_info[0]}.{sys.version_info[1]}", "site-packages")


OPENEXR_PROBES = {
    # read an EXR that Blender itself wrote (what photos and renders look like)
    "read": r"""
import sys
sys.path.insert(0, {site!r})
import numpy as np, OpenEXR
print("OPENEXR_PROBE imported", OpenEXR.__file__, flush=True)
with OpenEXR.File({src!r}) as f:
    px = f.channels()["RGBA"].pixels
ok = px.shape == (6, 8, 4) and abs(float(px[0, 0, 3]) - 0.25) < 1e-6 and bool(np.isfinite(px).all())
print("OPENEXR_PROBE", "OK" if ok else "WRONG PIXELS %r" % (px[0, 0],), flush=True)
""",
    # write an EXR with the binding and read it back
    "write": r"""
import sys
sys.path.insert(0, {site!r})
import numpy as np, OpenEXR
px = np.arange(4 * 3 * 3, dtype=np.float32).reshape(4, 3, 3)
OpenEXR.File({{"type": OpenEXR.scanlineimage}}, {{"RGB": px}}).write({dst!r})
print("OPENEXR_PROBE written", flush=True)
with OpenEXR.File({dst!r}) as f:
    back = f.channels()["RGB"].pixels
print("OPENEXR_PROBE", "OK" if np.array_equal(back, px) else "WRONG PIXELS", flush=True)
""",
}


def openexr_probe(site: str, mod) -> None:
    """Read a Blender-written EXR, and write+read one, with the bundled OpenEXR binding.

    Each probe runs in a child process (a child Blender in a real Blender, a child Python that
    imports bpy first in the bpy module), since a binding whose OpenEXR clashes with the one
    Blender links can crash the process: Debian's Blender 4.3 links the system libOpenEXRCore 3.1,
    whose exr_* symbols take precedence over the OpenEXR 3.5 copy inside the wheel's module (the
    write fails, reading a Blender-written file segfaults). The outcome is printed as
    SMOKE_OPENEXR_READ=ok|failed and SMOKE_OPENEXR_WRITE=ok|failed; --strict-openexr makes a
    failure fatal.
    """
    import numpy as np

    src = os.path.join(WORK, "probe_blender.exr")
    img = bpy.data.images.new("facelight_probe", 8, 6, alpha=True, float_buffer=True)
    img.pixels.foreach_set(np.full(8 * 6 * 4, 0.25, dtype=np.float32))
    img.filepath_raw = src
    img.file_format = "OPEN_EXR"
    img.save()
    bpy.data.images.remove(img)
    failed = []
    for name, template in OPENEXR_PROBES.items():
        code = template.format(site=site, src=src, dst=os.path.join(WORK, "probe_openexr.exr"))
        if IN_BLENDER:
            cmd = [bpy.app.binary_path, "--background", "--factory-startup", "--python-expr", code]
        else:
            cmd = [sys.executable, "-c", "import bpy\n" + code]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        lines = (r.stdout + r.stderr).splitlines()
        if any(l.startswith("OPENEXR_PROBE OK") for l in lines):
            result = "OK"
        else:
            why = [l.strip() for l in lines
                   if "rror" in l or "fault" in l.lower() or l.startswith("OPENEXR_PROBE") or "EXR_ERR" in l]
            result = f"FAILED (exit {r.returncode}): {' | '.join(why[-4:]) or 'no output'}"
            failed.append(name)
        say(f"OpenEXR binding {name} inside this Blender: {result}")
        print(f"SMOKE_OPENEXR_{name.upper()}={'ok' if result == 'OK' else 'failed'}", flush=True)
    if failed and ARGS.strict_openexr:
        fail(f"the bundled OpenEXR binding failed to {' and '.join(failed)} an EXR in this Blender")
    # the core's own detection (by symbol and version, no probing) must agree with the probes
    import importlib

    core_exr = importlib.import_module(mod.__name__ + ".facelight_addon.io.exr")
    clash = core_exr.openexr_clash()
    print(f"SMOKE_OPENEXR_CLASH={'yes' if clash else 'no'}", flush=True)
    say(f"the core's backend here: {core_exr.backend_reason()}")
    if bool(clash) != bool(failed):
        fail(f"the core's clash detection ({clash or 'no clash'}) disagrees with the probes "
             f"({'failed: ' + ', '.join(failed) if failed else 'both OK'})")


def render_capture(capture: str) -> None:
    if not hasattr(bpy.ops.facelight, "import_capture"):
        fail("bpy.ops.facelight.import_capture is not registered")
    # start from an empty scene: the factory scene's cube would hide the capture's cameras
    for ob in list(bpy.data.objects):
        bpy.data.objects.remove(ob)
    t = time.monotonic()
    manifest = os.path.join(capture, "capture.json")
    r = bpy.ops.facelight.import_capture(filepath=manifest)
    if r != {"FINISHED"}:
        fail(f"facelight.import_capture returned {r}")
    scene = bpy.context.scene
    cams = sorted((o for o in scene.objects if o.type == "CAMERA"), key=lambda o: o.name)
    meshes = [o for o in scene.objects if o.type == "MESH"]
    say(f"imported {capture}: {len(cams)} cameras, {len(meshes)} meshes, "
        f"{sum(o.type == 'LIGHT' for o in scene.objects)} lights ({time.monotonic() - t:.1f} s)")
    if not cams or not meshes:
        fail("the import made no camera or no mesh")

    t = time.monotonic()
    scene.camera = scene.camera or cams[0]
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = ARGS.samples
    scene.cycles.use_denoising = False
    if scene.render.resolution_x * scene.render.resolution_y * scene.render.resolution_percentage / 100 > 640 * 480:
        scene.render.resolution_percentage = 25
    if not any(o.type == "LIGHT" for o in scene.objects):
        # no reconstructed lights yet: make sure the world lights the face
        if scene.world is None:
            scene.world = bpy.data.worlds.new("smoke")
        scene.world.color = (0.5, 0.5, 0.5)
        nodes = scene.world.node_tree.nodes if scene.world.node_tree else {}
        if "Background" in nodes:
            nodes["Background"].inputs["Color"].default_value = (0.5, 0.5, 0.5, 1)
    scene.render.film_transparent = True  # alpha tells which pixels see the capture's mesh
    ims = scene.render.image_settings
    if hasattr(ims, "media_type"):  # Blender 5.0+
        ims.media_type = "IMAGE"
    ims.file_format = "OPEN_EXR"
    ims.color_depth = "32"
    out = os.path.join(WORK, "render.exr")
    if os.path.exists(out):
        os.unlink(out)
    scene.render.filepath = out
    bpy.ops.render.render(write_still=True)
    if not os.path.isfile(out):
        fail(f"render wrote no {out}")
    say(f"rendered {scene.camera.name} {scene.render.resolution_x}x{scene.render.resolution_y}"
        f"@{scene.render.resolution_percentage}% with Cycles, {ARGS.samples} samples "
        f"({time.monotonic() - t:.1f} s)")

    # read back with Blender's own EXR reader (the OpenEXR binding is unsafe in some Blenders,
    # see openexr_probe)
    import numpy as np

    img = bpy.data.images.load(out, check_existing=False)
    w, h = img.size
    if w == 0 or h == 0 or img.channels < 3:
        fail(f"{out} is not a readable image ({w}x{h}, {img.channels} channels)")
    buf = np.empty(w * h * img.channels, dtype=np.float32)
    img.pixels.foreach_get(buf)
    px = buf.reshape(h, w, img.channels)[::-1].astype(np.float64)
    # the extension's own EXR module (inside Blender it picks its built-in codec, never the
    # clashing binding) must read the render exactly as Blender does
    import importlib

    core_exr = importlib.import_module("bl_ext.user_default.facelight.facelight_addon.io.exr")
    mine = core_exr.read_exr(out, channels=["R", "G", "B", "A"][: img.channels])
    backend = core_exr.backend()
    if mine.shape != px.shape or not np.array_equal(mine.astype(np.float64), px):
        diff = np.nanmax(np.abs(mine - px)) if mine.shape == px.shape else "shape " + str(mine.shape)
        fail(f"facelight_addon.io.exr ({backend}) read {out} differently from Blender (max difference {diff})")
    print(f"SMOKE_CORE_EXR=ok:{backend}", flush=True)
    say(f"facelight_addon.io.exr ({backend}) reads the render exactly as Blender does")
    rgb = px[..., :3]
    alpha = px[..., 3] if img.channels == 4 else np.ones((h, w))
    if not np.all(np.isfinite(px)):
        fail("the render has non-finite pixels")
    covered = alpha > 0.5
    lit = covered & (rgb.max(axis=-1) > 1e-4)
    say(f"render.exr {w}x{h}: the mesh covers {100 * covered.mean():.1f}% of the frame, "
        f"{int(lit.sum())} lit pixels, mean RGB there {rgb[covered].mean() if covered.any() else 0:.4f}, "
        f"max {rgb.max():.4f}")
    if not covered.any():
        fail(f"the mesh is not in view of {scene.camera.name}")
    if not lit.any():
        fail("the render is black")


check_install()
if not ARGS.install_only:
    if not ARGS.capture:
        fail("--capture DIR is needed unless --install-only")
    render_capture(os.path.abspath(ARGS.capture))
say("OK")
sys.stdout.flush()
if not IN_BLENDER:
    os._exit(0)  # skip the bpy module's slow atexit teardown
