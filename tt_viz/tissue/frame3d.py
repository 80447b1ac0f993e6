"""The 3D tissue frame: the plane through the regions' 3D means, beside the paper's 2D frame.

Region means come from the lifted landmarks (:func:`region_means_3d`); everything is in camera
space (OpenCV axes, scene units; see :mod:`tt_viz.geometry.camera`). The stability rules are the
2D frame's (:func:`tt_viz.tissue.frames.tissue_frames`): axes from PCA at a well-conditioned
reference frame, carried to every frame by the rotation that best maps the reference layout onto the
frame's (a weighted Kabsch fit, from the reference directly, so no drift and no flip where the
spreads cross), the rotation of the last frame where it was estimated where it cannot be.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tt_viz.tissue.frames import CONDITIONING_THRESHOLD

Array = NDArray[np.float64]

PLANARITY_THRESHOLD = 0.5
"""Planarity below which a frame's PCA normal is not used (see :attr:`TissueFrames3D`).

Planarity is ``(l2 - l3) / (l2 + l3)`` of the region means' scatter eigenvalues
``l1 >= l2 >= l3``: 1 for means on a plane that spans two directions, 0 where they are collinear
or as spread off the plane as across it. 0.5 is a spread ratio (off / across) of 0.58."""

__all__ = [
    "PLANARITY_THRESHOLD",
    "TissueFrames3D",
    "region_means_3d",
    "tissue_frames_3d",
]


@dataclass(frozen=True)
class TissueFrames3D:
    """The 3D tissue frame per frame.

    Attributes
    ----------
    origin : shape (T, 3), mean of the finite region means.
    axes : shape (T, 3, 3), columns e1, e2, n: e1, e2 span the tissue plane (e1 the reference
        frame's principal direction, carried), n its normal, pointing towards the camera;
        right-handed (det = +1).
    spread : shape (T, 3), standard deviation of the region means along e1, e2, n.
    conditioning : shape (T,), ``(l1 - l2) / (l1 + l2)`` of the scatter (as in 2D): how well the
        in-plane principal direction is defined.
    planarity : shape (T,), ``(l2 - l3) / (l2 + l3)``: how well the plane is defined.
    pca_normal : shape (T, 3), each frame's own PCA normal (signed like ``n``); NaN where the
        planarity is below the threshold.
    reference : the reference frame's index.
    """

    origin: Array
    axes: Array
    spread: Array
    conditioning: Array
    planarity: Array
    pca_normal: Array
    reference: int

    @property
    def normal(self) -> Array:
        """The plane's unit normals (T, 3), towards the camera."""
        return self.axes[:, :, 2]

    @property
    def transform(self) -> Array:
        """Tissue-frame -> camera transforms (T, 4, 4): ``[axes | origin]``."""
        T = self.origin.shape[0]
        m = np.tile(np.eye(4), (T, 1, 1))
        m[:, :3, :3] = self.axes
        m[:, :3, 3] = self.origin
        return m


def region_means_3d(
    points: ArrayLike, labels: ArrayLike, n_regions: int, valid: ArrayLike | None = None
) -> Array:
    """Each region's mean 3D point per frame, (T, K, 3); NaN where none of its points counts.

    Parameters
    ----------
    points : shape (T, M, 3), lifted tissue landmarks (NaN where their depth is unknown).
    labels : shape (M,), region index of each point (:attr:`tt_viz.tissue.regions.Regions.labels`).
    n_regions : K.
    valid : shape (T, M) bool, the points to use (e.g. visible ones); default all finite.
    """
    p = np.asarray(points, dtype=np.float64)
    lab = np.asarray(labels, dtype=np.intp)
    if p.ndim != 3 or p.shape[-1] != 3 or lab.shape != (p.shape[1],):
        raise ValueError(f"Expected points (T, M, 3) and labels (M,), got {p.shape}, {lab.shape}")
    use = np.isfinite(p).all(axis=-1)
    if valid is not None:
        use &= np.asarray(valid, dtype=bool)
    onehot = (lab[:, None] == np.arange(n_regions)[None, :]).astype(np.float64)  # (M, K)
    w = use.astype(np.float64)
    counts = w @ onehot  # (T, K)
    sums = np.einsum("tm,mk,tmi->tki", w, onehot, np.where(use[..., None], p, 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        means = sums / counts[..., None]
    return np.where(counts[..., None] > 0, means, np.nan)


def _kabsch(a: Array, b: Array, w: Array) -> Array | None:
    """The rotation R (3, 3) minimising ``sum w |R a - b|^2`` for centred a, b (K, 3); None
    where the layouts do not fix it (fewer than three weighted non-collinear points)."""
    h = (w[:, None] * a).T @ b
    u, s, vt = np.linalg.svd(h)
    if s[0] <= 0 or s[1] <= 1e-9 * s[0]:
        return None
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    return vt.T @ np.diag([1.0, 1.0, d]) @ u.T


def tissue_frames_3d(
    region_means: ArrayLike,
    *,
    weights: ArrayLike | None = None,
    min_conditioning: float = CONDITIONING_THRESHOLD,
    min_planarity: float = PLANARITY_THRESHOLD,
) -> TissueFrames3D:
    """The 3D tissue frame per frame (needs three regions or more).

    - Origin: the mean of the finite region means.
    - Reference frame ``r``: the first frame whose conditioning and planarity both reach their
      thresholds (else the first frame best in both, by their product). Its axes: e1 the
      principal direction of the region means, pointing towards the later regions (region
      order, as in 2D); n their smallest principal axis, pointing towards the camera; e2 = n x e1.
    - Every frame: the reference axes turned by the weighted 3D Kabsch rotation from ``r``'s
      centred layout to the frame's (weights ``weights[r] * weights[t]``), then the normal set to
      the frame's own PCA normal where the planarity reaches ``min_planarity`` (so the plane is
      exactly the one through that frame's means) and e1 projected onto that plane. Where the
      rotation cannot be estimated (fewer than three weighted regions, collinear means) the last
      estimated one is carried.

    Parameters
    ----------
    region_means : shape (T, K, 3), camera space (NaN where unknown), K >= 3.
    weights : shape (T, K), >= 0, default 1 where finite.
    min_conditioning : threshold in [0, 1).
    min_planarity : threshold in [0, 1]; 1 never uses the per-frame PCA normal (the normal is
        then the carried one throughout).

    Raises
    ------
    ValueError
        For a wrong shape, fewer than three regions, or no frame with three finite means.
    """
    mu = np.asarray(region_means, dtype=np.float64)
    if mu.ndim != 3 or mu.shape[-1] != 3 or mu.shape[0] == 0:
        raise ValueError(f"Expected region means of shape (T, K, 3), got {mu.shape}")
    T, K, _ = mu.shape
    if not (0.0 <= min_conditioning < 1.0 and 0.0 <= min_planarity <= 1.0):
        raise ValueError("Expected min_conditioning in [0, 1) and min_planarity in [0, 1]")
    if K < 3:
        raise ValueError(f"A 3D tissue frame needs at least 3 regions, got {K}")
    finite = np.isfinite(mu).all(axis=-1)
    if weights is None:
        w = finite.astype(np.float64)
    else:
        w = np.where(finite, np.asarray(weights, dtype=np.float64), 0.0)
        if w.shape != (T, K) or (w < 0).any():
            raise ValueError(f"Expected weights of shape ({T}, {K}), >= 0")
    usable = finite.sum(axis=1) >= 3
    if not usable.any():
        raise ValueError("no frame with three finite region means")
    mu0 = np.where(finite[..., None], mu, 0.0)
    n = np.maximum(finite.sum(axis=1), 1)
    origin = mu0.sum(axis=1) / n[:, None]
    last = np.maximum.accumulate(np.where(usable, np.arange(T), -1))
    last = np.where(last < 0, int(np.argmax(usable)), last)
    origin = origin[last]
    d = np.where(finite[..., None], mu0 - origin[:, None, :], 0.0)
    scatter = np.einsum("tki,tkj->tij", d, d) / n[:, None, None]
    evals, evecs = np.linalg.eigh(scatter)  # ascending
    l1, l2, l3 = evals[:, 2], evals[:, 1], np.maximum(evals[:, 0], 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        conditioning = np.where(l1 + l2 > 0, (l1 - l2) / (l1 + l2), 0.0)
        planarity = np.where(l2 + l3 > 0, (l2 - l3) / (l2 + l3), 0.0)
    conditioning = np.where(usable, np.clip(conditioning, 0, 1), 0.0)
    planarity = np.where(usable, np.clip(planarity, 0, 1), 0.0)
    good = (conditioning >= min_conditioning) & (planarity >= min_planarity)
    score = conditioning * planarity
    r = int(np.argmax(good)) if good.any() else int(np.argmax(score >= score.max() - 1e-9))

    e1 = evecs[r, :, 2]
    if np.sum((np.arange(K) - (K - 1) / 2.0) * (d[r] @ e1) * finite[r]) < 0:
        e1 = -e1
    nr = evecs[r, :, 0]
    if np.dot(nr, origin[r]) > 0:
        nr = -nr
    ref_axes = np.stack([e1, np.cross(nr, e1), nr], axis=-1)

    pca_n = evecs[:, :, 0].copy()
    flip = np.einsum("ti,ti->t", pca_n, origin) > 0
    pca_n[flip] *= -1.0
    planar = usable & (planarity >= min_planarity) & (min_planarity < 1.0)
    pca_n[~planar] = np.nan

    axes = np.empty((T, 3, 3))
    rot = np.eye(3)
    for t in range(T):
        pair = w[r] * w[t]
        if (pair > 0).sum() < 3:
            pair = (finite[r] & finite[t]).astype(np.float64)
        if (pair > 0).sum() >= 3:
            tot = pair.sum()
            a = mu0[r] - (pair[:, None] * mu0[r]).sum(axis=0) / tot
            b = mu0[t] - (pair[:, None] * mu0[t]).sum(axis=0) / tot
            est = _kabsch(a * (pair > 0)[:, None], b * (pair > 0)[:, None], pair)
            if est is not None:
                rot = est
        ax = rot @ ref_axes
        if planar[t]:
            nt = pca_n[t]
            e = ax[:, 0] - np.dot(ax[:, 0], nt) * nt
            e /= np.linalg.norm(e)
            ax = np.stack([e, np.cross(nt, e), nt], axis=-1)
        axes[t] = ax
    spread = np.sqrt(np.maximum(np.einsum("tia,tij,tja->ta", axes, scatter, axes), 0.0))
    return TissueFrames3D(
        origin=origin,
        axes=axes,
        spread=spread,
        conditioning=conditioning,
        planarity=planarity,
        pca_normal=pca_n,
        reference=r,
    )
