"""One batch step: the command line's own command in a child process, with its threads pinned,
its log in a file, its peak memory measured, and a record of the content hash of its inputs, so
that a re-run skips a step whose outputs exist and whose inputs have not changed.

A step is a plain function of plain data (`run_step(step: dict)`), so a Dask worker anywhere
runs it; it raises StepFailed (which Dask retries) when the command fails."""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
import platform
import signal
import subprocess
import sys
import time
from pathlib import Path

from .. import __version__
from ..base.atomic import write_json_atomic, write_text_atomic
from ..base.process import PARENT_ENV, wait_with_peak

#: the core's package folder's parent: the child process imports facelight_addon from there
PACKAGE_ROOT = Path(__file__).resolve().parents[2]
#: what a batch writes into a capture-sized folder, left out of the capture's content hash
OUTPUT_NAMES = ("maps", "renders", "report", "preview", "lights.json")
THREAD_VARIABLES = ("FACELIGHT_THREADS",  # the core's own pools (base.threads)
                    "NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                    "VECLIB_MAXIMUM_THREADS")  # the last: Accelerate's BLAS (macOS numpy/scipy wheels)


class StepFailed(Exception):
    """A step's command failed: `step` its id, `message` the key error line (picklable)."""

    def __init__(self, step: str, message: str):
        super().__init__(f"{step}: {message}")
        self.step, self.message = step, message

    def __reduce__(self):
        return (StepFailed, (self.step, self.message))


#: files the desktop writes into folders (Windows' thumbnail cache and folder settings): not the capture's
DESKTOP_FILES = frozenset({"Thumbs.db", "desktop.ini"})
#: content hashes this process has computed, by path and the files' (name, size, mtime): every
#: step of a capture hashes the capture, and a worker runs several of them
_HASHES: dict = {}


def _hashed_files(path: Path, skip_outputs: bool) -> tuple[Path, list[Path]]:
    """(base, files) a content hash reads: the file itself, or a folder's files sorted by their
    POSIX relative paths, so every OS hashes them in one order (Windows' paths sort ignoring case);
    hidden files, the desktop's own (Thumbs.db, desktop.ini) and, with `skip_outputs`, a capture's
    own outputs left out."""
    if path.is_file():
        return path.parent, [path]
    files = []
    for p in sorted(path.rglob("*"), key=lambda q: q.relative_to(path).as_posix()):
        rel = p.relative_to(path).parts
        if not p.is_file() or any(part.startswith(".") for part in rel) or rel[-1] in DESKTOP_FILES:
            continue
        if skip_outputs and (rel[0] in OUTPUT_NAMES or rel[0].startswith("maps_")):
            continue
        files.append(p)
    return path, files


def content_hash(path: Path, skip_outputs: bool = False) -> str:
    """sha256 over a file's bytes, or a folder's files (relative paths and bytes, sorted; a
    capture's own outputs left out with `skip_outputs`); "missing" when there is nothing. Read
    once per process while the files' sizes and modification times stay the same."""
    path = Path(path)
    if not (path.is_file() or path.is_dir()):
        return "missing"
    base, files = _hashed_files(path, skip_outputs)
    signature = tuple((str(p), st.st_size, st.st_mtime_ns) for p, st in ((p, p.stat()) for p in files))
    key = (str(path.resolve()), skip_outputs, signature)
    if key in _HASHES:
        return _HASHES[key]
    h = hashlib.sha256()
    for p in files:
        h.update(p.relative_to(base).as_posix().encode() + b"\0")  # the same hash on every OS
        with open(p, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    _HASHES[key] = h.hexdigest()
    return _HASHES[key]


def inputs_hash(step: dict) -> str:
    """The hash of everything a step's result depends on: its command's arguments (its output
    paths left out), FaceLight's version, and the content of each input path."""
    contents = {k: content_hash(Path(v), skip_outputs=(k == "capture")) for k, v in sorted(step["inputs"].items())}
    doc = {"step": step["kind"], "args": step["args_key"], "version": __version__, "inputs": contents}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def _die_with_parent():  # the child is killed with its worker (Linux: prctl PR_SET_PDEATHSIG)
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)
    except (OSError, AttributeError):
        pass


#: steps that render with Cycles: inside a Blender worker they run in a Blender, not its Python
BLENDER_STEPS = frozenset({"compare"})


def _blender_binary() -> str | None:
    """The Blender executable this worker runs in, if it runs in one (a Dask worker started inside
    `blender --background`, tools/recipes/blender_worker.py); looked up without importing bpy."""
    app = getattr(sys.modules.get("bpy"), "app", None)
    try:
        return getattr(app, "binary_path", "") or None
    except Exception:  # noqa: BLE001 - a half-initialised bpy: no Blender to use
        return None


def command(step: dict) -> list[str]:
    """The child's command line: this Python running the CLI (inside Blender, sys.executable is
    its bundled Python), or, for a step that renders, inside a Blender worker, that Blender in
    the background running the same CLI (its Python alone has no bpy)."""
    args = list(step["argv"])
    blender = _blender_binary() if step["kind"] in BLENDER_STEPS else None
    if blender:
        expr = (f"import sys; sys.path.insert(0, {str(PACKAGE_ROOT)!r}); from facelight_addon.cli import main; "
                f"sys.exit(main({args!r}))")
        # --python-use-system-env: Blender's Python then reads PYTHONPATH (the checkout, the
        # extension's wheels) as the worker's did
        return [blender, "--background", "--factory-startup", "--python-use-system-env", "--python-exit-code",
                "1", "--python-expr", expr]
    return [sys.executable, "-m", "facelight_addon", *args]


def _key_error(log: Path) -> str:
    lines = log.read_text(encoding="utf-8", errors="replace").splitlines() if log.is_file() else []
    errs = [ln for ln in lines if ln.startswith("facelight: error:")]
    if errs:
        return errs[-1].removeprefix("facelight: error: ")
    tail = [ln for ln in lines if ln.strip()]
    return tail[-1][:300] if tail else "no output"


def run_step(step: dict, *upstream) -> dict:
    """Run one step (or skip it: outputs there, inputs unchanged). `upstream`: the results of
    the steps it depends on (Dask passes them once they are done; their content is read from
    disk by the hash). Returns {id, status, seconds, peak_rss_bytes, threads, log, ...}."""
    t0 = time.perf_counter()
    record_path = Path(step["record"])
    outputs = [Path(p) for p in step["outputs"]]
    key = inputs_hash(step)
    if record_path.is_file():
        try:
            rec = json.loads(record_path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError):
            rec = {}
        if rec.get("inputs_hash") == key and all(p.exists() for p in outputs):
            return {**rec, "status": "skipped", "why": "outputs exist and the inputs' content hash is unchanged",
                    "seconds": round(time.perf_counter() - t0, 3), "ran_seconds": rec.get("seconds")}
    log = Path(step["log"])
    log.parent.mkdir(parents=True, exist_ok=True)
    for p in outputs:
        p.parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(PACKAGE_ROOT), os.environ.get("PYTHONPATH", "")]))
    for v in THREAD_VARIABLES:
        env[v] = str(step["threads"])
    env["PYTHONUTF8"] = "1"  # the child's output is UTF-8 on every OS (Windows' default: the code page)
    env[PARENT_ENV] = str(os.getpid())  # the child stops when this worker dies (macOS, Windows; Linux: prctl too)
    with open(log, "w", encoding="utf-8") as f:
        f.write(f"# {' '.join(command(step))}\n# threads {step['threads']}\n")
        f.flush()
        proc = subprocess.Popen(command(step), stdout=f, stderr=subprocess.STDOUT, env=env, cwd=str(PACKAGE_ROOT),
                                preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None)
        _, peak = wait_with_peak(proc)
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        raise StepFailed(step["id"], f"exit {proc.returncode}: {_key_error(log)} (log {log})")
    if step.get("log_output"):  # a command that writes nothing itself (validate): its output is its result
        write_text_atomic(step["log_output"], log.read_text(encoding="utf-8", errors="replace"))
    missing = [str(p) for p in outputs if not p.exists()]
    if missing:
        raise StepFailed(step["id"], f"finished without writing {missing[0]} (log {log})")
    rec = {"id": step["id"], "status": "done", "inputs_hash": key, "seconds": round(seconds, 3),
           "peak_rss_bytes": peak, "threads": step["threads"], "log": str(log),
           "outputs": [str(p) for p in outputs], "host": platform.node(),
           "finished": time.strftime("%Y-%m-%dT%H:%M:%S")}
    write_json_atomic(record_path, rec)
    return rec
