"""``tt-viz annotate``: the page on which the expert places and labels the landmarks."""

from __future__ import annotations

from pathlib import Path

import click

from tt_viz.cli.options import fail_on_input, main
from tt_viz.io.errors import InputError

__all__ = [
    "annotate",
]


@main.command()
@click.argument("session", type=click.Path(file_okay=False, path_type=Path))
@click.option(
    "--frame",
    type=click.IntRange(0, None),
    default=None,
    help="Frame to open on (default: the annotated frame of an existing landmarks.json, else 0).",
)
@click.option(
    "--port",
    type=click.IntRange(0, 65535),
    default=0,
    show_default=True,
    help="Port on 127.0.0.1 (0: a free one).",
)
def annotate(session: Path, frame: int | None, port: int) -> None:
    """Serve a page on 127.0.0.1 to place and label SESSION's landmarks; Ctrl-C stops it.

    Saving writes SESSION/landmarks.json, checked as run checks it, and keeps the previous file
    as landmarks.json.bak."""
    from tt_viz.annotate import open_workspace, serve
    from tt_viz.annotate.workspace import other_frame_warning

    try:
        ws = open_workspace(session)
        if frame is not None and frame >= ws.n_frames:
            raise InputError(
                f"{session}: --frame {frame} is past the last frame ({ws.n_frames - 1})"
            )
        if frame is not None:
            warning = other_frame_warning(ws, frame)
            if warning is not None:
                click.echo(f"warning: {warning}", err=True)
        serve(ws, port=port, frame=frame, echo=click.echo)
    except InputError as err:
        fail_on_input(err)
    except OSError as err:
        fail_on_input(f"cannot serve on 127.0.0.1:{port} ({err.strerror or err})")
