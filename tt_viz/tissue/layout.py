"""The tissue regions' canonical layout, and each frame's alignment to it.

The tissue frame's axes are the principal axes of a *layout*: one arrangement of the region means,
fitted by generalised Procrustes analysis over many frames (of one session, or of every training
session when their regions correspond by name), so that no single frame's deformation sets the
orientation. Each frame's axes are then the layout's axes carried by the similarity that maps the
layout onto that frame's region means (a weighted least-squares fit, closed form in complex
numbers). Where the layout moves rigidly the axes are the frame's own PCA axes; where it deforms,
they turn with its rotation part only; and two sessions aligned to the same layout share one
tissue direction.

Positions are complex numbers ``x + iy`` inside (pixels, image axes: y down); a similarity is
``z = a m + b`` with ``a = s e^{i phi}``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
CArray = NDArray[np.complex128]

__all__ = [
    "Alignment",
    "DegenerateLayoutError",
    "RegionLayout",
    "align_to_layout",
    "fit_layout",
    "mapped_layout",
    "region_weights",
]


class DegenerateLayoutError(ValueError):
    """No frame has two distinct finite region means: the regions span no direction."""


@dataclass(frozen=True)
class RegionLayout:
    """A canonical arrangement of the tissue regions (the template frames are aligned to).

    Attributes
    ----------
    names : region names, in the order of ``points`` (None where not known).
    points : shape (K, 2), the regions' positions, pixels, centred on their mean, at the mean
        size of the frames it was fitted on (its rotation is arbitrary: only the axes below,
        in the same coordinates, carry meaning).
    angle : direction of the layout's first axis in the coordinates of ``points``, radians: its
        principal axis, pointing towards the later regions (region order).
    conditioning : ``(l1 - l2) / (l1 + l2)`` of the layout's scatter, in [0, 1] (0: isotropic,
        the principal axis is a convention only; 1: collinear).
    n_frames : frames it was fitted on.
    n_sessions : sessions it was fitted on.
    residual_px : median over those frames of the RMS distance between a frame's region means
        and the layout mapped onto them by the frame's similarity (pixels).
    """

    names: tuple[str, ...] | None
    points: Array
    angle: float
    conditioning: float
    n_frames: int
    n_sessions: int
    residual_px: float

    @property
    def n_regions(self) -> int:
        return int(self.points.shape[0])

    @property
    def axes(self) -> Array:
        """Columns e1, e2 of the layout's frame in the coordinates of ``points``, shape (2, 2)."""
        c, s = np.cos(self.angle), np.sin(self.angle)
        return np.array([[c, -s], [s, c]])

    @property
    def local_points(self) -> Array:
        """The regions in the layout's own frame (coordinates along e1, e2), shape (K, 2),
        pixels: what the tissue frame shows of the layout."""
        return self.points @ self.axes


@dataclass(frozen=True)
class Alignment:
    """The similarity from a layout onto each frame's region means: ``z = a m + b``.

    Attributes
    ----------
    rotation : shape (T,), ``arg a``, radians: the layout's rotation into the frame.
    scale : shape (T,), ``|a|``, unitless (frame size over layout size).
    translation : shape (T, 2), ``b``, pixels: where the layout's centre lands.
    residual_px : shape (T,), RMS distance of the weighted region means from the mapped layout,
        pixels.
    coherence : shape (T,), in [0, 1]: ``|<m, z>| / (|m| |z|)`` of the centred, weighted
        layouts (1: the frame is a similarity of the layout).
    fitted : shape (T,), False where the frame had fewer than two finite region means (its
        rotation and scale are carried from the nearest fitted frame, residual NaN).
    """

    rotation: Array
    scale: Array
    translation: Array
    residual_px: Array
    coherence: Array
    fitted: NDArray[np.bool_]


def region_weights(region_means: Array, weights: Array | None = None) -> Array:
    """Per frame and region the weight of a region mean in a fit, shape (T, K).

    ``weights`` (T, K) >= 0 (e.g. :attr:`tt_viz.tissue.regions.RegionGaussians.valid`, so that a
    carried region does not turn the frame), default 1; 0 where a mean is not finite. A frame
    with fewer than two weighted regions falls back to weight 1 on each finite mean.

    Raises
    ------
    ValueError
        For weights of the wrong shape, negative or not finite.
    """
    mu = np.asarray(region_means, dtype=np.float64)
    finite = np.isfinite(mu).all(axis=-1)
    if weights is None:
        w = finite.astype(np.float64)
    else:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != finite.shape:
            raise ValueError(f"Expected weights of shape {finite.shape}, got {w.shape}")
        if not (np.isfinite(w).all() and (w >= 0).all()):
            raise ValueError("weights must be finite and >= 0")
        w = np.where(finite, w, 0.0)
    few = (w > 0).sum(axis=-1) < 2
    return np.where(few[..., None], finite.astype(np.float64), w)


def _complex(region_means: Array) -> CArray:
    mu = np.asarray(region_means, dtype=np.float64)
    mu = np.where(np.isfinite(mu).all(axis=-1, keepdims=True), mu, 0.0)
    return mu[..., 0] + 1j * mu[..., 1]


