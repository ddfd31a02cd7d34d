"""The capture's photos at the texels: one float32 stack per camera, their noise, the samples of a tile."""

from __future__ import annotations

import threading

import numpy as np
from scipy import ndimage

from ...base.errors import FaceLightError
from ...io.capture import Frame
from ...io.exr import read_exr
from .. import texels as ts


class Photos:
    """The frames' photos per camera, read once and kept (while they fit in `limit` bytes) as one
    (H W, F, 3) float32 stack per camera: a tile's samples of every frame are then a few row
    gathers per view. A missing photo, or a non-finite pixel, is 0 there and not finite in the
    stack's mask (its samples are not valid)."""

    def __init__(self, capture, frames, limit):
        self.capture, self.frames, self.limit, self.cache, self.bytes = capture, frames, limit, {}, 0
        self._lock = threading.Lock()  # the next tile is prepared in a worker thread

    def _read(self, frame, cam):
        rel = frame.images.get(cam.name)
        if rel is None:
            return None
        img = read_exr(self.capture.path(rel), allow_nonfinite=True)
        img = img[..., None] if img.ndim == 2 else img
        if img.shape[:2] != (cam.height, cam.width):
            raise FaceLightError(f"photo is {img.shape[1]}x{img.shape[0]}, camera {cam.name} is "
                                 f"{cam.width}x{cam.height}", str(self.capture.path(rel)))
        if img.shape[2] == 1:
            img = np.repeat(img, 3, axis=2)
        return img[..., :3]

    def stack(self, cam):
        """(H W, F, 3) float32: every frame's photo of `cam` with its non-finite pixels set to 0,
        (H W, F) bool: which pixels were finite (False where a frame has no photo), and (F,) bool:
        which frames have a photo."""
        with self._lock:
            return self._stack(cam)

    def _stack(self, cam):
        if cam.name in self.cache:
            return self.cache[cam.name]
        npx, F = cam.height * cam.width, len(self.frames)
        out = np.empty((npx, F, 3), np.float32)
        finite = np.zeros((npx, F), bool)
        have = np.zeros(F, bool)
        for f, fr in enumerate(self.frames):
            img = self._read(fr, cam)
            if img is None:
                out[:, f] = 0.0
                continue
            img = np.asarray(img, np.float32).reshape(-1, 3)
            ok = np.isfinite(img).all(axis=1)
            out[:, f] = img
            if not ok.all():
                out[~ok, f] = 0.0
            finite[:, f] = ok
            have[f] = True
        if self.bytes + out.nbytes + finite.nbytes <= self.limit:
            self.cache[cam.name] = (out, finite, have)
            self.bytes += out.nbytes + finite.nbytes
        return out, finite, have


def photo_noise(img, band: int = 16) -> float:
    """Relative noise of a photo: 1.4826 MAD of (x - median3x3(x)) / median3x3(x) over the pixels
    well above black (Monte Carlo or sensor noise is independent per pixel; edges are a minority).
    The fit weighs each frame's observations by 1 / noise^2 (a 16-spp pair frame is 7x noisier
    than the all-on frame of the same capture). Taken on every other band of `band` rows (their
    inner rows): half the pixels give the same estimate to ~1 %, for half the filtering."""

    a = np.asarray(img)
    rows = np.flatnonzero((np.arange(a.shape[0]) // band) % 2 == 0) if a.shape[0] > 4 * band else np.arange(a.shape[0])
    sub = a[rows].astype(np.float32)
    lum = np.nan_to_num(sub.mean(axis=-1) if sub.ndim == 3 else sub, nan=0.0, posinf=0.0, neginf=0.0)
    med = ndimage.median_filter(lum, size=3, mode="nearest")
    if len(rows) < a.shape[0]:  # a band's first and last rows see a neighbouring band's row
        inner = (rows % band != 0) & (rows % band != band - 1)
        lum, med = lum[inner], med[inner]
    pos = med[med > 0]
    if pos.size < 100:
        return 1.0
    sel = med > 0.1 * np.median(pos)
    rel = (lum[sel] - med[sel]) / med[sel]
    return float(max(1.4826 * np.median(np.abs(rel)), 1e-4))


def frame_noise(photos, cams, on: bool, check_cancel):
    """(V, F) relative noise of each camera's photo of each frame (`photo_noise`; 1 when off or
    missing)."""
    noise = np.ones((len(cams), len(photos.frames)))
    if on:
        for vi, cam in enumerate(cams):
            check_cancel()
            stack, _, have = photos.stack(cam)
            for f in np.flatnonzero(have):  # the stack's non-finite pixels are 0, as photo_noise makes them
                noise[vi, f] = photo_noise(stack[:, f].reshape(cam.height, cam.width, 3))
    return noise


def load_twin_photos(capture, frames, fit_mask, limit):
    """The noise twin's photos of the held-out frames (ground_truth.noise_twin, facelight_addon.synth)
    and those frames' indices."""

    where = str(capture.root / "capture.json")
    twin = ((capture.ground_truth or {}).get("noise_twin") or {}).get("images")
    if not twin:
        raise FaceLightError("ground_truth.noise_twin is missing (a synthetic capture made with --no-noise-twin, "
                             "or not a synthetic capture): no twin to score against", where)
    cols = np.flatnonzero(~fit_mask)
    if cols.size == 0:
        raise FaceLightError("--noise-twin scores the held-out frames: hold some out (--holdout)")
    missing = [frames[f].name for f in cols if frames[f].name not in twin]
    if missing:
        raise FaceLightError(f"ground_truth.noise_twin has no images of frame {missing[0]}", where)
    return Photos(capture, [Frame(frames[f].name, frames[f].lights_on, dict(twin[frames[f].name])) for f in cols],
                   limit), cols


def views_per_texel(vis, chunk: int = 1 << 20):
    """(N,) how many views observe each texel with a positive weight (in chunks of texels)."""
    N = vis.flags.shape[1]
    out = np.zeros(N, np.int64)
    for s in range(0, N, chunk):
        out[s:s + chunk] = (vis.weight_at(slice(s, s + chunk)) > 0).sum(axis=0)
    return out


def tile_observations(vis, texels, fit_views):
    """(obs_texel local, obs_view, weight) of every texel x view pair seen with a positive weight."""
    w = vis.weight_at(texels)  # (V, n)
    w[~fit_views] = 0.0
    v, t = np.nonzero(w > 0)
    order = np.lexsort((v, t))
    return t[order], v[order], w[v[order], t[order]]


def sample_photos(photos, cams, geom_pos, obs_texel, obs_view):
    """y (O, F, 3) photo samples (bilinear, ts.bilinear's convention) and `valid` (O, F): the
    frame has a photo and the sample's footprint is finite (non-finite pixels never reach y)."""
    O, F = len(obs_texel), len(photos.frames)
    y = np.zeros((O, F, 3), np.float32)
    valid = np.zeros((O, F), bool)
    for vi, cam in enumerate(cams):
        sel = np.flatnonzero(obs_view == vi)
        if sel.size == 0:
            continue
        stack, finite, have = photos.stack(cam)
        if not have.any():
            continue
        pix = cam.project(geom_pos[obs_texel[sel]])
        acc = np.zeros((sel.size, F, 3), np.float32)
        good = np.ones((sel.size, F), bool)
        for r, c, w in ts.bilinear_taps(pix, cam.height, cam.width, np.float32):
            q = r * cam.width + c
            good &= finite[q] | (w[:, None] <= 0)
            acc += w[:, None, None] * stack[q]  # (n, F, 3) row gathers; non-finite pixels are 0 here
        y[sel] = acc
        valid[sel] = good
    return y, valid
