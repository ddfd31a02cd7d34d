#!/usr/bin/env bash
# The blender --background recipes of docs/batch.md in the real Blender, as CI runs them:
#
#   bash ../shared/tools/blender-real shell bash tools/recipes/ci.sh ZIP CAPTURE WORK
#
# (inside blender-real's chroot, from the repository root; WORK inside it). Installs ZIP into a
# fresh user folder WORK/user (tools/blender_real_smoke.py --install-only), then with that user
# folder: capture_to_blend.py on a copy of CAPTURE (calibrate, fit polarized 256^2, import, the
# material, WORK/fitted.blend), lookdev_render.py under the capture's lights and under an HDRI
# written for the purpose (a sky gradient, WORK/sky.exr). Each step prints its time; any failure
# stops it with a non-zero status.
set -euo pipefail
zip=$(realpath "$1") capture=$(realpath "$2") work=$(realpath -m "$3")
rm -rf "$work" && mkdir -p "$work"
bl() { blender --background --factory-startup --python-exit-code 1 "$@" 2>&1 | { grep -v -E '^Fra:|could not get a list of mounted' || true; }; return "${PIPESTATUS[0]}"; }
bl --python tools/blender_real_smoke.py -- "$zip" "$work" --install-only
export BLENDER_USER_RESOURCES=$work/user
cp -r "$capture" "$work/capture"
rm -rf "$work/capture/maps" "$work/capture/lights.json"
bl --python tools/recipes/capture_to_blend.py -- "$work/capture" "$work/fitted.blend" --model polarized \
  --resolution 256 --holdout pair12
[[ -f $work/fitted.blend && -f $work/capture/maps/fit.json ]] || { echo "recipes: no .blend or maps" >&2; exit 1; }
bl "$work/fitted.blend" --python tools/recipes/lookdev_render.py -- "$work/lookdev_capture_lights.png" --samples 8
bl --python-expr "
import bpy
w, h = 64, 32
img = bpy.data.images.new('sky', w, h, float_buffer=True)
px = []
for y in range(h):
    t = y / (h - 1)
    px += [0.2 + 0.8 * t, 0.3 + 0.7 * t, 0.5 + 0.5 * t, 1.0]
    px += [0.2 + 0.8 * t, 0.3 + 0.7 * t, 0.5 + 0.5 * t, 1.0] * (w - 1)
img.pixels[:] = px
img.filepath_raw = '$work/sky.exr'
img.file_format = 'OPEN_EXR'
img.save()
"
bl "$work/fitted.blend" --python tools/recipes/lookdev_render.py -- "$work/lookdev_hdri.png" --hdri "$work/sky.exr" \
  --samples 8
for f in fitted.blend lookdev_capture_lights.png lookdev_hdri.png; do
  [[ -s $work/$f ]] || { echo "recipes: $work/$f missing" >&2; exit 1; }
done
echo "recipes: ok: $work/fitted.blend, lookdev_capture_lights.png, lookdev_hdri.png"
