"""``tt-viz demo``, ``run`` and ``track``: the pipeline on sessions."""

from __future__ import annotations

import dataclasses
import shlex
from pathlib import Path
from typing import TYPE_CHECKING

import click

from tt_viz.cli.options import (
    CLUSTERS_HELP,
    FOLDER,
    QUIET_HELP,
    Echo,
    command_name,
    contact_option,
    depth_options,
    fail_on_input,
    main,
    model_options,
    parse_task_frames,
    recording_options,
    tracker_options,
)
from tt_viz.io.errors import InputError
from tt_viz.tissue.lift import GeometrySettings

if TYPE_CHECKING:
    from tt_viz.learn.estimator import ToolTissueModel
    from tt_viz.learn.selection import ModelSelection
    from tt_viz.records import SessionInput, Settings
    from tt_viz.tracking.choice import Tracking


__all__ = [
    "demo",
    "run",
    "track",
]


def _execute(
    sessions: list[SessionInput],
    model: ToolTissueModel,
    settings: Settings,
    out: Path,
    save: Path | None,
    spawn: bool,
    connect: str | None,
    echo: Echo,
    track: bool = False,
    selection: ModelSelection | None = None,
    tracking: Tracking | None = None,
) -> None:
    from tt_viz.commands.run import execute
    from tt_viz.learn.candidates import SelectionError
    from tt_viz.learn.estimator import TooFewFramesError
    from tt_viz.viz import ViewerError

    try:
        execute(
            sessions,
            model,
            settings,
            out,
            save=save,
            spawn=spawn,
            connect=connect,
            echo=click.echo,
            quiet=echo.quiet,
            track=track,
            selection=selection,
            point_tracker=tracking.tracker if tracking is not None else None,
            command=command_name(),
        )
    except ViewerError as err:
        raise click.ClickException(str(err)) from None
    except TooFewFramesError as err:
        fail_on_input(
            f"{err.n_frames} training frames with the tool seen are fewer than --components "
            f"{err.n_components}: give a smaller --components, or hold out fewer frames"
        )
    except SelectionError as err:
        fail_on_input(
            f"{err}; fix the model with --components and --task-frames, or turn the selection "
            "off with --no-select"
        )
    except ValueError as err:  # InputError included: the sessions or options given
        fail_on_input(err)
    except OSError as err:  # e.g. an --out or --save that cannot be written
        where = f"{err.filename}: " if err.filename else ""
        fail_on_input(f"{where}cannot write ({err.strerror or err})")


