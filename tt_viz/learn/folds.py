"""Cross-validation folds of training demonstrations, for model selection: leave one session
out with several, and with one (the paper's protocol) forward-chaining time folds, whose scored
block lies beyond the fitted times as the test frames do, or blocked time folds. A fold's fitted
and scored frames never share a frame, and nothing here sees a test frame: the folds are cut
from the demonstrations the model is fitted on."""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from tt_viz.learn.candidates import SelectionError
from tt_viz.learn.estimator import Demonstration

__all__ = [
    "TIME_FOLDS",
    "blocked_folds",
    "forward_folds",
    "training_folds",
]


def blocked_folds(n_frames: int, n_blocks: int) -> list[NDArray[np.bool_]]:
    """Contiguous time folds of one demonstration: ``n_blocks`` masks (n_frames,), each True on
    one run of consecutive frames; together they cover every frame once.

    Raises
    ------
    ValueError
        If there are fewer than 2 frames per block.
    """
    if n_blocks < 2 or n_frames < 2 * n_blocks:
        raise ValueError(
            f"blocked folds need n_blocks >= 2 and at least 2 frames per block; got {n_blocks} "
            f"blocks for {n_frames} frames"
        )
    edges = np.linspace(0, n_frames, n_blocks + 1).round().astype(int)
    k = np.arange(n_frames)
    return [(k >= a) & (k < b) for a, b in itertools.pairwise(edges)]


def forward_folds(n_frames: int, n_folds: int) -> list[tuple[NDArray[np.bool_], NDArray[np.bool_]]]:
    """Forward-chaining time folds of one demonstration: per fold, masks (n_frames,) of the
    frames fitted on, a prefix ``[0, a)``, and of those scored on, the next block ``[a, a + h)``.

    The scored block lies wholly beyond the fitted times, as a single session's test frames do
    (the paper's protocol), so the score measures the extrapolation the test needs. The blocks
    are ``h = n_frames // (n_folds + 2)`` frames long and end at the last frame; the shortest
    prefix has ``2 h`` frames. Early frames are fitted on, never scored.

    Raises
    ------
    ValueError
        If ``n_folds < 1`` or the blocks would be shorter than 2 frames.
    """
    h = n_frames // (n_folds + 2) if n_folds >= 1 else 0
    if h < 2:
        raise ValueError(
            f"forward folds need n_folds >= 1 and blocks of at least 2 frames; got {n_folds} "
            f"folds for {n_frames} frames"
        )
    k = np.arange(n_frames)
    starts = n_frames - h * np.arange(n_folds, 0, -1)
    return [(k < a, (k >= a) & (k < a + h)) for a in starts]


TIME_FOLDS = ("forward", "blocked")


def training_folds(
    demos: Sequence[Demonstration], n_blocks: int = 3, time_folds: str = "forward"
) -> tuple[str, list[tuple[str, list[Demonstration], list[Demonstration]]]]:
    """The cross-validation folds of the training demonstrations.

    Parameters
    ----------
    demos : the training demonstrations.
    n_blocks : number of time folds with a single demonstration.
    time_folds : {"forward", "blocked"}, with a single demonstration: :func:`forward_folds`
        (fit on a prefix, score on the next block) or :func:`blocked_folds` (each block held
        out once, fitted on the rest).

    Returns
    -------
    scheme : ``"leave-one-session-out"`` (several demonstrations), ``"forward-chaining"`` or
        ``"blocked-time"`` (one).
    folds : ``(name, fit_on, score_on)`` per fold; a fold's ``fit_on`` and ``score_on`` share no
        frame (with ``"blocked"``, every frame is scored in exactly one fold).
    """
    if len(demos) >= 2:
        return "leave-one-session-out", [
            (d.name, [o for j, o in enumerate(demos) if j != i], [d]) for i, d in enumerate(demos)
        ]
    if time_folds not in TIME_FOLDS:
        raise ValueError(f"time_folds must be one of {TIME_FOLDS}, got {time_folds!r}")
    (d,) = demos
    need = 2 * (n_blocks + 2) if time_folds == "forward" else 2 * n_blocks
    if len(d) < need:
        raise SelectionError(
            f"session {d.name}: model selection on one session needs {need} training frames or "
            f"more, it has {len(d)}"
        )
    out = []
    if time_folds == "forward":
        for fit, score in forward_folds(len(d), n_blocks):
            k, j = d.frame[fit], d.frame[score]
            name = f"{d.name}[{k[0]}:{k[-1] + 1}] -> [{j[0]}:{j[-1] + 1}]"
            out.append((name, [d.subset(fit)], [d.subset(score)]))
        return "forward-chaining", out
    for b, mask in enumerate(blocked_folds(len(d), n_blocks)):
        k = d.frame[mask]
        out.append(
            (f"{d.name}[{k[0]}:{k[-1] + 1}] (block {b})", [d.subset(~mask)], [d.subset(mask)])
        )
    return "blocked-time", out
