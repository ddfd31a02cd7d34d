#!/usr/bin/env bash
# The main job on the embedded sample capture, as far as the pipeline exists:
# make the capture if it is not there yet (deterministic), validate it, reconstruct the LED bars
# as near-field lights from its mirror-sphere photos (lights.json, with reprojection previews),
# fit the appearance maps under those lights (maps/, fit.json; 256^2, about a minute on 2 cores,
# 512^2 about three; the synthetic photos have no subsurface scattering),
# then import it into Blender (bpy module) and render a camera in Cycles with the fitted maps
# under those lights beside its photo.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
py=$(./tools/venv.sh)
capture=${1:-sample_scenes/sample}
if [[ ! -f $capture/capture.json ]]; then
  "$py" -m facelight_addon synth "$capture" --preset sample --seed 0
fi
"$py" -m facelight_addon validate "$capture"
"$py" -m facelight_addon calibrate "$capture" --preview
"$py" -m facelight_addon fit "$capture" --lights "$capture/lights.json" --model polarized --resolution 256 --no-sss \
  --holdout pair03,pair07,pair11,pair15
"$py" -m facelight_addon compare "$capture" --lights "$capture/lights.json" --maps "$capture/maps"
