#!/usr/bin/env python3
"""What bundling numba buys: the same fits with numba importable and with it blocked.

    python tools/bench_kernel.py CAPTURE --lights L.json [--models polarized,baseline]
        [--resolutions 256,512] [--repeats 1] [--out build/bench_kernel]

A platform without numba wheels (macos-x64 at the pinned numba) runs the fit's numpy kernel: this
measures that install exactly, by running `fit` in a child Python in which `import numba` fails
(sys.modules['numba'] = None). The runs alternate (compiled, numpy, compiled, ...) so that a
shared machine's load falls on both alike; the figures are ratios within one run. Prints per
model and resolution the total seconds, the specular stages (terms, specular_reexpand,
specular_pass) and the held-out error of each, and checks the two kernels' maps agree.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SPECULAR_STAGES = ("terms", "specular_reexpand", "specular_pass")
BLOCK = "import sys; sys.modules['numba'] = None\n"
RUN = "from facelight_addon.cli import main; sys.exit(main(sys.argv[1:]))\n"


def fit(capture: str, lights: str, model: str, res: int, out: Path, numba: bool, holdout: str) -> dict:
    code = ("import sys\n" if numba else BLOCK) + RUN
    cmd = [sys.executable, "-c", code, "fit", capture, "--lights", lights, "--model", model,
           "--resolution", str(res), "--out", str(out)]
    if holdout:
        cmd += ["--holdout", holdout]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    t = time.monotonic()
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.monotonic() - t
    if r.returncode != 0:
        sys.exit(f"bench_kernel: fit failed ({model} {res} numba={numba}):\n{r.stderr[-2000:]}")
    rec = json.loads((out / "fit.json").read_text())
    kernels = [p["decision"] for p in rec.get("plan", []) if p.get("id") == "specular_kernel"]
    stages = {}
    for s in rec["stages"]:
        for k in SPECULAR_STAGES:
            stages[k] = stages.get(k, 0.0) + float(s.get(k, 0.0))
    return {"wall": wall, "total": rec["total_seconds"], "stages": stages, "kernels": kernels,
            "holdout": rec.get("holdout_rel_rmse"), "peak": rec.get("peak_memory_bytes"), "out": out}


def maps_differ(a: Path, b: Path) -> float:
    from facelight_addon.io.exr import read_exr
    worst = 0.0
    for name in ("albedo.exr", "specular.exr", "normal.exr"):
        pa, pb = a / name, b / name
        if pa.exists() and pb.exists():
            x, y = read_exr(pa).astype(np.float64), read_exr(pb).astype(np.float64)
            scale = max(float(np.percentile(np.abs(x), 99)), 1e-6)
            worst = max(worst, float(np.percentile(np.abs(x - y), 99)) / scale)
    return worst


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.3f} %"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("capture")
    ap.add_argument("--lights", required=True)
    ap.add_argument("--models", default="polarized,baseline")
    ap.add_argument("--resolutions", default="256,512")
    ap.add_argument("--holdout", default="")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--out", default="build/bench_kernel")
    a = ap.parse_args()
    out = Path(a.out)
    rows = []
    for model in a.models.split(","):
        for res in (int(r) for r in a.resolutions.split(",")):
            got = {True: [], False: []}
            for i in range(a.repeats):
                for numba in (True, False):
                    tag = "compiled" if numba else "numpy"
                    r = fit(a.capture, a.lights, model, res, out / f"{model}_{res}_{tag}_{i}", numba, a.holdout)
                    print(f"bench_kernel: {model} {res}² {tag:8s} {r['total']:7.1f} s "
                          f"(specular stages {sum(r['stages'].values()):6.1f} s) held-out {r['holdout']} "
                          f"[{'; '.join(r['kernels'])}]",
                          flush=True)
                    got[numba].append(r)
            c, n = got[True], got[False]
            tc, tn = np.median([r["total"] for r in c]), np.median([r["total"] for r in n])
            sc = np.median([sum(r["stages"].values()) for r in c])
            sn = np.median([sum(r["stages"].values()) for r in n])
            rows.append((model, res, tc, tn, sc, sn, c[0]["holdout"], n[0]["holdout"],
                         maps_differ(c[0]["out"], n[0]["out"])))
    print("\nbench_kernel: model  res  compiled s  numpy s  slowdown  specular stages c/n s  "
          "held-out c/n  maps p99 diff")
    for model, res, tc, tn, sc, sn, hc, hn, d in rows:
        print(f"bench_kernel: {model:10s} {res:5d} {tc:9.1f} {tn:8.1f} {tn / tc:8.2f}x "
              f"{sc:9.1f} / {sn:6.1f} {_pct(hc)} / {_pct(hn)} {d:.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
