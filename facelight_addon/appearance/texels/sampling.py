"""The photos sampled into texels, bilinearly at each texel's distorted projection (`sample_photos`)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from ...base.errors import FaceLightError
from ...geometry.camera import Camera
from ...io.exr import read_exr
from .bake import TEXEL_CHUNK, TexelGeometry, chunk_ranges
from .visibility import Visibility


# --- photos into texture space -------------------------------------------------------------------
@dataclass
class Observations:
    """Photo values sampled at the texels. (V, N[, C]) arrays, views in `camera_names` order.

    `values` (float32 (V, N, C)): bilinear samples of the photo at the distorted projection of each
    texel centre, 0 where not observed; `valid` (bool (V, N)): observed (visible with a positive
    weight, the photo present, every pixel with a non-zero bilinear weight finite); `weight`
    (float16 (V, N)): `Visibility.weight` where valid, else 0. `nan_masked` (V,): observations
    dropped because a photo pixel under their footprint was NaN/inf; `missing`: views without a
    photo (all invalid).
    """

    camera_names: list[str]
    values: np.ndarray
    valid: np.ndarray
    weight: np.ndarray
    nan_masked: np.ndarray
    missing: list[str] = field(default_factory=list)
    texels: np.ndarray | None = None
    stats: dict = field(default_factory=dict)

    def nbytes(self) -> int:
        return int(self.values.nbytes + self.valid.nbytes + self.weight.nbytes)


def bilinear(image: np.ndarray, pix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear samples (n, C) of an (H, W, C) image at pixel coordinates (n, 2) (OpenCV: centre of
    pixel [i, j] at (j, i)), inside [0, W-1] x [0, H-1], and a mask of samples whose footprint (the
    pixels with a non-zero weight) is all finite. Non-finite pixels never reach the values."""
    out = np.zeros((len(pix), image.shape[2]), np.float64)
    good = np.ones(len(pix), bool)
    for yy, xx, w in bilinear_taps(pix, *image.shape[:2]):
        tap = image[yy, xx].astype(np.float64)
        fin = np.all(np.isfinite(tap), axis=1)
        good &= fin | (w <= 0)
        out += w[:, None] * np.where(fin[:, None], tap, 0.0)
    return out, good


def bilinear_taps(pix: np.ndarray, H: int, W: int, dtype=np.float64):
    """The four (row (n,), col (n,), weight (n,) in `dtype`) taps of `bilinear` at pixel
    coordinates (n, 2) of an H x W image (clamped inside it; weights sum to 1)."""
    x = np.clip(pix[:, 0], 0.0, W - 1)
    y = np.clip(pix[:, 1], 0.0, H - 1)
    x0 = np.minimum(np.floor(x).astype(np.int64), max(W - 2, 0))
    y0 = np.minimum(np.floor(y).astype(np.int64), max(H - 2, 0))
    fx, fy = (x - x0).astype(dtype, copy=False), (y - y0).astype(dtype, copy=False)
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    return ((y0, x0, (1 - fx) * (1 - fy)), (y0, x1, fx * (1 - fy)),
            (y1, x0, (1 - fx) * fy), (y1, x1, fx * fy))


def sample_photos(geom: TexelGeometry, images: Mapping, cameras: Sequence[Camera], vis: Visibility, *,
                  chunk: int = TEXEL_CHUNK) -> Observations:
    """Sample one frame's photos (`images`: camera name -> (H, W[, C]) array or EXR path) into the
    texels that `vis` says each camera sees with a positive weight. Projection through
    `Camera.project` with distortion (the photos are distorted; nothing is undistorted)."""

    t0 = time.perf_counter()
    names = [c.name for c in cameras]
    if names != list(vis.camera_names):
        raise FaceLightError(f"sample_photos: cameras {names} differ from the visibility's {vis.camera_names}")
    idx = vis.texels if vis.texels is not None else np.arange(geom.n_texels)
    n, V = len(idx), len(cameras)
    loaded, C = {}, None
    for cam in cameras:
        img = images.get(cam.name)
        if img is None:
            continue
        if not isinstance(img, np.ndarray):
            img = read_exr(img, allow_nonfinite=True)
        img = img[..., None] if img.ndim == 2 else img
        if img.shape[:2] != (cam.height, cam.width):
            raise FaceLightError(f"photo of {cam.name} is {img.shape[1]}x{img.shape[0]}, the camera is "
                                 f"{cam.width}x{cam.height}")
        if C is not None and img.shape[2] != C:
            raise FaceLightError(f"photo of {cam.name} has {img.shape[2]} channels, others {C}")
        C = img.shape[2]
        loaded[cam.name] = img
    C = C or 1
    values = np.zeros((V, n, C), np.float32)
    valid = np.zeros((V, n), bool)
    weight = np.zeros((V, n), np.float16)
    nan_masked = np.zeros(V, np.int64)
    missing = [c.name for c in cameras if c.name not in loaded]
    for v, cam in enumerate(cameras):
        if cam.name not in loaded:
            continue
        img = loaded[cam.name]
        wv = vis.weight(v)
        seen = np.flatnonzero(wv > 0)
        for sl in chunk_ranges(len(seen), chunk):
            s = seen[sl]
            pix = cam.project(geom.position[idx[s]])
            val, good = bilinear(img, pix)
            nan_masked[v] += int(np.count_nonzero(~good))
            keep = s[good]
            values[v, keep] = val[good]
            valid[v, keep] = True
            weight[v, keep] = wv[keep]
    stats = {"observations": int(valid.sum()), "nan_masked": int(nan_masked.sum()), "missing_views": len(missing),
             "seconds": time.perf_counter() - t0}
    return Observations(names, values, valid, weight, nan_masked, missing, None if vis.texels is None else idx, stats)
