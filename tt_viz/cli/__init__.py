"""The ``tt-viz`` command line (click): the only package that reads argv or imports click.

:mod:`~tt_viz.cli.options` holds the command group and the options its commands share; the
commands are in :mod:`~tt_viz.cli.sessions` (demo, run, track), :mod:`~tt_viz.cli.tracks`
(import-tracks, score-tracks) and :mod:`~tt_viz.cli.recordings` (replay, inspect, compare).
"""

from tt_viz.cli import (  # noqa: F401  (the commands)
    annotation,
    batching,
    recordings,
    sessions,
    tracks,
)
from tt_viz.cli.options import main

__all__ = ["main"]
