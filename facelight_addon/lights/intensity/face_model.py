"""The model of calibration (b): the face views and the fit's options, the regular-grid samples
of the mesh in each view, the diffuse modulation 1 - s0 of polarized light, and the light
transport terms A (visibility, cosines, distance) from every point light to every sample."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from ...base.errors import FaceLightError
from ...base.vectors import unit
from ...geometry.camera import Camera
from ...geometry.raycast import Hits
from ...optics.polarization import fresnel_amplitudes
from .calibration import DEFAULT_POINTS


@dataclass
class FaceView:
    """One cross-polarized camera and its photos of the face, by frame name."""

    camera: Camera
    images: Mapping[str, np.ndarray]


@dataclass
class FaceFitOptions:
    points_per_bar: int = DEFAULT_POINTS
    samples_per_view: int = 6000  # about this many pixels per view (a regular stride grid)
    min_view_cos: float = 0.3  # drop samples seen at grazing angles (n . v)
    grazing_cos: float = 0.15  # light terms with 0 < n . l < this are unreliable (terminator)
    unreliable_share: float = 0.05  # drop (sample, frame) whose unreliable light share exceeds it
    specular_cone_deg: float = 25.0  # light terms within this of the mirror direction are unreliable
    boundary_jump: float = 0.3  # grid-neighbour visibility change marking a shadow boundary
    saturation: float | None = None  # pixel value at which the sensor clips (None: no clipping)
    transmission_ior: float | None = 1.4  # IOR of the diffuse modulation 1 - s0 (None: off)
    #: "half_vector": the paper's 1 - s0, s0 the Fresnel gain of the specular reflection of the
    #: light into the view (microfacet normal = half vector of l and v; what synth renders);
    #: "normal": Fresnel transmission at the macro normal (n . l), view-independent
    transmission_model: str = "half_vector"
    smoothness: float = 1e-2  # second-difference penalty along each bar, relative to the data term
    reference_prior: float = 1e-2  # pull of tied bars' split (always lit together) towards the reference
    polish_iterations: int = 5  # alternating (albedo, intensities) steps after the linear solve
    #: weights of the alternating steps: "relative" = 1 / predicted² per (sample, frame) (noise
    #: proportional to the signal, re-weighted each step from the model, not the photo);
    #: "frame" = 1 / the (view, frame) median pixel
    polish_weights: str = "relative"
    #: "gauss_newton" (albedo eliminated by its Schur complement) or "alternating" (albedo, then I)
    polish_method: str = "gauss_newton"
    weight_floor: float = 0.05  # "relative": predictions below this x the sample's brightest frame count as that
    tolerance: float = 1e-6
    trim_sigma: float = 4.0  # robust trimming of relative residuals, in MAD sigmas
    trim_rounds: int = 2
    min_samples_per_point: int = 30
    seed: int = 0


def frame_bars(frames, names) -> tuple[list[str], np.ndarray]:
    idx = {n: i for i, n in enumerate(names)}
    fnames, S = [], []
    for fname, bars_on in frames:
        on = list(names) if bars_on == "all" else list(bars_on)
        row = np.zeros(len(names), bool)
        for b in on:
            if b not in idx:
                raise FaceLightError(f"frame {fname!r}: lights_on names bar {b!r} which has no rectangle")
            row[idx[b]] = True
        if not row.any():
            raise FaceLightError(f"frame {fname!r}: no bar is on")
        fnames.append(str(fname))
        S.append(row)
    return fnames, np.array(S).reshape(len(fnames), len(names))


def view_samples(rc, mesh, vnormals, cam: Camera, target: int, opt: FaceFitOptions):
    """Regular-grid samples of the mesh in one view, about `target` of them.

    The image is cut into stride x stride blocks; a sample is the mesh point seen through the
    block's centre (a pixel centre for an odd stride, the corner between the four middle pixels
    for an even one), and its observation is the mean of the block's pixels (noise in rendered
    or real photos drops by the stride). The model point must sit at the block's centre: half a
    pixel off, the shading gradient across the face biases each frame by an amount that depends
    on where its light comes from (measured on the sample capture: lights on the left +1..+4 %,
    on the right -0.2..-2.8 %, which the per-sample albedo cannot absorb). A block counts only if every pixel of it and
    of a one-pixel ring around it sees the mesh within 3 pixel footprints of the sample's
    tangent plane (no silhouette, no depth step) and the view is not grazing.
    Returns pixel coords (gh, gw, 2), points, shading normals, geometric normals (towards the
    camera), directions to the camera, the mask, the stride and the block pixels (gh, gw, s²)
    as flat image indices.
    """
    W, H = cam.width, cam.height
    full = rc.intersect(*cam.rays(cam.pixel_grid()))  # one ray per pixel: cheap next to shadows
    stride = max(1, int(np.floor(np.sqrt(int(full.hit.sum()) / max(target, 1)))))
    vs = np.arange(stride // 2, H, stride)
    us = np.arange(stride // 2, W, stride)
    uv = np.stack(np.meshgrid(us, vs), -1).astype(np.float64)  # (gh, gw, 2)
    iu, iv = uv[..., 0].astype(np.int64), uv[..., 1].astype(np.int64)
    lo = -(stride // 2) - 1  # the block's pixels: offsets lo + 1 .. lo + stride from (iu, iv)
    centre = lo + 0.5 * (stride + 1)  # the block's centre, in pixels from (iu, iv): 0 or -1/2
    if centre == 0.0:
        hit = full.hit[iv, iu]
        t = full.t[iv, iu]
        o, d = cam.rays(uv)
        tri = np.where(hit, full.triangle[iv, iu], 0)

        sub = Hits(t, tri, full.u[iv, iu], full.v[iv, iu], hit)
    else:
        o, d = cam.rays(uv + centre)
        sub = rc.intersect(o, d)
        hit, t = sub.hit, sub.t
        tri = np.where(hit, sub.triangle, 0)
    x = o + np.where(hit, t, 0.0)[..., None] * d
    fn = mesh.face_normals()[tri]
    n = unit(sub.interpolate(mesh, vnormals))
    # orient towards the camera (meshes may be wound either way; shading normal follows)
    flip = np.einsum("...i,...i->...", fn, d) > 0
    fn = np.where(flip[..., None], -fn, fn)
    n = np.where((np.einsum("...i,...i->...", n, fn) < 0)[..., None], -n, n)
    view_cos = -np.einsum("...i,...i->...", n, d)
    ok = hit & (view_cos > opt.min_view_cos) & np.all(np.isfinite(n), axis=-1)
    # the block plus a one-pixel ring: all on the mesh, near the tangent plane
    ring = np.arange(lo, lo + stride + 2)
    dv, du = np.meshgrid(ring, ring, indexing="ij")
    pu = iu[..., None] + du.ravel()
    pv = iv[..., None] + dv.ravel()
    inside = (pu >= 0) & (pu < W) & (pv >= 0) & (pv < H)
    pu_c, pv_c = np.clip(pu, 0, W - 1), np.clip(pv, 0, H - 1)
    pts = full.points(mesh)
    off = np.abs(np.einsum("...ki,...i->...k", np.nan_to_num(pts[pv_c, pu_c] - x[..., None, :]), fn))
    foot = np.where(hit, t, 0.0) / float(cam.K[0, 0])
    reach = 3.0 * foot[..., None] * (1.0 + np.hypot(du, dv).ravel() / 2.0)
    good_px = inside & full.hit[pv_c, pu_c] & (off < reach / np.maximum(view_cos, 0.1)[..., None])
    ok &= good_px.all(axis=-1)
    inner = ((du.ravel() >= lo + 1) & (du.ravel() < lo + 1 + stride) & (dv.ravel() >= lo + 1)
             & (dv.ravel() < lo + 1 + stride))
    block = (pv_c * W + pu_c)[..., inner]
    return uv, x, n, fn, -d, ok, stride, block


def _one_minus_s0(l, m, ref, ior: float, polarizer_axes) -> np.ndarray:
    """1 − s0 for light arriving from unit directions l (N, P, 3): s0 is the Fresnel gain at the
    normal m (N, P, 3) for light linearly polarized along each point's polarizer axis (P, 3),
    projected across the beam (rows of NaN, or None = unpolarized: (r_s + r_p)/2). The plane of
    incidence is spanned by l and `ref` (N, P, 3): e_s = unit(l × ref), e_p = (−l) × e_s; where
    l is parallel to ref the incidence is normal and r_s = r_p."""

    cos_i = np.clip(np.einsum("npi,npi->np", l, m), 0.0, 1.0)
    a_s, a_p = fresnel_amplitudes(cos_i, ior)
    r_s, r_p = np.abs(a_s) ** 2, np.abs(a_p) ** 2
    unpol = 0.5 * (r_s + r_p)
    if polarizer_axes is None:
        return 1.0 - unpol
    a = np.asarray(polarizer_axes, dtype=np.float64)
    polarized = np.all(np.isfinite(a), axis=1)
    a = np.where(polarized[:, None], a, 0.0)
    a = unit(a[None] - np.einsum("npi,pi->np", l, a)[..., None] * l)  # across the beam
    es = np.cross(l, ref)
    es_n = np.linalg.norm(es, axis=-1, keepdims=True)
    normal_inc = es_n[..., 0] < 1e-9
    es = es / np.where(es_n > 0, es_n, 1.0)
    ep = np.cross(-l, es)
    s0 = r_s * np.einsum("npi,npi->np", a, es) ** 2 + r_p * np.einsum("npi,npi->np", a, ep) ** 2
    s0 = np.where(normal_inc | ~polarized[None, :], unpol, s0)
    return 1.0 - s0


def entrance_transmission(n, l, ior: float, polarizer_axes=None) -> np.ndarray:
    """Fresnel transmission into the skin of light arriving from unit directions l (N, P, 3)
    at normals n (N, 3): 1 − s0 with s0 = r_s (a·e_s)² + r_p (a·e_p)² for light linearly
    polarized along a (the bar's polarizer axis projected across the beam; `polarizer_axes`
    (P, 3), rows of NaN or None = unpolarized: 1 − (r_s + r_p)/2). e_s = unit(l × n) is the
    normal of the plane of incidence, e_p = (−l) × e_s (physics.md, Jones form)."""
    l = np.asarray(l, dtype=np.float64)
    n = np.broadcast_to(np.asarray(n, dtype=np.float64)[:, None, :], l.shape)
    return _one_minus_s0(l, n, n, ior, polarizer_axes)


def diffuse_modulation(l, v, ior: float, polarizer_axes=None) -> np.ndarray:
    """The paper's diffuse modulation 1 − s0 (Sec. 5) for light arriving from unit directions
    l (N, P, 3) and seen from unit directions v (N, 3): s0 is the Fresnel gain of the specular
    reflection that takes the light into the view, i.e. at the microfacet whose normal is the
    half vector h = unit(l + v), cos θ_i = h·l. For light linearly polarized along a (the bar's
    polarizer axis projected across the beam; `polarizer_axes` (P, 3), rows of NaN or None =
    unpolarized: s0 = (r_s + r_p)/2) s0 = r_s (a·e_s)² + r_p (a·e_p)², e_s = unit(l × v) the
    normal of the plane of incidence, e_p = (−l) × e_s. The macro normal does not enter. This is
    the factor the synthetic captures apply (synth/compose.py, s0_free) and the same s0 as
    polarization.specular_gains(...).free."""
    l = np.asarray(l, dtype=np.float64)
    v = np.broadcast_to(np.asarray(v, dtype=np.float64)[:, None, :], l.shape)
    return _one_minus_s0(l, unit(l + v), v, ior, polarizer_axes)


def transport_terms(rc, x, n, fn, pos, pnorm, ior, pol_axes=None, to_view=None, model="half_vector"):
    """Light transport terms for N samples and P points: A (N, P) = 0.5/π · V · cos_i · cos_e
    / d² (· T), the same without visibility (A_free), cos_i = n·l (signed), V and l. T is the
    diffuse modulation 1 − s0: `diffuse_modulation(l, to_view)` (model "half_vector") or
    `entrance_transmission(n, l)` (model "normal"); none when `ior` is None."""
    N, P = len(x), len(pos)
    lvec = pos[None, :, :] - x[:, None, :]  # (N, P, 3)
    d2 = np.einsum("npi,npi->np", lvec, lvec)
    dist = np.sqrt(d2)
    l = lvec / dist[..., None]
    cos_i = np.einsum("npi,ni->np", l, n)
    cos_e = -np.einsum("npi,pi->np", l, pnorm)
    geo = 0.5 / np.pi * np.maximum(cos_i, 0.0) * np.maximum(cos_e, 0.0) / d2
    if ior is not None:
        if model == "half_vector":
            if to_view is None:
                raise FaceLightError("the half-vector diffuse modulation needs the view directions")
            geo = geo * diffuse_modulation(l, to_view, ior, pol_axes)
        elif model == "normal":
            geo = geo * entrance_transmission(n, l, ior, pol_axes)
        else:
            raise FaceLightError(f"unknown transmission_model {model!r} (expected 'half_vector' or 'normal')")
    start = np.broadcast_to(rc.offset_points(x, fn)[:, None, :], (N, P, 3))
    need = (geo > 0) & (np.einsum("npi,ni->np", l, fn) > 0)
    vis = np.zeros((N, P), bool)
    if need.any():
        vis[need] = ~rc.occluded(start[need], l[need], tfar=dist[need] - rc.epsilon)
    return geo * vis, geo, cos_i, vis, l


def grid_neighbour_jump(frac: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(gh, gw, B) max |frac - frac(neighbour)| over the 8 grid neighbours that are valid."""
    gh, gw = frac.shape[:2]
    out = np.zeros_like(frac)
    pad = np.pad(frac, ((1, 1), (1, 1), (0, 0)), mode="edge")
    vpad = np.pad(valid, ((1, 1), (1, 1)), mode="constant")
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy == 0 and dx == 0:
                continue
            nb = pad[1 + dy:1 + dy + gh, 1 + dx:1 + dx + gw]
            nv = vpad[1 + dy:1 + dy + gh, 1 + dx:1 + dx + gw]
            out = np.maximum(out, np.where(nv[..., None], np.abs(frac - nb), 0.0))
    return out
