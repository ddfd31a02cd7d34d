"""texture_space: UV rasterization (exact on a plane and a cylinder), gutter dilation, visibility
and shadow rays (analytic occluder, and against camera rays on the tiny synthetic capture),
photo sampling (correlates with the ground-truth albedo; NaN pixels masked exactly)."""

from __future__ import annotations

import time
import tracemalloc

import numpy as np
import pytest

from facelight_addon.appearance import texels as ts
from facelight_addon.base.errors import FaceLightError
from facelight_addon.geometry.camera import Camera, look_at
from facelight_addon.geometry.mesh import Mesh
from facelight_addon.geometry.raycast import RayCaster


# --- simple meshes with known UVs ----------------------------------------------------------------
def grid_plane(nx=7, ny=5, size=(0.2, 0.1), uv_box=(0.1, 0.2, 0.7, 0.9), mirror_u=False, z=0.0,
               centre=(0.0, 0.0)) -> Mesh:
    """Plane z = const over [-w/2, w/2] x [-h/2, h/2] (+ centre), UVs linear onto uv_box."""
    w, h = size
    u0, v0, u1, v1 = uv_box
    s, t = np.meshgrid(np.linspace(0, 1, nx + 1), np.linspace(0, 1, ny + 1))
    s, t = s.ravel(), t.ravel()
    V = np.stack([centre[0] + (s - 0.5) * w, centre[1] + (t - 0.5) * h, np.full_like(s, z)], -1)
    uu = u0 + (1 - s if mirror_u else s) * (u1 - u0)
    UV = np.stack([uu, v0 + t * (v1 - v0)], -1)
    i, j = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
    a = (i * (nx + 1) + j).ravel()
    b, c, d = a + 1, a + nx + 2, a + nx + 1
    F = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)])
    return Mesh(V, F.astype(np.int64), UV, F.astype(np.int64).copy())


def cylinder(n_phi=24, n_z=4, radius=0.05, height=0.08, v_range=(0.25, 0.75)) -> Mesh:
    """Open cylinder about +z, outward normals, u = phi / 2pi with a seam at phi = 0 (vertices
    shared, UVs not), v linear in z over v_range; n_phi even (checkerboard diagonals)."""
    phi = 2 * np.pi * np.arange(n_phi) / n_phi
    zs = np.linspace(0.0, height, n_z + 1)
    V = np.array([[radius * np.cos(p), radius * np.sin(p), z] for z in zs for p in phi])
    UV = np.array([[k / n_phi, v_range[0] + (v_range[1] - v_range[0]) * z / height]
                   for z in zs for k in range(n_phi + 1)])
    faces, fuv = [], []
    for r in range(n_z):
        for k in range(n_phi):
            a, b = r * n_phi + k, r * n_phi + (k + 1) % n_phi
            c, d = b + n_phi, a + n_phi
            ta, tb = r * (n_phi + 1) + k, r * (n_phi + 1) + k + 1
            tc, td = tb + n_phi + 1, ta + n_phi + 1
            if (r + k) % 2 == 0:  # checkerboard diagonals: vertex normals exactly radial
                faces += [[a, b, c], [a, c, d]]
                fuv += [[ta, tb, tc], [ta, tc, td]]
            else:
                faces += [[a, b, d], [b, c, d]]
                fuv += [[ta, tb, td], [tb, tc, td]]
    return Mesh(V, np.array(faces, np.int64), UV, np.array(fuv, np.int64))


def texel_uv(rows, cols, R):
    return (cols + 0.5) / R, 1.0 - (rows + 0.5) / R


