"""The ``tt-viz`` command line (click). The only module that reads argv."""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

import click
import numpy as np
from numpy.typing import NDArray

from tt_viz.interaction import ToolTissueModel, check_frame_kinds
from tt_viz.io.atomic import atomic_copy
from tt_viz.io.errors import InputError
from tt_viz.io.outputs import (
    ONLINE_PREDICTION_COLUMNS,
    online_prediction_rows,
    prediction_rows,
    write_metrics,
    write_predictions,
)
from tt_viz.io.tracks import Tracks, write_tracks
from tt_viz.pipeline import Observer, RunResult, SessionInput, Settings, run_pipeline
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
        "--frames",
        "frame_kinds",
        default=None,
        help="Task frames, comma-separated from: tissue, image, region:J (region J, 0-based) "
        "(default: chosen by model selection; tissue with --no-select).",
    )(f)
    f = click.option(
        "--select/--no-select",
        default=True,
        show_default=True,
        help="Choose components, regularisation and task frames (one session: also the "
        "extrapolation rule) by held-out prediction error on the training data (--components, "
        "--frames, --scale fix their part).",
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


def _parse_frames(value: str) -> tuple[str, ...]:
    kinds = tuple(k.strip() for k in value.split(",") if k.strip())
    try:
        return check_frame_kinds(kinds)
    except ValueError:
        raise click.BadParameter(
            f"expected distinct names from tissue, image, region:J; got {value!r}",
            param_hint="--frames",
        ) from None


def _model_and_selection(
    n_components: int | None, frame_kinds: str | None, scale: bool | None, select: bool
) -> tuple[ToolTissueModel, ModelSelection | None]:
    """The model, and the selection that sets what the user did not fix (None: no selection)."""
    kinds = _parse_frames(frame_kinds) if frame_kinds is not None else None
    model = ToolTissueModel(
        n_components=n_components if n_components is not None else 8,
        frames=kinds if kinds is not None else ("tissue",),
        scale=bool(scale),
    )
    if not select:
        return model, None
    grid: dict[str, object] = {}
    if n_components is not None:
        grid["n_components"] = (n_components,)
    if kinds is not None:
        both = [(kinds, False), (kinds, True)] if kinds != ("image",) else [(kinds, False)]
        grid["frame_sets"] = [(kinds, scale)] if scale is not None else both
    else:
        grid["fixed_scale"] = scale
    return model, ModelSelection(**grid)


class _Outputs:
    """Collects the run's files in a temporary folder and moves them into OUT at the end."""

    def __init__(self, out: Path) -> None:
        self.out = out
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


def _open_observer(
    rrd: Path, spawn: bool, connect: str | None, names: Sequence[str], kinds: Sequence[str]
) -> Observer:
    from tt_viz.viz import ViewerError, open_recording

    try:
        return open_recording(
            save=rrd, spawn=spawn, connect=connect, sessions=names, frame_kinds=tuple(kinds)
        )
    except ViewerError as err:
        raise click.ClickException(str(err)) from None


def _write_outputs(tmp: Path, result: RunResult) -> None:
    rows = []
    for r in result.sessions:
        d = r.demonstration
        rows.extend(
            prediction_rows(
                r.name,
                d.frame,
                d.t,
                r.test,
                r.prediction.xy,
                r.prediction.angle,
                r.prediction.xy_std,
            )
        )
        write_tracks(tmp / "tracks" / f"{r.name}.npz", r.tracks)
    write_predictions(tmp / "predictions.csv", rows)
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
        write_predictions(tmp / "predictions_online.csv", online, ONLINE_PREDICTION_COLUMNS)
    write_metrics(tmp / "metrics.json", result.metrics)


def _fmt(v: object, unit: str) -> str:
    return "-" if v is None else f"{v:.2f}{unit}"


MAX_RANGES_SHOWN = 8
"""Frame ranges listed per unreliable region in the run summary (the rest are counted)."""


def _compact_ranges(ranges: Sequence[Sequence[int]]) -> str:
    """``[[5, 9], [12, 12]]`` as ``5-9, 12``; more than :data:`MAX_RANGES_SHOWN` are counted."""
    parts = [f"{a}" if a == b else f"{a}-{b}" for a, b in ranges[:MAX_RANGES_SHOWN]]
    if len(ranges) > MAX_RANGES_SHOWN:
        parts.append(f"+{len(ranges) - MAX_RANGES_SHOWN} more")
    return ", ".join(parts)


def _unreliable_lines(metrics: dict[str, object]) -> list[str]:
    """One line per (session, region) whose Gaussian was carried somewhere: where, how long."""
    lines: list[str] = []
    sessions = metrics.get("sessions", {})
    assert isinstance(sessions, dict)
    for name, s in sessions.items():
        tr = s.get("tracking", {})
        never = set(tr.get("regions_never_valid", []))
        need = tr.get("region_min_visible", {})
        for region, ranges in tr.get("region_carried_ranges", {}).items():
            if not ranges:
                continue
            n = tr["region_frames_carried"][region]
            if region in never:
                what = (
                    f"never {need.get(region, '?')} visible points: all {n} frames "
                    "(Gaussian of its points' estimates)"
                )
            else:
                word = "frame" if n == 1 else "frames"
                what = f"{word} {_compact_ranges(ranges)} ({n} of {s['frames']} carried)"
            lines.append(f"  {name} / {region}: {what}")
    if lines:
        lines.insert(0, "  unreliable regions (too few visible points; last Gaussian carried):")
        lines.insert(0, "")
    return lines


def _isotropic_lines(metrics: dict[str, object]) -> list[str]:
    """One line per session whose region layout is too isotropic for a PCA frame."""
    lines: list[str] = []
    sessions = metrics.get("sessions", {})
    assert isinstance(sessions, dict)
    for name, s in sessions.items():
        fc = s.get("frame_conditioning") or {}
        if fc.get("too_isotropic"):
            lines.append(
                f"  {name}: layout too isotropic for a PCA frame in {fc['fraction_below']:.0%} "
                f"of frames (conditioning median {fc['median']:.2f} < {fc['threshold']})"
            )
    return ["", *lines] if lines else []


def _online_lines(metrics: dict[str, object]) -> list[str]:
    """One line per online horizon: train and test errors, offline/online on test, fallbacks."""
    online = metrics.get("online")
    if not isinstance(online, dict):
        return []
    lines = [""]
    for k, h in online["horizons"].items():
        tr, te = h["train"], h["test"]
        ratio = h["offline_over_online"]["test"]
        fallback = tr["frames_fallback"] + te["frames_fallback"]
        lines.append(
            f"  online {k:>3} ahead  train {_fmt(tr['position_px'], ' px')} / "
            f"{_fmt(tr['angle_deg'], '°')}  test {_fmt(te['position_px'], ' px')} / "
            f"{_fmt(te['angle_deg'], '°')}  offline/online test "
            f"{'-' if ratio is None else f'{ratio:.2f}x'}  ({fallback} frames offline: "
            "too few poses seen)"
        )
    return lines


def _summary(result: RunResult, out: Path, extra_rrd: Path | None) -> str:
    m = result.metrics
    lines = ["", "tt-viz: done", ""]
    lines.append(f"  {'split':<8}{'frames':>8}{'position':>12}{'angle':>10}")
    for split in ("train", "test"):
        s = m[split]
        lines.append(
            f"  {split:<8}{s['frames']:>8}{_fmt(s['position_px'], ' px'):>12}"
            f"{_fmt(s['angle_deg'], '°'):>10}"
        )
    unseen = {split: m[split].get("frames_unseen", 0) for split in ("train", "test")}
    if any(unseen.values()):
        lines.append(
            f"  tool not seen (left out of EM and the errors): {unseen['train']} train, "
            f"{unseen['test']} test frames"
        )
    ratio = m["test"].get("position_ratio")
    if ratio is not None:
        lines.append(f"  test/train position error: {ratio:.2f}x")
    lines += _online_lines(m)
    ext = m.get("extrapolation") or {}
    n_ext = (ext.get("frames") or {}).get("test", 0)
    if n_ext:
        lo, hi = ext["training_time_range"]
        lines.append(
            f"  {n_ext} test frames lie outside the training times t in [{lo:.3f}, {hi:.3f}]: "
            f"their predictions are extrapolations ({ext['rule']} rule)"
        )
    if result.selection is not None:
        lines += ["", *(f"  {line}" for line in result.selection.table_lines())]
    lines += _unreliable_lines(m)
    lines += _isotropic_lines(m)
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
) -> RunResult:
    outputs = _Outputs(out)
    observer = None
    try:
        observer = _open_observer(
            outputs.tmp / "recording.rrd",
            spawn,
            connect,
            [s.name for s in sessions],
            model.frames,
        )
        result = run_pipeline(
            sessions,
            model,
            settings,
            observer=observer,
            tracker=_tracker(echo.quiet) if track else None,
            progress=_progress_factory(echo.quiet),
            selection=selection,
        )
        observer.close()
        observer = None
        _write_outputs(outputs.tmp, result)
        outputs.commit()
        if save is not None:
            atomic_copy(out / "recording.rrd", save)
    except BaseException:
        if observer is not None:
            observer.close()
        outputs.discard()
        raise
    echo(_summary(result, out, save))
    return result


