"""Each bar's predicted errors (lights.solve.bar_uncertainty, lights.json `uncertainty`) against the
errors it actually has over repeated corner noise, and the normal prior's share of its tilt.

The world is facelight_addon.testing.rigs: 8 bars 5 cm wide at 0.9-1.2 m, 12 views, the sphere
imaged at 40-160 px, corner noise 0.2-0.5 px."""

import numpy as np
import pytest

from facelight_addon.bench.lights import rectangle_errors
from facelight_addon.lights.solve import PRIOR_HELD_SHARE, CornerObservations, LightFitOptions, fit_lights
from facelight_addon.testing.rigs import RigSpec, annotations, make_rig

BARS = [0, 1, 6, 7, 18, 19, 28, 29]
SIGMA_PX = 0.5


def _unit(v):
    return v / np.linalg.norm(v)


def _fit(rig, seed, sigma_px=SIGMA_PX, **options):
    ann = annotations(rig, sigma_px, seed=seed)
    obs = CornerObservations.from_annotations(ann["corners"], rig.cameras, rig.names)
    return fit_lights(rig.cameras, rig.names, rig.sizes, rig.sphere_radius, obs, ann.get("sphere", {}),
                      options=LightFitOptions(**options))


@pytest.mark.slow
def test_predicted_corner_and_normal_errors_match_the_scatter():
    """Without the prior (so the truth's own tilts cannot flatter it), over 6 draws of 0.2 px
    corner noise on 8 bars (sphere at 160 px, where the errors are small enough to be linear: at
    85 px and 0.5 px the fit under-predicts by 20-30 %), the RMS of the corners', the centres'
    depths' and the normals' errors is within a factor 1.25 of the RMS the fit predicts (measured
    0.96-1.04). Fails with a covariance off by the noise's scale (corners in px, not in
    sigmas) or carried to the wrong corners."""
    rig = make_rig(RigSpec(tilt_deg=3.0, sphere_image_radius_px=160.0)).subset(None, BARS)
    truth = dict(zip(rig.names, rig.rects))
    act_c, pred_c, act_n, pred_n, act_d, pred_d = [], [], [], [], [], []
    c = rig.sphere_center
    for seed in range(6):
        fit = _fit(rig, 10 + seed, sigma_px=0.2, normal_prior_deg=None)
        err = rectangle_errors(fit.rectangles, truth)
        for n in rig.names:
            u = fit.uncertainty[n]
            act_c.append(1e3 * err[n]["corner_rms_m"])
            pred_c.append(u["corner_mm"])
            act_n.append(err[n]["normal_deg"])
            pred_n.append(u["normal_deg"])
            assert u["normal_prior_share"] == 0.0 and u["normal_data_only_deg"] == pytest.approx(u["normal_deg"])
            act_d.append(1e3 * abs(np.dot(fit.rectangles[n].center - truth[n].center, _unit(truth[n].center - c))))
            pred_d.append(u["depth_mm"])
    ratio = {k: float(np.sqrt(np.mean(np.square(a)) / np.mean(np.square(b))))
             for k, a, b in (("corner", act_c, pred_c), ("depth", act_d, pred_d), ("normal", act_n, pred_n))}
    # a normal's error is the length of a 2-D error: its RMS is sqrt(2) x the per-tilt sigma
    ratio["normal"] /= np.sqrt(2)
    assert all(1 / 1.25 < r < 1.25 for r in ratio.values()), ratio


def test_the_prior_share_of_a_normal_falls_as_the_reflections_widen():
    """With the default prior (5°), the prior's share of each bar's tilt is higher on a sphere
    imaged at 40 px than at 160 px, where the reflections are 4x wider and longer, and the
    normal's predicted error with the prior is never above the prior's own 5°."""
    shares = {}
    for radius in (40.0, 160.0):
        rig = make_rig(RigSpec(sphere_image_radius_px=radius)).subset(None, BARS)
        fit = _fit(rig, 3)
        u = [fit.uncertainty[n] for n in rig.names]
        assert all(v is not None for x in u for v in x.values())
        assert all(0.0 <= v["normal_prior_share"] <= 1.0 for v in u)
        assert all(v["normal_deg"] <= 5.0 * 1.02 and v["normal_deg"] <= v["normal_data_only_deg"] + 1e-9 for v in u)
        shares[radius] = float(np.mean([v["normal_prior_share"] for v in u]))
    assert shares[40.0] > shares[160.0] + 0.1, shares
    assert 0.0 < PRIOR_HELD_SHARE < 1.0
