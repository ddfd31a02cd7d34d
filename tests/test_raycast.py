"""raycast.RayCaster against closed forms: a box (exact slab intersection), a tessellated sphere
(brute-force float64 ray-triangle and the true sphere within the chord error), occlusion,
tnear/tfar, self-intersection epsilon, batch shapes 0 / 1 / 1e6, bad input."""

import time

import numpy as np
import pytest

from facelight_addon.base.errors import FaceLightError
from facelight_addon.geometry.mesh import Mesh
from facelight_addon.geometry.raycast import EPSILON_SCALE, RayCaster


def box_mesh(lo, hi) -> Mesh:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    c = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    V = lo + c * (hi - lo)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    F = [(a, b, c_) for a, b, c_, d in quads] + [(a, c_, d) for a, b, c_, d in quads]
    F = np.array(F, dtype=np.int64)
    return Mesh(V, F, np.zeros((1, 2)), np.zeros_like(F))


def icosphere(subdiv=3, radius=1.0, center=(0, 0, 0)) -> Mesh:
    t = (1 + 5 ** 0.5) / 2
    V = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t], [0, 1, -t],
                  [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], float)
    F = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
                  [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5],
                  [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]])
    for _ in range(subdiv):
        e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(e, axis=0, return_inverse=True)
        mid = len(V) + inv.reshape(3, -1).T  # midpoints of edges 01, 12, 20
        V = np.concatenate([V, 0.5 * (V[uniq[:, 0]] + V[uniq[:, 1]])])
        a, b, c = F.T
        m01, m12, m20 = mid.T
        F = np.concatenate([np.stack(x, 1) for x in ((a, m01, m20), (b, m12, m01), (c, m20, m12), (m01, m12, m20))])
    V = V / np.linalg.norm(V, axis=1, keepdims=True) * radius + np.asarray(center, float)
    return Mesh(V, F.astype(np.int64), np.zeros((1, 2)), np.zeros_like(F))


def brute_force(mesh, o, d):
    """Nearest hit of each ray over all triangles, float64 Moller-Trumbore (small batches)."""
    A = mesh.vertices[mesh.faces[:, 0]]
    E1 = mesh.vertices[mesh.faces[:, 1]] - A
    E2 = mesh.vertices[mesh.faces[:, 2]] - A
    p = np.cross(d[:, None], E2[None])
    det = np.einsum("fj,rfj->rf", E1, p)
    inv = 1 / np.where(np.abs(det) > 1e-15, det, np.nan)
    s = o[:, None] - A[None]
    u = np.einsum("rfj,rfj->rf", s, p) * inv
    q = np.cross(s, E1[None])
    v = np.einsum("rj,rfj->rf", d, q) * inv
    t = np.einsum("fj,rfj->rf", E2, q) * inv
    ok = (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    t = np.where(ok, t, np.inf)
    k = np.argmin(t, axis=1)
    r = np.arange(len(o))
    return t[r, k], k, u[r, k], v[r, k]


def random_dirs(rng, n):
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def slab(o, d, lo, hi):
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - o) / d
        t2 = (hi - o) / d
    tmin = np.nanmax(np.minimum(t1, t2), axis=1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=1)
    hit = (tmax >= np.maximum(tmin, 0))
    t = np.where(tmin > 0, tmin, tmax)
    return np.where(hit, t, np.inf), hit


def test_box_matches_slab_intersection():
    lo, hi = np.array([10.0, -2.0, 3.0]), np.array([10.4, -1.7, 3.5])  # far from the origin
    rc = RayCaster(box_mesh(lo, hi))
    rng = np.random.default_rng(0)
    n = 20000
    o = (lo + hi) / 2 + rng.normal(size=(n, 3)) * 0.5
    target = lo + rng.uniform(-0.1, 1.1, (n, 3)) * (hi - lo)
    d = target - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    h = rc.intersect(o, d)
    t_ref, hit_ref = slab(o, d, lo, hi)
    # rays grazing an edge within float32 may go either way (hence not 100 %)
    inside_o = np.all((o > lo) & (o < hi), axis=1)
    clear = ~inside_o
    assert np.mean(h.hit[clear] == hit_ref[clear]) > 0.9995
    both = h.hit & hit_ref & clear
    assert both.sum() > 5000
    assert np.max(np.abs(h.t[both] - t_ref[both])) < 1e-12 * 20  # float64 refinement
    # hit points from barycentrics agree with o + t d
    pts = h.points(rc.mesh)
    assert np.max(np.abs(pts[both] - (o + h.t[:, None] * d)[both])) < 1e-11
    assert np.all(np.isinf(h.t[~h.hit])) and np.all(h.triangle[~h.hit] == -1)


def test_tessellated_sphere_matches_brute_force_and_true_sphere():
    mesh = icosphere(3, radius=0.12, center=(0.3, -0.2, 1.5))
    rc = RayCaster(mesh)
    rng = np.random.default_rng(1)
    n = 400
    o = np.array([0.3, -0.2, 1.5]) + random_dirs(rng, n) * 0.5
    d = (np.array([0.3, -0.2, 1.5]) + rng.normal(size=(n, 3)) * 0.06) - o
    h = rc.intersect(o, d)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t, k, u, v = brute_force(mesh, o, d)
    ref_hit = np.isfinite(t)
    assert np.array_equal(h.hit, ref_hit)
    assert np.max(np.abs(h.t[ref_hit] - t[ref_hit])) < 1e-13
    same = h.triangle == k
    assert same[ref_hit].mean() > 0.99  # others: a shared edge, same t
    assert np.max(np.abs(h.u[same & ref_hit] - u[same & ref_hit])) < 1e-9
    # against the true sphere: within the chord (sagitta) error of the tessellation
    c = np.array([0.3, -0.2, 1.5])
    oc = o - c
    b = np.einsum("ij,ij->i", d, oc)
    disc = b * b - (np.einsum("ij,ij->i", oc, oc) - 0.12 ** 2)
    t_true = -b - np.sqrt(np.maximum(disc, 0))
    edge = np.max(np.linalg.norm(mesh.vertices[mesh.faces[:, 0]] - mesh.vertices[mesh.faces[:, 1]], axis=1))
    sagitta = 0.12 - np.sqrt(0.12 ** 2 - (edge / np.sqrt(3)) ** 2)
    deep = disc > (0.1 ** 2)  # rays well inside the outline (no grazing)
    err = np.abs(h.t[deep] - t_true[deep])
    cos = np.abs(np.einsum("ij,ij->i", d[deep], (o[deep] + t_true[deep, None] * d[deep] - c) / 0.12))
    assert np.all(err <= sagitta / cos + 1e-12)