def test_plane_positions_normals_stretch_exact():
    R = 256
    u0, v0, u1, v1 = 0.1, 0.2, 0.7, 0.9
    g = ts.bake(grid_plane(), R)
    u, v = texel_uv(g.rows.astype(float), g.cols.astype(float), R)
    # every texel centre inside the chart, and only those
    j, i = np.arange(R), np.arange(R)
    uc, vc = (j + 0.5) / R, 1 - (i + 0.5) / R
    expected = np.count_nonzero((uc >= u0) & (uc <= u1)) * np.count_nonzero((vc >= v0) & (vc <= v1))
    assert g.n_texels == expected
    x = (u - u0) / (u1 - u0) * 0.2 - 0.1
    y = (v - v0) / (v1 - v0) * 0.1 - 0.05
    np.testing.assert_allclose(g.position, np.stack([x, y, np.zeros_like(x)], -1), atol=1e-13)
    np.testing.assert_allclose(g.normal, [[0, 0, 1]] * g.n_texels, atol=1e-14)
    np.testing.assert_allclose(g.face_normal, [[0, 0, 1]] * g.n_texels, atol=1e-7)
    np.testing.assert_allclose(g.tangent, [[1, 0, 0]] * g.n_texels, atol=1e-7)
    np.testing.assert_allclose(g.bitangent(), [[0, 1, 0]] * g.n_texels, atol=1e-7)
    assert np.all(g.sign == 1)
    np.testing.assert_allclose(g.stretch[:, 0], 200.0 / (u1 - u0) / R, rtol=1e-6)  # mm per texel
    np.testing.assert_allclose(g.stretch[:, 1], 100.0 / (v1 - v0) / R, rtol=1e-6)
    assert g.stats["overlap_texels"] == 0 and g.stats["degenerate_uv_triangles"] == 0


def test_mirrored_uvs_flip_the_sign_not_the_bitangent():
    g = ts.bake(grid_plane(mirror_u=True), 256)
    assert np.all(g.sign == -1)
    np.testing.assert_allclose(g.tangent, [[-1, 0, 0]] * g.n_texels, atol=1e-7)  # +u runs along -x
    np.testing.assert_allclose(g.bitangent(), [[0, 1, 0]] * g.n_texels, atol=1e-7)  # +v still +y


@pytest.mark.parametrize("R", [256, 512])
def test_cylinder_exact_frame_and_stretch(R):
    n_phi, radius, height = 24, 0.05, 0.08
    g = ts.bake(cylinder(n_phi=n_phi, radius=radius, height=height), R)
    u, v = texel_uv(g.rows.astype(float), g.cols.astype(float), R)
    k = np.minimum(np.floor(u * n_phi), n_phi - 1)
    t = u * n_phi - k
    p0, p1 = 2 * np.pi * k / n_phi, 2 * np.pi * (k + 1) / n_phi
    c0 = np.stack([np.cos(p0), np.sin(p0)], -1)
    c1 = np.stack([np.cos(p1), np.sin(p1)], -1)
    xy = radius * ((1 - t)[:, None] * c0 + t[:, None] * c1)  # on the facet (the chord)
    z = (v - 0.25) / 0.5 * height
    np.testing.assert_allclose(g.position, np.c_[xy, z], atol=1e-14)
    nrm = (1 - t)[:, None] * c0 + t[:, None] * c1
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    np.testing.assert_allclose(g.normal, np.c_[nrm, np.zeros_like(z)], atol=1e-12)
    tangent = np.c_[-nrm[:, 1], nrm[:, 0], np.zeros_like(z)]  # z x N: along +u (+phi)
    np.testing.assert_allclose(g.tangent, tangent, atol=1e-6)
    # orthonormal, right-handed (T x B = N with sign +1)
    T, B, N = g.tangent.astype(float), g.bitangent(), g.normal
    for a in (T, B, N):
        np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(np.einsum("ij,ij->i", T, N), 0.0, atol=1e-6)
    np.testing.assert_allclose(np.cross(T, B), N, atol=1e-6)
    assert np.all(g.sign == 1)
    np.testing.assert_allclose(B, [[0, 0, 1]] * g.n_texels, atol=1e-6)
    chord = 2 * radius * np.sin(np.pi / n_phi)
    np.testing.assert_allclose(g.stretch[:, 0], 1000 * chord * n_phi / R, rtol=1e-6)
    np.testing.assert_allclose(g.stretch[:, 1], 1000 * height / 0.5 / R, rtol=1e-6)


