"""Which camera sees which texel: front-facing, inside the image, unoccluded (`visibility`)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from ...base.errors import FaceLightError
from ...geometry.camera import Camera
from .bake import TEXEL_CHUNK, TexelGeometry, chunk_ranges, texel_subset

#: observations seen at more than this angle from the normal get zero weight (degrees)
MAX_VIEW_ANGLE_DEG = 80.0


# --- visibility from the cameras ---------------------------------------------------------------
#: `Visibility.flags` bits
FRONT = 1  # the texel's triangle faces the camera (geometric normal)


IN_IMAGE = 2  # the distorted projection's bilinear footprint lies inside the image


UNOCCLUDED = 4  # nothing on the segment texel -> camera centre (tested only where FRONT and IN_IMAGE)


VISIBLE = FRONT | IN_IMAGE | UNOCCLUDED


@dataclass
class Visibility:
    """Which texels each camera sees. (V, N) arrays, views in `camera_names` order.

    `flags` (uint8): FRONT | IN_IMAGE | UNOCCLUDED bits; VISIBLE when all three are set.
    `cos_view` (float16): cosine between the texel's interpolated normal and the direction to the
    camera centre, in [-1, 1] (float16 keeps 3 significant digits: 5e-4 near 1, finer towards 0),
    0 for a texel at the camera centre. `weight()` is the observation weight the fit uses:
    cos_view where VISIBLE and the view angle is at most `max_view_angle_deg`, else 0 (grazing
    views are discarded: their pixel footprint is large and their projection error amplified).
    `stats`: texel-view pairs, rays cast, counts per failed test, seconds.
    """

    camera_names: list[str]
    flags: np.ndarray
    cos_view: np.ndarray
    max_view_angle_deg: float = MAX_VIEW_ANGLE_DEG
    texels: np.ndarray | None = None  # texel indices the columns refer to (None: all, in order)
    stats: dict = field(default_factory=dict)

    @property
    def cos_min(self) -> float:
        return float(np.cos(np.deg2rad(self.max_view_angle_deg)))

    def visible(self, view: int | None = None) -> np.ndarray:
        f = self.flags if view is None else self.flags[view]
        return (f & VISIBLE) == VISIBLE

    def weight(self, view: int | None = None) -> np.ndarray:
        """float32 observation weights (V, N) or (N,) for one view."""
        c = (self.cos_view if view is None else self.cos_view[view]).astype(np.float32)
        return np.where(self.visible(view) & (c >= self.cos_min), c, np.float32(0.0))

    def weight_at(self, texels) -> np.ndarray:
        """float32 observation weights (V, n) of the given texel columns only (what `weight()[:,
        texels]` gives, without the (V, N) array: 800 MB at 4096^2)."""
        c = self.cos_view[:, texels].astype(np.float32)
        seen = (self.flags[:, texels] & VISIBLE) == VISIBLE
        return np.where(seen & (c >= self.cos_min), c, np.float32(0.0))

    def nbytes(self) -> int:
        return int(self.flags.nbytes + self.cos_view.nbytes)


def _image_fold_radius(cam: Camera) -> float:
    """Largest undistorted normalized radius of the image border (inf without distortion or when
    the border cannot be undistorted). Points beyond it that the distortion polynomial folds back
    into the image are not really seen."""
    if not cam.has_distortion:
        return np.inf
    W, H = cam.width, cam.height
    s = np.linspace(0.0, 1.0, 65)
    border = np.concatenate([
        np.stack([s * (W - 1), np.zeros_like(s)], -1), np.stack([s * (W - 1), np.full_like(s, H - 1)], -1),
        np.stack([np.zeros_like(s), s * (H - 1)], -1), np.stack([np.full_like(s, W - 1), s * (H - 1)], -1)])
    xy = cam.undistort_normalized(cam.pixels_to_normalized(border))
    r = np.linalg.norm(xy, axis=-1)
    if not np.all(np.isfinite(r)):
        return np.inf
    return float(r.max()) * 1.001


def project_texels(cam: Camera, position: np.ndarray,
                   fold_radius: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Distorted pixel coordinates (n, 2) of world points and a mask of points whose bilinear
    footprint lies in the image (in front of the camera, not folded back by the distortion)."""
    Xc = cam.world_to_camera_points(position)
    z = Xc[:, 2]
    front = z > 0
    xy = np.divide(Xc[:, :2], z[:, None], out=np.zeros_like(Xc[:, :2]), where=front[:, None])
    if cam.has_distortion:
        r_max = _image_fold_radius(cam) if fold_radius is None else fold_radius
        front &= np.linalg.norm(xy, axis=1) <= r_max
        xy = cam.distort_normalized(xy)
    pix = cam.normalized_to_pixels(xy)
    inside = front & np.all(np.isfinite(pix), axis=1)
    inside &= (pix[:, 0] >= 0) & (pix[:, 0] <= cam.width - 1) & (pix[:, 1] >= 0) & (pix[:, 1] <= cam.height - 1)
    return pix, inside


