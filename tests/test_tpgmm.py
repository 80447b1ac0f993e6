"""TP-GMM: EM against scikit-learn, frame consistency, reproduction and errors."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.stats import multivariate_normal
from sklearn.base import clone
from sklearn.cluster import KMeans
from sklearn.exceptions import ConvergenceWarning, NotFittedError
from sklearn.mixture import GaussianMixture

from tt_viz.geometry import rotation_matrix
from tt_viz.model import TPGMM, gmr, product_of_gaussians, to_local

CENTRES = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])  # local position in each phase
NOISE = np.array(
    [np.diag([0.010, 0.0025]), np.diag([0.0025, 0.010]), [[0.006, 0.003], [0.003, 0.006]]]
)


def task_frame(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A random (t, x, y) frame: time passes unchanged, space scaled, rotated and shifted."""
    A = np.eye(3)
    A[1:, 1:] = rng.uniform(0.5, 2.0) * rotation_matrix(rng.uniform(-np.pi, np.pi))
    b = np.zeros(3)
    b[1:] = rng.uniform(-5.0, 5.0, size=2)
    return A, b


def consistent_demos(rng: np.random.Generator, n_demos: int = 6, n_per: int = 300):
    """Demonstrations generated in frame 0 (three phases in time), frame 1 unrelated.

    Returns global samples X (N, 3), task parameters A (N, 2, 3, 3) and b (N, 2, 3).
    """
    t = np.linspace(0.0, 1.0, n_per)
    phase = np.minimum((3 * t).astype(int), 2)
    X, A, b = [], [], []
    for _ in range(n_demos):
        local = np.array([rng.multivariate_normal(CENTRES[k], NOISE[k]) for k in phase])
        (A0, b0), (A1, b1) = task_frame(rng), task_frame(rng)
        X.append(np.column_stack([t, local @ A0[1:, 1:].T + b0[1:]]))
        A.append(np.broadcast_to(np.stack([A0, A1]), (n_per, 2, 3, 3)))
        b.append(np.broadcast_to(np.stack([b0, b1]), (n_per, 2, 3)))
    return np.concatenate(X), np.concatenate(A), np.concatenate(b)


@pytest.fixture(scope="module")
def demos():
    return consistent_demos(np.random.default_rng(0))


@pytest.fixture(scope="module")
def fitted(demos):
    X, A, b = demos
    return TPGMM(3, init="time").fit(to_local(X, A, b))


# ------------------------------------------------------------------ EM against scikit-learn


@pytest.mark.parametrize("n_iter", [1, 4, 12])
def test_one_frame_em_matches_sklearn(n_iter):
    rng = np.random.default_rng(n_iter)
    K, D = 3, 3
    X = np.concatenate(
        [rng.normal(size=(200, D)) * s + rng.normal(size=D) * 3 for s in (0.3, 1, 2)]
    )
    weights = np.full(K, 1.0 / K)
    means = X[rng.choice(len(X), K, replace=False)]
    covs = np.stack([np.cov(X.T)] * K)
    reg = 1e-3
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        gm = GaussianMixture(
            K,
            covariance_type="full",
            weights_init=weights,
            means_init=means,
            precisions_init=np.linalg.inv(covs),
            reg_covar=reg,
            max_iter=n_iter,
            tol=0.0,
        ).fit(X)
    init = {"weights": weights, "means": means[:, None], "covariances": covs[:, None]}
    model = TPGMM(K, reg_covar=reg, max_iter=n_iter, min_iter=n_iter, init_params=init)
    with pytest.warns(ConvergenceWarning, match="did not converge"):
        model.fit(X[:, None, :])
    assert model.n_iter_ == gm.n_iter_ == n_iter
    assert model.converged_ is False
    np.testing.assert_allclose(model.score(X[:, None, :]), gm.score(X), rtol=1e-6)
    np.testing.assert_allclose(model.log_likelihood_history_, gm.lower_bounds_, rtol=1e-6)
    assert model.lower_bound_ == model.log_likelihood_history_[-1]
    np.testing.assert_allclose(model.weights_, gm.weights_, rtol=1e-6)
    np.testing.assert_allclose(model.means_[:, 0], gm.means_, rtol=1e-6, atol=1e-9)
    # reg_covar is added in every M-step, as in scikit-learn.
    np.testing.assert_allclose(model.covariances_[:, 0], gm.covariances_, rtol=1e-6, atol=1e-9)