def test_seam_and_gutter_dilation():
    R = 256
    g = ts.bake(cylinder(), R, gutter=4)
    mask = g.mask_image() > 0
    # the u seam is closed: every column is covered on the rows of the chart
    rows = np.flatnonzero(mask.any(axis=1))
    assert mask[rows].all()
    # gutter = exactly the texels within 4 texels (Euclidean) of the chart
    from scipy import ndimage
    dist = ndimage.distance_transform_edt(~mask)
    want = (~mask) & (dist <= 4)
    got = np.zeros_like(mask)
    got[g.gutter_rows, g.gutter_cols] = True
    assert np.array_equal(got, want)
    # each gutter texel takes a nearest masked texel's values
    src = np.stack([g.rows[g.gutter_source], g.cols[g.gutter_source]], -1).astype(float)
    d = np.linalg.norm(src - np.stack([g.gutter_rows, g.gutter_cols], -1), axis=1)
    np.testing.assert_allclose(d, dist[g.gutter_rows, g.gutter_cols])
    img = g.to_image(g.normal)
    np.testing.assert_array_equal(img[g.gutter_rows, g.gutter_cols], g.normal[g.gutter_source])
    assert np.all(img[~(mask | want)] == 0.0)
    # no dark seam: bilinear lookups of |n| anywhere on the chart border (half a texel to either
    # side) read ~1, while the undilated image halves it there
    lengths = np.linalg.norm(img, axis=-1)
    plain = np.linalg.norm(g.to_image(g.normal, dilate=False), axis=-1)
    top = rows.min()
    y = top - 0.5  # between the first chart row and the gutter row above it
    x = np.arange(R, dtype=float)
    for im, lo, hi in ((lengths, 0.999, 1.001), (plain, 0.45, 0.55)):
        val = 0.5 * im[int(y), x.astype(int)] + 0.5 * im[int(y) + 1, x.astype(int)]
        assert lo <= val.min() and val.max() <= hi


def test_resolution_and_bad_input():
    with pytest.raises(FaceLightError, match="256..4096"):
        ts.bake(grid_plane(), 128)
    with pytest.raises(FaceLightError):
        ts.bake(grid_plane(), 8192)
    g = ts.bake(grid_plane(), 256)
    with pytest.raises(FaceLightError):
        g.to_image(np.zeros(3))


# --- analytic occluder: visibility and shadows ----------------------------------------------------
def occluder_scene():
    """A plane (UV chart on the left) under a small square (chart on the right) 5 cm above it."""
    plane = grid_plane(nx=4, ny=4, size=(0.2, 0.2), uv_box=(0.02, 0.02, 0.48, 0.48))
    sq = grid_plane(nx=1, ny=1, size=(0.04, 0.04), uv_box=(0.6, 0.6, 0.9, 0.9), z=0.05)
    V = np.concatenate([plane.vertices, sq.vertices])
    F = np.concatenate([plane.faces, sq.faces + len(plane.vertices)])
    UV = np.concatenate([plane.uvs, sq.uvs])
    FU = np.concatenate([plane.face_uvs, sq.face_uvs + len(plane.uvs)])
    return Mesh(V, F, UV, FU), len(plane.faces)


