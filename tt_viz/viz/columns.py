"""Per-frame data as columns: one ``send_columns`` call per entity, or (benchmarks) one log per row.

A :class:`Columns` holds one entity's rows: the frame numbers, the session's frame count (for
normalised time) and, per archetype, its fields as flat arrays (``lengths`` instances per row, or
one per row). Several archetypes on one entity (e.g. a tool's arrow and its tip point) share the
rows, so the entity has one row per frame.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import rerun as rr
from numpy.typing import NDArray

from tt_viz.learn.estimator import normalised_time
from tt_viz.viz import shapes

__all__ = [
    "FRAME",
    "SEND_ROWS",
    "TIME",
    "Columns",
    "Part",
    "gaussian_parts",
    "log_rows",
    "send",
    "t_permille",
    "time_indexes",
]


FRAME = "frame"
"""Sequence timeline: the frame number k (0-based)."""
TIME = "t"
"""Sequence timeline: normalised time t = k / (T - 1) in per-mille (0..1000), rounded."""


def t_permille(frames: NDArray[np.integer], n_frames: int) -> NDArray[np.int64]:
    """Normalised time of frame numbers in per-mille: ``round(1000 k / (T - 1))``, shape (R,)
    (the model's time, :func:`tt_viz.learn.estimator.normalised_time`)."""
    return np.rint(1000.0 * normalised_time(frames, n_frames)).astype(np.int64)


def time_indexes(frames: NDArray[np.integer], n_frames: int) -> list[rr.TimeColumn]:
    """The ``frame`` and ``t`` time columns of rows at frame numbers ``frames`` (R,)."""
    return [
        rr.TimeColumn(FRAME, sequence=np.asarray(frames, dtype=np.int64)),
        rr.TimeColumn(TIME, sequence=t_permille(frames, n_frames)),
    ]


Part = tuple[Any, Mapping[str, Any]] | tuple[Any, Mapping[str, Any], NDArray[np.integer] | None]
"""An archetype class (e.g. ``rr.Points2D``), the keyword arguments of its ``columns`` and,
optionally, its own instances per row (else the :class:`Columns`' ``lengths``)."""


def _parts(cols: Columns) -> list[tuple[Any, Mapping[str, Any], NDArray[np.integer] | None]]:
    """Each part as (archetype, fields, instances per row or None for one per row)."""
    return [(p[0], p[1], p[2] if len(p) > 2 else cols.lengths) for p in cols.parts]


@dataclass(frozen=True)
class Columns:
    """One entity's per-frame rows.

    Attributes
    ----------
    entity : entity path.
    parts : (archetype class, fields) pairs; each field's first axis runs over all instances of
        all rows (``sum(lengths)``) or, without ``lengths``, over the rows. A part given as
        (archetype class, fields, lengths) has instances per row of its own (e.g. two ellipses
        and one transform a row), all of them in one chunk.
    frames : shape (R,), frame numbers.
    n_frames : the session's frame count T (for normalised time).
    lengths : shape (R,), instances per row, or None for one per row.
    """

    entity: str
    parts: Sequence[Part]
    frames: NDArray[np.integer]
    n_frames: int
    lengths: NDArray[np.integer] | None = None

    @classmethod
    def of(
        cls,
        entity: str,
        archetype: Any,
        fields: Mapping[str, Any],
        frames: NDArray[np.integer],
        n_frames: int,
        lengths: NDArray[np.integer] | None = None,
    ) -> Columns:
        """Rows of a single archetype."""
        return cls(entity, ((archetype, fields),), frames, n_frames, lengths)

    @property
    def n_rows(self) -> int:
        return len(self.frames)


SEND_ROWS = 256
"""Rows per ``send_columns`` call: a long session's rows go out in slices, so the copies made to
send them stay bounded (one call for all rows made the run's memory grow with its length)."""


def send(rec: rr.RecordingStream, cols: Columns) -> None:
    """The rows in ``send_columns`` calls of at most :data:`SEND_ROWS` rows each."""
    parts = _parts(cols)
    ends = [None if n is None else np.cumsum(n) for _, _, n in parts]
    for r0 in range(0, cols.n_rows, SEND_ROWS):
        r1 = min(r0 + SEND_ROWS, cols.n_rows)
        batches: list[Any] = []
        for (archetype, fields, n), e in zip(parts, ends, strict=True):
            if e is None:
                cut, lengths = slice(r0, r1), None
            else:
                cut = slice(int(e[r0 - 1]) if r0 else 0, int(e[r1 - 1]))
                lengths = np.asarray(n[r0:r1], dtype=np.int64)
            batch = archetype.columns(**{name: v[cut] for name, v in fields.items()})
            if lengths is not None:
                batch = batch.partition(lengths)
            batches.extend(batch)
        rec.send_columns(
            cols.entity, indexes=time_indexes(cols.frames[r0:r1], cols.n_frames), columns=batches
        )


def log_rows(rec: rr.RecordingStream, cols: Columns) -> None:
    """The same rows as :func:`send`, one ``rr.log`` per row (slow: for benchmarks only)."""
    tpm = t_permille(cols.frames, cols.n_frames)
    parts = _parts(cols)
    ends = [None if n is None else np.cumsum(n) for _, _, n in parts]
    for i, k in enumerate(cols.frames):
        rec.set_time(FRAME, sequence=int(k))
        rec.set_time(TIME, sequence=int(tpm[i]))
        archetypes = []
        for (archetype, fields, n), e in zip(parts, ends, strict=True):
            if e is not None:
                a, b = int(e[i] - n[i]), int(e[i])
                row = {name: v[a:b] for name, v in fields.items()}
            else:
                row = {name: v[i] for name, v in fields.items()}
            archetypes.append(archetype.from_fields(**row))  # the fields ``columns`` takes
        rec.log(cols.entity, *archetypes)
    rec.reset_time()


def gaussian_parts(
    mean: NDArray[np.floating],
    covariance: NDArray[np.floating],
    sigmas: Sequence[float],
    colors: NDArray[np.uint8] | None = None,
) -> list[Part]:
    """A 2D Gaussian per row drawn as its ``sigmas`` contours: an ``Ellipses2D`` at the origin
    (one ellipse per level, half sizes along the axes) under a ``Transform3D`` that moves it to
    the mean and turns it to the covariance's principal axes (:func:`shapes.ellipse_axes`).

    Each row costs a translation, a rotation and two numbers per level, where the same curve as
    a closed polyline (:func:`shapes.ellipse_polylines`) costs 98 per level; the entity's
    children and its other archetypes are drawn in that transformed frame too (a point at the
    origin is the mean).

    Parameters
    ----------
    mean : shape (R, 2); covariance : shape (R, 2, 2).
    sigmas : the contour levels (standard deviations).
    colors : shape (R, 3 or 4), one colour per row for every level, or None.
    """
    half, angle = shapes.ellipse_axes(covariance)
    n = len(mean)
    levels = np.asarray(sigmas, dtype=np.float64)
    half_sizes = half[:, None, :] * levels[None, :, None]  # (R, levels, 2)
    fields: dict[str, Any] = {"half_sizes": half_sizes.reshape(-1, 2)}
    if colors is not None:
        fields["colors"] = np.repeat(np.asarray(colors), len(levels), axis=0)
    transform = {
        "translation": np.column_stack([np.asarray(mean, dtype=np.float64), np.zeros(n)]),
        "quaternion": shapes.quaternions_about_z(angle),
    }
    return [
        (rr.Transform3D, transform, None),
        (rr.Ellipses2D, fields, np.full(n, len(levels))),
    ]
