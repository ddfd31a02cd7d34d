"""The report's raster images: the fitted (and true) maps as PNGs a browser shows, and the
albedo error against the truth. Display conventions, stated once: albedo in sRGB; rho_s linear
grey with 0..SPECULAR_DISPLAY_MAX to black..white (the same for every fit, so they compare);
normals as 0.5 n + 0.5; errors blue (fit below truth) to red (above) at +-ALBEDO_ERROR_DISPLAY;
texels outside the fit's mask mid grey."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..bench.fit import area_average
from ..io.png import write_png
from ..synth.compare import diverging, srgb

#: rho_s shown white (skin's specular intensity is about 0.5-1.5 in FaceLight's units)
SPECULAR_DISPLAY_MAX = 2.0
#: albedo error shown at full colour
ALBEDO_ERROR_DISPLAY = 0.1
#: the largest side of a map image in the report (larger maps are area-averaged down)
MAP_PIXELS = 256
MASKED = 0.5


def downsample(img: np.ndarray, size: int = MAP_PIXELS) -> np.ndarray:
    """Area average by the integer factor that brings the larger side to at most `size`."""
    f = max(1, int(np.ceil(max(img.shape[:2]) / size)))
    if f == 1:
        return img
    h, w = (img.shape[0] // f) * f, (img.shape[1] // f) * f
    a = img[:h, :w]
    return a.reshape(h // f, f, w // f, f, *a.shape[2:]).mean(axis=(1, 3))


def _mask(maps) -> np.ndarray:
    m = maps.get("mask")
    if m is None:
        return np.ones(maps["diffuse"].shape[:2], bool)
    m = np.asarray(m)
    return (m[..., 0] if m.ndim == 3 else m) > 0.5


def _rgb(x) -> np.ndarray:
    x = np.asarray(x, np.float64)
    return np.repeat(x[..., None], 3, axis=2) if x.ndim == 2 else x[..., :3]


def map_images(maps: dict, out: Path, stem: str) -> dict:
    """Write stem_diffuse.png, stem_specular.png, stem_normal.png; return {kind: file name}."""
    mask = _mask(maps)
    spec = np.asarray(maps["specular"], np.float64)
    spec = spec[..., 0] if spec.ndim == 3 else spec
    shown = {"diffuse": srgb(_rgb(maps["diffuse"])),
             "specular": _rgb(np.clip(spec / SPECULAR_DISPLAY_MAX, 0.0, 1.0)),
             "normal": np.clip(0.5 * _rgb(maps["normal"]) + 0.5, 0.0, 1.0)}
    names = {}
    for kind, img in shown.items():
        img = np.where(mask[..., None], img, MASKED)
        name = f"{stem}_{kind}.png"
        write_png(out / name, downsample(img))
        names[kind] = name
    return names


def albedo_error_image(maps: dict, truth_diffuse: np.ndarray, out: Path, name: str) -> str:
    """The fit's albedo minus the truth's (area-averaged to the fit's resolution), mean over RGB,
    as a diverging image at +-ALBEDO_ERROR_DISPLAY."""
    fit = _rgb(maps["diffuse"])
    g, _ = area_average(_rgb(truth_diffuse), fit.shape[0])  # as map_errors scores it
    err = diverging((fit - g).mean(axis=2) / ALBEDO_ERROR_DISPLAY)
    img = np.where(_mask(maps)[..., None], err, MASKED)
    write_png(out / name, downsample(img))
    return name