def test_visibility_and_shadow_against_an_analytic_occluder():
    mesh, n_plane = occluder_scene()
    g = ts.bake(mesh, 256)
    rc = RayCaster(mesh)
    on_plane = g.triangle < n_plane
    eye = np.array([0.0, 0.0, 1.0])
    K = [[1500.0, 0, 255.5], [0, 1500.0, 255.5], [0, 0, 1]]
    cam = Camera("top", 512, 512, K, look_at(eye, [0, 0, 0], up=(0, 1, 0)))
    vis = ts.visibility(g, [cam], rc)
    p = g.position[on_plane]
    hit = p + (eye - p) * (0.05 / 1.0)  # where the segment crosses z = 0.05
    shadowed = np.all(np.abs(hit[:, :2]) < 0.02, axis=1)
    vis_plane = vis.visible(0)[on_plane]
    edge = np.any(np.abs(np.abs(hit[:, :2]) - 0.02) < 1e-5, axis=1)  # float32 Embree at the rim
    assert np.array_equal(vis_plane[~edge], ~shadowed[~edge])
    assert np.all(vis.flags[0] & ts.FRONT)
    assert vis.stats["rays"] == g.n_texels and vis.stats["occluded"] == np.count_nonzero(~vis.visible(0))
    # the same with a point light at the eye: hard shadow = the same set
    lv = ts.light_visibility(g, ts.LightPoints.points([eye]), rc)
    assert np.array_equal(lv.lit[0, on_plane][~edge] == 1, ~shadowed[~edge])
    # a light below the plane is under every plane texel's horizon: skipped, counted
    lv2 = ts.light_visibility(g, np.array([[0.0, 0.0, -1.0]]), rc)
    assert np.all(lv2.lit[0, on_plane] == 0)
    assert lv2.stats["below_horizon"] == g.n_texels and lv2.stats["rays"] == 0
    # a grazing camera gets zero weight, a back-facing one FRONT = 0
    side = Camera("side", 512, 512, K, look_at([1.0, 0.0, 0.1], [0, 0, 0]))
    under = Camera("under", 512, 512, K, look_at([0.0, 0.0, -1.0], [0, 0, 0], up=(0, 1, 0)))
    vis2 = ts.visibility(g, [side, under], rc)
    assert np.all(vis2.weight(0)[on_plane] == 0.0)  # 84 deg off the normal
    assert not np.any(vis2.flags[1][on_plane] & ts.FRONT)
    # per-tile weights are the columns of the whole array (index arrays and slices)
    both = ts.visibility(g, [cam, side, under], rc)
    full = both.weight()
    pick = np.random.default_rng(0).choice(g.n_texels, 500, replace=False)
    assert full[:, on_plane].max() > 0
    np.testing.assert_array_equal(both.weight_at(pick), full[:, pick])
    np.testing.assert_array_equal(both.weight_at(slice(100, 900)), full[:, 100:900])


def test_soft_shadows_from_a_bar_cell():
    mesh, n_plane = occluder_scene()
    g = ts.bake(mesh, 256)
    rc = RayCaster(mesh)
    pts = ts.LightPoints(np.array([[0.0, 0.0, 0.5]]), np.array([[0.0, 0.0, -1.0]]),
                         np.array([[0.05, 0.0, 0.0]]), np.array([[0.0, 0.05, 0.0]]))
    hard = ts.light_visibility(g, pts, rc, samples=1)
    soft = ts.light_visibility(g, pts, rc, samples=16)
    assert soft.stats["rays"] == 16 * hard.stats["rays"]
    f = soft.fraction(0)[g.triangle < n_plane]
    assert f.max() == 1.0 and f.min() == 0.0
    penumbra = (f > 0) & (f < 1)
    assert penumbra.sum() > 0.2 * (f == 0).sum()  # a real penumbra around the umbra
    assert soft.lit.dtype == np.uint8 and soft.samples == 16
    # deterministic and independent of the chunking
    again = ts.light_visibility(g, pts, rc, samples=16, chunk=1000)
    assert np.array_equal(again.lit, soft.lit)
    # a texel behind the bar's emitting side is not lit
    back = ts.LightPoints(np.array([[0.0, 0.0, 0.5]]), np.array([[0.0, 0.0, 1.0]]), np.zeros((1, 3)), np.zeros((1, 3)))
    lb = ts.light_visibility(g, back, rc)
    assert np.all(lb.lit == 0) and lb.stats["rays"] == 0


# --- the tiny synthetic capture -------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from facelight_addon.io.capture import load_capture
    from facelight_addon.io.exr import read_exr
    from facelight_addon.io.obj import load_obj
    from facelight_addon.synth import run_synth

    out = tmp_path_factory.mktemp("texture_space") / "tiny"
    run_synth(out, preset="tiny", seed=0)
    cap = load_capture(out)
    mesh = load_obj(cap.path(cap.mesh))
    albedo = read_exr(cap.path("gt/diffuse.exr"))
    geom = ts.bake(mesh, albedo.shape[0])
    rc = RayCaster(mesh)
    vis = ts.visibility(geom, cap.cameras, rc)
    return cap, mesh, albedo, geom, rc, vis


