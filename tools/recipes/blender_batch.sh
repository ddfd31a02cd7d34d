#!/usr/bin/env bash
# `batch` with Blender's Python as the workers' (docs/batch.md), as CI runs it, from the
# repository root on the host:
#
#   tools/recipes/blender_batch.sh USER CAPTURE WORK
#
# USER: a Blender user folder with the FaceLight extension installed (tools/recipes/ci.sh leaves
# one in its WORK/user). Installs dask[distributed] (requirements.txt's pin) for Blender's Python
# 3.13 into WORK/py313, starts a scheduler from the venv, one Dask worker inside the real Blender
# 4.3 (tools/recipes/blender_worker.py, through blender-real), and runs a manifest of CAPTURE
# (validate, calibrate, fit positional 256^2, compare, report) through `batch --scheduler`. Checks
# that every step is done, that each ran in Blender's Python and the compare (which renders with
# Cycles) in Blender itself; stops the worker and the scheduler.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd -P)
cd "$root"
user=$(realpath "$1") capture=$(realpath "$2") work=$(realpath -m "$3")
shared=${FACELIGHT_SHARED:-$(dirname "$root")/shared}
py=$(./tools/venv.sh)
port=${FACELIGHT_BATCH_PORT:-8799}
rm -rf "$work" && mkdir -p "$work"
pin=$(grep -E '^dask\[distributed\]==' requirements.txt)
"$py" -m pip install -q --target "$work/py313" --python-version 3.13 --only-binary=:all: \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 "$pin"
cp -r "$capture" "$work/c1"
cat > "$work/manifest.toml" <<TOML
version = 1
[defaults]
steps = ["validate", "calibrate", "fit", "compare", "report"]
fits = [{model = "positional", resolution = 256}]
holdout = ["pair12"]
[[captures]]
path = "c1"
TOML
PYTHONPATH=$root "$(dirname "$py")/dask" scheduler --host 127.0.0.1 --port "$port" --no-dashboard \
  >"$work/scheduler.log" 2>&1 &
sched=$!
site=$user/extensions/.local/lib/python3.13/site-packages
bash "$shared/tools/blender-real" shell env BLENDER_USER_RESOURCES="$user" PYTHONPATH="$work/py313:$site" \
  blender --background --factory-startup --python-use-system-env --python tools/recipes/blender_worker.py -- \
  "tcp://127.0.0.1:$port" --name blender-0 >"$work/worker.log" 2>&1 &
worker=$!
cleanup() { kill "$sched" 2>/dev/null || true; sleep 1; kill "$worker" 2>/dev/null || true; }
trap cleanup EXIT
for _ in $(seq 120); do grep -q "Registered to" "$work/worker.log" 2>/dev/null && break; sleep 1; done
grep -q "Registered to" "$work/worker.log" || { echo "blender_batch: the Blender worker did not register" >&2; tail -20 "$work/worker.log" >&2; exit 1; }
"$py" -m facelight_addon batch "$work/manifest.toml" --scheduler "tcp://127.0.0.1:$port" --retries 0
"$py" - "$work" <<'PY'
import json, sys
from pathlib import Path
work = Path(sys.argv[1])
doc = json.loads((work / "batch" / "batch.json").read_text())
rows = [r for c in doc["captures"] for r in c["steps"]]
assert [r["status"] for r in rows] == ["done"] * 5, rows
for r in rows:
    first = Path(r["log"]).read_text().splitlines()[0]
    if r["kind"] == "compare":  # renders: in the worker's own Blender, with bpy
        assert first.startswith("# /usr/bin/blender --background"), first
    else:
        assert "python3.13" in first, first  # the step ran in Blender's Python, not the venv's
print("blender_batch: ok: " + ", ".join(f"{r['step']} {r['seconds']:.1f} s" for r in rows))
PY
