"""The appearance fit (facelight_addon.appearance.fit, appearance.terms, appearance.solver): exactness on photos made by
FaceLight's own forward model, stiff cases, outputs and bad input (issue 4).

Everything runs on the tiny synthetic capture (`synth --preset tiny --seed 0`, made once for this
module) at 256^2, on small pieces of it:

- terms level: Terms built for a few hundred texels of the head (bake, visibility, shadow rays,
  `fit_photos.tile_observations`), y from `appearance.solver.evaluate` at the ground-truth maps, solved with the
  outer re-expansion loop of fit.py's tile loop;
- `run_fit` on crops of the head mesh (a 3 cm horizontal strip: every azimuth, so grazing,
  single-view and unlit texels are there; a frontal patch for the exactness run), so one fit
  takes seconds.

The tiny capture's three frames are all_on = pair03 + pair12: only two independent lighting
conditions, which leave a texel's diffuse normal undetermined (2 equations, 3 unknowns per
colour) whatever the solver. The exactness tests therefore light the texels with one frame per
bar of gt/lights.json (4 frames), which determines albedo, rho_s and normal.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from facelight_addon.appearance import fit
from facelight_addon.appearance import solver as fs
from facelight_addon.appearance import terms as ft
from facelight_addon.appearance import texels as ts
from facelight_addon.appearance.fit import photos as fit_photos
from facelight_addon.appearance.fit import plan as fit_plan
from facelight_addon.appearance.fit import report as fit_report
from facelight_addon.appearance.fit import texel_maps as fit_texel_maps
from facelight_addon.appearance.fit.plan import Decision
from facelight_addon.appearance.fit.sss_scale import kappa_for
from facelight_addon.appearance.fit.texel_maps import unshadowed_irradiance
from facelight_addon.base.errors import FaceLightError
from facelight_addon.base.progress import Stage
from facelight_addon.base.vectors import unit
from facelight_addon.geometry.mesh import Mesh
from facelight_addon.geometry.raycast import RayCaster
from facelight_addon.io.capture import load_capture
from facelight_addon.io.exr import read_exr, write_exr
from facelight_addon.io.obj import load_obj, write_obj
from facelight_addon.lights.model import load_lights
from facelight_addon.optics import reflectance as rf

ROOT = Path(__file__).resolve().parents[1]
R = 256
#: the regularizers of FitOptions (those this version has) switched off: exact data, exact answer
NO_REG = dict(normal_prior=0.0, normal_prior_deg=None, smoothness=0.0, value_smoothness=0.0, albedo_smoothness=0.0,
              specular_smoothness=0.0, robust=0.0)


def _options(**kw) -> fit.FitOptions:
    """FitOptions with the keywords this version of FitOptions knows (the others are dropped)."""
    names = {f.name for f in dataclasses.fields(fit.FitOptions)}
    return fit.FitOptions(**{k: v for k, v in kw.items() if k in names})


def _fast(**kw) -> fit.FitOptions:
    """A quick fit: 256^2, one frame, few iterations, no SSS (the stiff-case runs)."""
    base = dict(resolution=R, sss=False, frames=["pair12"], iterations=3, outer_iterations=2)
    base.update(kw)
    return _options(**base)


def _angle_deg(a, b):
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))


def _crop_mesh(src: Path, dst: Path, keep_face) -> None:
    m = load_obj(src)
    fc = m.vertices[m.faces].mean(axis=1)
    keep = keep_face(m, fc)
    write_obj(dst, Mesh(m.vertices, m.faces[keep], m.uvs, m.face_uvs[keep]))


def _digest(folder: Path) -> dict:
    files = {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
             for p in sorted(folder.rglob("*")) if p.is_file()}
    return {"files": files, "siblings": sorted(p.name for p in folder.parent.iterdir())}


def _maps(folder: Path, geom) -> dict:
    """The fit's maps at the texels of `geom` (float64)."""
    out = {}
    for name in ("diffuse", "specular", "normal", "normal_tangent", "mask"):
        out[name] = read_exr(folder / f"{name}.exr").astype(np.float64)
    out["at"] = {k: geom.from_image(v) for k, v in out.items()}
    return out


def _assert_finite_maps(folder: Path):
    for name in fit.MAP_FILES:
        img = read_exr(folder / name, allow_nonfinite=True)
        assert np.all(np.isfinite(img)), f"{name} has {int((~np.isfinite(img)).sum())} NaN/inf values"


# --- fixtures ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def strip_master(tiny_master, tmp_path_factory) -> Path:
    """The tiny capture with its head cut to a 3 cm horizontal band (z in 0.02..0.05 m): ~4,100
    observed texels at 256^2, ~230 of them seen by one view only, ~800 observations beyond 75
    degrees, ~840 texels seen twice or more that no light of pair12 reaches."""
    dst = tmp_path_factory.mktemp("fit") / "strip"
    shutil.copytree(tiny_master, dst)
    _crop_mesh(tiny_master / "geometry/face.obj", dst / "geometry/face.obj",
               lambda m, fc: (fc[:, 2] > 0.02) & (fc[:, 2] < 0.05))
    return dst


@pytest.fixture(scope="module")
def strip_fit(strip_master, tmp_path_factory):
    """One quick fit of the strip on pair12 (default regularizers), and its bake."""
    work = tmp_path_factory.mktemp("fit") / "strip_fit"
    shutil.copytree(strip_master, work)
    res = fit.run_fit(work, work / "gt/lights.json", _fast(), work / "maps")
    mesh = load_obj(work / "geometry/face.obj")
    geom = ts.bake(mesh, R)
    cap = load_capture(work)
    vis = ts.visibility(geom, cap.cameras, RayCaster(mesh))
    return {"dir": work, "result": res, "geom": geom, "vis": vis, "mesh": mesh, "capture": cap}


def _per_bar_lightset(lights, capture):
    """One frame per bar of `lights` (all its points on), polarized as the capture's bars."""
    names = [b.name for b in lights.bars]
    axes = {b.name: b.polarizer_axis for b in capture.bars}
    base = ft.light_set_from_bars(lights, ["all"], lambda n: names, axes)
    member = np.stack([base.group == g for g in range(len(names))])
    return ft.LightSet("points", base.lights, member, base.group, base.group_position, base.group_axis,
                       base.shadow_targets, list(names))


@pytest.fixture(scope="module")
def head(tiny_master):
    """The tiny capture's full head at 256^2 with the ground-truth maps at its texels and the
    per-bar light set (terms-level tests)."""
    cap = load_capture(tiny_master)
    lights = load_lights(tiny_master / "gt/lights.json")
    mesh = load_obj(tiny_master / "geometry/face.obj")
    rc = RayCaster(mesh)
    views = [rf.View.from_camera(c) for c in cap.cameras]
    model = rf.Model(lobe=rf.make_lobe("ggx", 0.45), ior=1.4, polarization="mueller")
    ls = _per_bar_lightset(lights, cap)
    geom = ts.bake(mesh, R)
    vis = ts.visibility(geom, cap.cameras, rc)
    gt = {"diffuse": geom.from_image(read_exr(tiny_master / "gt/diffuse.exr")).astype(np.float64),
          "specular": geom.from_image(read_exr(tiny_master / "gt/specular.exr")).astype(np.float64),
          "normal": unit(geom.from_image(read_exr(tiny_master / "gt/normal.exr")).astype(np.float64))}
    return {"capture": cap, "lights": lights, "mesh": mesh, "rc": rc, "views": views, "model": model, "ls": ls,
            "fresnel": ft.FresnelGrid(mesh.vertices, views, ls, model, cells=5), "geom": geom, "vis": vis,
            "n_views": (vis.weight() > 0).sum(axis=0), "gt": gt}


def _well_lit(h, tex, margin=0.05):
    """Texels (indices into tex) every light point reaches (no shadow) above the horizon of both
    the mesh normal and the ground-truth normal: the per-bar frames determine them fully."""
    pts = ts.LightPoints.from_lights(h["lights"])
    shadow = ts.light_visibility(h["geom"], pts, h["rc"], 1, texels=tex).fraction()
    l, E = h["ls"].lights.incident(h["geom"].position[tex])
    c0 = np.einsum("tjk,tk->tj", l, h["geom"].normal[tex])
    c1 = np.einsum("tjk,tk->tj", l, h["gt"]["normal"][tex])
    return (np.minimum(c0, c1) > margin).all(axis=1) & (shadow.T > 0).all(axis=1) & (E.max(axis=2) > 0).all(axis=1)


def _exact_terms(h, tex):
    """Terms of texels `tex` as fit.py builds them (starting normal = the mesh's), with y the
    exact model at the ground truth: the specular expanded at the true normal (where it is exact),
    evaluated at ab = 0, times the true maps. Weights: the visibility weights."""
    geom, gt = h["geom"], h["gt"]
    pts = ts.LightPoints.from_lights(h["lights"])
    shadow = ts.light_visibility(geom, pts, h["rc"], 1, texels=tex).fraction()
    ot, ov, ow = fit_photos.tile_observations(h["vis"], tex, np.ones(len(h["views"]), bool))
    terms = ft.build_terms(geom.position[tex], geom.normal[tex], ot, ov, h["views"], h["ls"], h["model"],
                           h["fresnel"], shadow)
    hint = geom.tangent[tex].astype(np.float64)
    ft.expand_specular(terms, h["ls"], gt["normal"][tex], hint, h["model"].lobe)
    D, S = fs.evaluate(terms, np.zeros((len(tex), 2)))
    terms.y[...] = gt["diffuse"][tex][ot][:, None, :] * D + gt["specular"][tex][ot][:, None, None] * S
    terms.w[...] = ow[:, None]
    return terms, shadow, hint


