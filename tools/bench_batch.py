"""4 fits of tiny captures through `batch`, one worker against two (docs/batch.md, "Measured").

    PYTHONPATH=. python tools/bench_batch.py TINY_CAPTURE [--work DIR] [--fits 4]

TINY_CAPTURE: `synth --preset tiny --seed 0`. Each fit is positional at 256^2 under the
capture's ground-truth lights, holding pair12 out; the same 4 fits run with 1 worker, then with
2 (fresh output folders, so nothing is skipped). Prints the wall times, their ratio, and the
threads each step got.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

from facelight_addon.batch import run_batch


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("capture")
    ap.add_argument("--work", default="build/bench_batch")
    ap.add_argument("--fits", type=int, default=4)
    a = ap.parse_args(argv)
    work = Path(a.work).resolve()
    shutil.rmtree(work, ignore_errors=True)
    caps = []
    for k in range(a.fits):
        d = work / f"c{k}"
        shutil.copytree(a.capture, d, ignore=shutil.ignore_patterns("maps*", "report", "renders", "preview"))
        caps.append({"path": d.name, "lights": str(d / "gt" / "lights.json"), "steps": ["fit"]})
    (work / "manifest.json").write_text(json.dumps({"version": 1, "defaults": {
        "fits": [{"model": "positional", "resolution": 256}], "holdout": ["pair12"]}, "captures": caps}))
    rows = {}
    for n in (1, 2):
        t = time.perf_counter()
        res = run_batch(work / "manifest.json", out=work / f"out{n}", workers=n, retries=0, progress=print)
        wall = time.perf_counter() - t
        steps = [r for c in res.summary["captures"] for r in c["steps"]]
        assert all(r["status"] == "done" for r in steps), steps
        rows[n] = {"wall_s": round(wall, 1), "step_s": [r["seconds"] for r in steps],
                   "threads": sorted({r["threads"] for r in steps}), "plan": res.summary["plan"]}
    print(json.dumps(rows, indent=1))
    print(f"{a.fits} tiny fits: 1 worker {rows[1]['wall_s']} s ({rows[1]['threads']} threads a step), "
          f"2 workers {rows[2]['wall_s']} s ({rows[2]['threads']} threads a step): "
          f"{rows[1]['wall_s'] / rows[2]['wall_s']:.2f}x")


if __name__ == "__main__":
    main()
