"""What ``tt-viz run`` and ``tt-viz demo`` do once their options are read: run the pipeline on
the sessions with progress bars and a recording, and write the run's files into the output folder
all at once (nothing is left there when a run fails). The model and its selection for the user's
choices are :func:`tt_viz.learn.choices.model_and_selection`'s; the demo's synthetic sessions
are made by :mod:`tt_viz.cli.sessions`. Click-free: :mod:`tt_viz.cli` parses the options and
calls :func:`execute`.
"""

from __future__ import annotations

import contextlib
import functools
import sys
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from tt_viz.batch.cluster import usable_cores
from tt_viz.commands.parallel import SharedFrames, fit_pool
from tt_viz.commands.progress import CountedSelection, StageLines, landmark_tracker, progress_bars
from tt_viz.io.atomic import RunFolder, atomic_copy
from tt_viz.io.errors import InputError
from tt_viz.learn.estimator import ToolTissueModel
from tt_viz.learn.selection import ModelSelection
from tt_viz.pipeline import run_pipeline
from tt_viz.records import Echo, Observer, RunResult, SessionInput, Settings
from tt_viz.report import summary_text, write_run_outputs
from tt_viz.tracking.base import PointTracker

if TYPE_CHECKING:
    from tt_viz.viz.observer import RecordingObserver

__all__ = ["execute", "recorded_run", "split_sessions"]


def split_sessions(sessions: Sequence[Path], tests: Sequence[Path]) -> list[tuple[Path, bool]]:
    """``tt-viz run``'s sessions as ``(folder, held_out)``: the training sessions in the order
    given, then the held-out ones. A ``--test`` value names one of ``sessions`` (by folder name
    or path; it is then held out, as in ``tt-viz batch``) or is a session folder of its own.

    Raises
    ------
    InputError
        A session folder that does not exist, or a ``--test`` that is neither.
    """
    for path in sessions:
        if not path.is_dir():
            raise InputError(f"{path}: session folder not found")
    held = [False] * len(sessions)
    extra: list[Path] = []
    for t in tests:
        hit = [
            i
            for i, s in enumerate(sessions)
            if s.resolve().name == t.name and (not t.exists() or s.resolve() == t.resolve())
        ]
        if hit:
            for i in hit:
                held[i] = True
        elif t.is_dir():
            extra.append(t)
        else:
            raise InputError(
                f"{t}: --test names no SESSION given and is no session folder (not found)"
            )
    given = list(zip(sessions, held, strict=True))
    return [g for g in given if not g[1]] + [g for g in given if g[1]] + [(t, True) for t in extra]


def _open_observer(
    rrd: Path, *, spawn: bool, connect: str | None, names: Sequence[str], task_frames: Sequence[str]
) -> RecordingObserver:
    from tt_viz.viz import open_recording

    return open_recording(
        save=rrd, spawn=spawn, connect=connect, sessions=names, task_frames=tuple(task_frames)
    )


def _drop_video_errors(observer: Observer) -> None:
    """Collect a failed run's video encoding errors unreported: a frame that failed the video
    encoder failed the run too, which reports it once."""
    wait = getattr(observer, "wait_for_video", None)
    if wait is not None:
        with contextlib.suppress(Exception):
            wait()


@contextlib.contextmanager
def recorded_run(
    out: Path, save: Path | None, open_observer: Callable[[Path], RecordingObserver]
) -> Iterator[tuple[Path, RecordingObserver]]:
    """A run's outputs as one transaction: yields the hidden folder to write them into and an
    observer recording into its ``recording.rrd`` (``open_observer(path)``); on leaving, the
    recording is closed, copied to ``save`` (before the commit: a save that fails leaves ``out``
    as it was) and everything moved into ``out``. On any error the folder is discarded
    (:class:`RunFolder`) and the error re-raised."""
    folder = RunFolder(out)
    observer = None
    try:
        observer = open_observer(folder.tmp / "recording.rrd")
        yield folder.tmp, observer
        done, observer = observer, None
        done.close()
        if save is not None:
            atomic_copy(folder.tmp / "recording.rrd", save)
        folder.commit()
    except BaseException:
        if observer is not None:
            _drop_video_errors(observer)
            observer.close()
        folder.discard()
        raise


def execute(
    sessions: list[SessionInput],
    model: ToolTissueModel,
    settings: Settings,
    out: Path,
    *,
    save: Path | None = None,
    spawn: bool = False,
    connect: str | None = None,
    echo: Echo = print,
    quiet: bool = False,
    track: bool = False,
    selection: ModelSelection | None = None,
    point_tracker: PointTracker | None = None,
    command: str = "tt-viz",
) -> RunResult:
    """Run the pipeline on ``sessions`` into ``out`` (the recording as ``out/recording.rrd``,
    copied to ``save`` too), then print the summary with ``echo`` (``command``: how to start
    tt-viz, for the line that says how to open the recording). Progress bars go to stderr,
    hidden with ``quiet``.

    Raises
    ------
    tt_viz.viz.ViewerError
        When the recording's sinks cannot be opened (e.g. no viewer to connect to).
    ValueError, InputError
        From the pipeline, on bad input; ``out`` is then left as it was.
    """
    names = [s.name for s in sessions]
    open_observer = functools.partial(
        _open_observer, spawn=spawn, connect=connect, names=names, task_frames=model.task_frames
    )
    status: Echo = (lambda line: None) if quiet else functools.partial(print, file=sys.stderr)
    workers = usable_cores() if selection is not None else 1
    with fit_pool(workers) as mapper, recorded_run(out, save, open_observer) as (folder, rec):
        # With tracking, each frame is decoded once, for the tracker and the video.
        shared = SharedFrames(rec) if track and getattr(rec, "video", "none") != "none" else None
        with shared if shared is not None else contextlib.nullcontext():
            result = run_pipeline(
                sessions if shared is None else [shared.session(s) for s in sessions],
                model,
                settings,
                observer=StageLines(rec if shared is None else shared, status, len(sessions)),
                tracker=landmark_tracker(quiet, point_tracker) if track else None,
                progress=progress_bars(quiet),
                selection=CountedSelection(selection, quiet) if selection is not None else None,
                mapper=mapper,
            )
        write_run_outputs(folder, result)
    echo(summary_text(result, out, save, command))
    return result