def _outer_loop(terms, ls, lobe, normal0, hint, outer, sopt, true_costs=None):
    """fit.py's tile loop: expand the specular at the starting normal, LM, re-expand at the
    current normal (ab back to 0) between outer iterations, then the linear albedo solve.
    `true_costs` (a list) receives the data cost of the exact model after each outer iteration."""
    T = len(normal0)
    ft.expand_specular(terms, ls, normal0, hint, lobe)
    state = fs.SolverState(np.zeros((T, 2)), np.full((T, 3), 0.5), np.full(T, 0.5), [])
    for oi in range(outer):
        if oi:
            ft.expand_specular(terms, ls, fs.normal_of(terms, state.ab)[0], hint, lobe)
            state.ab = np.zeros((T, 2))
        fs.solve_texels(terms, state, sopt, prior=normal0)
        if true_costs is not None:
            true_costs.append(_exact_cost(terms, ls, lobe, state, hint))
    fs.solve_albedo(terms, state, sopt)
    return state, fs.normal_of(terms, state.ab)[0]


def _exact_cost(terms, ls, lobe, state, hint):
    """Per-texel weighted data cost of the exact model at the state's normal (terms restored)."""
    saved = (terms.n_e, terms.t1, terms.t2, terms.S0, terms.SG)
    ft.expand_specular(terms, ls, fs.normal_of(terms, state.ab)[0], hint, lobe)
    T = len(state.ab)
    D, S = fs.evaluate(terms, np.zeros((T, 2)))
    m = state.albedo[terms.obs_texel][:, None, :] * D + state.rho_s[terms.obs_texel][:, None, None] * S
    per_obs = (terms.w[..., None] * (m - terms.y) ** 2).sum(axis=(1, 2))
    terms.n_e, terms.t1, terms.t2, terms.S0, terms.SG = saved
    return np.bincount(terms.obs_texel, weights=per_obs, minlength=T)


# --- 1. solver exactness ----------------------------------------------------------------------
def test_terms_of_the_ground_truth_are_the_forward_model(head):
    """The y the exactness tests fit is FaceLight's forward model: reflectance.render with the
    ground-truth maps and the same shadows gives the same radiance within the Fresnel lattice's
    and the per-bar transmission's interpolation (texels lit by every light)."""
    h = head
    rng = np.random.default_rng(1)
    cand = np.flatnonzero(h["n_views"] == 3)
    tex = np.sort(rng.choice(cand, 400, replace=False))
    tex = tex[_well_lit(h, tex)][:150]
    terms, shadow, _ = _exact_terms(h, tex)
    gt, ls = h["gt"], h["ls"]
    ref = np.zeros_like(terms.y, dtype=np.float64)
    for f in range(ls.member.shape[0]):
        on = ls.member[f]
        sub = rf.PointLights(ls.lights.position[on], ls.lights.intensity[on], ls.lights.normal[on],
                             None if ls.lights.axis is None else ls.lights.axis[on])
        for v, view in enumerate(h["views"]):
            sel = np.flatnonzero(terms.obs_view == v)
            t = terms.obs_texel[sel]
            ref[sel, f] = rf.render(h["geom"].position[tex][t], gt["normal"][tex][t], gt["diffuse"][tex][t],
                                    gt["specular"][tex][t], sub, [view], h["model"], visibility=shadow[on].T[t])[0].radiance
    rel = np.abs(terms.y - ref) / np.abs(ref).max(axis=(1, 2), keepdims=True)
    assert len(tex) >= 100
    assert np.median(rel) < 1e-3, np.median(rel)
    assert np.percentile(rel, 99) < 1e-2, np.percentile(rel, 99)


def test_specular_expansion_derivative_is_the_exact_one(head):
    """SG (the specular's derivative along t1, t2 at the expansion normal) equals the central
    difference of exact expansions at n +- eps t_k (not just the linear model's own slope)."""
    rng = np.random.default_rng(3)
    tex = np.sort(rng.choice(np.flatnonzero(head["n_views"] >= 2), 200, replace=False))
    terms, _, hint = _exact_terms(head, tex)
    lobe = head["model"].lobe
    n = head["gt"]["normal"][tex]
    ft.expand_specular(terms, head["ls"], n, hint, lobe)
    SG, t1, t2 = terms.SG.copy(), terms.t1.copy(), terms.t2.copy()
    eps = 1e-3
    for k, tk in enumerate((t1, t2)):
        ft.expand_specular(terms, head["ls"], unit(n + eps * tk), hint, lobe)
        up = terms.S0.copy()
        ft.expand_specular(terms, head["ls"], unit(n - eps * tk), hint, lobe)
        fd = (up - terms.S0) / (2 * eps)
        scale = np.abs(SG[..., k]).max()
        assert scale > 0
        assert np.abs(fd - SG[..., k]).max() < 2e-3 * scale


def test_solver_recovers_exact_maps_from_the_mesh_normal(head):
    """Photos made by the fit's own model (Terms at the ground truth) -> albedo RMSE <= 1e-3 and
    normals <= 0.2 degrees, starting from the mesh normal and albedo 0.5, with fit.py's outer
    loop (FitOptions' iteration counts) and the regularizers off. The linear specular needs the
    re-expansions: one outer iteration alone does not reach the answer."""
    h = head
    rng = np.random.default_rng(0)
    cand = np.flatnonzero(h["n_views"] == 3)
    tex = np.sort(rng.choice(cand, 900, replace=False))
    tex = tex[_well_lit(h, tex)][:300]
    assert len(tex) == 300
    terms, _, hint = _exact_terms(h, tex)
    gt = h["gt"]
    d = fit.FitOptions()
    sopt = fs.SolverOptions(iterations=d.iterations, normal_prior=0.0)
    tilt = _angle_deg(h["geom"].normal[tex], gt["normal"][tex])
    assert np.percentile(tilt, 90) > 3.0  # the start is really off

    state, n = _outer_loop(terms, h["ls"], h["model"].lobe, h["geom"].normal[tex], hint, d.outer_iterations, sopt)
    err = _angle_deg(n, gt["normal"][tex])
    alb_rmse = float(np.sqrt(np.mean((state.albedo - gt["diffuse"][tex]) ** 2)))
    spec_rmse = float(np.sqrt(np.mean((state.rho_s - gt["specular"][tex]) ** 2)))
    print(f"exact terms, {len(tex)} texels: normal RMS {np.sqrt(np.mean(err ** 2)):.2e} deg, median "
          f"{np.median(err):.2e}, max {err.max():.3f}; albedo RMSE {alb_rmse:.2e}; rho_s RMSE {spec_rmse:.2e}")
    assert alb_rmse <= 1e-3
    assert np.sqrt(np.mean(err ** 2)) <= 0.2
    assert np.median(err) <= 1e-3
    assert np.all(np.isfinite(state.rho_s))

    state1, n1 = _outer_loop(terms, h["ls"], h["model"].lobe, h["geom"].normal[tex], hint, 1, sopt)
    assert np.sqrt(np.mean(_angle_deg(n1, gt["normal"][tex]) ** 2)) > 0.2  # without re-expansion: not exact


def test_outer_loop_converges_on_every_well_lit_texel(head):
    h = head
    g = h["geom"]
    sel = (g.rows >= 158) & (g.rows <= 168) & (g.cols >= 104) & (g.cols <= 111) & (h["n_views"] >= 2)
    tex = np.flatnonzero(sel)
    tex = tex[_well_lit(h, tex)]
    assert len(tex) > 40
    terms, _, hint = _exact_terms(h, tex)
    costs = []
    _, n = _outer_loop(terms, h["ls"], h["model"].lobe, g.normal[tex], hint, 6,
                       fs.SolverOptions(iterations=fit.FitOptions().iterations, normal_prior=0.0), costs)
    err = _angle_deg(n, h["gt"]["normal"][tex])
    rises = [int(np.sum(b > a * (1 + 1e-6) + 1e-12)) for a, b in zip(costs, costs[1:])]
    print(f"max normal error {err.max():.2f} deg, texels > 0.2 deg: {int((err > 0.2).sum())}, "
          f"exact cost rises per re-expansion: {rises}")
    assert err.max() <= 0.2
    assert sum(rises) == 0


# --- 1b. end to end: run_fit on photos made by the forward model ------------------------------
SCALE = 4  # camera resolution factor of the exact capture


