"""Gaussian densities, affine maps and products, batched over leading axes.

Every density goes through a Cholesky factor ``L`` of the covariance (``S = L L^T``) and the
triangular inverse ``L^{-1}``; nothing is inverted in general form, and a factorisation that fails
raises a :class:`ValueError` instead of being retried with added jitter.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "cholesky",
    "log_density_from_cholesky",
    "log_det_from_cholesky",
    "log_gaussian_density",
    "normalise_log_weights",
    "product_of_gaussians",
    "transform_gaussians",
    "triangular_inverse",
]


Array = NDArray[np.float64]

_LOG_2PI = float(np.log(2.0 * np.pi))


def cholesky(covariances: Array, what: str = "covariance", hint: str = "") -> Array:
    """Lower Cholesky factors of a stack of symmetric positive definite matrices.

    Parameters
    ----------
    covariances : ndarray, shape (..., D, D)
        Symmetric positive definite matrices (only the lower triangle is read).
    what : str, optional
        Name of the matrices, for the error message.
    hint : str, optional
        What the caller should change when the factorisation fails, appended to the message.

    Returns
    -------
    L : ndarray, shape (..., D, D)
        Lower triangular factors with ``L @ L^T == covariances``.

    Raises
    ------
    ValueError
        If any matrix is not positive definite; the message names the first offending index.
    """
    try:
        return np.linalg.cholesky(covariances)
    except np.linalg.LinAlgError:
        # Only on the failure path: find which matrix is at fault, for the message.
        sym = 0.5 * (covariances + np.swapaxes(covariances, -1, -2))
        with np.errstate(invalid="ignore"):
            smallest = np.linalg.eigvalsh(sym)[..., 0]
        bad = np.argwhere(~(smallest > 0.0))
        where = f" at index {tuple(int(i) for i in bad[0])}" if bad.size else ""
        value = f" (smallest eigenvalue {smallest[tuple(bad[0])]:.3g})" if bad.size else ""
        advice = hint or "regularise it, e.g. add a small multiple of the identity"
        raise ValueError(
            f"The {what} matrix{where} is not symmetric positive definite{value}: "
            f"its Cholesky factorisation failed. {advice}."
        ) from None


def triangular_inverse(L: Array) -> Array:
    """Inverse of a stack of lower triangular factors, by forward substitution.

    Row i of ``L^{-1}`` solves ``L[i, :i+1] @ L^{-1}[:i+1, :] = e_i``; the loop runs over the D
    rows, each step vectorised over the whole stack.

    Parameters
    ----------
    L : ndarray, shape (..., D, D)
        Lower triangular with a positive diagonal (a Cholesky factor).

    Returns
    -------
    L_inv : ndarray, shape (..., D, D)
        Lower triangular ``L^{-1}``.
    """
    D = L.shape[-1]
    inv = np.zeros(L.shape)
    diag = np.diagonal(L, axis1=-2, axis2=-1)
    for i in range(D):
        row = -(L[..., i : i + 1, :i] @ inv[..., :i, :])[..., 0, :]
        row[..., i] += 1.0
        inv[..., i, :] = row / diag[..., i, None]
    return inv


def log_det_from_cholesky(L: Array) -> Array:
    """``log det(L L^T)``, shape ``(...)``, from lower factors of shape ``(..., D, D)``."""
    return 2.0 * np.sum(np.log(np.diagonal(L, axis1=-2, axis2=-1)), axis=-1)


def log_density_from_cholesky(XT: Array, means: Array, L_inv: Array, log_det: Array) -> Array:
    """Log densities of samples under Gaussians given by their inverse Cholesky factors.

    Samples are laid out feature-major (``XT = X^T``) so that the whitened residuals
    ``L^{-1} (x - mu)`` of all samples come from one matrix product per component and the
    squared norms reduce over a short leading axis.

    Parameters
    ----------
    XT : ndarray, shape (..., D, N)
        Samples, transposed.
    means : ndarray, shape (..., K, D)
        Component means.
    L_inv : ndarray, shape (..., K, D, D)
        Inverse lower Cholesky factors of the covariances, ``L^{-1}``.
    log_det : ndarray, shape (..., K)
        ``log det`` of the covariances.

    Returns
    -------
    log_density : ndarray, shape (..., K, N)
        ``log N(X[n] | means[k], covariances[k])``, component-major.
    """
    D = XT.shape[-2]
    # In-place arithmetic throughout: fresh large temporaries cost more than the maths here.
    if D == 1:  # a (1, 1) @ (1, N) product is a slow GEMM; broadcasting is exact and fast
        y = L_inv * XT[..., None, :, :]
    else:
        y = L_inv @ XT[..., None, :, :]  # (..., K, D, N)
    y -= L_inv @ means[..., None]
    mahalanobis = np.einsum("...dn,...dn->...n", y, y)  # (..., K, N)
    mahalanobis += D * _LOG_2PI + log_det[..., None]
    mahalanobis *= -0.5
    return mahalanobis


def normalise_log_weights(log_prob: Array, axis: int = 0) -> tuple[Array, Array]:
    """Responsibilities and log normalisers from unnormalised log weights (log-sum-exp).

    Parameters
    ----------
    log_prob : ndarray, shape (..., K, ...)
        ``log w_k + log p(x | k)``, components along ``axis``.
    axis : int, default=0
        Component axis.

    Returns
    -------
    responsibilities : ndarray, same shape as ``log_prob``
        Normalised along ``axis``.
    log_norm : ndarray, shape of ``log_prob`` without ``axis``
        ``log sum_k exp(log_prob)``.
    """
    top = np.max(log_prob, axis=axis, keepdims=True)
    top[~np.isfinite(top)] = 0.0
    resp = np.subtract(log_prob, top)
    np.exp(resp, out=resp)
    total = np.sum(resp, axis=axis, keepdims=True)
    resp /= total
    log_norm = np.log(total)
    log_norm += top
    return resp, np.squeeze(log_norm, axis=axis)


def _as_float_array(x: ArrayLike, name: str) -> Array:
    a = np.asarray(x, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or infinity")
    return a


def log_gaussian_density(X: ArrayLike, means: ArrayLike, covariances: ArrayLike) -> Array:
    """Log densities of samples under each of K Gaussians.

    Parameters
    ----------
    X : array-like, shape (N, D)
        Samples.
    means : array-like, shape (K, D)
        Means of the Gaussians.
    covariances : array-like, shape (K, D, D)
        Symmetric positive definite covariances.

    Returns
    -------
    log_density : ndarray, shape (N, K)
        ``log N(X[n] | means[k], covariances[k])``.

    Raises
    ------
    ValueError
        On inconsistent shapes, non-finite input, or a covariance that is not positive definite.
    """
    X = _as_float_array(X, "X")
    means = _as_float_array(means, "means")
    covariances = _as_float_array(covariances, "covariances")
    if X.ndim != 2:
        raise ValueError(f"Expected X of shape (N, D), got {X.shape}")
    D = X.shape[1]
    if means.ndim != 2 or means.shape[1] != D:
        raise ValueError(f"Expected means of shape (K, {D}), got {means.shape}")
    K = means.shape[0]
    if covariances.shape != (K, D, D):
        raise ValueError(f"Expected covariances of shape ({K}, {D}, {D}), got {covariances.shape}")
    L = cholesky(covariances)
    log_density = log_density_from_cholesky(
        np.ascontiguousarray(X.T), means, triangular_inverse(L), log_det_from_cholesky(L)
    )
    return np.ascontiguousarray(log_density.T)


def transform_gaussians(
    A: ArrayLike, b: ArrayLike, means: ArrayLike, covariances: ArrayLike
) -> tuple[Array, Array]:
    """Push Gaussians through the affine map ``x' = A x + b``.

    Leading axes broadcast against each other. ``A`` need not be a rotation: the covariance is
    mapped as ``A S A^T`` (a precision would map as ``A^{-T} L A^{-1}``).

    Parameters
    ----------
    A : array-like, shape (..., D_out, D)
        Linear parts.
    b : array-like, shape (..., D_out)
        Offsets.
    means : array-like, shape (..., D)
        Means.
    covariances : array-like, shape (..., D, D)
        Covariances.

    Returns
    -------
    means : ndarray, shape (..., D_out)
        ``A mu + b``.
    covariances : ndarray, shape (..., D_out, D_out)
        ``A S A^T``, exactly symmetric.
    """
    A = _as_float_array(A, "A")
    b = _as_float_array(b, "b")
    means = _as_float_array(means, "means")
    covariances = _as_float_array(covariances, "covariances")
    if A.ndim < 2:
        raise ValueError(f"Expected A of shape (..., D_out, D), got {A.shape}")
    D_out, D = A.shape[-2:]
    if means.ndim < 1 or means.shape[-1] != D:
        raise ValueError(f"Expected means of shape (..., {D}), got {means.shape}")
    if covariances.ndim < 2 or covariances.shape[-2:] != (D, D):
        raise ValueError(f"Expected covariances of shape (..., {D}, {D}), got {covariances.shape}")
    if b.ndim < 1 or b.shape[-1] != D_out:
        raise ValueError(f"Expected b of shape (..., {D_out}), got {b.shape}")
    new_means = (A @ means[..., None])[..., 0] + b
    AS = A @ covariances
    new_covs = AS @ np.swapaxes(A, -1, -2)
    return new_means, 0.5 * (new_covs + np.swapaxes(new_covs, -1, -2))


def product_of_gaussians(
    means: ArrayLike, covariances: ArrayLike, axis: int = 0
) -> tuple[Array, Array]:
    """Normalised product of Gaussians stacked along one axis, in information form.

    ``Lambda = sum_p S_p^{-1}``, ``eta = sum_p S_p^{-1} mu_p``; the result is
    ``N(Lambda^{-1} eta, Lambda^{-1})``. Precisions come from the Cholesky factors of the ``S_p``
    and the result from the Cholesky factor of ``Lambda``.

    Parameters
    ----------
    means : array-like, shape (..., D)
        Means; the Gaussians to multiply lie along ``axis`` (an axis of the leading dimensions,
        e.g. ``(P, Q, D)`` with ``axis=0`` multiplies P Gaussians for each of Q queries).
    covariances : array-like, shape (..., D, D)
        Covariances with the same leading dimensions as ``means``.
    axis : int, optional
        Axis of the leading dimensions along which to multiply.

    Returns
    -------
    mean : ndarray, shape (..., D)
        Mean of the product, with ``axis`` removed from the leading dimensions.
    covariance : ndarray, shape (..., D, D)
        Covariance of the product, exactly symmetric.
    """
    means = _as_float_array(means, "means")
    covariances = _as_float_array(covariances, "covariances")
    if means.ndim < 2:
        raise ValueError(f"Expected means of shape (..., D) with a product axis, got {means.shape}")
    D = means.shape[-1]
    if covariances.shape != (*means.shape, D):
        raise ValueError(
            f"Expected covariances of shape {(*means.shape, D)} to match means, "
            f"got {covariances.shape}"
        )
    n_lead = means.ndim - 1
    if not -n_lead <= axis < n_lead:
        raise ValueError(f"axis {axis} is out of range for {n_lead} leading dimension(s)")
    axis %= n_lead
    means = np.moveaxis(means, axis, 0)
    covariances = np.moveaxis(covariances, axis, 0)

    L_inv = triangular_inverse(cholesky(covariances, "covariance to be multiplied"))
    # S^{-1} = L^{-T} L^{-1}; S^{-1} mu = L^{-T} (L^{-1} mu).
    L_inv_T = np.swapaxes(L_inv, -1, -2)
    precision = np.sum(L_inv_T @ L_inv, axis=0)
    info = np.sum((L_inv_T @ (L_inv @ means[..., None])), axis=0)[..., 0]

    C_inv = triangular_inverse(cholesky(precision, "summed precision"))
    covariance = np.swapaxes(C_inv, -1, -2) @ C_inv
    covariance = 0.5 * (covariance + np.swapaxes(covariance, -1, -2))
    mean = (covariance @ info[..., None])[..., 0]
    return mean, covariance
