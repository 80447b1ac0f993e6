"""The ``tt-viz`` command line (click). The only module that reads argv."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click
import numpy as np

from tt_viz.interaction import ToolTissueModel, check_task_frames
from tt_viz.io.errors import InputError
from tt_viz.io.tracks import write_tracks
from tt_viz.pipeline import SessionInput, Settings
from tt_viz.report import json_safe
from tt_viz.runner import execute, model_and_selection
from tt_viz.selection import ModelSelection


class _Echo:
    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet

    def __call__(self, message: str = "") -> None:
        if not self.quiet:
            click.echo(message, err=True)


def _recording_options(f):
    f = click.option(
        "--connect",
        metavar="URL",
        default=None,
        help="Stream to a viewer already running (e.g. rerun+http://127.0.0.1:9876/proxy).",
    )(f)
    f = click.option("--spawn", is_flag=True, help="Open a viewer and stream while computing.")(f)
    f = click.option(
        "--save",
        type=click.Path(dir_okay=False, path_type=Path),
        default=None,
        help="Also save the recording here (e.g. recordings/run.rrd).",
    )(f)
    return f


def _model_options(f):
    f = click.option(
        "--components",
        "n_components",
        type=click.IntRange(1, 200),
        default=None,
        help="TP-GMM components (default: chosen by model selection; 8 with --no-select).",
    )(f)
    f = click.option(
        "--task-frames",
        "task_frames",
        default=None,
        help="Task frames, comma-separated from: tissue, image, region:J (region J, 0-based) "
        "(default: chosen by model selection; tissue with --no-select).",
    )(f)
    f = _deprecated_alias("--frames", "task_frames_old", "--task-frames")(f)
    f = click.option(
        "--select/--no-select",
        default=True,
        show_default=True,
        help="Choose components, regularisation and task frames (one session: also the "
        "extrapolation rule) by held-out prediction error on the training data (--components, "
        "--task-frames, --scale fix their part).",
    )(f)
    f = click.option(
        "--clusters",
        "n_clusters",
        type=click.IntRange(1, 100),
        default=None,
        help="Automatic regions for tissue landmarks that have no expert 'cluster'.",
    )(f)
    f = click.option(
        "--scale/--no-scale",
        default=None,
        help="Scale the tissue frame with the tissue's spread (similarity, not SE(2)) "
        "(default: chosen by model selection; off with --no-select).",
    )(f)
    f = click.option("--quiet", "-q", is_flag=True, help="No status output.")(f)
    return f


def _deprecated_alias(old: str, dest: str, new: str, **kwargs: object):
    """A hidden option ``old`` kept for one release beside its new name ``new``: read it with
    :func:`_renamed`, which warns."""
    return click.option(old, dest, default=None, hidden=True, help=f"Deprecated: {new}.", **kwargs)


def _renamed(new_value, old_value, old: str, new: str):
    """The value of an option renamed from ``old`` to ``new`` (the new name wins when both are
    given); warns on stderr when the old name is used."""
    if old_value is None:
        return new_value
    click.echo(
        f"warning: {old} is deprecated and will be removed in the next release; use {new}",
        err=True,
    )
    if new_value is not None and new_value != old_value:
        raise click.UsageError(f"{old} and {new} name the same option; give only {new}")
    return old_value


def _parse_task_frames(value: str) -> tuple[str, ...]:
    kinds = tuple(k.strip() for k in value.split(",") if k.strip())
    try:
        return check_task_frames(kinds)
    except ValueError:
        raise click.BadParameter(
            f"expected distinct names from tissue, image, region:J; got {value!r}",
            param_hint="--task-frames",
        ) from None


def _execute(
    sessions: list[SessionInput],
    model: ToolTissueModel,
    settings: Settings,
    out: Path,
    save: Path | None,
    spawn: bool,
    connect: str | None,
    echo: _Echo,
    track: bool = False,
    selection: ModelSelection | None = None,
) -> None:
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
            echo=echo,
            quiet=echo.quiet,
            track=track,
            selection=selection,
        )
    except ViewerError as err:
        raise click.ClickException(str(err)) from None


def _fail_on_input(err: Exception) -> None:
    click.echo(f"Error: {err}", err=True)
    sys.exit(2)


@click.group()
@click.version_option(package_name="tt-viz")
def main() -> None:
    """tt-viz: visual debugger for learning tool-tissue interaction from surgical video."""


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
    "--n-frames", "n_frames", type=click.IntRange(10, 2000), default=None, help="[default: 156]"
)
@_deprecated_alias("--frames", "n_frames_old", "--n-frames", type=click.IntRange(10, 2000))
@click.option("--seed", type=int, default=0, show_default=True)
@click.option(
    "--components", "n_components", type=click.IntRange(1, 200), default=8, show_default=True
)
@click.option(
    "--gt-tracks", is_flag=True, help="Use the scenes' exact tracks instead of tracking them."
)
@click.option("--quiet", "-q", is_flag=True, help="No status output.")
@_recording_options
def demo(
    out: Path,
    n_sessions: int,
    n_frames: int | None,
    n_frames_old: int | None,
    seed: int,
    n_components: int,
    gt_tracks: bool,
    quiet: bool,
    save: Path | None,
    spawn: bool,
    connect: str | None,
) -> None:
    """Run the whole pipeline on synthetic sessions made on the fly (the last one held out).

    The landmarks are tracked through the rendered frames (Lucas-Kanade with the tool masks),
    as for a real session, unless --gt-tracks is given.
    """
    from tt_viz.synthetic import make_demonstrations, session_input

    n_frames = _renamed(n_frames, n_frames_old, "--frames", "--n-frames") or 156
    echo = _Echo(quiet)
    echo(f"tt-viz demo: {n_sessions} synthetic sessions x {n_frames} frames (seed {seed})")
    scenes = make_demonstrations(n_sessions, n_frames=n_frames, seed=seed)
    sessions = [
        session_input(s, held_out=i == n_sessions - 1, exact_tracks=gt_tracks)
        for i, s in enumerate(scenes)
    ]
    model = ToolTissueModel(n_components=n_components)
    _execute(sessions, model, Settings(), out, save, spawn, connect, echo, track=not gt_tracks)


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
    help="A held-out session (repeatable).",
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
@_model_options
@_recording_options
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
    task_frames_old: str | None,
    select: bool,
    n_clusters: int | None,
    scale: bool | None,
    quiet: bool,
    save: Path | None,
    spawn: bool,
    connect: str | None,
) -> None:
    """Fit on SESSION folders and predict every frame; write predictions, metrics, recording."""
    from tt_viz.io.session import load_session

    echo = _Echo(quiet)
    task_frames = _renamed(task_frames, task_frames_old, "--frames", "--task-frames")
    kinds = _parse_task_frames(task_frames) if task_frames is not None else None
    model, selection = model_and_selection(n_components, kinds, scale, select)
    if not test_sessions and test_frames is None:
        raise click.UsageError("nothing to test: give --test SESSION or --test-frames N")
    if video is not None and len(sessions) + len(test_sessions) != 1:
        raise click.UsageError("--video takes the frames of a single session")
    inputs: list[SessionInput] = []
    try:
        for path, held_out in [(p, False) for p in sessions] + [(p, True) for p in test_sessions]:
            s = load_session(path, video=video)
            tracks = s.read_tracks() if use_tracks else None
            if test_frames is not None and not held_out and test_frames >= s.n_frames:
                raise InputError(
                    f"{path}: --test-frames {test_frames} needs more frames than the "
                    f"session's {s.n_frames}"
                )
            inputs.append(SessionInput.from_session(s, held_out=held_out, tracks=tracks))
        settings = Settings(
            test_frames=test_frames, n_clusters=n_clusters, horizons=tuple(horizons)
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
        )
    except InputError as err:
        _fail_on_input(err)
    except ValueError as err:
        raise click.ClickException(str(err)) from None


@main.command("import-tracks")
@click.argument("file", type=click.Path(dir_okay=False, path_type=Path))
@click.option(
    "--format",
    "fmt",
    type=click.Choice(["locotrack", "tapir", "cotracker", "cluster-csv"]),
    required=True,
    help="The tracker that wrote FILE (its array layout and query convention); cluster-csv: the "
    "CSV of the LocoTrack click-to-cluster front end.",
)
@click.option(
    "--session",
    "session_dir",
    type=click.Path(file_okay=False, path_type=Path),
    required=True,
    help="The session whose landmarks.json the points belong to.",
)
@click.option(
    "--match",
    type=click.Choice(["auto", "ids", "queries", "order"]),
    default="auto",
    show_default=True,
    help="How imported points are matched to the landmarks (cluster-csv: always by position).",
)
@click.option(
    "--tolerance",
    type=click.FloatRange(0, None, min_open=True),
    default=3.0,
    show_default=True,
    help="Largest distance (px) between a landmark and its imported point on the annotated "
    "frame: for matching by position and for the check after every matching.",
)
@click.option(
    "--video-size",
    default=None,
    metavar="WxH",
    help="Size of the video the tracker saw (e.g. 256x256), to rescale to the frames.",
)
@click.option(
    "--tool-tracks",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="cluster-csv: a tracks.npz with the tool landmarks (e.g. OUT/tracks/SESSION.npz of a "
    "tt-viz run); the CSV holds tissue points only.",
)
@click.option(
    "--out",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Where to write tracks.npz (default: SESSION/tracks.npz).",
)
@click.option("--quiet", "-q", is_flag=True, help="No status output.")
def import_tracks_command(
    file: Path,
    fmt: str,
    session_dir: Path,
    match: str,
    tolerance: float,
    video_size: str | None,
    tool_tracks: Path | None,
    out: Path | None,
    quiet: bool,
) -> None:
    """Bring LocoTrack / TAPIR / CoTracker output (or the cluster-CSV front end's) in as a
    session's tracks.npz."""
    import shlex

    from tt_viz.io.atomic import atomic_destination
    from tt_viz.io.cluster_csv import import_cluster_csv
    from tt_viz.io.importers import import_tracks
    from tt_viz.io.landmarks import write_landmarks
    from tt_viz.io.session import load_session
    from tt_viz.io.tracks import read_tracks

    size = None
    if video_size is not None:
        try:
            w, h = (float(v) for v in video_size.lower().split("x"))
        except ValueError:
            raise click.BadParameter(
                f"expected WxH such as 256x256, got {video_size!r}", param_hint="--video-size"
            ) from None
        size = (w, h)
    if tool_tracks is not None and fmt != "cluster-csv":
        raise click.BadParameter("only with --format cluster-csv", param_hint="--tool-tracks")
    echo = _Echo(quiet)
    notes: list[str] = []
    try:
        s = load_session(session_dir)
        dest = out if out is not None else session_dir / "tracks.npz"
        if fmt == "cluster-csv":
            res = import_cluster_csv(
                file,
                s.annotation,
                tolerance=tolerance,
                video_size=size,
                frame_size=s.size,
                n_frames=s.n_frames,
                tool_tracks=None if tool_tracks is None else read_tracks(tool_tracks),
            )
            tracks = res.tracks
            write_tracks(dest, tracks)
            if res.new_clusters:
                landmarks = s.path / "landmarks.json"
                with atomic_destination(landmarks, suffix=".json") as tmp:
                    write_landmarks(tmp, res.annotated(s.annotation))
                names = sorted(set(res.clusters.values()))
                notes.append(f"wrote the file's clusters {names} into {landmarks} as the regions")
            if res.dropped:
                notes.append(
                    f"left out {len(res.dropped)} point(s) of {file} matched to no landmark: "
                    f"{list(res.dropped[:5])}"
                )
        else:
            tracks = import_tracks(
                file,
                fmt,
                s.annotation,
                match=match,
                tolerance=tolerance,
                video_size=size,
                frame_size=s.size,
                n_frames=s.n_frames,
            )
            write_tracks(dest, tracks)
    except InputError as err:
        _fail_on_input(err)
    n_vis = float(tracks.visible.mean())
    echo(
        f"wrote {dest}: {tracks.xy.shape[1]} landmarks x {tracks.n_frames} frames "
        f"({100 * n_vis:.1f}% visible)"
    )
    for note in notes:
        echo(note)
    session_tracks = session_dir / "tracks.npz"
    run = f"tt-viz run {shlex.quote(str(session_dir))} --use-tracks"
    if dest.resolve() != session_tracks.resolve():  # run --use-tracks reads SESSION/tracks.npz
        run = f"cp {shlex.quote(str(dest))} {shlex.quote(str(session_tracks))} && {run}"
    echo(f"use it with: {run}")


def _parse_size(value: str, hint: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter(
            f"expected WxH such as 1280x1024, got {value!r}", param_hint=hint
        ) from None
    if w <= 0 or h <= 0:
        raise click.BadParameter(f"expected a positive size, got {value!r}", param_hint=hint)
    return w, h


def _score_table(scores: dict, header: str) -> str:
    def num(v: object, fmt: str) -> str:
        return "-" if v is None else format(v, fmt)

    rows = [
        ("points", str(scores["n_points"])),
        ("label frames", str(scores["n_frames"])),
        ("visible pairs", str(scores["n_pairs"])),
        ("median error", num(scores["median_px"], ".2f") + " px"),
        ("p95 error", num(scores["p95_px"], ".2f") + " px"),
        ("mean error", num(scores["mean_px"], ".2f") + " px"),
    ]
    rows += [(f"within {d} px", num(v, ".3f")) for d, v in scores["within"].items()]
    rows += [
        ("delta_avg", num(scores["delta_avg"], ".3f")),
        ("average Jaccard", num(scores["average_jaccard"], ".3f")),
        ("visible recall", num(scores["visible_recall"], ".3f")),
        ("occlusion recall", num(scores["occlusion_recall"], ".3f")),
        ("occlusion accuracy", num(scores["occlusion_accuracy"], ".3f")),
    ]
    return "\n".join([header, *(f"  {k:<20}{v:>12}" for k, v in rows)])


@main.command("score-tracks")
@click.argument(
    "tracks_file", metavar="TRACKS.npz", type=click.Path(dir_okay=False, path_type=Path)
)
@click.argument(
    "label_files", metavar="LABELS...", nargs=-1, required=True, type=click.Path(path_type=Path)
)
@click.option(
    "--format",
    "fmt",
    type=click.Choice(["stir", "tapvid"]),
    required=True,
    help="stir: start and end JSON files (or the start file, the end file beside it); "
    "tapvid: one .npz or TAP-Vid pickle.",
)
@click.option(
    "--size",
    default=None,
    metavar="WxH",
    help="Frame size of the tracks, to scale TAP-Vid's normalised points (default: its video).",
)
@click.option("--sequence", default=None, help="The sequence / video when the labels hold several.")
@click.option(
    "--match",
    type=click.Choice(["order", "nearest"]),
    default=None,
    help="Label points to track points: by order, or nearest on each label point's first "
    "visible frame (default: nearest for stir, order for tapvid).",
)
@click.option(
    "--tolerance",
    type=click.FloatRange(0, None, min_open=True),
    default=3.0,
    show_default=True,
    help="Largest label-to-track distance (px) when matching by nearest.",
)
@click.option(
    "--query-frame",
    default="first",
    show_default=True,
    metavar="first|none|K",
    help="Frame left out of the scores: each label point's first visible frame (the query "
    "frame, error 0 by construction), none, or frame K.",
)
@click.option("--json", "as_json", is_flag=True, help="Print the scores as JSON.")
def score_tracks_command(
    tracks_file: Path,
    label_files: tuple[Path, ...],
    fmt: str,
    size: str | None,
    sequence: str | None,
    match: str | None,
    tolerance: float,
    query_frame: str,
    as_json: bool,
) -> None:
    """Score TRACKS.npz against STIR or TAP-Vid labels (end-point error, STIR delta_avg, ...)."""
    from tt_viz.io.labels import read_stir_labels, read_tapvid_labels
    from tt_viz.io.tracks import read_tracks
    from tt_viz.tracking.metrics import match_points, score_tracks

    frame_size = _parse_size(size, "--size") if size is not None else None
    if fmt == "stir" and frame_size is not None:
        raise click.UsageError("--size is for --format tapvid (STIR labels are in pixels)")
    if fmt == "tapvid" and len(label_files) != 1:
        raise click.UsageError(f"--format tapvid takes one LABELS file, got {len(label_files)}")
    if query_frame not in ("first", "none"):
        try:
            fixed_query = int(query_frame)
        except ValueError:
            raise click.BadParameter(
                f"expected first, none or a frame number, got {query_frame!r}",
                param_hint="--query-frame",
            ) from None
    source = str(label_files[0])
    try:
        tracks = read_tracks(tracks_file)
        if fmt == "stir":
            labels = read_stir_labels(label_files, n_frames=tracks.n_frames, sequence=sequence)
        else:
            labels = read_tapvid_labels(label_files[0], size=frame_size, sequence=sequence)
        if labels.frames.max() >= tracks.n_frames:
            raise InputError(
                f"{source}: labels reach frame {int(labels.frames.max())}, the tracks in "
                f"{tracks_file} have {tracks.n_frames} frames"
            )
        # The label points to match: all (paired), or those on the first label frame (STIR).
        ref = np.arange(labels.n_points) if labels.paired else np.flatnonzero(labels.visible[0])
        method = match or ("nearest" if fmt == "stir" else "order")
        try:
            order = match_points(
                tracks.xy,
                labels.xy[:, ref],
                labels.visible[:, ref],
                frames=labels.frames,
                method=method,
                tolerance=tolerance,
            )
        except ValueError as err:
            raise InputError(f"{source}: {err} (tracks: {tracks_file})") from None
        if query_frame == "first":
            exclude = labels.frames[labels.visible[:, ref].argmax(axis=0)]
        elif query_frame == "none":
            exclude = None
        else:
            exclude = fixed_query
        scores = score_tracks(
            tracks.xy[:, order],
            tracks.visible[:, order],
            labels.xy if not labels.paired else labels.xy[:, ref],
            labels.visible if not labels.paired else labels.visible[:, ref],
            frames=labels.frames,
            exclude_frame=exclude,
            nearest=not labels.paired,
        ).as_dict()
    except InputError as err:
        _fail_on_input(err)
    if as_json:
        click.echo(json.dumps(scores, indent=2))
        return
    what = f"sequence {labels.sequence!r}" if labels.sequence is not None else source
    click.echo(
        _score_table(
            scores,
            f"score-tracks: {tracks_file} against {fmt} labels ({what}), match by {method}",
        )
    )


@main.command()
@click.argument("sources", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True)
@click.option("--test", "tests", multiple=True, type=click.Path(path_type=Path), help="Held out.")
@click.option("--test-frames", type=click.IntRange(1, None), help="As for run.")
@click.option("--use-tracks", is_flag=True, help="Use each session's tracks.npz, not tracking.")
@click.option("--horizon", "horizons", multiple=True, type=click.IntRange(1, None))
@click.option("--workers", type=click.IntRange(1, 1024), help="[default: the machine's cores]")
@click.option("--scheduler", metavar="ADDRESS", help="A running cluster (tcp://HOST:PORT).")
@click.option("--force", is_flag=True, help="Redo sessions whose outputs are current.")
@_model_options
def batch(sources, tests, out, workers, scheduler, force, quiet, task_frames_old, **options):
    """Many sessions on Dask: SOURCE is a session folder, a folder of them or a manifest."""
    from tt_viz.batch.command import batch_command

    try:  # exit 1: a session failed; 2: bad input or no scheduler
        args = (list(sources), list(tests), out, workers, scheduler, force, _Echo(quiet))
        sys.exit(batch_command(*args, **options))
    except InputError as err:
        _fail_on_input(err)


@main.command()
@click.argument("file", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--web", is_flag=True, help="Serve the web viewer on 127.0.0.1 instead.")
@click.option(
    "--port",
    "web_port",
    type=click.IntRange(1, 65535),
    default=9090,
    show_default=True,
    help="Web viewer port (with --web).",
)
def replay(file: Path, web: bool, web_port: int) -> None:
    """Open a saved recording in the rerun viewer."""
    from tt_viz.viz import RecordingError
    from tt_viz.viz import replay as replay_recording

    try:
        replay_recording(file, web=web, web_port=web_port, echo=lambda m: click.echo(m, err=True))
    except RecordingError as err:
        _fail_on_input(err)


@main.command()
@click.argument("file", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def inspect(file: Path, as_json: bool) -> None:
    """Headless summary of a recording: entities, row counts, timelines, metrics."""
    from tt_viz.viz import RecordingError, format_summary, inspect_recording

    try:
        summary = inspect_recording(file)
    except RecordingError as err:
        click.echo(f"Error: {err}", err=True)
        sys.exit(1)
    if as_json:
        click.echo(json.dumps(json_safe(summary), indent=2))
    else:
        click.echo(format_summary(summary))


@main.command()
@click.argument("base", type=click.Path(dir_okay=False, path_type=Path))
@click.argument("new", type=click.Path(dir_okay=False, path_type=Path))
@click.option(
    "--out",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Also write a recording with both runs side by side (base/ and new/).",
)
@click.option(
    "--fail-if-worse",
    type=click.FloatRange(min=0),
    default=None,
    metavar="PCT",
    help="Exit 1 when a test error of NEW is more than PCT percent above BASE's.",
)
def compare(base: Path, new: Path, out: Path | None, fail_if_worse: float | None) -> None:
    """Compare two recordings' metrics (exit 1: a test error got worse; 2: unreadable input)."""
    from tt_viz.viz import RecordingError
    from tt_viz.viz.compare import compare_recordings

    try:
        result = compare_recordings(base, new, out=out, fail_if_worse=fail_if_worse)
    except RecordingError as err:
        _fail_on_input(err)
    click.echo(result.text)
    if result.merged is not None:
        click.echo(f"merged recording: {result.merged}  (tt-viz replay {result.merged})")
    sys.exit(result.exit_code)


if __name__ == "__main__":  # pragma: no cover
    main()
