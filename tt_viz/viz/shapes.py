"""Pure numpy geometry for drawing: ellipses, ellipsoids, arrows, trails (no rerun here).

Everything is vectorised over leading axes, so the logging modules turn whole sessions into
columns at once and the tests recompute the same arrays to compare with what a recording holds.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

__all__ = [
    "CONFIDENCE_COLORS",
    "CONFIDENCE_STOPS",
    "ELLIPSE_POINTS",
    "cholesky_2x2",
    "confidence_colors",
    "ellipse_polylines",
    "ellipsoids",
    "frame_arrows",
    "pose_arrows",
    "quaternions_about_z",
    "scale_time",
    "scale_time_covariance",
    "trails",
    "unit_circle",
]


Array = NDArray[np.float64]

ELLIPSE_POINTS = 48  # vertices of a drawn ellipse (the polyline repeats the first: 49 points)


def unit_circle(n_points: int = ELLIPSE_POINTS) -> Array:
    """Closed unit circle, shape (n_points + 1, 2); the last point repeats the first."""
    theta = np.linspace(0.0, 2.0 * np.pi, n_points + 1)
    circle = np.column_stack([np.cos(theta), np.sin(theta)])
    circle[-1] = circle[0]
    return circle


def cholesky_2x2(covariance: Array) -> Array:
    """Lower Cholesky factor of 2x2 covariances, shape (..., 2, 2).

    Closed form, equal to ``np.linalg.cholesky`` for positive-definite input; a semi-definite
    (degenerate) covariance gives a factor with a zero where the square root would be imaginary,
    so a flat ellipse is drawn instead of an error.
    """
    c = np.asarray(covariance, dtype=np.float64)
    a, b, d = c[..., 0, 0], c[..., 1, 0], c[..., 1, 1]
    l11 = np.sqrt(np.maximum(a, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        l21 = np.where(l11 > 0.0, b / np.where(l11 > 0.0, l11, 1.0), 0.0)
    l22 = np.sqrt(np.maximum(d - l21 * l21, 0.0))
    L = np.zeros(c.shape)
    L[..., 0, 0] = l11
    L[..., 1, 0] = l21
    L[..., 1, 1] = l22
    return L


def ellipse_polylines(
    mean: Array, covariance: Array, n_sigma: float, n_points: int = ELLIPSE_POINTS
) -> Array:
    """The ``n_sigma`` contour of 2D Gaussians as closed polylines.

    ``points = mean + n_sigma * L @ circle`` with ``L`` the Cholesky factor of the covariance.

    Parameters
    ----------
    mean : shape (..., 2), pixels.
    covariance : shape (..., 2, 2), pixels^2.
    n_sigma : contour level in standard deviations (1 and 2 are drawn).

    Returns
    -------
    shape (..., n_points + 1, 2), pixels.
    """
    L = cholesky_2x2(covariance)
    circle = unit_circle(n_points)
    return np.asarray(mean)[..., None, :] + n_sigma * np.swapaxes(L @ circle.T, -1, -2)


def ellipse_axes(covariance: Array) -> tuple[Array, Array]:
    """Principal axes of 2D Gaussians: the 1σ half sizes and the angle of the first axis.

    Closed form for symmetric 2x2 matrices ``[[a, b], [b, d]]``: eigenvalues
    ``(a + d) / 2 ± sqrt(((a - d) / 2)² + b²)``, the first axis at ``atan2(2b, a - d) / 2``. The
    ``n_sigma`` contour is then ``mean + R(angle) diag(n_sigma * half_sizes) circle``, the same
    curve as :func:`ellipse_polylines` (a semi-definite covariance gives a zero half size).

    Parameters
    ----------
    covariance : shape (..., 2, 2), pixels^2.

    Returns
    -------
    half_sizes : shape (..., 2), pixels: the square roots of the eigenvalues, largest first.
    angle : shape (...,), radians: the direction of the first half size, in (-π/2, π/2].
    """
    c = np.asarray(covariance, dtype=np.float64)
    a, b, d = c[..., 0, 0], 0.5 * (c[..., 0, 1] + c[..., 1, 0]), c[..., 1, 1]
    centre, radius = 0.5 * (a + d), np.hypot(0.5 * (a - d), b)
    half = np.sqrt(np.maximum(np.stack([centre + radius, centre - radius], axis=-1), 0.0))
    return half, 0.5 * np.arctan2(2.0 * b, a - d)


CONFIDENCE_STOPS = np.array([0.0, 0.5, 1.0])
"""Confidence values of the colormap's stops."""
CONFIDENCE_COLORS = np.array([[230.0, 40.0, 40.0], [250.0, 210.0, 40.0], [40.0, 210.0, 90.0]])
"""RGB at each stop: red (0, lost) -> yellow (0.5) -> green (1, sure)."""