def _make_exact_capture(src, dst, roughness=0.45, specular=None, noise=0.0, seed=0, facing=0.6, mesh_normals=False,
                        sss_scale=None):
    """A capture whose photos are FaceLight's own model: the frontal patch of the tiny head
    (z in 0.01..0.05 m, faces turned to the cameras: cosine to them above `facing`), the
    cameras at 4x resolution, one frame per bar, and photos P (per camera and frame) solved so
    that bilinear sampling at every observed texel's projection returns the model value (least-norm
    P = B^T (B B^T)^-1 y, B the sparse bilinear-sampling matrix): the fit sees exactly y, whatever
    the pixel footprint. y: the ground-truth maps (rho_s = `specular` everywhere when given, then
    also written to gt/specular.exr) under GGX of `roughness`, plus Gaussian noise of `noise` x the
    frame's median value per sample (seeded): the fit's noise model (fit with `_known_noise`, the
    photo-noise measurement cannot read such photos). `mesh_normals`: the true normals are the
    mesh's (written to gt/normal.exr): no normal detail for the normal prior to hold back.
    `sss_scale`: the diffuse scattered as the fit models it at that profile scale (the SSS ratio
    of the unshadowed irradiance at the mesh normals, fit.sss_scale.kappa_for), at the bake R.

    Returns the bake, the observed texels, the truth, which texels the frames determine and each
    observed texel's `highlight`: its brightest specular light over its observations and frames,
    in units of the frame's median photo value (the noise's unit)."""
    from scipy import sparse
    from scipy.sparse.linalg import splu

    (dst / "geometry").mkdir(parents=True)
    shutil.copytree(src / "gt", dst / "gt")
    (dst / "mirror").mkdir()
    shutil.copy(src / "mirror/annotations.json", dst / "mirror/annotations.json")
    doc = json.loads((src / "capture.json").read_text())
    centre = np.mean([np.linalg.inv(np.array(c["world_to_camera"]))[:3, 3] for c in doc["cameras"]], axis=0)

    def frontal(m, fc):
        d = centre - fc
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return (np.sum(m.face_normals() * d, axis=1) > facing) & (fc[:, 2] > 0.01) & (fc[:, 2] < 0.05)

    _crop_mesh(src / "geometry/face.obj", dst / "geometry/face.obj", frontal)
    if specular is not None:
        write_exr(dst / "gt/specular.exr", np.full_like(read_exr(src / "gt/specular.exr"), specular))
    for c in doc["cameras"]:
        K = np.array(c["K"])
        K[:2, :2] *= SCALE
        K[:2, 2] = SCALE * (K[:2, 2] + 0.5) - 0.5
        c["K"], c["width"], c["height"] = K.tolist(), c["width"] * SCALE, c["height"] * SCALE
        mirror = read_exr(src / "mirror" / f"{c['name']}.exr")
        write_exr(dst / "mirror" / f"{c['name']}.exr", np.repeat(np.repeat(mirror, SCALE, 0), SCALE, 1))
    bars = [b["name"] for b in doc["bars"]]
    doc["frames"] = [{"name": b, "lights_on": [b], "images": {c["name"]: f"frames/{b}/{c['name']}.exr"
                                                               for c in doc["cameras"]}} for b in bars]
    doc["ground_truth"] = None
    (dst / "capture.json").write_text(json.dumps(doc))
    for f in doc["frames"]:  # placeholders, so that the capture loads
        for c in doc["cameras"]:
            write_exr(dst / f["images"][c["name"]], np.zeros((c["height"], c["width"], 3), np.float32))

    cap = load_capture(dst)
    lights = load_lights(dst / "gt/lights.json")
    mesh = load_obj(dst / "geometry/face.obj")
    rc = RayCaster(mesh)
    cams = cap.cameras
    views = [rf.View.from_camera(c) for c in cams]
    ls, model = fit_plan.plan_lights(cap, lights, _options(roughness=roughness), [f.name for f in cap.frames], [])
    fresnel = ft.FresnelGrid(mesh.vertices, views, ls, model, cells=fit.FitOptions().fresnel_cells)
    geom = ts.bake(mesh, R)
    vis = ts.visibility(geom, cams, rc)
    nv = (vis.weight() > 0).sum(axis=0)
    obs = np.flatnonzero(nv > 0)
    shadow = ts.light_visibility(geom, ts.LightPoints.from_lights(lights), rc, 1, texels=obs).fraction()
    ot, ov, _ = fit_photos.tile_observations(vis, obs, np.ones(len(cams), bool))
    if mesh_normals:
        write_exr(dst / "gt/normal.exr", geom.to_image(geom.normal.astype(np.float32)))
    gt = {"diffuse": geom.from_image(read_exr(dst / "gt/diffuse.exr")).astype(np.float64),
          "specular": geom.from_image(read_exr(dst / "gt/specular.exr")).astype(np.float64),
          "normal": unit(geom.from_image(read_exr(dst / "gt/normal.exr")).astype(np.float64))}
    terms = ft.build_terms(geom.position[obs], geom.normal[obs], ot, ov, views, ls, model, fresnel, shadow)
    ft.expand_specular(terms, ls, gt["normal"][obs], geom.tangent[obs].astype(np.float64), model.lobe)
    D, S = fs.evaluate(terms, np.zeros((obs.size, 2)))
    Dd = gt["diffuse"][obs][ot][:, None, :] * D
    if sss_scale is not None:
        E = unshadowed_irradiance(geom, ls, geom.normal, obs, len(cap.frames))
        Dd = Dd * kappa_for(geom, E, sss_scale)[obs][ot]
    Ss = gt["specular"][obs][ot][:, None, None] * S
    Y = Dd + Ss
    scale = np.array([np.median(Y[:, f].mean(axis=1)[Y[:, f].mean(axis=1) > 0]) for f in range(Y.shape[1])])
    highlight = np.zeros(obs.size)
    np.maximum.at(highlight, ot, (Ss.mean(axis=2) / scale[None, :]).max(axis=1))
    if noise > 0:
        rng = np.random.default_rng(seed)
        Y = Y + noise * scale[None, :, None] * rng.standard_normal(Y.shape)
    worst = 0.0
    for v, cam in enumerate(cams):
        sel = np.flatnonzero(ov == v)
        pix = cam.project(geom.position[obs][ot[sel]])
        H, W = cam.height, cam.width
        x, y = np.clip(pix[:, 0], 0, W - 1), np.clip(pix[:, 1], 0, H - 1)
        x0 = np.minimum(np.floor(x).astype(np.int64), W - 2)
        y0 = np.minimum(np.floor(y).astype(np.int64), H - 2)
        fx, fy = x - x0, y - y0
        cols = np.stack([y0 * W + x0, y0 * W + x0 + 1, (y0 + 1) * W + x0, (y0 + 1) * W + x0 + 1], 1).ravel()
        wts = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1).ravel()
        B = sparse.csr_matrix((wts, (np.repeat(np.arange(len(sel)), 4), cols)), shape=(len(sel), H * W))
        lu = splu((B @ B.T).tocsc())
        for f, fr in enumerate(cap.frames):
            photo = (B.T @ lu.solve(Y[sel, f])).reshape(H, W, 3).astype(np.float32)
            write_exr(dst / fr.images[cam.name], photo)
            back, _ = ts.bilinear(photo, pix)
            worst = max(worst, float(np.abs(back - Y[sel, f]).max() / np.abs(Y[sel, f]).max()))
    l, E = ls.lights.incident(geom.position[obs])
    c0 = np.einsum("tjk,tk->tj", l, geom.normal[obs])
    c1 = np.einsum("tjk,tk->tj", l, gt["normal"][obs])
    determined = (np.minimum(c0, c1) > 0.05).all(1) & (shadow.T > 0).all(1) & (nv[obs] >= 2)
    return {"dir": dst, "geom": geom, "obs": obs, "gt": gt, "determined": determined, "photo_error": worst,
            "highlight": highlight, "n_views": nv[obs]}


@pytest.fixture(scope="module")
def exact_capture(tiny_master, tmp_path_factory):
    """`_make_exact_capture` (noise-free, the tiny head's own maps) and its fit with the
    regularizers off; the roughness fixed at the photos' 0.45: this checks the per-texel solve
    (the roughness estimate has its own tests)."""
    ex = _make_exact_capture(tiny_master, tmp_path_factory.mktemp("fit") / "exact")
    dst = ex["dir"]
    res = fit.run_fit(dst, dst / "gt/lights.json",
                      _options(resolution=R, sss=False, noise_weights=False, roughness=0.45, **NO_REG), dst / "maps")
    return {**ex, "result": res, "maps": _maps(dst / "maps", ex["geom"])}


def _exact_errors(ex):
    at, obs, gt = ex["maps"]["at"], ex["obs"], ex["gt"]
    sel = ex["determined"]
    err = _angle_deg(at["normal"][obs][sel], gt["normal"][obs][sel])
    alb = at["diffuse"][obs][sel] - gt["diffuse"][obs][sel]
    spec = at["specular"][obs][sel] - gt["specular"][obs][sel]
    return err, alb, spec, at["mask"][obs][sel]


def test_run_fit_on_forward_model_photos_is_exact_almost_everywhere(exact_capture):
    """End to end (photos -> projection -> bilinear samples -> weights -> solver -> maps): on
    photos that sample to the exact model, with the regularizers off and FitOptions' iteration
    counts, the median determined texel comes back to 1e-4 deg and 99 % of them to 0.05 deg and
    1e-4 albedo, and
    every determined texel is flagged solved."""
    ex = exact_capture
    assert ex["photo_error"] < 1e-6  # the photos do sample to the model
    err, alb, spec, mask = _exact_errors(ex)
    n = int(ex["determined"].sum())
    print(f"exact capture: {n} determined texels of {ex['obs'].size}; normal error median {np.median(err):.1e} "
          f"deg, p99 {np.percentile(err, 99):.1e}, max {err.max():.2f}, RMS {np.sqrt(np.mean(err ** 2)):.3f}; "
          f"albedo RMSE {np.sqrt(np.mean(alb ** 2)):.1e}, p99 |err| {np.percentile(np.abs(alb).max(1), 99):.1e}; "
          f"rho_s median |err| {np.median(np.abs(spec)):.1e}; fit_rel_rmse {ex['result'].report['fit_rel_rmse']:.1e}")
    assert n > 1500
    assert np.all(mask == 1.0)
    assert np.median(err) <= 1e-4
    assert np.percentile(err, 99) <= 0.05
    assert np.percentile(np.abs(alb).max(axis=1), 99) <= 1e-4
    assert np.median(np.abs(spec)) <= 1e-4
    assert ex["result"].report["fit_rel_rmse"] < 0.01


