"""What ``tt-viz run`` and ``tt-viz demo`` do once their options are read: choose the model and
its selection from the user's settings, run the pipeline with a progress bar and a recording, and
write the run's files into the output folder all at once (nothing is left there when a run
fails). Click-free: :mod:`tt_viz.cli` parses the options and calls :func:`execute`.
"""

from __future__ import annotations

import contextlib
import functools
import os
import shlex
import shutil
import sys
import tempfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from tt_viz.io.atomic import atomic_copy
from tt_viz.io.errors import InputError
from tt_viz.io.outputs import (
    CONTACT_COLUMNS,
    ONLINE_PREDICTION_COLUMNS,
    contact_rows,
    online_prediction_rows,
    prediction_rows,
    write_metrics,
    write_predictions,
)
from tt_viz.io.tracks import Tracks, write_tracks
from tt_viz.learn.estimator import ToolTissueModel
from tt_viz.learn.selection import ModelSelection
from tt_viz.pipeline import run_pipeline
from tt_viz.records import Observer, RunResult, SessionInput, Settings
from tt_viz.report import summary_lines
from tt_viz.tissue.lift import contact_error
from tt_viz.tracking.base import PointTracker

if TYPE_CHECKING:
    from tt_viz.viz.observer import RecordingObserver

Echo = Callable[[str], object]
"""Where a line of text goes (the CLI: the summary to stdout)."""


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


def _shown(path: str) -> str:
    """``path`` relative to the working folder when it lies inside it, shell-quoted."""
    p = Path(path)
    try:
        p = p.relative_to(Path.cwd())
    except ValueError:
        pass
    return shlex.quote(str(p))


def command_to_paste(argv0: str) -> str:
    """The command that starts tt-viz the way ``argv0`` (a process's ``sys.argv[0]``) did:
    ``tt-viz`` when that name on PATH is this program, the script's path as it was typed
    otherwise (``.venv/bin/tt-viz``), ``PYTHON -m tt_viz`` when run as a module; shell-quoted."""
    arg = argv0
    prog = Path(arg)
    if prog.parent.name == "tt_viz" and prog.name in ("__main__.py", "cli.py"):
        return f"{_shown(sys.executable)} -m tt_viz"
    if prog.name in ("tt-viz", "tt-viz.exe"):
        found = shutil.which("tt-viz")
        if found is not None and prog.exists() and os.path.samefile(found, prog):
            return "tt-viz"
        return shlex.quote(arg)
    return "tt-viz"


