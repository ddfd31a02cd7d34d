"""`fit`: appearance maps (diffuse albedo, specular intensity, normals) in UV texture space by
inverse rendering of every photo of a capture under its reconstructed lights.

Steps per resolution level (coarse to fine, 256 up to the requested resolution): bake the mesh
into texels, find which views see each texel (Embree), then tile by tile: shadow rays towards the
lights, photos sampled at the texels, the lighting terms (`appearance.terms`) and the per-texel solver
(`appearance.solver`). The next level starts from this one's maps. The output folder (`maps/`) is
written atomically: a failed or cancelled run leaves the previous maps exactly as they were.
`fit.json` records the model, the plan (every work-saving decision with its reason and
saving), per-stage timings, per-iteration costs with wall-clock time, per-view and per-frame
re-render errors and the peak memory. docs/fit.md explains the model variants and figures.
"""

from __future__ import annotations

import resource
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy import ndimage, sparse

from ..base.atomic import atomic_dir, write_json_atomic
from ..base.errors import FaceLightError
from ..base.vectors import unit
from ..geometry.raycast import RayCaster
from ..io.capture import Frame, load_capture
from ..io.exr import read_exr, write_exr
from ..io.obj import load_obj
from ..lights.envmap import distant_model_errors
from ..lights.model import load_lights
from ..optics import reflectance as rf
from ..optics.sss import TextureSSS
from . import solver as fs
from . import specular as fsp
from . import terms as ft
from . import texels as ts

__all__ = ["MODELS", "FitOptions", "FitResult", "FitCancelled", "run_fit", "levels_for"]

#: name -> (light model, polarization mode); design.md's table ("full" adds indirect light)
MODELS = {"baseline": ("envmap", "separation"), "positional": ("points", "separation"),
          "polarized": ("points", "mueller"), "full": ("points", "mueller")}
MAP_FILES = ("diffuse.exr", "specular.exr", "normal.exr", "normal_tangent.exr", "mask.exr", "specular_confidence.exr")
COARSEST = 256


class FitCancelled(FaceLightError):
    """The user stopped the fit; nothing was written."""


@dataclass
class FitOptions:
    model: str = "polarized"
    resolution: int = 512
    sss: bool = True
    frames: list | None = None  # frames to fit (default: every frame not held out)
    holdout: list = field(default_factory=list)  # frames only re-rendered and scored
    # the global specular roughness (alpha = r^2): None estimates it (appearance.specular: a 1-D search over
    # roughness_range at the coarsest level), a number fixes it
    roughness: float | None = None
    roughness_range: tuple = fsp.ROUGHNESS_RANGE
    # Gaussian prior on rho_s about the face's median (appearance.specular), standard deviation in rho_s
    # units; None: no prior (rho_s unregularised where no highlight is seen)
    specular_prior_sigma: float | None = fsp.SPECULAR_PRIOR_SIGMA
    specular_texels: int = 8192  # the seeded subset of the coarsest level's texels the specular pass uses
    ior: float = 1.4
    lobe: str = "ggx"
    shadow_samples: int = 1
    min_views: int = 2
    tile_texels: int = 1 << 15
    coarse_to_fine: bool = True
    iterations: int = 5  # LM iterations per outer iteration at the coarsest level
    fine_iterations: int = 3  # ... at each finer level
    outer_iterations: int = 4  # specular re-expansions at the coarsest level when it is the last
    start_outer_iterations: int = 2  # ... when finer levels follow (they re-expand: maps change < 0.2 %)
    fine_outer_iterations: int = 2  # ... at each finer level
    fresnel_cells: int = 5
    fresnel_per_light: bool = True  # specular gain per light point (False: per bar, at its centre)
    # baseline / positional: the unfiltered views' Fresnel curve, "p" (the p-polarized curve: the
    # paper's description of the Riviere et al. baseline) or "unpolarized" (physics.md's wording)
    separation_fresnel: str = "p"
    normal_prior: float = 0.03  # pull towards the starting normal (mesh, or the coarser level)
    smoothness: float = 0.1  # pull towards the neighbours' mean normal (Jacobi, per outer iteration)
    # absolute priors (degrees; with noise weights the cost is a chi^2, so these are standard
    # deviations): they replace the relative weights above when set
    normal_prior_deg: float | None = 2.0
    smoothness_deg: float | None = None
    alternate: bool = False  # each outer iteration: smooth linear solve of the values, then LM on the normals
    value_smoothness: float = 0.0  # the same for albedo and rho_s inside the LM
    albedo_smoothness: float = 0.1  # first differences in the final linear solve (at 256^2; scaled by (R/256)^2)
    specular_smoothness: float = 10.0  # (the specular is the weakest signal: ~3 % of the light)
    noise_weights: bool = True  # weigh frames by 1 / (their photos' noise)^2
    robust: float = 3.0  # Cauchy scale in noise sigmas (0: plain least squares)
    max_view_angle_deg: float = ts.MAX_VIEW_ANGLE_DEG
    image_cache_bytes: int = 2 << 30
    distant_tolerance: float = 0.01  # the plan's test of the distant model (relative irradiance)
    uv_window: tuple | None = None  # (u0, v0, u1, v1): fit only the texels inside (quick looks, tests)
    overlap_tiles: bool = True  # prepare the next tile (shadows, photos, terms) while this one is solved
    shadow_reuse: bool = True  # finer levels: shadow rays only near the coarser level's shadows and horizons
    # score the held-out frames against the synthetic capture's noise twin too: their re-render
    # errors with the photos' Monte Carlo noise removed (facelight_addon.synth's docstring)
    noise_twin: bool = False

    def check(self) -> None:
        if self.model not in MODELS:
            raise FaceLightError(f"unknown model {self.model!r} (expected one of {', '.join(MODELS)})")
        if self.model == "full":
            raise FaceLightError("model 'full' needs texture-space indirect illumination, which this version "
                                 "does not have yet; use baseline, positional or polarized")
        ts.check_resolution(self.resolution)
        if self.separation_fresnel not in rf.SEPARATION_FRESNELS:
            raise FaceLightError(f"separation_fresnel must be 'unpolarized' or 'p' (got {self.separation_fresnel!r})")
        if self.shadow_samples < 0:
            raise FaceLightError(f"shadow_samples must be >= 0 (got {self.shadow_samples})")
        for name in ("normal_prior_deg", "smoothness_deg"):
            v = getattr(self, name)
            if v is not None and not (np.isfinite(v) and v > 0):
                raise FaceLightError(f"{name} must be a positive number of degrees, or unset (got {v})")
        r = self.roughness
        if r is not None and not (isinstance(r, (int, float)) and np.isfinite(r) and 0 < r <= 1):
            raise FaceLightError(f"roughness must be in (0, 1], or unset to estimate it (got {r!r})")
        rr = self.roughness_range
        if not (len(rr) == 2 and all(isinstance(x, (int, float)) and np.isfinite(x) for x in rr)
                and 0 < rr[0] < rr[1] <= 1):
            raise FaceLightError(f"roughness_range must be (low, high) with 0 < low < high <= 1 (got {rr!r})")
        v = self.specular_prior_sigma
        if v is not None and not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
            raise FaceLightError(f"specular_prior_sigma must be a positive number of rho_s units, or unset (got {v!r})")
        if not (isinstance(self.specular_texels, int) and self.specular_texels >= 1):
            raise FaceLightError(f"specular_texels must be a positive integer (got {self.specular_texels!r})")


@dataclass
class FitResult:
    out_dir: Path
    report: dict
    maps: dict


