"""The ``tt-viz`` command group and what its commands share: options, parsing, one-line errors.

The command line loads in a fraction of a second: the pipeline's modules (scikit-learn among
them) are imported by the commands that run them, not here."""

from __future__ import annotations

import functools
import sys
import warnings
from pathlib import Path

import click
import numpy as np

from tt_viz.io.errors import InputError
from tt_viz.tissue.lift import CONTACT_THRESHOLD_MM

__all__ = [
    "CLUSTERS_HELP",
    "FOLDER",
    "QUIET_HELP",
    "Echo",
    "command_name",
    "contact_option",
    "depth_options",
    "fail_on_input",
    "main",
    "model_options",
    "parse_size",
    "parse_task_frames",
    "recording_options",
    "tracker_options",
]


QUIET_HELP = "No progress or status lines on stderr (the summary still goes to stdout)."


def command_name() -> str:
    """How this process was started, as a command to paste
    (:func:`tt_viz.report.command_to_paste`)."""
    from tt_viz.report import command_to_paste

    return command_to_paste(sys.argv[0] if sys.argv else "")


class Echo:
    """Status lines on stderr, none with ``--quiet``."""

    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet

    def __call__(self, message: str = "") -> None:
        if not self.quiet:
            click.echo(message, err=True)


def recording_options(f):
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


FOLDER = click.Path(file_okay=False, path_type=Path)
CLUSTERS_HELP = "Automatic regions for tissue landmarks that have no expert 'cluster'."


def tracker_options(f):
    """--tracker and a torch tracker's settings; the command gets ``tracking`` instead."""

    @functools.wraps(f)
    def wrapper(*args, tracker, device, window, overlap, model_size, **kwargs):
        from tt_viz.tracking.choice import choose_tracker

        try:
            tracking = choose_tracker(tracker, device, window or None, overlap, model_size)
        except InputError as err:
            fail_on_input(err)
        return f(*args, tracking=tracking, **kwargs)

    for name, d, t, h in [
        ("--model-size", "256x256", str, "WxH the torch model sees, or frame: the frame size."),
        ("--overlap", 8, click.IntRange(1, None), "Frames shared by consecutive torch windows."),
        ("--window", 64, click.IntRange(0, None), "Frames per torch call (0: the whole video)."),
        ("--device", "cpu", str, "Where a torch tracker runs: cpu, cuda or cuda:N."),
        ("--tracker", "lk", str, "lk (Lucas-Kanade) or torch:CHECKPOINT[:locotrack|cotracker]."),
    ]:
        wrapper = click.option(name, default=d, type=t, show_default=True, help=h)(wrapper)
    return wrapper


def model_options(f):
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
    f = click.option(
        "--select/--no-select",
        default=True,
        show_default=True,
        help="Choose components, regularisation and task frames (one session: also the "
        "extrapolation rule) by held-out prediction error on the training data (--components, "
        "--task-frames, --scale fix their part).",
    )(f)
    f = click.option(
        "--no-average",
        is_flag=True,
        help="The chosen model alone, not averaged (see --average).",
    )(f)
    f = click.option(
        "--average",
        type=click.FloatRange(0.0, None),
        default=None,
        metavar="W",
        help="Average the chosen model with every other task-frame set whose selection score "
        "is within W of the best (Occam's window; see docs/model.md) "
        "[default: 0.3 with --select].",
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
    f = click.option("--quiet", "-q", is_flag=True, help=QUIET_HELP)(f)
    return f


def _millimetres(ctx: click.Context, param: click.Parameter, value: str) -> float:
    """A length option's value: a finite number > 0, else one line and exit 2."""
    try:
        number = float(value)
    except ValueError:
        number = float("nan")
    if not (np.isfinite(number) and number > 0):
        fail_on_input(f"--{param.name.replace('_', '-')} must be a number > 0, got {value!r}")
    return number


def contact_option(f):
    """--contact-threshold (mm), for sessions with depth."""
    return click.option(
        "--contact-threshold",
        metavar="MM",
        default=str(CONTACT_THRESHOLD_MM),
        show_default=True,
        callback=_millimetres,
        help="Sessions with depth: the tool tip touches the tissue below this distance (mm) "
        "from its surface.",
    )(f)


def depth_options(f):
    """--depth-scale and --contact-threshold, for sessions with depth/ and poses_bounds.npy."""
    f = contact_option(f)
    f = click.option(
        "--depth-scale",
        metavar="MM",
        default="1",
        show_default=True,
        callback=_millimetres,
        help="Millimetres per stored value of the depth/ maps (EndoNeRF: 1; tt-viz's synthetic "
        "sessions: 0.01).",
    )(f)
    return f


def parse_task_frames(value: str) -> tuple[str, ...]:
    from tt_viz.learn.task_frames import check_task_frames

    names = tuple(k.strip() for k in value.split(",") if k.strip())
    try:
        return check_task_frames(names)
    except ValueError:
        raise click.BadParameter(
            f"expected distinct names from tissue, image, region:J; got {value!r}",
            param_hint="--task-frames",
        ) from None


def parse_size(value: str, hint: str, number: type = int) -> tuple:
    """``WxH`` as two positive numbers of type ``number`` (int, or float for a model's size)."""
    try:
        w, h = (number(v) for v in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter(
            f"expected WxH such as 1280x1024, got {value!r}", param_hint=hint
        ) from None
    if w <= 0 or h <= 0:
        raise click.BadParameter(f"expected a positive size, got {value!r}", param_hint=hint)
    return w, h


def fail_on_input(err: Exception | str) -> None:
    """Exit 2 with one line: the user's input or options are wrong."""
    message = " ".join(str(err).split())
    click.echo(f"Error: {message}", err=True)
    sys.exit(2)


@click.group()
@click.version_option(package_name="tt-viz")
def main() -> None:
    """tt-viz: visual debugger for learning tool-tissue interaction from surgical video."""
    warnings.formatwarning = _one_line_warning


def _one_line_warning(message, category, filename, lineno, line=None) -> str:
    """Warnings as the command line shows them (on stderr): one line, ``warning: <message>``."""
    return f"warning: {message}\n"
