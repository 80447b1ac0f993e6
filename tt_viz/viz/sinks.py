"""Where a recording goes: ``.rrd`` files, a spawned native viewer, a viewer already running, or
memory; set at once on a new recording stream, with the blueprint when the sessions are known.
"""

from __future__ import annotations

import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import rerun as rr

from tt_viz.learn.estimator import ToolTissueModel
from tt_viz.viz.binary import rerun_binary_or_none
from tt_viz.viz.blueprint import make_blueprint
from tt_viz.viz.observer import RecordingObserver
from tt_viz.viz.replay import ViewerError, has_display

__all__ = [
    "APPLICATION_ID",
    "open_recording",
]


APPLICATION_ID = "tt-viz"


def open_recording(
    *,
    save: Path | str | None = None,
    also_save: Path | str | None = None,
    spawn: bool = False,
    connect: str | None = None,
    recording_id: str | None = None,
    sessions: Sequence[str] | None = None,
    task_frames: Sequence[str] | None = None,
    spawn_port: int = 9876,
) -> RecordingObserver:
    """A :class:`RecordingObserver` on a new recording stream with its sinks set.

    Any combination of sinks is allowed; they are set at once with ``set_sinks``.

    Parameters
    ----------
    save, also_save : write the recording to these ``.rrd`` files (parents are created).
    spawn : start a native viewer (``rerun``) and stream to it while the pipeline computes.
    connect : stream to a viewer already running, e.g. ``rerun+http://127.0.0.1:9876/proxy``.
    recording_id : the recording's id (a random UUID when None).
    sessions : session names, in the order of their tabs. With a viewer (``spawn``,
        ``connect``) a blueprint for them goes out with the sinks, so the viewer is laid out
        while the pipeline computes. The blueprint for what was logged (the held-out session
        first, only the views that have data) is sent when the run finishes or the observer
        closes, and stored in the ``.rrd`` files (once, when no viewer is given).
    task_frames : task frames given a model view in that early blueprint (pass the model's
        ``frames``; default: :class:`ToolTissueModel`'s default).
    spawn_port : port of the spawned viewer's gRPC server.

    With no sink at all, the data is kept in memory (and dropped at close).
    """
    if spawn and not has_display():
        raise ViewerError(
            "cannot spawn a viewer: no display (DISPLAY / WAYLAND_DISPLAY unset); save the "
            "recording and open it with `tt-viz replay FILE --web`, or use --connect"
        )
    rec = rr.RecordingStream(
        application_id=APPLICATION_ID, recording_id=recording_id or str(uuid.uuid4())
    )
    sinks: list[Any] = []
    files: list[Path] = []
    for path in (save, also_save):
        if path is not None and Path(path).resolve() not in files:
            p = Path(path)
            p.parent.mkdir(parents=True, exist_ok=True)
            files.append(p.resolve())
            sinks.append(rr.FileSink(str(p)))
    if spawn:
        rr.spawn(
            port=spawn_port, connect=False, executable_path=rerun_binary_or_none(), recording=rec
        )
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{spawn_port}/proxy"))
    if connect is not None:
        if not spawn or connect != f"rerun+http://127.0.0.1:{spawn_port}/proxy":
            sinks.append(rr.GrpcSink(connect))
    task_frames = (
        tuple(task_frames) if task_frames is not None else tuple(ToolTissueModel().task_frames)
    )
    live = spawn or connect is not None
    blueprint = make_blueprint(sessions, task_frames=task_frames) if sessions and live else None
    if sinks:
        rec.set_sinks(*sinks, default_blueprint=blueprint)
    else:
        rec.memory_recording()
    return RecordingObserver(
        rec,
        sessions=sessions,
        blueprint_sent=blueprint is not None,
        blueprint_task_frames=task_frames,
    )
