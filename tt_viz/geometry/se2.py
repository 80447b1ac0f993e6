"""Homogeneous 2D transforms: SE(2) poses and similarities, batched over leading axes.

A transform ``A2B`` is a ``(..., 3, 3)`` matrix that maps homogeneous points expressed in frame A
into frame B. Angles are radians; pixel coordinates follow the image convention (x right, y down),
so a positive angle turns the x axis towards the y axis (clockwise on screen).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "angle_from_direction",
    "apply_transform",
    "check_transform",
    "compose",
    "direction_from_angle",
    "invert",
    "pose_from_transform",
    "rotation_matrix",
    "transform_from_pose",
    "wrap_angle",
]


Array = NDArray[np.float64]


def wrap_angle(angle: ArrayLike) -> Array:
    """Wrap angles to the half-open interval (-pi, pi].

    Parameters
    ----------
    angle : array-like, any shape
        Angles in radians.
    """
    a = np.asarray(angle, dtype=np.float64)
    wrapped = np.mod(a + np.pi, 2.0 * np.pi) - np.pi
    # mod maps +pi to -pi; the interval is closed at +pi.
    return np.where(wrapped <= -np.pi, wrapped + 2.0 * np.pi, wrapped)


def rotation_matrix(angle: ArrayLike) -> Array:
    """Rotation matrices, shape ``(..., 2, 2)``, from angles of shape ``(...)`` (radians)."""
    a = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    return np.stack([np.stack([c, -s], axis=-1), np.stack([s, c], axis=-1)], axis=-2)


def direction_from_angle(angle: ArrayLike) -> Array:
    """Unit vectors ``(cos, sin)``, shape ``(..., 2)``, from angles of shape ``(...)``."""
    a = np.asarray(angle, dtype=np.float64)
    return np.stack([np.cos(a), np.sin(a)], axis=-1)


def angle_from_direction(direction: ArrayLike) -> Array:
    """Angles in (-pi, pi] of vectors of shape ``(..., 2)`` (need not be unit length)."""
    d = np.asarray(direction, dtype=np.float64)
    return wrap_angle(np.arctan2(d[..., 1], d[..., 0]))


def transform_from_pose(xy: ArrayLike, angle: ArrayLike, scale: ArrayLike = 1.0) -> Array:
    """Homogeneous transforms ``(..., 3, 3)`` of a pose (position, angle) with optional scale.

    The transform maps points of the pose's local frame into the parent frame:
    ``x_parent = scale * R(angle) @ x_local + xy``.

    Parameters
    ----------
    xy : array-like, shape (..., 2)
        Origin of the local frame in the parent frame.
    angle : array-like, shape (...)
        Rotation of the local frame, radians.
    scale : array-like, shape (...), optional
        Isotropic scale (1 gives an SE(2) transform).
    """
    xy = np.asarray(xy, dtype=np.float64)
    angle = np.asarray(angle, dtype=np.float64)
    scale = np.asarray(scale, dtype=np.float64)
    shape = np.broadcast_shapes(xy.shape[:-1], angle.shape, scale.shape)
    T = np.zeros((*shape, 3, 3))
    T[..., :2, :2] = np.broadcast_to(scale, shape)[..., None, None] * rotation_matrix(angle)
    T[..., :2, 2] = np.broadcast_to(xy, (*shape, 2))
    T[..., 2, 2] = 1.0
    return T


def check_transform(T: ArrayLike) -> Array:
    """Validate homogeneous 2D transforms and return them as float64 ``(..., 3, 3)``."""
    T = np.asarray(T, dtype=np.float64)
    if T.ndim < 2 or T.shape[-2:] != (3, 3):
        raise ValueError(f"Expected transforms of shape (..., 3, 3), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError("Expected finite transforms, got NaN or inf")
    if not np.allclose(T[..., 2, :], [0.0, 0.0, 1.0]):
        raise ValueError("Expected a homogeneous last row [0, 0, 1]")
    return T


def pose_from_transform(T: ArrayLike) -> tuple[Array, Array, Array]:
    """Split similarity transforms ``(..., 3, 3)`` into ``(xy, angle, scale)``."""
    T = check_transform(T)
    A = T[..., :2, :2]
    scale = np.sqrt(np.abs(np.linalg.det(A)))
    angle = np.arctan2(A[..., 1, 0], A[..., 0, 0])
    return T[..., :2, 2].copy(), wrap_angle(angle), scale


def invert(T: ArrayLike) -> Array:
    """Inverse of similarity transforms ``(..., 3, 3)`` in closed form (no general inverse)."""
    T = check_transform(T)
    A = T[..., :2, :2]
    t = T[..., :2, 2]
    scale2 = np.abs(np.linalg.det(A))[..., None, None]
    A_inv = np.swapaxes(A, -1, -2) / scale2
    out = np.zeros_like(T)
    out[..., :2, :2] = A_inv
    out[..., :2, 2] = -np.einsum("...ij,...j->...i", A_inv, t)
    out[..., 2, 2] = 1.0
    return out


def compose(A2B: ArrayLike, B2C: ArrayLike) -> Array:
    """Compose transforms: ``A2C = B2C @ A2B``, broadcast over leading axes."""
    return np.matmul(check_transform(B2C), check_transform(A2B))


def apply_transform(T: ArrayLike, points: ArrayLike) -> Array:
    """Map point sets by transforms.

    Parameters
    ----------
    T : array-like, shape (..., 3, 3)
    points : array-like, shape (..., N, 2)
        Leading axes broadcast against ``T``'s; the point axis N is always present (use
        ``(..., 1, 2)`` for one point per transform).

    Returns
    -------
    ndarray, shape (..., N, 2)
    """
    T = check_transform(T)
    p = np.asarray(points, dtype=np.float64)
    if p.ndim < 2 or p.shape[-1] != 2:
        raise ValueError(f"Expected points of shape (..., N, 2), got {p.shape}")
    return np.einsum("...ij,...nj->...ni", T[..., :2, :2], p) + T[..., None, :2, 2]
