"""Calibration (b): point intensities from cross-polarized photos of the face
(`calibrate_from_faces`), by inverse rendering (lights.intensity.face_model) and the albedo-free
solve (lights.intensity.face_solver)."""

from __future__ import annotations

import time
from typing import Sequence

import numpy as np

from ...base.errors import FaceLightError
from ...base.vectors import unit
from ...geometry.mesh import Mesh
from ...geometry.raycast import RayCaster
from ..mirror_pixels import as_image
from ..model import Rectangle
from .calibration import IntensityCalibration, check_rects, point_positions
from .face_model import FaceFitOptions, FaceView, frame_bars, grid_neighbour_jump, transport_terms, view_samples
from .face_solver import prior_matrix, scale_components, second_differences, solve_channel, tied_groups


def _checked_frames(views, frames, names, rects, opt: FaceFitOptions) -> tuple[list[str], np.ndarray]:
    """The frames' names and which bars each lights (F, B), once the inputs are known good."""
    check_rects(names, rects)
    if not views:
        raise FaceLightError("face calibration needs at least one cross-polarized view")
    if opt.transmission_model not in ("half_vector", "normal"):
        raise FaceLightError(f"unknown transmission_model {opt.transmission_model!r} "
                             "(expected 'half_vector' or 'normal')")
    if opt.polish_method not in ("gauss_newton", "alternating") or opt.polish_weights not in ("relative", "frame"):
        raise FaceLightError(f"unknown polish_method {opt.polish_method!r} or polish_weights {opt.polish_weights!r}")
    fnames, S_bar = frame_bars(frames, names)
    if len(fnames) == 0:
        raise FaceLightError("face calibration needs at least one frame")
    return fnames, S_bar


def _point_lights(rects, L: int, polarizer_axes):
    """The B x L point lights: positions (B, L, 3) and, flat over the P = B L points, positions,
    bar normals, each point's bar and its polarizer axis (rows of NaN: none; None: no axes)."""
    B = len(rects)
    pos = point_positions(rects, L)  # (B, L, 3)
    pos_flat = pos.reshape(B * L, 3)
    pnorm = np.repeat(np.array([r.normal for r in rects]), L, axis=0)
    bar_of = np.repeat(np.arange(B), L)
    pol_flat = None
    if polarizer_axes is not None:
        if len(polarizer_axes) != B:
            raise FaceLightError(f"face calibration: {len(polarizer_axes)} polarizer axes for {B} bars")
        pol = np.array([np.full(3, np.nan) if a is None else np.asarray(a, dtype=np.float64).reshape(3)
                        for a in polarizer_axes])
        pol_flat = np.repeat(pol, L, axis=0)
    return pos, pos_flat, pnorm, bar_of, pol_flat


