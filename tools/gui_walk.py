"""A scripted walk through FaceLight in Blender's GUI, as an artist does it (run by tools/gui_walk.sh).

    BLENDER_USER_RESOURCES=WORK/user blender --factory-startup --python tools/gui_walk.py -- ZIP CAPTURE WORK

Inside a live Blender GUI (Xvfb), from timers once the window exists. Real input goes through
xdotool (keys and clicks into Blender's X window), screenshots through ImageMagick's `import`
(WORK/shots/NN_step.png); the buttons themselves are pressed as Blender's UI presses them, by
calling their operators with INVOKE_DEFAULT in the area that shows them (the file browser, the
annotation tool, the modal jobs with their progress bars and Esc are the real ones):

 1. install   extensions.package_install_files(ZIP) (what Install from Disk runs after its file
              browser), into the fresh user folder; the Preferences window shows it enabled
 2. browser   Import Capture opens the file browser; it is pointed at CAPTURE, the Down key
              walks to capture.json, Return imports it
 3. detect    Detect Corners on every mirror photo (the tiny capture's 1 px reflections: the
              screenshots show it finding nothing and saying so; since the detector splits thin
              pairs it finds one bar of four in two views, marks only those quads detected, and
              leaves the file as it was until a save)
 4. annotate  cam00's mirror photo in an Image Editor, zoomed on one corner of a bar; the tool:
              X removes that corner, a click (Snap off) places it again, Return finishes
 5. lights    Reconstruct Lights (saves the changed corner first, merged into the file)
 6. fit       Fit Appearance, full (polarized + indirect light), 256²
 7. compare   Render Comparison for cam00, all_on: photo | render | error in an Image Editor

WORK/walk.json records each step (ok, seconds, what it found); Blender quits when done, exit
status 0 only when every step passed. Each step waits for its result with a time limit.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import traceback
from pathlib import Path

import bpy

ARGV = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
ZIP, CAPTURE, WORK = (Path(a).resolve() for a in ARGV[:3])
SHOTS = WORK / "shots"
RESULT = WORK / "walk.json"
MODULE = "bl_ext.user_default.facelight"
T0 = time.perf_counter()
record = {"blender": bpy.app.version_string, "capture": str(CAPTURE), "steps": []}


def say(msg: str) -> None:
    print(f"gui_walk [{time.perf_counter() - T0:6.1f} s] {msg}", flush=True)


# --- the screen ---------------------------------------------------------------------------------
def main_window():
    return bpy.context.window_manager.windows[0]


def area_of(kind: str, win=None):
    win = win or main_window()
    areas = [a for a in win.screen.areas if a.type == kind]
    return max(areas, key=lambda a: a.width * a.height) if areas else None


def big_area(win=None):
    win = win or main_window()
    return max(win.screen.areas, key=lambda a: a.width * a.height)


def region_of(area, kind="WINDOW"):
    return next(r for r in area.regions if r.type == kind)


def override(area=None, win=None):
    win = win or main_window()
    area = area or big_area(win)
    return bpy.context.temp_override(window=win, screen=win.screen, area=area, region=region_of(area))


def xdo(*args) -> None:
    subprocess.run(["xdotool", *map(str, args)], check=True, timeout=10)


def to_screen(win, region, rx: float, ry: float) -> tuple[int, int]:
    """A region pixel (origin bottom-left) -> X screen pixel (origin top-left); the main window sits
    at the screen's top-left corner under Xvfb (no window manager)."""
    return int(round(win.x + region.x + rx)), int(round(win.height - (region.y + ry)))


def shot(name: str) -> str:
    SHOTS.mkdir(parents=True, exist_ok=True)
    path = SHOTS / f"{name}.png"
    subprocess.run(["import", "-window", "root", str(path)], check=True, timeout=30)
    say(f"screenshot {path.name}")
    return path.name


