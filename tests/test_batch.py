"""`batch` on loopback: a LocalCluster of 2 workers runs a 3-capture manifest of tiny captures
(one shared calibration); a worker killed mid-fit leaves no half-written maps and its step is
retried elsewhere; a re-run skips every finished step by hash; a changed input re-runs only what
depends on it; a malformed manifest is one line naming the entry."""

from __future__ import annotations

import json
import os
import shutil
import signal
import threading
import time
from pathlib import Path

import pytest
from cli_helpers import report_cli as cli

from facelight_addon.base.errors import FaceLightError
from facelight_addon.batch import load_manifest, run_batch

pytestmark = pytest.mark.slow

MANIFEST = """
version = 1
[defaults]
steps = ["validate", "calibrate", "fit", "report"]
fits = [{model = "positional", resolution = 256}]
holdout = ["pair12"]
[[lights]]
name = "day1"
capture = "c1"
[[captures]]
path = "c1"
lights = "day1"
[[captures]]
path = "c2"
lights = "day1"
[[captures]]
path = "c3"
lights = "day1"
"""


@pytest.fixture(scope="module")
def batch_dir(tiny_master, tmp_path_factory):
    d = tmp_path_factory.mktemp("batch")
    for n in ("c1", "c2", "c3"):
        shutil.copytree(tiny_master, d / n, ignore=shutil.ignore_patterns("maps*", "report", "renders"))
    (d / "manifest.toml").write_text(MANIFEST)
    return d


def _statuses(summary) -> dict:
    rows = summary["shared_lights"] + [r for c in summary["captures"] for r in c["steps"]]
    return {r["step"]: r["status"] for r in rows}


def _fit_children(capture: Path) -> list[int]:
    """PIDs of the running `fit` children for `capture`, from /proc."""
    out = []
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            argv = (p / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"facelight_addon" in argv and b"fit" in argv and str(capture).encode() in argv:
            out.append(int(p.name))
    return out


def _parent(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])


def test_two_workers_run_three_captures_and_survive_a_killed_worker(batch_dir):
    """The first run: while c2's fit runs, its worker process is killed (SIGKILL). The batch
    finishes with every step done; c2's maps are whole (the fit writes atomically)."""
    killed = {}

    def killer():
        deadline = time.time() + 300
        while time.time() < deadline and not killed:
            log = batch_dir / "batch" / "logs" / "c2.fit_positional_256.log"
            kids = _fit_children(batch_dir / "c2")
            if kids and log.is_file() and "level 256" in log.read_text():
                worker = _parent(kids[0])
                os.kill(worker, signal.SIGKILL)
                killed["worker"], killed["child"] = worker, kids[0]
                return
            time.sleep(0.2)

    t = threading.Thread(target=killer, daemon=True)
    t.start()
    res = run_batch(batch_dir / "manifest.toml", workers=2, retries=1)
    t.join(5)
    st = _statuses(res.summary)
    print(json.dumps(res.summary["plan"]), st, killed)
    assert killed, "the fit of c2 was never seen running"
    assert set(st.values()) == {"done"} and len(st) == 1 + 3 * 3
    assert res.summary["plan"]["workers"] == 2 and res.summary["plan"]["threads_per_step"] >= 1
    for c in ("c1", "c2", "c3"):
        maps = batch_dir / "batch" / c / "maps_positional_256"
        rep = json.loads((maps / "fit.json").read_text())
        assert rep["model"] == "positional" and (maps / "diffuse.exr").is_file()
        assert (batch_dir / "batch" / c / "report" / "index.html").is_file()
    assert not list((batch_dir / "batch" / "c2").glob(".maps_*"))  # no temporary left behind
    doc = json.loads((batch_dir / "batch" / "batch.json").read_text())
    assert doc["counts"]["done"] == 10 and all(r["seconds"] > 0 for c in doc["captures"] for r in c["steps"])
    fit_rows = [r for c in doc["captures"] for r in c["steps"] if r["kind"] == "fit"]
    assert all(r["peak_rss_bytes"] > 100 * 2 ** 20 for r in fit_rows)