def _view_rows(rc, mesh, vnormals, view: FaceView, fnames, S, lights, B: int, opt: FaceFitOptions):
    """One view's rows: its samples' observations Y (N, F, 3), the (sample, frame) mask of the
    usable ones, the light transport A (N, P) and the view's record. `lights`: the points' flat
    positions, normals, bars and polarizer axes (`_point_lights`). A (sample, frame) is masked
    where a pixel is bad or saturated, where no light reaches, or where the unreliable light
    terms (terminator, shadow boundary, specular cone) carry more than `unreliable_share`."""
    pos_flat, pnorm, bar_of, pol_flat = lights
    F = len(fnames)
    cam = view.camera
    missing = [f for f in fnames if f not in view.images]
    if missing:
        raise FaceLightError(f"camera {cam.name!r} has no image for frame {missing[0]!r}")
    uv, x, n, fn, to_cam, ok, stride, block = view_samples(rc, mesh, vnormals, cam, opt.samples_per_view, opt)
    gh, gw = ok.shape
    flat_ok = ok.reshape(-1)
    idx = np.flatnonzero(flat_ok)
    xs, ns, fns, vs = x.reshape(-1, 3)[idx], n.reshape(-1, 3)[idx], fn.reshape(-1, 3)[idx], to_cam.reshape(-1, 3)[idx]
    A, A_free, cos_i, vis, ldir = transport_terms(rc, xs, ns, fns, pos_flat, pnorm, opt.transmission_ior, pol_flat,
                                                  vs, opt.transmission_model)
    # --- unreliable light terms: terminator, shadow boundaries -------------------------
    lit_free = A_free > 0
    frac = np.zeros((gh * gw, B))
    cnt = np.zeros((len(idx), B))
    vsum = np.zeros((len(idx), B))
    np.add.at(cnt.T, bar_of, lit_free.T.astype(float))
    np.add.at(vsum.T, bar_of, (vis & lit_free).T.astype(float))
    fr = np.where(cnt > 0, vsum / np.maximum(cnt, 1), 1.0)
    frac[idx] = fr
    jump = grid_neighbour_jump(frac.reshape(gh, gw, B), ok).reshape(-1, B)[idx]
    boundary_bar = (jump > opt.boundary_jump) | ((fr > 0) & (fr < 1))  # (N, B)
    # --- specular cone: the half vector of light and view close to the normal ---------
    hvec = unit(ldir + vs[:, None, :])
    spec = (np.einsum("npi,ni->np", hvec, ns) > np.cos(np.deg2rad(opt.specular_cone_deg))) & lit_free
    unreliable = (lit_free & boundary_bar[:, bar_of]) | ((cos_i > 0) & (cos_i < opt.grazing_cos)) | spec
    U = A_free * unreliable  # (N, P)
    # --- observations -------------------------------------------------------------------
    blk = block.reshape(-1, block.shape[-1])[idx]  # (N, stride²) flat pixel indices
    Y = np.empty((len(idx), F, 3))
    good = np.ones((len(idx), F), bool)
    for f, fname in enumerate(fnames):
        img = as_image(view.images[fname], cam, f"face photo {fname!r}").reshape(-1, 3)
        vals = img[blk]  # (N, s², 3)
        good[:, f] = np.all(np.isfinite(vals), axis=(1, 2))
        if opt.saturation is not None:
            good[:, f] &= np.all(vals < opt.saturation, axis=(1, 2))
        Y[:, f] = np.where(good[:, f, None], np.nan_to_num(vals).mean(axis=1), 0.0)
    Y = np.where(good[..., None], Y, 0.0)
    Sf = S.astype(float)
    G_free = A_free @ Sf.T  # (N, F): unshadowed light of each frame (intensity-free proxy)
    share = (U @ Sf.T) / np.maximum(G_free, 1e-300)
    lit_f = (A @ Sf.T) > 1e-6 * np.maximum(G_free.max(), 1e-300)
    mask = good & (share <= opt.unreliable_share) & lit_f
    record = {"stride_px": stride, "samples": int(len(idx)),
              "rows": int(mask.sum()),
              "masked_unreliable": int((good & (share > opt.unreliable_share)).sum()),
              "masked_bad_pixels": int((~good).sum())}
    if not cam.cross_polarized:
        record["note"] = "camera has no polarizer: specular light is not suppressed"
    return Y, mask, A, record


def _frame_weights(Y: np.ndarray, M: np.ndarray, view_of: np.ndarray, n_views: int) -> np.ndarray:
    """The rows' weights (N, F): per (view, frame), 1 / the median luminance of its kept pixels."""
    F = M.shape[1]
    fw = np.ones((n_views, F))
    lum = Y.mean(axis=2)
    for vi in range(n_views):
        for f in range(F):
            sel = (view_of == vi) & M[:, f]
            med = np.median(lum[sel, f]) if sel.any() else 0.0
            fw[vi, f] = 1.0 / med if med > 0 else 0.0
    return M * fw[view_of]  # (N, F)


def _solve_channels(A, S, Y, W0, active, rects, L: int, opt: FaceFitOptions, reference, groups, comp_of_bar):
    """The intensities (P, 3), one `solve_channel` per colour channel (the reference's totals as
    the prior of the tied bars' split), the solves' statistics and each channel's bar covariance
    (3, B, B)."""
    B, P = len(rects), A.shape[1]
    Q = second_differences(rects, L)
    I = np.zeros((P, 3))
    info = {"polish_iterations": [], "trimmed": [], "rms_relative_residual": []}
    bar_cov = np.zeros((3, B, B))
    C_bar = np.repeat(np.eye(B), L, axis=0)  # (P, B): sums a bar's points
    for ch in range(3):
        prior = None
        if reference is not None and opt.reference_prior > 0 and groups:
            ref_tot = reference.totals()[:, ch]
            if np.all(ref_tot > 0):
                prior = (prior_matrix(ref_tot, groups, B, L), opt.reference_prior)
        Ic, stats = solve_channel(A, S, Y[:, :, ch], W0, active, Q, B, L, opt, prior, comp_of_bar)
        I[:, ch] = Ic
        cov = stats.pop("covariance")
        finite = np.isfinite(cov)
        bar_cov[ch] = C_bar.T @ np.where(finite, cov, 0.0) @ C_bar
        bar_cov[ch][(C_bar.T @ (~finite).astype(float) @ C_bar) > 0] = np.inf
        for k in info:
            info[k].append(stats[k])
    return I, info, bar_cov


