"""The compare step's image arithmetic (facelight_addon.synth.compare): the sRGB curve, the
diverging error colours, the photo | render | error panels and the scores, on known values."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from facelight_addon.synth.compare import (
    ERROR_SCALE_REL,
    EXPOSURE_KEY,
    LUMA,
    compare_panels,
    diverging,
    error_metrics,
    mask_at,
    rel_path,
    srgb,
)


def _srgb_decode(y):
    """The standard sRGB decoding curve (the inverse of the encoding)."""
    return np.where(y <= 0.04045, y / 12.92, ((y + 0.055) / 1.055) ** 2.4)


def test_srgb_is_the_standard_curve():
    x = np.linspace(0.0, 1.0, 1001)
    np.testing.assert_allclose(_srgb_decode(srgb(x)), x, atol=1e-12)  # round trip
    assert srgb(np.array(0.0)) == 0.0 and srgb(np.array(1.0)) == pytest.approx(1.0)
    assert srgb(np.array(0.0031308)) == pytest.approx(0.04045, abs=1e-6)  # the knee, continuous
    assert srgb(np.array(0.18)) == pytest.approx(0.4614, abs=1e-4)  # mid grey
    np.testing.assert_array_equal(srgb(np.array([-1.0, 2.0])), srgb(np.array([0.0, 1.0])))  # clipped
    assert np.all(np.diff(srgb(x)) > 0)


def test_diverging_runs_blue_white_red():
    stops = diverging(np.array([-1.0, -0.5, 0.0, 0.5, 1.0]))
    np.testing.assert_allclose(stops[2], [0.96, 0.96, 0.96])  # no error: near white
    assert stops[0, 2] > stops[0, 0] and stops[4, 0] > stops[4, 2]  # darker: blue; brighter: red
    np.testing.assert_allclose(diverging(np.array([-0.25])), [(stops[1] + stops[2]) / 2])  # linear between stops
    np.testing.assert_allclose(diverging(np.array([-5.0, 5.0])), stops[[0, 4]])  # clipped
    assert diverging(np.zeros((2, 3))).shape == (2, 3, 3)


def test_error_metrics_of_a_render_10_percent_too_bright():
    photo = np.full((4, 5, 3), 0.5)
    render = photo * 1.1
    face = np.zeros((4, 5), bool)
    face[1:3, 1:4] = True
    render[~face] = 9.0  # outside the face: ignored
    m = error_metrics(photo, render, face)
    assert m["face_pixels"] == 6 and m["photo_mean"] == pytest.approx(0.5)
    assert m["rmse"] == pytest.approx(0.05)
    for key in ("rmse_rel", "bias_rel", "mean_abs_rel_error"):
        assert m[key] == pytest.approx(0.1), key
    m = error_metrics(photo, 2 * photo - render, face)  # 10 % too dark: the bias changes sign only
    assert m["bias_rel"] == pytest.approx(-0.1) and m["rmse_rel"] == pytest.approx(0.1)
    empty = error_metrics(photo, render, np.zeros((4, 5), bool))
    assert empty["face_pixels"] == 0 and empty["rmse"] == 0.0


def test_panels_share_the_exposure_and_show_no_error_as_white():
    rng = np.random.default_rng(0)
    photo = rng.uniform(0.1, 0.5, (6, 4, 3))
    face = np.ones((6, 4), bool)
    face[0] = False
    img, exposure, scale = compare_panels(photo, photo.copy(), face, gap=2)
    assert img.shape == (6, 3 * 4 + 2 * 2, 3)
    assert exposure == pytest.approx(EXPOSURE_KEY / np.percentile(photo[face].max(axis=-1), 99))
    assert scale == pytest.approx(ERROR_SCALE_REL * (photo[face] @ LUMA).mean())
    np.testing.assert_allclose(img[:, :4], srgb(photo * exposure))  # photo
    np.testing.assert_allclose(img[:, 6:10], img[:, :4])  # render = photo
    np.testing.assert_allclose(img[:, 4:6], 0.18)  # separators
    err = img[:, 12:]
    np.testing.assert_allclose(err[face], 0.96)  # no error
    np.testing.assert_allclose(err[~face], 0.35)  # not the face: grey
    brighter, _, _ = compare_panels(photo, photo + scale, face)  # + the scale in every channel: full red
    np.testing.assert_allclose(brighter[:, 12:][face], np.broadcast_to(diverging(np.array(1.0)), (face.sum(), 3)))


def test_mask_at_takes_the_nearest_texel_with_row_0_at_the_top():
    mask = np.arange(12.0).reshape(3, 4)
    uv = np.array([[[0.5 / 4, 1 - 0.5 / 3], [1 - 1e-9, 1e-9], [0.6, 0.5], [-0.2, 1.3]]])
    np.testing.assert_array_equal(mask_at(mask, uv), [[0.0, 11.0, 6.0, 0.0]])  # outside: clamped


def test_rel_path_inside_and_outside_the_root(tmp_path):
    assert rel_path(tmp_path / "gt" / "lights.json", tmp_path) == "gt/lights.json"  # "/" on every OS
    assert rel_path(Path("/elsewhere/lights.json"), tmp_path) == "/elsewhere/lights.json"
