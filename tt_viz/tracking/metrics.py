"""Point-tracking metrics against labels (STIR's ``delta_avg``, TAP-Vid's average Jaccard).

All functions are pure numpy over whole arrays; coordinates are pixels (x right, y down).

Scored pairs
------------
The labels cover some frames ``frames`` (F,) of the tracker's T frames. A *pair* is one
(label frame, point). Pairs visible in the labels give the end-point errors; pairs the labels
mark occluded count only for the visibility scores. ``exclude_frame`` drops pairs on the query
frame, where a tracker's error is zero by construction.

Two label kinds
---------------
- *paired* (TAP-Vid): label column ``n`` is track point ``n`` on every frame; the error of a pair
  is ``|xy[frames[f], n] - label_xy[f, n]|``.
- *nearest* (STIR): the label points of a frame are an unordered set (STIR segments its start and
  end tattoos independently, so their counts and order differ); the error of a pair is the
  distance from the track point to the *nearest* label point of that frame, as STIRMetrics
  computes it. Every pair on a frame with a label point counts as visible; there are no
  occlusion labels.

Metrics
-------
- ``median_px``, ``p95_px``, ``mean_px``: of the end-point errors of label-visible pairs.
- ``within[d]``: share of those errors ``<= d`` (STIRMetrics compares with ``<=``);
  ``delta_avg``: their mean over the thresholds (STIR's 2D score with the default 4, 8, 16, 32,
  64 px; TAP-Vid's ``<delta^x_avg>`` uses 1, 2, 4, 8, 16 px at 256 x 256 and a strict ``<``).
- ``visible_recall``: share of label-visible pairs the tracker marks visible;
  ``occlusion_recall``: share of label-occluded pairs it marks not visible;
  ``occlusion_accuracy``: share of all pairs where the two agree (TAP-Vid's OA).
- ``average_jaccard`` (TAP-Vid's AJ, as in its ``compute_tapvid_metrics``): for each threshold
  ``d``, a pair is a true positive when the labels show it, the tracker marks it visible and its
  error is ``< d``; a false positive when the tracker marks it visible but the labels hide it or
  its error is ``>= d``; Jaccard = TP / (label-visible pairs + FP); then the mean over the
  thresholds. Over one sequence (TAP-Vid averages these per video over its videos).

Matching
--------
:func:`match_points` finds which track point each label point is: by order, or nearest on the
label point's first visible label frame (one to one, within a tolerance).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linear_sum_assignment

__all__ = [
    "THRESHOLDS_PX",
    "TrackingScores",
    "match_points",
    "score_tracks",
]

THRESHOLDS_PX: tuple[float, ...] = (4.0, 8.0, 16.0, 32.0, 64.0)
MATCH = ("order", "nearest")


@dataclass(frozen=True)
class TrackingScores:
    """Scores of one tracker on one labelled sequence.

    Attributes
    ----------
    n_points : int
        Points scored (track columns).
    n_frames : int
        Label frames with at least one scored pair.
    n_pairs : int
        Label-visible (frame, point) pairs: the errors are taken over these.
    median_px, p95_px, mean_px : float
        End-point error statistics in pixels (nan when no pair is label-visible).
    delta_avg : float
        Mean of ``within`` over the thresholds, in [0, 1] (nan when no pair is label-visible).
    within : dict of float to float
        Threshold (px) -> share of label-visible pairs with error ``<=`` the threshold.
    visible_recall : float
        Share of label-visible pairs the tracker marks visible (nan if none).
    occlusion_recall : float
        Share of label-occluded pairs the tracker marks not visible (nan if none).
    occlusion_accuracy : float
        Share of all scored pairs whose visibility the tracker gets right (nan if none).
    average_jaccard : float
        TAP-Vid's average Jaccard over the thresholds (see the module docstring).
    """

    n_points: int
    n_frames: int
    n_pairs: int
    median_px: float
    p95_px: float
    mean_px: float
    delta_avg: float
    within: dict[float, float]
    visible_recall: float
    occlusion_recall: float
    occlusion_accuracy: float
    average_jaccard: float

    def as_dict(self) -> dict[str, object]:
        """JSON-ready: plain floats, threshold keys as strings (``"4"``), nan as None."""

        def num(v: float) -> float | None:
            return None if not math.isfinite(v) else float(v)

        return {
            "n_points": int(self.n_points),
            "n_frames": int(self.n_frames),
            "n_pairs": int(self.n_pairs),
            "median_px": num(self.median_px),
            "p95_px": num(self.p95_px),
            "mean_px": num(self.mean_px),
            "delta_avg": num(self.delta_avg),
            "within": {f"{d:g}": num(v) for d, v in self.within.items()},
            "visible_recall": num(self.visible_recall),
            "occlusion_recall": num(self.occlusion_recall),
            "occlusion_accuracy": num(self.occlusion_accuracy),
            "average_jaccard": num(self.average_jaccard),
        }


def _share(mask: NDArray[np.bool_], among: NDArray[np.bool_]) -> float:
    n = int(among.sum())
    return float(mask[among].sum() / n) if n else math.nan


def _bool_array(a: ArrayLike, name: str, shape: tuple[int, ...]) -> NDArray[np.bool_]:
    arr = np.asarray(a)
    if arr.shape != shape:
        raise ValueError(f"Expected '{name}' of shape {shape}, got {arr.shape}")
    if arr.dtype != np.bool_:
        if not np.issubdtype(arr.dtype, np.number) or not np.isin(arr, (0, 1)).all():
            raise ValueError(f"Expected '{name}' to be boolean (or 0/1), got dtype {arr.dtype}")
        arr = arr.astype(bool)
    return arr


def _xy_array(a: ArrayLike, name: str, layout: str) -> NDArray[np.float64]:
    arr = np.asarray(a)
    if arr.dtype == object or not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"Expected '{name}' to be numeric, got dtype {arr.dtype}")
    if arr.ndim != 3 or arr.shape[-1] != 2:
        raise ValueError(f"Expected '{name}' of shape {layout}, got {arr.shape}")
    return arr.astype(np.float64)


def _frames(frames: ArrayLike | None, n_label: int, n_track: int) -> NDArray[np.intp]:
    if frames is None:
        if n_label != n_track:
            raise ValueError(
                f"Expected labels for all {n_track} track frames when frames is None, "
                f"got {n_label}; pass frames="
            )
        return np.arange(n_track, dtype=np.intp)
    f = np.asarray(frames)
    if f.shape != (n_label,):
        raise ValueError(f"Expected 'frames' of shape ({n_label},), got {f.shape}")
    if f.size and not (np.issubdtype(f.dtype, np.integer) or np.all(f == np.round(f))):
        raise ValueError("Expected integer 'frames'")
    f = f.astype(np.intp)
    if f.size and (f.min() < 0 or f.max() >= n_track):
        raise ValueError(f"Expected 'frames' in [0, {n_track}), got {f.min()}..{f.max()}")
    if np.unique(f).size != f.size:
        raise ValueError("Expected distinct 'frames'")
    return f


def _thresholds(thresholds: Sequence[float]) -> NDArray[np.float64]:
    th = np.asarray(thresholds, dtype=np.float64).reshape(-1)
    if th.size == 0 or not (np.isfinite(th).all() and (th > 0).all()):
        raise ValueError(f"Expected positive finite thresholds, got {list(thresholds)}")
    return th


def score_tracks(
    xy: ArrayLike,
    visible: ArrayLike,
    label_xy: ArrayLike,
    label_visible: ArrayLike,
    *,
    frames: ArrayLike | None = None,
    thresholds: Sequence[float] = THRESHOLDS_PX,
    exclude_frame: int | ArrayLike | None = None,
    nearest: bool = False,
) -> TrackingScores:
    """Score tracks against labels.

    Parameters
    ----------
    xy : array, shape (T, N, 2)
        The tracker's positions, pixels.
    visible : array of bool, shape (T, N)
        The tracker's visibility.
    label_xy : array, shape (F, N, 2), or (F, M, 2) with ``nearest``
        Labelled positions, pixels; only entries visible in ``label_visible`` are read (others
        may be NaN).
    label_visible : array of bool, shape (F, N), or (F, M) with ``nearest``
        Whether each label point is seen (paired), or present (``nearest``).
    frames : array of int, shape (F,), optional
        The track frames the label rows belong to (default: all T frames, then F == T).
    thresholds : distances in pixels for ``within``, ``delta_avg`` and the Jaccard.
    exclude_frame : int, or array of int, shape (N,), optional
        A track frame left out of the scores (the query frame, where the error is 0 by
        construction), or one per point (TAP-Vid's protocol: each point's query frame); a
        negative entry excludes nothing for that point.
    nearest : bool
        Label points of a frame are an unordered set: a pair's error is the distance to the
        nearest present label point of its frame (STIR's rule; see the module docstring).

    Returns
    -------
    TrackingScores

    Raises
    ------
    ValueError
        On shapes that do not agree, non-boolean visibility, label frames outside the tracks,
        non-finite positions where they are read, or bad thresholds.
    """
    p = _xy_array(xy, "xy", "(T, N, 2)")
    t_count, n = p.shape[:2]
    pv = _bool_array(visible, "visible", (t_count, n))
    lab = _xy_array(label_xy, "label_xy", "(F, N, 2)")
    f_count, m = lab.shape[:2]
    if not nearest and m != n:
        raise ValueError(
            f"Expected 'label_xy' with {n} points to match 'xy' (F, N, 2), got {lab.shape}"
        )
    lv = _bool_array(label_visible, "label_visible", (f_count, m))
    fr = _frames(frames, f_count, t_count)
    th = _thresholds(thresholds)
    if not np.isfinite(lab[lv]).all():
        raise ValueError("Expected finite 'label_xy' wherever 'label_visible' is True")

    # Pairs (label row, point) that are scored at all.
    if exclude_frame is None:
        scored = np.ones((f_count, n), bool)
    else:
        ex = np.asarray(exclude_frame)
        if ex.ndim == 0:
            ex = np.full(n, int(ex), dtype=np.intp)
        elif ex.shape != (n,):
            raise ValueError(f"Expected 'exclude_frame' an int or of shape ({n},), got {ex.shape}")
        scored = fr[:, None] != ex.astype(np.intp)[None, :]

    pf = p[fr]  # (F, N, 2)
    pvf = pv[fr]  # (F, N)
    read = scored if nearest else scored & lv
    if not np.isfinite(pf[read]).all():
        raise ValueError("Expected finite 'xy' on the scored label frames")

    if nearest:
        d = np.linalg.norm(pf[:, :, None, :] - np.where(lv[..., None], lab, 0.0)[:, None], axis=-1)
        d = np.where(lv[:, None, :], d, np.inf)  # (F, N, M)
        err = d.min(axis=-1) if m else np.full((f_count, n), np.inf)
        gt_vis = lv.any(axis=1)[:, None] & scored
        gt_occ = np.zeros_like(gt_vis)
    else:
        err = np.linalg.norm(pf - np.where(lv[..., None], lab, 0.0), axis=-1)
        gt_vis = lv & scored
        gt_occ = ~lv & scored
    evaluated = gt_vis | gt_occ
    e = err[gt_vis]

    if e.size:
        median, p95, mean = (float(v) for v in (np.median(e), np.percentile(e, 95), e.mean()))
        shares = (e[None, :] <= th[:, None]).mean(axis=1)
        delta = float(shares.mean())
    else:
        median = p95 = mean = delta = math.nan
        shares = np.full(th.shape, math.nan)

    # TAP-Vid's Jaccard per threshold, over the evaluated pairs (strict < as TAP-Vid).
    close = err[None] < th[:, None, None]  # (D, F, N)
    pred = pvf & evaluated
    tp = (close & gt_vis & pred).sum(axis=(1, 2))
    fp = ((~close | gt_occ) & pred).sum(axis=(1, 2))
    denom = int(gt_vis.sum()) + fp
    with np.errstate(invalid="ignore", divide="ignore"):
        jac = np.where(denom > 0, tp / np.maximum(denom, 1), math.nan)
    aj = float(jac.mean()) if np.isfinite(jac).all() else math.nan

    return TrackingScores(
        n_points=int(n),
        n_frames=int(evaluated.any(axis=1).sum()),
        n_pairs=int(gt_vis.sum()),
        median_px=median,
        p95_px=p95,
        mean_px=mean,
        delta_avg=delta,
        within={float(d): float(s) for d, s in zip(th, shares, strict=True)},
        visible_recall=_share(pvf, gt_vis),
        occlusion_recall=_share(~pvf, gt_occ),
        occlusion_accuracy=_share(pvf == gt_vis, evaluated),
        average_jaccard=aj,
    )


def match_points(
    xy: ArrayLike,
    label_xy: ArrayLike,
    label_visible: ArrayLike,
    *,
    frames: ArrayLike | None = None,
    method: str = "nearest",
    tolerance: float = 3.0,
) -> NDArray[np.intp]:
    """Which track point each label point is.

    Parameters
    ----------
    xy : array, shape (T, N, 2)
        Track positions, pixels.
    label_xy : array, shape (F, M, 2)
        Label positions, pixels.
    label_visible : array of bool, shape (F, M)
        Where the label points are seen.
    frames : array of int, shape (F,), optional
        Track frame of each label row (default: all T frames).
    method : ``"order"`` (label point i is track point i; M == N) or ``"nearest"`` (each label
        point, on its first visible label frame, to the nearest track point on that frame, one to
        one, minimising the summed distance).
    tolerance : largest matching distance in pixels (``"nearest"``).

    Returns
    -------
    ndarray of int, shape (M,)
        Track column of each label point: ``xy[:, order]`` lines the tracks up with the labels.

    Raises
    ------
    ValueError
        On counts that do not allow the match, a label point never visible (``"nearest"``), or a
        label point with no track point within ``tolerance``.
    """
    if method not in MATCH:
        raise ValueError(f"Expected method in {list(MATCH)}, got {method!r}")
    p = _xy_array(xy, "xy", "(T, N, 2)")
    t_count, n = p.shape[:2]
    lab = _xy_array(label_xy, "label_xy", "(F, M, 2)")
    f_count, m = lab.shape[:2]
    lv = _bool_array(label_visible, "label_visible", (f_count, m))
    fr = _frames(frames, f_count, t_count)
    if method == "order":
        if m != n:
            raise ValueError(
                f"{m} label points but {n} track points; matching by order needs equal counts "
                "(try matching by nearest)"
            )
        return np.arange(n, dtype=np.intp)
    seen = lv.any(axis=0)
    if not seen.all():
        i = int(np.flatnonzero(~seen)[0])
        raise ValueError(f"label point {i} is never visible, so it cannot be matched by nearest")
    if m > n:
        raise ValueError(f"{m} label points but only {n} track points; each needs its own")
    first = lv.argmax(axis=0)  # (M,) label row of each point's first sighting
    ref = lab[first, np.arange(m)]  # (M, 2)
    cand = p[fr[first]]  # (M, N, 2): the track points on that frame
    if not np.isfinite(cand).all():
        raise ValueError("Expected finite 'xy' on the label points' first frames")
    dist = np.linalg.norm(cand - ref[:, None, :], axis=-1)  # (M, N)
    rows, cols = linear_sum_assignment(dist)
    order = np.empty(m, dtype=np.intp)
    order[rows] = cols
    far = dist[np.arange(m), order] > tolerance
    if far.any():
        i = int(np.flatnonzero(far)[0])
        raise ValueError(
            f"{int(far.sum())} label point(s) have no track point within {tolerance:g} px "
            f"(first: point {i} on frame {int(fr[first[i]])}, nearest {dist[i].min():.1f} px)"
        )
    return order
