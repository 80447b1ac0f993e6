"""Tissue regions, per-region Gaussians, the PCA reference frame and tool poses relative to it.

Every function is vectorised over frames: inputs carry a leading time axis of length T.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from sklearn.cluster import KMeans

from tt_viz.geometry import angle_from_direction, transform_from_pose, wrap_angle
from tt_viz.io.landmarks import Annotation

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


@dataclass(frozen=True)
class ReferenceFrames:
    """The tissue reference frame T_ref(t) per frame.

    Attributes
    ----------
    origin : shape (T, 2), mean of the region means (pixels).
    angle : shape (T,), angle of the first axis in the image, radians.
    axes : shape (T, 2, 2), columns are the unit axes e1, e2 (right-handed: det = +1).
    spread : shape (T, 2), standard deviation of the region means along e1 and e2 (pixels);
        for a single region, of its landmarks.
    """

    origin: Array
    angle: Array
    axes: Array
    spread: Array

    @property
    def transform(self) -> Array:
        """Tissue frame -> image, shape (T, 3, 3) (SE(2))."""
        return transform_from_pose(self.origin, self.angle)

    @property
    def anisotropy(self) -> Array:
        """Ratio of the minor to the major spread, shape (T,); near 1 the axes are ill-defined."""
        return self.spread[:, 1] / np.maximum(self.spread[:, 0], 1e-12)


def reference_frames(
    region_means: Array, region_covariances: Array | None = None
) -> ReferenceFrames:
    """PCA reference frame of the region means, per frame.

    The centre is the mean of the region means and the first axis the principal direction of
    their scatter (for one region: of its own covariance). Axis order is taken from the first frame
    (largest spread first) and kept through time, as is each axis's sign; at the first frame the
    first axis points towards the later regions (in region order). The second axis is the first
    turned by +90° (right-handed in image coordinates).

    Parameters
    ----------
    region_means : shape (T, K, 2).
    region_covariances : shape (T, K, 2, 2); needed when K == 1.
    """
    mu = np.asarray(region_means, dtype=np.float64)
    if mu.ndim != 3 or mu.shape[-1] != 2:
        raise ValueError(f"Expected region means of shape (T, K, 2), got {mu.shape}")
    T, K, _ = mu.shape
    origin = mu.mean(axis=1)
    if K == 1:
        if region_covariances is None:
            raise ValueError("one region: its covariances are needed for the frame's axes")
        scatter = np.asarray(region_covariances, dtype=np.float64)[:, 0]
    else:
        d = mu - origin[:, None, :]
        scatter = np.einsum("tki,tkj->tij", d, d) / K
    evals, evecs = np.linalg.eigh(scatter)  # ascending
    major, minor = evecs[..., :, 1], evecs[..., :, 0]
    # Order: a frame whose major axis lines up better with the previous frame's minor axis has
    # swapped order; the parity of swaps so far tells which eigenvector continues axis 1.
    swap = np.zeros(T, dtype=bool)
    swap[1:] = np.abs(np.sum(major[1:] * major[:-1], -1)) < np.abs(
        np.sum(major[1:] * minor[:-1], -1)
    )
    flipped = (np.cumsum(swap) % 2).astype(bool)
    e1 = np.where(flipped[:, None], minor, major)
    var1 = np.where(flipped, evals[:, 0], evals[:, 1])
    var2 = np.where(flipped, evals[:, 1], evals[:, 0])
    # Sign: continuous through time, and fixed at the first frame by the region order.
    step = np.ones(T)
    step[1:] = np.sign(np.sum(e1[1:] * e1[:-1], -1))
    step[step == 0] = 1.0
    if K > 1:
        weights = np.arange(K) - (K - 1) / 2.0
        s0 = np.sign(np.sum(weights * ((mu[0] - origin[0]) @ e1[0])))
    else:
        s0 = np.sign(e1[0, 0])
    s0 = 1.0 if s0 == 0 else s0
    e1 = e1 * (s0 * np.cumprod(step))[:, None]
    e2 = np.stack([-e1[:, 1], e1[:, 0]], axis=-1)
    axes = np.stack([e1, e2], axis=-1)
    spread = np.sqrt(np.maximum(np.stack([var1, var2], axis=-1), 0.0))
    return ReferenceFrames(origin=origin, angle=angle_from_direction(e1), axes=axes, spread=spread)


def tool_pose(tip: Array, shaft: Array) -> tuple[Array, Array]:
    """SE(2) tool pose per frame from the tool landmarks.

    Parameters
    ----------
    tip : shape (T, 2), tool-tip positions.
    shaft : shape (T, S, 2), tool-shaft landmark positions.

    Returns
    -------
    xy : shape (T, 2), the tip.
    angle : shape (T,), radians: direction from the shaft centroid to the tip, atan2(dy, dx).
    """
    tip = np.asarray(tip, dtype=np.float64)
    centroid = np.asarray(shaft, dtype=np.float64).mean(axis=1)
    return tip.copy(), angle_from_direction(tip - centroid)


def relative_pose(xy: Array, angle: Array, frames: ReferenceFrames) -> tuple[Array, Array]:
    """Tool pose in the tissue frame: ``p_rel = R^T (xy - origin)``, ``angle_rel`` in (-pi, pi]."""
    d = np.asarray(xy, dtype=np.float64) - frames.origin
    p_rel = np.einsum("tji,tj->ti", frames.axes, d)
    return p_rel, wrap_angle(np.asarray(angle) - frames.angle)


def absolute_pose(p_rel: Array, angle_rel: Array, frames: ReferenceFrames) -> tuple[Array, Array]:
    """Inverse of :func:`relative_pose`: tissue-frame pose back to image pixels and radians."""
    xy = np.einsum("tij,tj->ti", frames.axes, np.asarray(p_rel, dtype=np.float64)) + frames.origin
    return xy, wrap_angle(np.asarray(angle_rel) + frames.angle)
