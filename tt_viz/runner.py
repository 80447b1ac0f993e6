"""What ``tt-viz run`` and ``tt-viz demo`` do once their options are read: choose the model and
its selection from the user's settings, run the pipeline with a progress bar and a recording, and
write the run's files into the output folder all at once (nothing is left there when a run
fails). Click-free: :mod:`tt_viz.cli` parses the options and calls :func:`execute`.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from tt_viz.interaction import ToolTissueModel
from tt_viz.io.atomic import atomic_copy
from tt_viz.io.outputs import (
    ONLINE_PREDICTION_COLUMNS,
    online_prediction_rows,
    prediction_rows,
    write_metrics,
    write_predictions,
)
from tt_viz.io.tracks import Tracks, write_tracks
from tt_viz.pipeline import Observer, RunResult, SessionInput, Settings, run_pipeline
from tt_viz.report import summary_lines
from tt_viz.selection import ModelSelection

Echo = Callable[[str], object]
"""Where status lines go (the CLI's stderr, or nowhere with ``--quiet``)."""


def model_and_selection(
    n_components: int | None,
    task_frames: tuple[str, ...] | None,
    scale: bool | None,
    select: bool,
) -> tuple[ToolTissueModel, ModelSelection | None]:
    """The model, and the selection that sets what the user did not fix (None: no selection).

    ``n_components``, ``task_frames`` and ``scale`` are the user's choices, None where left to
    the selection (or, with ``select`` False, to the defaults: 8 components, the tissue frame,
    no scale).
    """
    model = ToolTissueModel(
        n_components=n_components if n_components is not None else 8,
        task_frames=task_frames if task_frames is not None else ("tissue",),
        scale=bool(scale),
    )
    if not select:
        return model, None
    grid: dict[str, object] = {}
    if n_components is not None:
        grid["n_components"] = (n_components,)
    if task_frames is not None:
        kinds = task_frames
        both = [(kinds, False), (kinds, True)] if kinds != ("image",) else [(kinds, False)]
        grid["frame_sets"] = [(kinds, scale)] if scale is not None else both
    else:
        grid["fixed_scale"] = scale
    return model, ModelSelection(**grid)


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
            for stale in (self.out / "tracks").glob("*.npz"):
                if not (self.tmp / "tracks" / stale.name).exists():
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
    """``predictions.csv``, ``predictions_online.csv`` (with horizons), ``metrics.json`` and
    (with ``tracks``) ``tracks/<session>.npz`` of a run, into ``folder``."""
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
    write_metrics(folder / "metrics.json", result.metrics)


def summary_text(result: RunResult, out: Path, extra_rrd: Path | None) -> str:
    """The run summary for the terminal, then where the outputs are."""
    m = result.metrics
    lines = ["", "tt-viz: done", "", *summary_lines(result, markdown=False)]
    lines += [
        "",
        f"  predictions  {out / 'predictions.csv'}",
        *(
            [f"  online       {out / 'predictions_online.csv'}"]
            if isinstance(m.get("online"), dict)
            else []
        ),
        f"  metrics      {out / 'metrics.json'}",
        f"  tracks       {out / 'tracks'}/",
        f"  recording    {out / 'recording.rrd'}",
    ]
    if extra_rrd is not None:
        lines.append(f"               {extra_rrd}")
    lines += [
        "",
        f"  open it with:  tt-viz replay {out / 'recording.rrd'}   (add --web headless)",
        "",
    ]
    return "\n".join(lines)


def progress_bars(quiet: bool) -> Callable[[str, int], object]:
    """A tqdm progress bar on stderr per call ``(description, total)`` (hidden with ``quiet``)."""
    from tqdm import tqdm

    def make(description: str, total: int) -> tqdm:
        return tqdm(
            total=total, desc=description, unit="it", file=sys.stderr, disable=quiet, leave=False
        )

    return make


def landmark_tracker(quiet: bool) -> Callable[[SessionInput, NDArray[np.intp] | None], Tracks]:
    """Track landmarks from landmarks.json through the frames, with a progress bar; tool
    landmarks without a mask pose are filled within their split only."""
    from tqdm import tqdm

    from tt_viz.tracking import track_landmarks

    def track(session: SessionInput, segments: NDArray[np.intp] | None) -> Tracks:
        if session.iter_frames is None or session.n_frames is None:
            raise ValueError(f"session {session.name!r} has no frames to track")
        with tqdm(
            total=session.n_frames,
            desc=f"tracking {session.name}",
            unit="frame",
            file=sys.stderr,
            disable=quiet,
            leave=False,
        ) as bar:
            return track_landmarks(
                session.annotation,
                session.iter_frames,
                session.n_frames,
                session.iter_masks,
                progress=bar,
                segments=segments,
            )

    return track


def _open_observer(
    rrd: Path, spawn: bool, connect: str | None, names: Sequence[str], kinds: Sequence[str]
) -> Observer:
    from tt_viz.viz import open_recording

    return open_recording(
        save=rrd, spawn=spawn, connect=connect, sessions=names, frame_kinds=tuple(kinds)
    )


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
) -> RunResult:
    """Run the pipeline on ``sessions`` into ``out`` (the recording as ``out/recording.rrd``,
    copied to ``save`` too), then print the summary with ``echo``.

    Raises
    ------
    tt_viz.viz.ViewerError
        When the recording's sinks cannot be opened (e.g. no viewer to connect to).
    ValueError, InputError
        From the pipeline, on bad input; ``out`` is then left as it was.
    """
    folder = RunFolder(out)
    observer = None
    try:
        observer = _open_observer(
            folder.tmp / "recording.rrd",
            spawn,
            connect,
            [s.name for s in sessions],
            model.task_frames,
        )
        result = run_pipeline(
            sessions,
            model,
            settings,
            observer=observer,
            tracker=landmark_tracker(quiet) if track else None,
            progress=progress_bars(quiet),
            selection=selection,
        )
        observer.close()
        observer = None
        write_run_outputs(folder.tmp, result)
        folder.commit()
        if save is not None:
            atomic_copy(out / "recording.rrd", save)
    except BaseException:
        if observer is not None:
            observer.close()
        folder.discard()
        raise
    echo(summary_text(result, out, save))
    return result
