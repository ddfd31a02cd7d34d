#!/usr/bin/env bash
# The scripted GUI walk of FaceLight in Blender 4.3 (../shared/tools/blender-real: Xvfb, xdotool,
# ImageMagick), as root from the repository root:
#
#   tools/gui_walk.sh [--zip dist/facelight-X.zip] [--work build/gui_walk] [--update-docs]
#
# Makes the tiny capture (synth --preset tiny --seed 0) in WORK, starts Blender's GUI under Xvfb
# with a fresh user folder (WORK/user) and tools/gui_walk.py, which installs the zip (default: built
# from the checkout into WORK.dist, as `make extension` does; wheels from wheels/), imports the capture through the file
# browser, detects, annotates one corner, reconstructs the lights, fits 256² and renders the
# comparison, taking a screenshot of each step (WORK/shots). WORK/walk.json says what each step
# found; the exit status is 0 only when every step passed. --update-docs writes the screenshots,
# reduced, to docs/images/gui_walk_*.png. docs/blender.md, "The GUI walk", describes it.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd -P)
cd "$root"

if [[ ${1:-} == --inside ]]; then  # inside blender-real's chroot: ZIP CAPTURE WORK
  zip=$2 capture=$3 work=$4
  Xvfb :73 -screen 0 1600x900x24 >/dev/null 2>&1 & xvfb=$!
  trap 'kill $xvfb 2>/dev/null || true' EXIT
  sleep 1
  rc=0
  DISPLAY=:73 BLENDER_USER_RESOURCES=$work/user timeout "${WALK_TIMEOUT:-1500}" \
    blender --factory-startup --python tools/gui_walk.py -- "$zip" "$capture" "$work" \
    >"$work/blender.log" 2>&1 || rc=$?
  grep '^gui_walk' "$work/blender.log" || true
  exit $rc
fi

zip="" work=$root/build/gui_walk update_docs=0
while [[ $# -gt 0 ]]; do
  case $1 in
    --zip) zip=$(realpath "$2"); shift 2 ;;
    --work) work=$(realpath -m "$2"); shift 2 ;;
    --update-docs) update_docs=1; shift ;;
    *) sed -n '2,15p' "$0"; exit 2 ;;
  esac
done
shared=${FACELIGHT_SHARED:-$(dirname "$root")/shared}
blender_real=$shared/tools/blender-real
[[ $work == "$root"/* ]] || { echo "gui_walk: error: --work must be inside $root (blender-real sees only it)" >&2; exit 2; }
py=$(./tools/venv.sh)
rm -rf "$work" "$work.dist"
mkdir -p "$work"
if [[ -z $zip ]]; then  # the checkout as it is (an older zip in dist/ would walk older code)
  "$py" tools/build_extension.py --out "$work.dist" | tail -1
  zip=$(ls -t "$work.dist"/facelight-*-linux_x64.zip | head -1)
fi
"$py" -m facelight_addon synth "$work/tiny" --preset tiny --seed 0 2>&1 | tail -1
rc=0
bash "$blender_real" shell bash tools/gui_walk.sh --inside "$zip" "$work/tiny" "$work" || rc=$?
echo "gui_walk: $work/walk.json, screenshots in $work/shots, Blender's output in $work/blender.log"
if [[ $update_docs == 1 ]]; then
  for f in "$work"/shots/0*.png; do
    out=docs/images/gui_walk_$(basename "$f")
    bash "$blender_real" shell convert "$f" -resize 1000x +dither -colors 256 "PNG8:$root/$out"
    echo "gui_walk: wrote $out ($(du -k "$out" | cut -f1) KB)"
  done
fi
exit $rc
