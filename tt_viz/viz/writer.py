"""Where the logging functions write: one recording stream, static context and per-frame columns.

Every ``log_*`` module takes a :class:`Writer` first and writes through it only, so the same
functions serve the observer, the benchmarks (one ``rr.log`` per row, or columns collected
instead of sent) and tests.
"""

from __future__ import annotations

from collections.abc import Callable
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
        """Log ``archetypes`` at ``entity`` once, on no timeline."""
        for a in archetypes:
            self.rec.log(entity, a, static=True)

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