def test_tiny_photo_samples_correlate_with_gt_albedo(tiny):
    cap, mesh, albedo, geom, rc, vis = tiny
    frame = cap.frame("all_on")
    obs = ts.sample_photos(geom, {k: cap.path(v) for k, v in frame.images.items()}, cap.cameras, vis)
    gt = geom.from_image(albedo)
    assert obs.nan_masked.sum() == 0 and not obs.missing
    assert np.all(np.isfinite(obs.values))
    for v, cam in enumerate(cap.cameras):
        ok = obs.valid[v] & (obs.weight[v] > 0.5)
        assert ok.sum() > 5000
        val, a = obs.values[v][ok], gt[ok]
        corr = [np.corrcoef(val[:, c], a[:, c])[0, 1] for c in range(3)]
        chroma = np.corrcoef(val[:, 0] / val[:, 1], a[:, 0] / a[:, 1])[0, 1]
        print(f"{cam.name}: {ok.sum()} texels, corr with GT albedo {np.round(corr, 3)}, R/G {chroma:.3f}")
        assert min(corr) > 0.6 and chroma > 0.85


def test_tiny_visibility_agrees_with_camera_rays(tiny):
    cap, mesh, albedo, geom, rc, vis = tiny
    for v, cam in enumerate(cap.cameras):
        seen = np.flatnonzero(vis.weight(v) > 0)
        p = geom.position[seen]
        hits = rc.intersect(np.broadcast_to(cam.center, p.shape), p - cam.center)
        same = hits.triangle == geom.triangle[seen]
        dist = np.linalg.norm(p - cam.center, axis=1)
        near = np.abs(hits.t - dist) < 1e-4  # a neighbour triangle at the same point (edges)
        agree = np.mean(same | near)
        # texels that face the camera, project into the image, and were found occluded: the
        # camera ray stops well before them
        occ = np.flatnonzero(((vis.flags[v] & (ts.FRONT | ts.IN_IMAGE)) == (ts.FRONT | ts.IN_IMAGE))
                             & ~(vis.flags[v] & ts.UNOCCLUDED).astype(bool))
        q = geom.position[occ]
        h2 = rc.intersect(np.broadcast_to(cam.center, q.shape), q - cam.center)
        blocked = np.mean(h2.t < np.linalg.norm(q - cam.center, axis=1) - 1e-4)
        print(f"{cam.name}: {len(seen)} seen, {agree:.5f} agree with camera rays; {len(occ)} occluded, "
              f"{blocked:.4f} blocked from the camera")
        assert agree > 0.999 and blocked > 0.99


def test_tiny_nan_pixels_mask_exactly_those_observations(tiny, tmp_path):
    from facelight_addon.io.exr import read_exr

    cap, mesh, albedo, geom, rc, vis = tiny
    frame = cap.frame("all_on")
    photos = {k: read_exr(cap.path(v)) for k, v in frame.images.items()}
    clean = ts.sample_photos(geom, photos, cap.cameras, vis)
    v = 0
    cam = cap.cameras[v]
    bad = photos[cam.name].copy()
    rng = np.random.default_rng(1)
    ys, xs = rng.integers(20, cam.height - 20, 40), rng.integers(20, cam.width - 20, 40)
    bad[ys, xs, rng.integers(0, 3, 40)] = np.nan
    bad[60:64, 50:55] = np.inf
    dirty = ts.sample_photos(geom, {**photos, cam.name: bad}, cap.cameras, vis)
    # expected: observations whose bilinear footprint (pixels with non-zero weight) holds a bad pixel
    nonfinite = ~np.all(np.isfinite(bad), axis=-1)
    seen = np.flatnonzero(clean.valid[v])
    pix = cam.project(geom.position[seen])
    x0, y0 = np.floor(pix[:, 0]).astype(int), np.floor(pix[:, 1]).astype(int)
    fx, fy = pix[:, 0] - x0, pix[:, 1] - y0
    hit = np.zeros(len(seen), bool)
    for dx, dy, w in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        xx, yy = np.minimum(x0 + dx, cam.width - 1), np.minimum(y0 + dy, cam.height - 1)
        hit |= (w > 0) & nonfinite[yy, xx]
    assert hit.sum() > 50
    assert np.array_equal(dirty.valid[v][seen], ~hit)
    assert dirty.nan_masked[v] == hit.sum() and dirty.nan_masked[1:].sum() == 0
    assert np.all(np.isfinite(dirty.values)) and np.all(dirty.values[v][seen[hit]] == 0)
    assert np.all(dirty.weight[v][seen[hit]] == 0)
    keep = seen[~hit]
    np.testing.assert_array_equal(dirty.values[v][keep], clean.values[v][keep])
    np.testing.assert_array_equal(dirty.values[1:], clean.values[1:])