def _similarity(m: CArray, z: CArray, w: Array) -> tuple[CArray, CArray, Array]:
    """Weighted least-squares similarity ``z ~ a m + b`` per frame: ``m`` (K,) or (F, K),
    ``z`` and ``w`` (F, K); returns ``a``, ``b`` (F,) and the frames' weight sums (F,)."""
    total = w.sum(axis=-1)
    safe = np.where(total > 0, total, 1.0)
    m = np.broadcast_to(m, z.shape)
    m_bar = (w * m).sum(axis=-1) / safe
    z_bar = (w * z).sum(axis=-1) / safe
    dm, dz = m - m_bar[:, None], z - z_bar[:, None]
    denom = (w * np.abs(dm) ** 2).sum(axis=-1)
    a = (w * np.conj(dm) * dz).sum(axis=-1) / np.where(denom > 0, denom, 1.0)
    return a, z_bar - a * m_bar, total


def _principal_angle(points: CArray) -> tuple[float, float]:
    """Principal-axis angle (signed towards the later regions) and conditioning of centred
    points (K,)."""
    x, y = points.real, points.imag
    a, b, d = np.mean(x * x), np.mean(x * y), np.mean(y * y)
    theta = 0.5 * np.arctan2(2.0 * b, a - d)
    trace = a + d
    cond = float(np.hypot(a - d, 2.0 * b) / trace) if trace > 0 else 0.0
    K = points.shape[0]
    along = x * np.cos(theta) + y * np.sin(theta)
    if np.sum((np.arange(K) - (K - 1) / 2.0) * along) < 0:
        theta += np.pi
    return float(np.angle(np.exp(1j * theta))), float(np.clip(cond, 0.0, 1.0))


def fit_layout(
    region_means: Sequence[Array],
    weights: Sequence[Array | None] | None = None,
    *,
    names: Sequence[str] | None = None,
    max_iter: int = 100,
    tol: float = 1e-10,
) -> RegionLayout:
    """The canonical layout of the regions over the frames of one or more sessions
    (generalised Procrustes analysis).

    Each frame's region means are mapped onto the current layout by their weighted
    least-squares similarity (so zoom, rotation and translation are taken out, and every frame
    counts the same whatever its size); the layout becomes the weighted mean of the mapped
    frames, centred and scaled to unit RMS size, until it no longer changes. Its axes are its
    principal axes, the first pointing towards the later regions.

    Parameters
    ----------
    region_means : per session, shape (T_i, K, 2), pixels (NaN: not known at that frame).
    weights : per session, shape (T_i, K), or None (see :func:`region_weights`).
    names : the regions' names (they must mean the same regions in every session).
    max_iter, tol : the iteration's bound and its tolerance on the layout's change (unit size).

    Raises
    ------
    ValueError
        With no session, sessions that disagree on K, fewer than two regions, or weights of the
        wrong shape; :class:`DegenerateLayoutError` where no frame has two distinct finite
        region means.
    """
    if len(region_means) == 0:
        raise ValueError("fit_layout needs at least one session's region means")
    means = [np.asarray(m, dtype=np.float64) for m in region_means]
    Ks = {m.shape[1] if m.ndim == 3 else -1 for m in means}
    if len(Ks) != 1 or -1 in Ks or any(m.shape[-1] != 2 for m in means):
        raise ValueError("region means must all have the shape (T, K, 2) with one K")
    (K,) = Ks
    if K < 2:
        raise ValueError("a layout needs at least two regions")
    if names is not None and len(names) != K:
        raise ValueError(f"{len(names)} region names for {K} regions")
    ws = [None] * len(means) if weights is None else list(weights)
    if len(ws) != len(means):
        raise ValueError("one weights array (or None) per session")
    z = np.concatenate([_complex(m) for m in means])  # (F, K)
    w = np.concatenate([region_weights(m, wi) for m, wi in zip(means, ws, strict=True)])
    # Frames whose weighted means do not span two distinct points cannot be aligned.
    total = np.maximum(w.sum(axis=1), 1e-300)
    centred = z - ((w * z).sum(axis=1) / total)[:, None]
    size = np.sqrt((w * np.abs(centred) ** 2).sum(axis=1) / total)
    ok = ((w > 0).sum(axis=1) >= 2) & (size > 1e-9 * max(float(size.max(initial=0.0)), 1e-300))
    if not ok.any():
        raise DegenerateLayoutError(
            "no frame has two distinct finite region means to fit a layout to"
        )
    z, w, size = z[ok], w[ok], size[ok]
    # Start from the frame that sees the most regions (the first of them).
    first = int(np.argmax((w > 0).sum(axis=1)))
    m = _normalised(centred[ok][first])
    for _ in range(max_iter):
        a, b, _ = _similarity(m, z, w)
        good = np.abs(a) > 1e-12
        aligned = (z - b[:, None]) / np.where(good, a, 1.0)[:, None]
        wk = w * good[:, None]
        counts = wk.sum(axis=0)
        new = np.where(counts > 0, (wk * aligned).sum(axis=0) / np.maximum(counts, 1e-300), m)
        new = _normalised(new)
        # Keep the gauge: the new layout turned onto the old (its rotation is arbitrary).
        h = np.sum(np.conj(new) * m)
        if abs(h) > 0:
            new = new * (h / abs(h))
        change = float(np.sqrt(np.mean(np.abs(new - m) ** 2)))
        m = new
        if change < tol:
            break
    a, b, _ = _similarity(m, z, w)
    residual = _residuals(m, z, w, a, b)
    angle, cond = _principal_angle(m)
    points = m * float(np.mean(np.abs(a)))
    return RegionLayout(
        names=None if names is None else tuple(str(n) for n in names),
        points=np.column_stack([points.real, points.imag]),
        angle=angle,
        conditioning=cond,
        n_frames=int(ok.sum()),
        n_sessions=len(means),
        residual_px=float(np.median(residual)),
    )


