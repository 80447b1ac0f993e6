"""The numerics of EM for a task-parameterised GMM: starting parameters, the E-step's
component log-probabilities and the M-step's weighted moments, on local observations ``Z`` of
shape (N, P, D) (sample n seen from task frame m, see :func:`tt_viz.model.to_local`).

Everything is component-major (K first) and batched over frames; :class:`tt_viz.model.TPGMM`
runs the loop.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from sklearn.cluster import KMeans

from tt_viz.model.gaussian import log_density_from_cholesky

__all__ = [
    "Parameters",
    "init_from_params",
    "init_kmeans",
    "init_time_bins",
    "one_hot",
    "weighted_log_prob",
    "weighted_moments",
]


Array = NDArray[np.float64]
Parameters = tuple[Array, Array, Array]
"""Weights (K,), per-frame means (K, P, D) and covariances (K, P, D, D)."""


def init_from_params(params: dict, n_components: int, P: int, D: int) -> Parameters:
    """The user's starting parameters ``{"weights", "means", "covariances"}``, checked.

    Raises
    ------
    ValueError
        On a missing key, a wrong shape, a non-finite value, or weights that are negative or do
        not sum to 1.
    """
    missing = {"weights", "means", "covariances"} - set(params)
    if missing:
        raise ValueError(f"init_params lacks {sorted(missing)}")
    K = n_components
    w = np.array(params["weights"], dtype=np.float64)
    mu = np.array(params["means"], dtype=np.float64)
    S = np.array(params["covariances"], dtype=np.float64)
    for name, a, shape in (
        ("weights", w, (K,)),
        ("means", mu, (K, P, D)),
        ("covariances", S, (K, P, D, D)),
    ):
        if a.shape != shape:
            raise ValueError(f"Expected init_params[{name!r}] of shape {shape}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"init_params[{name!r}] contains NaN or infinity")
    if np.any(w < 0) or not np.isclose(w.sum(), 1.0, rtol=0.0, atol=1e-8):
        raise ValueError(f"init_params['weights'] must be non-negative and sum to 1, got {w}")
    return w, mu, S


def init_time_bins(
    Z: Array, n_components: int, reg: Array, time_index: int = 0, *, equal_count: bool = False
) -> Parameters:
    """Start from time bins of the first frame's coordinate ``time_index``: equal-width bins
    over its range (PbDlib's; the maximum falls in the last bin), or with ``equal_count``
    equal-count runs of the samples sorted by time. Each bin's sample mean and covariance
    (ddof=1) plus ``reg`` (P, D) on the diagonal; weights are the bin counts over N.

    Raises
    ------
    ValueError
        If ``time_index`` is out of range, time is constant, or a bin holds fewer than 2
        samples.
    """
    N, _, D = Z.shape
    K = n_components
    if time_index >= D:
        raise ValueError(f"time_index {time_index} is out of range for D={D}")
    t = Z[:, 0, time_index]
    t_min, t_max = t.min(), t.max()
    if not t_max > t_min:
        raise ValueError("The time coordinate is constant: init='time' needs a time range")
    if equal_count:
        # The rank of each sample in time (stable for ties) over N/K.
        labels = np.empty(N, dtype=np.intp)
        labels[np.argsort(t, kind="stable")] = (np.arange(N) * K) // N
    else:
        edges = np.linspace(t_min, t_max, K + 1)
        # Bin k holds edges[k] <= t < edges[k+1], and the maximum goes into the last bin.
        # (PbDlib's init_tensorGMM_timeBased leaves the maximum out of every bin; on Data02
        # both give the same figures to the printed precision, see tests/test_pbdlib.py.)
        labels = np.minimum(np.searchsorted(edges, t, side="right") - 1, K - 1)
    counts = np.bincount(labels, minlength=K)
    if counts.min() < 2:
        k = int(np.argmin(counts))
        raise ValueError(
            f"Time bin {k} holds {counts[k]} sample(s); init='time' needs at least 2 per bin. "
            "Reduce n_components or use init='kmeans'"
        )
    # Sample covariance (ddof=1) of the concatenated frame vectors; only its per-frame
    # diagonal blocks are kept, which is what the scatter per frame computes directly.
    means, covariances = weighted_moments(Z, one_hot(labels, K), counts - 1.0, reg)
    return counts / N, means, covariances


def init_kmeans(Z: Array, n_components: int, reg: Array, random_state=None) -> Parameters:
    """Start from one k-means (scikit-learn's, one run seeded by ``random_state``) of the
    concatenated frame coordinates (N, P*D): component k is the same group of samples in every
    frame (k-means run per frame would pair unrelated clusters).

    Raises
    ------
    ValueError
        With fewer distinct samples than components, or when k-means leaves one empty.
    """
    N, P, D = Z.shape
    K = n_components
    X = Z.reshape(N, P * D)
    # k-means cannot make more clusters than there are distinct points: the surplus
    # components would be empty (a 0/0 mean and covariance, and a NaN model).
    n_distinct = np.unique(X, axis=0).shape[0]
    if n_distinct < K:
        raise ValueError(
            f"init='kmeans' needs at least n_components={K} distinct samples, got "
            f"{n_distinct} (of N={N}). Reduce n_components or check the data for duplicated "
            "samples"
        )
    km = KMeans(n_clusters=K, n_init=1, random_state=random_state)
    labels = km.fit(X).labels_
    counts = np.bincount(labels, minlength=K).astype(np.float64)
    if counts.min() < 1:
        raise ValueError(
            f"k-means left component {int(np.argmin(counts))} empty; reduce n_components"
        )
    means, covariances = weighted_moments(Z, one_hot(labels, K), counts, reg)
    return counts / N, means, covariances


def one_hot(labels: NDArray[np.intp], K: int) -> Array:
    """Component-major indicator matrix, shape (K, N), of labels of shape (N,)."""
    resp = np.zeros((K, labels.size))
    resp[labels, np.arange(labels.size)] = 1.0
    return resp


def weighted_log_prob(
    Z: Array, weights: Array, means: Array, L_inv: Array, log_det: Array
) -> Array:
    """``log w_k + sum_m log N(Z[n, m] | mu_km, S_km)``, component-major.

    Parameters
    ----------
    Z : ndarray, shape (N, P, D)
        Local observations.
    weights : ndarray, shape (K,)
        Mixture weights.
    means : ndarray, shape (K, P, D)
        Per-frame means.
    L_inv : ndarray, shape (P, K, D, D)
        Inverse Cholesky factors of the per-frame covariances.
    log_det : ndarray, shape (P, K)
        Their log-determinants.

    Returns
    -------
    log_prob : ndarray, shape (K, N)
    """
    N, P, _ = Z.shape
    with np.errstate(divide="ignore"):
        log_prob = np.repeat(np.log(weights)[:, None], N, axis=1)
    for m in range(P):  # a few frames, each one product over all components and samples
        log_prob += log_density_from_cholesky(
            np.ascontiguousarray(Z[:, m].T), means[:, m], L_inv[m], log_det[m]
        )
    return log_prob


def weighted_moments(
    Z: Array, resp: Array, denominators: Array, reg_covar: Array
) -> tuple[Array, Array]:
    """Per-frame weighted means and scatter matrices of the components.

    Parameters
    ----------
    Z : ndarray, shape (N, P, D)
        Local observations (C-contiguous).
    resp : ndarray, shape (K, N)
        Responsibilities (or one-hot labels), component-major.
    denominators : ndarray, shape (K,)
        Divisor of each component's scatter (``sum_n resp`` for EM, count - 1 for ddof=1).
    reg_covar : ndarray, shape (P, D)
        Added to the diagonal of each frame's covariances.

    Returns
    -------
    means : ndarray, shape (K, P, D)
    covariances : ndarray, shape (K, P, D, D)
    """
    N, P, D = Z.shape
    K = resp.shape[0]
    nk = resp.sum(axis=1)
    means = (resp @ Z.reshape(N, P * D)).reshape(K, P, D)
    means /= np.maximum(nk, np.finfo(np.float64).tiny)[:, None, None]
    # Centred (two-pass) scatter: one BLAS product per component, all frames batched, into
    # reused (P, D, N) work arrays (on large N this beats one (K, P, D, N) temporary).
    ZT = np.ascontiguousarray(np.moveaxis(Z, 0, -1))  # (P, D, N)
    diff = np.empty_like(ZT)
    weighted = np.empty_like(ZT)
    covariances = np.empty((K, P, D, D))
    for k in range(K):
        np.subtract(ZT, means[k, :, :, None], out=diff)
        np.multiply(diff, resp[k], out=weighted)
        np.matmul(weighted, np.swapaxes(diff, -1, -2), out=covariances[k])
    covariances /= denominators[:, None, None, None]
    covariances = 0.5 * (covariances + np.swapaxes(covariances, -1, -2))
    diag = np.arange(D)
    covariances[:, :, diag, diag] += reg_covar
    return means, covariances