def focus() -> None:
    """A click on the status bar: Blender under Xvfb (no window manager) takes key events only
    after a click in its window."""
    win = main_window()
    xdo("mousemove", win.width // 2, win.height - 4)
    xdo("click", "1")


def sidebar_tab(area, tab: str = "FaceLight"):
    """Open the area's sidebar on `tab` (a generator: yield from it). Region.active_panel_category
    is read-only in Blender 4.3, so as an artist does: click the tabs along the sidebar's right
    edge, from the top, until `tab` is the active one."""
    area.spaces.active.show_region_ui = True
    area.tag_redraw()
    yield 0.5
    win = main_window()
    ui = region_of(area, "UI")
    for dy in range(20, min(ui.height, 500), 22):
        if ui.active_panel_category == tab:
            return True
        x, y = to_screen(win, ui, ui.width - 9, ui.height - dy)
        xdo("mousemove", x, y)
        xdo("click", "1")
        yield 0.4
        say(f"sidebar tab at ({x}, {y}): {ui.active_panel_category!r}")
    if ui.active_panel_category != tab:
        raise RuntimeError(f"no sidebar tab {tab!r} (at {ui.active_panel_category!r})")
    return True


# --- the steps: each a generator that yields seconds to wait, and returns a dict of findings -------
def step_install():
    with override():
        bpy.ops.extensions.package_install_files(filepath=str(ZIP), repo="user_default", enable_on_install=True)
    for _ in range(240):
        if hasattr(bpy.ops.facelight, "import_capture") and MODULE in bpy.context.preferences.addons:
            break
        yield 0.5
    else:
        raise RuntimeError("the extension did not enable within 2 minutes")
    bpy.context.preferences.active_section = "ADDONS"
    bpy.context.window_manager.addon_search = "FaceLight"
    with override():
        bpy.ops.screen.userpref_show()
    yield 3.0
    name = shot("01_install")
    prefs = [w for w in bpy.context.window_manager.windows if w != main_window()]
    for w in prefs:
        with bpy.context.temp_override(window=w):
            bpy.ops.wm.window_close()
    yield 1.0
    return {"shot": name, "module": MODULE, "enabled": MODULE in bpy.context.preferences.addons}


def step_browser():
    for name in ("Cube", "Light", "Camera"):  # the factory scene's own objects
        if name in bpy.data.objects:
            bpy.data.objects.remove(bpy.data.objects[name])
    view = area_of("VIEW_3D")
    focus()
    yield from sidebar_tab(view)
    with override(view):
        assert bpy.ops.facelight.import_capture("INVOKE_DEFAULT") == {"RUNNING_MODAL"}
    yield 2.0
    browsers = [(w, a) for w in bpy.context.window_manager.windows for a in w.screen.areas if a.type == "FILE_BROWSER"]
    if not browsers:
        raise RuntimeError("Import Capture opened no file browser")
    win, area = browsers[0]
    area.spaces.active.params.directory = str(CAPTURE).encode()  # as typed into its path field
    yield 1.5
    region = region_of(area)
    x, y = to_screen(win, region, region.width / 2, region.height / 2)
    xdo("mousemove", x + win.x, y)
    for _ in range(12):  # the walk selection ends on the last entry: capture.json (after the folders)
        xdo("key", "Down")
    yield 1.0
    picked = area.spaces.active.params.filename
    name = shot("02_file_browser")
    xdo("key", "Return")
    for _ in range(120):
        if bpy.context.scene.facelight.capture_path:
            break
        yield 0.5
    else:
        raise RuntimeError("the file browser's Return imported nothing")
    yield 1.0
    with override(view):
        bpy.ops.facelight.view_camera(camera=bpy.context.scene.camera.name)
        bpy.ops.view3d.view_center_camera()
    yield from sidebar_tab(view)
    yield 1.0
    props = bpy.context.scene.facelight
    return {"shot": name, "shot_after": shot("03_imported"), "filename": picked, "capture": props.capture_path,
            "status": props.status, "quads": len(bpy.context.scene.facelight_lights.quads)}


def step_detect():
    view = area_of("VIEW_3D")
    state = bpy.context.scene.facelight_lights
    before = (CAPTURE / "mirror" / "annotations.json").read_bytes()
    with override(view):
        result = bpy.ops.facelight.detect_corners("INVOKE_DEFAULT")
    yield 2.0
    return {"result": sorted(result), "quads": len(state.quads), "dirty": state.dirty,
            "file_unchanged": (CAPTURE / "mirror" / "annotations.json").read_bytes() == before,
            "shot": shot("04_detect")}


def step_annotate():
    scene = bpy.context.scene
    props, state = scene.facelight, scene.facelight_lights
    win = main_window()
    area = big_area(win)
    area.type = "IMAGE_EDITOR"
    yield 0.5
    yield from sidebar_tab(area)
    with override(area):
        props.photo_camera = "cam00"
        props.photo_frame = "mirror_sphere"  # its update shows the photo in this editor
    space = area.spaces.active
    img = space.image
    if img is None:
        raise RuntimeError("the mirror photo of cam00 is not shown")
    W, H = img.size
    overlay = sys.modules[f"{MODULE}.blender_render.annotation_overlay"]
    quad = next(q for q in state.quads if q.camera == "cam00")
    bar, k = quad.bar, 0
    u, v = overlay.quad_corners(quad)[k]
    vx, vy = overlay.pixel_to_view(u, v, W, H)
    region = region_of(area)
    with override(area):
        bpy.ops.image.view_all(fit_view=True)
    yield 0.5
    with override(area):
        bpy.ops.image.view_zoom_ratio(ratio=24.0)  # 24 screen px per photo pixel: the 1 px reflection readable
    yield 0.5
    with override(area):  # the corner to the middle of the editor (view_pan: an offset in image pixels)
        bpy.ops.image.view_pan(offset=(float((vx - 0.5) * W), float((vy - 0.5) * H)))
    space.show_region_ui = True
    state.active_bar = bar
    yield 1.0
    with override(area):
        assert bpy.ops.facelight.annotate_corners("INVOKE_DEFAULT") == {"RUNNING_MODAL"}
    yield 0.5
    rx, ry = region.view2d.view_to_region(float(vx), float(vy), clip=False)
    x, y = to_screen(win, region, rx, ry)
    xdo("mousemove", x, y)
    yield 0.5
    xdo("key", "x")  # removes the corner nearest the mouse
    yield 1.0
    removed = overlay.quad_corners(quad)[k] is None
    # a click on the corner with the panel's Snap off: placed where clicked (the tiny capture's
    # reflections are 1 px wide, too thin to snap to), so within a screen pixel (1/24 px) of the file's
    # (Shift + click does the same, but xdotool's Shift did not reach Blender under Xvfb)
    state.snap = False
    xdo("click", "1")
    yield 1.5
    name = shot("05_annotate")
    xdo("key", "Return")
    yield 1.0
    state.snap = True
    placed = overlay.quad_corners(quad)[k]
    area.type = "VIEW_3D"
    yield 1.0
    yield from sidebar_tab(area)
    return {"shot": name, "bar": bar, "corner": k, "was": [u, v], "removed": removed, "placed": placed,
            "moved_px": None if placed is None else float(((placed[0] - u) ** 2 + (placed[1] - v) ** 2) ** 0.5),
            "dirty": state.dirty, "source": quad.source}


def scroll_sidebar(area, clicks: int) -> None:
    """Mouse wheel over the area's sidebar (down for clicks > 0): the Appearance panel sits below the
    Capture and Lights panels."""
    ui = region_of(area, "UI")
    x, y = to_screen(main_window(), ui, ui.width / 2, ui.height / 2)
    xdo("mousemove", x, y)
    xdo("click", "--repeat", abs(clicks), "--delay", "30", "5" if clicks > 0 else "4")


def wait_job(state, prefix: str, running_after: float, limit: float):
    """Wait while the modal job runs; a screenshot `running_after` s in (its progress in the panel)."""
    t0, running_shot = time.perf_counter(), None
    while True:
        yield 0.5
        elapsed = time.perf_counter() - t0
        if running_shot is None and elapsed >= running_after and state.running:
            running_shot = shot(f"{prefix}_running")
        if not state.running:
            return running_shot, elapsed
        if elapsed > limit:
            raise RuntimeError(f"{prefix}: still running after {limit:.0f} s ({state.progress_text})")


def step_lights():
    view = area_of("VIEW_3D")
    state = bpy.context.scene.facelight_lights
    with override(view):
        assert bpy.ops.facelight.reconstruct_lights("INVOKE_DEFAULT") == {"RUNNING_MODAL"}
    running_shot, seconds = yield from wait_job(state, "06_lights", 2.0, 600)
    yield 1.0
    lights = [o.name for o in bpy.context.scene.objects if o.type == "LIGHT"]
    return {"running_shot": running_shot, "seconds": round(seconds, 1), "progress_text": state.progress_text,
            "lights": len(lights), "lights_json": (CAPTURE / "lights.json").is_file(),
            "dirty_after": state.dirty, "shot": shot("06_lights")}


def step_fit():
    view = area_of("VIEW_3D")
    state = bpy.context.scene.facelight_fit
    state.model, state.resolution = "full", "256"  # the full model: polarized plus indirect light
    scroll_sidebar(view, 26)  # down to the Appearance panel's Fit button
    yield 1.0
    with override(view):
        assert bpy.ops.facelight.fit_appearance("INVOKE_DEFAULT") == {"RUNNING_MODAL"}
    running_shot, seconds = yield from wait_job(state, "07_fit", 8.0, 900)
    yield 2.0  # (Material Preview would show the maps, but compiles EEVEE's shaders for 90 s on software GL)
    return {"running_shot": running_shot, "seconds": round(seconds, 1), "progress_text": state.progress_text,
            "fit_error": state.final_error, "maps": (CAPTURE / "maps" / "diffuse.exr").is_file(),
            "shot": shot("07_fit")}


def step_compare():
    view = area_of("VIEW_3D")
    scene = bpy.context.scene
    state = scene.facelight_compare
    state.frame, state.samples = "all_on", 32
    scroll_sidebar(view, 40)  # down to the Comparison box at the end of the Appearance panel
    yield 1.0
    with override(view):
        assert bpy.ops.facelight.render_comparison("INVOKE_DEFAULT") == {"RUNNING_MODAL"}
    running_shot, seconds = yield from wait_job(state, "08_compare", 3.0, 600)
    yield 3.0
    shown = [a.spaces.active.image.name for w in bpy.context.window_manager.windows for a in w.screen.areas
             if a.type == "IMAGE_EDITOR" and a.spaces.active.image is not None]
    try:  # the render view window is as small as the render: make room for the three panels
        subprocess.run(["xdotool", "search", "--name", "Blender Render", "windowmove", "%@", "120", "140",
                        "windowsize", "%@", "1000", "420"], check=True, timeout=10)
    except (subprocess.SubprocessError, OSError) as err:
        say(f"render window not resized: {err}")
    yield 1.5
    for w in bpy.context.window_manager.windows:
        for a in w.screen.areas:
            if a.type == "IMAGE_EDITOR":
                with bpy.context.temp_override(window=w, area=a, region=region_of(a)):
                    bpy.ops.image.view_all(fit_view=True)
    yield 2.0
    return {"running_shot": running_shot, "seconds": round(seconds, 1), "progress_text": state.progress_text,
            "rmse_rel": state.rmse_rel, "bias_rel": state.bias_rel, "shown": shown,
            "windows": len(bpy.context.window_manager.windows), "shot": shot("08_compare")}


def step_report():
    """Write Report from the panel's Report box (the browser it opens is none in the chroot: the
    call must not fail for it), then the box with the report's path."""
    view = area_of("VIEW_3D")
    state = bpy.context.scene.facelight_report
    state.open_browser = True
    focus()
    scroll_sidebar(view, 60)  # down to the Report box below the comparison
    yield 1.0
    with override(view):
        assert bpy.ops.facelight.write_report("INVOKE_DEFAULT") == {"RUNNING_MODAL"}
    running_shot, seconds = yield from wait_job(state, "09_report", 0.5, 300)
    yield 2.0
    index = CAPTURE / "report" / "index.html"
    doc = json.loads((CAPTURE / "report" / "report.json").read_text()) if index.is_file() else {}
    return {"running_shot": running_shot, "seconds": round(seconds, 1), "progress_text": state.progress_text,
            "index": state.index, "exists": index.is_file(), "fits": len(doc.get("fits", [])),
            "shot": shot("09_report")}


STEPS = [("install", step_install), ("browser", step_browser), ("detect", step_detect),
         ("annotate", step_annotate), ("lights", step_lights), ("fit", step_fit), ("compare", step_compare),
         ("report", step_report)]


def checks(name: str, found: dict) -> list[str]:
    """What must hold after each step (problems, empty when it passed)."""
    bad = []
    if name == "install" and not found["enabled"]:
        bad.append("not enabled")
    if name == "browser" and (found["capture"] != str(CAPTURE) or found["filename"] != "capture.json"):
        bad.append(f"imported {found['capture']!r} with the file name {found['filename']!r}")
    if name == "annotate" and not (found["removed"] and found["placed"] is not None and found["dirty"]
                                   and found["moved_px"] < 0.1):
        bad.append("the corner was not removed and placed again where clicked")
    if name == "lights" and not (found["lights_json"] and found["lights"] and not found["dirty_after"]):
        bad.append("no lights.json, no lights, or the annotations were not saved")
    if name == "fit" and not found["maps"]:
        bad.append("no maps")
    if name == "compare" and not (found["rmse_rel"] >= 0 and any(n.startswith("compare ") for n in found["shown"])):
        bad.append("no comparison shown in an Image Editor")
    if name == "report" and not (found["exists"] and found["index"] == str(CAPTURE / "report" / "index.html")
                                 and found["fits"] >= 1):
        bad.append("no report written, or the panel does not know where it is")
    return bad


class Runner:
    def __init__(self):
        self.i, self.gen, self.t = 0, None, 0.0

    def tick(self):
        try:
            if self.gen is None:
                name, fn = STEPS[self.i]
                say(f"step {name}")
                self.gen, self.t = fn(), time.perf_counter()
            try:
                return next(self.gen)
            except StopIteration as stop:
                found = stop.value or {}
        except Exception as err:  # noqa: BLE001 - recorded, then Blender quits
            traceback.print_exc()
            name = STEPS[self.i][0]
            with_shot = ""
            try:
                with_shot = shot(f"failed_{name}")
            except Exception:  # noqa: BLE001
                pass
            record["steps"].append({"step": name, "ok": False, "error": f"{type(err).__name__}: {err}",
                                    "shot": with_shot})
            return self.end()
        name = STEPS[self.i][0]
        bad = checks(name, found)
        entry = {"step": name, "ok": not bad, "seconds": round(time.perf_counter() - self.t, 1), **found}
        if bad:
            entry["problems"] = bad
        record["steps"].append(entry)
        say(f"step {name}: {'ok' if not bad else bad} {json.dumps(found, default=str)[:400]}")
        self.gen = None
        self.i += 1
        if bad or self.i == len(STEPS):
            return self.end()
        return 0.5

    def end(self):
        record["ok"] = len(record["steps"]) == len(STEPS) and all(s["ok"] for s in record["steps"])
        record["seconds"] = round(time.perf_counter() - T0, 1)
        RESULT.write_text(json.dumps(record, indent=1, default=str))
        say(f"done: {'ok' if record['ok'] else 'FAILED'} ({record['seconds']} s) -> {RESULT}")
        sys.stdout.flush()
        os._exit(0 if record["ok"] else 1)


bpy.context.preferences.view.show_splash = False  # the first-run Quick Setup would cover the window
bpy.app.timers.register(Runner().tick, first_interval=4.0)
