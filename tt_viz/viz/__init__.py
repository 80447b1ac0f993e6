"""The logging layer: the only code that imports rerun.

- :class:`RecordingObserver` / :func:`open_recording`: every pipeline stage into a recording
  (the observer dispatches to the ``log_*`` modules; :mod:`~tt_viz.viz.sinks` sets the sinks).
- :func:`make_blueprint`: the viewer layout stored in the ``.rrd``.
- :func:`inspect_recording`, :func:`format_summary`, :func:`verify_recording`: headless reading.
- :func:`replay`, :func:`serve_web`: the native viewer, or the web viewer on 127.0.0.1 only.
"""

from tt_viz.viz.blueprint import make_blueprint
from tt_viz.viz.inspect import (
    RecordingError,
    format_summary,
    inspect_recording,
    read_metrics,
    validate_recording,
    verify_recording,
)
from tt_viz.viz.observer import RecordingObserver
from tt_viz.viz.replay import ViewerError, replay, serve_web
from tt_viz.viz.sinks import open_recording

__all__ = [
    "RecordingError",
    "RecordingObserver",
    "ViewerError",
    "format_summary",
    "inspect_recording",
    "make_blueprint",
    "open_recording",
    "read_metrics",
    "replay",
    "serve_web",
    "validate_recording",
    "verify_recording",
]
