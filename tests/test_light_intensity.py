"""light_intensity: (a) the mirror-sphere calibration on analytic anti-aliased mirror renders
(testing.mirror_render) of rectangles with known radiance; (b) the inverse-rendering calibration on face
images rendered here with numpy + raycast (a bumpy closed head with a nose casting shadows, a
spatially varying RGB albedo, bars at ~1 m drawn with twice as many points as the solver uses,
radiance gradients along the bars, 1 % noise, specular highlights)."""

import numpy as np
import pytest
from light_rig import RADIUS, rig_bars, rig_cameras
from test_raycast import icosphere

from facelight_addon.base.errors import FaceLightError
from facelight_addon.geometry.mesh import Mesh
from facelight_addon.geometry.raycast import RayCaster
from facelight_addon.lights.intensity import (
    FaceFitOptions,
    FaceView,
    IntensityCalibration,
    apply_to_lights,
    calibrate_from_faces,
    calibrate_from_mirror,
    compare,
    diffuse_modulation,
    entrance_transmission,
    point_positions,
)
from facelight_addon.lights.intensity.face_solver import _regularized, prior_matrix
from facelight_addon.lights.model import Lights, Rectangle
from facelight_addon.optics.polarization import specular_gains, specular_gains_jones
from facelight_addon.testing.mirror_render import render_mirror_sphere

BARS = [0, 1, 6, 7, 12, 13, 20, 21]  # four pairs: upper left/right, lower middle


@pytest.fixture(scope="module")
def mirror_scene():
    cams = [c for c in rig_cameras(f=1600.0, size=(500, 500)) if c.polarizer_angle_deg is None]
    rects = [rig_bars()[i] for i in BARS]
    names = [f"bar{i:02d}" for i in BARS]
    L = np.array([1.0, 0.8, 0.6]) * np.linspace(1.0, 2.0, len(rects))[:, None]  # RGB per bar
    return cams, rects, names, L


def _true_totals(rects, L):
    return L * np.array([r.width * r.height for r in rects])[:, None]


def test_mirror_totals_within_2_percent(mirror_scene):
    cams, rects, names, L = mirror_scene
    img = render_mirror_sphere(cams[0], np.zeros(3), RADIUS, rects, L, supersample=4, dtype=np.float64)
    cal = calibrate_from_mirror([cams[0]], [img], names, rects, np.zeros(3), RADIUS)
    err = cal.totals() / _true_totals(rects, L) - 1
    assert np.abs(err).max() < 0.02  # measured 0.35 %
    assert cal.success and cal.seen.all()
    assert cal.positions.shape == (len(rects), 10, 3)
    np.testing.assert_allclose(cal.positions, point_positions(rects))
    # each point of a uniform bar is its cell's share L * w * h / 10
    per_point = cal.intensities / (_true_totals(rects, L)[:, None, :] / 10)
    assert np.abs(per_point - 1).max() < 0.05  # measured 1.5 %
    # the textbook  L dω d² / cos  footprint misses the convex mirror's ray spread: (1 + ~R/2d)²
    cal_pt = calibrate_from_mirror([cams[0]], [img], names, rects, np.zeros(3), RADIUS, footprint="point")
    err_pt = cal_pt.totals() / _true_totals(rects, L) - 1
    assert -0.07 < err_pt.mean() < -0.03  # measured -4.9 % for R = 5 cm at ~1 m


def test_mirror_several_cameras_and_reflectance(mirror_scene):
    cams, rects, names, L = mirror_scene
    imgs = [0.8 * render_mirror_sphere(c, np.zeros(3), RADIUS, rects, L, supersample=3, dtype=np.float64)
            for c in cams[:3:2]]
    cal = calibrate_from_mirror(cams[:3:2], imgs, names, rects, np.zeros(3), RADIUS, reflectance=0.8)
    assert np.abs(cal.totals() / _true_totals(rects, L) - 1).max() < 0.02
    assert cal.diagnostics["views_per_point"].max() == 2


def test_mirror_radiance_gradient_along_a_bar(mirror_scene):
    cams, rects, names, _ = mirror_scene
    # bar 0 drawn as 20 strips whose radiance rises linearly by 60 % along the height
    bar = rects[0]
    n = 20
    strips, Ls = [], []
    for k in range(n):
        c = bar.center + ((k + 0.5) / n - 0.5) * bar.height * bar.height_axis
        strips.append(Rectangle(c, bar.rotation, bar.width, bar.height / n))
        Ls.append(1.0 + 0.6 * (k + 0.5) / n)
    img = render_mirror_sphere(cams[0], np.zeros(3), RADIUS, strips, np.array(Ls), supersample=3, dtype=np.float64)
    cal = calibrate_from_mirror([cams[0]], [img], names[:1], [bar], np.zeros(3), RADIUS)
    got = cal.intensities[0, :, 0]
    s = (np.arange(10) + 0.5) / 10
    true = (1.0 + 0.6 * s) * bar.width * bar.height / 10
    assert np.abs(got / true - 1).max() < 0.03
    slope_got = np.polyfit(s, got, 1)[0]
    slope_true = np.polyfit(s, true, 1)[0]
    assert slope_got == pytest.approx(slope_true, rel=0.05)


