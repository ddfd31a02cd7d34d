"""`batch`: a manifest's captures as chains of steps on Dask distributed (a LocalCluster by
default, or a running scheduler), resumable by content hash, retried, logged per step, with a
batch.json summary. docs/batch.md.

Layout of OUT (default: the manifest's folder / "batch"):

    OUT/batch.json                       the summary (per capture and step)
    OUT/_lights/NAME/lights.json         a shared calibration
    OUT/CAPTURE/validate.txt             the validator's output
    OUT/CAPTURE/lights.json              the capture's own calibration
    OUT/CAPTURE/maps_MODEL_R/            each fit (maps and fit.json)
    OUT/CAPTURE/renders/                 the Cycles compare (of the first fit)
    OUT/CAPTURE/report/                  the report
    OUT/CAPTURE/.batch/STEP.json         each step's record (the hash of its inputs)
    OUT/logs/CAPTURE.STEP.log            each step's output

The captures themselves are only read.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from ..base.atomic import write_json_atomic
from ..base.errors import FaceLightError
from ..base.process import physical_memory_bytes
from ..base.threads import available_cores
from .manifest import CaptureSpec, Manifest, load_manifest
from .steps import StepFailed, run_step

#: a fit's peak memory by resolution (fit.json peak_memory_bytes of the full model on the
#: principled-sss bench capture, 12 cameras x 17 frames: docs/fit.md), used when OUT holds no fit
#: of that resolution yet; 20 % is added for the child's Python and a safety margin
FIT_PEAK_BYTES = {256: 1.98 * 2 ** 30, 512: 2.88 * 2 ** 30, 1024: 3.73 * 2 ** 30, 2048: 8.0 * 2 ** 30,
                  4096: 24.0 * 2 ** 30}
MARGIN = 1.2
#: the other steps' peak (calibrate, compare's Blender, report)
OTHER_PEAK_BYTES = 2.0 * 2 ** 30


@dataclass
class BatchResult:
    out_dir: Path
    summary: dict

    @property
    def failed(self) -> int:
        return self.summary["counts"]["failed"]


def total_memory() -> int:
    """The machine's memory; 8 GiB when the OS does not say (a modest machine: fewer workers)."""
    return physical_memory_bytes() or 8 * 2 ** 30


def measured_peak(out: Path, R: int) -> tuple[float, str]:
    """The largest peak of the fits of resolution R already in OUT, else the table's."""
    peaks = []
    for p in out.glob(f"*/maps_*_{R}/fit.json"):
        try:
            peaks.append(float(json.loads(p.read_text(encoding="utf-8")).get("peak_memory_bytes") or 0))
        except (OSError, ValueError):
            continue
    if peaks and max(peaks) > 0:
        return max(peaks), f"measured: the largest fit.json peak of {len(peaks)} earlier {R}^2 fits in {out}"
    return FIT_PEAK_BYTES.get(R, FIT_PEAK_BYTES[4096]), "FaceLight's measured bench peak for this resolution"


