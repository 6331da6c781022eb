"""Karamalis confidence maps: the reference formulation, fast vs exact, physics of the
map (decay with depth, low under shadow) and the Eq. 4 correction angle."""

import numpy as np
import pytest
from russ_sim.sensors.confidence import confidence_map, correction_angle, edge_weights
from speckle_frames import speckle_image


def test_gamma_penalises_non_vertical_edges_only():
    w = edge_weights(np.full((20, 10), 100.0))  # flat image: s = 0 before the penalty
    assert np.allclose(w.vertical, 1.0 + 1e-5)
    for non_vertical in (w.horizontal, w.diag_down_right, w.diag_down_left):
        assert np.all(non_vertical < 1e-4)


def test_seeds_and_range():
    c = confidence_map(speckle_image((60, 40)), method="exact")
    assert c.dtype == np.float32 and c.shape == (60, 40)
    assert np.all(c[0] == 1.0) and np.all(c[-1] == 0.0)
    assert c.min() >= 0.0 and c.max() <= 1.0


@pytest.mark.slow
def test_fast_agrees_with_exact_full_size():
    img = speckle_image(shadow_cols=60, lumen=((250, 190), 40))
    exact = confidence_map(img, method="exact")
    fast = confidence_map(img, method="fast")
    diff = np.abs(fast - exact)
    assert diff.mean() < 0.01 and diff.max() < 0.05, (diff.mean(), diff.max())
    # Warm start from the previous frame's map (the loop's case) converges to the same map.
    nxt = speckle_image(seed=1, shadow_cols=60, lumen=((252, 190), 40))
    warm = confidence_map(nxt, method="fast", initial=exact)
    diff = np.abs(warm - confidence_map(nxt, method="exact"))
    assert diff.mean() < 0.01 and diff.max() < 0.05


def test_confidence_decreases_with_depth_and_is_low_under_shadow():
    img = speckle_image((275, 188), shadow_cols=40)
    c = confidence_map(img, method="exact")
    profile = c[:, 100:180].mean(axis=1)  # homogeneous tissue
    assert np.all(np.diff(profile[::10]) < 0)
    assert c[100:200, 5:30].mean() < 0.5 * c[100:200, 120:180].mean()


@pytest.mark.parametrize("side, sign", [("left", 1.0), ("right", -1.0)])
def test_correction_angle_points_to_the_coupled_side(side, sign):
    img = speckle_image((275, 188), shadow_cols=60, shadow_side=side)
    ang = correction_angle(confidence_map(img, method="exact"))
    assert ang.valid
    assert np.sign(ang.theta) == sign
    assert 2.0 < np.degrees(abs(ang.theta)) < 45.0


def test_correction_angle_zero_when_symmetric():
    c = np.tile(np.linspace(1.0, 0.0, 100)[:, None], (1, 61))
    ang = correction_angle(c)
    assert abs(ang.theta) < 1e-12 and ang.valid


@pytest.mark.parametrize("bad", [np.zeros((2, 5)), np.zeros(10), np.full((10, 10), np.nan)])
def test_bad_images_are_refused(bad):
    with pytest.raises(ValueError):
        confidence_map(bad)


def test_unknown_method_names_the_choices():
    with pytest.raises(ValueError, match="fast"):
        confidence_map(np.zeros((10, 10)), method="amg")
