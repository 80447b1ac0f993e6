"""Gaussian mixture regression (GMR), vectorised over query inputs and components.

How the regression is evaluated (K components, I inputs, O outputs, Q queries). Everything that
depends on a component alone is computed once, from the Cholesky factor ``L_k`` of its input
marginal (``S_k,in,in = L_k L_k^T``, ``Lambda_k = L_k^{-T} L_k^{-1}``). With the inputs centred on
the mixture's mean input, ``u = x - x0``, each query then needs only the features
``phi(u) = [1, u, vec(u u^T)]``:

- ``log w_k N(x | mu_k,in, S_k,in,in)`` is a quadratic in ``u``, i.e. ``coef_k . phi(u)``: one
  (K, F) x (F, Q) product gives all log-densities; the responsibilities follow by log-sum-exp.
  Centring keeps the rounding error of the expanded quadratic at ``eps * u^T Lambda_k u``.
- ``m_k(x) - y0 = W_k u + c_k`` is affine in ``u`` (``y0`` the mixture's mean output), so the
  mean and second moment of the conditional mixture, ``sum_k h_k (m_k - y0)`` and
  ``sum_k h_k (S_k|in + (m_k - y0)(m_k - y0)^T)``, are linear in the features ``h_k phi(u)``:
  one (O + O(O+1)/2, K F) x (K F, Q) product gives both, and the covariance is the second moment
  minus the outer product of the mean (the law of total covariance). Taken about ``y0``, its
  rounding error is about ``eps * |m - y0|^2``: negligible unless the predicted path spans many
  orders of magnitude of its own standard deviation.

Queries go through in blocks of 2048 so that the (K, F, block) features stay in cache; compared
with conditioning each component on every query in turn, this is what makes 10,000 queries take
about a millisecond.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tt_viz.model.gaussian import (
    cholesky,
    log_det_from_cholesky,
    triangular_inverse,
)

__all__ = [
    "check_indices",
    "gmr",
]


Array = NDArray[np.float64]
IntArray = NDArray[np.intp]

_LOG_2PI = float(np.log(2.0 * np.pi))
_BLOCK = 2048  # queries per block


def check_indices(
    in_idx: Sequence[int] | ArrayLike, out_idx: Sequence[int] | ArrayLike, n_features: int
) -> tuple[IntArray, IntArray]:
    """Validate input and output index sequences of a regression.

    Parameters
    ----------
    in_idx, out_idx : sequence of int
        Dimensions conditioned on and dimensions predicted; non-empty, unique, disjoint.
    n_features : int
        Dimension D of the joint Gaussians.

    Returns
    -------
    in_idx : ndarray of int, shape (I,)
    out_idx : ndarray of int, shape (O,)
    """
    result = []
    for name, idx in (("in_idx", in_idx), ("out_idx", out_idx)):
        a = np.atleast_1d(np.asarray(idx))
        if a.ndim != 1 or a.size == 0 or not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"{name} must be a non-empty sequence of integers, got {idx!r}")
        values = a.tolist()
        if min(values) < 0 or max(values) >= n_features:
            raise ValueError(f"{name} {values} is out of range for {n_features} dimensions")
        if len(set(values)) != len(values):
            raise ValueError(f"{name} {values} has repeated indices")
        result.append(a.astype(np.intp))
    if set(result[0].tolist()) & set(result[1].tolist()):
        raise ValueError(f"in_idx {result[0].tolist()} and out_idx {result[1].tolist()} overlap")
    return result[0], result[1]


def gmr(
    weights: ArrayLike,
    means: ArrayLike,
    covariances: ArrayLike,
    x_in: ArrayLike,
    in_idx: Sequence[int] | ArrayLike,
    out_idx: Sequence[int] | ArrayLike,
    reg: float = 0.0,
    *,
    return_covariance: bool = True,
) -> tuple[Array, Array | None, Array]:
    """Gaussian mixture regression of ``out_idx`` on ``in_idx`` for all queries at once.

    For each query ``x``, the mixture is conditioned on ``x[in] = x``: the responsibilities
    ``h_k(x) ∝ w_k N(x | mu_k,in, S_k,in,in)`` (in the log domain), the conditional means
    ``m_k(x) = mu_k,out + S_k,out,in S_k,in,in^{-1} (x - mu_k,in)`` and covariances
    ``S_k,out|in = S_k,out,out - S_k,out,in S_k,in,in^{-1} S_k,in,out``. The output Gaussian is the
    moment match of that conditional mixture (law of total covariance), so it includes the
    spread of the component means:
    ``cov = sum_k h_k (S_k,out|in + (m_k - m)(m_k - m)^T) + reg * I``.

    All queries are handled together, in blocks of 2048 (see the module notes).

    Parameters
    ----------
    weights : array-like, shape (K,)
        Non-negative mixture weights (normalised here).
    means : array-like, shape (K, D)
        Component means.
    covariances : array-like, shape (K, D, D)
        Component covariances.
    x_in : array-like, shape (Q, I) or (Q,) when I == 1
        Query inputs, in the order of ``in_idx``.
    in_idx : sequence of int, length I
        Input dimensions.
    out_idx : sequence of int, length O
        Output dimensions, in the order of the returned columns.
    reg : float, optional
        Added to the diagonal of every output covariance.
    return_covariance : bool, optional
        With False, only means (and responsibilities) are computed; ``covariance`` is None.

    Returns
    -------
    mean : ndarray, shape (Q, O)
        Conditional means.
    covariance : ndarray, shape (Q, O, O), or None
        Conditional covariances (symmetric).
    responsibilities : ndarray, shape (Q, K)
        ``h_k(x)`` for each query.

    Raises
    ------
    ValueError
        On inconsistent shapes or indices, non-finite input, negative weights or reg, or an
        input-marginal covariance that is not positive definite.
    """
    weights = np.asarray(weights, dtype=np.float64)
    means = np.asarray(means, dtype=np.float64)
    covariances = np.asarray(covariances, dtype=np.float64)
    x_in = np.asarray(x_in, dtype=np.float64)
    if means.ndim != 2:
        raise ValueError(f"Expected means of shape (K, D), got {means.shape}")
    K, D = means.shape
    if weights.shape != (K,):
        raise ValueError(f"Expected weights of shape ({K},), got {weights.shape}")
    if covariances.shape != (K, D, D):
        raise ValueError(f"Expected covariances of shape ({K}, {D}, {D}), got {covariances.shape}")
    in_idx, out_idx = check_indices(in_idx, out_idx, D)
    n_in = in_idx.size
    if x_in.ndim == 1 and n_in == 1:
        x_in = x_in[:, None]
    if x_in.ndim != 2 or x_in.shape[1] != n_in:
        raise ValueError(f"Expected x_in of shape (Q, {n_in}), got {x_in.shape}")
    for name, a in (
        ("weights", weights),
        ("means", means),
        ("covariances", covariances),
        ("x_in", x_in),
    ):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} contains NaN or infinity")
    if np.any(weights < 0) or not weights.sum() > 0:
        raise ValueError("weights must be non-negative with a positive sum")
    if not reg >= 0:
        raise ValueError(f"reg must be non-negative, got {reg}")

    n_out = out_idx.size
    # Components of weight zero take no part (and need no factorisation).
    active = slice(None) if np.all(weights > 0) else weights > 0
    coef, M, x0, y0 = _regression_coefficients(
        weights[active], means[active], covariances[active], in_idx, out_idx
    )
    io, jo = _upper_pairs(n_out)

    Q = x_in.shape[0]
    if not return_covariance:
        M = M[:n_out]  # first moments only
    mean = np.empty((Q, n_out))
    cov = np.empty((Q, n_out, n_out)) if return_covariance else None
    resp = np.zeros((Q, K))
    for start in range(0, Q, _BLOCK):  # blocks of queries, each fully vectorised
        block = slice(start, start + _BLOCK)
        phi = _features(x_in[block] - x0)  # (F, B)
        # log w_k N(x | k), (K, B), finite as every weight here is positive; log-sum-exp:
        # e = exp(log h - max) is normalised only where it is used (moments and responsibilities).
        e = coef @ phi
        e -= e.max(axis=0)
        np.exp(e, out=e)
        total = e.sum(axis=0)
        moments = M @ (e[:, None, :] * phi).reshape(-1, phi.shape[1])  # (O + T, B)
        moments /= total
        m = moments[:n_out]
        mean[block] = m.T + y0
        if cov is not None:
            second = moments[n_out:]
            second -= m[io] * m[jo]
            cov[block, io, jo] = second.T
            cov[block, jo, io] = second.T
        resp[block, active] = e.T / total[:, None]
    if cov is not None and reg:
        cov[:, np.arange(n_out), np.arange(n_out)] += reg
    return mean, cov, resp


@lru_cache(maxsize=16)
def _upper_pairs(n: int) -> tuple[IntArray, IntArray]:
    """Row and column indices of the upper triangle of an (n, n) matrix, read-only, cached."""
    io, jo = np.triu_indices(n)
    io.setflags(write=False)
    jo.setflags(write=False)
    return io, jo


def _features(u: Array) -> Array:
    """Features ``[1, u, vec(u u^T)]``, shape (1 + I + I*I, B), of centred inputs (B, I)."""
    B, n_in = u.shape
    phi = np.empty((1 + n_in + n_in * n_in, B))
    phi[0] = 1.0
    phi[1 : 1 + n_in] = u.T
    phi[1 + n_in :] = (u.T[:, None, :] * u.T[None, :, :]).reshape(n_in * n_in, B)
    return phi


def _regression_coefficients(
    weights: Array, means: Array, covariances: Array, in_idx: IntArray, out_idx: IntArray
) -> tuple[Array, Array, Array, Array]:
    """Per-component coefficients of the log-densities and of the output moments.

    Returns
    -------
    coef : ndarray, shape (K, F)
        ``log w_k N(x | mu_k,in, S_k,in,in) = coef_k . phi(x - x0)``, F = 1 + I + I*I.
    M : ndarray, shape (O + O(O+1)/2, K * F)
        Rows: the O coordinates of the mean, then the upper triangle (``np.triu_indices``) of
        the second moment, both about ``y0``, as linear maps of the features ``h_k phi``.
    x0 : ndarray, shape (I,)
        Centre of the inputs (weighted mean of the components' input means).
    y0 : ndarray, shape (O,)
        Centre of the outputs (weighted mean of the components' output means).
    """
    K = means.shape[0]
    n_in, n_out = in_idx.size, out_idx.size
    w = weights / weights.sum()
    mu_in = means[:, in_idx]  # (K, I)
    mu_out = means[:, out_idx]  # (K, O)
    S_ii = covariances[:, in_idx[:, None], in_idx]  # (K, I, I)
    S_oi = covariances[:, out_idx[:, None], in_idx]  # (K, O, I)
    S_oo = covariances[:, out_idx[:, None], out_idx]  # (K, O, O)
    x0 = w @ mu_in
    y0 = w @ mu_out
    d = mu_in - x0  # (K, I)

    L = cholesky(S_ii, "input-marginal covariance", "Regularise the mixture's covariances")
    L_inv = triangular_inverse(L)
    white_d = (L_inv @ d[..., None])[..., 0]  # L^{-1} d
    precision = np.swapaxes(L_inv, -1, -2) @ L_inv  # Lambda = L^{-T} L^{-1}
    # log w - (I log 2 pi + log det S + |L^{-1} d|^2) / 2 + (Lambda d) . u - u^T Lambda u / 2
    n_feat = 1 + n_in + n_in * n_in
    coef = np.empty((K, n_feat))
    coef[:, 0] = np.log(w)
    coef[:, 0] -= 0.5 * (n_in * _LOG_2PI + log_det_from_cholesky(L) + np.sum(white_d**2, axis=1))
    coef[:, 1 : 1 + n_in] = (precision @ d[..., None])[..., 0]
    coef[:, 1 + n_in :] = -0.5 * precision.reshape(K, n_in * n_in)

    # m_k(x) = mu_k,out + W_k (x - mu_k,in), W_k = S_oi S_ii^{-1} = (S_oi L^{-T}) L^{-1};
    # S_k|in = S_oo - (S_oi L^{-T})(S_oi L^{-T})^T; about the centres, m_k - y0 = W_k u + c_k.
    G = S_oi @ np.swapaxes(L_inv, -1, -2)  # (K, O, I)
    W = G @ L_inv  # (K, O, I)
    cond_cov = S_oo - G @ np.swapaxes(G, -1, -2)  # (K, O, O)
    c = mu_out - y0 - (W @ d[..., None])[..., 0]  # (K, O)

    # For the pair (o, p): (m_k - y0)_o (m_k - y0)_p = c_o c_p + sum_i u_i (W_oi c_p + c_o W_pi)
    # + sum_ij u_i u_j W_oi W_pj.
    io, jo = _upper_pairs(n_out)
    W_o, W_p = W[:, io], W[:, jo]  # (K, T, I)
    c_o, c_p = c[:, io], c[:, jo]  # (K, T)
    M = np.zeros((n_out + io.size, K, n_feat))
    M[:n_out, :, 0] = c.T
    M[:n_out, :, 1 : 1 + n_in] = np.swapaxes(W, 0, 1)
    M[n_out:, :, 0] = (0.5 * (cond_cov[:, io, jo] + cond_cov[:, jo, io]) + c_o * c_p).T
    M[n_out:, :, 1 : 1 + n_in] = np.swapaxes(W_o * c_p[..., None] + c_o[..., None] * W_p, 0, 1)
    outer = W_o[..., :, None] * W_p[..., None, :]  # (K, T, I, I)
    M[n_out:, :, 1 + n_in :] = np.swapaxes(outer.reshape(K, io.size, n_in * n_in), 0, 1)
    return coef, M.reshape(n_out + io.size, K * n_feat), x0, y0
