"""Task frames: their names (``"tissue"``, ``"image"``, ``"pca"``, ``"region:j"``), a list of
them checked, and the tissue's scale that a scaled tissue frame (``scale=True``) applies.

The frames themselves, affine maps of a demonstration's samples ``[t, x, y, cos, sin]``, are
:func:`tt_viz.learn.estimator.task_parameters`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from tt_viz.tissue.frames import TissueFrames

__all__ = [
    "FRAME_KINDS",
    "REGION_PREFIX",
    "SCALE_REF",
    "check_task_frames",
    "region_index",
    "region_kind",
    "tissue_scale",
]

Array = NDArray[np.float64]
FRAME_KINDS = ("tissue", "image", "pca")
REGION_PREFIX = "region:"


def region_kind(j: int) -> str:
    """The task-frame name of tissue region ``j`` (0-based): ``"region:j"``."""
    return f"{REGION_PREFIX}{int(j)}"


def region_index(kind: str) -> int | None:
    """Region index of a ``"region:j"`` task-frame name, None for other names.

    Raises
    ------
    ValueError
        For a name that starts with ``"region:"`` but has no non-negative integer after it.
    """
    if not kind.startswith(REGION_PREFIX):
        return None
    tail = kind[len(REGION_PREFIX) :]
    if not tail.isdigit():
        raise ValueError(f"task frame {kind!r}: expected 'region:<index>', e.g. 'region:0'")
    return int(tail)


def check_task_frames(kinds: Sequence[str]) -> tuple[str, ...]:
    """Validate a task-frame list: non-empty, distinct, each ``"tissue"``, ``"image"``,
    ``"pca"`` or ``"region:j"``; returns it as a tuple."""
    kinds = tuple(kinds)
    ok = bool(kinds) and len(set(kinds)) == len(kinds)
    for k in kinds:
        if k not in FRAME_KINDS:
            ok = ok and region_index(k) is not None
    if not ok:
        raise ValueError(
            f"task frames must be distinct names from {FRAME_KINDS} or 'region:<index>', "
            f"got {kinds}"
        )
    return kinds


SCALE_REF = 100.0  # px: with scale=True, local positions are in units of (tissue spread / 100)


def tissue_scale(frames: TissueFrames) -> Array:
    """Scale of the tissue frame's position block with ``scale=True``, shape (T,), unitless.

    The root mean square of the tissue's two principal spreads, divided by ``SCALE_REF`` pixels:
    it grows linearly with zoom and tissue stretch and, unlike their geometric mean, stays
    positive when the region means lie on a line (two regions: the second spread is zero).

    Raises
    ------
    ValueError
        Where the spread is zero or not finite (all region means at one point).
    """
    s = np.sqrt(np.mean(np.square(frames.spread), axis=-1)) / SCALE_REF
    bad = ~(np.isfinite(s) & (s > 0))
    if bad.any():
        raise ValueError(
            f"the tissue has no spread at frame {int(np.flatnonzero(bad)[0])} (all region means "
            "coincide): a scaled tissue frame is undefined there; do not use scale"
        )
    return s
