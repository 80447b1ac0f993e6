"""Errors and how a model is scored on a split.

The pipeline supports two protocols, and what each needs from here: the paper's (the last
``n_test`` frames of a session held out: :func:`holdout_last`) and held-out sessions (whole
sessions marked test: no mask to make, every frame of theirs is test). Either way a split is a
test mask per session, and :func:`session_errors` / :func:`summarise` score it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tt_viz.geometry import wrap_angle

__all__ = [
    "Errors",
    "angle_errors_deg",
    "holdout_last",
    "position_errors",
    "session_errors",
    "summarise",
]


Array = NDArray[np.float64]


def position_errors(predicted: Array, observed: Array) -> Array:
    """Euclidean distance per frame, shape (T,), from positions of shape (T, 2) (pixels)."""
    return np.linalg.norm(np.asarray(predicted) - np.asarray(observed), axis=-1)


def angle_errors_deg(predicted: Array, observed: Array) -> Array:
    """Absolute wrapped angle difference per frame in degrees, from angles in radians."""
    return np.degrees(np.abs(wrap_angle(np.asarray(predicted) - np.asarray(observed))))


def holdout_last(n_frames: int, n_test: int) -> NDArray[np.bool_]:
    """The paper's protocol for one session: True (test) for the last ``n_test`` of ``n_frames``.

    Raises
    ------
    ValueError
        If ``n_test`` is not in ``[1, n_frames - 1]``.
    """
    if not 1 <= n_test < n_frames:
        raise ValueError(
            f"--test-frames {n_test} needs a session with more frames; it has {n_frames}"
        )
    test = np.zeros(n_frames, dtype=bool)
    test[n_frames - n_test :] = True
    return test


@dataclass(frozen=True)
class Errors:
    """Per-frame errors of one session's prediction.

    Attributes
    ----------
    position_px : shape (T,), pixels; NaN where not scored.
    angle_deg : shape (T,), degrees; NaN where not scored.
    test : shape (T,), True for held-out frames.
    scored : shape (T,), True where the observed tool pose was seen (and finite): only these
        frames enter the error figures.
    """

    position_px: Array
    angle_deg: Array
    test: NDArray[np.bool_]
    scored: NDArray[np.bool_]


def session_errors(
    pred_xy: Array,
    pred_angle: Array,
    obs_xy: Array,
    obs_angle: Array,
    test: NDArray[np.bool_],
    seen: NDArray[np.bool_] | None = None,
) -> Errors:
    """Per-frame position and angle errors of a prediction against observed poses.

    Frames where the tool was not ``seen`` (shape (T,); default all) or its observed pose is not
    finite are not scored: their errors are NaN and :func:`summarise` leaves them out.
    """
    obs_xy = np.asarray(obs_xy, dtype=np.float64)
    obs_angle = np.asarray(obs_angle, dtype=np.float64)
    scored = np.isfinite(obs_xy).all(axis=-1) & np.isfinite(obs_angle)
    if seen is not None:
        scored &= np.asarray(seen, dtype=bool)
    pos = np.where(scored, position_errors(pred_xy, np.where(scored[:, None], obs_xy, 0.0)), np.nan)
    ang = np.where(scored, angle_errors_deg(pred_angle, np.where(scored, obs_angle, 0.0)), np.nan)
    return Errors(position_px=pos, angle_deg=ang, test=np.asarray(test, dtype=bool), scored=scored)


def summarise(errors: dict[str, Errors]) -> dict[str, dict[str, float | int | None]]:
    """Means over the scored train frames and the scored test frames (pooled across sessions).

    Returns ``{"train": {...}, "test": {...}}`` with ``position_px``, ``angle_deg``,
    ``position_px_median`` (over the scored frames), ``frames`` (all frames of the split, one
    ``predictions.csv`` row each), ``frames_scored`` (those where the tool was seen) and
    ``frames_unseen`` (left out of the figures); values are None for a split with no scored
    frame.
    """
    out: dict[str, dict[str, float | int | None]] = {}
    for split, want in (("train", False), ("test", True)):
        sel = [(e.test == want) & e.scored for e in errors.values()]
        pos = np.concatenate([e.position_px[m] for e, m in zip(errors.values(), sel, strict=True)])
        ang = np.concatenate([e.angle_deg[m] for e, m in zip(errors.values(), sel, strict=True)])
        total = int(sum(int((e.test == want).sum()) for e in errors.values()))
        n = int(pos.size)
        out[split] = {
            "position_px": float(pos.mean()) if n else None,
            "angle_deg": float(ang.mean()) if n else None,
            "position_px_median": float(np.median(pos)) if n else None,
            "frames": total,
            "frames_scored": n,
            "frames_unseen": total - n,
        }
    tr, te = out["train"]["position_px"], out["test"]["position_px"]
    out["test"]["position_ratio"] = (te / tr) if (tr and te is not None) else None
    return out