def test_score_samples_is_product_over_frames(fitted, demos):
    X, A, b = demos
    Z = to_local(X[::97], A[::97], b[::97])
    expected = np.log(
        sum(
            fitted.weights_[k]
            * np.prod(
                [
                    multivariate_normal(fitted.means_[k, m], fitted.covariances_[k, m]).pdf(Z[:, m])
                    for m in range(2)
                ],
                axis=0,
            )
            for k in range(3)
        )
    )
    np.testing.assert_allclose(fitted.score_samples(Z), expected, rtol=1e-10)
    assert fitted.score(Z) == pytest.approx(expected.mean())
    proba = fitted.predict_proba(Z)
    assert proba.shape == (len(Z), 3)
    np.testing.assert_allclose(proba.sum(axis=1), 1.0)
    # Far from every component the plain densities underflow; the log domain does not.
    far = fitted.score_samples(Z[:2] + 1e3)
    assert np.all(np.isfinite(far)) and np.all(far < -1e5)
    assert np.all(np.isfinite(fitted.predict_proba(Z[:2] + 1e3)))


# ------------------------------------------------------------------ frames


def test_to_local_inverts_the_frame_maps():
    rng = np.random.default_rng(1)
    N, P, D = 20, 3, 3
    A = rng.normal(size=(N, P, D, D)) + 3 * np.eye(D)  # general, not rotations
    b = rng.normal(size=(N, P, D))
    X = rng.normal(size=(N, D))
    Z = to_local(X, A, b)
    assert Z.shape == (N, P, D)
    np.testing.assert_allclose(
        np.einsum("npij,npj->npi", A, Z) + b, np.broadcast_to(X[:, None], (N, P, D)), atol=1e-12
    )
    with pytest.raises(ValueError, match="singular"):
        to_local(X, np.zeros_like(A), b)
    with pytest.raises(ValueError, match=r"Expected b of shape \(20, 3, 3\)"):
        to_local(X, A, b[:, :2])


def test_components_recover_the_generating_frame(fitted):
    order = np.argsort(fitted.means_[:, 0, 0])  # by time
    np.testing.assert_allclose(fitted.weights_[order], 1.0 / 3.0, atol=0.02)
    np.testing.assert_allclose(fitted.means_[order, 0, 0], [1 / 6, 1 / 2, 5 / 6], atol=0.02)
    np.testing.assert_allclose(fitted.means_[order, 0, 1:], CENTRES, atol=0.03)
    spatial = fitted.covariances_[order, 0, 1:, 1:] - fitted.reg_covar * np.eye(2)
    np.testing.assert_allclose(spatial, NOISE, rtol=0.25, atol=1e-3)
    # In the unrelated frame the same components are spread out over the demonstrations.
    unrelated = np.trace(fitted.covariances_[:, 1, 1:, 1:], axis1=-2, axis2=-1)
    relevant = np.trace(fitted.covariances_[:, 0, 1:, 1:], axis1=-2, axis2=-1)
    assert np.all(unrelated > 20 * relevant)
    assert fitted.converged_ and fitted.n_iter_ > fitted.min_iter


def test_reproduction_for_new_task_parameters(fitted):
    rng = np.random.default_rng(7)
    (A0, b0), (A1, b1) = task_frame(rng), task_frame(rng)
    t = np.array([1 / 6, 1 / 2, 5 / 6])
    A = np.stack([A0, A1])
    b = np.stack([b0, b1])
    rep = fitted.predict(t, A, b, reg=1e-4)
    expected = CENTRES @ A0[1:, 1:].T + b0[1:]
    np.testing.assert_allclose(rep.mean, expected, atol=0.05)
    assert rep.covariance.shape == (3, 2, 2)
    assert rep.frame_means.shape == (2, 3, 2) and rep.frame_covariances.shape == (2, 3, 2, 2)
    assert rep.responsibilities.shape == (2, 3, 3)
    # The product is the fusion of the per-frame Gaussians; constant frames broadcast.
    mean, cov = product_of_gaussians(rep.frame_means, rep.frame_covariances)
    np.testing.assert_allclose(rep.mean, mean)
    np.testing.assert_allclose(rep.covariance, cov)
    full = fitted.predict(
        t[:, None], np.broadcast_to(A, (3, 2, 3, 3)), np.broadcast_to(b, (3, 2, 3)), reg=1e-4
    )
    np.testing.assert_allclose(full.mean, rep.mean)
    unfused = fitted.predict(t, A, b, reg=1e-4, fuse=False)
    assert unfused.mean is None and unfused.covariance is None
    np.testing.assert_allclose(unfused.frame_means, rep.frame_means)