def _scaled_to_reference(inten: np.ndarray, seen: np.ndarray, reference, components):
    """The intensities (B, L, 3) at the reference's scale, one scale per channel and per scale
    component (the faces tie nothing across them), the points the faces cannot see kept from the
    reference; without a reference as they are (the albedo's arbitrary scale). Returns them, the
    scale and its note."""
    B = inten.shape[0]
    scale = np.ones(3)
    scale_note = "arbitrary (albedo scale): no reference calibration"
    if reference is not None:
        both = seen & reference.seen
        scale = np.ones((B, 3))
        for g in components:  # one scale per component: the faces tie nothing across them
            ref_tot = np.where(both[g, :, None], reference.intensities[g], 0.0).sum(axis=(0, 1))
            own_tot = np.where(both[g, :, None], inten[g], 0.0).sum(axis=(0, 1))
            scale[g] = np.where(own_tot > 0, ref_tot / np.where(own_tot > 0, own_tot, 1.0), 1.0)
        scale_note = ("per channel, total over all bars matched to the mirror calibration" if len(components) <= 1
                      else f"per channel and per scale component ({len(components)}: bars the face frames do not tie "
                           "together), its total matched to the mirror calibration")
        inten = inten * scale[:, None, :]
        scale = scale[0] if len(components) <= 1 else scale
        # points the faces cannot see keep the reference's value
        inten = np.where(seen[..., None], inten, reference.intensities)
    return inten, scale, scale_note


def _relative_bar_covariance(I: np.ndarray, bar_cov: np.ndarray, B: int, L: int):
    """The bars' covariance relative to their totals (B, B; mean over RGB) and its standard
    deviations (B,; infinite for a bar with a zero total)."""
    raw_tot = I.reshape(B, L, 3).sum(axis=1)
    inv_tot = np.where(raw_tot > 0, 1.0 / np.where(raw_tot > 0, raw_tot, 1.0), 0.0)  # (B, 3)
    with np.errstate(invalid="ignore"):
        rel_cov = np.mean([bar_cov[ch] * np.outer(inv_tot[:, ch], inv_tot[:, ch]) for ch in range(3)], axis=0)
    rel_cov = np.where(np.isnan(rel_cov), np.inf, rel_cov)
    rel_sigma = np.where(raw_tot.min(axis=1) > 0, np.sqrt(np.maximum(np.diag(rel_cov), 0.0)), np.inf)
    return rel_cov, rel_sigma


