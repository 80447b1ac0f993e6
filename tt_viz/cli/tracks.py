"""``tt-viz import-tracks`` and ``score-tracks``: tracks made elsewhere; tracks against labels."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import click

from tt_viz.cli.options import (
    Echo,
    command_name,
    fail_on_input,
    main,
    parse_size,
)
from tt_viz.io.errors import InputError

__all__ = [
    "import_tracks_command",
    "score_tracks_command",
]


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

    from tt_viz.commands.import_tracks import import_into_session

    size = None
    if video_size is not None:
        size = parse_size(video_size, "--video-size", float)
    if tool_tracks is not None and fmt != "cluster-csv":
        raise click.BadParameter("only with --format cluster-csv", param_hint="--tool-tracks")
    echo = Echo(quiet)
    try:
        report = import_into_session(
            file,
            fmt,
            session_dir,
            match=match,
            tolerance=tolerance,
            video_size=size,
            tool_tracks=tool_tracks,
            out=out,
        )
    except InputError as err:
        fail_on_input(err)
    dest, tracks, notes = report.dest, report.tracks, report.notes
    n_vis = float(tracks.visible.mean())
    echo(
        f"wrote {dest}: {tracks.xy.shape[1]} landmarks x {tracks.n_frames} frames "
        f"({100 * n_vis:.1f}% visible)"
    )
    for note in notes:
        echo(note)
    session_tracks = session_dir / "tracks.npz"
    run = f"{command_name()} run {shlex.quote(str(session_dir))} --use-tracks"
    if dest.resolve() != session_tracks.resolve():  # run --use-tracks reads SESSION/tracks.npz
        run = f"cp {shlex.quote(str(dest))} {shlex.quote(str(session_tracks))} && {run}"
    echo(f"use it with: {run}")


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
    from tt_viz.commands.score_tracks import score_against_labels, score_table

    frame_size = parse_size(size, "--size") if size is not None else None
    if fmt == "stir" and frame_size is not None:
        raise click.UsageError("--size is for --format tapvid (STIR labels are in pixels)")
    if fmt == "tapvid" and len(label_files) != 1:
        raise click.UsageError(f"--format tapvid takes one LABELS file, got {len(label_files)}")
    query: str | int = query_frame
    if query_frame not in ("first", "none"):
        try:
            query = int(query_frame)
        except ValueError:
            raise click.BadParameter(
                f"expected first, none or a frame number, got {query_frame!r}",
                param_hint="--query-frame",
            ) from None
    try:
        res = score_against_labels(
            tracks_file,
            label_files,
            fmt,
            frame_size=frame_size,
            sequence=sequence,
            match=match,
            tolerance=tolerance,
            query=query,
        )
    except InputError as err:
        fail_on_input(err)
    if as_json:
        click.echo(json.dumps(res.scores, indent=2))
        return
    header = f"score-tracks: {tracks_file} against {fmt} labels ({res.what}), match by {res.method}"
    click.echo(score_table(res.scores, header))