@pytest.mark.slow
def test_sss_scale_search_follows_the_photos_profile_scale(tiny_master, tmp_path, monkeypatch):
    """Photos made by the fit's own model with its SSS at a profile scale of 0.5 and of 2 (1 %
    noise, the tiny head's frontal half, one of its 4 bars held out): the search scored on the
    held-out frame finds each within 15 %, with evidence (the paired test against scale 1). Both
    came out exact when this was written (docs/fit.md, "Subsurface scale")."""
    found = {}
    for true_scale in (0.5, 2.0):
        ex = _make_exact_capture(tiny_master, tmp_path / f"sss{true_scale}", noise=0.01, sss_scale=true_scale,
                                 facing=0.0)
        _known_noise(monkeypatch, 0.01)
        dst = ex["dir"]
        names = [f["name"] for f in json.loads((dst / "capture.json").read_text())["frames"]]
        res = fit.run_fit(dst, dst / "gt/lights.json", _options(resolution=R, sss=True, roughness=0.45,
                                                                sss_scale=None, holdout=names[-1:]), dst / "maps")
        doc = res.report["sss_scale"]
        print(f"sss scale {true_scale}: found {doc['value']:.3f} (best {doc['best_scale']:.3f}, z {doc['z']}); "
              f"score {doc['cost_best']:.1f} against {doc['cost_without_sss']:.1f} without; "
              f"{[(round(c['scale'], 3), round(c['cost'], 1)) for c in doc['candidates']]}, {doc['seconds']:.1f} s")
        assert doc["estimated"] and doc["scored_on"] == "held-out frames"
        assert doc["cost_best"] <= doc["cost_without_sss"]
        assert any(p["id"] in ("sss_scale_estimated", "sss_none_fits_better") for p in res.report["plan"])
        assert doc["taken"] and doc["z"] < -2.0
        found[true_scale] = doc["value"]
    for true_scale, value in found.items():
        assert abs(np.log(value / true_scale)) <= np.log(1.15)


def test_run_fit_on_forward_model_photos_meets_the_exactness_bounds(exact_capture):
    err, alb, _, _ = _exact_errors(exact_capture)
    assert np.sqrt(np.mean(alb ** 2)) <= 1e-3
    assert np.sqrt(np.mean(err ** 2)) <= 0.2


# --- 2. stiff cases: terms level ----------------------------------------------------------------
def _plane_problem(light_dirs, view_dirs, ior=1.4, axes=None, T=12, seed=0, distance=1.0):
    """T texels near the origin on the plane z = 0 (mesh normal +z, true normals tilted by
    up to 3 deg), one point light per frame at `light_dirs` and cameras at `view_dirs` (unit,
    from the origin), polarized lights along `axes` (or unpolarized), y = the exact model."""
    rng = np.random.default_rng(seed)
    P = np.c_[rng.uniform(-0.01, 0.01, (T, 2)), np.zeros(T)]
    n0 = np.tile([0.0, 0.0, 1.0], (T, 1))
    tilt = np.radians(rng.uniform(0, 3, T))
    az = rng.uniform(0, 2 * np.pi, T)
    n_gt = np.c_[np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)]
    Ld = np.asarray(light_dirs, np.float64)
    pos = distance * Ld
    lights = rf.PointLights(pos, np.full((len(pos), 3), 1.0), -Ld,
                            None if axes is None else np.asarray(axes, np.float64))
    J = len(pos)
    ls = ft.LightSet("points", lights, np.eye(J, dtype=bool), np.arange(J), pos.copy(),
                     None if axes is None else np.asarray(axes, np.float64), pos.copy(), [f"f{j}" for j in range(J)])
    views = [rf.View(distance * np.asarray(v, np.float64)) for v in view_dirs]
    model = rf.Model(lobe=rf.make_lobe("ggx", 0.45), ior=ior, polarization="mueller" if axes is not None else "none")
    fresnel = ft.FresnelGrid(np.r_[P, P + [0, 0, 1e-3]], views, ls, model, cells=2)
    ot = np.repeat(np.arange(T), len(views))
    ov = np.tile(np.arange(len(views)), T)
    terms = ft.build_terms(P, n0, ot, ov, views, ls, model, fresnel)
    hint = np.tile([1.0, 0.0, 0.0], (T, 1))
    ft.expand_specular(terms, ls, n_gt, hint, model.lobe)
    D, S = fs.evaluate(terms, np.zeros((T, 2)))
    albedo = rng.uniform(0.2, 0.8, (T, 3))
    rho_s = rng.uniform(0.3, 1.5, T)
    terms.y[...] = albedo[ot][:, None, :] * D + rho_s[ot][:, None, None] * S
    terms.w[...] = 1.0
    return terms, ls, model, n0, hint, {"albedo": albedo, "rho_s": rho_s, "normal": n_gt}


def _dir(polar_deg, azimuth_deg):
    p, a = np.radians(polar_deg), np.radians(azimuth_deg)
    return [np.sin(p) * np.cos(a), np.sin(p) * np.sin(a), np.cos(p)]


def _solve_plane(terms, ls, model, n0, hint, prior=0.01):
    sopt = fs.SolverOptions(iterations=8, normal_prior=prior)
    costs = []
    state, n = _outer_loop(terms, ls, model.lobe, n0, hint, 3, sopt, costs)
    return state, n, costs


def _assert_sane(state, n, sopt=fs.SolverOptions()):
    for name, a in (("albedo", state.albedo), ("rho_s", state.rho_s), ("ab", state.ab), ("normal", n)):
        assert np.all(np.isfinite(a)), f"{name} has NaN/inf"
    assert np.all((state.albedo >= 0) & (state.albedo <= sopt.albedo_max))
    assert np.all((state.rho_s >= 0) & (state.rho_s <= sopt.specular_max))
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-9)


def test_grazing_views_and_lights_near_the_horizon_stay_finite():
    """Views at 76-89.9 deg and lights 85-89.95 deg from the normal (and one exactly on the
    horizon): finite, bounded, and the albedo still comes back where the data determine it."""
    lights = [_dir(85, 0), _dir(88, 120), _dir(89.95, 240), _dir(90, 60), _dir(70, 300)]
    views = [_dir(76, 180), _dir(85, 30), _dir(89.9, 270)]
    terms, ls, model, n0, hint, gt = _plane_problem(lights, views)
    assert np.all(np.isfinite(terms.M)) and np.all(np.isfinite(terms.S0)) and np.all(np.isfinite(terms.SG))
    state, n, costs = _solve_plane(terms, ls, model, n0, hint)
    _assert_sane(state, n)
    assert np.all(np.isfinite(costs[-1]))
    assert np.max(_angle_deg(n, n0)) < 30.0
    # the diffuse ratios between colours are fixed by the data whatever the normal
    ratio = state.albedo / state.albedo[:, :1]
    np.testing.assert_allclose(ratio, gt["albedo"] / gt["albedo"][:, :1], rtol=0.05)


@pytest.mark.parametrize("ior", [1.4, 1.0001, 1.0])
def test_brewster_geometry_and_eta_to_one_stay_finite(ior):
    """The light p-polarized and mirrored into the view about the normal at Brewster's angle
    (atan 1.4 = 54.46 deg): the specular gain of that frame vanishes; with eta -> 1 it vanishes for
    every frame (rho_s undetermined). The solver stays finite and bounded, rho_s stays where it
    was when nothing determines it, and the albedo is recovered from the diffuse."""
    tb = np.degrees(np.arctan(1.4))
    l0 = np.array(_dir(tb, 0))
    v0 = np.array(_dir(tb, 180))
    p_axis = np.cross(l0, [0.0, 1.0, 0.0])  # in the plane of incidence (x-z), perpendicular to l
    lights = [l0, _dir(30, 90), _dir(45, 200), _dir(20, 300)]
    axes = [p_axis, [1.0, 0, 0], [0, 1.0, 0], [1.0, 0, 0]]
    views = [v0, _dir(30, 150), _dir(10, 0)]
    terms, ls, model, n0, hint, gt = _plane_problem(lights, views, ior=ior, axes=axes)
    g = terms.spec_gain.reshape(-1, len(views), ls.n_lights)
    if ior == 1.4:  # Brewster: no specular from light 0 into view 0
        assert np.all(g[:, 0, 0] < 1e-3 * float(g.max()))
    else:
        assert float(g.max()) < 1e-7
    state, n, costs = _solve_plane(terms, ls, model, n0, hint)
    _assert_sane(state, n)
    np.testing.assert_allclose(state.albedo, gt["albedo"], atol=0.02)
    if ior == 1.4:
        np.testing.assert_allclose(state.rho_s, gt["rho_s"], rtol=0.05)  # the other frames determine it


def test_undetermined_specular_stays_at_its_start():
    tb = np.degrees(np.arctan(1.4))
    l0 = np.array(_dir(tb, 0))
    lights = [l0, _dir(30, 90), _dir(45, 200), _dir(20, 300)]
    axes = [np.cross(l0, [0.0, 1.0, 0.0]), [1.0, 0, 0], [0, 1.0, 0], [1.0, 0, 0]]
    views = [_dir(tb, 180), _dir(30, 150), _dir(10, 0)]
    terms, ls, model, n0, hint, gt = _plane_problem(lights, views, ior=1.0001, axes=axes)
    state, n, _ = _solve_plane(terms, ls, model, n0, hint)
    np.testing.assert_allclose(state.rho_s, 0.5, atol=0.1)


def test_rho_s_prior_enters_the_lm_and_the_linear_solve():
    """Texels without specular information (every specular term zero) take the prior's mean in
    both the LM and the bounded linear solve; texels whose rho_s the data fix keep the data's
    value; without the prior the unobserved ones stay where they started."""
    lights = [_dir(30, 90), _dir(45, 200), _dir(20, 300), _dir(35, 0)]
    views = [_dir(30, 270), _dir(30, 20), _dir(10, 150)]
    terms, ls, model, n0, hint, gt = _plane_problem(lights, views, T=8)
    T, half = len(n0), len(n0) // 2
    dark = terms.obs_texel < half
    terms.S0[dark] = 0.0
    terms.SG[dark] = 0.0
    D, S = fs.evaluate(terms, np.zeros((T, 2)))
    terms.y[...] = gt["albedo"][terms.obs_texel][:, None, :] * D + gt["rho_s"][terms.obs_texel][:, None, None] * S
    terms.w[...] = 1e6  # a chi^2 of strong data
    for mean in (None, 0.9):
        sopt = fs.SolverOptions(iterations=8, normal_prior=0.01, specular_prior_mean=mean,
                                specular_prior_weight=0.0 if mean is None else 1.0 / 0.3 ** 2)
        st = fs.SolverState(np.zeros((T, 2)), np.full((T, 3), 0.5), np.full(T, 0.5), [])
        fs.solve_texels(terms, st, sopt, prior=n0)
        lm = st.rho_s.copy()
        fs.solve_albedo(terms, st, sopt)
        assert np.all(st.specular_information[:half] == 0.0) and np.all(st.specular_information[half:] > 1e3)
        want = 0.5 if mean is None else mean
        np.testing.assert_allclose(lm[:half], want, atol=1e-3)
        np.testing.assert_allclose(st.rho_s[:half], want, atol=1e-6)
        np.testing.assert_allclose(st.rho_s[half:], gt["rho_s"][half:], rtol=1e-3)


