"""Where the logging functions write: one recording stream, static context and per-frame columns.

Every ``log_*`` module takes a :class:`Writer` first and writes through it only, so the same
functions serve the observer, the benchmarks (one ``rr.log`` per row, or columns collected
instead of sent) and tests.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import rerun as rr
from numpy.typing import NDArray

from tt_viz.viz.columns import Columns, send

__all__ = [
    "Sender",
    "Writer",
]


Array = NDArray[np.float64]
Sender = Callable[[rr.RecordingStream, Columns], None]
"""How per-frame rows go out: :func:`~tt_viz.viz.columns.send` (one ``send_columns`` per
entity) or :func:`~tt_viz.viz.columns.log_rows` (one ``rr.log`` per row)."""


@dataclass(frozen=True)
class Writer:
    """A recording stream and how its per-frame rows are sent."""

    rec: rr.RecordingStream
    sender: Sender = send

    def static(self, entity: str, *archetypes: Any) -> None:
        """Log ``archetypes`` at ``entity`` once, on no timeline (in one call: one chunk)."""
        if archetypes:
            self.rec.log(entity, *archetypes, static=True)

    def send(self, cols: Columns) -> None:
        """One entity's per-frame rows."""
        self.sender(self.rec, cols)

    def series(
        self,
        entity: str,
        values: Array,
        frames: NDArray[np.integer],
        n_frames: int,
        *,
        label: str,
        color: tuple[int, int, int],
        width: float = 1.5,
    ) -> None:
        """A time series: its line style (static), then ``values`` (F,) at ``frames`` (F,)."""
        self.static(entity, rr.SeriesLines(colors=[color], names=[label], widths=[width]))
        self.send(Columns.of(entity, rr.Scalars, {"scalars": np.asarray(values)}, frames, n_frames))

    def multi_series(
        self,
        entity: str,
        values: Array,
        frames: NDArray[np.integer],
        n_frames: int,
        *,
        labels: Sequence[str],
        colors: Sequence[tuple[int, int, int]],
        widths: Sequence[float],
    ) -> None:
        """Several time series on the same frames in one entity: ``values`` (F, S), series j
        the j-th scalar of each row, named ``labels[j]`` and drawn in ``colors[j]``,
        ``widths[j]`` wide (one style chunk and one data chunk for all S, where an entity per
        series costs two chunks each)."""
        values = np.asarray(values, dtype=np.float64)
        F, S = values.shape
        self.static(
            entity, rr.SeriesLines(colors=list(colors), names=list(labels), widths=list(widths))
        )
        self.send(
            Columns.of(
                entity, rr.Scalars, {"scalars": values.reshape(-1)}, frames, n_frames, np.full(F, S)
            )
        )