def confidence_colors(confidence: Array, alpha: Array | float = 255) -> NDArray[np.uint8]:
    """RGBA colours of confidences in [0, 1] (clipped), red -> yellow -> green, linear between.

    Parameters
    ----------
    confidence : shape (...,).
    alpha : opacity per value (broadcast to ``confidence``), 0..255.

    Returns
    -------
    shape (..., 4), uint8.
    """
    c = np.clip(np.asarray(confidence, dtype=np.float64), 0.0, 1.0)
    rgb = np.stack(
        [np.interp(c, CONFIDENCE_STOPS, CONFIDENCE_COLORS[:, i]) for i in range(3)], axis=-1
    )
    a = np.broadcast_to(np.asarray(alpha, dtype=np.float64), c.shape)[..., None]
    return np.rint(np.concatenate([rgb, a], axis=-1)).astype(np.uint8)


def pose_arrows(xy: Array, angle: Array, length: float) -> tuple[Array, Array]:
    """Arrows of fixed ``length`` along the tool angle that end at the tip.

    Parameters
    ----------
    xy : shape (T, 2), tool tip in pixels.
    angle : shape (T,), radians.

    Returns
    -------
    origins : shape (T, 2), ``xy - vectors``.
    vectors : shape (T, 2), ``length * (cos, sin)``.
    """
    vectors = length * np.column_stack([np.cos(angle), np.sin(angle)])
    return np.asarray(xy) - vectors, vectors


def frame_arrows(origin: Array, axes: Array, spread: Array) -> tuple[Array, Array]:
    """The PCA reference frame's two axes as arrows from its centre, scaled by the spreads.

    Parameters
    ----------
    origin : shape (T, 2).
    axes : shape (T, 2, 2), columns e1, e2.
    spread : shape (T, 2), pixels.

    Returns
    -------
    origins : shape (T, 2, 2), the centre twice per frame.
    vectors : shape (T, 2, 2), ``[spread_1 e1, spread_2 e2]`` per frame.
    """
    vectors = np.swapaxes(axes, -1, -2) * np.asarray(spread)[..., None]
    origins = np.repeat(np.asarray(origin)[:, None, :], 2, axis=1)
    return origins, vectors


def trails(xy: Array, length: int) -> Array:
    """Each point's last ``length`` steps, shape (T, N, length + 1, 2).

    The trail of point n at frame k is ``xy[k - length : k + 1, n]``; before frame ``length`` it
    starts with copies of the first position, so every trail has the same number of points.
    """
    xy = np.asarray(xy, dtype=np.float64)
    T = xy.shape[0]
    idx = np.clip(np.arange(T)[:, None] - length + np.arange(length + 1)[None, :], 0, None)
    return np.swapaxes(xy[idx], 1, 2)


def steps(xy: Array) -> Array:
    """Each point's step into each frame, shape (T, N, 2, 2): ``[xy[k - 1, n], xy[k, n]]`` (at
    frame 0 the first position twice). The steps of frames ``k - length + 1 .. k`` together are
    the polyline :func:`trails` gives at frame ``k``."""
    xy = np.asarray(xy, dtype=np.float64)
    return np.stack([np.concatenate([xy[:1], xy[:-1]]), xy], axis=2)


def quaternions_about_z(angle: Array) -> Array:
    """Rotations about z by ``angle`` (radians, shape (T,)) as quaternions (x, y, z, w), (T, 4).

    The 2D rotation ``[[cos, -sin], [sin, cos]]`` of the image plane, extended to 3D.
    """
    half = 0.5 * np.asarray(angle, dtype=np.float64)
    zero = np.zeros_like(half)
    return np.stack([zero, zero, np.sin(half), np.cos(half)], axis=-1)


def ellipsoids(covariance: Array) -> tuple[Array, Array]:
    """Principal half sizes (1σ) and orientations of 3D Gaussians.

    Parameters
    ----------
    covariance : shape (K, 3, 3).

    Returns
    -------
    half_sizes : shape (K, 3), square roots of the eigenvalues.
    quaternions : shape (K, 4), ``(x, y, z, w)``, rotating the axes onto the eigenvectors.
    """
    evals, evecs = np.linalg.eigh(np.asarray(covariance, dtype=np.float64))
    # A proper rotation: flip the last eigenvector where the basis is left-handed.
    det = np.linalg.det(evecs)
    evecs[..., :, 2] *= np.where(det < 0, -1.0, 1.0)[..., None]
    return np.sqrt(np.maximum(evals, 0.0)), Rotation.from_matrix(evecs).as_quat()


def scale_time(values: Array, time_scale: float) -> Array:
    """Scale the first coordinate (normalised time) of (..., D) points by ``time_scale``."""
    out = np.array(values, dtype=np.float64, copy=True)
    out[..., 0] *= time_scale
    return out


def scale_time_covariance(covariance: Array, time_scale: float) -> Array:
    """Covariances of (..., D, D) with the time row and column scaled by ``time_scale``."""
    c = np.asarray(covariance, dtype=np.float64)
    s = np.ones(c.shape[-1])
    s[0] = time_scale
    return c * s[:, None] * s[None, :]