def visibility(geom: TexelGeometry, cameras: Sequence[Camera], raycaster, *, texels=None,
               max_view_angle_deg: float = MAX_VIEW_ANGLE_DEG, chunk: int = TEXEL_CHUNK) -> Visibility:
    """Visibility of texels from cameras: back-facing test on the geometric normal, in-image test
    with the distorted projection, then one Embree occlusion ray from the texel (moved
    `raycaster.epsilon` off its triangle on the camera's side) to the camera centre, for the
    texels that passed both. `texels`: indices / bool mask / slice of a subset (tiles)."""
    if not 0.0 < max_view_angle_deg <= 90.0:
        raise FaceLightError(f"max_view_angle_deg must be in (0, 90] (got {max_view_angle_deg})")
    t0 = time.perf_counter()
    idx = texel_subset(geom.n_texels, texels)
    n = len(idx)
    V = len(cameras)
    flags = np.zeros((V, n), np.uint8)
    cosv = np.zeros((V, n), np.float16)
    stats = {"pairs": V * n, "back_facing": 0, "outside_image": 0, "rays": 0, "occluded": 0}
    eps = raycaster.epsilon
    for v, cam in enumerate(cameras):
        fold = _image_fold_radius(cam)
        centre = cam.center
        for sl in chunk_ranges(n, chunk):
            ti = idx[sl]
            p = geom.position[ti]
            fn = geom.face_normal[ti].astype(np.float64)
            d = centre - p
            dist = np.linalg.norm(d, axis=1)
            ok = dist > eps
            d = np.divide(d, dist[:, None], out=np.zeros_like(d), where=ok[:, None])
            front = ok & (np.einsum("ij,ij->i", fn, d) > 0.0)
            cosv[v, sl] = np.clip(np.einsum("ij,ij->i", geom.normal[ti], d), -1.0, 1.0)
            _, inside = project_texels(cam, p, fold)
            f = front.astype(np.uint8) * FRONT | inside.astype(np.uint8) * IN_IMAGE
            test = front & inside
            stats["back_facing"] += int(np.count_nonzero(~front))
            stats["outside_image"] += int(np.count_nonzero(front & ~inside))
            if np.any(test):
                o = raycaster.offset_points(p[test], fn[test])
                occ = raycaster.occluded(o, d[test], tfar=np.maximum(dist[test] - 2 * eps, 0.0))
                stats["rays"] += int(test.sum())
                stats["occluded"] += int(np.count_nonzero(occ))
                f[np.flatnonzero(test)[~occ]] |= UNOCCLUDED
            flags[v, sl] = f
    stats["visible"] = int(np.count_nonzero((flags & VISIBLE) == VISIBLE))
    stats["seconds"] = time.perf_counter() - t0
    return Visibility([c.name for c in cameras], flags, cosv, float(max_view_angle_deg),
                      None if texels is None else idx, stats)
