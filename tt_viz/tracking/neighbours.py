"""Displacements interpolated from scattered neighbours: a local affine fit of the known
displacements around each wanted point, ridge-regularised towards one global affine motion.

The LK tracker moves an untrusted or hidden point with its trusted neighbours, and checks each
flow against a leave-one-out prediction from the others, with :func:`neighbour_displacement`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from tt_viz.tracking.base import Array

__all__ = ["neighbour_displacement"]


def neighbour_displacement(
    src_xy: Array,
    src_disp: Array,
    dst_xy: Array,
    *,
    k: int = 8,
    ridge: float = 0.1,
    exclude: NDArray[np.intp] | None = None,
    return_gradient: bool = False,
) -> Array | tuple[Array, Array]:
    """Displacements at ``dst_xy`` interpolated from displacements known at ``src_xy``.

    For each destination point a weighted affine model ``d(p) = t + G (p - p0)`` is fitted to its
    ``k`` nearest sources (Gaussian weights at the scale of their mean squared distance), with a
    ridge penalty ``ridge`` (relative to the total weight) on ``G``, so that one or two neighbours
    give their (weighted) mean translation and collinear ones stay well posed. The ridge pulls
    ``G`` towards the gradient of one affine field fitted to all sources (rather than zero), so a
    global rotation or scaling of the tissue carries over to points whose neighbours all lie on
    one side.

    Parameters
    ----------
    src_xy : ndarray, shape (V, 2)
        Where the displacement is known, pixels.
    src_disp : ndarray, shape (V, 2)
        The displacements there, pixels.
    dst_xy : ndarray, shape (U, 2)
        Where it is wanted.
    k : int
        Neighbours per destination point.
    ridge : float
        Regularisation of the affine part (dimensionless; 0 = plain weighted least squares).
    exclude : ndarray of int, shape (U,), optional
        For each destination, a source index to leave out (-1 for none): a leave-one-out
        prediction when the destinations are sources themselves.
    return_gradient : bool
        Also return the fitted local gradients ``G``, shape (U, 2, 2).

    Returns
    -------
    ndarray, shape (U, 2)
        Displacements; zero when there are no sources. With ``return_gradient``, a tuple of the
        displacements and the gradients (U, 2, 2) (``G[u, i, j] = d disp_i / d x_j``).
    """
    src_xy = np.asarray(src_xy, dtype=np.float64).reshape(-1, 2)
    src_disp = np.asarray(src_disp, dtype=np.float64).reshape(-1, 2)
    dst_xy = np.asarray(dst_xy, dtype=np.float64).reshape(-1, 2)
    n_src, n_dst = src_xy.shape[0], dst_xy.shape[0]
    if n_dst == 0 or n_src == 0:
        zero = np.zeros((n_dst, 2))
        return (zero, np.zeros((n_dst, 2, 2))) if return_gradient else zero
    kk = min(k, n_src)
    rel = src_xy[None, :, :] - dst_xy[:, None, :]  # (U, V, 2)
    d2 = np.einsum("uvi,uvi->uv", rel, rel)
    if exclude is not None:
        exclude = np.asarray(exclude, dtype=np.intp)
        if n_src == 1:
            d = np.where((exclude >= 0)[:, None], 0.0, src_disp[0])
            return (d, np.zeros((n_dst, 2, 2))) if return_gradient else d
        rows_x = np.flatnonzero(exclude >= 0)
        d2[rows_x, exclude[rows_x]] = np.inf
        kk = min(kk, n_src - 1)
    if kk < n_src:
        idx = np.argpartition(d2, kk - 1, axis=1)[:, :kk]
    else:
        idx = np.broadcast_to(np.arange(n_src), (n_dst, n_src))
    rows = np.arange(n_dst)[:, None]
    dn = d2[rows, idx]  # (U, k)
    finite = np.isfinite(dn)
    scale2 = np.maximum(np.where(finite, dn, 0.0).sum(1) / np.maximum(finite.sum(1), 1), 1.0)
    w = np.exp(-0.5 * dn / scale2[:, None])  # excluded sources (inf) get weight 0
    w = np.where(finite, w, 0.0)
    r = rel[rows, idx] / np.sqrt(scale2)[:, None, None]  # (U, k, 2), dimensionless
    x = np.concatenate([np.ones((n_dst, kk, 1)), r], axis=2)  # (U, k, 3)
    m = np.einsum("uk,uki,ukj->uij", w, x, x)
    lam = ridge * w.sum(axis=1)  # (U,)
    m[:, 1, 1] += lam
    m[:, 2, 2] += lam
    m += 1e-12 * np.eye(3)
    b = np.einsum("uk,uki,ukj->uij", w, x, src_disp[idx])  # (U, 3, 2)
    # The ridge pulls the local gradient towards the global one (in the scaled coordinates).
    g0 = _global_gradient(src_xy, src_disp, exclude, n_dst)  # (U, 2, 2): d = t + g0 @ p
    b[:, 1:, :] += lam[:, None, None] * np.sqrt(scale2)[:, None, None] * np.transpose(g0, (0, 2, 1))
    beta = np.linalg.solve(m, b)
    if return_gradient:
        grad = np.transpose(beta[:, 1:, :], (0, 2, 1)) / np.sqrt(scale2)[:, None, None]
        return beta[:, 0, :], grad
    return beta[:, 0, :]


def _global_gradient(
    src_xy: Array, src_disp: Array, exclude: NDArray[np.intp] | None, n_dst: int
) -> Array:
    """Gradients (U, 2, 2) of the least-squares affine displacement field ``t + G p`` of all
    sources, each leaving out its excluded source (zero where fewer than 3 sources remain or they
    are collinear)."""
    n = src_xy.shape[0]
    s1 = src_xy.sum(axis=0)
    d1 = src_disp.sum(axis=0)
    spp = src_xy.T @ src_xy
    spd = src_xy.T @ src_disp
    cnt = np.full(n_dst, float(n))
    s1u = np.broadcast_to(s1, (n_dst, 2)).copy()
    d1u = np.broadcast_to(d1, (n_dst, 2)).copy()
    sppu = np.broadcast_to(spp, (n_dst, 2, 2)).copy()
    spdu = np.broadcast_to(spd, (n_dst, 2, 2)).copy()
    if exclude is not None:
        rows = np.flatnonzero(exclude >= 0)
        p, d = src_xy[exclude[rows]], src_disp[exclude[rows]]
        cnt[rows] -= 1.0
        s1u[rows] -= p
        d1u[rows] -= d
        sppu[rows] -= p[:, :, None] * p[:, None, :]
        spdu[rows] -= p[:, :, None] * d[:, None, :]
    safe = np.maximum(cnt, 1.0)[:, None, None]
    mu = s1u / safe[:, :, 0]
    md = d1u / safe[:, :, 0]
    cov = sppu - safe * mu[:, :, None] * mu[:, None, :]
    cross = spdu - safe * mu[:, :, None] * md[:, None, :]
    tr = np.trace(cov, axis1=1, axis2=2)
    det = np.linalg.det(cov)
    ok = (cnt >= 3) & (det > 1e-8 * np.maximum(tr, 1e-12) ** 2)
    out = np.zeros((n_dst, 2, 2))
    if ok.any():
        out[ok] = np.transpose(np.linalg.solve(cov[ok], cross[ok]), (0, 2, 1))
    return out
