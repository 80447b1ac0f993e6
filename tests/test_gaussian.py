"""Gaussian densities, affine maps and products."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import multivariate_normal

from tt_viz.model import log_gaussian_density, product_of_gaussians, transform_gaussians
from tt_viz.model.gaussian import triangular_inverse


def random_spd(rng: np.random.Generator, shape: tuple[int, ...], D: int) -> np.ndarray:
    """Random well-conditioned SPD matrices of shape (*shape, D, D)."""
    A = rng.normal(size=(*shape, D, D))
    return A @ np.swapaxes(A, -1, -2) + 0.5 * np.eye(D)


def test_log_density_matches_scipy():
    rng = np.random.default_rng(0)
    N, K, D = 50, 4, 3
    X = rng.normal(size=(N, D))
    means = rng.normal(size=(K, D))
    covs = random_spd(rng, (K,), D)
    got = log_gaussian_density(X, means, covs)
    assert got.shape == (N, K)
    for k in range(K):
        expected = multivariate_normal(means[k], covs[k]).logpdf(X)
        np.testing.assert_allclose(got[:, k], expected, rtol=1e-12, atol=1e-12)


def test_log_density_one_dimension():
    X = np.array([[0.0], [1.0], [3.0]])
    got = log_gaussian_density(X, np.array([[1.0]]), np.array([[[4.0]]]))
    expected = -0.5 * np.log(2 * np.pi * 4.0) - 0.5 * (X[:, 0] - 1.0) ** 2 / 4.0
    np.testing.assert_allclose(got[:, 0], expected, rtol=1e-14)


def test_log_density_far_from_mean_is_finite():
    # Densities that underflow in the plain domain stay finite in the log domain.
    got = log_gaussian_density(np.array([[1e3, 0.0]]), np.zeros((1, 2)), 1e-4 * np.eye(2)[None])
    assert np.isfinite(got).all() and got[0, 0] < -1e9


def test_log_density_rejects_bad_input():
    rng = np.random.default_rng(1)
    X, means, covs = rng.normal(size=(5, 2)), np.zeros((2, 2)), np.stack([np.eye(2)] * 2)
    with pytest.raises(ValueError, match=r"Expected X of shape \(N, D\)"):
        log_gaussian_density(X[0], means, covs)
    with pytest.raises(ValueError, match="Expected covariances of shape"):
        log_gaussian_density(X, means, covs[:1])
    with pytest.raises(ValueError, match="NaN"):
        log_gaussian_density(np.full((5, 2), np.nan), means, covs)
    singular = covs.copy()
    singular[1] = [[1.0, 1.0], [1.0, 1.0]]
    with pytest.raises(ValueError, match=r"index \(1,\) is not symmetric positive definite"):
        log_gaussian_density(X, means, singular)


def test_triangular_inverse():
    rng = np.random.default_rng(2)
    L = np.linalg.cholesky(random_spd(rng, (3, 4), 5))
    L_inv = triangular_inverse(L)
    np.testing.assert_allclose(L_inv @ L, np.broadcast_to(np.eye(5), L.shape), atol=1e-12)
    assert np.all(np.triu(L_inv, 1) == 0.0)


def test_transform_direct_formula_with_broadcasting():
    rng = np.random.default_rng(3)
    Q, P, D = 6, 2, 3
    A = rng.normal(size=(Q, P, D, D)) * 3.0  # not rotations
    b = rng.normal(size=(Q, P, D))
    means = rng.normal(size=(P, D))
    covs = random_spd(rng, (P,), D)
    new_means, new_covs = transform_gaussians(A, b, means, covs)
    assert new_means.shape == (Q, P, D) and new_covs.shape == (Q, P, D, D)
    for q in range(Q):
        for m in range(P):
            np.testing.assert_allclose(new_means[q, m], A[q, m] @ means[m] + b[q, m], atol=1e-12)
            expected = A[q, m] @ covs[m] @ A[q, m].T
            np.testing.assert_allclose(new_covs[q, m], expected, rtol=1e-12, atol=1e-12)
    assert np.array_equal(new_covs, np.swapaxes(new_covs, -1, -2))


def test_transform_monte_carlo_scaled_map():
    # A scaled, sheared map: the covariance must transform as A S A^T (not as a rotation would).
    rng = np.random.default_rng(4)
    A = np.array([[0.1, 0.0], [0.3, 10.0]])
    b = np.array([5.0, -2.0])
    mean, cov = np.array([1.0, 2.0]), np.array([[2.0, 0.6], [0.6, 0.5]])
    n = 50_000
    samples = rng.multivariate_normal(mean, cov, size=n) @ A.T + b
    new_mean, new_cov = transform_gaussians(A, b, mean, cov)
    # Four standard errors of the sample mean and covariance.
    std = np.sqrt(np.diag(new_cov))
    assert np.all(np.abs(samples.mean(axis=0) - new_mean) < 4 * std / np.sqrt(n))
    cov_se = np.sqrt((new_cov**2 + np.outer(std**2, std**2)) / n)
    assert np.all(np.abs(np.cov(samples.T) - new_cov) < 4 * cov_se)


def test_product_closed_form_one_dimension():
    means = np.array([[1.0], [4.0]])
    covs = np.array([[[1.0]], [[3.0]]])
    mean, cov = product_of_gaussians(means, covs)
    np.testing.assert_allclose(cov, [[0.75]], rtol=1e-14)
    np.testing.assert_allclose(mean, [(1.0 * 3.0 + 4.0 * 1.0) / 4.0], rtol=1e-14)


def test_product_closed_form_and_density_identity():
    rng = np.random.default_rng(5)
    P, Q, D = 3, 4, 3
    means = rng.normal(size=(P, Q, D))
    covs = random_spd(rng, (P, Q), D)
    mean, cov = product_of_gaussians(means, covs, axis=0)
    assert mean.shape == (Q, D) and cov.shape == (Q, D, D)
    precisions = np.linalg.inv(covs)
    expected_cov = np.linalg.inv(precisions.sum(axis=0))
    expected_mean = np.einsum(
        "qij,qj->qi", expected_cov, np.einsum("pqij,pqj->qi", precisions, means)
    )
    np.testing.assert_allclose(cov, expected_cov, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(mean, expected_mean, rtol=1e-10, atol=1e-12)
    # prod_p N(x | mu_p, S_p) / N(x | mu, S) does not depend on x.
    x = rng.normal(size=(5, D))
    for q in range(Q):
        ratio = sum(multivariate_normal(means[p, q], covs[p, q]).logpdf(x) for p in range(P))
        ratio -= multivariate_normal(mean[q], cov[q]).logpdf(x)
        np.testing.assert_allclose(ratio, ratio[0], atol=1e-10)


def test_product_axis_argument():
    rng = np.random.default_rng(6)
    means = rng.normal(size=(4, 3, 2))
    covs = random_spd(rng, (4, 3), 2)
    mean0, cov0 = product_of_gaussians(means, covs, axis=0)
    mean1, cov1 = product_of_gaussians(np.swapaxes(means, 0, 1), np.swapaxes(covs, 0, 1), axis=1)
    np.testing.assert_allclose(mean1, mean0, rtol=1e-12)
    np.testing.assert_allclose(cov1, cov0, rtol=1e-12)
    with pytest.raises(ValueError, match="out of range"):
        product_of_gaussians(means, covs, axis=2)


def test_product_rejects_singular():
    with pytest.raises(ValueError, match="positive definite"):
        product_of_gaussians(np.zeros((2, 2)), np.stack([np.eye(2), np.zeros((2, 2))]))


@st.composite
def gaussian_stacks(draw):
    seed = draw(st.integers(0, 2**32 - 1))
    P = draw(st.integers(1, 4))
    D = draw(st.integers(1, 4))
    rng = np.random.default_rng(seed)
    scale = 10.0 ** draw(st.floats(-2, 2))
    means = rng.normal(size=(P, D)) * scale
    covs = random_spd(rng, (P,), D) * scale**2
    return means, covs, rng.permutation(P)


@settings(max_examples=60, deadline=None)
@given(gaussian_stacks())
def test_product_is_symmetric_pd_and_order_invariant(stack):
    means, covs, order = stack
    mean, cov = product_of_gaussians(means, covs)
    assert np.array_equal(cov, cov.T)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    mean_p, cov_p = product_of_gaussians(means[order], covs[order])
    np.testing.assert_allclose(mean_p, mean, rtol=1e-9, atol=1e-9 * np.abs(means).max())
    np.testing.assert_allclose(cov_p, cov, rtol=1e-9, atol=1e-9 * np.abs(cov).max())
    # The product is tighter than every factor: S_p - S is positive semi-definite.
    for S in covs:
        assert np.linalg.eigvalsh(S - cov).min() > -1e-9 * np.abs(S).max()


@settings(max_examples=40, deadline=None)
@given(gaussian_stacks())
def test_product_with_itself_halves_covariance(stack):
    means, covs, _ = stack
    mean, cov = product_of_gaussians(np.stack([means[0]] * 2), np.stack([covs[0]] * 2))
    np.testing.assert_allclose(cov, covs[0] / 2, rtol=1e-9, atol=1e-12 * np.abs(covs[0]).max())
    np.testing.assert_allclose(mean, means[0], rtol=1e-9, atol=1e-9 * np.abs(means[0]).max())
