"""envmap: Fibonacci directions (uniform, equal-area, on the frontal hemisphere), the baseline's
energy against analytic mirror renders (irradiance at the sphere centre vs the near lights'),
and the distant model's errors over a face growing like s/d (physics.md "Distant baseline")."""

import numpy as np
import pytest
from light_rig import RADIUS, rig_bars, rig_cameras

from facelight_addon.base.errors import FaceLightError
from facelight_addon.lights.envmap import (
    default_camera,
    distant_model_errors,
    envmap_from_mirror,
    envmap_from_points,
    fibonacci_hemisphere,
    frontal_axis,
    irradiance_env,
    irradiance_near,
    nearest_direction,
)
from facelight_addon.lights.model import BarLight, Lights
from facelight_addon.testing.mirror_render import render_mirror_sphere


def test_fibonacci_hemisphere_uniform():
    axis = np.array([0.3, -0.9, 0.2])
    axis /= np.linalg.norm(axis)
    d = fibonacci_hemisphere(450, axis)
    assert d.shape == (450, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    z = d @ axis
    assert z.min() > 0
    # equal area: a cap of height h holds the fraction h of the points (Archimedes)
    for h in (0.25, 0.5, 0.75):
        assert np.mean(z > 1 - h) == pytest.approx(h, abs=1.5 / 450)
    # cells (nearest-direction regions) of nearly equal solid angle: Monte Carlo over the hemisphere
    rng = np.random.default_rng(0)
    u = rng.normal(size=(200_000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    u = np.where((u @ axis < 0)[:, None], u - 2 * (u @ axis)[:, None] * axis, u)
    counts = np.bincount(nearest_direction(u, d), minlength=450)
    interior = z > 0.1  # rim cells are cut by the hemisphere's edge
    cv = counts[interior].std() / counts[interior].mean()
    assert cv < 0.08  # Monte Carlo noise alone is 0.047
    # neighbours evenly spaced: nearest-neighbour angles within a factor 1.5
    dots = d @ d.T
    np.fill_diagonal(dots, -1)
    nn = np.arccos(np.clip(dots.max(axis=1), -1, 1))
    assert nn.max() / nn.min() < 1.5
    with pytest.raises(FaceLightError):
        fibonacci_hemisphere(0)


@pytest.fixture(scope="module")
def rig():
    cams = rig_cameras(f=1300.0, size=(400, 400))
    rects = rig_bars()
    L = (1.0 + 0.5 * np.sin(np.arange(len(rects))))[:, None] * np.array([1.0, 0.9, 0.7])
    return cams, rects, L


def _dense_points(rects, L, n=400):
    pos = np.concatenate([r.sample_points(n) for r in rects])
    I = np.concatenate([np.tile(l * r.width * r.height / n, (n, 1)) for r, l in zip(rects, L)])
    nrm = np.concatenate([np.tile(r.normal, (n, 1)) for r in rects])
    return pos, I, nrm


def test_envmap_energy_matches_near_lights_at_the_centre(rig):
    cams, rects, L = rig
    axis = frontal_axis(cams, np.zeros(3))
    cam = default_camera(cams, np.zeros(3))
    assert not cam.cross_polarized
    assert cam.name == max((c for c in cams if not c.cross_polarized),
                           key=lambda c: float(c.center @ axis / np.linalg.norm(c.center))).name
    img = render_mirror_sphere(cam, np.zeros(3), RADIUS, rects, L, supersample=3, dtype=np.float64)
    pos, I, nrm = _dense_points(rects, L)
    normals = fibonacci_hemisphere(60, axis)
    normals = normals[normals @ axis > 0.5]  # surfaces within 60° of the frontal axis
    E_near = irradiance_near(np.zeros((len(normals), 3)), normals, pos, I, nrm)
    info = {}
    env = envmap_from_mirror(cam, img, np.zeros(3), RADIUS, axis=axis, parallax_distance=1.0, info=info)
    assert env.directions.shape == (450, 3) and env.intensities.shape == (450, 3)
    assert info["dropped_fraction"] == 0.0
    err = irradiance_env(normals, env) / E_near - 1
    assert np.abs(err).max() < 0.02  # measured 0.4 % (bars at 0.9-1.1 m, D = 1 m)
    # the naive map (rays treated as leaving the centre) holds more: (1 + ~R/2d)^2
    naive = envmap_from_mirror(cam, img, np.zeros(3), RADIUS, axis=axis)
    err_naive = irradiance_env(normals, naive) / E_near - 1
    assert 0.0 < err_naive.mean() < 0.06  # measured +1 to +3 %
    # the ideal distant model of the same lights agrees too
    ideal = envmap_from_points(pos, I, nrm, np.zeros(3), axis=axis)
    assert np.abs(irradiance_env(normals, ideal) / E_near - 1).max() < 0.02


def _lights_at(distance, seed=0):
    rects = rig_bars(distance=distance, seed=seed, tilt_deg=0.0)
    bars = []
    for i, r in enumerate(rects):
        p = r.sample_points(10)
        bars.append(BarLight(f"bar{i:02d}", r, p, np.full((10, 3), distance ** 2 * r.width * r.height / 10)))
    return Lights(np.zeros(3), RADIUS, bars)


def _face_disc(s, n=400):
    """Points over a disc of radius s facing -Y (the rig's front), normals towards -Y."""
    rng = np.random.default_rng(1)
    r = s * np.sqrt(rng.uniform(0, 1, n))
    a = rng.uniform(0, 2 * np.pi, n)
    x = np.stack([r * np.cos(a), np.zeros(n), r * np.sin(a)], axis=1)
    return x, np.tile([0.0, -1.0, 0.0], (n, 1))


def test_distant_errors_grow_like_s_over_d():
    """Ideal distant model of the same lights (seen from the centre) on a fine 5000-direction
    grid, so that binning (0.75° and ~1-1.7 % per bar with 450 cells) does not mask the
    scaling."""
    out = {}
    for s, d in [(0.05, 1.0), (0.1, 1.0), (0.2, 1.0), (0.1, 2.0)]:
        x, n = _face_disc(s)
        lights = _lights_at(d)
        fine = envmap_from_points(*lights.point_lights(), np.zeros(3), n_directions=5000, axis=(0, -1, 0))
        res = distant_model_errors(x, n, lights, fine)
        out[s, d] = (res["total"]["direction_error_deg_mean"], res["total"]["bar_irradiance_error_percent_rms"])
        # all bars on: the errors of opposite bars largely cancel
        assert res["total"]["irradiance_error_percent"]["rms"] < 0.5 * out[s, d][1] or s < 0.1
        assert len(res["bars"]) == 32
    ang = {k: v[0] for k, v in out.items()}
    irr = {k: v[1] for k, v in out.items()}
    # direction error ~ s/d: doubling s doubles it, doubling d halves it
    assert ang[0.2, 1.0] / ang[0.1, 1.0] == pytest.approx(2.0, rel=0.15)
    assert ang[0.1, 1.0] / ang[0.05, 1.0] == pytest.approx(2.0, rel=0.25)
    assert ang[0.1, 2.0] / ang[0.1, 1.0] == pytest.approx(0.5, rel=0.15)
    # magnitude: the mean offset over a disc of radius s is 2s/3; angles about that / d
    assert 0.4 < np.radians(ang[0.1, 1.0]) / (0.1 / 1.0) < 1.0
    # irradiance error ~ 2 s/d (inverse square), same scaling
    assert irr[0.2, 1.0] / irr[0.1, 1.0] == pytest.approx(2.0, rel=0.15)
    assert irr[0.1, 2.0] / irr[0.1, 1.0] == pytest.approx(0.5, rel=0.15)
    # rms over a disc facing the bars: 0.44 x 2 s/d measured (2 s/d is the worst case, a point
    # moved by s along the light direction)
    assert 0.3 < (irr[0.1, 1.0] / 100) / (2 * 0.1 / 1.0) < 1.0


def test_distant_errors_per_bar_fields_and_bad_input():
    x, n = _face_disc(0.08, 200)
    lights = _lights_at(1.0)
    res = distant_model_errors(x, n, lights)
    b = res["bars"]["bar03"]
    assert set(b) >= {"direction_error_deg", "irradiance_error_percent", "cells", "energy"}
    assert b["direction_error_deg"]["max"] >= b["direction_error_deg"]["mean"] > 0
    with pytest.raises(FaceLightError, match="normals"):
        distant_model_errors(x, n[:5], lights)
    with pytest.raises(FaceLightError, match="no unpolarized"):
        default_camera([c for c in rig_cameras() if c.cross_polarized], np.zeros(3))