# --- 2b. stiff cases through run_fit (the strip) ----------------------------------------------
def _fit_copy(strip_master, tmp_path, edit=None, **kw):
    work = tmp_path / "cap"
    shutil.copytree(strip_master, work)
    if edit is not None:
        edit(work)
    res = fit.run_fit(work, work / "gt/lights.json", _fast(**kw), work / "maps")
    _assert_finite_maps(work / "maps")
    for v in res.report["views"].values():
        assert v["fit_rel_rmse"] is None or np.isfinite(v["fit_rel_rmse"])
    return work, res


def _assert_map_ranges(folder: Path, geom, albedo_max=1.0, specular_max=4.0):
    m = _maps(folder, geom)["at"]
    assert np.all((m["diffuse"] >= 0) & (m["diffuse"] <= albedo_max))
    assert np.all((m["specular"] >= 0) & (m["specular"] <= specular_max))
    solved = m["mask"] == 1.0
    np.testing.assert_allclose(np.linalg.norm(m["normal"][solved], axis=1), 1.0, atol=1e-5)
    return m


@pytest.fixture(scope="module")
def grazing_fit(strip_master, tmp_path_factory):
    """The strip fitted with max_view_angle_deg = 89, warnings recorded."""
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        work, res = _fit_copy(strip_master, tmp_path_factory.mktemp("fit"), max_view_angle_deg=89.0)
    return work, res, [str(w.message) for w in caught]


def test_fit_with_grazing_views_up_to_89_degrees_is_finite(grazing_fit, strip_fit):
    """max_view_angle_deg = 89: observations from 75 to 89 deg (the strip's flanks) enter the fit;
    the maps stay finite and in range and most texels are still solved."""
    vis = strip_fit["vis"]
    cosv = vis.cos_view.astype(np.float64)
    seen = vis.visible() & (cosv > 0)
    assert int((seen & (cosv < np.cos(np.radians(80)))).sum()) > 100  # there are such observations
    work, res, _ = grazing_fit
    _assert_map_ranges(work / "maps", strip_fit["geom"])
    assert res.report["level_stats"][-1]["observations"] > strip_fit["result"].report["level_stats"][-1]["observations"]
    assert res.report["solved_texels"] >= 0.9 * strip_fit["result"].report["solved_texels"]
    assert np.isfinite(res.report["fit_rel_rmse"])


def test_grazing_fit_final_albedo_solve_is_not_singular(grazing_fit):
    _, _, messages = grazing_fit
    assert not [m for m in messages if "singular" in m.lower()], messages


def test_fit_with_ior_near_one_is_finite(strip_master, strip_fit, tmp_path):
    """FitOptions.ior = 1.0001 (no specular reflection at all): finite maps in range, the same
    texels solved, the albedo within a few percent of the ordinary fit's (specular ~3 % of the
    light)."""
    work, res = _fit_copy(strip_master, tmp_path, ior=1.0001)
    m = _assert_map_ranges(work / "maps", strip_fit["geom"])
    ref = _maps(strip_fit["dir"] / "maps", strip_fit["geom"])["at"]
    both = (m["mask"] == 1) & (ref["mask"] == 1)
    assert both.sum() >= 0.95 * (ref["mask"] == 1).sum()
    rel = np.abs(m["diffuse"][both] - ref["diffuse"][both]) / np.maximum(ref["diffuse"][both], 1e-3)
    assert np.median(rel) < 0.1


def test_texels_seen_by_one_view_are_regularized_and_flagged(strip_fit):
    """min_views = 2 (default): a texel seen by one camera only is written with mask 0 and keeps
    the prior normal (the mesh's, at the coarsest level)."""
    geom, vis = strip_fit["geom"], strip_fit["vis"]
    nv = (vis.weight() > 0).sum(axis=0)
    one = nv == 1
    assert one.sum() > 100
    m = _maps(strip_fit["dir"] / "maps", geom)["at"]
    assert np.all(m["mask"][one] == 0.0)
    assert np.all(np.isfinite(m["diffuse"][one])) and np.all(np.isfinite(m["specular"][one]))
    assert np.max(_angle_deg(m["normal"][one], geom.normal[one])) < 1.0
    assert np.mean(m["mask"][nv >= 2] == 1.0) > 0.7  # the others are mostly solved (the rest: unlit in pair12)


def test_unlit_texels_are_flagged_and_finite(strip_fit):
    """Texels seen by two or more views that no light of the fitted frame (pair12) reaches
    (below their horizon, behind the bar, or in shadow): mask 0, finite albedo in range."""
    geom, cap = strip_fit["geom"], strip_fit["capture"]
    lights = load_lights(strip_fit["dir"] / "gt/lights.json")
    rc = RayCaster(strip_fit["mesh"])
    nv = (strip_fit["vis"].weight() > 0).sum(axis=0)
    names = [b.name for b in lights.bars]
    on = set(cap.frame("pair12").bars_on(cap.bars))
    keep = [b.name in on for b in lights.bars for _ in b.positions]
    pts = ts.LightPoints.from_lights(lights, [n for n in names if n in on])
    frac = ts.light_visibility(geom, pts, rc, 1).fraction()  # (P_on, N)
    l, E = rf.PointLights.from_lights(lights, [n for n in names if n in on]).incident(geom.position)
    lit = (frac.T > 0) & (np.einsum("tjk,tk->tj", l, geom.normal) > 0) & (E.max(axis=2) > 0)
    unlit = ~lit.any(axis=1) & (nv >= 2)
    assert len(keep) == len(lights.bars) * len(lights.bars[0].positions)
    assert unlit.sum() > 100
    m = _maps(strip_fit["dir"] / "maps", geom)["at"]
    assert np.all(m["mask"][unlit] == 0.0)
    assert np.all(np.isfinite(m["diffuse"][unlit]))
    assert np.all((m["diffuse"][unlit] >= 0) & (m["diffuse"][unlit] <= 1))


def test_nan_pixels_are_ignored(strip_master, strip_fit, tmp_path):
    """A block of NaN pixels in one photo (cam00, pair12): the maps are finite, and the texels whose
    cam00 sample touched the block (still seen by the other views) get about the albedo of the
    clean fit, not the darker one a zero sample would give."""
    cam = strip_fit["capture"].camera("cam00") if hasattr(strip_fit["capture"], "camera") else \
        [c for c in strip_fit["capture"].cameras if c.name == "cam00"][0]
    rel = strip_fit["capture"].frame("pair12").images["cam00"]
    geom, vis = strip_fit["geom"], strip_fit["vis"]
    v = [c.name for c in strip_fit["capture"].cameras].index("cam00")
    seen = vis.weight(v) > 0
    pix = cam.project(geom.position[seen])
    x0, x1 = np.percentile(pix[:, 0], [30, 60]).astype(int)
    y0, y1 = np.percentile(pix[:, 1], [30, 60]).astype(int)

    def poke(work):
        img = read_exr(work / rel)
        img[y0:y1, x0:x1] = np.nan
        write_exr(work / rel, img, allow_nonfinite=True)

    work, res = _fit_copy(strip_master, tmp_path, edit=poke)
    assert np.isnan(read_exr(work / rel, allow_nonfinite=True)).sum() > 0
    hit = np.zeros(geom.n_texels, bool)
    inside = (pix[:, 0] > x0 - 1) & (pix[:, 0] < x1) & (pix[:, 1] > y0 - 1) & (pix[:, 1] < y1)
    hit[np.flatnonzero(seen)[inside]] = True
    m = _maps(work / "maps", geom)["at"]
    ref = _maps(strip_fit["dir"] / "maps", geom)["at"]
    both = hit & (m["mask"] == 1) & (ref["mask"] == 1)
    assert both.sum() > 50
    d = np.abs(m["diffuse"][both] - ref["diffuse"][both]).mean(axis=1) / ref["diffuse"][both].mean(axis=1)
    print(f"NaN block: {int(hit.sum())} texels, {int(both.sum())} solved in both; albedo change median "
          f"{np.median(d):.3f}, p90 {np.percentile(d, 90):.3f}")
    assert np.median(d) < 0.05
    assert np.isfinite(res.report["fit_rel_rmse"])


def test_extreme_hdr_photo_gives_finite_maps(strip_master, strip_fit, tmp_path):
    """One photo (cam01, pair12) remapped so its pixels span 1e-6 .. 1e4 (log scale): finite
    maps in range."""
    rel = strip_fit["capture"].frame("pair12").images["cam01"]

    def stretch(work):
        img = read_exr(work / rel).astype(np.float64)
        pos = img > 0
        lg = np.log10(img[pos])
        out = np.zeros_like(img)
        out[pos] = 10.0 ** (-6.0 + 10.0 * (lg - lg.min()) / (lg.max() - lg.min()))
        write_exr(work / rel, out.astype(np.float32))

    work, res = _fit_copy(strip_master, tmp_path, edit=stretch)
    img = read_exr(work / rel)
    assert img[img > 0].min() <= 1.01e-6 and img.max() >= 0.99e4
    _assert_map_ranges(work / "maps", strip_fit["geom"])
    assert np.isfinite(res.report["fit_rel_rmse"])


