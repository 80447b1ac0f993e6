"""Tissue regions and their per-frame Gaussians: the tissue landmarks grouped into regions (the
expert's clusters, KMeans for the rest), each region's mean and covariance per frame from its
visible points (carried where too few are seen), and the frame ranges those flags make.

Every function is vectorised over frames: inputs carry a leading time axis of length T.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tt_viz.io.landmarks import Annotation

__all__ = [
    "PROCESS_NOISE_PX2",
    "RegionGaussians",
    "Regions",
    "assign_regions",
    "frame_ranges",
    "region_gaussians",
]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Regions:
    """The domain clustering of the tissue landmarks.

    Attributes
    ----------
    names : region names, expert clusters first (sorted), then automatic ones (``auto_<i>``).
    landmark_index : shape (M,), index of each tissue landmark among all landmarks.
    labels : shape (M,), region index of each tissue landmark.
    expert : shape (K,), True where the region came from the expert's labels.
    """

    names: tuple[str, ...]
    landmark_index: NDArray[np.intp]
    labels: NDArray[np.intp]
    expert: NDArray[np.bool_]

    @property
    def n_regions(self) -> int:
        return len(self.names)


def assign_regions(
    annotation: Annotation, n_clusters: int | None = None, *, random_state: int = 0
) -> Regions:
    """Group tissue landmarks into regions.

    Landmarks with an expert ``cluster`` keep it; the others are grouped by scikit-learn's KMeans
    into ``n_clusters`` automatic regions, on their annotated positions.

    Raises
    ------
    ValueError
        If unlabelled landmarks exist but ``n_clusters`` is not given or is larger than their count,
        or if a region ends up with fewer than 2 landmarks.
    """
    tissue = annotation.indices("tissue")
    if tissue.size == 0:
        raise ValueError("annotation has no tissue landmarks")
    clusters = [annotation.landmarks[i].cluster for i in tissue]
    expert_names = sorted({c for c in clusters if c is not None})
    labels = np.full(tissue.size, -1, dtype=np.intp)
    for r, name in enumerate(expert_names):
        labels[[c == name for c in clusters]] = r
    unlabelled = np.flatnonzero(labels < 0)
    names = list(expert_names)
    if unlabelled.size:
        if n_clusters is None:
            raise ValueError(
                f"{unlabelled.size} tissue landmark(s) have no 'cluster'; give the number of "
                "automatic regions (n_clusters)"
            )
        if not 1 <= n_clusters <= unlabelled.size:
            raise ValueError(
                f"n_clusters={n_clusters} needs between 1 and {unlabelled.size} unlabelled points"
            )
        xy = annotation.xy[tissue[unlabelled]]
        from sklearn.cluster import KMeans  # imported here: scikit-learn takes a second to load

        km = KMeans(n_clusters=n_clusters, n_init=10, random_state=random_state).fit(xy)
        # KMeans numbers clusters arbitrarily: order them by their centre, left to right.
        order = np.lexsort((km.cluster_centers_[:, 1], km.cluster_centers_[:, 0]))
        rank = np.empty(n_clusters, dtype=np.intp)
        rank[order] = np.arange(n_clusters)
        labels[unlabelled] = len(expert_names) + rank[km.labels_]
        names += [f"auto_{i}" for i in range(n_clusters)]
    counts = np.bincount(labels, minlength=len(names))
    if (counts < 2).any():
        small = [names[i] for i in np.flatnonzero(counts < 2)]
        raise ValueError(f"region(s) {small} have fewer than 2 landmarks")
    expert = np.arange(len(names)) < len(expert_names)
    return Regions(names=tuple(names), landmark_index=tissue, labels=labels, expert=expert)


PROCESS_NOISE_PX2 = 1.0
"""Default growth of a carried region Gaussian's covariance, px^2 per frame (on each axis): a
region unseen for k frames keeps its last Gaussian with ``k * PROCESS_NOISE_PX2 * I`` added, so
its standard deviation grows like ``sqrt(k)`` px (5 px after 25 frames)."""


@dataclass(frozen=True)
class RegionGaussians:
    """Per-frame Gaussian of each region's visible landmarks.

    Attributes
    ----------
    means : shape (T, K, 2), pixels.
    covariances : shape (T, K, 2, 2), pixels^2.
    n_visible : shape (T, K), visible landmarks used at each frame.
    valid : shape (T, K); False where too few points were visible (see :func:`region_gaussians`)
        and the Gaussian was carried from the nearest valid frame (the previous one, or the
        first valid one at the start), its covariance grown with the frames since.
    frames_since_valid : shape (T, K), 0 where valid, else the number of frames to the valid
        frame the Gaussian was carried from; -1 in every frame of a region that is never valid
        (its Gaussian is then the one of all its points' tracker estimates).
    min_visible : shape (K,), the fewest visible points that make a region's Gaussian valid.
    """

    means: Array
    covariances: Array
    n_visible: NDArray[np.intp]
    valid: NDArray[np.bool_]
    frames_since_valid: NDArray[np.intp]
    min_visible: NDArray[np.intp]

    @property
    def never_valid(self) -> NDArray[np.bool_]:
        """Regions never valid in the session, shape (K,)."""
        return ~self.valid.any(axis=0)


def _weighted_gaussians(xy: Array, w: Array) -> tuple[Array, Array, Array]:
    """Per frame and region: weight sum (T, K), mean (T, K, 2), covariance with ddof=1
    (T, K, 2, 2) of the points ``xy`` (T, M, 2) weighted by ``w`` (T, M, K) in {0, 1}."""
    n = w.sum(axis=1)
    means = np.einsum("tmk,tmd->tkd", w, xy) / np.maximum(n, 1.0)[..., None]
    diff = xy[:, :, None, :] - means[:, None, :, :]  # (T, M, K, 2)
    covs = np.einsum("tmki,tmkj->tkij", diff * w[..., None], diff)
    return n, means, covs / np.maximum(n - 1.0, 1.0)[..., None, None]


def region_gaussians(
    xy: Array,
    visible: NDArray[np.bool_],
    labels: NDArray[np.intp],
    n_regions: int,
    *,
    min_points: int = 3,
    process_noise_px2: float = PROCESS_NOISE_PX2,
    names: Sequence[str] | None = None,
) -> RegionGaussians:
    """Mean and covariance (ddof=1) of each region from its visible points, per frame.

    A region's Gaussian is valid at a frame when at least ``max(2, min(min_points, M_k))`` of
    its ``M_k`` landmarks are visible (so a region of two landmarks, which landmarks.json allows,
    is valid when both are seen). Where it is not valid, the region keeps its last valid Gaussian
    (the first valid one before any) with the covariance grown by
    ``process_noise_px2 * frames_since_valid * I``. A region never valid in the whole session gets
    the per-frame Gaussian of all its points' tracker estimates (those with finite coordinates), is
    flagged invalid in every frame and a warning is issued. Hidden points never make this raise.

    Parameters
    ----------
    xy : shape (T, M, 2), tissue landmark positions, pixels (hidden points carry an estimate; a
        point with a non-finite coordinate is treated as hidden and left out of every sum).
    visible : shape (T, M).
    labels : shape (M,), region of each landmark in ``[0, n_regions)``.
    min_points : fewest visible points for a region's Gaussian at a frame (>= 2), lowered to
        the region's landmark count for smaller regions.
    process_noise_px2 : covariance growth of a carried Gaussian, px^2 per frame (>= 0).
    names : region names, for the warning (default: region indices).

    Raises
    ------
    ValueError
        For ``min_points < 2``, a negative ``process_noise_px2``, or a region without landmarks.

    Warns
    -----
    UserWarning
        When a region is never valid in the session.
    """
    xy = np.asarray(xy, dtype=np.float64)
    # A point without finite coordinates is never used: it counts as hidden, and its coordinates
    # are zeroed so that its zero weight keeps it out of every sum (0 * NaN would be NaN).
    finite = np.isfinite(xy).all(axis=-1)
    visible = np.asarray(visible, dtype=bool) & finite
    xy = np.where(finite[..., None], xy, 0.0)
    if min_points < 2:
        raise ValueError(f"min_points must be at least 2, got {min_points}")
    if not (np.isfinite(process_noise_px2) and process_noise_px2 >= 0):
        raise ValueError(f"process_noise_px2 must be >= 0, got {process_noise_px2}")
    onehot = labels[:, None] == np.arange(n_regions)[None, :]  # (M, K)
    sizes = onehot.sum(axis=0)
    if (sizes < 1).any():
        raise ValueError(f"region(s) {np.flatnonzero(sizes < 1).tolist()} have no landmarks")
    need = np.maximum(np.minimum(min_points, sizes), 2)  # (K,)
    w = (visible[:, :, None] & onehot[None]).astype(np.float64)  # (T, M, K)
    n, means, covs = _weighted_gaussians(xy, w)
    valid = n >= need[None, :]
    T = xy.shape[0]
    k = np.arange(T)[:, None]
    # Index of the frame each value is taken from: the last valid frame so far, or the first
    # valid frame for a region that starts hidden.
    idx = np.maximum.accumulate(np.where(valid, k, -1), axis=0)
    idx = np.where(idx < 0, valid.argmax(axis=0)[None, :], idx)
    cols = np.arange(n_regions)[None, :]
    since = np.abs(k - idx)
    out_means = means[idx, cols]
    out_covs = covs[idx, cols] + (process_noise_px2 * since)[..., None, None] * np.eye(2)
    never = ~valid.any(axis=0)
    if never.any():
        all_w = (finite[:, :, None] & onehot[None]).astype(np.float64)
        _, est_means, est_covs = _weighted_gaussians(xy, all_w)
        out_means[:, never] = est_means[:, never]
        out_covs[:, never] = est_covs[:, never]
        since[:, never] = -1
        which = [names[r] if names is not None else r for r in np.flatnonzero(never).tolist()]
        counts = "/".join(str(c) for c in sorted(set(need[never].tolist())))
        warnings.warn(
            f"region(s) {which} never have {counts} visible points: their Gaussian is the one "
            "of their points' tracker estimates, unreliable in every frame",
            stacklevel=2,
        )
    return RegionGaussians(
        means=out_means,
        covariances=out_covs,
        n_visible=n.astype(np.intp),
        valid=valid,
        frames_since_valid=since.astype(np.intp),
        min_visible=need.astype(np.intp),
    )


def frame_ranges(flags: NDArray[np.bool_]) -> NDArray[np.intp]:
    """The runs of True in ``flags`` (T,) as inclusive ``[start, end]`` rows, shape (R, 2)."""
    f = np.concatenate([[False], np.asarray(flags, dtype=bool), [False]])
    edges = np.flatnonzero(f[1:] != f[:-1])
    return (edges.reshape(-1, 2) - np.array([0, 1])).astype(np.intp)
