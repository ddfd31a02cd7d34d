"""The Flamenco job type (tools/flamenco/facelight.js), without a Flamenco Manager: Node checks
its syntax, then runs its compileJob against a recorder of Flamenco's `author` API (Task, Command,
addCommand, addDependency, addTask). Every command it makes must parse with FaceLight's own
command line, in the order and with the dependencies of a capture's chain."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from facelight_addon.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
JOB = ROOT / "tools" / "flamenco" / "facelight.js"
NODE = shutil.which("node") or shutil.which("nodejs")
pytestmark = pytest.mark.skipif(NODE is None, reason="no Node.js here to check the Flamenco job type")

HARNESS = """
const fs = require("fs"), vm = require("vm");
const tasks = [];
global.author = {
  Task: (name, type) => { const t = {name, type, commands: [], deps: []};
    t.addCommand = (c) => t.commands.push(c); t.addDependency = (d) => t.deps.push(d.name); return t; },
  Command: (kind, params) => ({kind, params}),
};
vm.runInThisContext(fs.readFileSync(process.argv[2], "utf8")
                    + "\\nglobalThis.compileJob = compileJob; globalThis.JOB_TYPE = JOB_TYPE;");
const job = {settings: JSON.parse(process.argv[3]), addTask: (t) => tasks.push(t)};
try { compileJob(job); } catch (e) { console.log(JSON.stringify({error: String(e)})); process.exit(0); }
console.log(JSON.stringify({tasks: tasks.map((t) => ({name: t.name, type: t.type, deps: t.deps,
  commands: t.commands})), settings: JOB_TYPE.settings.map((s) => s.key)}));
"""


def compile_job(tmp_path, settings: dict) -> dict:
    h = tmp_path / "harness.js"
    h.write_text(HARNESS)
    p = subprocess.run([NODE, str(h), str(JOB), json.dumps(settings)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


def cli_args(cmd) -> list[str]:
    """The FaceLight arguments of a task's `python -c` command, checked to put the checkout first
    on sys.path and to call the command line's main."""
    flag, code = cmd["params"]["args"]
    m = re.fullmatch(r'import sys; sys\.path\.insert\(0, (".*?")\); from facelight_addon\.cli import main; '
                     r'sys\.exit\(main\((\[.*\])\)\)', code)
    assert flag == "-c" and m, code
    assert json.loads(m.group(1)) in ("/opt/fl", "/fl")
    return json.loads(m.group(2))


def test_the_job_type_parses():
    p = subprocess.run([NODE, "--check", str(JOB)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr


def test_each_capture_is_a_chain_of_facelight_commands(tmp_path):
    settings = {"python": "/opt/fl/.venv/bin/python", "facelight": "/opt/fl", "captures": "/caps/a; /caps/b/",
                "lights": "", "model": "full", "resolution": 512, "holdout": "pair03,pair11", "out": "/out"}
    doc = compile_job(tmp_path, settings)
    assert set(doc["settings"]) >= set(settings)
    names = [t["name"] for t in doc["tasks"]]
    assert names == ["a: validate", "a: calibrate", "a: fit full 512", "a: report",
                     "b: validate", "b: calibrate", "b: fit full 512", "b: report"]
    assert [t["deps"] for t in doc["tasks"][:4]] == [[], ["a: validate"], ["a: calibrate"], ["a: fit full 512"]]
    parser = build_parser()
    for t in doc["tasks"]:
        (cmd,) = t["commands"]
        assert cmd["kind"] == "exec" and cmd["params"]["exe"] == settings["python"]
        args = cli_args(cmd)
        ns = parser.parse_args(args)  # a valid FaceLight command line
        assert ns.func.__name__ == f"cmd_{args[0]}"
    assert cli_args(doc["tasks"][2]["commands"][0]) == [
        "fit", "/caps/a", "--lights", "/out/a/lights.json", "--model", "full", "--resolution", "512",
        "--out", "/out/a/maps_full_512", "--holdout", "pair03,pair11"]


def test_a_shared_calibration_skips_calibrate_and_a_bad_resolution_is_refused(tmp_path):
    base = {"python": "python3", "facelight": "/fl", "captures": "/c/x", "model": "polarized", "resolution": 256,
            "holdout": "", "out": "/o"}
    doc = compile_job(tmp_path, {**base, "lights": "/day/lights.json"})
    assert [t["name"] for t in doc["tasks"]] == ["x: validate", "x: fit polarized 256", "x: report"]
    assert "/day/lights.json" in cli_args(doc["tasks"][1]["commands"][0])
    bad = compile_job(tmp_path, {**base, "lights": "", "resolution": 300})
    assert "power of two" in bad["error"]
    none = compile_job(tmp_path, {**base, "lights": "", "captures": " ; "})
    assert "no capture" in none["error"]
