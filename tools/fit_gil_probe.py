"""Does the fit's worker thread starve the thread beside it? (What Blender's UI thread needs.)

    python tools/fit_gil_probe.py CAPTURE [--lights L] [--resolution 512] [--model polarized]

Runs `fit.run_fit` in a worker thread, as the Blender operator does, while the main thread
sleeps 20 ms at a time and records how late each wake-up is: a wake-up waits for the GIL, so a
late one is a stretch where the fit held it (a Python loop between switch intervals, or a C call
that keeps the GIL). Prints the intervals' median, 95th / 99th percentile and max, and the
latest ones with the fit's last progress message before each. The maps go to a temporary folder.
Measured figures: docs/blender.md.
"""
from __future__ import annotations

import argparse
import bisect
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from facelight_addon.appearance import fit  # noqa: E402

PERIOD = 0.02


def main() -> int:
    ap = argparse.ArgumentParser(prog="fit_gil_probe.py")
    ap.add_argument("capture")
    ap.add_argument("--lights", help="default: CAPTURE/gt/lights.json")
    ap.add_argument("--resolution", type=int, default=512)
    ap.add_argument("--model", default="polarized")
    a = ap.parse_args()
    lights = a.lights or str(Path(a.capture) / "gt" / "lights.json")
    opts = fit.FitOptions(model=a.model, resolution=a.resolution, sss=False)
    messages: list[tuple[float, str]] = []
    done, failed = threading.Event(), []

    def work(out):
        try:
            fit.run_fit(a.capture, lights, opts, out, progress=lambda f, m: messages.append((time.perf_counter(), m)))
        except Exception as err:  # reported below, once the probe has stopped
            failed.append(err)
        finally:
            done.set()

    with tempfile.TemporaryDirectory() as tmp:
        worker = threading.Thread(target=work, args=(Path(tmp) / "maps",))
        t_start = time.perf_counter()
        worker.start()
        ticks = []
        while not done.is_set():
            t0 = time.perf_counter()
            time.sleep(PERIOD)
            ticks.append((t0, time.perf_counter() - t0))
        worker.join()
    if failed:
        print(f"fit_gil_probe: the fit failed: {failed[0]}", file=sys.stderr)
        return 1
    d = sorted(x for _, x in ticks)
    q = lambda f: 1000 * d[min(int(f * len(d)), len(d) - 1)]  # noqa: E731
    print(f"{a.model} {a.resolution}^2 in {time.perf_counter() - t_start:.1f} s: {len(d)} wake-ups of {1000 * PERIOD:.0f} ms, "
          f"median {q(0.5):.1f} ms, p95 {q(0.95):.1f} ms, p99 {q(0.99):.1f} ms, max {q(1.0):.1f} ms")
    at = [m[0] for m in messages]
    for t0, x in sorted(sorted(ticks, key=lambda t: -t[1])[:5]):
        i = bisect.bisect_right(at, t0) - 1
        print(f"  {1000 * x:6.1f} ms at +{t0 - t_start:6.2f} s (after: {messages[i][1] if i >= 0 else 'start'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
