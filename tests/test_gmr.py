"""Gaussian mixture regression against the ``gmr`` package and closed forms."""

from __future__ import annotations

import numpy as np
import pytest
from gmr import GMM

from tt_viz.model import gmr


def random_mixture(rng: np.random.Generator, K: int, D: int):
    """Weights (K,), means (K, D) and SPD covariances (K, D, D)."""
    A = rng.normal(size=(K, D, D))
    covs = A @ np.swapaxes(A, -1, -2) + 0.2 * np.eye(D)
    return rng.dirichlet(np.ones(K)), rng.normal(size=(K, D)) * 2.0, covs


@pytest.mark.parametrize(
    ("K", "D", "in_idx"),
    [(4, 3, [0]), (5, 5, [0, 2]), (3, 4, [3, 1]), (1, 2, [1])],
)
def test_matches_gmr_package(K, D, in_idx):
    rng = np.random.default_rng(K * 10 + D)
    weights, means, covs = random_mixture(rng, K, D)
    # gmr returns the remaining dimensions in increasing order.
    out_idx = [d for d in range(D) if d not in in_idx]
    x_in = rng.normal(size=(7, len(in_idx))) * 2.0
    mean, cov, resp = gmr(weights, means, covs, x_in, in_idx, out_idx)
    assert mean.shape == (7, len(out_idx)) and cov.shape == (7, len(out_idx), len(out_idx))
    np.testing.assert_allclose(resp.sum(axis=1), 1.0, rtol=1e-12)
    reference = GMM(K, priors=weights, means=means, covariances=covs)
    for q in range(len(x_in)):
        mvn = reference.condition(in_idx, x_in[q]).to_mvn()
        np.testing.assert_allclose(mean[q], mvn.mean, rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(cov[q], mvn.covariance, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(mean, reference.predict(in_idx, x_in), rtol=1e-8, atol=1e-8)


def test_output_order_follows_out_idx():
    rng = np.random.default_rng(1)
    weights, means, covs = random_mixture(rng, 3, 4)
    x = rng.normal(size=(5, 1))
    mean, cov, _ = gmr(weights, means, covs, x, [0], [1, 2, 3])
    mean_p, cov_p, _ = gmr(weights, means, covs, x, [0], [3, 1])
    np.testing.assert_allclose(mean_p, mean[:, [2, 0]], rtol=1e-12)
    np.testing.assert_allclose(cov_p, cov[:, [2, 0]][:, :, [2, 0]], rtol=1e-12)


def test_single_component_is_gaussian_conditioning():
    rng = np.random.default_rng(2)
    _, means, covs = random_mixture(rng, 1, 3)
    mu, S = means[0], covs[0]
    x = rng.normal(size=(4, 1))
    mean, cov, _ = gmr([1.0], means, covs, x, [0], [1, 2])
    expected_mean = mu[1:] + np.outer(x[:, 0] - mu[0], S[1:, 0] / S[0, 0])
    expected_cov = S[1:, 1:] - np.outer(S[1:, 0], S[0, 1:]) / S[0, 0]
    np.testing.assert_allclose(mean, expected_mean, rtol=1e-12)
    np.testing.assert_allclose(cov, np.broadcast_to(expected_cov, (4, 2, 2)), rtol=1e-12)


def test_covariance_includes_spread_of_component_means():
    # Two components with the same input marginal: h = (1/2, 1/2) everywhere, outputs +-d.
    means = np.array([[0.0, -3.0, 1.0], [0.0, 3.0, 1.0]])
    covs = np.stack([np.diag([1.0, 0.1, 0.2])] * 2)
    mean, cov, resp = gmr([0.5, 0.5], means, covs, np.array([0.3, -2.0]), [0], [1, 2], reg=1e-4)
    np.testing.assert_allclose(resp, 0.5)
    np.testing.assert_allclose(mean, [[0.0, 1.0]] * 2, atol=1e-12)
    # Law of total covariance: 0.1 + 0.25 * (6)^2 on the first output, plus reg.
    np.testing.assert_allclose(cov[0], np.diag([0.1 + 9.0 + 1e-4, 0.2 + 1e-4]), rtol=1e-12)


def test_one_dimensional_input_and_reg():
    rng = np.random.default_rng(3)
    weights, means, covs = random_mixture(rng, 3, 3)
    t = np.linspace(-1, 1, 11)
    mean, cov, _ = gmr(weights, means, covs, t, [0], [1, 2])
    mean2, cov2, _ = gmr(weights, means, covs, t[:, None], [0], [1, 2], reg=0.5)
    np.testing.assert_allclose(mean2, mean)
    np.testing.assert_allclose(cov2 - cov, np.broadcast_to(0.5 * np.eye(2), cov.shape), atol=1e-12)


def test_far_query_stays_finite():
    # All component densities underflow at x = 1e3; the log domain still picks the nearest.
    means = np.array([[0.0, 0.0], [10.0, 5.0]])
    covs = np.stack([np.diag([1e-2, 1.0])] * 2)
    mean, cov, resp = gmr([0.5, 0.5], means, covs, np.array([[1e3]]), [0], [1])
    assert np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))
    np.testing.assert_allclose(resp, [[0.0, 1.0]], atol=1e-12)


