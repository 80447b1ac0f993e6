"""``tt-viz replay``, ``inspect`` and ``compare``: recordings opened, read and compared."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from tt_viz.cli.options import (
    fail_on_input,
    main,
)
from tt_viz.io.outputs import json_safe

__all__ = [
    "compare",
    "inspect",
    "replay",
]


@main.command()
@click.argument("file", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--web", is_flag=True, help="Serve the web viewer on 127.0.0.1 instead.")
@click.option(
    "--port",
    "web_port",
    type=click.IntRange(1, 65535),
    default=None,
    help="Web viewer (HTTP) port, with --web [default: a free port].",
)
@click.option(
    "--grpc-port",
    type=click.IntRange(1, 65535),
    default=None,
    help="The recording's gRPC port the web viewer reads from, with --web [default: a free port].",
)
def replay(file: Path, web: bool, web_port: int | None, grpc_port: int | None) -> None:
    """Open a saved recording in the rerun viewer (the web viewer on 127.0.0.1 with --web or
    without a display; its URL goes to stdout; Ctrl-C stops it). Several replays can run at
    once."""
    from tt_viz.viz import RecordingError
    from tt_viz.viz import replay as replay_recording
    from tt_viz.viz.replay import PortInUseError

    try:
        replay_recording(
            file,
            web=web,
            web_port=web_port,
            grpc_port=grpc_port,
            echo=lambda m: click.echo(m, err=True),
            show_url=click.echo,
        )
    except RecordingError as err:
        fail_on_input(err)
    except PortInUseError as err:
        fail_on_input(f"{err} with {err.option}, or leave {err.option} out for a free one")
    except OSError as err:
        raise click.ClickException(" ".join(str(err).split())) from None


@main.command()
@click.argument("file", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output (every field).")
@click.option(
    "--entities", is_flag=True, help="Also list the entities: row counts, archetypes, times."
)
def inspect(file: Path, as_json: bool, entities: bool) -> None:
    """Headless summary of a recording: what it is (a finished run, a tissue-only recording,
    an unfinished run), its metrics and model, its timelines; --entities adds the entity
    table. Exit 2 for a missing, truncated or non-rrd file."""
    from tt_viz.viz import RecordingError, format_summary, inspect_recording

    try:
        summary = inspect_recording(file)
    except RecordingError as err:
        fail_on_input(err)
    if as_json:
        click.echo(json.dumps(json_safe(summary), indent=2))
    else:
        click.echo(format_summary(summary, entities=entities))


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
@click.option("--all", "every", is_flag=True, help="List every metric, not only those that differ.")
def compare(
    base: Path, new: Path, out: Path | None, fail_if_worse: float | None, every: bool
) -> None:
    """Compare two recordings' metrics: those that differ (--all: every one), and whether the
    runs' inputs differ (exit 1: a test error got worse; 2: unreadable input)."""
    from tt_viz.commands.compare import compare_recordings
    from tt_viz.viz import RecordingError

    try:
        result = compare_recordings(base, new, out=out, fail_if_worse=fail_if_worse, every=every)
    except RecordingError as err:
        fail_on_input(err)
    click.echo(result.text)
    if result.merged is not None:
        click.echo(f"merged recording: {result.merged}  (tt-viz replay {result.merged})")
    sys.exit(result.exit_code)
