"""Timings of the model core against scikit-learn and the ``gmr`` package.

Run by hand: ``python benchmarks/bench_model.py``. Prints wall times and ratios; it asserts
nothing. Targets: our EM no slower than ``GaussianMixture`` for the same number of iterations
from the same start; our GMR (means and covariances) at least 5x faster than ``gmr.GMM.predict``
(means only).

Each comparison alternates the contenders over several rounds and reports the fastest round of
each (the least disturbed by other processes), once with the BLAS thread pool as it is and once
limited to one thread: on small shared machines OpenBLAS's threads can make mid-sized products
several times slower, which hits both libraries but not equally.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable

import numpy as np
from gmr import GMM
from sklearn.exceptions import ConvergenceWarning
from sklearn.mixture import GaussianMixture
from threadpoolctl import threadpool_limits

from tt_viz.model import TPGMM, gmr

N_SAMPLES, N_DIMS, N_COMPONENTS, N_ITER = 20_000, 4, 10, 50
N_QUERIES = 10_000
N_QUERIES_COV = 500  # gmr's per-query covariance path is timed on a subset and scaled up
ROUNDS_EM, ROUNDS_GMR = 5, 30


def fastest(contenders: dict[str, Callable[[], object]], rounds: int) -> dict[str, float]:
    """Fastest wall time in seconds of each contender, calls alternated over ``rounds``."""
    times: dict[str, list[float]] = {name: [] for name in contenders}
    for _ in range(rounds):
        for name, fn in contenders.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return {name: min(t) for name, t in times.items()}


def make_data(rng: np.random.Generator) -> np.ndarray:
    """A mixture of 10 anisotropic Gaussian clusters, shape (N_SAMPLES, N_DIMS)."""
    centres = rng.normal(scale=4.0, size=(N_COMPONENTS, N_DIMS))
    labels = rng.integers(N_COMPONENTS, size=N_SAMPLES)
    mixing = rng.normal(size=(N_COMPONENTS, N_DIMS, N_DIMS)) * 0.5
    noise = rng.normal(size=(N_SAMPLES, N_DIMS))
    return centres[labels] + np.einsum("nij,nj->ni", mixing[labels], noise)


def bench_em(X: np.ndarray, rng: np.random.Generator) -> TPGMM:
    """EM fit: TPGMM with one frame vs GaussianMixture, fixed iterations, same start."""
    weights = np.full(N_COMPONENTS, 1.0 / N_COMPONENTS)
    means = X[rng.choice(len(X), N_COMPONENTS, replace=False)]
    covariances = np.broadcast_to(np.cov(X.T), (N_COMPONENTS, N_DIMS, N_DIMS)).copy()
    reg = 1e-6
    ours = TPGMM(
        N_COMPONENTS,
        reg_covar=reg,
        max_iter=N_ITER,
        min_iter=N_ITER,
        init_params={
            "weights": weights,
            "means": means[:, None],
            "covariances": covariances[:, None],
        },
    )
    # With all three initial parameters given, GaussianMixture skips its k-means.
    theirs = GaussianMixture(
        N_COMPONENTS,
        covariance_type="full",
        weights_init=weights,
        means_init=means,
        precisions_init=np.linalg.inv(covariances),
        reg_covar=reg,
        max_iter=N_ITER,
        tol=0.0,
    )
    Z = X[:, None, :]
    print(f"EM, {N_SAMPLES} x {N_DIMS}, {N_COMPONENTS} full components, {N_ITER} iterations")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        for threads in (None, 1):
            with threadpool_limits(threads):
                t = fastest(
                    {"ours": lambda: ours.fit(Z), "sklearn": lambda: theirs.fit(X)}, ROUNDS_EM
                )
            label = "default BLAS threads" if threads is None else "1 BLAS thread"
            print(
                f"  [{label:20s}] tt_viz TPGMM (P=1) {t['ours'] * 1e3:8.1f} ms | "
                f"sklearn GaussianMixture {t['sklearn'] * 1e3:8.1f} ms | "
                f"sklearn / ours {t['sklearn'] / t['ours']:5.2f}x"
            )
    print(
        f"  mean log-likelihood: ours {ours.score(Z):.10f}, sklearn {theirs.score(X):.10f}; "
        f"iterations {ours.n_iter_} / {theirs.n_iter_}"
    )
    return ours


def bench_gmr(model: TPGMM, X: np.ndarray) -> None:
    """GMR of dims 1..3 on dim 0 for N_QUERIES inputs: ours vs the gmr package."""
    w, mu, S = model.weights_, model.means_[:, 0], model.covariances_[:, 0]
    x_in = np.linspace(X[:, 0].min(), X[:, 0].max(), N_QUERIES)[:, None]
    in_idx, out_idx = [0], [1, 2, 3]
    ref = GMM(N_COMPONENTS, priors=w, means=mu, covariances=S)
    print(f"GMR, {N_QUERIES} queries, {N_COMPONENTS} components, 1 input -> 3 outputs")
    for threads in (None, 1):
        with threadpool_limits(threads):
            t = fastest(
                {
                    "ours": lambda: gmr(w, mu, S, x_in, in_idx, out_idx),
                    "ours_means": lambda: gmr(
                        w, mu, S, x_in, in_idx, out_idx, return_covariance=False
                    ),
                    "predict": lambda: ref.predict(in_idx, x_in),
                },
                ROUNDS_GMR,
            )
        label = "default BLAS threads" if threads is None else "1 BLAS thread"
        print(
            f"  [{label:20s}] tt_viz gmr (means + covariances) {t['ours'] * 1e3:7.2f} ms | "
            f"gmr.GMM.predict (means only) {t['predict'] * 1e3:7.2f} ms | "
            f"predict / ours {t['predict'] / t['ours']:5.1f}x"
        )
        print(
            f"  [{label:20s}] tt_viz gmr (means only)          {t['ours_means'] * 1e3:7.2f} ms | "
            f"like for like: predict / ours {t['predict'] / t['ours_means']:5.1f}x"
        )
    # gmr's only covariance path: condition() then to_mvn(), one query at a time.
    step = N_QUERIES // N_QUERIES_COV
    sub = x_in[::step]
    start = time.perf_counter()
    ref_cov = np.stack([ref.condition(in_idx, x).to_mvn().covariance for x in sub])
    t_cov = (time.perf_counter() - start) * N_QUERIES / len(sub)
    mean, cov, _ = gmr(w, mu, S, x_in, in_idx, out_idx)
    print(
        f"  gmr condition().to_mvn() per query: {t_cov * 1e3:.0f} ms for {N_QUERIES} queries "
        f"(timed on {len(sub)}, scaled), {t_cov / t['ours']:.0f}x ours"
    )
    err_mean = np.abs(mean - ref.predict(in_idx, x_in)).max()
    err_cov = np.abs(cov[::step] - ref_cov).max()
    print(f"  max |difference|: means {err_mean:.1e}, covariances {err_cov:.1e} (timed subset)")


def main() -> None:
    rng = np.random.default_rng(0)
    X = make_data(rng)
    model = bench_em(X, rng)
    bench_gmr(model, X)


if __name__ == "__main__":
    main()