def test_mirror_bad_input(mirror_scene):
    cams, rects, names, L = mirror_scene
    with pytest.raises(FaceLightError, match="cam00"):
        calibrate_from_mirror([cams[0]], [np.zeros((10, 10, 3))], names, rects, np.zeros(3), RADIUS)
    img = np.zeros((cams[0].height, cams[0].width, 3))
    img[250, 250] = np.nan
    with pytest.raises(FaceLightError, match="NaN"):
        calibrate_from_mirror([cams[0]], [img], names, rects, np.zeros(3), RADIUS)
    with pytest.raises(FaceLightError, match="reflectance"):
        calibrate_from_mirror([cams[0]], [img], names, rects, np.zeros(3), RADIUS, reflectance=0.0)
    with pytest.raises(FaceLightError, match="names"):
        calibrate_from_mirror([cams[0]], [img], names[:2], rects, np.zeros(3), RADIUS)


# --- (b) faces ---------------------------------------------------------------------------
def bumpy_head() -> Mesh:
    """A closed, bumpy ellipsoid (~0.2 m tall) with a nose towards -Y that casts shadows."""
    m = icosphere(4, 1.0)
    x, y, z = m.vertices.T
    r = 0.09 * (1 + 0.06 * np.sin(5 * x) * np.cos(4 * z) + 0.04 * np.cos(7 * y + 1))
    r = r + 0.035 * np.exp(-(x / 0.25) ** 2 - ((z + 0.05) / 0.3) ** 2) * (y < 0) * y ** 4
    V = m.vertices * r[:, None] * np.array([0.85, 1.0, 1.15])
    return Mesh(V, m.faces, np.zeros((1, 2)), np.zeros_like(m.faces))


def albedo(x):
    return np.stack([0.6 + 0.25 * np.sin(40 * x[:, 0]) * np.cos(30 * x[:, 2]),
                     0.4 + 0.2 * np.cos(35 * x[:, 1] + 25 * x[:, 2]),
                     0.3 + 0.15 * np.sin(50 * x[:, 2])], axis=1)


def render_faces(mesh, cams, rects, names, frames, sub_I, sub, rng, noise=0.01, specular=0.0,
                 modulation="half_vector"):
    """Cross-polarized photos: ρ/π · 0.5 · Σ I V T cos_i cos_e / d² over `sub` points per bar,
    plus an optional Blinn-Phong leak (exponent 200) and multiplicative Gaussian noise. T is the
    diffuse modulation 1 − s0 of light polarized along the bar's width, η = 1.4: "half_vector"
    (the paper's and synth's: s0 of the specular reflection of l into v, here by
    polarization.specular_gains_jones) or "normal" (entrance transmission at n·l)."""
    rc = RayCaster(mesh)
    pos = np.concatenate([r.sample_points(sub) for r in rects])
    pn = np.repeat(np.array([r.normal for r in rects]), sub, axis=0)
    I_flat = sub_I.reshape(-1, 3)
    vn = mesh.vertex_normals()
    views = []
    for cam in cams:
        o, d = cam.rays(cam.pixel_grid().reshape(-1, 2))
        h = rc.intersect(o, d)
        idx = np.flatnonzero(h.hit)
        x = h.points(mesh)[idx]
        n = h.interpolate(mesh, vn)[idx]
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        fn = mesh.face_normals()[h.triangle[idx]]
        lvec = pos[None] - x[:, None]
        dist = np.linalg.norm(lvec, axis=2)
        l = lvec / dist[..., None]
        cos_i = np.einsum("npi,ni->np", l, n)
        cos_e = -np.einsum("npi,pi->np", l, pn)
        g = np.maximum(cos_i, 0) * np.maximum(cos_e, 0) / dist ** 2
        axes = np.repeat([r.width_axis for r in rects], sub, axis=0)
        if modulation == "half_vector":
            free, _ = specular_gains_jones(l, np.broadcast_to(-d[idx][:, None], l.shape), axes[None], eta=1.4)
            g = g * (1.0 - free)
        else:
            g = g * entrance_transmission(n, l, 1.4, axes)
        need = g > 0
        vis = np.zeros_like(need)
        start = np.broadcast_to(rc.offset_points(x, fn)[:, None], lvec.shape)
        vis[need] = ~rc.occluded(start[need], l[need], tfar=dist[need] - rc.epsilon)
        g = g * vis
        hv = l - d[idx][:, None]
        hv /= np.linalg.norm(hv, axis=2, keepdims=True)
        spec = specular * np.maximum(np.einsum("npi,ni->np", hv, n), 0) ** 200 * g
        rho = albedo(x)
        imgs = {}
        for fname, on in frames:
            S = np.repeat([on == "all" or nm in on for nm in names], sub)
            val = rho / np.pi * 0.5 * (g[:, S] @ I_flat[S]) + (spec[:, S] @ I_flat[S])[:, :] * 0.5 / np.pi
            val = val * (1 + noise * rng.normal(size=val.shape))
            img = np.zeros((cam.height * cam.width, 3))
            img[idx] = val
            imgs[fname] = img.reshape(cam.height, cam.width, 3)
        views.append(FaceView(cam, imgs))
    return views