def test_tiny_light_visibility_stats_for_the_plan(tiny):
    from facelight_addon.lights.model import load_lights

    cap, mesh, albedo, geom, rc, vis = tiny
    lights = load_lights(cap.path("gt/lights.json"))
    pts = ts.LightPoints.from_lights(lights)
    sub = np.arange(0, geom.n_texels, 7)
    lv = ts.light_visibility(geom, pts, rc, samples=1, texels=sub)
    s = lv.stats
    assert s["pairs"] == len(pts) * len(sub)
    assert s["rays"] + s["skipped_pairs"] == s["pairs"]
    assert 0 < s["below_horizon"] < s["pairs"]
    # every lit pair is above the geometric horizon, and the point is not occluded (direct check)
    P = np.repeat(np.arange(len(pts)), len(sub))
    T = np.tile(sub, len(pts))
    lit = lv.lit.ravel() > 0
    p = geom.position[T]
    fn = geom.face_normal[T].astype(float)
    d = pts.positions[P] - p
    assert np.all(np.einsum("ij,ij->i", fn, d)[lit] > 0)
    pick = np.flatnonzero(np.einsum("ij,ij->i", fn, d) > 0)[::13]
    o = rc.offset_points(p[pick], fn[pick])
    dd = pts.positions[P[pick]] - o
    occ = rc.occluded(o, dd, tfar=np.linalg.norm(dd, axis=1) - rc.epsilon)
    assert np.array_equal(occ, ~lit[pick])


def test_bake_1024_time_and_memory(tiny):
    cap, mesh, *_ = tiny
    tracemalloc.start()
    t0 = time.perf_counter()
    g = ts.bake(mesh, 1024)
    seconds = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    print(f"bake 1024^2: {seconds:.2f} s, {g.n_texels} texels, {g.bytes_per_texel():.0f} B/texel, "
          f"geometry {g.nbytes() / 2**20:.1f} MiB, peak {peak / 2**20:.1f} MiB; {g.stats['seconds']}")
    assert g.bytes_per_texel() == 97
    assert seconds < 120
    assert peak < 1.0 * 2**30


def test_tiles_of_texels_give_the_same_answers(tiny):
    cap, mesh, albedo, geom, rc, vis = tiny
    band = np.flatnonzero((geom.rows >= 100) & (geom.rows < 140))
    vt = ts.visibility(geom, cap.cameras, rc, texels=band)
    assert np.array_equal(vt.flags, vis.flags[:, band]) and np.array_equal(vt.cos_view, vis.cos_view[:, band])
    frame = cap.frame("pair00") if any(f.name == "pair00" for f in cap.frames) else cap.frames[-1]
    images = {k: cap.path(p) for k, p in frame.images.items()}
    full = ts.sample_photos(geom, images, cap.cameras, vis)
    tile = ts.sample_photos(geom, images, cap.cameras, vt)
    assert np.array_equal(tile.values, full.values[:, band]) and np.array_equal(tile.valid, full.valid[:, band])
    pts = ts.LightPoints.points([[0.3, -0.8, 0.2]])
    lf = ts.light_visibility(geom, pts, rc, samples=1)
    lt = ts.light_visibility(geom, pts, rc, samples=1, texels=band)
    assert np.array_equal(lt.lit, lf.lit[:, band])
