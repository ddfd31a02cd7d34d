"""LED bars as area emitters (facelight_addon.lights.emitters): the pose puts the rectangle where
the bar is and emits along its normal, the radiance keeps the bar's radiant intensity, and a bar
whose points vary along a cell grid becomes one emitter per cell with the same total."""

from __future__ import annotations

import numpy as np
import pytest

from facelight_addon.lights.emitters import bar_emitters, bar_matrix, bar_power, energy_color
from facelight_addon.lights.model import BarLight, Rectangle


def _bar(intensities, positions=None, right_handed=False):
    """A 6 x 60 cm bar 1 m in front of the origin (width along x, height along z, normal +y)."""
    R = np.stack([[1.0, 0, 0], [0, 0, -1.0 if right_handed else 1.0], [0, 1.0, 0]], axis=1)
    rect = Rectangle(np.array([0.0, -1.0, 0.0]), R, 0.06, 0.6)
    pos = rect.sample_points(len(intensities)) if positions is None else positions
    return BarLight("b", rect, np.asarray(pos, float), np.asarray(intensities, float))


@pytest.mark.parametrize("right_handed", [False, True])
def test_the_pose_is_a_rotation_onto_the_bar_emitting_along_its_normal(right_handed):
    bar = _bar(np.ones((4, 3)), right_handed=right_handed)
    m = bar_matrix(bar.rect)
    r = bar.rect
    np.testing.assert_allclose(m[:3, :3].T @ m[:3, :3], np.eye(3), atol=1e-15)
    assert np.linalg.det(m[:3, :3]) == pytest.approx(1.0)  # a rotation, whatever the rectangle's handedness
    np.testing.assert_allclose(m[:3, 0], r.width_axis)  # local X = width
    np.testing.assert_allclose(abs(m[:3, 1] @ r.height_axis), 1.0)  # local Y = +-height: the same rectangle
    np.testing.assert_allclose(-m[:3, 2], r.normal)  # emits along local -Z = the normal
    np.testing.assert_allclose(m[:3, 3], r.center)
    np.testing.assert_allclose(m[3], [0, 0, 0, 1])
    np.testing.assert_allclose(bar_matrix(r, center=[1.0, 2.0, 3.0])[:3, 3], [1.0, 2.0, 3.0])


def test_radiance_and_power_keep_the_radiant_intensity():
    I = np.array([[0.1, 0.2, 0.3], [0.3, 0.2, -0.5]])  # a negative intensity counts as none
    L, P = bar_power(_bar(I))
    np.testing.assert_allclose(L * 0.06 * 0.6, [0.4, 0.4, 0.3])  # L A = sum of I (Lambertian)
    np.testing.assert_allclose(P, np.pi * np.array([0.4, 0.4, 0.3]))  # P = pi sum I


def test_energy_is_the_largest_channel_and_colour_the_ratio():
    assert energy_color(np.array([2.0, 1.0, 0.0])) == (2.0, (1.0, 0.5, 0.0))
    assert energy_color(np.zeros(3)) == (0.0, (1.0, 1.0, 1.0))


def test_bar_emitters_units_and_cells():
    I = np.full((10, 3), 0.108)
    emit, kind = bar_emitters(_bar(I))
    assert kind == "uniform" and len(emit) == 1
    w, h, L, m = emit[0]
    np.testing.assert_allclose(L, 10 * 0.108 / (0.06 * 0.6))  # L = sum I / (w h): Lambertian
    assert np.linalg.det(m[:3, :3]) > 0  # the left-handed (w, h, -n) was made right-handed
    np.testing.assert_allclose(-m[:3, 2], [0, 1, 0])  # emits along the normal (local -Z)
    ramp = np.linspace(0.05, 0.15, 10)[:, None] * np.ones(3)
    emit, kind = bar_emitters(_bar(ramp))
    assert kind == "cells" and len(emit) == 10
    total = sum(w * h * L for w, h, L, _ in emit)
    np.testing.assert_allclose(total, ramp.sum(axis=0))  # radiant intensity kept
    centres = np.array([m[:3, 3] for *_, m in emit])
    np.testing.assert_allclose(np.sort(centres[:, 2]), np.sort(_bar(ramp).positions[:, 2]))  # one per point
    # points off the cell grid: one uniform bar of the same total
    emit, kind = bar_emitters(_bar(ramp, positions=np.zeros((10, 3))))
    assert kind == "uniform"