@pytest.fixture(scope="module")
def face_scene():
    rng = np.random.default_rng(5)
    mesh = bumpy_head()
    cams = [c for c in rig_cameras(f=330.0, size=(84, 100)) if c.polarizer_angle_deg is not None]
    all_rects = rig_bars(seed=3)
    sel = [0, 1, 4, 5, 10, 11, 18, 19]
    rects = [all_rects[i] for i in sel]
    names = [f"bar{i:02d}" for i in sel]
    B, sub = len(rects), 20
    gain = rng.uniform(0.7, 1.3, (B, 3))
    slope = rng.uniform(-0.4, 0.4, B)
    t = (np.arange(sub) + 0.5) / sub - 0.5
    sub_I = 2.0 * gain[:, None, :] * (1 + 2 * slope[:, None, None] * t[None, :, None])  # (B, sub, 3)
    true = sub_I.reshape(B, 10, 2, 3).sum(axis=2)  # the 10 solver points own 2 sub-points each
    frames = [("all_on", "all")] + [(f"single_{n}", [n]) for n in names]
    views = render_faces(mesh, cams, rects, names, frames, sub_I, sub, rng, noise=0.01, specular=0.4)
    return mesh, views, frames, names, rects, true


def _scaled_bar_errors(res, true):
    tot, tt = res.totals(), true.sum(axis=1)
    s = tt.sum(axis=0) / tot.sum(axis=0)  # the one global scale per channel
    return tot * s / tt - 1


def test_faces_bar_totals_within_3_percent(face_scene):
    mesh, views, frames, names, rects, true = face_scene
    # the reference (a poor mirror calibration): every bar 10 % off, flat along the bar, but
    # with the right grand total, which is all the face calibration takes from it besides the
    # weak prior on the bars' ratios (FaceFitOptions.reference_prior)
    off = 1 + 0.1 * np.where(np.arange(len(names)) % 2, 1.0, -1.0)
    flat = np.repeat(true.sum(axis=1, keepdims=True) * off[:, None, None] / true.shape[1], true.shape[1], axis=1)
    flat *= true.sum(axis=(0, 1)) / flat.sum(axis=(0, 1))
    ref = IntensityCalibration("mirror", names, point_positions(rects), flat, np.ones(true.shape[:2], bool))
    res = calibrate_from_faces(mesh, views, frames, names, rects, reference=ref,
                               options=FaceFitOptions(samples_per_view=2500),
                               polarizer_axes=[r.width_axis for r in rects])
    err = _scaled_bar_errors(res, true)
    assert np.abs(err).max() < 0.03  # measured ~0.5 %
    # the total is the reference's (the single global scale)
    np.testing.assert_allclose(res.totals().sum(axis=0), true.sum(axis=(0, 1)), rtol=1e-9)
    d = res.diagnostics
    assert d["points_constrained"] == true[..., 0].size
    assert sum(v["masked_unreliable"] for v in d["views"].values()) > 0  # shadows, highlights
    assert max(d["trimmed"]) > 0
    # the gradient along each bar is seen too (per point, after the global scale)
    s = true.sum(axis=(0, 1)) / res.totals().sum(axis=0)
    assert np.median(np.abs(res.intensities * s / true - 1)) < 0.05
    # comparison against the reference and writing into lights
    cmp = compare(ref, res)
    assert set(cmp) == set(names)
    lights = apply_to_lights(Lights(np.zeros(3), RADIUS, []), res, rects)
    assert [b.name for b in lights.bars] == names
    np.testing.assert_allclose(lights.bar(names[2]).intensities, res.intensities[2])


