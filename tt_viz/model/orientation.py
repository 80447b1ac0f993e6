"""Orientation statistics on SO(2): angles handled as points on the circle, never as reals.

An orientation regressed by GMR is a ``(cos, sin)`` vector with a Gaussian around it; the angle
and its spread follow from ``atan2`` and first-order propagation onto the circle's tangent.
Interpolation follows the shortest arc, and averages go through unit vectors. All angles are in
radians and results are wrapped to (-pi, pi].
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tt_viz.geometry import wrap_angle

__all__ = [
    "angle_gaussian_from_direction",
    "circular_mean",
    "circular_std",
    "slerp",
]


Array = NDArray[np.float64]


def angle_gaussian_from_direction(mean: ArrayLike, cov: ArrayLike) -> tuple[Array, Array]:
    """Angle and angular standard deviation of a Gaussian over ``(cos, sin)`` vectors.

    The angle is ``atan2(mean[1], mean[0])``; its variance is ``J cov J^T`` with the Jacobian of
    ``atan2``, ``J = [-sin(angle), cos(angle)] / |mean|`` (only the tangential spread counts).

    Parameters
    ----------
    mean : array-like, shape (..., 2)
        Mean direction vectors (need not be unit length).
    cov : array-like, shape (..., 2, 2)
        Their covariances.

    Returns
    -------
    angle : ndarray, shape (...)
        Angles in (-pi, pi].
    angle_std : ndarray, shape (...)
        Standard deviations in radians; ``inf`` where the mean vector is zero (no direction).
    """
    mean = np.asarray(mean, dtype=np.float64)
    cov = np.asarray(cov, dtype=np.float64)
    if mean.ndim < 1 or mean.shape[-1] != 2:
        raise ValueError(f"Expected mean of shape (..., 2), got {mean.shape}")
    if cov.shape != (*mean.shape, 2):
        raise ValueError(f"Expected cov of shape {(*mean.shape, 2)}, got {cov.shape}")
    angle = wrap_angle(np.arctan2(mean[..., 1], mean[..., 0]))
    norm = np.hypot(mean[..., 0], mean[..., 1])
    tangent = np.stack([-np.sin(angle), np.cos(angle)], axis=-1)  # unit J * |mean|
    var = np.einsum("...i,...ij,...j->...", tangent, cov, tangent)
    with np.errstate(divide="ignore", invalid="ignore"):
        std = np.where(norm > 0.0, np.sqrt(np.maximum(var, 0.0)) / norm, np.inf)
    return angle, std


def slerp(angle0: ArrayLike, angle1: ArrayLike, u: ArrayLike) -> Array:
    """Geodesic interpolation on SO(2), along the shortest arc.

    Parameters
    ----------
    angle0, angle1 : array-like, broadcastable shapes
        Start and end angles (radians, any representative).
    u : array-like, broadcastable shape
        Interpolation parameter; 0 gives ``angle0``, 1 gives ``angle1`` (other values
        extrapolate along the same arc).

    Returns
    -------
    angle : ndarray, broadcast shape
        Interpolated angles in (-pi, pi]. Antipodal ends (difference exactly pi) turn in the
        positive direction.
    """
    a0 = np.asarray(angle0, dtype=np.float64)
    delta = wrap_angle(np.asarray(angle1, dtype=np.float64) - a0)
    return wrap_angle(a0 + np.asarray(u, dtype=np.float64) * delta)


def _resultant(angles: ArrayLike, weights: ArrayLike | None, axis: int) -> tuple[Array, Array]:
    a = np.asarray(angles, dtype=np.float64)
    if weights is None:
        w = np.ones_like(a)
    else:
        w = np.broadcast_to(np.asarray(weights, dtype=np.float64), a.shape)
        if np.any(w < 0):
            raise ValueError("weights must be non-negative")
    total = np.sum(w, axis=axis)
    if np.any(total <= 0):
        raise ValueError("weights must have a positive sum along axis")
    c = np.sum(w * np.cos(a), axis=axis) / total
    s = np.sum(w * np.sin(a), axis=axis) / total
    return c, s


def circular_mean(angles: ArrayLike, weights: ArrayLike | None = None, axis: int = -1) -> Array:
    """Weighted circular mean: the angle of the mean unit vector.

    Parameters
    ----------
    angles : array-like, any shape
        Angles in radians.
    weights : array-like or None, shape broadcastable to ``angles``
        Non-negative weights (None: equal).
    axis : int, default=-1
        Axis to average over.

    Returns
    -------
    mean : ndarray, shape of ``angles`` without ``axis``
        Angles in (-pi, pi]; arbitrary where the unit vectors cancel (see :func:`circular_std`).
    """
    c, s = _resultant(angles, weights, axis)
    return wrap_angle(np.arctan2(s, c))


def circular_std(angles: ArrayLike, weights: ArrayLike | None = None, axis: int = -1) -> Array:
    """Circular standard deviation ``sqrt(-2 log R)``, R the mean resultant length.

    Parameters
    ----------
    angles : array-like, any shape
        Angles in radians.
    weights : array-like or None, shape broadcastable to ``angles``
        Non-negative weights (None: equal).
    axis : int, default=-1
        Axis to reduce.

    Returns
    -------
    std : ndarray, shape of ``angles`` without ``axis``
        Radians; close to the ordinary standard deviation for concentrated angles, ``inf``
        where the unit vectors cancel.
    """
    c, s = _resultant(angles, weights, axis)
    R = np.minimum(np.hypot(c, s), 1.0)
    with np.errstate(divide="ignore"):
        return np.sqrt(-2.0 * np.log(R))
