"""The recordings of ``tt-viz batch``: one per session (the same stages as ``tt-viz run``'s for
that session) and ``summary.rrd`` (the model, every session's predictions and error plots, the
run summary and a table of the batch's sessions with their status)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import rerun as rr

from tt_viz.learn.candidates import SelectionFailure, SelectionResult
from tt_viz.learn.estimator import ToolTissueModel
from tt_viz.records import RunResult, SessionInput, SessionResult
from tt_viz.viz import paths
from tt_viz.viz.log_video import log_h264
from tt_viz.viz.sinks import open_recording

__all__ = [
    "BATCH_SESSIONS",
    "record_session",
    "record_summary",
]


BATCH_SESSIONS = "batch/sessions"
"""Entity of the summary's table of sessions (status, split, errors, the error of a failed one)."""


def record_session(
    path: Path,
    session: SessionInput,
    result: SessionResult,
    model: ToolTissueModel,
    metrics: dict[str, object],
    selection: SelectionResult | SelectionFailure | None = None,
    video: bytes | None = None,
) -> None:
    """One session's recording at ``path``: its stages in the order ``tt-viz run`` logs them,
    the model, and ``metrics`` (the session's own) as the run's. ``video``: the session's
    frames already encoded (H.264 MP4), else they are encoded here."""
    obs = open_recording(save=path, sessions=[session.name], task_frames=model.task_frames_)
    try:
        if video is not None:
            obs.session_started(replace(session, iter_frames=None))
            obs.video_bytes[session.name] = log_h264(obs.out, paths.video(session.name), video)
        else:
            obs.session_started(session)
        obs.tracks_ready(session, result.tracks)
        obs.tissue_ready(
            session, result.tracks, result.regions, result.gaussians, result.tissue_frames
        )
        obs.tool_ready(session, result.demonstration)
        if result.geometry is not None:
            obs.geometry_ready(session, result.geometry)
        obs.model_fitted(model, ())
        obs.prediction_ready(result)
        obs.run_finished(RunResult((result,), model, metrics, selection))
    finally:
        obs.close()


def record_summary(
    path: Path,
    results: Sequence[SessionResult],
    model: ToolTissueModel,
    metrics: dict[str, object],
    table_markdown: str,
    selection: SelectionResult | SelectionFailure | None = None,
) -> None:
    """``summary.rrd`` at ``path``: the model, each session's predictions and plots (no video),
    the run summary and metrics, and ``table_markdown`` at :data:`BATCH_SESSIONS`."""
    names = [r.name for r in results]
    obs = open_recording(save=path, sessions=names, task_frames=model.task_frames_)
    try:
        obs.model_fitted(model, ())
        for r in results:
            obs.prediction_ready(r)
        obs.rec.log(
            BATCH_SESSIONS, rr.TextDocument(table_markdown, media_type="text/markdown"), static=True
        )
        obs.run_finished(RunResult(tuple(results), model, metrics, selection))
    finally:
        obs.close()