def test_faces_without_all_on_frame(face_scene):
    """Single-bar frames alone suffice: samples lit by several bars tie their ratios."""
    mesh, views, frames, names, rects, true = face_scene
    res = calibrate_from_faces(mesh, views, frames[1:], names, rects,
                               options=FaceFitOptions(samples_per_view=2500, polish_iterations=2),
                               polarizer_axes=[r.width_axis for r in rects])
    assert np.abs(_scaled_bar_errors(res, true)).max() < 0.03
    assert "arbitrary" in res.diagnostics["scale_note"]


def test_faces_transmission_model_matters(face_scene):
    """The photos carry the paper's 1 − s0 of the specular reflection of l into v; the
    view-independent entrance transmission at n·l in its place biases the bar totals."""
    mesh, views, frames, names, rects, true = face_scene
    opt = dict(samples_per_view=2500, polish_iterations=2)
    axes = [r.width_axis for r in rects]
    good = calibrate_from_faces(mesh, views, frames, names, rects, options=FaceFitOptions(**opt), polarizer_axes=axes)
    bad = calibrate_from_faces(mesh, views, frames, names, rects, polarizer_axes=axes,
                               options=FaceFitOptions(transmission_model="normal", **opt))
    assert np.abs(_scaled_bar_errors(good, true)).max() < 0.01  # measured 0.14 %
    assert np.abs(_scaled_bar_errors(bad, true)).max() > 0.04  # measured 8.6 %
    with pytest.raises(FaceLightError, match="transmission_model"):
        calibrate_from_faces(mesh, views, frames, names, rects, polarizer_axes=axes,
                             options=FaceFitOptions(transmission_model="nope", **opt))


@pytest.mark.slow
def test_faces_strong_noise_no_bias():
    """Photos as noisy as 16-spp single-pair renders (15 % per observation): the Gauss-Newton
    steps with 1/μ² weights stay within a few per cent, the alternating steps with per-frame
    weights drift far (the albedo-intensity coupling they crawl along, plus noise bias)."""
    rng = np.random.default_rng(11)
    mesh = bumpy_head()
    cams = [c for c in rig_cameras(f=330.0, size=(84, 100)) if c.polarizer_angle_deg is not None]
    all_rects = rig_bars(seed=3)
    sel = [0, 1, 4, 5, 10, 11, 18, 19]
    rects = [all_rects[i] for i in sel]
    names = [f"bar{i:02d}" for i in sel]
    I = np.repeat(2.0 * rng.uniform(0.7, 1.3, (len(sel), 1, 3)), 10, axis=1)
    frames = [("all_on", "all")] + [(f"single_{n}", [n]) for n in names]
    views = render_faces(mesh, cams, rects, names, frames, I, 10, rng, noise=0.15, specular=0.4)
    axes = [r.width_axis for r in rects]
    gn = calibrate_from_faces(mesh, views, frames, names, rects, polarizer_axes=axes,
                              options=FaceFitOptions(samples_per_view=2500))
    alt = calibrate_from_faces(mesh, views, frames, names, rects, polarizer_axes=axes,
                               options=FaceFitOptions(samples_per_view=2500, polish_method="alternating",
                                                      polish_weights="frame"))
    e_gn, e_alt = np.abs(_scaled_bar_errors(gn, I)).max(), np.abs(_scaled_bar_errors(alt, I)).max()
    assert e_gn < 0.05 and e_alt > 2 * e_gn


def test_reference_prior_keeps_the_reference_ratios():
    """The tied-bar prior is zero for any common scale of a group's reference totals, whatever
    the data weights of its bars (scaling entries by sqrt(w_i w_j) moved that null direction)."""
    B, L = 4, 5
    rng = np.random.default_rng(2)
    ref = np.array([1.0, 1.3, 0.7, 1.1])
    X = rng.normal(size=(60, B * L)) * np.repeat([1.0, 3.0, 0.5, 2.0], L)  # unequal bar weights
    H = X.T @ X
    Qp = prior_matrix(ref, [np.array([0, 1]), np.array([2, 3])], B, L)
    added = _regularized(H, np.zeros_like(H), B, L, 0.0, (Qp, 1.0)) - H
    np.testing.assert_allclose(added, added.T)
    I_ref = np.repeat(ref * np.array([2.0, 2.0, 0.5, 0.5]), L) / L  # each group scaled by its own factor
    assert np.abs(added @ I_ref).max() < 1e-9 * np.abs(added).max()
    split = I_ref * np.repeat([1.05, 0.95, 1.0, 1.0], L)
    assert split @ added @ split > 1e-6 * np.abs(added).max()