def test_occlusion_tfar_tnear_and_self_intersection():
    mesh = icosphere(3, radius=0.1)
    rc = RayCaster(mesh)
    assert rc.epsilon == pytest.approx(EPSILON_SCALE * np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
    o = np.array([[0, 0, 1.0], [0, 0, 1.0], [0, 0, 1.0], [0.5, 0, 1.0]])
    d = np.array([[0, 0, -1.0], [0, 0, -1.0], [0, 0, 1.0], [0, 0, -1.0]])
    occ = rc.occluded(o, d, tfar=np.array([2.0, 0.85, 5.0, 5.0]))
    assert occ.tolist() == [True, False, False, False]
    h = rc.intersect(o[:1], d[:1])
    assert h.t[0] == pytest.approx(0.9, abs=1e-3)
    # tnear past the front surface: the back surface comes next
    h2 = rc.intersect(o[:1], d[:1], tnear=1.0)
    assert h2.t[0] == pytest.approx(1.1, abs=1e-3)
    # rays leaving surface points outwards: started epsilon off the surface along the normal,
    # none hits its own triangle; tnear = epsilon along the ray is enough except at grazing
    # angles (the normal offset is then epsilon * cos), and 1e-3 epsilon is not enough
    rng = np.random.default_rng(2)
    n = 50000
    hv = rc.intersect(mesh.vertices.mean(0) + 0 * random_dirs(rng, n), random_dirs(rng, n))
    pts = hv.points(mesh)
    nrm = mesh.face_normals()[hv.triangle]
    out = random_dirs(rng, n)
    out = np.where((np.einsum("ij,ij->i", out, nrm) < 0)[:, None], -out, out)
    cos = np.einsum("ij,ij->i", out, nrm)
    assert not rc.occluded(pts, out, tnear=rc.epsilon)[cos > 0.01].any()
    assert not rc.occluded(rc.offset_points(pts, nrm), out).any()
    assert rc.occluded(rc.offset_points(pts, nrm, 1e-3), out).sum() > 100
    # inwards: everything hits the far side (closed mesh, no leaks through edges or vertices)
    assert rc.occluded(rc.offset_points(pts, nrm, -1.0), -out)[cos > 1e-3].all()


@pytest.mark.parametrize("n", [0, 1])
def test_small_batches_and_shapes(n):
    rc = RayCaster(box_mesh([-1, -1, -1], [1, 1, 1]))
    o = np.tile([0.0, 0.0, 5.0], (n, 1))
    d = np.tile([0.0, 0.0, -1.0], (n, 1))
    h = rc.intersect(o, d)
    assert h.t.shape == (n,) and h.hit.shape == (n,)
    assert np.all(h.t == 4.0)
    assert rc.occluded(o, d).shape == (n,)
    # broadcasting and batch shapes
    h2 = rc.intersect(np.array([0.0, 0.0, 5.0]), np.zeros((2, 3, 3)) + [0.0, 0.0, -2.0])
    assert h2.t.shape == (2, 3) and np.all(h2.t == 4.0)
    assert h2.interpolate(rc.mesh, rc.mesh.vertices).shape == (2, 3, 3)


def test_million_rays_chunked():
    rc = RayCaster(box_mesh([-1, -1, -1], [1, 1, 1]), chunk=300_000)
    rng = np.random.default_rng(3)
    n = 1_000_000
    o = rng.uniform(-0.9, 0.9, (n, 3))
    d = random_dirs(rng, n)
    t0 = time.perf_counter()
    h = rc.intersect(o, d)
    elapsed = time.perf_counter() - t0
    assert h.hit.all()  # from inside a closed box every ray hits
    t_ref, _ = slab(o, d, -np.ones(3), np.ones(3))
    assert np.max(np.abs(h.t - t_ref)) < 1e-9
    assert rc.occluded(o, d, tfar=t_ref * 0.999).sum() == 0
    assert elapsed < 20.0


def test_bad_input_and_empty_mesh():
    rc = RayCaster(box_mesh([-1, -1, -1], [1, 1, 1]))
    with pytest.raises(FaceLightError, match="zero length"):
        rc.intersect(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(FaceLightError, match="NaN"):
        rc.occluded(np.full((1, 3), np.nan), np.ones((1, 3)))
    with pytest.raises(FaceLightError, match=r"\(\.\.\., 3\)"):
        rc.intersect(np.zeros((2, 2)), np.ones((2, 2)))
    empty = RayCaster(Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 2)), np.zeros((0, 3), np.int64)))
    assert not empty.intersect(np.zeros((3, 3)), np.ones((3, 3))).hit.any()
    with pytest.raises(FaceLightError, match="out of range"):
        RayCaster(Mesh(np.zeros((3, 3)), np.array([[0, 1, 5]]), np.zeros((1, 2)), np.zeros((1, 3), np.int64)))
