"""The tissue reference frame: a layout's principal axes carried into each frame (several
regions) or one region's PCA axes, the paper's per-frame PCA frame, how well the layout
conditions the axes, and poses relative to the frame.

Every function is vectorised over frames: inputs carry a leading time axis of length T.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tt_viz.geometry import (
    rotation_matrix,
    transform_from_pose,
    wrap_angle,
)
from tt_viz.tissue.layout import DegenerateLayoutError, RegionLayout, align_to_layout, fit_layout

__all__ = [
    "CONDITIONING_THRESHOLD",
    "TissueFrames",
    "absolute_pose",
    "frame_conditioning_summary",
    "isotropy_message",
    "pca_frames",
    "relative_pose",
    "tissue_frames",
]

Array = NDArray[np.float64]


CONDITIONING_THRESHOLD = 0.2
"""Conditioning below which a frame's PCA axes are not trusted (see :func:`tissue_frames`).

Conditioning is ``(l1 - l2) / (l1 + l2)`` of the scatter's eigenvalues ``l1 >= l2``: 0 for an
isotropic layout (every direction is principal), 1 for collinear region means. 0.2 is a spread
ratio (minor / major) of 0.82. With region means that jitter by ``sigma`` px around spreads of
``s`` px, the principal axis jitters by about ``sigma / s * sqrt(2 / K) / conditioning`` rad:
about 2.5° at 0.2 for 2 px on 100 px with four regions, and without bound towards 0."""


def _nearest_index(available: NDArray[np.bool_]) -> NDArray[np.intp]:
    """For each frame the last frame at or before it where ``available`` (T,) holds, or the
    first such frame for frames before it (``available`` must hold somewhere), shape (T,)."""
    k = np.arange(available.shape[0])
    idx = np.maximum.accumulate(np.where(available, k, -1))
    return np.where(idx < 0, int(np.argmax(available)), idx).astype(np.intp)


def _wrap_quarter(angle: Array) -> Array:
    """Angles wrapped to [-pi/4, pi/4): the difference between two axis crosses."""
    return np.mod(angle + np.pi / 4, np.pi / 2) - np.pi / 4


def _principal(scatter: Array) -> tuple[Array, Array]:
    """Angle of the major axis in (-pi/2, pi/2] and conditioning ``(l1 - l2) / (l1 + l2)`` in
    [0, 1] (0 where the scatter vanishes) of symmetric 2x2 matrices (T, 2, 2), closed form."""
    a, b, d = scatter[:, 0, 0], scatter[:, 0, 1], scatter[:, 1, 1]
    trace, gap = a + d, np.hypot(a - d, 2.0 * b)
    theta = 0.5 * np.arctan2(2.0 * b, a - d)
    theta = np.where(theta <= -np.pi / 2, theta + np.pi, theta)
    tiny = 1e-12 * np.maximum(np.abs(trace).max(initial=0.0), 1e-300)
    cond = np.where(trace > tiny, gap / np.where(trace > tiny, trace, 1.0), 0.0)
    return theta, np.clip(cond, 0.0, 1.0)


@dataclass(frozen=True)
class TissueFrames:
    """The tissue reference frame T_ref(t) per frame (see :func:`tissue_frames`).

    Attributes
    ----------
    origin : shape (T, 2), mean of the (finite) region means, pixels.
    angle : shape (T,), angle of the first axis in the image, radians in (-pi, pi].
    axes : shape (T, 2, 2), columns are the unit axes e1, e2 (right-handed: det = +1).
    spread : shape (T, 2), standard deviation of the region means along e1 and e2, pixels; for a
        single region, of its landmarks. Where a layout's spreads cross, ``spread[:, 1]`` can
        exceed ``spread[:, 0]``.
    conditioning : shape (T,), ``(l1 - l2) / (l1 + l2)`` of the eigenvalues ``l1 >= l2`` of the
        region means' scatter (one region: of its covariance), in [0, 1]: 0 where the layout is
        isotropic and its PCA axes are undefined, 1 for collinear means. None for frames put
        together by hand.
    coherence : shape (T,), how well a similarity maps the layout onto each frame's region means,
        in [0, 1] (1: the frame is a similarity of the layout; see
        :class:`tt_viz.tissue.layout.Alignment`); NaN where it could not be estimated and for one
        region. None for frames put together by hand.
    pca_offset : shape (T,), radians in [-pi/4, pi/4): from the frame's axes to the nearest
        axis of its own per-frame PCA, where the conditioning is at least the threshold (NaN
        elsewhere); 0 where the layout moves rigidly. None for frames put together by hand.
    reference : one region only: the frame index whose PCA axes define the orientation; None
        with several regions (their orientation comes from ``layout``).
    min_conditioning : the conditioning below which the frame did not use a frame's PCA axes.
    layout : with several regions, the layout the axes come from (:mod:`tt_viz.tissue.layout`): the
        session's own (its frames' Procrustes mean) or one shared by sessions whose regions
        correspond; None for one region and for frames put together by hand.
    residual : shape (T,), pixels: RMS distance of each frame's region means from the layout
        mapped onto them (NaN where not fitted); None without a layout.
    """

    origin: Array
    angle: Array
    axes: Array
    spread: Array
    conditioning: Array | None = None
    coherence: Array | None = None
    pca_offset: Array | None = None
    reference: int | None = None
    min_conditioning: float = CONDITIONING_THRESHOLD
    layout: RegionLayout | None = None
    residual: Array | None = None

    @property
    def transform(self) -> Array:
        """Tissue frame -> image, shape (T, 3, 3) (SE(2))."""
        return transform_from_pose(self.origin, self.angle)

    @property
    def anisotropy(self) -> Array:
        """Ratio of the minor to the major principal spread, shape (T,), in [0, 1]; near 1 the
        PCA axes are ill-defined (from ``conditioning``; from ``spread`` when that is None)."""
        if self.conditioning is not None:
            c = self.conditioning
            return np.sqrt((1.0 - c) / (1.0 + c))
        lo, hi = self.spread.min(axis=-1), self.spread.max(axis=-1)
        return lo / np.maximum(hi, 1e-12)

    def subset(self, mask: NDArray[np.bool_] | NDArray[np.intp]) -> TissueFrames:
        """The frames selected by ``mask`` (a boolean mask or indices along T)."""

        def pick(a: Array | None) -> Array | None:
            return None if a is None else a[mask]

        return TissueFrames(
            origin=self.origin[mask],
            angle=self.angle[mask],
            axes=self.axes[mask],
            spread=self.spread[mask],
            conditioning=pick(self.conditioning),
            coherence=pick(self.coherence),
            pca_offset=pick(self.pca_offset),
            reference=self.reference,
            min_conditioning=self.min_conditioning,
            layout=self.layout,
            residual=pick(self.residual),
        )


def tissue_frames(
    region_means: Array,
    region_covariances: Array | None = None,
    *,
    weights: Array | None = None,
    min_conditioning: float = CONDITIONING_THRESHOLD,
    layout_frames: NDArray[np.bool_] | None = None,
    layout: RegionLayout | None = None,
) -> TissueFrames:
    """The tissue reference frame per frame: a layout's principal axes, carried into each frame
    by the similarity that maps the layout onto the frame's region means.

    What the frame is:

    - Origin: the mean of the region means (of the finite ones).
    - Several regions: the axes come from a *layout* of the regions (:mod:`tt_viz.tissue.layout`):
      ``layout`` when given (e.g. one fitted over every training session, whose regions
      correspond by name, so that the frame means one tissue direction in every session), else
      the session's own, the generalised-Procrustes mean of its region means over the frames
      ``layout_frames`` (all by default). The layout's first axis is its principal direction,
      pointing towards the later regions (in region order), the second that turned by +90°
      (right-handed in image coordinates). Each frame's axes are the layout's turned by the
      rotation of the weighted least-squares similarity from the layout onto that frame's
      region means (weights ``weights``: a carried region does not turn the frame). So no single
      frame sets the orientation; where the layout moves rigidly the axes are exactly the
      paper's per-frame PCA axes (order and sign kept); where it deforms, they turn with its
      rotation part only, and a layout whose spreads cross keeps its first axis on the same
      tissue direction (which becomes the minor axis) instead of turning it by 90°.
      ``pca_offset`` says how far each frame is from its own PCA axes, ``residual`` how far
      its means are from the aligned layout.
    - One region: no correspondence, so the PCA axes of its covariance at each frame whose
      conditioning is at least ``min_conditioning``, each matched to those of the previous such
      frame (order and sign, within ±45°), from the first such frame among ``layout_frames``
      (``reference``, its sign towards +x); the other frames carry the orientation of the last
      such frame (before ``reference``: of it).

    With a given ``layout`` the frame at ``t`` depends on frame ``t`` alone (causal); with the
    session's own, also on the frames the layout is fitted on.

    Never NaN: non-finite region means are left out (of the origin, the scatter and the
    alignment); a frame without any finite mean takes the nearest frame's origin; a frame whose
    rotation cannot be estimated (fewer than two finite regions) carries the nearest estimated
    one.

    Parameters
    ----------
    region_means : shape (T, K, 2), pixels.
    region_covariances : shape (T, K, 2, 2), pixels^2; needed when K == 1.
    weights : shape (T, K), >= 0, each region's weight in the alignment (and the own layout's
        fit) at each frame, e.g. :attr:`RegionGaussians.valid`. A frame with fewer than two
        weighted regions falls back to all finite ones. Default: 1 for every finite mean.
    min_conditioning : conditioning (see :attr:`TissueFrames.conditioning`) below which a
        frame's PCA axes are not used (one region) or its PCA offset not reported, in [0, 1).
    layout_frames : shape (T,) bool, the frames the session's own layout is fitted on (one
        region: the frames that may be the reference); default all. The pipeline gives a
        session's training frames, so that no training frame's axes depend on a held-out frame.
    layout : a layout of these K regions (in this order) to align to, instead of the session's
        own.

    Raises
    ------
    ValueError
        For a wrong shape, no finite region mean at all, weights of the wrong shape or negative,
        ``min_conditioning`` outside [0, 1), K == 1 without covariances, a layout of another
        number of regions, or ``layout_frames`` without a frame that can be aligned.
    """
    mu = np.asarray(region_means, dtype=np.float64)
    if mu.ndim != 3 or mu.shape[-1] != 2 or mu.shape[0] == 0 or mu.shape[1] == 0:
        raise ValueError(f"Expected region means of shape (T, K, 2), got {mu.shape}")
    if not 0.0 <= min_conditioning < 1.0:
        raise ValueError(f"min_conditioning must be in [0, 1), got {min_conditioning}")
    T, K, _ = mu.shape
    finite = np.isfinite(mu).all(axis=-1)  # (T, K)
    has_any = finite.any(axis=1)
    if not has_any.any():
        raise ValueError("no finite region mean in any frame")
    mu0 = np.where(finite[..., None], mu, 0.0)
    n_finite = finite.sum(axis=1)
    origin = mu0.sum(axis=1) / np.maximum(n_finite, 1)[:, None]
    origin = origin[_nearest_index(has_any)]
    d = np.where(finite[..., None], mu0 - origin[:, None, :], 0.0)  # (T, K, 2)
    allowed = np.ones(T, bool) if layout_frames is None else np.asarray(layout_frames, bool)
    if allowed.shape != (T,) or not allowed.any():
        raise ValueError(f"Expected layout_frames of shape ({T},) with at least one True")
    if K == 1:
        if region_covariances is None:
            raise ValueError("one region: its covariances are needed for the frame's axes")
        cov = np.asarray(region_covariances, dtype=np.float64)
        if cov.shape != (T, 1, 2, 2):
            raise ValueError(f"Expected covariances of shape ({T}, 1, 2, 2), got {cov.shape}")
        ok = np.isfinite(cov[:, 0]).all(axis=(-2, -1))
        scatter = np.where(ok[:, None, None], cov[:, 0], 0.0)
    else:
        scatter = np.einsum("tki,tkj->tij", d, d) / np.maximum(n_finite, 1)[:, None, None]
    theta_pca, conditioning = _principal(scatter)
    good = conditioning >= min_conditioning
    reference, residual, coherence = None, None, np.full(T, np.nan)
    if K == 1:
        layout = None
        angle, reference = _one_region_angle(theta_pca, conditioning, good, allowed)
    else:
        if layout is None:
            w = None if weights is None else np.asarray(weights, dtype=np.float64)[allowed]
            try:
                layout = fit_layout([mu[allowed]], None if w is None else [w])
            except DegenerateLayoutError:  # every mean at one point: nothing turns the frame
                layout = None
        elif layout.n_regions != K:
            raise ValueError(f"a layout of {layout.n_regions} regions for {K} regions")
        if layout is None:
            angle = np.zeros(T)
        else:
            aligned = align_to_layout(mu, layout, weights)
            angle = layout.angle + aligned.rotation
            residual, coherence = aligned.residual_px, aligned.coherence
    angle = wrap_angle(angle)
    pca_offset = np.where(good, _wrap_quarter(theta_pca - angle), np.nan)
    axes = rotation_matrix(angle)
    spread = np.sqrt(np.maximum(np.einsum("tia,tij,tja->ta", axes, scatter, axes), 0.0))
    return TissueFrames(
        origin=origin,
        angle=angle,
        axes=axes,
        spread=spread,
        conditioning=conditioning,
        coherence=coherence,
        pca_offset=pca_offset,
        reference=reference,
        min_conditioning=float(min_conditioning),
        layout=layout,
        residual=residual,
    )


def _one_region_angle(
    theta_pca: Array, conditioning: Array, good: NDArray[np.bool_], allowed: NDArray[np.bool_]
) -> tuple[Array, int]:
    """One region's frame angle (T,) and reference frame: the PCA axes of its covariance where
    well conditioned, matched frame to frame, carried elsewhere (see :func:`tissue_frames`)."""
    # The first well-conditioned allowed frame, else the first of the best allowed (ties within
    # rounding).
    best = good & allowed
    if not best.any():
        c = np.where(allowed, conditioning, -np.inf)
        best = allowed & (c >= c.max() - 1e-9)
    r = int(np.argmax(best))
    theta_ref = theta_pca[r] + (np.pi if np.cos(theta_pca[r]) < 0 else 0.0)
    used = good.copy()
    used[r] = True
    steps = _wrap_quarter(np.diff(theta_pca[used]))
    theta_good = theta_ref + np.concatenate([[0.0], np.cumsum(steps)])
    pos = np.cumsum(used) - 1  # index among the used frames of the last one at or before t
    # Frames before r carry r's orientation.
    angle = theta_good[np.maximum(pos, 0)]
    return angle, r


def pca_frames(region_means: Array) -> TissueFrames:
    """The paper's per-frame PCA frame of region means (T, K >= 2, 2), pixels.

    Origin: the mean of the region means; first axis: their principal direction, pointing
    towards the later regions at frame 0 and, after that, within 90° of the previous frame's;
    spreads: the standard deviations of the means along the axes (those :func:`tissue_scale
    <tt_viz.learn.task_frames.tissue_scale>` scales by).
    """
    mu = np.asarray(region_means, dtype=np.float64)
    if mu.ndim != 3 or mu.shape[1] < 2 or not np.isfinite(mu).all():
        raise ValueError(f"Expected finite region means of shape (T, K >= 2, 2), got {mu.shape}")
    origin = mu.mean(axis=1)
    d = mu - origin[:, None]
    scatter = np.einsum("tki,tkj->tij", d, d) / mu.shape[1]
    evals, evecs = np.linalg.eigh(scatter)
    e1 = evecs[..., 1].copy()  # (T, 2), the major axis
    K = mu.shape[1]
    if np.sum((np.arange(K) - (K - 1) / 2) * (d[0] @ e1[0])) < 0:
        e1[0] = -e1[0]
    # sign continuity: a cumulative product of each step's sign
    flips = np.concatenate([[1.0], np.sign(np.sum(e1[1:] * e1[:-1], axis=1))])
    flips[flips == 0] = 1.0
    e1 *= np.cumprod(flips)[:, None]
    angle = np.arctan2(e1[:, 1], e1[:, 0])
    axes = rotation_matrix(angle)
    spread = np.sqrt(np.maximum(evals[:, ::-1], 0.0))
    return TissueFrames(origin=origin, angle=angle, axes=axes, spread=spread)


def relative_pose(
    xy: Array, angle: Array, frames: TissueFrames, scale: Array | None = None
) -> tuple[Array, Array]:
    """A pose in the tissue frame: ``p_rel = R^T (xy - origin) / scale``, ``angle_rel`` in
    (-pi, pi].

    ``scale`` (T,) is the frame's scale per frame (a scaled tissue frame's, e.g.
    :func:`tt_viz.learn.task_frames.tissue_scale`; what :meth:`ToolTissueModel.tissue_pose
    <tt_viz.learn.estimator.ToolTissueModel.tissue_pose>` uses with the model's ``scale``);
    None: 1, positions in pixels."""
    d = np.asarray(xy, dtype=np.float64) - frames.origin
    p_rel = np.einsum("tji,tj->ti", frames.axes, d)
    if scale is not None:
        p_rel = p_rel / np.asarray(scale, dtype=np.float64)[:, None]
    return p_rel, wrap_angle(np.asarray(angle) - frames.angle)


def absolute_pose(
    p_rel: Array, angle_rel: Array, frames: TissueFrames, scale: Array | None = None
) -> tuple[Array, Array]:
    """Inverse of :func:`relative_pose`: a tissue-frame pose (with the frame's ``scale``, None:
    1) back to image pixels and radians."""
    p = np.asarray(p_rel, dtype=np.float64)
    if scale is not None:
        p = p * np.asarray(scale, dtype=np.float64)[:, None]
    xy = np.einsum("tij,tj->ti", frames.axes, p) + frames.origin
    return xy, wrap_angle(np.asarray(angle_rel) + frames.angle)


def frame_conditioning_summary(frames: TissueFrames) -> dict[str, object]:
    """How well the region layout defines the frame's axes over a session (metrics
    ``frame_conditioning``).

    Keys: ``threshold`` (the frames' ``min_conditioning``); ``min``, ``median``, ``max`` of the
    per-frame conditioning ``(l1 - l2) / (l1 + l2)`` (0 isotropic, 1 collinear; see
    :attr:`tt_viz.tissue.frames.TissueFrames.conditioning`); ``fraction_below`` the threshold;
    ``reference_frame`` (one region: the frame whose PCA axes define the orientation; else
    None); ``layout_conditioning`` (the layout's, whose principal axes the frame carries; None
    for one region), ``layout_sessions`` (how many sessions the layout was fitted on: 1 for the
    session's own) and ``residual_median_px`` / ``residual_max_px`` (each frame's distance from
    the aligned layout); ``coherence_min`` (the worst similarity fit of a frame's layout, None
    for one region); ``pca_offset_max_deg`` (the largest angle between the frame and its own PCA
    axes where those are well conditioned, None where none is); ``too_isotropic``: True when the
    axes are a convention rather than a property of the tissue — the layout's conditioning (one
    region: the median frame's) is below the threshold.
    """
    c, threshold = frames.conditioning, frames.min_conditioning
    if c is None:
        raise ValueError("frames without a conditioning (put together by hand)")
    coherence = frames.coherence if frames.coherence is not None else np.full(c.shape, np.nan)
    offset = frames.pca_offset if frames.pca_offset is not None else np.full(c.shape, np.nan)
    residual = frames.residual if frames.residual is not None else np.full(c.shape, np.nan)
    median = float(np.median(c))
    layout = frames.layout
    anchor = median if layout is None else layout.conditioning
    return {
        "threshold": float(threshold),
        "min": float(c.min()),
        "median": median,
        "max": float(c.max()),
        "fraction_below": float((c < threshold).mean()),
        "reference_frame": frames.reference,
        "layout_conditioning": None if layout is None else float(layout.conditioning),
        "layout_sessions": None if layout is None else int(layout.n_sessions),
        "residual_median_px": _nan_stat(np.nanmedian, residual),
        "residual_max_px": _nan_stat(np.nanmax, residual),
        "coherence_min": _nan_stat(np.nanmin, coherence),
        "pca_offset_max_deg": (
            float(np.degrees(np.nanmax(np.abs(offset)))) if np.isfinite(offset).any() else None
        ),
        "too_isotropic": anchor < threshold,
    }


def _nan_stat(fn, values: Array) -> float | None:
    return float(fn(values)) if np.isfinite(values).any() else None


def isotropy_message(session: str | None, frames: TissueFrames) -> str:
    """The warning for a session whose layout is too isotropic for principal axes."""
    c, threshold = np.asarray(frames.conditioning), frames.min_conditioning
    who = f"session {session!r}" if session else "the session"
    if frames.layout is not None:
        return (
            f"{who}: the region layout is too isotropic for principal axes (its conditioning "
            f"{frames.layout.conditioning:.2f} < {threshold}): the tissue frame's orientation is "
            "a convention, and another session's may point in another tissue direction unless "
            "their regions correspond by name (expert clusters: then every session is aligned "
            "to one layout)"
        )
    if c.max() < threshold:
        anchor = (
            f"no frame reaches it (best {c.max():.2f}), so the frame's orientation relative to "
            "the tissue is arbitrary"
        )
    else:
        anchor = (
            f"the frame's orientation comes from frame {frames.reference}'s PCA axes, carried "
            "from frame to frame, and another session's may come from a different direction"
        )
    return (
        f"{who}: the region is too isotropic for a PCA frame in {(c < threshold).mean():.0%}"
        f" of frames (conditioning median {np.median(c):.2f} < {threshold}); {anchor}"
    )