def test_invariant_to_large_offsets():
    # Moments are accumulated about reference points: shifting inputs and outputs by a large
    # constant shifts the mean and leaves the covariance unchanged.
    rng = np.random.default_rng(4)
    weights, means, covs = random_mixture(rng, 4, 3)
    x = rng.normal(size=(9, 1))
    mean, cov, _ = gmr(weights, means, covs, x, [0], [1, 2])
    shift = np.array([1e4, 1e6, -1e6])
    mean_s, cov_s, _ = gmr(weights, means + shift, covs, x + shift[0], [0], [1, 2])
    np.testing.assert_allclose(mean_s - shift[1:], mean, atol=1e-8)
    np.testing.assert_allclose(cov_s, cov, rtol=1e-7, atol=1e-7)


def test_rejects_bad_input():
    rng = np.random.default_rng(5)
    weights, means, covs = random_mixture(rng, 2, 3)
    x = np.zeros((4, 1))
    with pytest.raises(ValueError, match="overlap"):
        gmr(weights, means, covs, x, [0], [0, 1])
    with pytest.raises(ValueError, match="out of range"):
        gmr(weights, means, covs, x, [0], [1, 3])
    with pytest.raises(ValueError, match="repeated"):
        gmr(weights, means, covs, np.zeros((4, 2)), [0, 0], [1])
    with pytest.raises(ValueError, match=r"Expected x_in of shape \(Q, 2\)"):
        gmr(weights, means, covs, x, [0, 1], [2])
    with pytest.raises(ValueError, match="NaN"):
        gmr(weights, means, covs, np.full((4, 1), np.nan), [0], [1])
    with pytest.raises(ValueError, match="non-negative"):
        gmr([-0.5, 1.5], means, covs, x, [0], [1])
    singular = covs.copy()
    singular[0, 0, 0] = 0.0
    with pytest.raises(ValueError, match="input-marginal covariance"):
        gmr(weights, means, singular, x, [0], [1])


def test_many_queries_are_independent_of_blocking():
    # Queries are processed in blocks internally; results must not depend on it.
    rng = np.random.default_rng(6)
    weights, means, covs = random_mixture(rng, 5, 3)
    x = rng.normal(size=(5000, 1)) * 2.0
    mean, cov, resp = gmr(weights, means, covs, x, [0], [1, 2])
    for part in (slice(0, 1), slice(2047, 2050), slice(4999, 5000)):
        mean_p, cov_p, resp_p = gmr(weights, means, covs, x[part], [0], [1, 2])
        np.testing.assert_allclose(mean[part], mean_p, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(cov[part], cov_p, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(resp[part], resp_p, rtol=1e-13, atol=1e-13)


def test_zero_weight_component_is_ignored():
    rng = np.random.default_rng(7)
    _, means, covs = random_mixture(rng, 2, 3)
    x = rng.normal(size=(6, 1))
    mean, cov, resp = gmr([0.0, 2.0], means, covs, x, [0], [1, 2])
    mean1, cov1, _ = gmr([1.0], means[1:], covs[1:], x, [0], [1, 2])
    np.testing.assert_allclose(resp[:, 0], 0.0)
    np.testing.assert_allclose(mean, mean1, rtol=1e-12)
    np.testing.assert_allclose(cov, cov1, rtol=1e-12, atol=1e-14)


def test_means_only_path_equals_full_path():
    rng = np.random.default_rng(5)
    K, D = 4, 3
    A = rng.normal(size=(K, D, D))
    covs = A @ np.swapaxes(A, 1, 2) + 0.5 * np.eye(D)
    means = rng.normal(size=(K, D))
    w = rng.uniform(0.1, 1, K)
    x = rng.normal(size=(3000, 1))
    mean, cov, resp = gmr(w, means, covs, x, [0], [2, 1])
    mean2, cov2, resp2 = gmr(w, means, covs, x, [0], [2, 1], return_covariance=False)
    assert cov2 is None and cov.shape == (3000, 2, 2)
    np.testing.assert_allclose(mean2, mean, rtol=0, atol=1e-12)
    np.testing.assert_allclose(resp2, resp, rtol=0, atol=1e-15)