@main.command()
@click.option(
    "--out",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("out/demo"),
    show_default=True,
    help="Output folder.",
)
@click.option("--sessions", "n_sessions", type=click.IntRange(2, 20), default=5, show_default=True)
@click.option(
    "--n-frames", "n_frames", type=click.IntRange(10, 2000), default=156, show_default=True
)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option(
    "--components", "n_components", type=click.IntRange(1, 200), default=8, show_default=True
)
@click.option(
    "--gt-tracks", is_flag=True, help="Use the scenes' exact tracks instead of tracking them."
)
@click.option(
    "--depth",
    type=click.Choice(["held-out", "all", "none"]),
    default="held-out",
    show_default=True,
    help="Sessions given the scene's depth maps and camera (3D view, contact): the held-out "
    "one, all, or none.",
)
@click.option(
    "--write-sessions",
    "sessions_dir",
    type=FOLDER,
    default=None,
    metavar="DIR",
    help="Also write the synthetic sessions as session folders into DIR/<name>/ (frames, masks, "
    "landmarks.json, tracks.npz; depth where the demo gives it) to try run, track or annotate on.",
)
@contact_option
@click.option("--quiet", "-q", is_flag=True, help=QUIET_HELP)
@recording_options
@tracker_options
def demo(
    out: Path,
    n_sessions: int,
    n_frames: int,
    seed: int,
    n_components: int,
    gt_tracks: bool,
    depth: str,
    sessions_dir: Path | None,
    contact_threshold: float,
    quiet: bool,
    save: Path | None,
    spawn: bool,
    connect: str | None,
    tracking: Tracking,
) -> None:
    """Run the whole pipeline on synthetic sessions made on the fly (the last one held out).

    The landmarks are tracked through the rendered frames (Lucas-Kanade with the tool masks),
    as for a real session, unless --gt-tracks is given. The held-out session has depth maps
    and a camera (its 3D view and the tool's contact with the tissue) unless --depth says
    otherwise.
    """
    from tt_viz.learn.estimator import ToolTissueModel
    from tt_viz.records import Settings
    from tt_viz.synthetic import make_demonstrations, scene_depth, session_input

    if gt_tracks and tracking.tracker is not None:
        raise click.UsageError("--tracker tracks the frames; --gt-tracks uses exact tracks")
    echo = Echo(quiet)
    echo(f"tt-viz demo: {n_sessions} synthetic sessions x {n_frames} frames (seed {seed})")
    scenes = make_demonstrations(n_sessions, n_frames=n_frames, seed=seed)
    sessions, depths = [], []
    for i, s in enumerate(scenes):
        held_out = i == n_sessions - 1
        session = session_input(s, held_out=held_out, exact_tracks=gt_tracks)
        d = None
        if depth == "all" or (depth == "held-out" and held_out):
            d = scene_depth(s)  # in millimetres: no depth scale
            session = dataclasses.replace(session, iter_depth=d.iter_depth, camera=d.camera)
        sessions.append(session)
        depths.append(d)
    folders = []
    if sessions_dir is not None:
        folders = _write_sessions(scenes, depths, sessions_dir, echo)
    model = ToolTissueModel(n_components=n_components)
    settings = Settings(geometry=GeometrySettings(contact_threshold=contact_threshold), seed=seed)
    _execute(
        sessions, model, settings, out, save, spawn, connect, echo, not gt_tracks, None, tracking
    )
    if folders:
        names = [shlex.quote(str(f)) for f in folders]
        scale = " --depth-scale 0.01" if any(d is not None for d in depths) else ""
        click.echo(
            f"\nsession folders: {', '.join(names)}\n"
            f"run them with: {command_name()} run {' '.join(names[:-1])} --test {names[-1]}{scale}"
        )


def _write_sessions(scenes, depths, folder: Path, echo: Echo) -> list[Path]:
    """The demo's sessions as session folders under ``folder`` (depth where the demo gives
    it, stored as tt-viz's synthetic sessions store it: 0.01 mm per value)."""
    from tt_viz.synthetic import write_session

    written = []
    for s, d in zip(scenes, depths, strict=True):
        echo(f"writing {folder / s.name}/ ({s.n_frames} frames{', depth' if d else ''})")
        try:
            written.append(write_session(s, folder / s.name, depth=d))
        except OSError as err:
            where = f"{err.filename}: " if err.filename else f"{folder / s.name}: "
            fail_on_input(f"{where}cannot write the session ({err.strerror or err})")
    return written