def _progress_factory(quiet: bool) -> Callable[[str, int], object]:
    from tqdm import tqdm

    def make(description: str, total: int) -> tqdm:
        return tqdm(
            total=total, desc=description, unit="it", file=sys.stderr, disable=quiet, leave=False
        )

    return make


def _tracker(quiet: bool) -> Callable[[SessionInput, NDArray[np.intp] | None], Tracks]:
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
@click.option("--frames", "n_frames", type=click.IntRange(10, 2000), default=156, show_default=True)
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
    n_frames: int,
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
    from tt_viz.synthetic import make_demonstrations

    echo = _Echo(quiet)
    echo(f"tt-viz demo: {n_sessions} synthetic sessions x {n_frames} frames (seed {seed})")
    scenes = make_demonstrations(n_sessions, n_frames=n_frames, seed=seed)
    sessions = [
        SessionInput.from_scene(s, held_out=i == n_sessions - 1, exact_tracks=gt_tracks)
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
    frame_kinds: str | None,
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
    model, selection = _model_and_selection(n_components, frame_kinds, scale, select)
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
        click.echo(json.dumps(summary, indent=2, default=_json_default))
    else:
        click.echo(format_summary(summary))


def _json_default(obj: object) -> object:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


if __name__ == "__main__":  # pragma: no cover
    main()
