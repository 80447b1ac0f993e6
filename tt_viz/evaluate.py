"""Errors, train/test splits and the two evaluation protocols."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tt_viz.geometry import wrap_angle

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
    position_px : shape (T,).
    angle_deg : shape (T,).
    test : shape (T,), True for held-out frames.
    """

    position_px: Array
    angle_deg: Array
    test: NDArray[np.bool_]


def session_errors(
    pred_xy: Array, pred_angle: Array, obs_xy: Array, obs_angle: Array, test: NDArray[np.bool_]
) -> Errors:
    """Per-frame position and angle errors of a prediction against observed poses."""
    return Errors(
        position_px=position_errors(pred_xy, obs_xy),
        angle_deg=angle_errors_deg(pred_angle, obs_angle),
        test=np.asarray(test, dtype=bool),
    )


def summarise(errors: dict[str, Errors]) -> dict[str, dict[str, float | int | None]]:
    """Means over all train frames and all test frames (pooled across sessions).

    Returns ``{"train": {...}, "test": {...}}`` with ``position_px``, ``angle_deg``,
    ``position_px_median``, ``frames``; values are None for a split with no frame.
    """
    out: dict[str, dict[str, float | int | None]] = {}
    for split, want in (("train", False), ("test", True)):
        pos = np.concatenate([e.position_px[e.test == want] for e in errors.values()])
        ang = np.concatenate([e.angle_deg[e.test == want] for e in errors.values()])
        n = int(pos.size)
        out[split] = {
            "position_px": float(pos.mean()) if n else None,
            "angle_deg": float(ang.mean()) if n else None,
            "position_px_median": float(np.median(pos)) if n else None,
            "frames": n,
        }
    tr, te = out["train"]["position_px"], out["test"]["position_px"]
    out["test"]["position_ratio"] = (te / tr) if (tr and te is not None) else None
    return out