@main.command()
@click.argument(
    "sessions",
    nargs=-1,
    required=True,
    type=click.Path(exists=False, file_okay=False, path_type=Path),
)
@click.option(
    "--test",
    "test_sessions",
    multiple=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="A held-out session: a folder, or the name of a SESSION given (repeatable).",
)
@click.option(
    "--test-frames",
    type=click.IntRange(1, None),
    default=None,
    help="Hold out the last N frames of each training session (the paper: 28 of 156).",
)
@click.option("--use-tracks", is_flag=True, help="Use each session's tracks.npz, not tracking.")
@click.option(
    "--horizon",
    "horizons",
    multiple=True,
    type=click.IntRange(1, None),
    help="Also predict online, K frames ahead of the tool poses seen (repeatable): "
    "OUT/predictions_online.csv.",
)
@click.option(
    "--video",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Take the (single) session's frames from this video file instead of images/.",
)
@click.option(
    "--out",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("out/run"),
    show_default=True,
    help="Output folder.",
)
@model_options
@depth_options
@recording_options
@tracker_options
def run(
    sessions: tuple[Path, ...],
    test_sessions: tuple[Path, ...],
    test_frames: int | None,
    use_tracks: bool,
    horizons: tuple[int, ...],
    video: Path | None,
    out: Path,
    n_components: int | None,
    task_frames: str | None,
    select: bool,
    average: float | None,
    no_average: bool,
    n_clusters: int | None,
    scale: bool | None,
    quiet: bool,
    depth_scale: float,
    contact_threshold: float,
    save: Path | None,
    spawn: bool,
    connect: str | None,
    tracking: Tracking,
) -> None:
    """Fit on SESSION folders and predict every frame; write predictions, metrics, recording.

    Sessions are named by their folder's name, or where two share one, by the shortest end of
    their paths that tells them apart (day1/s1, day2/s1). Progress and status go to stderr;
    the summary, with the command that opens the recording, to stdout.
    """
    from tt_viz.commands.run import split_sessions
    from tt_viz.io.session import load_session, session_names
    from tt_viz.learn.choices import model_and_selection
    from tt_viz.records import SessionInput, Settings

    echo = Echo(quiet)
    try:  # the folders first: a missing one is the first thing to say
        given = split_sessions(sessions, test_sessions)
    except InputError as err:
        fail_on_input(err)
    frames = parse_task_frames(task_frames) if task_frames is not None else None
    try:
        model, selection = model_and_selection(
            n_components, frames, scale, select, average, no_average
        )
    except InputError as err:
        raise click.UsageError(str(err)) from None
    if not test_sessions and test_frames is None:
        raise click.UsageError("nothing to test: give --test SESSION or --test-frames N")
    if video is not None and len(given) != 1:
        raise click.UsageError("--video takes the frames of a single session")
    if use_tracks and tracking.tracker is not None:
        raise click.UsageError("--tracker tracks the landmarks; --use-tracks reads tracks.npz")
    inputs: list[SessionInput] = []
    try:
        names = session_names([p for p, _ in given])
        for (path, held_out), name in zip(given, names, strict=True):
            s = load_session(path, video=video, depth_scale=depth_scale)
            tracks = s.read_tracks() if use_tracks else None
            if test_frames is not None and not held_out and test_frames >= s.n_frames:
                raise InputError(
                    f"{path}: --test-frames {test_frames} needs more frames than the "
                    f"session's {s.n_frames}"
                )
            session = SessionInput.from_session(s, held_out=held_out, tracks=tracks)
            inputs.append(dataclasses.replace(session, name=name))
    except InputError as err:
        fail_on_input(err)
    settings = Settings(
        test_frames=test_frames,
        n_clusters=n_clusters,
        horizons=tuple(horizons),
        geometry=GeometrySettings(contact_threshold=contact_threshold),
    )
    _execute(
        inputs,
        model,
        settings,
        out,
        save,
        spawn,
        connect,
        echo,
        track=not use_tracks,
        selection=selection,
        tracking=tracking,
    )


@main.command()
@click.argument("session", type=FOLDER)
@click.option("--video", type=click.Path(dir_okay=False, path_type=Path), help="Frames from FILE.")
@click.option(
    "--crop",
    metavar="left|right|x,y,w,h",
    help="Crop every frame (and mask) before tracking: the left or right half of a side-by-side "
    "stereo frame, or w x h pixels at x,y; landmarks.json is in the cropped image's pixels.",
)
@click.option("--clusters", "n_clusters", type=click.IntRange(1, 100), help=CLUSTERS_HELP)
@click.option("--out", type=FOLDER, default=Path("out/track"), help="Output folder: out/track.")
@click.option("--quiet", "-q", is_flag=True, help="No status output.")
@recording_options
@tracker_options
def track(
    session: Path,
    video: Path | None,
    crop: str | None,
    n_clusters: int | None,
    out: Path,
    quiet: bool,
    save: Path | None,
    spawn: bool,
    connect: str | None,
    tracking: Tracking,
) -> None:
    """Tissue only, no tool needed: track SESSION's landmarks, group the tissue ones in regions,
    build the tissue reference frame; write OUT/tracks/SESSION.npz, OUT/tissue.json (visible
    fractions, regions, frames carried, frame conditioning) and OUT/recording.rrd."""
    from tt_viz.commands.track import execute_track, load_tissue_session
    from tt_viz.records import Settings
    from tt_viz.viz import ViewerError

    echo = Echo(quiet)
    try:
        s, cut = load_tissue_session(session, video=video, crop=crop, n_clusters=n_clusters)
        settings = Settings(n_clusters=n_clusters)
        execute_track(
            s, settings, out, save, spawn, connect, echo, quiet, tracking, cut, command_name(),
            report=click.echo,
        )  # fmt: skip
    except ViewerError as err:
        raise click.ClickException(str(err)) from None
    except (InputError, ValueError) as err:  # also regions that cannot be formed
        fail_on_input(err)
