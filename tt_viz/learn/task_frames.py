"""Task frames: their names (``"tissue"``, ``"image"``, ``"pca"``, ``"region:j"``), a list of
them checked, the samples they act on (``[t, x, y, cos, sin]``: :data:`SAMPLE_DIM`,
:data:`POSE_DIMS`), and the tissue's scale that a scaled tissue frame (``scale=True``) applies.

The frames themselves, affine maps of a demonstration's samples ``[t, x, y, cos, sin]``, are
:func:`tt_viz.learn.estimator.task_parameters`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from tt_viz.tissue.frames import TissueFrames

__all__ = [
    "REGION_PREFIX",
    "SCALE_REF",
    "TASK_FRAME_NAMES",
    "check_task_frames",
    "region_frame",
    "region_index",
    "tissue_scale",
]

Array = NDArray[np.float64]
SAMPLE_DIM = 5
"""The dimensions of a sample ``[t, x, y, cos, sin]`` (a task frame is a 5 x 5 affine map)."""
POSE_DIMS = (1, 2, 3, 4)
"""The pose's dimensions of a sample (x, y, cos, sin): what GMR predicts from the time."""
TASK_FRAME_NAMES = ("tissue", "image", "pca")
"""The task frames with a name of their own; a region's is ``REGION_PREFIX`` and its index."""
REGION_PREFIX = "region:"


def region_frame(j: int) -> str:
    """The task-frame name of tissue region ``j`` (0-based): ``"region:j"``."""
    return f"{REGION_PREFIX}{int(j)}"


def region_index(name: str) -> int | None:
    """Region index of a ``"region:j"`` task-frame name, None for other names.

    Raises
    ------
    ValueError
        For a name that starts with ``"region:"`` but has no non-negative integer after it.
    """
    if not name.startswith(REGION_PREFIX):
        return None
    tail = name[len(REGION_PREFIX) :]
    if not tail.isdigit():
        raise ValueError(f"task frame {name!r}: expected 'region:<index>', e.g. 'region:0'")
    return int(tail)


def check_task_frames(task_frames: Sequence[str]) -> tuple[str, ...]:
    """Validate a task-frame list: non-empty, distinct, each ``"tissue"``, ``"image"``,
    ``"pca"`` or ``"region:j"``; returns it as a tuple."""
    task_frames = tuple(task_frames)
    ok = bool(task_frames) and len(set(task_frames)) == len(task_frames)
    for k in task_frames:
        if k not in TASK_FRAME_NAMES:
            ok = ok and region_index(k) is not None
    if not ok:
        raise ValueError(
            f"task frames must be distinct names from {TASK_FRAME_NAMES} or 'region:<index>', "
            f"got {task_frames}"
        )
    return task_frames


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
