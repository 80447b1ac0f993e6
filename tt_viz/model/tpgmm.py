"""Task-parameterised Gaussian mixture model (TP-GMM) in Calinon's formulation.

A sample ``x`` (e.g. time and a tool pose) is observed from P task frames, frame m given by an
affine map ``x = A_m z + b_m`` from its local coordinates ``z``; the local observations
``Z[n, m] = A_m^{-1} (x_n - b_m)`` form a tensor of shape ``(N, P, D)``. Component k of the model
has one weight and, in every frame m, its own Gaussian ``N(mu_km, S_km)``; the likelihood of a
sample under k is the product over frames of its per-frame densities. For a new set of task
parameters, each frame's Gaussians are regressed (GMR) on the inputs, mapped to global
coordinates by that frame's ``(A_m, b_m)``, and the frames are fused by a product of Gaussians.

Reference: S. Calinon, "A tutorial on task-parameterized movement learning and retrieval",
Intelligent Service Robotics 9(1), 2016.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from numbers import Integral, Real
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray
from sklearn.base import BaseEstimator
from sklearn.exceptions import ConvergenceWarning
from sklearn.utils.validation import check_is_fitted

from tt_viz.model._validation import Interval, StrOptions
from tt_viz.model.em import (
    init_from_params,
    init_kmeans,
    init_time_bins,
    weighted_log_prob,
    weighted_moments,
)
from tt_viz.model.extrapolation import extrapolated_gmr
from tt_viz.model.gaussian import (
    cholesky,
    log_det_from_cholesky,
    normalise_log_weights,
    product_of_gaussians,
    transform_gaussians,
    triangular_inverse,
)
from tt_viz.model.gmr import check_indices

__all__ = [
    "TPGMM",
    "Reproduction",
    "to_local",
]


Array = NDArray[np.float64]

_REG_HINT = (
    "Increase reg_covar, reduce n_components, or check the data for duplicated or constant samples"
)


def to_local(X: ArrayLike, A: ArrayLike, b: ArrayLike) -> Array:
    """Express samples in each task frame: ``Z[n, m] = A[n, m]^{-1} (X[n] - b[n, m])``.

    Parameters
    ----------
    X : array-like, shape (N, D)
        Samples in global coordinates.
    A : array-like, shape (N, P, D, D)
        Linear part of each frame's local-to-global map, per sample (need not be a rotation).
    b : array-like, shape (N, P, D)
        Origin of each frame, per sample.

    Returns
    -------
    Z : ndarray, shape (N, P, D)
        Local observations.

    Raises
    ------
    ValueError
        On inconsistent shapes, non-finite input, or a singular ``A``.
    """
    X = np.asarray(X, dtype=np.float64)
    A = np.asarray(A, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if X.ndim != 2:
        raise ValueError(f"Expected X of shape (N, D), got {X.shape}")
    N, D = X.shape
    if A.ndim != 4 or A.shape[0] != N or A.shape[2:] != (D, D):
        raise ValueError(f"Expected A of shape ({N}, P, {D}, {D}), got {A.shape}")
    P = A.shape[1]
    if b.shape != (N, P, D):
        raise ValueError(f"Expected b of shape ({N}, {P}, {D}), got {b.shape}")
    for name, a in (("X", X), ("A", A), ("b", b)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} contains NaN or infinity")
    try:
        return np.linalg.solve(A, (X[:, None, :] - b)[..., None])[..., 0]
    except np.linalg.LinAlgError:
        raise ValueError("A task frame's matrix A is singular: frames must be invertible") from None


@dataclass(frozen=True, eq=False)
class Reproduction:
    """Result of :meth:`TPGMM.predict` for Q queries, P frames, O output dimensions.

    Attributes
    ----------
    mean : ndarray, shape (Q, O), or None
        Fused global mean (product over frames); None when predicted with ``fuse=False``.
    covariance : ndarray, shape (Q, O, O), or None
        Fused global covariance; None when predicted with ``fuse=False``.
    frame_means : ndarray, shape (P, Q, O)
        Each frame's GMR mean mapped to global coordinates.
    frame_covariances : ndarray, shape (P, Q, O, O)
        Each frame's GMR covariance mapped to global coordinates.
    responsibilities : ndarray, shape (P, Q, K)
        GMR responsibilities of the components, per frame and query.
    """

    mean: Array | None
    covariance: Array | None
    frame_means: Array
    frame_covariances: Array
    responsibilities: Array


class TPGMM(BaseEstimator):
    """Task-parameterised GMM fitted by EM jointly over frames.

    Two kinds of output, named as in scikit-learn where they mean the same: ``score`` /
    ``score_samples`` and ``predict_proba`` evaluate *observations* (local samples (N, P, D)):
    their log-likelihood and the components' posterior probabilities, as
    ``GaussianMixture`` does. ``predict`` does not label samples as ``GaussianMixture.predict``
    does: it *regresses* (GMR) the outputs on the inputs for new task parameters and fuses the
    frames (a :class:`Reproduction`).

    Parameters
    ----------
    n_components : int, default=5
        Number of mixture components K.
    init : {"time", "kmeans"}, default="time"
        Initialisation when ``init_params`` is not given. ``"time"``: equal-width bins of the
        time coordinate ``Z[:, 0, time_index]`` over its range (the maximum falls in the last
        bin); each bin's sample mean and covariance (ddof=1) of the concatenated frame
        coordinates, plus ``reg_covar * I``; weights are the bin counts over N. ``"kmeans"``:
        one k-means on the concatenated frame coordinates ``(N, P*D)``, so component k groups
        the same samples in every frame. ``"quantile"``: like ``"time"`` with equal-count bins
        (the samples sorted by time, split into K runs of N/K): no bin is empty where the
        times have gaps (a held-out block) or uneven density.
    reg_covar : float or array-like of shape (D,) or (P, D), default=1e-4
        Added to the diagonal of every per-frame covariance at initialisation and in each
        M-step (as in scikit-learn's ``GaussianMixture``), per frame and dimension when an array.
        With ``reg_type="relative"`` it is a fraction of each frame-dimension's data variance.
    reg_type : {"absolute", "relative"}, default="absolute"
        ``"absolute"``: ``reg_covar`` is in the data's units squared (one number is added to
        time in [0, 1] and to pixels alike: at 1e-2 it swamps the time spread of every
        component). ``"relative"``: the diagonal term of frame m, dimension d is
        ``reg_covar * var(Z[:, m, d])``, so each coordinate is regularised on its own scale
        (a constant coordinate gets ``reg_covar``, as if its variance were 1).
    max_iter : int, default=100
        Maximum number of EM iterations.
    min_iter : int, default=5
        EM runs at least this many iterations before testing for convergence.
    tol : float, default=1e-5
        EM stops once the mean log-likelihood gains less than ``tol`` in an iteration.
    time_index : int, default=0
        Coordinate holding time, for ``init="time"``.
    random_state : int, numpy RandomState or None, default=None
        Seed of the k-means initialisation (passed to scikit-learn's ``KMeans``).
    init_params : dict or None, default=None
        Starting parameters ``{"weights": (K,), "means": (K, P, D), "covariances":
        (K, P, D, D)}``; overrides ``init``.

    Attributes
    ----------
    weights_ : ndarray, shape (K,)
        Mixture weights.
    means_ : ndarray, shape (K, P, D)
        Per-frame component means.
    covariances_ : ndarray, shape (K, P, D, D)
        Per-frame component covariances.
    reg_covar_ : ndarray, shape (P, D)
        The diagonal regularisation used, per frame and dimension (data units squared).
    data_min_, data_max_ : ndarray, shape (P, D)
        Range of the training observations per frame and dimension (for extrapolation).
    n_iter_ : int
        EM iterations run (each an E-step and an M-step).
    converged_ : bool
        Whether the ``tol`` criterion was met within ``max_iter`` iterations.
    log_likelihood_history_ : list of float
        Mean log-likelihood per sample at the E-step of each iteration (i.e. under the
        parameters before that iteration's M-step).
    lower_bound_ : float
        Last entry of ``log_likelihood_history_``.
    n_frames_ : int
        Number of frames P.
    n_features_ : int
        Dimension D of each frame's coordinates.

    Notes
    -----
    The stopping rule follows PbDlib's ``EM_tensorGMM``: the mean log-likelihood ``L_i`` of
    iteration i is computed in its E-step, and EM stops after the M-step of the first
    iteration ``i > min_iter`` with ``L_i - L_{i-1} < tol``, or after ``max_iter``. With
    ``min_iter == max_iter`` it runs exactly that many iterations (and warns, as
    ``GaussianMixture`` does with ``tol=0``). With ``reg_covar > 0`` EM is not strictly monotone,
    so a gain may be negative, which also stops it.
    """

    _parameter_constraints: ClassVar[dict[str, list[Any]]] = {
        "n_components": [Interval(Integral, 1, None, closed="left")],
        "init": [StrOptions({"time", "quantile", "kmeans"})],
        "reg_covar": [Interval(Real, 0.0, None, closed="left"), "array-like"],
        "reg_type": [StrOptions({"absolute", "relative"})],
        "max_iter": [Interval(Integral, 1, None, closed="left")],
        "min_iter": [Interval(Integral, 1, None, closed="left")],
        "tol": [Interval(Real, 0.0, None, closed="left")],
        "time_index": [Interval(Integral, 0, None, closed="left")],
        "random_state": ["random_state"],
        "init_params": [dict, None],
    }

    def __init__(
        self,
        n_components: int = 5,
        *,
        init: str = "time",
        reg_covar: float | ArrayLike = 1e-4,
        reg_type: str = "absolute",
        max_iter: int = 100,
        min_iter: int = 5,
        tol: float = 1e-5,
        time_index: int = 0,
        random_state: int | np.random.RandomState | None = None,
        init_params: dict[str, ArrayLike] | None = None,
    ) -> None:
        self.n_components = n_components
        self.init = init
        self.reg_covar = reg_covar
        self.reg_type = reg_type
        self.max_iter = max_iter
        self.min_iter = min_iter
        self.tol = tol
        self.time_index = time_index
        self.random_state = random_state
        self.init_params = init_params

    # ------------------------------------------------------------------ validation

    def _check_params(self) -> None:
        """scikit-learn's checks of ``_parameter_constraints``, then what they cannot say: an
        array ``reg_covar`` finite and non-negative, ``min_iter <= max_iter``."""
        self._validate_params()
        reg = np.asarray(self.reg_covar, dtype=np.float64)
        if not np.all(np.isfinite(reg) & (reg >= 0)):
            raise ValueError(f"reg_covar must be finite and >= 0, got {self.reg_covar!r}")
        if self.min_iter > self.max_iter:
            raise ValueError(
                f"min_iter ({self.min_iter}) must not exceed max_iter ({self.max_iter})"
            )

    def _check_Z(self, Z: ArrayLike, fitted: bool) -> Array:
        Z = np.asarray(Z, dtype=np.float64)
        if Z.ndim != 3:
            raise ValueError(
                f"Expected local observations Z of shape (N, P, D) (see to_local), got {Z.shape}"
            )
        if fitted and Z.shape[1:] != (self.n_frames_, self.n_features_):
            raise ValueError(
                f"Expected Z of shape (N, {self.n_frames_}, {self.n_features_}) as in fit, "
                f"got {Z.shape}"
            )
        if not np.all(np.isfinite(Z)):
            raise ValueError("Z contains NaN or infinity")
        return Z

    def _check_is_fitted(self) -> None:
        check_is_fitted(self, ("weights_", "means_", "covariances_"))

    def _regulariser(self, Z: Array) -> Array:
        """The diagonal regularisation per frame and dimension, shape (P, D), for data Z."""
        _, P, D = Z.shape
        reg = np.asarray(self.reg_covar, dtype=np.float64)
        if reg.ndim > 2 or reg.shape not in {(), (D,), (P, D)}:
            raise ValueError(
                f"Expected reg_covar as a number or of shape ({D},) or ({P}, {D}), got {reg.shape}"
            )
        reg = np.broadcast_to(reg, (P, D)).copy()
        if self.reg_type == "relative":
            var = Z.var(axis=0)
            reg *= np.where(var > 0, var, 1.0)
        return reg

    # ------------------------------------------------------------------ EM

    @staticmethod
    def _factorise(covariances: Array) -> tuple[Array, Array]:
        """Inverse Cholesky factors (P, K, D, D) and log-determinants (P, K) of (K, P, D, D)."""
        L = cholesky(np.swapaxes(covariances, 0, 1), "(frame, component) covariance", _REG_HINT)
        return triangular_inverse(L), log_det_from_cholesky(L)

    def fit(
        self,
        Z: ArrayLike,
        y: None = None,
        *,
        progress: Callable[[int, float], object] | None = None,
    ) -> TPGMM:
        """Fit the model to local observations by EM.

        Parameters
        ----------
        Z : array-like, shape (N, P, D)
            Sample n observed in frame m (see :func:`to_local`).
        y : None
            Ignored.
        progress : optional callable ``(iteration, mean log-likelihood)``, called after each
            EM iteration (for a progress bar; it must not change anything).

        Returns
        -------
        self : TPGMM

        Raises
        ------
        ValueError
            On bad parameters, shapes or values, or when a covariance becomes singular (the
            message says to raise ``reg_covar``).
        """
        self._check_params()
        Z = np.ascontiguousarray(self._check_Z(Z, fitted=False))
        N, P, D = Z.shape
        K = self.n_components
        if N < K:
            raise ValueError(f"n_components={K} needs at least {K} samples, got N={N}")

        reg = self._regulariser(Z)
        if self.init_params is not None:
            weights, means, covariances = init_from_params(self.init_params, K, P, D)
        elif self.init in ("time", "quantile"):
            weights, means, covariances = init_time_bins(
                Z, K, reg, self.time_index, equal_count=self.init == "quantile"
            )
        else:
            weights, means, covariances = init_kmeans(Z, K, reg, self.random_state)

        L_inv, log_det = self._factorise(covariances)
        history: list[float] = []
        converged = False
        n_iter = 0
        for n_iter in range(1, self.max_iter + 1):
            # E-step, under the parameters before this iteration's M-step.
            log_prob = weighted_log_prob(Z, weights, means, L_inv, log_det)  # (K, N)
            resp, log_norm = normalise_log_weights(log_prob, axis=0)
            history.append(float(np.mean(log_norm)))
            # M-step (the 10 eps keeps an emptied component finite, as in scikit-learn).
            nk = resp.sum(axis=1) + 10.0 * np.finfo(np.float64).eps
            weights = nk / nk.sum()
            means, covariances = weighted_moments(Z, resp, nk, reg)
            L_inv, log_det = self._factorise(covariances)
            # PbDlib's EM_tensorGMM rule: test only once more than min_iter iterations ran.
            if progress is not None:
                progress(n_iter, history[-1])
            if n_iter > self.min_iter and history[-1] - history[-2] < self.tol:
                converged = True
                break

        if not (
            np.isfinite(weights).all()
            and np.isfinite(means).all()
            and np.isfinite(covariances).all()
        ):
            raise ValueError(f"EM produced non-finite parameters. {_REG_HINT}")
        if not converged:
            gain = history[-1] - history[-2] if len(history) > 1 else float("nan")
            warnings.warn(
                f"TPGMM EM did not converge within max_iter={self.max_iter} iterations (last "
                f"mean log-likelihood gain {gain:.3g}, tol={self.tol}). Increase max_iter, or "
                "check the initialisation.",
                ConvergenceWarning,
                stacklevel=2,
            )

        self.weights_ = weights
        self.means_ = means
        self.covariances_ = covariances
        self._L_inv = L_inv
        self._log_det = log_det
        self.reg_covar_ = reg
        self.data_min_ = Z.min(axis=0)
        self.data_max_ = Z.max(axis=0)
        self.n_iter_ = n_iter
        self.converged_ = converged
        self.log_likelihood_history_ = history
        self.lower_bound_ = history[-1]
        self.n_frames_ = P
        self.n_features_ = D
        return self

    # ------------------------------------------------------------------ scoring

    def _log_prob(self, Z: ArrayLike) -> Array:
        self._check_is_fitted()
        Z = np.ascontiguousarray(self._check_Z(Z, fitted=True))
        return weighted_log_prob(Z, self.weights_, self.means_, self._L_inv, self._log_det)

    def score_samples(self, Z: ArrayLike) -> Array:
        """Log-likelihood of each sample under the fitted model (product over frames).

        Parameters
        ----------
        Z : array-like, shape (N, P, D)
            Local observations.

        Returns
        -------
        log_likelihood : ndarray, shape (N,)
        """
        return normalise_log_weights(self._log_prob(Z), axis=0)[1]

    def score(self, Z: ArrayLike, y: None = None) -> float:
        """Mean log-likelihood per sample of ``Z`` (shape (N, P, D)) under the fitted model."""
        return float(np.mean(self.score_samples(Z)))

    def predict_proba(self, Z: ArrayLike) -> Array:
        """Posterior probabilities of the components, shape (N, K), for Z of shape (N, P, D)."""
        return np.ascontiguousarray(normalise_log_weights(self._log_prob(Z), axis=0)[0].T)

    # ------------------------------------------------------------------ reproduction

    def predict(
        self,
        x_in: ArrayLike,
        A: ArrayLike,
        b: ArrayLike,
        in_idx: Sequence[int] = (0,),
        out_idx: Sequence[int] | None = None,
        reg: float = 0.0,
        fuse: bool = True,
        extrapolation: str = "gmr",
    ) -> Reproduction:
        """Reproduce for new task parameters: per-frame GMR, map to global, fuse by product.

        For each frame m, GMR of ``out_idx`` on ``in_idx`` with the Gaussians
        ``(weights_, means_[:, m], covariances_[:, m])`` gives a local output Gaussian
        ``N(m, S)`` (``+ reg * I``), which is mapped to ``N(A_oo m + A_oi x_in + b_o,
        A_oo S A_oo^T)``; the P global Gaussians are then multiplied.

        Parameters
        ----------
        x_in : array-like, shape (Q, I) or (Q,) when I == 1
            Query inputs (e.g. time), in the order of ``in_idx``.
        A : array-like, shape (Q, P, D, D) or (P, D, D)
            Each frame's local-to-global linear map per query (or constant over queries). The
            input dimensions must pass unchanged: ``A[in, in] = I`` and ``A[in, other] = 0``;
            outputs may depend on inputs and outputs only (``A[out, rest] = 0`` where rest is
            neither input nor output).
        b : array-like, shape (Q, P, D) or (P, D)
            Each frame's origin per query; ``b[in] = 0``.
        in_idx : sequence of int, default=(0,)
            Input dimensions.
        out_idx : sequence of int or None, default=None
            Output dimensions (None: all dimensions not in ``in_idx``, in order).
        reg : float, default=0.0
            Added to the diagonal of each frame's local output covariance before mapping.
        fuse : bool, default=True
            Whether to compute the product over frames (``mean``, ``covariance``); with False
            only the per-frame Gaussians are returned.
        extrapolation : {"gmr", "clamp", "last", "velocity"}, default="gmr"
            What each frame's regression does for an input beyond the training range
            ``[data_min_, data_max_]`` (:mod:`tt_viz.model.extrapolation`; one input
            dimension only, except for ``"gmr"``).

        Returns
        -------
        reproduction : Reproduction
            Fused mean ``(Q, O)`` and covariance ``(Q, O, O)`` (None without ``fuse``), per-frame
            global means ``(P, Q, O)`` and covariances ``(P, Q, O, O)``, responsibilities
            ``(P, Q, K)``.

        Raises
        ------
        ValueError
            On bad shapes or indices, or task parameters that move the input dimensions.
        """
        self._check_is_fitted()
        P, D = self.n_frames_, self.n_features_
        if out_idx is None:
            out_idx = np.setdiff1d(np.arange(D), np.asarray(in_idx, dtype=np.intp))
        in_i, out_i = check_indices(in_idx, out_idx, D)
        rest = np.setdiff1d(np.arange(D), np.concatenate([in_i, out_i]))

        x_in = np.asarray(x_in, dtype=np.float64)
        if x_in.ndim == 1 and in_i.size == 1:
            x_in = x_in[:, None]
        if x_in.ndim != 2 or x_in.shape[1] != in_i.size:
            raise ValueError(f"Expected x_in of shape (Q, {in_i.size}), got {x_in.shape}")
        Q = x_in.shape[0]
        A = np.asarray(A, dtype=np.float64)
        b = np.asarray(b, dtype=np.float64)
        if A.shape == (P, D, D):
            A = np.broadcast_to(A, (Q, P, D, D))
        if b.shape == (P, D):
            b = np.broadcast_to(b, (Q, P, D))
        if A.shape != (Q, P, D, D):
            raise ValueError(
                f"Expected A of shape ({Q}, {P}, {D}, {D}) or ({P}, {D}, {D}), got {A.shape}"
            )
        if b.shape != (Q, P, D):
            raise ValueError(f"Expected b of shape ({Q}, {P}, {D}) or ({P}, {D}), got {b.shape}")
        for name, a in (("x_in", x_in), ("A", A), ("b", b)):
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name} contains NaN or infinity")
        identity_rows = np.zeros((in_i.size, D))
        identity_rows[np.arange(in_i.size), in_i] = 1.0
        atol = 1e-9
        if not np.allclose(A[:, :, in_i, :], identity_rows, rtol=0.0, atol=atol):
            raise ValueError(
                f"Task frames must leave the input dimensions {in_i.tolist()} unchanged: "
                "expected A[in, in] = I and A[in, other] = 0"
            )
        if not np.allclose(b[:, :, in_i], 0.0, rtol=0.0, atol=atol):
            raise ValueError(
                f"Task frames must not offset the input dimensions: b[{in_i.tolist()}] must be 0"
            )
        if rest.size and not np.allclose(A[:, :, out_i[:, None], rest], 0.0, rtol=0.0, atol=atol):
            raise ValueError(
                f"The outputs {out_i.tolist()} depend on dimensions {rest.tolist()} that are "
                "neither inputs nor outputs (A[out, rest] != 0): include them in out_idx"
            )

        frame_means = np.empty((P, Q, out_i.size))
        frame_covs = np.empty((P, Q, out_i.size, out_i.size))
        resps = np.empty((P, Q, self.n_components))
        for m in range(P):  # P task frames, each one vectorised GMR over all queries
            mean, cov, resps[m] = extrapolated_gmr(
                self.weights_,
                self.means_[:, m],
                self.covariances_[:, m],
                x_in,
                in_i,
                out_i,
                (self.data_min_[m, in_i[0]], self.data_max_[m, in_i[0]]),
                rule=extrapolation,
                reg=reg,
            )
            # Global output: A_oo y + A_oi x_in + b_o (the inputs themselves pass unchanged).
            A_oo = A[:, m, out_i[:, None], out_i]  # (Q, O, O)
            A_oi = A[:, m, out_i[:, None], in_i]  # (Q, O, I)
            offset = (A_oi @ x_in[..., None])[..., 0] + b[:, m, out_i]  # (Q, O)
            frame_means[m], frame_covs[m] = transform_gaussians(A_oo, offset, mean, cov)

        fused_mean = fused_cov = None
        if fuse:
            fused_mean, fused_cov = product_of_gaussians(frame_means, frame_covs, axis=0)
        return Reproduction(fused_mean, fused_cov, frame_means, frame_covs, resps)