def calibrate_from_faces(mesh: Mesh, views: Sequence[FaceView], frames: Sequence[tuple[str, object]],
                         names: Sequence[str], rects: Sequence[Rectangle],
                         reference: IntensityCalibration | None = None,
                         options: FaceFitOptions | None = None, raycaster=None,
                         polarizer_axes: Sequence | None = None) -> IntensityCalibration:
    """Calibration (b): point intensities from cross-polarized photos of the face.

    frames: (frame name, bar names on or "all"); every view holds an image for each frame.
    Model, per face sample x (a visible mesh point on a regular pixel grid of each view) and frame
    f with bars S_f on:  y = ρ_x · Σ_{k ∈ S_f} I_k A_xk,
        A_xk = 0.5/π · V_k(x) · max(0, n·l_k) · max(0, n_k·(−l_k)) / d_k² · T_k(x)
    (0.5: the analyzer passes half of the depolarized diffuse light; V by ray casting; n the
    interpolated mesh normal). ρ_x is one unknown per (view, sample, channel): it absorbs every
    factor a sample shares across frames (albedo, the analyzer, vignetting). The one factor that
    differs between lights is the paper's diffuse modulation T = 1 − s0 (Sec. 5): s0 the Fresnel
    gain of the specular reflection that takes the bar's linearly polarized light
    (`polarizer_axes`, world vectors per bar, None = unpolarized) into the view, at η =
    `transmission_ior` (default 1.4), i.e. at the half vector of l and v (`diffuse_modulation`,
    what synth's composition applies). `transmission_model="normal"` uses the Fresnel
    transmission at the macro normal instead (`entrance_transmission`); on the synthetic sample
    capture that one is wrong by up to ±12 % per light and view against the photos' factor.
    `transmission_ior=None` turns T off.

    Albedo elimination: a linear albedo-free start (ratio rows y_xf g_xr − y_xr g_xf = 0, see
    `_ratio_normal_matrix`, weighted per (view, frame) by 1 / the frame's median pixel), robust
    trimming, then `polish_iterations` Gauss-Newton steps on the joint problem with each ρ_x
    eliminated by its Schur complement (`_gn_step`) and inverse-variance weights 1/μ² from the
    model's prediction μ (noise proportional to the signal). The older alternating steps (ρ in
    closed form, then NNLS for I; `polish_method="alternating"`, `polish_weights="frame"`)
    converge slowly along the direction an albedo change nearly compensates (upper against
    lower bars) and are biased by noisy photos: on the sample capture they left upper pairs
    −5 % and lower pairs +5 %. At least one sample must be lit in two frames with different
    bars, else the bars' relative scale is unobservable (the all-on frame provides it).

    Masks: saturated/non-finite pixels; samples seen at grazing angles or at silhouettes; per
    (sample, frame): light near the terminator (0 < n·l < grazing_cos) or on a shadow boundary
    (visibility of a point differs from a grid neighbour's, or within a bar) or within
    `specular_cone_deg` of the mirror direction (the half vector near the normal: specular leak
    through the analyzer), if those terms carry more than `unreliable_share` of the frame's
    unshadowed light (so one highlight among 32 bars on does not discard the all-on frame); then
    `trim_rounds` of robust trimming of relative residuals beyond `trim_sigma` MAD-sigmas
    (highlights, interreflection, noise).

    Scale: with unknown albedo only relative intensities are observable (per channel). With a
    `reference`, each channel is scaled once so that the total over all bars equals the
    reference's total; without one the albedo scale is arbitrary (diagnostics["scale"]).
    """

    opt = options or FaceFitOptions()
    fnames, S_bar = _checked_frames(views, frames, names, rects, opt)
    B, L = len(names), opt.points_per_bar
    t_start = time.perf_counter()
    rc = raycaster or RayCaster(mesh)
    vnormals = mesh.vertex_normals()
    pos, pos_flat, pnorm, bar_of, pol_flat = _point_lights(rects, L, polarizer_axes)
    P = B * L
    S = S_bar[:, bar_of]  # (F, P)
    lights = (pos_flat, pnorm, bar_of, pol_flat)
    rows = [_view_rows(rc, mesh, vnormals, view, fnames, S, lights, B, opt) for view in views]
    per_view = {view.camera.name: rec for view, (*_, rec) in zip(views, rows)}
    A = np.concatenate([a for _, _, a, _ in rows]) if rows else np.zeros((0, P))
    Y = np.concatenate([y for y, *_ in rows])
    M = np.concatenate([m for _, m, *_ in rows])
    view_of = np.concatenate([np.full(len(y), vi) for vi, (y, *_) in enumerate(rows)])
    N = len(A)
    t_geom = time.perf_counter() - t_start
    if N == 0 or not M.any():
        raise FaceLightError("face calibration: no usable face samples (check the mesh, cameras and frames)")
    W0 = _frame_weights(Y, M, view_of, len(views))
    comp_of_bar, components = scale_components(M, S_bar, opt.min_samples_per_point)

    # points constrained by the data
    rows_per_point = (M.astype(float) @ S.astype(float)) * (A > 0)
    support = rows_per_point.sum(axis=0) if N else np.zeros(P)
    active = support >= opt.min_samples_per_point

    if reference is not None and (list(reference.names) != list(names) or reference.intensities.shape[1] != L):
        raise FaceLightError("face calibration: the reference calibration has other bars or points per bar")
    groups = tied_groups(S_bar)
    I, info, bar_cov = _solve_channels(A, S, Y, W0, active, rects, L, opt, reference, groups, comp_of_bar)
    seen = active.reshape(B, L)
    inten, scale, scale_note = _scaled_to_reference(I.reshape(B, L, 3), seen, reference, components)
    n_unseen = int(np.sum(~seen))
    rel_cov, rel_sigma = _relative_bar_covariance(I, bar_cov, B, L)
    diag = {"views": per_view, "frames": fnames, "samples": int(N), "rows": int(M.sum()),
            "bar_sigma_relative": rel_sigma, "bar_covariance_relative": rel_cov,
            "scale_components": [[names[b] for b in g] for g in components],
            "tied_bars": [[names[b] for b in g] for g in groups],
            "tied_split": ("from the photos' shading, pulled towards the reference's ratios "
                           f"(reference_prior={opt.reference_prior})" if groups and reference is not None
                           else "from the photos' shading alone" if groups else "no tied bars"),
            "points_constrained": int(active.sum()), "scale": scale.tolist(), "scale_note": scale_note,
            "time_geometry_s": t_geom, "time_total_s": time.perf_counter() - t_start, **info}
    msg = "" if n_unseen == 0 else (f"{n_unseen} point lights light no usable face sample "
                                    + ("(kept from the reference)" if reference is not None else "(intensity 0)"))
    return IntensityCalibration("faces", list(names), pos, inten, seen, diag, success=True, message=msg)