# --- 3. outputs -------------------------------------------------------------------------------
def test_outputs_maps_and_fit_json(strip_fit):
    folder, geom = strip_fit["dir"] / "maps", strip_fit["geom"]
    for name in fit.MAP_FILES + ("fit.json",):
        assert (folder / name).is_file(), name
    m = _maps(folder, geom)
    assert m["diffuse"].shape == (R, R, 3)
    assert m["specular"].shape == (R, R)
    assert m["normal"].shape == (R, R, 3) and m["normal_tangent"].shape == (R, R, 3)
    assert m["mask"].shape == (R, R)
    assert set(np.unique(m["mask"])) <= {0.0, 1.0}
    assert np.all(m["mask"][geom.mask_image() == 0] == 0.0)  # mask = 1 only on baked texels
    solved = m["at"]["mask"] == 1.0
    assert solved.sum() > 1000
    np.testing.assert_allclose(np.linalg.norm(m["at"]["normal"][solved], axis=1), 1.0, atol=1e-5)
    # normal_tangent decodes to normal.exr through the bake's tangent frame
    t = 2.0 * m["at"]["normal_tangent"] - 1.0
    T, B, N = geom.tangent.astype(np.float64), geom.bitangent(), geom.normal
    world = t[:, :1] * T + t[:, 1:2] * B + t[:, 2:] * N
    err = np.abs(world[solved] - m["at"]["normal"][solved]).max()
    assert err < 1e-3, err
    # off the chart (neither texel nor gutter): the flat (0.5, 0.5, 1)
    covered = geom.to_image(np.ones(geom.n_texels, np.float32), fill=0.0) > 0
    assert (~covered).sum() > 1000
    np.testing.assert_array_equal(m["normal_tangent"][~covered], np.tile([0.5, 0.5, 1.0], ((~covered).sum(), 1)))
    doc = json.loads((folder / "fit.json").read_text())
    for key in ("model", "plan", "stages", "iterations", "views", "peak_memory_bytes"):
        assert key in doc, key
    assert doc["model"] == "polarized"
    assert doc["plan"] and all("decision" in p for p in doc["plan"])
    # every entry has a stable id from the one table, and says it in that table's words
    assert all(p["id"] in set(Decision) for p in doc["plan"])
    assert len({p["id"] for p in doc["plan"]}) == len(doc["plan"])
    assert doc["stages"] and all(isinstance(s["seconds"], (int, float)) and s["seconds"] >= 0 for s in doc["stages"])
    assert doc["iterations"] and all(isinstance(it["seconds"], (int, float)) and it["seconds"] >= 0
                                     for it in doc["iterations"])
    assert set(doc["views"]) == {c.name for c in strip_fit["capture"].cameras}
    assert doc["peak_memory_bytes"] > 50 << 20


def test_cancel_keeps_the_previous_maps(strip_master, strip_fit, tmp_path):
    work = tmp_path / "cap"
    shutil.copytree(strip_master, work)
    shutil.copytree(strip_fit["dir"] / "maps", work / "maps")
    before = _digest(work / "maps")
    calls = []

    def progress(f, msg):
        calls.append(msg)

    with pytest.raises(fit.FitCancelled) as err:
        fit.run_fit(work, work / "gt/lights.json", _fast(), work / "maps", progress=progress,
                    cancel=lambda: len(calls) > 0)
    assert isinstance(err.value, FaceLightError) and "\n" not in str(err.value)
    assert calls
    assert _digest(work / "maps") == before


@pytest.fixture(scope="module")
def bad_inputs(tiny_master, tmp_path_factory):
    work = tmp_path_factory.mktemp("fit") / "bad"
    shutil.copytree(tiny_master, work)
    doc = json.loads((work / "gt/lights.json").read_text())
    doc["envmap"] = None
    (work / "noenv.json").write_text(json.dumps(doc))
    lights = str(work / "gt/lights.json")
    return work, {  # name -> (run_fit kwargs, CLI args, a word the message must hold)
        "missing lights.json": (dict(options=_fast()), [], "lights"),
        "unknown holdout": (dict(lights_path=lights, options=_fast(holdout=["nope"])),
                            ["--lights", lights, "--holdout", "nope"], "nope"),
        "indirect rays 0": (dict(lights_path=lights, options=_fast(model="full", indirect_rays=0)),
                            ["--lights", lights, "--model", "full", "--indirect-rays", "0"], "indirect_rays"),
        "indirect threshold 0": (dict(lights_path=lights, options=_fast(model="full", indirect_threshold=0.0)),
                                 ["--lights", lights, "--model", "full", "--indirect-threshold", "0"],
                                 "indirect_threshold"),
        "sss scale negative": (dict(lights_path=lights, options=_fast(sss_scale=-1.0)),
                               ["--lights", lights, "--sss-scale", "-1"], "sss_scale"),
        "resolution 100": (dict(lights_path=lights, options=_fast(resolution=100)),
                           ["--lights", lights, "--resolution", "100"], "100"),
        "baseline without envmap": (dict(lights_path=str(work / "noenv.json"), options=_fast(model="baseline")),
                                    ["--lights", str(work / "noenv.json"), "--model", "baseline"], "env"),
        "negative normal prior": (dict(lights_path=lights, options=_fast(normal_prior_deg=-1.0)),
                                  ["--lights", lights, "--normal-prior-deg", "-1"], "normal_prior_deg"),
        "roughness above 1": (dict(lights_path=lights, options=_fast(roughness=1.5)),
                              ["--lights", lights, "--roughness", "1.5"], "roughness"),
        "roughness not a number": (dict(lights_path=lights, options=_fast(roughness="rough")),
                                   ["--lights", lights, "--roughness", "rough"], "roughness"),
        "negative specular prior": (dict(lights_path=lights, options=_fast(specular_prior_sigma=-0.1)),
                                    ["--lights", lights, "--specular-prior-sigma", "-0.1"], "specular_prior_sigma"),
    }


CASES = ["missing lights.json", "unknown holdout", "indirect rays 0", "indirect threshold 0", "sss scale negative",
         "resolution 100", "baseline without envmap",
         "negative normal prior", "roughness above 1", "roughness not a number", "negative specular prior"]


@pytest.mark.parametrize("case", CASES)
def test_bad_input_gives_one_clear_line(bad_inputs, case):
    work, cases = bad_inputs
    kw, _, word = cases[case]
    with pytest.raises(FaceLightError) as err:
        fit.run_fit(work, out_dir=work / "maps", **kw)
    msg = str(err.value)
    assert "\n" not in msg and word in msg, msg
    assert not (work / "maps").exists()


@pytest.mark.parametrize("case", CASES)
def test_cli_bad_input_exits_1_with_one_line(bad_inputs, case):
    work, cases = bad_inputs
    _, args, word = cases[case]
    proc = subprocess.run([sys.executable, "-m", "facelight_addon", "fit", str(work), "--resolution", "256",
                           "--no-sss", "--out", str(work / "maps")] + args,
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("facelight: error:")]
    assert len(lines) == 1 and word in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines()[-1] == lines[0]
    assert not (work / "maps").exists()


