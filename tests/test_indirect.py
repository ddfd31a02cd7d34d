"""Texture-space indirect light (appearance.indirect): the fixed samples against closed forms.

The closed form: on the inside of a sphere of radius R, two points x, x' see each other with
cos(theta) cos(theta') / r^2 = 1 / (4 R^2) (the chord r = 2 R cos(theta), theta = theta'). So on a
hemispherical bowl
- every point's openness (the cosine-weighted share of its hemisphere that sees no mesh) is
  1 - (bowl area) / (4 pi R^2) = 1/2;
- the one-bounce indirect irradiance over pi that a point receives from radiance L(x') leaving
  the bowl is e = int L dA' / (4 pi R^2), the same at every point: L/2 for uniform L, and
  L0 (1/2 - a/4) for L = L0 (1 + a z'/R) with z' in [-R, 0] below the rim.
"""

from __future__ import annotations

import numpy as np
import pytest

from facelight_addon.appearance import indirect as ind
from facelight_addon.appearance import texels as ts
from facelight_addon.geometry.mesh import Mesh
from facelight_addon.geometry.raycast import RayCaster
from facelight_addon.optics import reflectance as rf

RADIUS = 0.05


def bowl_mesh(n_theta=48, n_phi=96, radius=RADIUS, lid=False) -> Mesh:
    """The inside of a hemisphere below z = 0 (normals towards the centre), UV (phi / 2 pi,
    theta / (pi / 2)) with a seam at phi = 0; `lid`: a small disc across part of the opening,
    facing down, whose UVs are one point (no texel: hits on it are off every chart)."""
    th = np.linspace(0.0, np.pi / 2, n_theta + 1)  # from the bottom (pole) to the rim
    ph = np.linspace(0.0, 2 * np.pi, n_phi + 1)
    T, P = np.meshgrid(th, ph, indexing="ij")
    V = np.stack([radius * np.sin(T) * np.cos(P), radius * np.sin(T) * np.sin(P), -radius * np.cos(T)], -1)
    UV = np.stack([P / (2 * np.pi), 0.02 + 0.96 * T / (np.pi / 2)], -1)
    idx = np.arange(V.shape[0] * V.shape[1]).reshape(V.shape[:2])
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    # winding so that the geometric normal points into the bowl (towards the centre)
    F = np.concatenate([np.stack([a, d, b], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    verts, uvs = V.reshape(-1, 3), UV.reshape(-1, 2)
    FU = F.copy()
    # drop the degenerate triangles at the pole (a row of identical vertices)
    e1 = verts[F[:, 1]] - verts[F[:, 0]]
    e2 = verts[F[:, 2]] - verts[F[:, 0]]
    ok = np.linalg.norm(np.cross(e1, e2), axis=1) > 1e-14
    F, FU = F[ok], FU[ok]
    if lid:
        k = len(verts)
        ring = np.linspace(0, 2 * np.pi, 17)[:-1]
        lv = np.concatenate([[[0.3 * radius, 0.0, -0.2 * radius]],
                             np.stack([0.3 * radius + 0.25 * radius * np.cos(ring), 0.25 * radius * np.sin(ring),
                                       np.full(16, -0.2 * radius)], -1)])
        verts = np.concatenate([verts, lv])
        lf = np.array([[k, k + 1 + (i + 1) % 16, k + 1 + i] for i in range(16)])  # facing -z (down into the bowl)
        uvs = np.concatenate([uvs, [[0.5, 0.005]]])
        F = np.concatenate([F, lf])
        FU = np.concatenate([FU, np.full_like(lf, len(uvs) - 1)])
    return Mesh(verts.astype(np.float64), F.astype(np.int64), uvs.astype(np.float64), FU.astype(np.int64))


@pytest.fixture(scope="module")
def bowl():
    mesh = bowl_mesh()
    geom = ts.bake(mesh, 256)
    return mesh, geom, RayCaster(mesh)


def _inner(geom, margin=0.12):
    """Texels away from the rim and the pole (faceting and the pole's fan there)."""
    v = geom.uv()[:, 1]
    return np.flatnonzero((v > 0.02 + margin) & (v < 0.98 - margin))


def test_bowl_normals_point_inwards(bowl):
    mesh, geom, _ = bowl
    assert np.all(np.einsum("ij,ij->i", geom.normal, -geom.position) > 0)
    assert np.allclose(np.linalg.norm(geom.position, axis=1), RADIUS, rtol=2e-3)


def test_openness_of_a_hemispherical_bowl_is_one_half(bowl):
    mesh, geom, rc = bowl
    tex = _inner(geom)[::7]
    op = ind.openness(geom, rc, tex, n_rays=64, seed=1)
    assert op.shape == tex.shape and np.all(np.isfinite(op))
    assert abs(op.mean() - 0.5) < 0.01, op.mean()
    # a flat open plane: openness 1
    assert np.all((op > 0.25) & (op < 0.75))


def _uniform_sources(samples, value):
    src = ind.SourceRadiance(samples, 10 ** 6, 1)
    src.irr[:] = value
    src.known[:] = True
    return src


def _e_of(samples, geom, L, rows=None):
    """The indirect irradiance over pi (T, F, 3) of the samples' texels (no observations: e only)."""
    from facelight_addon.appearance.terms import Terms
    rows = np.arange(samples.n_texels) if rows is None else rows
    T = len(rows)
    empty = np.zeros(0, np.int64)
    terms = Terms(empty, empty, np.zeros(T + 1, np.int64), np.zeros((0, 3)), np.zeros((0, L.shape[1], 3, 3), np.float32),
                  np.zeros((0, L.shape[1], 3), np.float32), np.zeros((0, L.shape[1]), np.float32),
                  np.zeros((T, 0, 3), np.float32), np.zeros((T, 0), np.float32), np.zeros((0, 3)),
                  np.zeros((0, 0), np.float32))
    n = geom.normal[samples.texels[rows]]
    _, _, e = ind.indirect_terms(samples, rows, n, n, terms, np.zeros(0, bool), np.zeros(0), rf.make_lobe("ggx", 0.45),
                                 1.0, L)
    return e


@pytest.mark.parametrize("slope", [0.0, 1.0])
def test_one_bounce_irradiance_converges_to_the_closed_form(bowl, slope):
    """e = L0 (1/2 - a/4) at every texel; the per-texel error falls as the rays grow (~1/sqrt N)."""
    mesh, geom, rc = bowl
    tex = _inner(geom)[::11]
    expect = 0.5 - slope / 4.0
    errs = []
    for n_rays in (4, 16, 64, 256):
        s = ind.cast_samples(geom, mesh, rc, tex, n_rays, seed=3)
        z = geom.position[s.sources, 2] / RADIUS  # in [-1, 0]
        L = np.repeat((1.0 + slope * z)[:, None, None], 3, axis=2).astype(np.float32)  # (S, 1, 3)
        e = _e_of(s, geom, L)[:, 0, 0]
        assert np.all(np.isfinite(e))
        errs.append((abs(e.mean() - expect), float(np.sqrt(np.mean((e - expect) ** 2)))))
        # the pole's fan and the rim: a few hits whose bilinear texels are all off the chart
        assert s.stats["own_triangle"] == 0 and s.stats["off_chart"] <= 1e-3 * s.stats["rays"]
    mean_err, rms = zip(*errs)
    assert mean_err[-1] < 0.01 * expect + 0.002, errs  # the faceted bowl's bias: below 1 %
    assert rms[0] > rms[1] > rms[2] > rms[3], rms
    assert rms[3] < 0.25 * rms[1], rms  # 16x the rays: ~1/4 of the error
    assert rms[3] < 0.05 * max(expect, 0.25)


def test_rays_that_leave_the_mesh_carry_nothing():
    """A flat open plane: every ray leaves, the irradiance is exactly 0."""
    V = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float) * 0.05
    mesh = Mesh(V, np.array([[0, 1, 2], [0, 2, 3]]), (V[:, :2] / 0.1 + 0.5), np.array([[0, 1, 2], [0, 2, 3]]))
    geom = ts.bake(mesh, 256)
    rc = RayCaster(mesh)
    tex = np.arange(0, geom.n_texels, 97)
    s = ind.cast_samples(geom, mesh, rc, tex, 16)
    assert s.stats["hits"] == 0 and s.stats["left_mesh"] + s.stats["below_surface"] == s.stats["rays"]
    assert np.all(s.weight == 0) and len(s.sources) == 0
    assert np.all(ind.openness(geom, rc, tex, 16) == 1.0)
    e = _e_of(s, geom, np.zeros((0, 1, 3), np.float32))
    assert np.all(e == 0)


def test_degenerate_hits_give_no_nan():
    """Hits on a lid whose UVs are one point (off every chart) carry nothing; texels on the UV
    seam (u = 0 / 1) get their bilinear texels from their own side of the seam only; a ray
    caster that starts rays below the surface makes every ray hit its own triangle first."""
    mesh = bowl_mesh(lid=True)
    geom = ts.bake(mesh, 256)
    rc = RayCaster(mesh)
    tex = _inner(geom)[::5]
    s = ind.cast_samples(geom, mesh, rc, tex, 16, seed=2)
    assert s.stats["off_chart"] > 0
    assert np.all(np.isfinite(s.weight)) and np.all(s.weight >= 0)
    tot = s.weight.sum(axis=2)
    assert np.allclose(tot[tot > 0], 1.0, atol=1e-5)
    # every valid corner lies near its hit: no corner across the seam (u = 0 and u = 1 are 2 pi R apart
    # in UV but touch in 3D; the far side of the UV square is far in 3D only where it is another chart)
    L = np.ones((len(s.sources), 1, 3), np.float32)
    e = _e_of(s, geom, L)
    assert np.all(np.isfinite(e)) and np.all(e >= 0) and np.all(e <= 1.0 + 1e-6)
    # seam texels: the columns next to u = 0 and u = 1
    seam = np.flatnonzero((geom.cols == 0) | (geom.cols == geom.resolution - 1))
    seam = seam[(geom.uv()[seam, 1] > 0.2) & (geom.uv()[seam, 1] < 0.8)]
    corners, w = ind.hit_corners(geom, mesh, geom.triangle[seam].astype(np.int64),
                                 geom.barycentric[seam, 0].astype(np.float64),
                                 geom.barycentric[seam, 1].astype(np.float64), geom.position[seam])
    ok = corners >= 0
    assert np.all(ok.any(axis=1))
    d = np.linalg.norm(geom.position[np.maximum(corners, 0)] - geom.position[seam][:, None], axis=2)
    assert np.all(d[ok] < 4e-3 * geom.stretch[seam].max())
    # rays started below the surface: each hits its own triangle first, which carries nothing
    below = RayCaster(mesh, epsilon=-1e-4)
    s2 = ind.cast_samples(geom, mesh, below, tex[:50], 8)
    assert s2.stats["own_triangle"] > 0
    assert np.all(np.isfinite(s2.weight))
    e2 = _e_of(s2, geom, np.ones((len(s2.sources), 1, 3), np.float32))
    assert np.all(np.isfinite(e2))


def test_specular_albedo_is_a_dielectrics():
    """a_s of GGX at skin's roughness with IOR 1.4: between F0 (0.028) and the hemispherical
    Fresnel average (0.09); 0 without reflection (IOR 1)."""
    a = ind.specular_albedo(rf.make_lobe("ggx", 0.45), 1.4)
    assert 0.028 < a < 0.09
    assert ind.specular_albedo(rf.make_lobe("ggx", 0.45), 1.0) == pytest.approx(0.0, abs=1e-12)