def test_diffuse_modulation_is_one_minus_the_specular_s0():
    rng = np.random.default_rng(4)
    N, P = 40, 7
    l = rng.normal(size=(N, P, 3))
    l /= np.linalg.norm(l, axis=2, keepdims=True)
    v = rng.normal(size=(N, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    axes = rng.normal(size=(P, 3))
    axes[3] = np.nan  # an unpolarized bar
    got = diffuse_modulation(l, v, 1.4, axes)
    mueller = specular_gains(l, np.broadcast_to(v[:, None], l.shape), np.nan_to_num(axes)[None], eta=1.4)
    pol = np.all(np.isfinite(axes), axis=1)
    np.testing.assert_allclose(got[:, pol], 1 - mueller.free[:, pol], atol=1e-10)
    np.testing.assert_allclose(got[:, ~pol], 1 - mueller.unpolarized[:, ~pol], atol=1e-10)
    np.testing.assert_allclose(diffuse_modulation(l, v, 1.4), 1 - mueller.unpolarized, atol=1e-10)
    # back-scattering (l = v): normal incidence on the microfacet
    F0 = (0.4 / 2.4) ** 2
    assert diffuse_modulation(v[:1, None], v[:1], 1.4, axes[:1])[0, 0] == pytest.approx(1 - F0, abs=1e-12)


def test_entrance_transmission_limits():
    n = np.array([[0.0, 0.0, 1.0]])
    F0 = (0.4 / 2.4) ** 2
    l0 = np.array([[[0.0, 0.0, 1.0]]])
    assert entrance_transmission(n, l0, 1.4)[0, 0] == pytest.approx(1 - F0, abs=1e-12)
    assert entrance_transmission(n, l0, 1.4, [[1.0, 0, 0]])[0, 0] == pytest.approx(1 - F0, abs=1e-12)
    # at Brewster's angle p-polarized light enters fully, s-polarized does not
    tb = np.arctan(1.4)
    l = np.array([[[np.sin(tb), 0.0, np.cos(tb)]]])  # plane of incidence = xz: e_s = y
    t_p = entrance_transmission(n, l, 1.4, [[1.0, 0.0, 0.0]])[0, 0]
    t_s = entrance_transmission(n, l, 1.4, [[0.0, 1.0, 0.0]])[0, 0]
    t_u = entrance_transmission(n, l, 1.4)[0, 0]
    assert t_p == pytest.approx(1.0, abs=1e-12)
    assert t_s < t_u < t_p and t_u == pytest.approx(0.5 * (t_s + t_p), abs=1e-12)


def test_faces_bad_input(face_scene):
    mesh, views, frames, names, rects, true = face_scene
    with pytest.raises(FaceLightError, match="no image for frame"):
        calibrate_from_faces(mesh, views, frames + [("extra", [names[0]])], names, rects)
    with pytest.raises(FaceLightError, match="no rectangle"):
        calibrate_from_faces(mesh, views, [("x", ["nope"])], names, rects)
    with pytest.raises(FaceLightError, match="at least one"):
        calibrate_from_faces(mesh, [], frames, names, rects)


@pytest.mark.parametrize("want_stride", [4, 3])
def test_face_samples_sit_at_their_block_centre(want_stride):
    """The model point of a face sample must be where its observation (the block mean) is: for an
    even stride half a pixel up-left of the block's centre-right pixel. Half a pixel off, the
    shading gradient biased each frame by the side its light comes from (sample capture, GT bars:
    max error 3.7 %, left bars high and right bars low; 2.5 % once centred)."""
    from facelight_addon.lights.intensity.face_model import view_samples

    mesh = bumpy_head()
    cam = [c for c in rig_cameras(f=330.0, size=(84, 100)) if c.polarizer_angle_deg is not None][1]
    rc = RayCaster(mesh)
    hits = int(rc.intersect(*cam.rays(cam.pixel_grid())).hit.sum())
    target = int(hits / (want_stride + 0.5) ** 2)
    uv, x, n, fn, to_cam, ok, stride, block = view_samples(rc, mesh, mesh.vertex_normals(), cam, target,
                                                           FaceFitOptions())
    assert stride == want_stride and ok.sum() > 20
    bu, bv = block[ok] % cam.width, block[ok] // cam.width  # the block's pixels
    centre = np.stack([bu.mean(axis=1), bv.mean(axis=1)], axis=1)
    np.testing.assert_allclose(cam.project(x[ok]), centre, atol=1e-6)
