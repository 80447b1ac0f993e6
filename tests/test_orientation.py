"""SO(2) statistics: angle Gaussians, geodesic interpolation, circular means."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tt_viz.geometry import rotation_matrix, wrap_angle
from tt_viz.model import angle_gaussian_from_direction, circular_mean, circular_std, slerp

angles = st.floats(-10.0, 10.0, allow_nan=False)
unit = st.floats(0.0, 1.0, allow_nan=False)


def angular_distance(a, b):
    """Absolute geodesic distance on the circle, in [0, pi]."""
    return np.abs(wrap_angle(np.asarray(a) - np.asarray(b)))


def test_angle_gaussian_known_cases():
    mean = np.array([[1.0, 0.0], [0.0, 2.0], [-1.0, 1e-12]])
    cov = np.array([np.diag([0.5, 0.04]), np.diag([0.04, 0.5]), np.diag([0.3, 0.01])])
    angle, std = angle_gaussian_from_direction(mean, cov)
    np.testing.assert_allclose(angle, [0.0, np.pi / 2, np.pi], atol=1e-11)
    # Only the tangential variance counts, divided by |mean|.
    np.testing.assert_allclose(std, [0.2, 0.1, 0.1], rtol=1e-9)


def test_angle_gaussian_matches_monte_carlo():
    rng = np.random.default_rng(0)
    # Small spread: atan2 is close to linear over it (its second-order bias is ~ cov / |mean|^2).
    mean, cov = np.array([0.6, 0.8]), np.array([[0.001, 0.00025], [0.00025, 0.0005]])
    samples = rng.multivariate_normal(mean, cov, size=100_000)
    sample_angles = np.arctan2(samples[:, 1], samples[:, 0])
    angle, std = angle_gaussian_from_direction(mean, cov)
    assert angular_distance(circular_mean(sample_angles), angle) < 1e-3
    np.testing.assert_allclose(circular_std(sample_angles), std, rtol=0.02)


def test_angle_gaussian_zero_mean_and_shapes():
    _, std = angle_gaussian_from_direction(np.zeros((1, 2)), np.eye(2)[None])
    assert np.isinf(std[0])
    with pytest.raises(ValueError, match=r"Expected cov of shape \(3, 2, 2\)"):
        angle_gaussian_from_direction(np.ones((3, 2)), np.ones((3, 2)))


@settings(max_examples=100, deadline=None)
@given(angles, angles, st.floats(0.1, 5.0), st.floats(0.01, 1.0), st.floats(-0.9, 0.9))
def test_angle_gaussian_rotates_with_the_gaussian(theta, phi, radius, var, corr):
    mean = radius * np.array([np.cos(theta), np.sin(theta)])
    cov = var * np.array([[1.0, corr], [corr, 1.0]])
    R = rotation_matrix(phi)
    angle, std = angle_gaussian_from_direction(mean, cov)
    angle_r, std_r = angle_gaussian_from_direction(R @ mean, R @ cov @ R.T)
    assert angular_distance(angle_r, angle + phi) < 1e-9
    np.testing.assert_allclose(std_r, std, rtol=1e-9)
    # Scaling the direction vector (and its covariance) changes nothing.
    angle_s, std_s = angle_gaussian_from_direction(3.0 * mean, 9.0 * cov)
    assert angular_distance(angle_s, angle) < 1e-12
    np.testing.assert_allclose(std_s, std, rtol=1e-9)


def test_slerp_across_pi():
    a0, a1 = np.pi - 0.1, -np.pi + 0.1
    np.testing.assert_allclose(slerp(a0, a1, 0.5), np.pi, atol=1e-12)
    np.testing.assert_allclose(slerp(a0, a1, 0.25), np.pi - 0.05, atol=1e-12)
    np.testing.assert_allclose(slerp(a0, a1, 0.75), -np.pi + 0.05, atol=1e-12)
    # Naive linear interpolation of the raw angles would give 0 here.
    assert angular_distance(slerp(a0, a1, 0.5), 0.0) > 3.0


def test_slerp_broadcasts():
    u = np.linspace(0, 1, 5)
    out = slerp(np.zeros((3, 1)), np.array([[0.4], [1.0], [-2.0]]), u)
    assert out.shape == (3, 5)
    np.testing.assert_allclose(out[1], u, atol=1e-15)


@settings(max_examples=150, deadline=None)
@given(angles, angles, unit, st.integers(-3, 3), st.integers(-3, 3))
def test_slerp_properties(a0, a1, u, k0, k1):
    out = slerp(a0, a1, u)
    assert -np.pi < out <= np.pi
    assert angular_distance(slerp(a0, a1, 0.0), a0) < 1e-12
    assert angular_distance(slerp(a0, a1, 1.0), a1) < 1e-9
    # Periodic in both ends.
    shifted = slerp(a0 + 2 * np.pi * k0, a1 + 2 * np.pi * k1, u)
    assert angular_distance(shifted, out) < 1e-9
    # Along the shortest arc: distances from the ends split it in proportion u : 1 - u.
    arc = angular_distance(a0, a1)
    assert arc <= np.pi + 1e-12
    np.testing.assert_allclose(angular_distance(out, a0), u * arc, atol=1e-9)
    np.testing.assert_allclose(angular_distance(out, a1), (1 - u) * arc, atol=1e-9)


def test_circular_mean_and_std():
    wrapped = np.array([np.pi - 0.1, -np.pi + 0.1])
    np.testing.assert_allclose(circular_mean(wrapped), np.pi, atol=1e-12)
    np.testing.assert_allclose(circular_mean(wrapped, weights=[3.0, 1.0]), np.pi - 0.05, atol=1e-3)
    assert circular_mean(wrapped, weights=[1.0, 0.0]) == pytest.approx(np.pi - 0.1)
    stacked = np.array([[0.1, 0.3], [3.0, -3.0]])
    np.testing.assert_allclose(
        circular_mean(stacked, axis=0), [circular_mean([0.1, 3.0]), circular_mean([0.3, -3.0])]
    )
    np.testing.assert_allclose(circular_std(np.full(5, 2.0)), 0.0, atol=1e-7)
    rng = np.random.default_rng(1)
    tight = 3.1 + 0.05 * rng.normal(size=50_000)  # straddles pi
    np.testing.assert_allclose(circular_std(tight), 0.05, rtol=0.02)
    assert angular_distance(circular_mean(tight), 3.1) < 1e-3
    assert circular_std([0.0, np.pi / 2, np.pi, -np.pi / 2]) > 5.0  # cancelling: no direction
    with pytest.raises(ValueError, match="positive sum"):
        circular_mean([0.0, 1.0], weights=[0.0, 0.0])


def test_the_weighted_chordal_mean_of_two_directions_is_on_the_slerp_arc_not_at_the_weight():
    # What the model's docstring and the README claim of the predicted angle: the angle of a
    # weighted mean of two unit directions lies on their SLERP arc, at the weight's SLERP
    # parameter only for equal weights.
    a0, a1 = 0.0, 2.0
    for w in (0.1, 0.25, 0.5, 0.8):
        chordal = circular_mean(np.array([a0, a1]), np.array([1.0 - w, w]))
        assert a0 <= chordal <= a1  # on the arc between them
        at_weight = slerp(a0, a1, w)
        if w == 0.5:
            np.testing.assert_allclose(chordal, at_weight, atol=1e-12)
        else:
            assert abs(chordal - at_weight) > 0.05  # elsewhere on the arc
