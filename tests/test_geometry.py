import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from tt_viz.geometry import (
    angle_from_direction,
    apply_transform,
    check_transform,
    compose,
    invert,
    pose_from_transform,
    rotation_matrix,
    transform_from_pose,
    wrap_angle,
)

angles = st.floats(-20.0, 20.0, allow_nan=False)
coords = st.floats(-1e3, 1e3, allow_nan=False)
scales = st.floats(0.1, 10.0)


@given(angles)
def test_wrap_angle_interval_and_periodicity(a):
    w = wrap_angle(a)
    assert -np.pi < w <= np.pi
    turns = (a - w) / (2 * np.pi)  # a and w differ by whole turns
    assert abs(turns - round(turns)) < 1e-12
    # A turn more is the same angle, compared on the circle (no escape at the cut, where the
    # rounding of a + 2 pi may land either side of +-pi).
    assert abs(np.exp(1j * wrap_angle(a + 2 * np.pi)) - np.exp(1j * w)) < 1e-12


def test_wrap_angle_edges():
    np.testing.assert_allclose(
        wrap_angle([np.pi, -np.pi, 3 * np.pi, 0.0]), [np.pi, np.pi, np.pi, 0]
    )
    assert wrap_angle(np.nextafter(-np.pi, 0)) > -np.pi


@given(coords, coords, angles, scales)
def test_inverse_composes_to_identity(x, y, a, s):
    T = transform_from_pose([x, y], a, s)
    np.testing.assert_allclose(compose(T, invert(T)), np.eye(3), atol=1e-9 * max(1, abs(x), abs(y)))
    np.testing.assert_allclose(compose(invert(T), T), np.eye(3), atol=1e-9 * max(1, abs(x), abs(y)))


@given(coords, coords, angles, coords, coords, angles)
def test_compose_adds_angles_and_maps_points(x1, y1, a1, x2, y2, a2):
    A2B = transform_from_pose([x1, y1], a1)
    B2C = transform_from_pose([x2, y2], a2)
    A2C = compose(A2B, B2C)
    _, angle, scale = pose_from_transform(A2C)
    assert np.isclose(np.cos(angle - (a1 + a2)), 1.0)
    assert np.isclose(scale, 1.0)
    p = np.array([[3.0, -4.0], [0.5, 7.0]])
    np.testing.assert_allclose(
        apply_transform(A2C, p), apply_transform(B2C, apply_transform(A2B, p)), atol=1e-6
    )


def test_batched_shapes_and_pose_round_trip():
    rng = np.random.default_rng(0)
    xy = rng.normal(size=(5, 4, 2))
    a = rng.uniform(-np.pi, np.pi, size=(5, 4))
    s = rng.uniform(0.5, 2, size=(5, 4))
    T = transform_from_pose(xy, a, s)
    assert T.shape == (5, 4, 3, 3)
    xy2, a2, s2 = pose_from_transform(T)
    np.testing.assert_allclose(xy2, xy)
    np.testing.assert_allclose(wrap_angle(a2 - a), 0, atol=1e-12)
    np.testing.assert_allclose(s2, s)
    pts = rng.normal(size=(5, 4, 7, 2))
    out = apply_transform(T, pts)
    manual = s[..., None, None] * np.einsum("...ij,...nj->...ni", rotation_matrix(a), pts)
    np.testing.assert_allclose(out, manual + xy[..., None, :])


def test_image_convention_positive_angle_turns_x_towards_y():
    # y points down in images: +90° takes the x axis to +y (downwards on screen).
    np.testing.assert_allclose(
        apply_transform(transform_from_pose([0, 0], np.pi / 2), [[1.0, 0]]), [[0, 1]], atol=1e-15
    )
    assert np.isclose(angle_from_direction([0.0, 1.0]), np.pi / 2)
    assert np.isclose(angle_from_direction([-1.0, 0.0]), np.pi)


def test_check_transform_errors():
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 3, 3\)"):
        check_transform(np.eye(2))
    with pytest.raises(ValueError, match="finite"):
        check_transform(np.full((3, 3), np.nan))
    bad = np.eye(3)
    bad[2, 0] = 1
    with pytest.raises(ValueError, match="homogeneous"):
        check_transform(bad)
    with pytest.raises(ValueError, match=r"points of shape"):
        apply_transform(np.eye(3), np.zeros((4, 3)))
