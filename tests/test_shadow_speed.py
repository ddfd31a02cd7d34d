"""texture_space.light_visibility (batched over light points, threaded) against a plain per-pair
loop on a small scene: a plane under a box, point lights and bar cells, samples 1 and 4, lights in
the texels' plane and bars edge-on (exact-zero tests). Bit for bit: the same lit counts and stats.
Also the pieces it relies on: `_norm3` = numpy's row norm, `RayCaster.occluded_f32` = `occluded`."""

from __future__ import annotations

import dataclasses
import math
import threading

import numpy as np
import pytest

from facelight_addon.appearance import texels as ts
from facelight_addon.appearance.texels import shadows
from facelight_addon.base.errors import FaceLightError
from facelight_addon.geometry.mesh import Mesh
from facelight_addon.geometry.raycast import RayCaster


def _quads_mesh(quads, uv_boxes) -> Mesh:
    """Mesh of planar quads (4 corners, counter-clockwise seen from the front), each on its own UV box."""
    V, F, UV = [], [], []
    for q, (u0, v0, u1, v1) in zip(quads, uv_boxes):
        k = len(V)
        V += [list(c) for c in q]
        UV += [[u0, v0], [u1, v0], [u1, v1], [u0, v1]]
        F += [[k, k + 1, k + 2], [k, k + 2, k + 3]]
    F = np.array(F, np.int64)
    return Mesh(np.array(V, float), F, np.array(UV, float), F.copy())


