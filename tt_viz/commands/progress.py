"""What a run shows in a terminal while it computes: a tqdm bar per stage on stderr (tracking
with its bar, the model selection's fits, EM's iterations) and a status line for the stages
without one."""

from __future__ import annotations

import sys
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from tt_viz.io.tracks import Tracks
from tt_viz.learn.estimator import ToolTissueModel
from tt_viz.learn.selection import ModelSelection
from tt_viz.records import Echo, Observer, RunResult, SessionInput
from tt_viz.tracking.base import PointTracker

__all__ = ["CountedSelection", "StageLines", "landmark_tracker", "progress_bars"]


def _bar(description: str, total: int, unit: str, quiet: bool):
    """A tqdm bar on stderr that stays as the stage's one line when it closes, full: a stage
    that ends before its ``total`` (EM converging before ``max_iter``) shows what it took."""
    from tqdm import tqdm

    class Bar(tqdm):
        def close(self) -> None:
            if not self.disable and self.total is not None and 0 < self.n < self.total:
                self.total = self.n
                self.refresh()
            super().close()

    return Bar(total=total, desc=description, unit=unit, file=sys.stderr, disable=quiet)


def progress_bars(quiet: bool) -> Callable[[str, int], object]:
    """A tqdm progress bar on stderr per call ``(description, total)`` (hidden with ``quiet``),
    left as one line per stage."""

    def make(description: str, total: int):
        return _bar(description, total, "it", quiet)

    return make


class StageLines:
    """The pipeline's observer for a run in a terminal: every event goes on to ``observer`` (the
    recording), and the stages that have no progress bar of their own get a status line on
    ``echo`` (stderr) as they start: a session's 3D stage, the predictions, the recording's
    end. (Tracking, model selection and EM have bars.)"""

    def __init__(self, observer: Observer, echo: Echo, n_sessions: int) -> None:
        self._observer = observer
        self._echo = echo
        self._n_sessions = n_sessions

    def __getattr__(self, name: str):
        return getattr(self._observer, name)

    def tracks_ready(self, session: SessionInput, tracks: Tracks) -> None:
        self._observer.tracks_ready(session, tracks)
        if session.iter_depth is not None and session.camera is not None:
            self._echo(f"lifting {session.name} to 3D (its depth maps and camera)")

    def model_fitted(self, model: ToolTissueModel, training) -> None:
        self._observer.model_fitted(model, training)
        n = self._n_sessions
        self._echo(f"predicting {n} session{'s' if n != 1 else ''} (GMR per frame)")

    def run_finished(self, result: RunResult) -> None:
        self._echo("writing the recording and the outputs")
        self._observer.run_finished(result)


class CountedSelection:
    """``selection`` with a progress bar over its fits (each candidate's fold fits and its full
    fit, counted as they go through its ``mapper``): the model selection stage's one line."""

    def __init__(self, selection: ModelSelection, quiet: bool) -> None:
        self._selection = selection
        self._quiet = quiet

    def __getattr__(self, name: str):
        return getattr(self._selection, name)

    def fit(self, demos, *, mapper: Callable = map) -> ModelSelection:
        bar = _bar("choosing the model (held-out fits)", 0, "fit", self._quiet)

        def counted(function, jobs):
            jobs = list(jobs)
            bar.total += len(jobs)
            bar.refresh()
            for result in mapper(function, jobs):
                bar.update(1)
                yield result

        try:
            return self._selection.fit(demos, mapper=counted)
        finally:
            bar.close()


def landmark_tracker(
    quiet: bool, point_tracker: PointTracker | None = None
) -> Callable[[SessionInput, NDArray[np.intp] | None], Tracks]:
    """Track landmarks from landmarks.json through the frames (with ``point_tracker``, default
    LK), with a progress bar; tool landmarks without a mask pose are filled within their split
    only."""
    from tt_viz.tracking import track_landmarks

    def track(session: SessionInput, segments: NDArray[np.intp] | None) -> Tracks:
        if session.iter_frames is None or session.n_frames is None:
            raise ValueError(f"session {session.name!r} has no frames to track")
        with _bar(f"tracking {session.name}", session.n_frames, "frame", quiet) as bar:
            return track_landmarks(
                session.annotation,
                session.iter_frames,
                session.n_frames,
                session.iter_masks,
                progress=bar,
                segments=segments,
                tracker=point_tracker,
            )

    return track