def test_frame_map_of_the_gmr_output():
    # One frame whose output also depends on time (A[out, in] != 0): x = A_oo m + A_oi t + b_o.
    rng = np.random.default_rng(3)
    Z = np.column_stack([np.linspace(0, 1, 300), rng.normal(size=(300, 2))])[:, None, :]
    model = TPGMM(2, init="time").fit(Z)
    A = np.eye(3)
    A[1:, 1:] = [[2.0, 0.5], [0.0, 0.3]]
    A[1:, 0] = [4.0, -1.0]
    b = np.array([0.0, 1.0, 2.0])
    t = np.linspace(0, 1, 7)
    rep = model.predict(t, A[None], b[None], reg=1e-3)
    mean, cov, _ = gmr(
        model.weights_, model.means_[:, 0], model.covariances_[:, 0], t, [0], [1, 2], reg=1e-3
    )
    np.testing.assert_allclose(
        rep.frame_means[0], mean @ A[1:, 1:].T + np.outer(t, A[1:, 0]) + b[1:]
    )
    np.testing.assert_allclose(rep.frame_covariances[0], A[1:, 1:] @ cov @ A[1:, 1:].T)
    np.testing.assert_allclose(rep.mean, rep.frame_means[0], atol=1e-12)


def test_kmeans_init_is_one_clustering_for_all_frames():
    # Frame 1 is an exact affine image of frame 0: if component k holds the same samples in
    # both frames, its frame-1 mean is the image of its frame-0 mean, at every EM iteration.
    rng = np.random.default_rng(4)
    Z0 = np.concatenate(
        [rng.normal(size=(150, 2)) * 0.3 + c for c in ([0, 0], [3, 0], [0, 3], [3, 3])]
    )
    C = np.array([[-1.0, 0.4], [0.2, -2.0]])
    c = np.array([10.0, -4.0])
    Z = np.stack([Z0, Z0 @ C.T + c], axis=1)
    K = 4
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        model = TPGMM(K, init="kmeans", random_state=0, max_iter=3, min_iter=3).fit(Z)
    np.testing.assert_allclose(model.means_[:, 1], model.means_[:, 0] @ C.T + c, atol=1e-9)
    # The initial parameters come from one KMeans on the concatenated (N, P*D) coordinates.
    labels = KMeans(K, n_init=1, random_state=0).fit(Z.reshape(len(Z), -1)).labels_
    log_p = np.zeros((len(Z), K))
    for k in range(K):
        sel = Z[labels == k]
        log_p[:, k] = np.log(np.mean(labels == k))
        for m in range(2):
            cov = np.cov(sel[:, m].T, ddof=0) + model.reg_covar * np.eye(2)
            log_p[:, k] += multivariate_normal(sel[:, m].mean(axis=0), cov).logpdf(Z[:, m])
    first = np.mean(np.log(np.exp(log_p).sum(axis=1)))
    assert model.log_likelihood_history_[0] == pytest.approx(first, rel=1e-10)


# ------------------------------------------------------------------ errors and estimator API


def test_not_fitted():
    with pytest.raises(NotFittedError, match="not fitted"):
        TPGMM().score(np.zeros((4, 1, 2)))
    with pytest.raises(NotFittedError, match="not fitted"):
        TPGMM().predict(np.zeros(3), np.eye(2)[None], np.zeros((1, 2)))