def plane_under_a_box() -> Mesh:
    """Plane z = 0 over [-0.1, 0.1]^2 (UV chart left), the box [-0.03, 0.03] x [-0.02, 0.02] x [0.03, 0.06]
    (six charts right). Axis-aligned faces: every horizon test's dot product is exact."""
    x0, x1, y0, y1, z0, z1 = -0.03, 0.03, -0.02, 0.02, 0.03, 0.06
    quads = [
        [(-0.1, -0.1, 0), (0.1, -0.1, 0), (0.1, 0.1, 0), (-0.1, 0.1, 0)],  # plane, +z
        [(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)],  # top, +z
        [(x0, y1, z0), (x1, y1, z0), (x1, y0, z0), (x0, y0, z0)],  # bottom, -z
        [(x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1)],  # +x
        [(x0, y1, z0), (x0, y0, z0), (x0, y0, z1), (x0, y1, z1)],  # -x
        [(x1, y1, z0), (x0, y1, z0), (x0, y1, z1), (x1, y1, z1)],  # +y
        [(x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1)],  # -y
    ]
    boxes = [(0.02, 0.02, 0.48, 0.98)] + [(0.55 + 0.22 * (i % 2), 0.03 + 0.16 * (i // 2), 0.75 + 0.22 * (i % 2),
                                           0.17 + 0.16 * (i // 2)) for i in range(6)]
    return _quads_mesh(quads, boxes)


def scene_lights() -> ts.LightPoints:
    """Bar cells around and above, a bare point light, one light in the plane z = 0 (exact-zero horizon
    tests), and bars edge-on to some texels (exact-zero bar tests)."""
    pos = np.array([[0.0, 0.0, 0.3], [0.12, 0.05, 0.2], [-0.15, -0.1, 0.12], [0.05, 0.0, 0.09],
                    [0.3, 0.0, 0.0], [0.0, 0.0, 0.25], [0.0, 0.1, 0.15], [0.08, -0.2, 0.1]])
    nrm = np.array([[0.0, 0.0, -1.0], [-0.6, 0.0, -0.8], [0.6, 0.0, -0.8], [0.0, 0.0, 0.0],
                    [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, -0.6, -0.8], [0.0, 1.0, 0.0]])
    cu = np.zeros((8, 3))
    cv = np.zeros((8, 3))
    for i in (0, 1, 2, 5, 6, 7):
        cu[i] = [0.02, 0.0, 0.0] if i != 5 else [0.0, 0.02, 0.0]
        cv[i] = [0.0, 0.015, 0.0] if i != 7 else [0.0, 0.0, 0.015]
    return ts.LightPoints(pos, nrm, cu, cv, [f"l{i}" for i in range(8)])


def reference(geom, pts, rc, S, texels):
    """The definition, one (light, texel) pair at a time: skip below the horizon / behind the bar,
    else `S` rays (1 for a point without a cell) to the cell's sample points, one `occluded` call."""
    pattern, cell = shadows._sample_pattern(S)
    eps = rc.epsilon
    P, n = len(pts), len(texels)
    lit = np.zeros((P, n), np.uint8)
    stats = {"below_horizon": 0, "behind_light": 0, "rays": 0, "occluded_rays": 0}
    skipped = [0] * P
    O, D, T, owner = [], [], [], []
    for li in range(P):
        L, N, cu, cv = (np.asarray(a[li], float) for a in (pts.positions, pts.normals, pts.cell_u, pts.cell_v))
        point = S == 1 or not (np.any(cu != 0) or np.any(cv != 0))
        for j, t in enumerate(texels):
            p = geom.position[t]
            fn = geom.face_normal[t].astype(float)
            d = L - p
            if not fn[0] * d[0] + fn[1] * d[1] + fn[2] * d[2] > 0.0:
                stats["below_horizon"] += 1
                skipped[li] += 1
                continue
            if np.any(N != 0) and not N[0] * d[0] + N[1] * d[1] + N[2] * d[2] < 0.0:
                stats["behind_light"] += 1
                skipped[li] += 1
                continue
            o = p + eps * fn
            if point:
                targets = [L]
            else:
                jitter = (np.mod(float(t) * np.array(shadows._R2), 1.0) - 0.5) * cell
                targets = []
                for q in range(S):
                    st = np.mod((pattern[q] + jitter) * 2.0 - 1.0 + 1.0, 2.0) - 1.0
                    targets.append(L + st[0] * cu + st[1] * cv)
            w = S // len(targets)  # a point without a cell: one ray stands for all S
            lit[li, j] = S
            for target in targets:
                dd = target - o
                dist = math.sqrt(dd[0] * dd[0] + dd[1] * dd[1] + dd[2] * dd[2])
                stats["rays"] += 1
                if dist > 2 * eps:
                    O.append(o)
                    D.append(dd)
                    T.append(max(dist - eps, 0.0))
                    owner.append((li, j, w))
                else:  # too short to cast: occluded
                    stats["occluded_rays"] += 1
                    lit[li, j] -= w
    occ = rc.occluded(np.array(O).reshape(-1, 3), np.array(D).reshape(-1, 3), tfar=np.array(T))
    for (li, j, w), c in zip(owner, occ):
        if c:
            lit[li, j] -= w
            stats["occluded_rays"] += 1
    stats["skipped_per_light"] = skipped
    return lit, stats


@pytest.fixture(scope="module")
def scene():
    """Geometry, ray caster, lights and ~1000 texels spread over the plane and the box (the reference
    loop is slow)."""
    mesh = plane_under_a_box()
    geom = ts.bake(mesh, 256)
    rc = RayCaster(mesh)
    on_plane = np.flatnonzero(geom.triangle < 2)
    on_box = np.flatnonzero(geom.triangle >= 2)
    # a bar edge-on to a row of texels of the box's +x face: its normal . (L - p) is exactly 0 there
    px = np.flatnonzero((geom.triangle == 6) | (geom.triangle == 7))
    z = geom.position[px[len(px) // 2], 2]
    edge_on = px[geom.position[px, 2] == z]
    lights = scene_lights()
    lights = ts.LightPoints(np.vstack([lights.positions, [0.1, 0.0, z]]), np.vstack([lights.normals, [0, 0, -1.0]]),
                            np.vstack([lights.cell_u, np.zeros(3)]), np.vstack([lights.cell_v, np.zeros(3)]))
    tex = np.unique(np.concatenate([on_plane[::41], on_box[::23], edge_on]))
    return geom, rc, lights, tex, edge_on


def _same_stats(lv, ref_stats):
    for k, v in ref_stats.items():
        assert lv.stats[k] == v, k
    assert lv.stats["skipped_pairs"] == ref_stats["below_horizon"] + ref_stats["behind_light"]
    assert lv.stats["pairs"] == lv.lit.size and lv.stats["samples"] == lv.samples


@pytest.mark.parametrize("samples", [1, 4])
def test_light_visibility_equals_the_per_pair_reference(scene, samples):
    geom, rc, pts, tex, edge_on = scene
    ref_lit, ref_stats = reference(geom, pts, rc, samples, tex)
    lv = ts.light_visibility(geom, pts, rc, samples, texels=tex)
    assert np.array_equal(lv.lit, ref_lit)
    _same_stats(lv, ref_stats)
    # the scene exercises what it should: shadows, penumbrae, skipped pairs of both kinds, exact zeros
    s = lv.stats
    assert s["below_horizon"] > 0 and s["behind_light"] > 0 and s["occluded_rays"] > 0
    assert np.any((lv.lit > 0) & (lv.lit < samples)) == (samples > 1)
    on_plane = geom.triangle[tex] < 2
    assert on_plane.sum() > 500 and (~on_plane).sum() > 300
    assert np.all(lv.lit[4, on_plane] == 0)  # the light in the plane: never above the plane's horizon
    edge = np.isin(tex, edge_on)
    assert edge.sum() >= 3 and np.all(lv.lit[8, edge] == 0)  # the edge-on bar: behind, exactly
    assert np.any(lv.lit[8, geom.position[tex, 2] < geom.position[edge_on[0], 2]] > 0)
    # a subset of texels in any order (tiles): the same columns
    sub = np.arange(len(tex))[::-3]
    lt = ts.light_visibility(geom, pts, rc, samples, texels=tex[sub])
    assert np.array_equal(lt.lit, ref_lit[:, sub])


@pytest.mark.parametrize("samples", [1, 4])
def test_light_visibility_does_not_depend_on_blocks_threads_or_chunks(scene, samples, monkeypatch):
    geom, rc, pts, tex, _ = scene
    base = ts.light_visibility(geom, pts, rc, samples, texels=tex, threads=1)
    monkeypatch.setattr(shadows, "_SHADOW_BLOCK_RAYS", 97)  # blocks of a few texels, many work units
    for threads, chunk in ((1, ts.TEXEL_CHUNK), (3, ts.TEXEL_CHUNK), (3, 211 * samples), (2, 7)):
        lv = ts.light_visibility(geom, pts, rc, samples, texels=tex, threads=threads, chunk=chunk)
        assert np.array_equal(lv.lit, base.lit), (threads, chunk)
        assert {k: v for k, v in lv.stats.items() if k != "seconds"} == \
            {k: v for k, v in base.stats.items() if k != "seconds"}


@pytest.mark.parametrize("samples", [1, 4])
def test_visibility_without_the_dot_sign_shortcut_is_the_reference(scene, samples, monkeypatch):
    """With no dot product's sign trusted, every horizon test goes to einsum and every bar test to the
    matrix-vector product over the chunk (the path without the shortcut): still the reference."""
    geom, rc, pts, tex, _ = scene
    tex = tex[::2]
    ref_lit, ref_stats = reference(geom, pts, rc, samples, tex)
    monkeypatch.setattr(shadows, "_DOT_SIGN_TOL", 1e300)
    lv = ts.light_visibility(geom, pts, rc, samples, texels=tex, threads=2)
    assert np.array_equal(lv.lit, ref_lit)
    _same_stats(lv, ref_stats)


def test_a_nan_light_is_below_every_horizon_and_nan_texels_raise(scene):
    geom, rc, *_ = scene
    bad = ts.LightPoints.points([[np.nan, 0.0, 0.2], [0.0, 0.0, 0.2]])
    lv = ts.light_visibility(geom, bad, rc)
    assert np.all(lv.lit[0] == 0) and lv.stats["skipped_per_light"][0] == geom.n_texels
    ok = ts.light_visibility(geom, ts.LightPoints.points([[0.0, 0.0, 0.2]]), rc)
    assert np.array_equal(lv.lit[1], ok.lit[0])
    # an infinite texel position in front of a light: the ray check of RayCaster.occluded
    pos = geom.position.copy()
    pos[0] = [0.0, 0.0, -np.inf]
    g2 = dataclasses.replace(geom, position=pos)
    with pytest.raises(FaceLightError, match="NaN/inf"):
        ts.light_visibility(g2, ts.LightPoints.points([[0.0, 0.0, 0.2]]), rc, texels=[0, 1])


def test_norm3_is_numpys_row_norm():
    """Both fast row norms (shadow rays, RayCaster's direction normalization) are np.linalg.norm."""
    from facelight_addon.geometry.raycast import _row_norms, norm3

    rng = np.random.default_rng(3)
    for shape in ((100003, 3), (5000, 4, 3), (7, 1, 3)):
        a = rng.normal(size=shape) * np.exp(rng.uniform(-20, 20, size=shape[:-1] + (1,)))
        want = np.linalg.norm(a, axis=-1)
        assert np.array_equal(norm3(a[..., 0], a[..., 1], a[..., 2]), want)
        flat = a.reshape(-1, 3)
        assert np.array_equal(_row_norms(flat), want.reshape(-1))
        assert np.array_equal(_row_norms(np.asfortranarray(flat)), want.reshape(-1))


def test_occluded_f32_is_occluded_and_thread_safe(scene):
    geom, rc, *_ = scene
    rng = np.random.default_rng(5)
    n = 20000
    o = rng.uniform(-0.12, 0.12, size=(n, 3)) * [1, 1, 0.5] + [0, 0, 0.08]
    d = rng.normal(size=(n, 3))
    tfar = rng.uniform(0.0, 0.3, size=n)
    want = rc.occluded(o, d, tfar=tfar)
    assert 0 < want.sum() < n
    start = (o - rc.offset).astype(np.float32)
    u = (d / np.linalg.norm(d, axis=1)[:, None]).astype(np.float32)
    t32 = tfar.astype(np.float32)
    assert np.array_equal(rc.occluded_f32(start, u, t32), want)
    small = RayCaster(rc.mesh, chunk=777)  # several Embree calls
    assert np.array_equal(small.occluded_f32(start, u, t32), want)
    assert rc.occluded_f32(start[:0], u[:0], t32[:0]).shape == (0,)
    out = [None] * 4

    def work(i):
        out[i] = small.occluded_f32(start, u, t32)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(np.array_equal(x, want) for x in out)


def test_mod2_is_numpys_mod_on_the_sample_offsets():
    rng = np.random.default_rng(11)
    x = np.concatenate([rng.uniform(-2.0, 4.0, 200000), [-2.0, -1e-17, -5e-324, -0.0, 0.0, 1e-17, 2.0 - 1e-16,
                                                         2.0, 2.0 + 4e-16, 4.0 - 4e-16],
                        np.nextafter(0.0, -1.0) * np.arange(1, 50), 2.0 - np.arange(1, 50) * 2.0 ** -52])
    want = np.mod(x, 2.0)
    got = shadows._mod2(x)
    assert np.array_equal(got, want)  # equal values (a -0.0 where numpy has +0.0 is fine: then - 1.0)
    assert np.array_equal(got - 1.0, want - 1.0)
    assert shadows._mod2(np.array([-1e-17]))[0] == 2.0  # rounded up to 2.0, as numpy does, not wrapped to 0