def test_a_rerun_skips_every_finished_step(batch_dir):
    res = run_batch(batch_dir / "manifest.toml", workers=2)
    assert set(_statuses(res.summary).values()) == {"skipped"}


def test_a_changed_input_reruns_only_what_depends_on_it(batch_dir):
    """c3's fit holds another frame out: c3's fit and report run again, nothing else."""
    (batch_dir / "manifest.toml").write_text(MANIFEST + 'holdout = ["pair03"]\n')
    res = run_batch(batch_dir / "manifest.toml", workers=2)
    st = _statuses(res.summary)
    ran = {k for k, v in st.items() if v == "done"}
    assert ran == {"c3/fit_positional_256", "c3/report"}, st
    assert all(v == "skipped" for k, v in st.items() if k not in ran)
    rep = json.loads((batch_dir / "batch" / "c3" / "maps_positional_256" / "fit.json").read_text())
    assert [f for f, d in rep["frames"].items() if not d["fit"]] == ["pair03"]
    (batch_dir / "manifest.toml").write_text(MANIFEST)


def test_a_failing_step_is_retried_then_marked_failed_and_the_rest_goes_on(batch_dir, tmp_path):
    d = tmp_path / "f"
    shutil.copytree(batch_dir / "c1", d / "good")
    shutil.copytree(batch_dir / "c1", d / "bad")
    (d / "manifest.json").write_text(json.dumps({"captures": [
        {"path": "good", "lights": str(batch_dir / "batch" / "_lights" / "day1" / "lights.json"),
         "steps": ["fit"], "fits": [{"model": "positional", "resolution": 256}]},
        {"path": "bad", "steps": ["fit", "report"], "lights": str(batch_dir / "batch" / "_lights" / "day1" /
                                                                    "lights.json"),
         "fits": [{"model": "positional", "resolution": 256, "holdout": ["no_such_frame"]}]}]}))
    res = run_batch(d / "manifest.json", workers=2, retries=1)
    st = _statuses(res.summary)
    assert st == {"good/fit_positional_256": "done", "bad/fit_positional_256": "failed", "bad/report": "not run"}
    bad = next(r for c in res.summary["captures"] for r in c["steps"] if r["status"] == "failed")
    assert "no_such_frame" in bad["error"] and res.failed == 1


def _set_fit_model(doc):
    doc["captures"][1]["fits"] = [{"model": "fancy", "resolution": 256}]


def _set_steps(doc):
    doc["captures"][0]["steps"] = ["validate", "paint"]


def _set_lights(doc):
    doc["captures"][2]["lights"] = "day9"


def _set_path(doc):
    doc["captures"][1]["path"] = 7


@pytest.mark.parametrize("change, where", [(_set_fit_model, "captures[1].fits[0].model"),
                                           (_set_steps, "captures[0].steps"),
                                           (_set_lights, "captures[2].lights"),
                                           (_set_path, "captures[1].path")])
def test_a_malformed_manifest_is_one_line_naming_the_entry(batch_dir, tmp_path, change, where):
    doc = {"version": 1, "lights": [{"name": "day1", "capture": str(batch_dir / "c1")}],
           "captures": [{"path": str(batch_dir / c), "lights": "day1"} for c in ("c1", "c2", "c3")]}
    change(doc)
    m = tmp_path / "m.json"
    m.write_text(json.dumps(doc))
    with pytest.raises(FaceLightError) as e:
        load_manifest(m)
    assert where in str(e.value) and str(m) in str(e.value) and "\n" not in str(e.value)
    proc = cli("batch", m)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    errors = [ln for ln in proc.stderr.splitlines() if ln.startswith("facelight: error:")]
    assert len(errors) == 1 and where in errors[0]
