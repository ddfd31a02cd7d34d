#!/usr/bin/env bash
# The main job on a sample capture: validate it, reconstruct the LED bars as near-field lights
# from its mirror-sphere photos (lights.json, with reprojection previews), fit the appearance maps
# with each lighting model at 256^2 holding two pair frames out (maps_baseline/, maps_positional/,
# maps_polarized/, and maps/ for full), render a held-out frame in Cycles beside its photo
# (renders/), and write the report (report/index.html, report.md, report.json).
#
#   tools/run_sample.sh [CAPTURE] [PRESET]
#
# CAPTURE defaults to the embedded sample, sample_scenes/studio_small (committed: nothing is
# rendered). A capture that does not exist yet is rendered first with `synth --preset PRESET`
# (make sample-full: the big sample, 16-30 minutes of Cycles on 2 cores).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
py=$(./tools/venv.sh)
capture=${1:-sample_scenes/studio_small}
preset=${2:-small}
fl() { "$py" -m facelight_addon "$@"; }
if [[ ! -f $capture/capture.json ]]; then
  extra=()
  [[ $preset == small ]] && extra=(--skin principled-sss)
  fl synth "$capture" --preset "$preset" --seed 0 "${extra[@]}"
fi
# two pair frames held out: the first of each elevation row after the first pair
holdout=$("$py" - "$capture" <<'PY'
import json, sys
frames = [f["name"] for f in json.load(open(sys.argv[1] + "/capture.json"))["frames"] if f["name"] != "all_on"]
print(",".join([frames[2], frames[-3]] if len(frames) >= 6 else frames[-1:]))
PY
)
first=${holdout%%,*}
twin=()
[[ -d $capture/gt/twin ]] && twin=(--noise-twin)  # a synthetic capture's noise twin: errors without the photos' noise
t0=$SECONDS
fl validate "$capture"
fl calibrate "$capture" --preview
for model in baseline positional polarized full; do
  out=$capture/maps_$model
  [[ $model == full ]] && out=$capture/maps
  fl fit "$capture" --lights "$capture/lights.json" --model "$model" --resolution 256 --holdout "$holdout" \
    "${twin[@]}" --out "$out"
done
fl compare "$capture" --lights "$capture/lights.json" --maps "$capture/maps" --frame "$first"
fl report "$capture"
echo "facelight: sample done in $((SECONDS - t0)) s; open $capture/report/index.html" >&2
