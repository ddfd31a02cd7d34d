"""How responsive Blender's UI stays while the appearance fit runs (real GUI, the modal operator).

    BLENDER_USER_RESOURCES=WORK/user blender --python tools/gui_fit_probe.py -- CAPTURE OUT.json \
        [--resolution 512] [--model polarized]

(WORK/user: an extension install made by `tools/blender_real_smoke.py -- ZIP WORK --install-only`.)
A 20 ms timer on the main thread records when it actually runs: 3 s idle first, then while
`facelight.fit_appearance` runs INVOKE_DEFAULT (worker thread, 0.1 s modal timer), then 2 s
after. A late tick is what an artist feels as a stalled UI (viewport, panels, Esc). OUT.json
gets the intervals' count, median, 95th and 99th percentile and max per phase, and the fit's
time; then Blender quits. Measured figures: docs/blender.md.
"""
from __future__ import annotations

import json
import sys
import time

import bpy

ARGV = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
CAPTURE, OUT = ARGV[0], ARGV[1]
OPTS = dict(zip(ARGV[2::2], ARGV[3::2]))
RESOLUTION = OPTS.get("--resolution", "512")
MODEL = OPTS.get("--model", "polarized")
PERIOD = 0.02
ticks: list[tuple[str, float]] = []
phase = {"name": "idle", "fit_started": None, "fit_seconds": None}


def probe():
    ticks.append((phase["name"], time.perf_counter()))
    return PERIOD


def _stats(name):
    t = [b for a, b in ticks if a == name]
    d = sorted(y - x for x, y in zip(t, t[1:]))
    if not d:
        return {"ticks": 0}
    q = lambda f: round(1000 * d[min(int(f * len(d)), len(d) - 1)], 1)  # noqa: E731
    return {"ticks": len(d), "median_ms": q(0.5), "p95_ms": q(0.95), "p99_ms": q(0.99), "max_ms": q(1.0)}


def finish():
    st = bpy.context.scene.facelight_fit
    rec = {"capture": CAPTURE, "model": MODEL, "resolution": RESOLUTION, "timer_period_ms": 1000 * PERIOD,
           "fit_seconds": phase["fit_seconds"], "fit_result": st.progress_text,
           "blender": bpy.app.version_string, **{p: _stats(p) for p in ("idle", "fit", "after")}}
    with open(OUT, "w") as f:
        json.dump(rec, f, indent=1)
    print("gui_fit_probe:", json.dumps(rec), flush=True)
    bpy.ops.wm.quit_blender()


def watch():
    st = bpy.context.scene.facelight_fit
    if st.running:
        return 0.25
    phase["fit_seconds"] = time.perf_counter() - phase["fit_started"]
    phase["name"] = "after"
    bpy.app.timers.register(finish, first_interval=2.0)
    return None


def start():
    mod = "bl_ext.user_default.facelight"
    if mod not in bpy.context.preferences.addons:
        bpy.ops.preferences.addon_enable(module=mod)
    assert bpy.ops.facelight.import_capture(filepath=CAPTURE, load_photos=False) == {"FINISHED"}
    st = bpy.context.scene.facelight_fit
    st.lights_path = f"{CAPTURE}/gt/lights.json"
    st.model, st.resolution, st.sss = MODEL, RESOLUTION, False
    win = bpy.context.window_manager.windows[0]
    area = next(a for a in win.screen.areas if a.type == "VIEW_3D")
    region = next(r for r in area.regions if r.type == "WINDOW")
    with bpy.context.temp_override(window=win, area=area, region=region):
        r = bpy.ops.facelight.fit_appearance("INVOKE_DEFAULT")
    print("gui_fit_probe: fit_appearance ->", r, flush=True)
    phase["name"], phase["fit_started"] = "fit", time.perf_counter()
    bpy.app.timers.register(watch, first_interval=0.25)
    return None


bpy.app.timers.register(probe, first_interval=PERIOD, persistent=True)
bpy.app.timers.register(start, first_interval=3.0)
