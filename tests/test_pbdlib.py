"""Reproduce PbDlib's demo_TPGMR01 on its Data02 set (figures in shared/data/pbdlib/README.md).

Protocol: the time row times 0.1; observations in each of the 2 frames Z_m = A_m^-1 (x - b_m);
3 components, time-based initialisation, reg 1e-4, at least 5 iterations, tol 1e-5; for each
demonstration, GMR on t in each frame (+ 1e-4 I), mapped by (A_m, b_m), fused by a product.

Details checked against the reference figures:
- the RMSE is sqrt(mean over t of the squared Euclidean error) of the 2-D position; the mean of
  the squared coordinates instead gives values sqrt(2) smaller ([0.1588, 0.1111, 0.0711, 0.1147]);
- PbDlib's time binning (edges[k] <= t < edges[k+1]) leaves the 4 samples at the maximum time out
  of the initialisation, ours puts them in the last bin: the figures agree to 1e-4 either way;
- EM's log-likelihood gain is 9.2e-4 at iteration 5 and -7.7e-4 at iteration 6 (EM with a
  diagonal regulariser is not monotone), so the stop at 6 is the same whether the test starts
  at iteration min_iter or min_iter + 1. The mean log-likelihood at that last E-step is 1.9800,
  under the final parameters 1.9794.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.io

from tt_viz.model import TPGMM, to_local

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "pbdlib" / "Data02.mat"


@pytest.fixture(scope="module")
def demos():
    if not DATA.exists():
        pytest.skip(f"{DATA} is absent")
    s = scipy.io.loadmat(DATA, squeeze_me=True, struct_as_record=False)["s"]
    out = []
    for demo in s:
        X = np.array(demo.Data0, dtype=np.float64).T  # (200, 3): t, x1, x2
        X[:, 0] *= 0.1
        A = np.stack([frame.A for frame in demo.p]).astype(np.float64)  # (2, 3, 3), constant
        b = np.stack([frame.b for frame in demo.p]).astype(np.float64)  # (2, 3)
        out.append((X, A, b))
    return out


@pytest.fixture(scope="module")
def model(demos):
    Z = np.concatenate(
        [
            to_local(
                X, np.broadcast_to(A, (len(X), *A.shape)), np.broadcast_to(b, (len(X), *b.shape))
            )
            for X, A, b in demos
        ]
    )
    assert Z.shape == (800, 2, 3)
    return TPGMM(3, init="time", reg_covar=1e-4, min_iter=5, tol=1e-5).fit(Z), Z


def test_em_figures(model):
    tpgmm, Z = model
    np.testing.assert_allclose(tpgmm.weights_, [0.3951, 0.2604, 0.3445], atol=1e-3)
    assert tpgmm.n_iter_ == 6 and tpgmm.converged_
    assert tpgmm.lower_bound_ == pytest.approx(1.98, abs=1e-2)
    assert tpgmm.score(Z) == pytest.approx(1.98, abs=1e-2)
    # The two values of the docstring, 6e-4 apart: a tolerance of 2e-4 tells them apart.
    assert tpgmm.lower_bound_ == pytest.approx(1.9800, abs=2e-4)  # the last E-step
    assert tpgmm.score(Z) == pytest.approx(1.9794, abs=2e-4)  # the final parameters


def test_reproduction_rmse(model, demos):
    tpgmm, _ = model
    rmse = []
    for X, A, b in demos:
        rep = tpgmm.predict(X[:, :1], A, b, in_idx=(0,), out_idx=(1, 2), reg=1e-4)
        error = rep.mean - X[:, 1:]
        rmse.append(np.sqrt(np.mean(np.sum(error**2, axis=1))))
    np.testing.assert_allclose(rmse, [0.2246, 0.1571, 0.1006, 0.1623], atol=1e-3)
    assert np.mean(rmse) == pytest.approx(0.1611, abs=1e-3)
