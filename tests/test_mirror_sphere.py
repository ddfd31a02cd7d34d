"""Mirror-sphere geometry against the law of reflection and exact projections."""

import numpy as np
import pytest

from facelight_addon.base.errors import FaceLightError
from facelight_addon.geometry.camera import Camera, look_at
from facelight_addon.lights.mirror_sphere import (
    fit_circle,
    mirror_points,
    outline_pixels,
    project_reflection,
    ray_sphere,
    reflect,
    reflected_rays,
    silhouette_circle,
)

C = np.array([0.01, 0.02, 0.0])
R = 0.05


def camera(eye=(0.3, -0.8, 0.2)):
    return Camera("a", 1000, 800, [[3000, 0, 499.5], [0, 3000, 399.5], [0, 0, 1]], look_at(eye, C),
                  distortion=[-0.05, 0.01, 0.0005, -0.0003, 0.0])


def points(n=3000, seed=1):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, 3))
    X *= rng.uniform(0.2, 5.0, (n, 1)) / np.linalg.norm(X, axis=1, keepdims=True)
    return C + X


def test_ray_sphere_and_reflect():
    o = np.array([[0.0, -1.0, 0.0]])
    d = np.array([[0.0, 1.0, 0.0]])
    t, hit = ray_sphere(o, d, [0, 0, 0], 0.1)
    assert hit[0] and t[0] == pytest.approx(0.9)
    t, hit = ray_sphere(o, np.array([[1.0, 0.0, 0.0]]), [0, 0, 0], 0.1)
    assert not hit[0] and np.isnan(t[0])
    np.testing.assert_allclose(reflect(np.array([[1.0, -1.0, 0]]) / np.sqrt(2), np.array([[0, 1.0, 0]])),
                               [[1 / np.sqrt(2), 1 / np.sqrt(2), 0]])


def test_mirror_points_obey_law_of_reflection():
    cam = camera()
    X = points()
    P, valid = mirror_points(cam.center, C, R, X)
    n = (P - C) / R
    np.testing.assert_allclose(np.linalg.norm(P - C, axis=1), R, rtol=1e-12)
    u = cam.center - P
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = X - P
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    cos_in = np.einsum("ij,ij->i", u, n)
    cos_out = np.einsum("ij,ij->i", v, n)
    assert valid.mean() > 0.5
    np.testing.assert_allclose(cos_in[valid], cos_out[valid], atol=1e-12)
    # coplanar: n lies in the plane of u and v
    assert np.abs(np.einsum("ij,ij->i", np.cross(u, v), n))[valid].max() < 1e-12
    # points hidden behind the sphere's silhouette are flagged, not returned as visible
    assert np.all(cos_in[valid] > 0)


def test_projected_reflections_trace_back_to_the_points():
    cam = camera()
    X = points()
    uv, ok = project_reflection(cam, C, R, X)
    assert ok.sum() > 500
    p, n, d, hit = reflected_rays(cam, uv[ok], C, R)
    assert hit.all()
    w = X[ok] - p
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    ang = np.arctan2(np.linalg.norm(np.cross(w, d), axis=1), np.einsum("ij,ij->i", w, d))
    # grazing reflections amplify round-off; away from the rim the agreement is ~1e-12 rad
    cos_in = -np.einsum("ij,ij->i", cam.rays(uv[ok])[1], n)
    assert np.max(ang[cos_in > 0.1]) < 1e-10
    assert np.max(ang) < 1e-9


def test_outline_is_the_tangent_cone():
    cam = camera()
    cc, axis, r = silhouette_circle(cam.center, C, R)
    uv = outline_pixels(cam, C, R, n=64)
    o, d = cam.rays(uv)
    # each outline ray touches the sphere: distance from the centre to the ray equals R
    dist = np.linalg.norm(np.cross(C - o, d), axis=1)
    np.testing.assert_allclose(dist, R, rtol=1e-9)
    centre, rad = fit_circle(uv)
    assert rad == pytest.approx(3000 * R / np.linalg.norm(cam.center - C), rel=0.05)


def test_camera_inside_sphere_is_refused():
    with pytest.raises(FaceLightError, match="inside the mirror sphere"):
        mirror_points(C, C, R, points(5))