class RunFolder:
    """Collects a run's files in a hidden temporary folder inside ``out`` and moves them into
    ``out`` at :meth:`commit`; :meth:`discard` removes them (and ``out`` itself when the run
    created it), so a failed run leaves the folder as it was."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.created = not out.exists()
        out.mkdir(parents=True, exist_ok=True)
        self.tmp = Path(tempfile.mkdtemp(prefix=".tt-viz-run.", dir=out))

    def commit(self) -> None:
        # tracks/ holds exactly this run's sessions: drop those an earlier run left there.
        if (self.tmp / "tracks").is_dir() and (self.out / "tracks").is_dir():
            for stale in (self.out / "tracks").rglob("*.npz"):
                if not (self.tmp / stale.relative_to(self.out)).exists():
                    stale.unlink()
        for item in sorted(self.tmp.rglob("*")):
            if item.is_file():
                dest = self.out / item.relative_to(self.tmp)
                dest.parent.mkdir(parents=True, exist_ok=True)
                item.replace(dest)
        shutil.rmtree(self.tmp, ignore_errors=True)

    def discard(self) -> None:
        shutil.rmtree(self.tmp, ignore_errors=True)
        if self.created:
            shutil.rmtree(self.out, ignore_errors=True)


def write_run_outputs(folder: Path, result: RunResult, *, tracks: bool = True) -> None:
    """``predictions.csv``, ``predictions_online.csv`` (with horizons), ``contact.csv`` (with
    sessions with depth), ``metrics.json`` and (with ``tracks``) ``tracks/<session>.npz`` of a
    run, into ``folder``."""
    rows = []
    for r in result.sessions:
        d, p = r.demonstration, r.prediction
        rows.extend(prediction_rows(r.name, d.frame, d.t, r.test, p.xy, p.angle, p.xy_std))
        if tracks:
            write_tracks(folder / "tracks" / f"{r.name}.npz", r.tracks)
    write_predictions(folder / "predictions.csv", rows)
    online = [
        row
        for r in result.sessions
        for k, (o, _) in r.online.items()
        for row in online_prediction_rows(
            r.name,
            r.demonstration.frame,
            r.demonstration.t,
            r.test,
            k,
            o.pose.xy,
            o.pose.angle,
            o.pose.xy_std,
        )
    ]
    if any(r.online for r in result.sessions):
        write_predictions(folder / "predictions_online.csv", online, ONLINE_PREDICTION_COLUMNS)
    contact = [
        row
        for r in result.sessions
        if (g := r.geometry) is not None
        for row in contact_rows(
            r.name,
            r.demonstration.frame,
            r.demonstration.t,
            r.test,
            g.distance,
            g.contact,
            g.tip,
            g.predicted_tip if g.predicted_tip is not None else np.full((g.n_frames, 3), np.nan),
            contact_error(g),
        )
    ]
    if any(r.geometry is not None for r in result.sessions):
        write_predictions(folder / "contact.csv", contact, CONTACT_COLUMNS)
    write_metrics(folder / "metrics.json", result.metrics)


def summary_text(
    result: RunResult, out: Path, extra_rrd: Path | None, command: str = "tt-viz"
) -> str:
    """The run summary for the terminal, then where the outputs are and the one command (with
    ``command``, the way tt-viz was started, and shell-quoted paths) that opens the recording."""
    online = isinstance(result.metrics.get("online"), dict)
    contact = any(r.geometry is not None for r in result.sessions)
    files = [
        ("predictions", out / "predictions.csv"),
        *([("online", out / "predictions_online.csv")] if online else []),
        *([("contact", out / "contact.csv")] if contact else []),
        ("metrics", out / "metrics.json"),
        ("tracks", f"{out / 'tracks'}/"),
    ]
    lines = ["tt-viz: done", "", *summary_lines(result, markdown=False)]
    lines += outputs_tail(files, out / "recording.rrd", extra_rrd, command)
    return "\n".join(lines)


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


def _open_observer(
    rrd: Path, *, spawn: bool, connect: str | None, names: Sequence[str], kinds: Sequence[str]
) -> RecordingObserver:
    from tt_viz.viz import open_recording

    return open_recording(
        save=rrd, spawn=spawn, connect=connect, sessions=names, frame_kinds=tuple(kinds)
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


def outputs_tail(
    files: Sequence[tuple[str, Path | str]], rrd: Path, extra_rrd: Path | None, command: str
) -> list[str]:
    """The end of a summary: ``files`` as ``(label, path)`` rows, the recording (and its copy
    ``extra_rrd``), then the one command that opens it (``command``: how tt-viz was started;
    paths shell-quoted)."""
    lines = ["", *(f"  {label:<12} {path}" for label, path in files), f"  {'recording':<12} {rrd}"]
    if extra_rrd is not None:
        lines.append(f"  {'':<12} {extra_rrd}")
    return [*lines, "", f"open it with: {command} replay {shlex.quote(str(rrd))}"]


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
        _open_observer, spawn=spawn, connect=connect, names=names, kinds=model.task_frames
    )
    status: Echo = (lambda line: None) if quiet else functools.partial(print, file=sys.stderr)
    with recorded_run(out, save, open_observer) as (folder, observer):
        result = run_pipeline(
            sessions,
            model,
            settings,
            observer=StageLines(observer, status, len(sessions)),
            tracker=landmark_tracker(quiet, point_tracker) if track else None,
            progress=progress_bars(quiet),
            selection=CountedSelection(selection, quiet) if selection is not None else None,
        )
        write_run_outputs(folder, result)
    echo(summary_text(result, out, save, command))
    return result