def levels_for(resolution: int, coarse_to_fine: bool = True) -> list[int]:
    if not coarse_to_fine or resolution <= COARSEST:
        return [int(resolution)]
    out = [int(resolution)]
    while out[-1] // 2 >= COARSEST:
        out.append(out[-1] // 2)
    return out[::-1]


class _Clock:
    def __init__(self):
        self.t0 = time.perf_counter()
        self.stages = []

    def add(self, name, seconds, **extra):
        self.stages.append({"name": name, "seconds": round(float(seconds), 4), **extra})

    def elapsed(self):
        return time.perf_counter() - self.t0


def _peak_bytes() -> int:
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


class _Photos:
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


def _neighbours(geom, texels):
    """(n, 4) local indices of each texel's 4-neighbours inside `texels` (-1: none)."""
    nb = geom.neighbours4(texels)
    local = np.full(geom.n_texels, -1, np.int64)
    local[texels] = np.arange(len(texels))
    return np.where(nb >= 0, local[np.maximum(nb, 0)], -1)


def _boundary(geom, texels, have):
    """(i local (m,), j global (m,)): 4-neighbour pairs from the tile's texels to texels outside
    it that already have a solution (`have` (N,) bool)."""
    nb = geom.neighbours4(texels)
    inside = np.zeros(geom.n_texels, bool)
    inside[texels] = True
    ii, jj = [], []
    for k in range(4):
        ok = np.flatnonzero(nb[:, k] >= 0)
        j = nb[ok, k]
        keep = ~inside[j] & have[j]
        ii.append(ok[keep])
        jj.append(j[keep])
    return np.concatenate(ii), np.concatenate(jj)


def _value_mean(x, neighbours):
    """Mean of the neighbours' values (T, C) (the texel's own where it has none)."""
    ok = neighbours >= 0
    acc = np.where(ok[..., None], x[np.maximum(neighbours, 0)], 0.0).sum(axis=1)
    k = ok.sum(axis=1)[:, None]
    return np.where(k > 0, acc / np.maximum(k, 1), x)


def _sample_map(geom_prev, values, geom, dilate=True):
    """Values (n_prev, C) of a coarser level, bilinearly at the texels of `geom`."""
    img = geom_prev.to_image(values, dilate=dilate)
    img = img[..., None] if img.ndim == 2 else img
    Rp = geom_prev.resolution
    uv = geom.uv()
    pix = np.stack([uv[:, 0] * Rp - 0.5, (1.0 - uv[:, 1]) * Rp - 0.5], axis=1)
    out, _ = ts.bilinear(img.astype(np.float64), pix)
    return out


def _fill_nearest(geom, values, have):
    """Values at texels without a solution (`have` False) from the nearest texel with one."""

    if have.all() or not have.any():
        return values
    R = geom.resolution
    holes = np.ones((R, R), bool)
    holes[geom.rows[have], geom.cols[have]] = False
    _, (ir, ic) = ndimage.distance_transform_edt(holes, return_indices=True)
    src = geom.texel_at[ir[geom.rows, geom.cols].astype(np.int64) * R + ic[geom.rows, geom.cols]]
    out = values.copy()
    miss = ~have
    out[miss] = values[src[miss]]
    return out


def _sss_ratio(geom, ls, normal0, observed, n_frames, chunk=1 << 20):
    """kappa (N, F, 3): the ratio of each frame's scattered to unscattered diffuse irradiance at
    the texels (sss.TextureSSS on the irradiance of the starting normals, shadows left out). The
    fit multiplies its diffuse terms by it: rho_d * S(E) / E * E = rho_d * S(E), the
    post-scatter albedo model of docs/model.md, as a fixed point refreshed at each level."""

    E = np.zeros((geom.n_texels, n_frames, 3))
    memberf = ls.member.astype(np.float64)
    step = max(1, chunk // max(ls.n_lights, 1))
    for s in range(0, observed.size, step):
        ti = observed[s:s + step]
        l, Ej = ls.lights.incident(geom.position[ti])
        c = np.maximum(np.einsum("tjk,tk->tj", l, normal0[ti]), 0.0)
        E[ti] = np.matmul(memberf, np.asarray(Ej) * c[..., None])
    op = TextureSSS(geom.to_image(geom.stretch.astype(np.float64), fill=1.0), geom.mask_image())
    kappa = np.ones_like(E)
    for f in range(n_frames):
        blurred = geom.from_image(op.apply(geom.to_image(E[:, f])))
        ref = np.maximum(E[:, f], 1e-6 * max(float(E[:, f].max()), 1e-300))
        kappa[:, f] = np.clip(np.where(E[:, f] > 0, blurred / ref, 1.0), 0.25, 4.0)
    return kappa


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


def _rerender(terms, state):
    """(O, F, 3) float32: the model's value of every observation and frame at the state."""
    D, S = fs.evaluate(terms, state.ab)
    ti = terms.obs_texel
    D *= state.albedo[ti].astype(np.float32)[:, None, :]
    S *= state.rho_s[ti].astype(np.float32)[:, None, None]
    D += S
    return D


def _photo_noise(photos, cams, on: bool, check_cancel):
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


def _robust_weights(terms, state, base_w, noise_abs, c):
    """Cauchy IRLS weights: base_w / (1 + (r / (c sigma))^2) per observation and frame, sigma the
    expected noise of the observation (relative photo noise x frame scale)."""
    m = _rerender(terms, state)
    m -= terms.y
    r = np.abs(m, out=m).mean(axis=2)
    return base_w / (1.0 + (r / (c * noise_abs)) ** 2)


def _frame_scale(y, valid):
    """(F,) each frame's typical photo value: the median over observations of the mean over RGB
    (positive values only; 1 where a frame has none). The noise weights' unit."""
    out = np.ones(y.shape[1])
    for f in range(y.shape[1]):
        vals = y[valid[:, f], f].mean(axis=1)
        vals = vals[vals > 0]
        if vals.size:
            out[f] = float(np.median(vals))
    return out


def _weigh(terms, y, valid, ow, ov, noise, frame_scale, fit_mask):
    """Fill the terms' photo values and weights: ow / (relative noise x frame scale)^2 on the fit
    frames' valid samples, 0 elsewhere. Returns (base weights, the expected noise (O, F))."""
    terms.y[...] = np.where(valid[..., None], y, 0.0)
    noise_abs = noise[ov] * frame_scale[None, :]  # (O, F) expected noise of each observation
    base_w = np.where(valid & fit_mask[None, :], ow[:, None] / noise_abs ** 2, 0.0)
    terms.w[...] = base_w
    return base_w, noise_abs


def _prior_options(prior):
    """SolverOptions fields of the rho_s prior (appearance.specular.SpecularPrior or None)."""
    if prior is None:
        return {"specular_prior_mean": None, "specular_prior_weight": 0.0}
    return {"specular_prior_mean": prior.mean, "specular_prior_weight": prior.weight}


def _pair_weight(information, sopt, reference):
    """The rho_s first-difference weight of solve_albedo (specular_smoothness x the median data
    weight of rho_s, the level's first tile's when given)."""
    med = float(reference[3]) if reference is not None and reference[3] > 0 else 0.0
    if med <= 0:
        pos = information[information > 0]
        med = float(np.median(pos)) if pos.size else 0.0
    return sopt.specular_smoothness * med


def _tile_prior(sopt, prior, information, data_weight, neighbours, reference):
    """The solver options of a tile's LM and of its linear solve with the rho_s prior's per-texel
    weights: appearance.specular.SpecularPrior.weights of the `information` (albedo and normal profiled
    out) pooled by the smoothness (pair weight as solve_albedo's: from the data weights
    `data_weight`, A[:, 3, 3], or `reference`). The LM solves rho_s with the normal, so it takes
    them as they are; the linear solve holds the normal fixed, where the data's curvature is
    A[:, 3, 3], so there they are scaled by A[:, 3, 3] / information: the prior weighs against the
    data as in the joint problem (else a texel whose normal took part of the highlight keeps the
    rho_s that normal wants)."""
    if prior is None:
        return sopt, sopt
    pooled = fsp.pooled_precision(information, neighbours, _pair_weight(data_weight, sopt, reference))
    w = prior.weights(pooled)
    ratio = np.clip(data_weight / np.maximum(information, 1e-12 * np.maximum(data_weight, 1e-300)), 1.0, 1e6)
    return replace(sopt, specular_prior_weight=w), replace(sopt, specular_prior_weight=w * ratio)


def _specular_pass(packed, normal0, opts, sopt, ls, fit_mask, noise, frame_scale, prior_on, check_cancel, say):
    """fit_specular.estimate_specular on the prepared subset `packed` (fit.prepare's tuple) at the
    coarsest level, on the fit frames only: the roughness (searched, or the fixed one) and the rho_s
    prior (None when off). Returns (RoughnessEstimate, SpecularPrior or None)."""
    terms, ot, ov, ow, y, valid, _, hint, _, _ = packed
    base_w, noise_abs = _weigh(terms, y, valid, ow, ov, noise, frame_scale, fit_mask)
    fi = np.flatnonzero(fit_mask)
    tf = _fit_view(terms, fi)
    ls_fit = replace(ls, member=ls.member[fi], frame_names=[ls.frame_names[f] for f in fi])
    bw, na = base_w[:, fi], noise_abs[:, fi]
    reweight = (lambda t, st: _robust_weights(t, st, bw, na, opts.robust)) if opts.robust > 0 else None
    return fsp.estimate_specular(
        tf, ls_fit, hint, normal0, replace(sopt, **_prior_options(None)), lobe_kind=opts.lobe,
        roughness=opts.roughness, bounds=tuple(opts.roughness_range),
        prior_sigma=opts.specular_prior_sigma if prior_on else None, outer=opts.start_outer_iterations,
        reweight=reweight, cancel=check_cancel, say=lambda m: say(0.0, m))


def _frame_bars(capture):
    bars = capture.bars

    def bars_of(name):
        return capture.frame(name).bars_on(bars)

    return bars_of


def _plan_distance(lights, mesh, opts, plan, samples: int = 2000):
    """Would the distant model do? The per-bar irradiance error of the ideal env map of these
    lights (seen from the sphere centre) over the face's vertices, against `distant_tolerance`."""

    rng = np.random.default_rng(0)
    V = np.asarray(mesh.vertices, dtype=np.float64)
    Nv = mesh.vertex_normals()
    pick = rng.choice(len(V), min(samples, len(V)), replace=False)
    err = distant_model_errors(V[pick], Nv[pick], lights)["total"].get("bar_irradiance_error_percent_rms")
    if err is None:
        return
    near = err > 100 * opts.distant_tolerance
    plan.append({"decision": "near-field lights kept" if near else "distant model within tolerance",
                 "reason": f"the distant model's per-bar irradiance error over the face is {err:.2f} % rms "
                           f"({'>' if near else '<='} {100 * opts.distant_tolerance:.1f} %)",
                 "distant_irradiance_error_percent_rms": round(float(err), 3),
                 "note": None if near else "the point lights are evaluated all the same (the distant model "
                                           "saves nothing in this implementation: both are per texel x light)"})


def _plan_lights(capture, lights, opts, frames, plan, mesh=None):
    """The LightSet and reflectance Model of the chosen variant, with their plan decisions."""
    kind, mode = MODELS[opts.model]
    polarized_views = [c.name for c in capture.cameras if c.polarizer_angle_deg is not None]
    axes = {b.name: b.polarizer_axis for b in capture.bars}
    polarized_bars = [n for n, a in axes.items() if a]
    if mode == "mueller" and not polarized_views and not polarized_bars:
        mode = "none"
        plan.append({"decision": "no Mueller work", "reason": "no camera has an analyzer and no bar a polarizer: "
                     "the Mueller chain reduces to unpolarized Fresnel", "saving": "Stokes/Mueller terms"})
    elif mode == "mueller":
        plan.append({"decision": "Mueller model", "reason": f"{len(polarized_views)} cross-polarized views, "
                     f"{len(polarized_bars)} polarized bars"})
    lobe = rf.make_lobe(opts.lobe, fsp.ROUGHNESS_START if opts.roughness is None else opts.roughness)
    model = rf.Model(lobe=lobe, ior=opts.ior, polarization=mode, separation_fresnel=opts.separation_fresnel)
    if mode == "separation":
        plan.append({"decision": f"perfect separation, {opts.separation_fresnel} Fresnel in the unfiltered views",
                     "reason": "the baseline's polarization model: cross-polarized views purely diffuse, the others "
                               + ("ordinary unpolarized Fresnel (physics.md's wording; --separation-fresnel "
                                  "unpolarized)" if opts.separation_fresnel == "unpolarized"
                                  else "the p-polarized Fresnel curve (the paper's description of Riviere et al. "
                                       "2020: with the bars' light polarized along their width, the closer curve)")})
    bars_of = _frame_bars(capture)
    if kind == "envmap":
        if lights.envmap is None:
            raise FaceLightError("the baseline needs the distant env map: lights.json has no 'envmap' "
                                 "(run calibrate again)")
        ls = ft.light_set_from_envmap(lights.envmap, lights, frames, bars_of)
        plan.append({"decision": "distant lights", "reason": f"the baseline model: {ls.n_lights} env-map directions"})
    else:
        missing = [b.name for b in capture.bars if b.name not in {x.name for x in lights.bars}]
        if missing:
            raise FaceLightError(f"lights.json has no bar {missing[0]} of the capture")
        ls = ft.light_set_from_bars(lights, frames, bars_of, axes if mode == "mueller" else None)
        if mesh is not None:
            _plan_distance(lights, mesh, opts, plan)
        plan.append({"decision": "near-field point lights",
                     "reason": f"{len(lights.bars)} bars x {ls.n_lights // max(len(lights.bars), 1)} points",
                     "transmission_per_bar": True, "specular_gain_per_point": bool(opts.fresnel_per_light),
                     "saving": f"diffuse transmission evaluated for {len(lights.bars)} bar centres instead of "
                               f"{ls.n_lights} points (1 - s0 is within a few % of 1 and varies smoothly over a "
                               f"bar); the specular gain is "
                               + ("per point (it turns with the plane of incidence along the bar)"
                                  if opts.fresnel_per_light else "per bar centre (--fresnel-per-bar)")})
    return ls, model


class _SurelyLit:
    """Per texel of a level (packed bits, J per texel): the lights whose every shadow ray reached
    them (lit == samples). The next level casts a ray only for the (texel, light) pairs whose
    neighbourhood of 4 x 4 coarser texels about it (the bilinear footprint and one ring) is not
    surely lit everywhere, or has a texel without shadows (not observed, off the map): a shadow's
    or a horizon's edge moves by less than a coarser texel between levels, and a pair taken as
    lit gets lit = samples, as its ray would find. (A shadow narrower than a coarser texel between
    its samples is the one thing it could miss; the plan check measures the maps' change.)"""

    def __init__(self, geom, n_lights: int):
        self.R = geom.resolution
        self.J = int(n_lights)
        self.lut = geom.texel_at
        self.bits = np.zeros((geom.n_texels, (self.J + 7) // 8), np.uint8)
        self.known = np.zeros(geom.n_texels, bool)

    def record(self, texels, surely_lit):
        """`surely_lit` (J, n) bool of the level's `texels`."""
        self.bits[texels] = np.packbits(np.asarray(surely_lit, bool).T, axis=1)
        self.known[texels] = True

    def trace(self, geom, texels):
        """(J, n) bool: the pairs of the finer level's `texels` that need a shadow ray."""
        scale = self.R / geom.resolution  # texel centre (col + 0.5) / R_fine in coarser pixels
        x0 = np.floor((geom.cols[texels] + 0.5) * scale - 0.5).astype(np.int64)
        y0 = np.floor((geom.rows[texels] + 0.5) * scale - 0.5).astype(np.int64)
        sure = np.full((len(texels), self.bits.shape[1]), 255, np.uint8)
        unknown = np.zeros(len(texels), bool)
        for dy in (-1, 0, 1, 2):
            for dx in (-1, 0, 1, 2):
                r, c = y0 + dy, x0 + dx
                inside = (r >= 0) & (r < self.R) & (c >= 0) & (c < self.R)
                k = np.where(inside, self.lut[np.clip(r, 0, self.R - 1) * self.R + np.clip(c, 0, self.R - 1)], -1)
                ok = k >= 0
                ok[ok] = self.known[k[ok]]
                unknown |= ~ok
                sure &= np.where(ok[:, None], self.bits[np.maximum(k, 0)], np.uint8(0))
        lit = np.unpackbits(sure, axis=1, count=self.J).astype(bool)
        lit[unknown] = False
        return ~lit.T


def _views_per_texel(vis, chunk: int = 1 << 20):
    """(N,) how many views observe each texel with a positive weight (in chunks of texels)."""
    N = vis.flags.shape[1]
    out = np.zeros(N, np.int64)
    for s in range(0, N, chunk):
        out[s:s + chunk] = (vis.weight_at(slice(s, s + chunk)) > 0).sum(axis=0)
    return out


def _observations(vis, texels, fit_views):
    """(obs_texel local, obs_view, weight) of every texel x view pair seen with a positive weight."""
    w = vis.weight_at(texels)  # (V, n)
    w[~fit_views] = 0.0
    v, t = np.nonzero(w > 0)
    order = np.lexsort((v, t))
    return t[order], v[order], w[v[order], t[order]]


def _sample_tile(photos, cams, geom_pos, obs_texel, obs_view):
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


def _twin_photos(capture, frames, fit_mask, limit):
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
    return _Photos(capture, [Frame(frames[f].name, frames[f].lights_on, dict(twin[frames[f].name])) for f in cols],
                   limit), cols


def run_fit(capture_path, lights_path=None, options: FitOptions | None = None, out_dir=None,
            progress=None, cancel=None) -> FitResult:
    """Fit the maps and write them with fit.json to `out_dir` (default CAPTURE/maps), atomically.
    `progress(fraction, message)`; `cancel()` -> True stops the fit with FitCancelled."""

    opts = options or FitOptions()
    opts.check()
    clock = _Clock()
    say = progress or (lambda f, m: None)

    def check_cancel():
        if cancel is not None and cancel():
            raise FitCancelled("fit cancelled; the previous maps were kept")

    capture = load_capture(capture_path)
    lights_path = Path(lights_path) if lights_path is not None else capture.root / "lights.json"
    lights = load_lights(lights_path)
    out_dir = Path(out_dir) if out_dir is not None else capture.root / "maps"
    names = [f.name for f in capture.frames]
    for n in list(opts.holdout) + list(opts.frames or []):
        if n not in names:
            raise FaceLightError(f"no frame named {n!r} (the capture has {', '.join(names)})",
                                 str(capture.root / "capture.json"))
    fit_names = [n for n in (opts.frames or names) if n not in set(opts.holdout)]
    if not fit_names:
        raise FaceLightError("no frame left to fit (every frame is held out)")
    frame_names = fit_names + [n for n in opts.holdout if n not in fit_names]
    frames = [capture.frame(n) for n in frame_names]
    fit_mask = np.array([n in fit_names for n in frame_names])
    cams = capture.cameras
    views = [rf.View.from_camera(c) for c in cams]
    mesh = load_obj(capture.path(capture.mesh))
    rc = RayCaster(mesh)
    plan = []
    ls, model = _plan_lights(capture, lights, opts, frame_names, plan, mesh)
    plan.append({"decision": "frames", "reason": f"fit {len(fit_names)}, held out {len(frame_names) - len(fit_names)}",
                 "fit": fit_names, "holdout": [n for n in frame_names if n not in fit_names]})
    if opts.sss:
        plan.append({"decision": "subsurface scattering on",
                     "reason": "texture-space sum-of-Gaussians diffusion of each frame's irradiance"})
    else:
        plan.append({"decision": "subsurface scattering off", "reason": "switched off (--no-sss)"})
    clock.add("load", clock.elapsed())
    photos = _Photos(capture, frames, opts.image_cache_bytes)
    twin_photos, twin_cols = _twin_photos(capture, frames, fit_mask, opts.image_cache_bytes) if opts.noise_twin \
        else (None, None)
    if twin_photos is not None:
        plan.append({"decision": "held-out frames scored against the noise twin too",
                     "reason": "the capture's photos rendered again with another seed (ground_truth.noise_twin): "
                               "|photo - twin|^2 / 2 is the photos' own noise power, taken out of the re-render "
                               "errors (holdout_*_denoised); sampled at the final level only",
                     "frames": [frames[f].name for f in twin_cols]})
    t = time.perf_counter()
    fresnel = ft.FresnelGrid(mesh.vertices, views, ls, model, cells=opts.fresnel_cells,
                             per_light_gain=opts.fresnel_per_light)
    clock.add("fresnel_grid", time.perf_counter() - t)
    plan.append({"decision": "Fresnel terms on a coarse lattice",
                 "reason": f"t and g vary smoothly over the face: {opts.fresnel_cells + 1}^3 lattice nodes per view "
                           f"and light group, interpolated trilinearly",
                 "evaluations": int(fresnel.t.size)})
    kernel = ft.specular_kernel_for(model.lobe)
    plan.append({"decision": f"specular expansion: {kernel} kernel",
                 "reason": "one compiled pass over the (observation, light) pairs with the light above the horizon "
                           "and not shadowed, summed into each light class's own frames (numba)"
                 if kernel == "compiled" else
                 "numba is not installed here (or the lobe has no compiled form): array passes over every "
                 "(observation, light) pair",
                 "saving": "the unlit pairs and the (observation x light) temporaries" if kernel == "compiled"
                 else "none"})
    levels = levels_for(opts.resolution, opts.coarse_to_fine)
    plan.append({"decision": "tiles overlapped" if opts.overlap_tiles else "tiles one after the other",
                 "reason": "the next tile's shadow rays, photo samples and terms are made in a worker thread while "
                           "this tile is solved (its solve needs the earlier tiles' values at its border, its "
                           "terms do not): the single-threaded passes of both keep the 2 cores busy; the stage "
                           "times overlap" if opts.overlap_tiles else "FitOptions.overlap_tiles off",
                 "memory": "two tiles' terms at a time" if opts.overlap_tiles else "one tile's terms at a time"})
    if len(levels) > 1:
        plan.append({"decision": f"fewer specular re-expansions at the first level: {opts.start_outer_iterations} at "
                                 f"{levels[0]}^2, not {opts.outer_iterations}",
                     "reason": "finer levels follow and re-expand from its maps (the benchmark's plan check "
                               "measures the maps' change against 4: docs/fit.md)",
                     "saving": f"{opts.outer_iterations - opts.start_outer_iterations} expansions, moment passes and "
                               f"LM solves per tile of the {levels[0]}^2 level"})
        plan.append({"decision": "re-render errors scored at the final level only",
                     "reason": f"the report gives the {levels[-1]}^2 maps' errors; the coarser levels only start it",
                     "saving": "one model evaluation and residual pass per tile of each coarser level"})
    prev = None
    lit_prev = None  # the coarser level's surely-lit (texel, light) pairs (shadow rays near shadows only)
    # the specular pass (appearance.specular) at the first level: the roughness when it is estimated, and the
    # prior on rho_s; the prior needs a chi^2 cost, so noise weights
    prior_on = opts.specular_prior_sigma is not None and opts.noise_weights
    spec_est, spec_prior = None, None
    frame_scale = None
    noise = None
    iterations = []
    level_stats = []
    n_levels = len(levels)
    for li, R in enumerate(levels):
        check_cancel()
        tl = time.perf_counter()
        say(li / n_levels, f"level {R}: bake")
        geom = ts.bake(mesh, R)
        vis = ts.visibility(geom, cams, rc, max_view_angle_deg=opts.max_view_angle_deg)
        t_geo = time.perf_counter() - tl
        n_views = _views_per_texel(vis)
        n_obs_level = int(n_views.sum())
        inside = np.ones(geom.n_texels, bool)
        if opts.uv_window is not None:
            u0, v0, u1, v1 = opts.uv_window
            uv = geom.uv()
            inside = (uv[:, 0] >= u0) & (uv[:, 0] <= u1) & (uv[:, 1] >= v0) & (uv[:, 1] <= v1)
        observed = np.flatnonzero((n_views > 0) & inside)
        if observed.size == 0:
            raise FaceLightError("no texel of the mesh is seen by any camera", str(capture.path(capture.mesh)))
        if prev is None:
            normal0 = geom.normal.copy()
            albedo0 = np.full((geom.n_texels, 3), 0.5)
            rhos0 = np.full(geom.n_texels, 0.5)
        else:
            pg, pn, pa, ps = prev
            normal0 = unit(_sample_map(pg, pn, geom))
            bad = ~np.all(np.isfinite(normal0), axis=1) | (np.linalg.norm(normal0, axis=1) < 0.5)
            normal0[bad] = geom.normal[bad]
            albedo0 = _sample_map(pg, pa, geom)
            rhos0 = _sample_map(pg, ps[:, None], geom)[:, 0]
        normal = geom.normal.copy()
        albedo = albedo0.copy()
        rho_s = rhos0.copy()
        solved = np.zeros(geom.n_texels, bool)
        sums = {"view_err": np.zeros((len(cams), len(frames))), "view_ref": np.zeros((len(cams), len(frames))),
                "cell_r": np.zeros((len(cams), len(frames), 3, ERROR_CELLS ** 2)),
                "cell_y": np.zeros((len(cams), len(frames), 3, ERROR_CELLS ** 2)),
                "view_n": np.zeros((len(cams), len(frames)))}
        if twin_photos is not None:
            sums["view_twin"] = np.zeros((len(cams), len(frames)))
            sums["cell_twin"] = np.zeros((len(cams), len(frames), 3, ERROR_CELLS ** 2))
        stats = {"resolution": R, "texels": geom.n_texels, "observed_texels": int(observed.size),
                 "observations": n_obs_level, "shadow_rays": 0, "shadow_skipped_pairs": 0, "shadow_assumed_lit": 0,
                 "pairs": 0,
                 "lit_pairs": 0, "texel_light_pairs": 0, "terms_bytes_max": 0, "seconds": {"bake_visibility": t_geo,
                 "shadows": 0.0, "photos": 0.0, "terms": 0.0, "specular_reexpand": 0.0, "solve": 0.0}}
        level_iters = []
        kappa = None
        # keep this level's surely-lit pairs for the next one (when it may skip rays by them)
        lit_now = (_SurelyLit(geom, ls.n_lights) if opts.shadow_reuse and opts.shadow_samples > 0
                   and li + 1 < n_levels else None)
        if opts.sss:
            t = time.perf_counter()
            kappa = _sss_ratio(geom, ls, normal0, observed, len(frames))
            stats["seconds"]["sss"] = time.perf_counter() - t
        tiles = [observed[s:s + opts.tile_texels] for s in range(0, observed.size, opts.tile_texels)]
        level_ref = None  # the first tile's data weights scale every tile's smoothness
        iters = opts.iterations if li == 0 else opts.fine_iterations
        rad = lambda d: None if d is None else float(np.radians(d))  # noqa: E731
        # the first-difference weights are given at 256^2: a texel's data weight falls with its
        # area, a pair's difference does not, so the same physical smoothness needs (R / 256)^2
        smooth_scale = (R / COARSEST) ** 2
        sopt = fs.SolverOptions(iterations=iters, normal_prior=opts.normal_prior, smoothness=opts.smoothness,
                                normal_sigma=rad(opts.normal_prior_deg), smoothness_sigma=rad(opts.smoothness_deg),
                                normals_only=opts.alternate,
                                value_smoothness=opts.value_smoothness,
                                albedo_smoothness=opts.albedo_smoothness * smooth_scale,
                                specular_smoothness=opts.specular_smoothness * smooth_scale,
                                **_prior_options(spec_prior))
        spec_info = np.zeros(geom.n_texels)  # each texel's rho_s information, pooled (the final level's)

        def prepare(tex):
            """Shadow rays, photo samples, lighting terms and the first specular expansion of a tile
            (run in a worker thread for the next tile while this one is solved)."""
            sec = {}
            t = time.perf_counter()
            shadow, rays = None, (0, 0, 0)
            if opts.shadow_samples > 0:
                pts = ts.LightPoints.points(ls.shadow_targets)
                if ls.kind == "points":
                    pts = ts.LightPoints.from_lights(lights)
                trace = None if lit_prev is None else lit_prev.trace(geom, tex)
                lv = ts.light_visibility(geom, pts, rc, opts.shadow_samples, texels=tex, trace=trace)
                shadow = lv.fraction()
                rays = (lv.stats["rays"], lv.stats["skipped_pairs"], lv.stats["assumed_lit"])
                if lit_now is not None:
                    lit_now.record(tex, lv.lit == lv.samples)
            sec["shadows"] = time.perf_counter() - t
            check_cancel()
            t = time.perf_counter()
            ot, ov, ow = _observations(vis, tex, np.ones(len(cams), bool))
            y, valid = _sample_tile(photos, cams, geom.position[tex], ot, ov)
            twin = (_sample_tile(twin_photos, cams, geom.position[tex], ot, ov)
                    if twin_photos is not None and li == n_levels - 1 else None)
            sec["photos"] = time.perf_counter() - t
            t = time.perf_counter()
            terms = ft.build_terms(geom.position[tex], normal0[tex], ot, ov, views, ls, model, fresnel, shadow,
                                   cancel=check_cancel)
            del shadow
            if kappa is not None:
                terms.M *= kappa[tex][terms.obs_texel][..., None].astype(np.float32)
            hint = geom.tangent[tex].astype(np.float64)
            ft.expand_specular(terms, ls, normal0[tex], hint, model.lobe, cancel=check_cancel)
            sec["terms"] = time.perf_counter() - t
            return terms, ot, ov, ow, y, valid, twin, hint, rays, sec

        spec_sub = None
        if li == 0 and (opts.roughness is None or prior_on):  # a seeded subset of the level's texels
            rng = np.random.default_rng(0)
            spec_sub = np.sort(rng.choice(observed, min(opts.specular_texels, observed.size), replace=False))
        pool = ThreadPoolExecutor(1) if opts.overlap_tiles and (len(tiles) > 1 or spec_sub is not None) else None
        try:
            first = tiles[0] if spec_sub is None else spec_sub
            nxt = pool.submit(prepare, first) if pool else None
            if noise is None:  # while the first tile (or the specular subset) is prepared
                t = time.perf_counter()
                noise = _photo_noise(photos, cams, opts.noise_weights, check_cancel)
                stats["seconds"]["photo_noise"] = time.perf_counter() - t
            if spec_sub is not None:
                t = time.perf_counter()
                say(li / n_levels, f"level {R}: specular pass on {spec_sub.size} texels")
                packed = nxt.result() if pool else prepare(spec_sub)
                # the subset's own frame scale; the tiles keep the first tile's (the weights as before)
                spec_est, spec_prior = _specular_pass(packed, normal0[spec_sub], opts, sopt, ls, fit_mask, noise,
                                                      _frame_scale(packed[4], packed[5]), prior_on, check_cancel,
                                                      say)
                del packed
                # every tile from here on (prepare reads `model`) uses the roughness found
                model = replace(model, lobe=rf.make_lobe(opts.lobe, spec_est.roughness))
                sopt = replace(sopt, **_prior_options(spec_prior))
                stats["seconds"]["specular_pass"] = time.perf_counter() - t
                nxt = pool.submit(prepare, tiles[0]) if pool else None
            for k, tex in enumerate(tiles):
                check_cancel()
                frac0 = (li + k / len(tiles)) / n_levels
                say(frac0, f"level {R}: tile {k + 1}/{len(tiles)}")
                terms, ot, ov, ow, y, valid, twin, hint, rays, sec = nxt.result() if pool else prepare(tex)
                if pool and k + 1 < len(tiles):
                    nxt = pool.submit(prepare, tiles[k + 1])
                for name, v in sec.items():
                    stats["seconds"][name] += v
                stats["shadow_rays"] += rays[0]
                stats["shadow_skipped_pairs"] += rays[1]
                stats["shadow_assumed_lit"] += rays[2]
                t = time.perf_counter()
                stats["pairs"] += terms.stats["pairs"]
                stats["lit_pairs"] += terms.stats["lit_pairs"]
                stats["texel_light_pairs"] += terms.stats["texel_light_pairs"]
                stats["terms_bytes_max"] = max(stats["terms_bytes_max"], terms.nbytes())
                if frame_scale is None:
                    frame_scale = _frame_scale(y, valid)
                base_w, noise_abs = _weigh(terms, y, valid, ow, ov, noise, frame_scale, fit_mask)
                stats["seconds"]["terms"] += time.perf_counter() - t
                t = time.perf_counter()
                # texels whose fit frames carry any light and any observation
                sig = _reduce_any(terms, (np.abs(terms.M).sum(axis=(2, 3)) * (terms.w > 0)).sum(axis=1) > 0)
                state = fs.SolverState(np.zeros((len(tex), 2)), albedo0[tex].copy(), rhos0[tex].copy(), [])
                nb = _neighbours(geom, tex)
                bi, bj = _boundary(geom, tex, solved)  # earlier tiles of this level: no seam between tiles
                bnd = (bi, np.concatenate([albedo[bj], rho_s[bj, None]], axis=1))
                prior = normal0[tex].copy()
                outer = (opts.fine_outer_iterations if li else
                         opts.start_outer_iterations if n_levels > 1 else opts.outer_iterations)
                re0 = stats["seconds"]["specular_reexpand"]
                fi = np.flatnonzero(fit_mask)
                tf = _fit_view(terms, fi)  # the solver sees the fit frames only (held-out ones are only scored)
                Z = None
                for oi_ in range(outer):
                    if oi_:
                        ts_ = time.perf_counter()
                        n_now = fs.normal_of(terms, state.ab)[0]
                        ft.expand_specular(terms, ls, n_now, hint, model.lobe, cancel=check_cancel)
                        state.ab = np.zeros((len(tex), 2))
                        tf = _fit_view(terms, fi)
                        if opts.robust > 0:
                            tf.w = _robust_weights(tf, state, base_w[:, fi], noise_abs[:, fi], opts.robust)
                        stats["seconds"]["specular_reexpand"] += time.perf_counter() - ts_
                    Z = fs.data_moments(tf)
                    # the rho_s prior where this tile's texels and their neighbourhood are blind
                    sopt_lm, sopt_t = _tile_prior(sopt, spec_prior, fs.rho_s_information(tf, state, sopt, prior, Z),
                                                  fs.specular_information(Z, state.ab), nb, level_ref)
                    if opts.alternate:
                        fs.solve_albedo(tf, state, sopt_t, neighbours=nb, moments=Z, reference=level_ref, boundary=bnd)
                    smooth = (fs.neighbour_mean(fs.normal_of(terms, state.ab)[0], nb)
                              if opts.smoothness > 0 or opts.smoothness_deg is not None else None)
                    vt = _value_mean(np.concatenate([state.albedo, state.rho_s[:, None]], 1), nb) \
                        if opts.value_smoothness > 0 else None
                    prog = (lambda f, m, a=frac0, b=1.0 / (n_levels * len(tiles)), o=oi_, no=outer:
                            say(a + b * (o + f) / no, f"level {R}: {m}"))
                    fs.solve_texels(tf, state, sopt_lm, prior=prior, smooth_target=smooth, value_target=vt,
                                    cancel=check_cancel, progress=prog, label=f"{R}/{oi_}", moments=Z)
                fs.solve_albedo(tf, state, sopt_t, neighbours=nb, moments=Z, reference=level_ref, boundary=bnd)
                level_ref = state.reference if level_ref is None else level_ref
                if li == n_levels - 1:  # the confidence map: the final level's rho_s information, pooled
                    info = fs.rho_s_information(tf, state, sopt, prior, Z)
                    spec_info[tex] = fsp.pooled_precision(info, nb, _pair_weight(state.specular_information, sopt,
                                                                                 level_ref))
                # the solve's own time: the re-expansions inside the loop are their own stage
                stats["seconds"]["solve"] += time.perf_counter() - t - (stats["seconds"]["specular_reexpand"] - re0)
                level_iters.append(state.history)
                normal[tex], albedo[tex], rho_s[tex] = fs.normal_of(terms, state.ab)[0], state.albedo, state.rho_s
                enough = np.add.reduceat((terms.w.sum(axis=1) > 0).astype(np.int64), terms.texel_start[:-1]) >= opts.min_views
                solved[tex] = enough & sig
                if li == n_levels - 1:  # the report scores the final level only
                    _accumulate_errors(terms, state, valid, sums, _error_cell(geom, tex), twin, twin_cols)
                stats["spec_pairs"] = stats.get("spec_pairs", 0) + int(terms.stats.get("spec_pairs", 0))
        finally:
            if pool is not None:  # a cancelled or failed tile: the next one's preparation stops too
                pool.shutdown(wait=True, cancel_futures=True)
        # unobserved or unlit texels: the mesh normal and the nearest solved texel's albedo
        normal = np.where(solved[:, None], normal, geom.normal)
        albedo = _fill_nearest(geom, albedo, solved)
        rho_s = _fill_nearest(geom, rho_s, solved)
        prev = (geom, normal, albedo, rho_s)
        lit_prev = lit_now
        stats["solved_texels"] = int(solved.sum())
        stats["regularized_texels"] = int(observed.size - solved.sum())
        stats["seconds"]["total"] = time.perf_counter() - tl
        level_stats.append(stats)
        iterations.append(_merge_history(level_iters))
        clock.add(f"level {R}", stats["seconds"]["total"], **{k: round(v, 4) for k, v in stats["seconds"].items()})
    if noise is not None:
        plan.append({"decision": "frames weighted by their photos' noise",
                     "reason": "weights 1 / (relative noise x frame scale)^2, Cauchy IRLS at "
                               f"{opts.robust} sigma" if opts.robust > 0 else "weights 1 / noise^2",
                     "relative_noise": {fr.name: round(float(np.median(noise[:, f])), 4)
                                        for f, fr in enumerate(frames)}})
    check_cancel()
    spec_doc, confidence = _specular_report(opts, spec_est, spec_prior, prior_on, spec_info, solved, plan,
                                            levels[0])
    report = _report(opts, model, plan, clock, level_stats, iterations, sums, cams, frame_names, fit_mask)
    report["model_params"]["roughness"] = spec_doc["roughness"]["value"]
    report.update(spec_doc)
    t = time.perf_counter()
    maps = _write_maps(out_dir, geom, normal, albedo, rho_s, solved, report, clock, t, confidence)
    return FitResult(out_dir, report, maps)


def _specular_report(opts, est, prior, prior_on, information, solved, plan, R0):
    """fit.json's `roughness` and `specular_prior` and their plan decisions, and the confidence
    map's values (N,): P / (P + 1 / sigma^2) on the solved texels, 0 elsewhere, P = `information`,
    each texel's rho_s information (albedo and normal profiled out) pooled over its neighbourhood
    by the smoothness (appearance.specular.pooled_precision)."""
    if est is None:  # roughness fixed and no prior: no specular pass ran
        est = fsp.RoughnessEstimate(float(opts.roughness), False)
    if est.estimated:
        lo, hi = est.bounds
        sig = "–" if est.sigma is None else f"{est.sigma:.4f}"
        plan.append({"id": "roughness", "decision": f"roughness estimated: {est.roughness:.4f} +- {sig}",
                     "reason": f"one lobe width for the face, seen through the highlights' shape: Brent's method "
                               f"over {lo:g}..{hi:g} (alpha {lo * lo:.2f}..{hi * hi:.2f}) after a "
                               f"{fsp.GRID_POINTS}-point grid, on the {est.texels} texels of a seeded subset at "
                               f"{R0}^2 whose rho_s is well observed, profiled over each texel's albedo, rho_s and "
                               f"normal; +- from the profiled chi^2's curvature (the photos' noise alone; chi^2/dof "
                               f"{(est.chi2_per_dof or 0):.2f}, scaled by its square root where above 1: "
                               f"{(est.sigma_model or 0):.4f}; where model errors dominate the residuals neither is a "
                               f"bound on the bias)"
                               + ("; at a bound of the range: the bound is used (the data want a lobe outside what "
                                  "skin has: a model or light error)" if est.at_bound else ""),
                     "cost": f"{len(est.candidates)} profile evaluations, {est.seconds.get('total', 0.0):.1f} s"})
    else:
        plan.append({"id": "roughness", "decision": f"roughness fixed: {est.roughness:g}",
                     "reason": "FitOptions.roughness (--roughness): not estimated"})
    sigma = prior.sigma if prior is not None else (opts.specular_prior_sigma or fsp.SPECULAR_PRIOR_SIGMA)
    w = 1.0 / sigma ** 2
    info = np.maximum(np.nan_to_num(information, nan=0.0), 0.0)
    confidence = np.where(solved, info / (info + w), 0.0)
    n_solved = int(solved.sum())
    fallback = int(np.count_nonzero(solved & (confidence < 0.5)))
    share = fallback / max(n_solved, 1)
    doc = {"sigma": sigma, "weight": round(w, 4), "applied": prior is not None,
           "fallback_texels": fallback, "solved_texels": n_solved, "fallback_share": round(share, 5),
           "confidence": "P / (P + 1 / sigma^2), P = the texel's rho_s information (albedo and normal profiled "
                         "out) pooled over its neighbourhood by the smoothness (specular_confidence.exr; < 0.5: "
                         "the prior holds it)"}
    if prior is not None:
        doc.update(prior.to_dict())
        doc.update({"fallback_texels": fallback, "fallback_share": round(share, 5)})
        plan.append({"id": "specular_prior",
                     "decision": f"rho_s shrunk towards the face's median {prior.mean:.3f} (sigma {sigma:g}) where "
                                 f"it is unobserved: {100 * share:.1f} % of the texels fell back to it",
                     "reason": "where no highlight reaches a camera rho_s is unobservable and would run to a bound "
                               "on noise; a Gaussian prior in both solves, sigma = skin's regional spread of rho_s "
                               "(docs/fit.md), its weight fading to 0 where the texel's rho_s information, pooled "
                               "over its neighbourhood by the smoothness, reaches 1 / sigma^2; fallen back: below "
                               f"that (the standard error above sigma); the mean: {prior.source} "
                               f"({prior.well_observed} of {prior.texels} texels)",
                     "mean": round(prior.mean, 5), "sigma": sigma, "fallback_share": round(share, 5)})
    else:
        why = ("noise weights off (FitOptions.noise_weights): the cost is not a chi^2, so a sigma in rho_s units "
               "has no weight to compare with" if opts.specular_prior_sigma is not None
               else "FitOptions.specular_prior_sigma unset")
        plan.append({"id": "specular_prior", "decision": "no prior on rho_s",
                     "reason": why + f"; {100 * share:.1f} % of the texels are unobserved (pooled information < "
                                     f"1 / {sigma:g}^2) and keep the data's unregularised value"})
    return {"roughness": est.to_dict(), "specular_prior": doc}, confidence


def _fit_view(terms, frames):
    """The terms restricted to the given frame indices (the same object when that is all)."""
    if len(frames) == terms.n_frames:
        return terms
    frames = np.asarray(frames)
    if np.array_equal(frames, np.arange(len(frames))):  # fit frames first: views, not copies
        frames = slice(0, len(frames))
    return replace(terms, M=terms.M[:, frames], y=terms.y[:, frames], w=np.ascontiguousarray(terms.w[:, frames]),
                   S0=terms.S0[:, frames], SG=terms.SG[:, frames])


def _reduce_any(terms, per_obs_bool):
    return np.add.reduceat(per_obs_bool.astype(np.int64), terms.texel_start[:-1]) > 0


ERROR_CELLS = 32  # the UV map is cut into 32 x 32 cells for the lighting-scale re-render error


def _error_cell(geom, texels):
    """The UV cell (0 .. ERROR_CELLS^2 - 1) of each texel of the tile."""
    k = max(geom.resolution // ERROR_CELLS, 1)
    r = np.minimum(geom.rows[texels].astype(np.int64) // k, ERROR_CELLS - 1)
    c = np.minimum(geom.cols[texels].astype(np.int64) // k, ERROR_CELLS - 1)
    return r * ERROR_CELLS + c


def _accumulate_errors(terms, state, valid, sums, cell, twin=None, twin_cols=None):
    """Per view and frame: the squared re-render residuals and photo values (per observation), and
    per UV cell the summed residuals and values (`cell`: the tile texels' cells). The cell sums
    give the lighting-scale error: photo noise, independent per pixel, averages out over the
    ~64 texels of a cell, a wrong light model's low-frequency shading error does not.
    `twin` (y, valid) of the frames `twin_cols`: the same sums of photo - twin, whose halved
    squares are the photos' own noise (facelight_addon.synth's docstring)."""

    res = _rerender(terms, state)
    res -= terms.y
    res *= valid[..., None]  # (O, F, 3) float32
    yv = terms.y * valid[..., None]
    V, F = sums["view_err"].shape
    nc = ERROR_CELLS ** 2
    O = terms.n_obs
    # sums over observations as products with one-hot (observation -> view, view x cell) matrices
    # (float64 accumulation)
    ones = np.ones(O)
    by_view = sparse.csr_matrix((ones, (terms.obs_view, np.arange(O))), shape=(V, O))
    by_cell = sparse.csr_matrix((ones, (terms.obs_view * nc + cell[terms.obs_texel], np.arange(O))), shape=(V * nc, O))
    sq = lambda a: np.einsum("ofc,ofc->of", a, a, dtype=np.float64)  # noqa: E731
    sums["view_err"] += by_view @ sq(res)
    sums["view_ref"] += by_view @ sq(yv)
    sums["view_n"] += by_view @ valid.astype(np.float64)
    for name, x in (("cell_r", res), ("cell_y", yv)):
        acc = by_cell @ x.reshape(O, F * 3).astype(np.float64)  # (V nc, F 3)
        sums[name] += acc.reshape(V, nc, F, 3).transpose(0, 2, 3, 1)
    if twin is not None:
        y2, valid2 = twin
        Ft = len(twin_cols)
        d = (terms.y[:, twin_cols] - y2) * (valid[:, twin_cols] & valid2)[..., None]
        sums["view_twin"][:, twin_cols] += by_view @ sq(d)
        acc = by_cell @ d.reshape(O, Ft * 3).astype(np.float64)
        sums["cell_twin"][:, twin_cols] += acc.reshape(V, nc, Ft, 3).transpose(0, 2, 3, 1)


def _merge_history(tile_histories):
    """Per (outer iteration, LM iteration) of a level: the cost summed over tiles, the mean share
    of accepted steps and the solver seconds summed over tiles."""
    keys, acc = [], {}
    for h in tile_histories:
        for e in h:
            k = (e["level"], e["iteration"])
            if k not in acc:
                keys.append(k)
                acc[k] = {"level": e["level"], "iteration": e["iteration"], "cost": 0.0, "accepted": [], "seconds": 0.0}
            acc[k]["cost"] += e["cost"]
            acc[k]["accepted"].append(e["accepted"])
            acc[k]["seconds"] += e["seconds"]
    out = []
    for k in keys:
        e = acc[k]
        out.append({**e, "accepted": float(np.mean(e["accepted"])), "seconds": round(e["seconds"], 4)})
    return out


def _rel(err, ref):
    return float(np.sqrt(err / ref)) if ref > 0 else None


def _denoised(err, noise, ref):
    """The relative RMS error with the photos' noise power taken out (0 where the estimate of that
    power exceeds the error: the model is within the noise's own sampling error of exact)."""
    return float(np.sqrt(max(err - noise, 0.0) / ref)) if ref > 0 else None


def _twin_report(sums, fit_mask, ce, cr):
    """fit.json's noise-twin figures of the held-out frames, overall and per view ({} and [] without
    a twin): the photos' relative noise and the re-render errors without it, per texel and per UV
    cell (`ce`, `cr`: _report's squared cell sums of residuals and photo values, (V, F))."""
    if "view_twin" not in sums:
        return {}, []
    e, r, h = sums["view_err"], sums["view_ref"], ~fit_mask
    n = sums["view_twin"] / 2  # E|P - Q|^2 / 2 = the photos' noise power
    cn = (sums["cell_twin"] ** 2).sum(axis=(2, 3)) / 2

    def figures(v):
        return {"holdout_twin_noise": _rel(n[v, h].sum(), r[v, h].sum()),
                "holdout_rel_rmse_denoised": _denoised(e[v, h].sum(), n[v, h].sum(), r[v, h].sum()),
                "holdout_cell_twin_noise": _rel(cn[v, h].sum(), cr[v, h].sum()),
                "holdout_cell_rel_rmse_denoised": _denoised(ce[v, h].sum(), cn[v, h].sum(), cr[v, h].sum())}

    return figures(slice(None)), [figures(v) for v in range(e.shape[0])]


def _report(opts, model, plan, clock, level_stats, iterations, sums, cams, frame_names, fit_mask):
    last = level_stats[-1]
    e, r = sums["view_err"], sums["view_ref"]
    ce = (sums["cell_r"] ** 2).sum(axis=(2, 3))  # (V, F): the cells' summed residuals, squared
    cr = (sums["cell_y"] ** 2).sum(axis=(2, 3))
    views = {}
    for v, cam in enumerate(cams):
        views[cam.name] = {"fit_rel_rmse": _rel(e[v, fit_mask].sum(), r[v, fit_mask].sum()),
                           "holdout_rel_rmse": _rel(e[v, ~fit_mask].sum(), r[v, ~fit_mask].sum()),
                           "fit_cell_rel_rmse": _rel(ce[v, fit_mask].sum(), cr[v, fit_mask].sum()),
                           "holdout_cell_rel_rmse": _rel(ce[v, ~fit_mask].sum(), cr[v, ~fit_mask].sum()),
                           "cross_polarized": cam.polarizer_angle_deg is not None}
    twin, twin_views = _twin_report(sums, fit_mask, ce, cr)
    for v, extra in enumerate(twin_views):
        views[cams[v].name].update(extra)
    frames = {n: {"rel_rmse": _rel(e[:, f].sum(), r[:, f].sum()), "cell_rel_rmse": _rel(ce[:, f].sum(), cr[:, f].sum()),
                  "fit": bool(fit_mask[f])} for f, n in enumerate(frame_names)}
    plan = list(plan)
    unlit = 100 * (1 - last["lit_pairs"] / max(last["texel_light_pairs"], 1))
    plan.append({"decision": "lights below the horizon, behind their bar or shadowed carry zero irradiance",
                 "reason": "they cannot light the texel", "texel_light_pairs": last["texel_light_pairs"],
                 "lit_pairs": last["lit_pairs"],
                 "saving": f"no shadow ray for them; they are {unlit:.1f} % of the texel-light pairs, "
                           + ("and the compiled specular kernel skips them"
                              if ft.specular_kernel_for(model.lobe) == "compiled" else
                              "but the numpy specular expansion still passes over them (zero weight): a dense "
                              "float32 pass is faster than gathering the lit pairs (a 2D gather costs ~25x a row "
                              "gather)")})
    lobe = model.lobe
    floor = None
    if isinstance(lobe, rf.GGX):
        floor = float(lobe.alpha) ** 4
    plan.append({"decision": "specular lobe evaluated for every lit pair (no lobe culling)",
                 "reason": (f"GGX's D never falls below alpha^4 = {100 * floor:.2f} % of its peak (alpha "
                            f"{lobe.alpha:.4f}), so no light is outside the lobe: hundreds of tails sum to a "
                            f"share of the specular" if floor is not None else
                            "the lobe's tails over hundreds of lights sum to a share of the specular"),
                 "spec_pairs": last.get("spec_pairs")})
    plan.append({"decision": "diffuse per texel and light group, not per view",
                 "reason": "E_j l_j is view-independent; only the bar's transmission t depends on the view",
                 "saving": "the per-light sums are made once per texel, not once per observation"})
    if opts.shadow_samples > 0 and len(level_stats) > 1:
        assumed = sum(L.get("shadow_assumed_lit", 0) for L in level_stats)
        cast = sum(L["shadow_rays"] for L in level_stats[1:])
        plan.append({"decision": "finer levels: shadow rays only near the coarser level's shadows and horizons"
                                 if opts.shadow_reuse else "finer levels: every shadow ray (shadow_reuse off)",
                     "reason": "a (texel, light) pair whose 4 x 4 coarser texels were all fully lit is lit: shadow "
                               "and horizon edges move by less than a coarser texel between levels (the benchmark's "
                               "plan check measures the maps' change against every ray: docs/fit.md)"
                               if opts.shadow_reuse else "FitOptions.shadow_reuse",
                     "rays_cast_finer_levels": cast, "pairs_taken_as_lit": assumed,
                     "saving": f"{100 * assumed / max(assumed + cast, 1):.1f} % of the finer levels' shadow rays"})
    if opts.shadow_samples > 0:
        plan.append({"decision": "shadow rays only above the horizon and in front of the bar",
                     "rays": last["shadow_rays"], "skipped_pairs": last["shadow_skipped_pairs"],
                     "reason": "a light below the texel's horizon or behind its bar cannot reach it"})
    return {
        "version": 1,
        "model": opts.model,
        "resolution": opts.resolution,
        "levels": [s["resolution"] for s in level_stats],
        "options": {k: v for k, v in asdict(opts).items() if k not in ("image_cache_bytes",)},
        "model_params": {"roughness": opts.roughness, "ior": opts.ior, "lobe": opts.lobe,
                         "polarization": model.polarization},
        "plan": plan,
        "stages": clock.stages,
        "level_stats": level_stats,
        "iterations": [it for lev in iterations for it in lev],
        "views": views,
        "frames": frames,
        "fit_rel_rmse": _rel(e[:, fit_mask].sum(), r[:, fit_mask].sum()),
        "holdout_rel_rmse": _rel(e[:, ~fit_mask].sum(), r[:, ~fit_mask].sum()),
        # the same at the lighting scale: residuals summed over 1/32 x 1/32 cells of the UV map
        "error_cells": ERROR_CELLS,
        "fit_cell_rel_rmse": _rel(ce[:, fit_mask].sum(), cr[:, fit_mask].sum()),
        "holdout_cell_rel_rmse": _rel(ce[:, ~fit_mask].sum(), cr[:, ~fit_mask].sum()),
        **twin,
        "solved_texels": last["solved_texels"],
        "regularized_texels": last["regularized_texels"],
        "peak_memory_bytes": _peak_bytes(),
    }


def _tangent_space(geom, normal):
    T = geom.tangent.astype(np.float64)
    B = geom.bitangent()
    N = geom.normal
    t = np.stack([np.einsum("ij,ij->i", normal, T), np.einsum("ij,ij->i", normal, B),
                  np.einsum("ij,ij->i", normal, N)], axis=1)
    return unit(t)


def _write_maps(out_dir, geom, normal, albedo, rho_s, solved, report, clock, t0, confidence=None):
    for name, a in (("normal", normal), ("diffuse", albedo), ("specular", rho_s),
                    ("specular confidence", np.zeros(1) if confidence is None else confidence)):
        if not np.all(np.isfinite(a)):
            raise FaceLightError(f"internal error: the fitted {name} map has NaN/inf; nothing was written")
    with atomic_dir(out_dir) as tmp:
        write_exr(tmp / "diffuse.exr", geom.to_image(albedo.astype(np.float32)))
        write_exr(tmp / "specular.exr", geom.to_image(rho_s.astype(np.float32)))
        write_exr(tmp / "normal.exr", geom.to_image(normal.astype(np.float32)))
        tn = _tangent_space(geom, normal)
        img = geom.to_image((0.5 * tn + 0.5).astype(np.float32), fill=0.5)
        img[geom.to_image(np.ones(geom.n_texels, np.float32), fill=0.0) == 0] = (0.5, 0.5, 1.0)
        write_exr(tmp / "normal_tangent.exr", img)
        write_exr(tmp / "mask.exr", geom.to_image(solved.astype(np.float32), dilate=False))
        if confidence is None:
            confidence = np.zeros(geom.n_texels)
        write_exr(tmp / "specular_confidence.exr", geom.to_image(confidence.astype(np.float32), dilate=False))
        clock.add("write", time.perf_counter() - t0)
        report["stages"] = clock.stages
        report["total_seconds"] = round(clock.elapsed(), 3)
        report["peak_memory_bytes"] = _peak_bytes()
        write_json_atomic(tmp / "fit.json", report)
    return {n.split(".")[0]: Path(out_dir) / n for n in MAP_FILES + ("fit.json",)}