def _normalised(m: CArray) -> CArray:
    """Centred on the regions' mean, unit RMS size."""
    m = m - m.mean()
    rms = float(np.sqrt(np.mean(np.abs(m) ** 2)))
    return m / rms if rms > 0 else m


def _residuals(m: CArray, z: CArray, w: Array, a: CArray, b: CArray) -> Array:
    """RMS weighted distance of ``z`` (F, K) from ``a m + b``, shape (F,), pixels."""
    err = np.abs(z - (a[:, None] * m[None, :] + b[:, None])) ** 2
    return np.sqrt((w * err).sum(axis=1) / np.maximum(w.sum(axis=1), 1e-300))


def align_to_layout(
    region_means: Array, layout: RegionLayout, weights: Array | None = None
) -> Alignment:
    """The similarity mapping ``layout`` onto each frame's region means.

    Parameters
    ----------
    region_means : shape (T, K, 2), pixels, K the layout's regions in its order (NaN: unknown).
    layout : the layout (:func:`fit_layout`).
    weights : shape (T, K) >= 0 or None (see :func:`region_weights`).

    Returns
    -------
    Alignment: per frame the rotation and scale of the layout into the frame, the residual and
    the coherence; a frame with fewer than two finite (distinct) means carries the nearest
    fitted frame's rotation and scale (rotation 0, scale 1 where no frame is fitted).

    Raises
    ------
    ValueError
        For a shape that does not match the layout.
    """
    mu = np.asarray(region_means, dtype=np.float64)
    if mu.ndim != 3 or mu.shape[1:] != (layout.n_regions, 2):
        raise ValueError(
            f"Expected region means of shape (T, {layout.n_regions}, 2), got {mu.shape}"
        )
    z = _complex(mu)
    w = region_weights(mu, weights)
    m = layout.points[:, 0] + 1j * layout.points[:, 1]
    a, b, total = _similarity(m, z, w)
    fitted = ((w > 0).sum(axis=1) >= 2) & (np.abs(a) > 0)
    if fitted.any():
        idx = _nearest(fitted)
        a = a[idx]
        b = np.where(fitted, b, b[idx])
    else:
        a = np.ones_like(a)
    residual = np.where(fitted, _residuals(m, z, w, a, b), np.nan)
    safe = np.maximum(total, 1e-300)
    dz = z - ((w * z).sum(axis=1) / safe)[:, None]
    dm = m[None, :] - ((w * m).sum(axis=1) / safe)[:, None]
    h = np.abs((w * np.conj(dm) * dz).sum(axis=1))
    norm = np.sqrt((w * np.abs(dm) ** 2).sum(axis=1) * (w * np.abs(dz) ** 2).sum(axis=1))
    coherence = np.where(fitted & (norm > 0), h / np.where(norm > 0, norm, 1.0), np.nan)
    return Alignment(
        rotation=np.angle(a),
        scale=np.abs(a),
        translation=np.column_stack([b.real, b.imag]),
        residual_px=residual,
        coherence=np.clip(coherence, 0.0, 1.0),
        fitted=fitted,
    )


def mapped_layout(layout: RegionLayout, alignment: Alignment) -> Array:
    """The layout's points mapped into each frame by its alignment, shape (T, K, 2), pixels
    (what a frame's region means would be if the tissue moved by a similarity)."""
    a = alignment.scale * np.exp(1j * alignment.rotation)
    b = alignment.translation[:, 0] + 1j * alignment.translation[:, 1]
    m = layout.points[:, 0] + 1j * layout.points[:, 1]
    z = a[:, None] * m[None, :] + b[:, None]
    return np.stack([z.real, z.imag], axis=-1)


def _nearest(available: NDArray[np.bool_]) -> NDArray[np.intp]:
    """For each frame the last frame at or before it where ``available`` (T,) holds, or the
    first such frame for frames before it."""
    k = np.arange(available.shape[0])
    idx = np.maximum.accumulate(np.where(available, k, -1))
    return np.where(idx < 0, int(np.argmax(available)), idx).astype(np.intp)