@pytest.mark.parametrize(
    ("params", "message"),
    [
        ({"init": "random"}, "'init' parameter of TPGMM must be a str among"),
        ({"n_components": 0}, "'n_components' parameter of TPGMM must be an int in the range"),
        ({"reg_covar": -1.0}, "'reg_covar' parameter of TPGMM must be"),
        ({"max_iter": 2.5}, "'max_iter' parameter of TPGMM must be an int"),
        ({"reg_covar": [1e-3, -1.0]}, "reg_covar must be finite and >= 0"),
        ({"min_iter": 10, "max_iter": 5}, "must not exceed max_iter"),
        ({"time_index": 5}, "time_index 5 is out of range"),
        ({"n_components": 1000}, "needs at least 1000 samples"),
        ({"init_params": {"weights": [1.0]}}, "lacks"),
        (
            {
                "n_components": 2,
                "init_params": {
                    "weights": [0.5, 0.5],
                    "means": np.zeros((2, 2)),
                    "covariances": np.zeros((2, 1, 2, 2)),
                },
            },
            r"means'\] of shape \(2, 1, 2\)",
        ),
    ],
)
def test_bad_parameters(params, message):
    Z = np.random.default_rng(0).normal(size=(50, 1, 2))
    with pytest.raises(ValueError, match=message):
        TPGMM(**params).fit(Z)


def test_bad_observations():
    with pytest.raises(ValueError, match=r"shape \(N, P, D\)"):
        TPGMM(2).fit(np.zeros((10, 2)))
    Z = np.random.default_rng(0).normal(size=(10, 1, 2))
    Z[3, 0, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        TPGMM(2).fit(Z)
    gap = np.column_stack([np.r_[np.zeros(10), np.ones(10)], np.arange(20.0)])[:, None, :]
    with pytest.raises(ValueError, match="Time bin 1 holds 0"):
        TPGMM(3).fit(gap)


def test_singular_covariance_says_what_to_change():
    # Space is constant within each time bin: without regularisation the covariances are singular.
    t = np.linspace(0, 1, 100)
    Z = np.column_stack([t, (t > 0.5).astype(float), np.zeros(100)])[:, None, :]
    with pytest.raises(ValueError, match="Increase reg_covar"):
        TPGMM(2, reg_covar=0.0).fit(Z)
    assert TPGMM(2, reg_covar=1e-6, max_iter=10, min_iter=1).fit(Z).converged_


def test_kmeans_init_with_fewer_distinct_samples_than_components_raises():
    # Bug: k-means left the surplus components empty and EM returned an all-NaN model silently.
    Z = np.repeat(np.array([[[0.0, 1.0, 2.0]], [[1.0, 2.0, 3.0]], [[2.0, 0.0, 0.0]]]), 4, axis=0)
    with pytest.raises(ValueError, match="at least n_components=5 distinct samples, got 3"):
        TPGMM(5, init="kmeans", random_state=0).fit(Z)
    model = TPGMM(3, init="kmeans", random_state=0, max_iter=10, min_iter=1).fit(Z)
    assert np.isfinite(model.means_).all() and np.isfinite(model.covariances_).all()


def test_predict_rejects_frames_that_move_the_inputs(fitted):
    A, b = np.stack([np.eye(3)] * 2), np.zeros((2, 3))
    scaled = A.copy()
    scaled[0, 0, 0] = 2.0
    with pytest.raises(ValueError, match="unchanged"):
        fitted.predict(np.zeros(2), scaled, b)
    mixed = A.copy()
    mixed[1, 0, 2] = 0.5
    with pytest.raises(ValueError, match="unchanged"):
        fitted.predict(np.zeros(2), mixed, b)
    shifted = b.copy()
    shifted[0, 0] = 1.0
    with pytest.raises(ValueError, match="must not offset"):
        fitted.predict(np.zeros(2), A, shifted)
    coupled = A.copy()
    coupled[0, 1, 2] = 0.5
    with pytest.raises(ValueError, match="neither inputs nor outputs"):
        fitted.predict(np.zeros(2), coupled, b, out_idx=[1])
    with pytest.raises(ValueError, match=r"Expected A of shape \(2, 2, 3, 3\)"):
        fitted.predict(np.zeros(2), np.eye(3), b)


def test_convergence_warning_and_estimator_api(demos):
    X, A, b = demos
    Z = to_local(X, A, b)
    with pytest.warns(ConvergenceWarning, match="max_iter=2"):
        model = TPGMM(3, max_iter=2, min_iter=1, tol=0.0).fit(Z)
    assert model.n_iter_ == 2 and not model.converged_
    copy = clone(TPGMM(4, init="kmeans", reg_covar=1e-3))
    assert copy.get_params()["init"] == "kmeans" and not hasattr(copy, "weights_")
    with pytest.raises(ValueError, match=r"Expected Z of shape \(N, 2, 3\)"):
        model.score(Z[:, :1])
