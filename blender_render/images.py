"""Blender images from capture photos and numpy arrays, and numpy arrays back from Blender images.

Conventions (stated once): numpy images are (H, W[, C]) float32 with row 0 = the top row (as in
the capture format and `facelight_addon.io.exr.read_exr`); Blender stores pixels bottom row first, as
a flat RGBA float array. Every conversion here flips rows exactly once.

Photos are loaded with `bpy.data.images.load`: the datablock references the EXR file and Blender
decodes it only when something needs its pixels (drawing it, `.size`, `.pixels`), so an import of a
large capture creates named placeholders quickly and pays for decoding on demand. Blender's EXR
reader gives the stored linear values unchanged (half and float, checked against OpenEXR in
tests/test_blender_import.py); RGB files get alpha 1.
"""

from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np

#: Custom properties that tag an image as a capture photo (read by the panels and `find_photo`).
PROP_CAPTURE = "facelight_capture"  # absolute capture folder
PROP_CAMERA = "facelight_camera"  # camera name
PROP_FRAME = "facelight_frame"  # frame name, or MIRROR_FRAME for the mirror-sphere photo
PROP_RELPATH = "facelight_relpath"  # path inside the capture folder

#: The pseudo-frame name of mirror-sphere photos.
MIRROR_FRAME = "mirror_sphere"


def photo_name(frame: str, camera: str) -> str:
    """The datablock name of a photo, as the Image Editor lists it (Blender adds .001 on clashes)."""
    return f"{frame}/{camera}"


def load_photo(path: Path, *, capture: str, camera: str, frame: str, relpath: str) -> "bpy.types.Image":
    """A file-backed image for one capture photo, decoded lazily; raises RuntimeError if Blender
    cannot open the file."""
    img = bpy.data.images.load(str(path), check_existing=False)
    img.name = photo_name(frame, camera)
    img.colorspace_settings.name = linear_colorspace()
    img[PROP_CAPTURE] = capture
    img[PROP_CAMERA] = camera
    img[PROP_FRAME] = frame
    img[PROP_RELPATH] = relpath
    return img


def linear_colorspace() -> str:
    """Scene-linear Rec.709: 'Linear Rec.709' since Blender 4.0 ('Linear' before)."""
    items = bpy.types.ColorManagedInputColorspaceSettings.bl_rna.properties["name"].enum_items.keys()
    for name in ("Linear Rec.709", "Linear"):
        if name in items:
            return name
    return items[0]


def image_from_array(name: str, pixels: np.ndarray, *, non_color: bool = False) -> "bpy.types.Image":
    """A float image from an (H, W), (H, W, 3) or (H, W, 4) array (row 0 = top).

    Generated images live in memory only: pack them (`img.pack()`) or save them to keep them.
    Data maps (normals, specular) pass `non_color=True`.
    """
    rgba = _as_rgba(pixels)
    h, w = rgba.shape[:2]
    img = bpy.data.images.new(name, w, h, alpha=True, float_buffer=True)
    img.colorspace_settings.name = "Non-Color" if non_color else linear_colorspace()
    set_pixels(img, rgba)
    return img


def set_pixels(img: "bpy.types.Image", pixels: np.ndarray) -> None:
    """Overwrite an image's pixels from an array (row 0 = top) of the image's size."""
    rgba = _as_rgba(pixels)
    w, h = img.size
    if rgba.shape[:2] != (h, w):
        raise ValueError(f"image {img.name!r} is {w}x{h}, array is {rgba.shape[1]}x{rgba.shape[0]}")
    img.pixels.foreach_set(np.ascontiguousarray(np.flipud(rgba), dtype=np.float32).ravel())
    img.update()


def image_pixels(img: "bpy.types.Image") -> np.ndarray:
    """An image's pixels as (H, W, 4) float32, row 0 = top (decodes a lazily loaded image)."""
    w, h = img.size
    flat = np.empty(w * h * img.channels, dtype=np.float32)
    img.pixels.foreach_get(flat)
    return np.ascontiguousarray(np.flipud(flat.reshape(h, w, img.channels)))


def _as_rgba(pixels: np.ndarray) -> np.ndarray:
    a = np.asarray(pixels, dtype=np.float32)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[2] not in (1, 3, 4):
        raise ValueError(f"expected an (H, W), (H, W, 3) or (H, W, 4) array, got shape {a.shape}")
    if a.shape[2] == 4:
        return a
    h, w, c = a.shape
    out = np.ones((h, w, 4), dtype=np.float32)
    out[..., :3] = a if c == 3 else a[..., :1]
    return out


def capture_photos(capture: str) -> list["bpy.types.Image"]:
    """The photos of one imported capture (by its folder), sorted by frame then camera."""
    photos = [img for img in bpy.data.images if img.get(PROP_CAPTURE) == capture]
    return sorted(photos, key=lambda i: (i[PROP_FRAME] != MIRROR_FRAME, i[PROP_FRAME], i[PROP_CAMERA]))


def find_photo(capture: str, camera: str, frame: str) -> "bpy.types.Image | None":
    for img in bpy.data.images:
        if img.get(PROP_CAPTURE) == capture and img.get(PROP_CAMERA) == camera and img.get(PROP_FRAME) == frame:
            return img
    return None
