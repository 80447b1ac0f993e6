"""Imported points against the annotation: one-to-one matching by position, and the check that the
imported positions on the annotated frame agree with the annotated ones."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from tt_viz.io.errors import InputError
from tt_viz.io.landmarks import Annotation
from tt_viz.io.tracks import Tracks

__all__ = ["check_annotated_positions", "match_nearest"]


def match_nearest(
    targets: NDArray[np.float64], candidates: NDArray[np.float64]
) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
    """Each target to its own candidate, minimising the summed distance.

    Parameters
    ----------
    targets : shape (L, 2), pixels (the landmarks).
    candidates : shape (n, 2), n >= L, pixels (the imported points).

    Returns
    -------
    order : shape (L,), the candidate matched to each target.
    dist : shape (L, n), every target-to-candidate distance, pixels.
    """
    dist = np.linalg.norm(targets[:, None, :] - candidates[None, :, :], axis=-1)
    rows, cols = linear_sum_assignment(dist)
    order = np.empty(targets.shape[0], dtype=np.intp)
    order[rows] = cols
    return order, dist


def check_annotated_positions(
    tracks: Tracks, annotation: Annotation, tolerance: float, source: str, hint: str = ""
) -> None:
    """Check that ``tracks`` (ordered like ``annotation``) lie within ``tolerance`` px of the
    annotated positions on the annotated frame.

    Every point counts, seen there or not: the annotation says it is there, and a tracker's
    estimate on its query frame is its query.

    Raises
    ------
    InputError
        One line: how many points disagree, by how much (largest, with its landmark, and median),
        and ``hint`` (what to check).
    """
    d = np.linalg.norm(tracks.xy[annotation.frame] - annotation.xy, axis=-1)  # (N,)
    far = d > tolerance
    if not far.any():
        return
    worst = int(np.argmax(d))
    lid = str(annotation.ids[worst])
    raise InputError(
        f"{source}: {int(far.sum())} of {d.size} imported points lie more than {tolerance:g} px "
        f"from their landmarks on the annotated frame {annotation.frame} (largest "
        f"{d[worst]:.1f} px, at {lid!r}; median {float(np.median(d)):.1f} px)"
        + (f"; {hint}" if hint else "")
    )