def test_cli_progress_json_names_every_step_by_stage(strip_master, tmp_path):
    """`--progress json`: each stderr line is one JSON object whose stage is a Stage id (or null),
    with the figures a reader needs: the bake and every tile of the level, the solver's iterations."""
    work = tmp_path / "strip"
    shutil.copytree(strip_master, work)
    proc = subprocess.run([sys.executable, "-m", "facelight_addon", "--progress", "json", "fit", str(work),
                           "--lights", str(work / "gt/lights.json"), "--resolution", "256", "--no-sss",
                           "--frames", "pair12", "--roughness", "0.45", "--out", str(work / "maps")],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert lines and all(ln.startswith("facelight-progress {") for ln in lines), lines[:3]
    docs = [json.loads(ln.split(" ", 1)[1]) for ln in lines]
    assert {d["stage"] for d in docs} - {None} <= set(Stage)
    assert [d["level"] for d in docs if d["stage"] == Stage.BAKE_VISIBILITY] == [256]
    tiles = [d for d in docs if d["stage"] == Stage.TERMS]
    assert tiles and [d["tile"] for d in tiles] == list(range(1, tiles[0]["tiles"] + 1))
    assert any(d["stage"] == Stage.SOLVE and d["iteration"] >= 1 for d in docs)


def test_cell_error_averages_independent_noise_and_keeps_a_smooth_bias():
    """The lighting-scale re-render error: independent per-observation noise shrinks by ~sqrt(64)
    when residuals are summed over a cell of 8 x 8 texels; a smooth 10 % bias stays 10 %."""
    R = 256
    rows, cols = np.divmod(np.arange(R * R), R)
    geom = type("G", (), {"resolution": R, "rows": rows, "cols": cols})()
    T = R * R
    n = np.tile([0.0, 0.0, 1.0], (T, 1))
    t1, t2 = np.tile([1.0, 0, 0], (T, 1)), np.tile([0, 1.0, 0], (T, 1))
    truth = np.full((T, 1, 3), 0.5, np.float32)
    rng = np.random.default_rng(0)

    def errors(y):
        terms = ft.Terms(np.arange(T), np.zeros(T, np.int64), np.arange(T + 1), np.tile([0, 0, 1.0], (T, 1)),
                         np.zeros((T, 1, 3, 3), np.float32), y.astype(np.float32), np.ones((T, 1), np.float32),
                         None, None, None, None, n, t1, t2, truth.copy(), np.zeros((T, 1, 3, 2), np.float32))
        state = fs.SolverState(np.zeros((T, 2)), np.zeros((T, 3)), np.ones(T))
        sums = {k: np.zeros((1, 1)) for k in ("view_err", "view_ref", "view_n")}
        sums["cell_r"] = np.zeros((1, 1, 3, fit.ERROR_CELLS ** 2))
        sums["cell_y"] = np.zeros((1, 1, 3, fit.ERROR_CELLS ** 2))
        fit_report.accumulate_errors(terms, state, np.ones((T, 1), bool), sums, fit_report.error_cell(geom, np.arange(T)))
        texel = np.sqrt(sums["view_err"].sum() / sums["view_ref"].sum())
        cell = np.sqrt((sums["cell_r"] ** 2).sum() / (sums["cell_y"] ** 2).sum())
        return texel, cell

    texel, cell = errors(truth * (1 + 0.2 * rng.standard_normal(truth.shape)))
    assert 0.18 < texel < 0.22 and cell < 0.2 / 8 * 1.3
    texel, cell = errors(truth * 1.1)
    assert abs(texel - 0.1 / 1.1) < 1e-3 and abs(cell - 0.1 / 1.1) < 1e-3


@pytest.mark.parametrize("sigma", [0.02, 0.15])
def test_photo_noise_recovers_the_relative_noise_of_a_smooth_image(sigma):
    """A smooth image times (1 + sigma N(0, 1)) per pixel: the estimate on every other band of
    rows is the every-row estimate to 3 %, and near sigma (0.85 sigma: x - median3x3 is
    not the noise itself; the fit uses the estimate as a relative weight)."""
    rng = np.random.default_rng(1)
    H, W = 512, 384
    y, x = np.mgrid[0:H, 0:W] / 400.0
    base = 0.2 + np.exp(-((x - 0.5) ** 2 + (y - 0.6) ** 2) / 0.1)
    img = (base * (1.0 + sigma * rng.standard_normal((H, W))))[..., None].repeat(3, axis=2).astype(np.float32)
    banded = fit.photo_noise(img)
    every_row = fit.photo_noise(img, band=H)  # one band: every row
    assert abs(banded / every_row - 1.0) < 0.03
    assert 0.8 * sigma < banded < 0.9 * sigma
    img[::7, ::5] = np.nan  # NaN pixels are ignored, not propagated
    assert np.isfinite(fit.photo_noise(img))


class _PixelCamera:
    """A camera whose projection of (x, y, z) is the pixel (x, y) (the sampler's own test)."""

    def __init__(self, name, width, height):
        self.name, self.width, self.height = name, width, height

    def project(self, p):
        return np.asarray(p, np.float64)[:, :2]


def test_tile_sampler_matches_bilinear_per_frame_with_nan_and_missing_photos():
    """fit_photos.sample_photos (every frame of a view in one pass over the camera's photo stack) gives
    ts.bilinear's values and validity frame by frame, NaN pixels and a missing photo included."""
    rng = np.random.default_rng(3)
    cams = [_PixelCamera("a", 40, 30), _PixelCamera("b", 33, 21)]
    F = 4
    photos = fit_photos.Photos(None, [None] * F, 1 << 30)
    images = {}
    for cam in cams:
        st = rng.random((cam.height, cam.width, F, 3)).astype(np.float32) * 10
        st[rng.random((cam.height, cam.width)) < 0.05, 1] = np.nan
        have = np.array([True, True, cam.name == "a", True])
        st[:, :, ~have] = np.nan
        images[cam.name] = (st, have)
        flat = st.reshape(-1, F, 3).copy()
        finite = np.isfinite(flat).all(axis=2)
        flat[~finite] = 0.0
        photos.cache[cam.name] = (flat, finite, have)
    n = 500
    ov = np.sort(rng.integers(0, 2, n))
    pos = np.zeros((n, 3))
    for v, cam in enumerate(cams):
        sel = ov == v
        pos[sel, 0] = rng.uniform(-2, cam.width + 1, sel.sum())  # outside the frame: clamped
        pos[sel, 1] = rng.uniform(-2, cam.height + 1, sel.sum())
    pos[:5, :2] = np.floor(pos[:5, :2])  # on pixel centres: zero-weight taps
    y, valid = fit_photos.sample_photos(photos, cams, pos, np.arange(n), ov)
    for v, cam in enumerate(cams):
        sel = ov == v
        st, have = images[cam.name]
        for f in range(F):
            ref, good = ts.bilinear(st[:, :, f], pos[sel, :2])
            assert np.array_equal(valid[sel, f], good & have[f])
            ok = valid[sel, f]
            np.testing.assert_allclose(y[sel, f][ok], ref[ok], rtol=2e-6, atol=1e-6)
    assert valid.any() and not valid.all()


def test_overlapped_tiles_give_the_same_maps_as_one_after_the_other(strip_master, tmp_path):
    """The next tile's terms are made in a worker thread while a tile is solved: the same numbers
    as making them in turn (the solve of a tile still sees the earlier tiles' values)."""
    work = tmp_path / "strip"
    shutil.copytree(strip_master, work)
    maps = {}
    for overlap in (True, False):
        res = fit.run_fit(work, work / "gt/lights.json", _fast(tile_texels=1000, overlap_tiles=overlap),
                          tmp_path / f"maps_{overlap}")
        tiles = Decision.TILES_OVERLAPPED if overlap else Decision.TILES_IN_TURN
        assert [d["id"] for d in res.report["plan"] if d["id"].startswith("tiles_")] == [tiles]
        maps[overlap] = {n: read_exr(tmp_path / f"maps_{overlap}" / f"{n}.exr") for n in ("diffuse", "specular", "normal")}
    for n in maps[True]:
        assert np.array_equal(maps[True][n], maps[False][n]), n


def test_finer_level_shadow_rays_only_near_the_coarser_shadows_give_the_same_shadows(tiny_master):
    """Shadow rays at 512^2 only where the 256^2 level's 4 x 4 neighbourhood was not surely lit:
    the lit counts equal those of casting every ray, for a fraction of the rays."""
    cap = load_capture(tiny_master)
    mesh = load_obj(cap.path(cap.mesh))
    rc = RayCaster(mesh)
    pts = ts.LightPoints.from_lights(load_lights(tiny_master / "gt/lights.json"))
    coarse, fine = ts.bake(mesh, 256), ts.bake(mesh, 512)
    lv_c = ts.light_visibility(coarse, pts, rc, 1)
    assert lv_c.stats["occluded_rays"] > 100  # the head shadows itself: there is something to find
    lit = fit_texel_maps.SurelyLit(coarse, len(pts))
    lit.record(np.arange(coarse.n_texels), lv_c.lit == 1)
    full = ts.light_visibility(fine, pts, rc, 1)
    trace = lit.trace(fine, np.arange(fine.n_texels))
    quick = ts.light_visibility(fine, pts, rc, 1, trace=trace)
    assert quick.stats["rays"] < 0.5 * full.stats["rays"]
    assert quick.stats["rays"] + quick.stats["assumed_lit"] == full.stats["rays"]
    assert np.array_equal(quick.lit, full.lit)
    # a texel without a coarser neighbourhood (here: the coarser level knows nothing) traces everything
    blind = fit_texel_maps.SurelyLit(coarse, len(pts))
    assert blind.trace(fine, np.arange(100)).all()


def test_separation_fresnel_p_is_the_p_curve_in_the_unfiltered_views(strip_master, tmp_path):
    """--separation-fresnel p (the paper's reading of the baseline, the default): the positional
    model's unfiltered views take the p-polarized curve, which is below the unpolarized one at
    every angle short of normal incidence, so the fitted rho_s rises; the plan says which curve
    ran. The rho_s prior off: this compares the data's rho_s (with the prior, the ~97 % of the
    strip's texels that no highlight of pair12 reaches would sit at the prior's mean)."""
    assert fit.FitOptions().separation_fresnel == "p"
    runs = {}
    for curve in ("unpolarized", "p"):
        work, res = _fit_copy(strip_master, tmp_path / curve, model="positional", separation_fresnel=curve,
                              specular_prior_sigma=None)
        entry = [p for p in res.report["plan"] if p["id"] == Decision.SEPARATION]
        assert len(entry) == 1 and f"{curve} Fresnel" in entry[0]["decision"]
        mask = read_exr(work / "maps/mask.exr") > 0
        runs[curve] = float(np.mean(read_exr(work / "maps/specular.exr")[mask]))
    assert runs["p"] > 1.05 * runs["unpolarized"]
    with pytest.raises(FaceLightError, match="separation_fresnel"):
        fit.FitOptions(model="positional", separation_fresnel="s").check()


def test_noise_twin_takes_the_photo_noise_out_of_the_held_out_error(strip_master, tmp_path):
    """FitOptions.noise_twin: with the held-out photo C + N1 and its twin C + N2 (N1, N2 independent,
    30 % per pixel), the held-out error with the noise taken out is the error against C itself,
    per texel and per UV cell (the estimator of facelight_addon.synth's docstring, through the
    fit's bilinear sampling); with the twin equal to the photo it measures no noise at all. The
    held-out frame does not enter the fit, so both runs re-render the same maps."""
    from facelight_addon.io.exr import write_exr

    rng = np.random.default_rng(3)

    def run(name, sigma):
        work = tmp_path / name
        shutil.copytree(strip_master, work)
        cap = load_capture(work)
        twin = cap.ground_truth["noise_twin"]["images"]["pair03"]
        for cam, rel in cap.frame("pair03").images.items():
            clean = read_exr(work / rel).astype(np.float64)
            for target in (work / rel, work / twin[cam]):
                noisy = clean * (1.0 + sigma * rng.normal(size=clean.shape))
                write_exr(target, noisy.astype(np.float32))
        return fit.run_fit(work, work / "gt/lights.json", _fast(holdout=["pair03"], noise_twin=True),
                           work / "maps").report

    clean = run("clean", 0.0)
    assert clean["holdout_twin_noise"] == 0.0 and clean["holdout_cell_twin_noise"] == 0.0
    assert clean["holdout_rel_rmse_denoised"] == pytest.approx(clean["holdout_rel_rmse"], rel=1e-9)
    assert any(p["id"] == Decision.NOISE_TWIN for p in clean["plan"])
    noisy = run("noisy", 0.3)
    print(f"held out: clean {100 * clean['holdout_rel_rmse']:.2f} %, noisy {100 * noisy['holdout_rel_rmse']:.2f} % "
          f"(twin noise {100 * noisy['holdout_twin_noise']:.2f} %), denoised {100 * noisy['holdout_rel_rmse_denoised']:.2f} %; "
          f"cells: clean {100 * clean['holdout_cell_rel_rmse']:.2f} %, noisy {100 * noisy['holdout_cell_rel_rmse']:.2f} %, "
          f"denoised {100 * noisy['holdout_cell_rel_rmse_denoised']:.2f} %")
    # (measured: 16.74 % clean, 25.57 % noisy, 16.48 % denoised; cells 10.30 / 11.11 / 9.52 %: a
    # cell's residual x noise cross term has no mean but, over ~50 cells of the strip, a spread
    # of ~5 % of the error; the sample capture has ~40 times more cells)
    assert noisy["holdout_rel_rmse"] > 1.4 * clean["holdout_rel_rmse"]
    assert noisy["holdout_rel_rmse_denoised"] == pytest.approx(clean["holdout_rel_rmse"], rel=0.05)
    assert noisy["holdout_cell_rel_rmse"] > clean["holdout_cell_rel_rmse"]
    assert noisy["holdout_cell_rel_rmse_denoised"] == pytest.approx(clean["holdout_cell_rel_rmse"], rel=0.2)
    for v in noisy["views"].values():
        assert v["holdout_rel_rmse_denoised"] is None or v["holdout_rel_rmse_denoised"] <= v["holdout_rel_rmse"]


def test_noise_twin_needs_a_twin_and_held_out_frames(strip_master, tmp_path):
    work = tmp_path / "cap"
    shutil.copytree(strip_master, work)
    with pytest.raises(FaceLightError, match="holdout") as err:
        fit.run_fit(work, work / "gt/lights.json", _fast(noise_twin=True), work / "maps")
    assert "\n" not in str(err.value)
    doc = json.loads((work / "capture.json").read_text())
    del doc["ground_truth"]["noise_twin"]
    (work / "capture.json").write_text(json.dumps(doc))
    with pytest.raises(FaceLightError, match="noise_twin") as err:
        fit.run_fit(work, work / "gt/lights.json", _fast(holdout=["pair03"], noise_twin=True), work / "maps")
    assert "\n" not in str(err.value) and not (work / "maps").exists()


# --- issue 12: the rho_s prior where no highlight is seen, the roughness estimated ----------------
def _known_noise(monkeypatch, level):
    """The exact captures' photos are least-norm images the photo-noise measurement cannot read:
    give the fit the noise that was added (in fit.photos, where frame_noise looks it up)."""
    monkeypatch.setattr(fit_photos, "photo_noise", lambda img, band=16: float(level))


def test_rho_s_never_saturates_where_no_highlight_reaches_a_camera(tiny_master, tmp_path, monkeypatch):
    """Constant rho_s = 0.8 on a wide patch of the tiny head (cosine to the cameras > 0: its far
    side sees the lights' highlights nowhere), the true normals the mesh's, 10 % noise per sample
    (the sample capture's pair frames have ~11 %): on about half of the texels no highlight
    reaches any camera (their brightest specular light is below 1 % of the frame's typical photo
    value, a tenth of the noise: rho_s is unobservable there), on 7 % it is above 30 %. The fitted
    rho_s stays within 2x of the truth everywhere (without the prior ~40 texels ran above it and a
    quarter of them below half of it), the prior's mean is the truth's, and the confidence map is
    low where no highlight reaches a camera and high where one does."""
    truth, noise = 0.8, 0.1
    _known_noise(monkeypatch, noise)
    ex = _make_exact_capture(tiny_master, tmp_path / "cap", specular=truth, noise=noise, seed=1, facing=0.0,
                             mesh_normals=True)
    dark, lit = ex["highlight"] < 0.01, ex["highlight"] > 0.3
    assert dark.mean() > 0.4 and lit.mean() > 0.05  # the set-up: half the patch sees no highlight
    res = fit.run_fit(ex["dir"], ex["dir"] / "gt/lights.json", _options(resolution=R, sss=False), ex["dir"] / "maps")
    m = _maps(ex["dir"] / "maps", ex["geom"])
    conf_img = read_exr(ex["dir"] / "maps/specular_confidence.exr").astype(np.float64)
    obs = ex["obs"]
    solved = m["at"]["mask"][obs] == 1.0
    rho = m["at"]["specular"][obs]
    conf = ex["geom"].from_image(conf_img)[obs]
    prior = res.report["specular_prior"]
    print(f"solved {solved.sum()}, rho_s max {rho[solved].max():.3f}, p1 {np.percentile(rho[solved], 1):.3f}; "
          f"confidence median: no highlight {np.median(conf[dark & solved]):.3f}, highlight "
          f"{np.median(conf[lit & solved]):.3f}; prior {prior['mean']:.3f}, fallback {prior['fallback_share']:.3f}")
    assert solved.sum() > 3000
    assert rho[solved].max() <= 2 * truth
    assert np.mean(rho[solved] < 0.5 * truth) < 0.01
    assert prior["applied"] and abs(prior["mean"] - truth) < 0.05
    # the confidence map: one channel, the maps' layout, in [0, 1], 0 off the solved texels
    assert conf_img.shape == (R, R) and conf_img.min() >= 0.0 and conf_img.max() <= 1.0
    assert np.all(conf_img[m["mask"] == 0] == 0.0)
    print(f"share below 0.5: no highlight {np.mean(conf[dark & solved] < 0.5):.3f}, highlight "
          f"{np.mean(conf[lit & solved] < 0.5):.3f}")
    assert np.median(conf[dark & solved]) < 0.3 and np.median(conf[lit & solved]) > 0.75
    assert np.mean(conf[dark & solved] < 0.5) > 0.9 and np.mean(conf[lit & solved] >= 0.5) > 0.75
    # fit.json's fallback share is the map's share of texels below 0.5
    np.testing.assert_allclose(prior["fallback_share"], np.mean(conf[solved] < 0.5), atol=1e-3)
    entry = [p for p in res.report["plan"] if p["id"] == Decision.SPECULAR_PRIOR]
    assert len(entry) == 1 and entry[0]["sigma"] == prior["sigma"] and "fell back" in entry[0]["decision"]


@pytest.mark.parametrize("roughness", [0.3, 0.45, 0.6])
def test_roughness_is_estimated_from_forward_model_photos(tiny_master, tmp_path, monkeypatch, roughness):
    """Photos of the frontal patch (the tiny head's own maps and normal detail) rendered with GGX of
    roughness 0.3 / 0.45 / 0.6 and 3 % noise per sample: the fit's default (roughness estimated)
    recovers it within 0.05 (measured: 0.3165, 0.4506, 0.5881; the normal detail, tilted by more
    than the 2-degree normal prior allows, and the seed's robust weights bias it: with the mesh's
    normals as the truth 0.3015, 0.4498, 0.5927), fit.json records the search (candidates, costs, seconds)
    with a finite uncertainty, and the fit uses the value found (model_params, the plan)."""
    noise = 0.03
    _known_noise(monkeypatch, noise)
    ex = _make_exact_capture(tiny_master, tmp_path / "cap", roughness=roughness, noise=noise, seed=2)
    res = fit.run_fit(ex["dir"], ex["dir"] / "gt/lights.json", _options(resolution=R, sss=False), ex["dir"] / "maps")
    est = res.report["roughness"]
    print(f"roughness {roughness}: estimated {est['value']:.4f} +- {est['sigma']:.4f} (model-scaled "
          f"{est['sigma_model']:.4f}, chi2/dof {est['chi2_per_dof']:.3f}), {est['evaluations']} evaluations on "
          f"{est['texels']} texels, {est['seconds']['total']:.2f} s")
    assert est["estimated"] and not est["at_bound"]
    assert abs(est["value"] - roughness) <= 0.05
    assert 0 < est["sigma"] < 0.05 and est["sigma_model"] >= est["sigma"]
    assert res.report["model_params"]["roughness"] == est["value"]
    costs = {c["roughness"]: c["cost"] for c in est["candidates"]}
    assert len(costs) == est["evaluations"] >= 8
    assert min(costs, key=costs.get) == pytest.approx(est["value"], abs=1e-5)  # the best candidate is the answer
    assert all(c["seconds"] >= 0 for c in est["candidates"]) and est["seconds"]["total"] > 0
    entry = [p for p in res.report["plan"] if p["id"].startswith("roughness_")]
    assert len(entry) == 1 and entry[0]["id"] == Decision.ROUGHNESS_ESTIMATED


def test_roughness_fixed_by_the_option_and_the_cli(strip_master, tmp_path):
    """FitOptions.roughness (and --roughness) fixes it: no search, fit.json says so; the default
    estimates it."""
    assert fit.FitOptions().roughness is None
    work, res = _fit_copy(strip_master, tmp_path, roughness=0.3)
    est = res.report["roughness"]
    assert est["value"] == 0.3 and not est["estimated"] and est["candidates"] == []
    assert res.report["model_params"]["roughness"] == 0.3
    assert [p["decision"] for p in res.report["plan"] if p["id"] == Decision.ROUGHNESS_FIXED] == ["roughness fixed: 0.3"]
    from facelight_addon.cli import _number_or_estimate, build_parser

    def rough(args):
        return _number_or_estimate(build_parser().parse_args(args).roughness, "--roughness", "a number in (0, 1]")

    assert rough(["fit", "x"]) is None
    assert rough(["fit", "x", "--roughness", "0.35"]) == 0.35
