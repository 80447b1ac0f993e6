"""``tt-viz batch``: many sessions on Dask, from one machine to a cluster."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from tt_viz.cli.options import Echo, depth_options, fail_on_input, main, model_options
from tt_viz.io.errors import InputError

__all__ = [
    "batch",
]


@main.command()
@click.argument("sources", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True)
@click.option("--test", "tests", multiple=True, type=click.Path(path_type=Path), help="Held out.")
@click.option("--test-frames", type=click.IntRange(1, None), help="As for run.")
@click.option("--use-tracks", is_flag=True, help="Use each session's tracks.npz, not tracking.")
@click.option("--horizon", "horizons", multiple=True, type=click.IntRange(1, None))
@click.option(
    "--workers", type=click.IntRange(1, 1024), help="[default: the cores this process may use]"
)
@click.option("--scheduler", metavar="ADDRESS", help="A running cluster (tcp://HOST:PORT).")
@click.option("--force", is_flag=True, help="Redo sessions whose outputs are current.")
@model_options
@depth_options
def batch(sources, tests, out, workers, scheduler, force, quiet, **options):
    """Many sessions on Dask: SOURCE is a session folder, a folder of them or a manifest."""
    from tt_viz.commands.batch import batch_command

    try:  # exit 1: a session failed; 2: bad input or no scheduler
        args = (list(sources), list(tests), out, workers, scheduler, force, Echo(quiet))
        sys.exit(batch_command(*args, report=click.echo, **options))
    except InputError as err:
        fail_on_input(err)