def plan_workers(manifest: Manifest, out: Path, requested: int | None, cores: int) -> dict:
    """How many workers, with how much memory and how many threads each: no more workers than
    cores, nor than fit in 80 % of the memory at the largest fit's peak (plus MARGIN)."""
    Rmax = max(f.resolution for c in manifest.captures for f in c.fits)
    peak, source = measured_peak(out, Rmax)
    need = max(peak * MARGIN, OTHER_PEAK_BYTES)
    mem = total_memory()
    by_mem = max(1, int(0.8 * mem // need))
    n = max(1, min(requested or cores, cores, by_mem))
    return {"workers": n, "threads_per_step": max(1, cores // n), "memory_limit_bytes": int(need),
            "memory_source": source, "largest_resolution": Rmax, "machine_memory_bytes": int(mem), "cores": cores,
            "limited_by": "memory" if by_mem < min(requested or cores, cores) else
            ("cores" if (requested or cores) > cores else "request")}


def build_steps(m: Manifest, out: Path, threads: int) -> list[dict]:
    """Every step as plain data, with the ids of the steps it depends on."""
    steps, order = {}, []

    def add(sid, kind, argv, inputs, outputs, deps, args_key, capture) -> dict:
        steps[sid] = {"id": sid, "kind": kind, "argv": [str(a) for a in argv], "inputs": {k: str(v) for k, v in
                                                                                            inputs.items()},
                      "outputs": [str(p) for p in outputs], "deps": deps, "args_key": args_key,
                      "record": str(out / (capture or "_lights") / ".batch" / f"{sid.replace('/', '.')}.json"),
                      "log": str(out / "logs" / f"{sid.replace('/', '.')}.log"), "threads": threads,
                      "capture": capture}
        order.append(sid)
        return steps[sid]

    used_shared = {c.lights for c in m.captures if c.lights in m.lights}
    for name in sorted(used_shared):
        s = m.lights[name]
        lj = out / "_lights" / name / "lights.json"
        add(f"_lights/{name}/calibrate", "calibrate", ["calibrate", s.capture, "--out", lj], {"capture": s.capture},
            [lj], [], {"shared": name}, None)
    for c in m.captures:
        cdir = out / c.name
        last = []
        if "validate" in c.steps:
            sid = f"{c.name}/validate"
            add(sid, "validate", ["validate", c.path], {"capture": c.path}, [cdir / "validate.txt"], [],
                {}, c.name)["log_output"] = str(cdir / "validate.txt")
            last = [sid]
        lights_dep, lights = _lights_of(c, out, m, add, last)
        fit_dirs = []
        for f in c.fits if "fit" in c.steps else ():
            fd = cdir / f"maps_{f.key}"
            argv = ["fit", c.path, "--lights", lights, "--model", f.model, "--resolution", f.resolution, "--out", fd]
            if f.holdout:
                argv += ["--holdout", ",".join(f.holdout)]
            add(f"{c.name}/fit_{f.key}", "fit", argv, {"capture": c.path, "lights": lights}, [fd / "fit.json"],
                lights_dep, {"model": f.model, "resolution": f.resolution, "holdout": list(f.holdout)}, c.name)
            fit_dirs.append((f"{c.name}/fit_{f.key}", fd))
        renders = cdir / "renders"
        if "compare" in c.steps and fit_dirs:
            argv = ["compare", c.path, "--lights", lights, "--maps", fit_dirs[0][1], "--out", renders,
                    "--samples", c.samples]
            if c.compare_frame:
                argv += ["--frame", c.compare_frame]
            add(f"{c.name}/compare", "compare", argv, {"capture": c.path, "lights": lights, "maps": fit_dirs[0][1]},
                [renders / "compare.json"], [fit_dirs[0][0]], {"frame": c.compare_frame, "samples": c.samples},
                c.name)
        if "report" in c.steps:
            argv = ["report", c.path, "--out", cdir / "report", "--lights", lights]
            inputs = {"capture": c.path, "lights": lights}
            deps = list(lights_dep) + [sid for sid, _ in fit_dirs]
            for sid, fd in fit_dirs:
                argv += ["--fits", fd]
                inputs[f"fit {fd.name}"] = fd / "fit.json"
            if "compare" in c.steps and fit_dirs:
                argv += ["--renders", renders]
                inputs["compare"] = renders / "compare.json"
                deps.append(f"{c.name}/compare")
            add(f"{c.name}/report", "report", argv, inputs, [cdir / "report" / "index.html"], deps, {}, c.name)
    return [steps[s] for s in order]


def _lights_of(c: CaptureSpec, out: Path, m: Manifest, add, last) -> tuple[list[str], Path]:
    if c.lights in m.lights:
        return [f"_lights/{c.lights}/calibrate"], out / "_lights" / c.lights / "lights.json"
    if c.lights != "calibrate":
        return [], Path(c.lights)
    lj = out / c.name / "lights.json"
    if "calibrate" not in c.steps:
        return [], lj
    sid = f"{c.name}/calibrate"
    add(sid, "calibrate", ["calibrate", c.path, "--out", lj], {"capture": c.path}, [lj], list(last), {}, c.name)
    return [sid], lj


def _bar(done: int, total: int, width: int = 20) -> str:
    """[#######-------------] 7/20: the progress bar of the step lines (futures as they complete)."""
    k = int(round(width * done / max(total, 1)))
    return f"[{'#' * k}{'-' * (width - k)}] {done}/{total}"


def run_batch(manifest_path, out=None, scheduler: str | None = None, workers: int | None = None,
              retries: int = 2, progress: Callable[[str], None] | None = None, cluster_kwargs=None) -> BatchResult:
    say = progress or (lambda m: None)
    t0 = time.perf_counter()
    m = load_manifest(manifest_path)
    out = Path(out) if out is not None else Path(manifest_path).resolve().parent / "batch"
    out.mkdir(parents=True, exist_ok=True)
    for c in m.captures:
        if not (c.path / "capture.json").is_file():
            raise FaceLightError(f"batch manifest: captures[{m.captures.index(c)}].path: no capture.json there",
                                 str(c.path))
    cores = available_cores()  # a farm job's or container's cpuset, not the whole machine's
    plan = plan_workers(m, out, workers, cores)
    steps = build_steps(m, out, plan["threads_per_step"])
    from distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler in (None, "", "local"):
        cluster = LocalCluster(n_workers=plan["workers"], threads_per_worker=1, processes=True,
                               memory_limit=plan["memory_limit_bytes"], dashboard_address=None,
                               **(cluster_kwargs or {}))
        client = Client(cluster)
        where = f"LocalCluster, {plan['workers']} workers"
    else:
        client = Client(scheduler)
        where = f"scheduler {scheduler}"
        plan = {**plan, "workers": len(client.scheduler_info().get("workers", {})),
                "note": "an existing scheduler: its workers' memory limits are its own"}
    say(f"batch: {len(m.captures)} captures, {len(steps)} steps on {where} ({plan['threads_per_step']} threads a "
        f"step; memory {plan['memory_limit_bytes'] / 2 ** 30:.1f} GiB a worker, {plan['limited_by']})")
    results: dict[str, dict] = {}
    try:
        futures = {}
        for s in steps:
            futures[s["id"]] = client.submit(run_step, s, *[futures[d] for d in s["deps"]], key=f"facelight-{s['id']}-"
                                             f"{time.time_ns()}", retries=retries, pure=False)
        back = {f.key: sid for sid, f in futures.items()}
        done = 0
        for fut in as_completed(list(futures.values())):
            sid = back[fut.key]
            done += 1
            if fut.status == "finished":
                r = fut.result()
                results[sid] = r
                say(f"batch: {_bar(done, len(steps))} {sid}: {r['status']}"
                    + (f" in {r['seconds']:.1f} s" if r["status"] == "done" else ""))
            else:
                exc = fut.exception()
                if isinstance(exc, StepFailed) and exc.step != sid:
                    results[sid] = {"id": sid, "status": "not run", "why": f"{exc.step} failed"}
                else:
                    msg = exc.message if isinstance(exc, StepFailed) else f"{type(exc).__name__}: {exc}"
                    results[sid] = {"id": sid, "status": "failed", "error": msg, "retries": retries}
                say(f"batch: {_bar(done, len(steps))} {sid}: {results[sid]['status']}"
                    f" ({results[sid].get('error') or results[sid].get('why')})")
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    summary = {"version": 1, "manifest": str(m.path), "out": str(out), "scheduler": where, "plan": plan,
               "retries": retries, "seconds": round(time.perf_counter() - t0, 3), "captures": []}
    def row(s):
        r = results.get(s["id"], {"status": "not run"})
        return {"step": s["id"], "kind": s["kind"], "status": r["status"], "seconds": r.get("seconds"),
                "ran_seconds": r.get("ran_seconds"), "peak_rss_bytes": r.get("peak_rss_bytes"),
                "threads": r.get("threads", s["threads"]), "error": r.get("error"), "why": r.get("why"),
                "log": s["log"], "outputs": s["outputs"]}

    summary["shared_lights"] = [row(s) for s in steps if s["capture"] is None]
    for c in m.captures:
        summary["captures"].append({"name": c.name, "path": str(c.path), "lights": c.lights,
                                    "steps": [row(s) for s in steps if s["capture"] == c.name]})
    every = summary["shared_lights"] + [r for c in summary["captures"] for r in c["steps"]]
    summary["counts"] = {k: sum(r["status"] == k for r in every) for k in ("done", "skipped", "failed", "not run")}
    write_json_atomic(out / "batch.json", summary)
    return BatchResult(out, summary)
