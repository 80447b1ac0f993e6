"""What a GMR does for an input beyond the range it was fitted on.

Far from the training inputs, plain GMR hands the prediction to whichever component is widest
along the input, which rarely continues the motion. The rules here (:data:`EXTRAPOLATION_RULES`)
are the alternatives :meth:`tt_viz.model.TPGMM.predict` offers, one input dimension at a time:

- ``"gmr"``: plain GMR everywhere.
- ``"clamp"``: GMR at the input clipped to the range (the output stays at its edge value).
- ``"last"``: from the edge's GMR Gaussian, the mean continues along the regression slope
  ``S_oi S_ii^{-1}`` of the component whose input mean is nearest that edge.
- ``"velocity"``: the mean continues along the GMR mean's own slope at the edge (a finite
  difference over the last 5 % of the range), so the path leaves the range with the velocity
  it had.

In the last three the covariance stays the edge's.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from tt_viz.model.gmr import gmr

__all__ = [
    "EXTRAPOLATION_RULES",
    "extrapolated_gmr",
]


Array = NDArray[np.float64]

EXTRAPOLATION_RULES = ("gmr", "clamp", "last", "velocity")
"""The rules of :func:`extrapolated_gmr`, by name."""

_VELOCITY_SPAN = 0.05
"""The velocity rule's finite difference spans this fraction of the input range."""


def extrapolated_gmr(
    weights: Array,
    means: Array,
    covariances: Array,
    x_in: Array,
    in_idx: NDArray[np.intp],
    out_idx: NDArray[np.intp],
    input_range: tuple[float, float],
    *,
    rule: str = "gmr",
    reg: float = 0.0,
) -> tuple[Array, Array, Array]:
    """GMR of ``out_idx`` on one input, with ``rule`` beyond ``input_range``.

    Parameters
    ----------
    weights : shape (K,); means : shape (K, D); covariances : shape (K, D, D)
        The mixture (one task frame's Gaussians).
    x_in : shape (Q, I)
        Queries; with a rule other than ``"gmr"``, I must be 1.
    in_idx, out_idx : input and output dimensions.
    input_range : (low, high), the training range of the input.
    rule : one of :data:`EXTRAPOLATION_RULES`.
    reg : added to the diagonal of the output covariance.

    Returns
    -------
    mean : shape (Q, O); covariance : shape (Q, O, O); responsibilities : shape (Q, K)
        As :func:`tt_viz.model.gmr`, the mean replaced beyond the range by the rule's.

    Raises
    ------
    ValueError
        On an unknown rule, or a rule other than ``"gmr"`` with several inputs.
    """
    if rule not in EXTRAPOLATION_RULES:
        raise ValueError(f"extrapolation must be one of {EXTRAPOLATION_RULES}, got {rule!r}")
    if rule == "gmr":
        return gmr(weights, means, covariances, x_in, in_idx, out_idx, reg=reg)
    if len(in_idx) != 1:
        raise ValueError(f"extrapolation={rule!r} needs a single input dimension")
    lo, hi = float(input_range[0]), float(input_range[1])
    i = in_idx[0]
    x = x_in[:, 0]
    mean, cov, resp = gmr(
        weights, means, covariances, np.clip(x_in, lo, hi), in_idx, out_idx, reg=reg
    )
    if rule == "clamp" or not hi > lo:
        return mean, cov, resp
    t_mu = means[:, i]
    for edge, beyond, k in ((hi, x > hi, np.argmax(t_mu)), (lo, x < lo, np.argmin(t_mu))):
        if not beyond.any():
            continue
        if rule == "last":
            slope = covariances[k, out_idx, i] / covariances[k, i, i]
        else:
            h = _VELOCITY_SPAN * (hi - lo) * (1.0 if edge == hi else -1.0)
            pair = np.array([[edge - h], [edge]])
            m2 = gmr(weights, means, covariances, pair, in_idx, out_idx, return_covariance=False)
            slope = (m2[0][1] - m2[0][0]) / h
        mean[beyond] += (x[beyond] - edge)[:, None] * slope
    return mean, cov, resp
