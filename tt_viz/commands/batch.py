"""What ``tt-viz batch`` does once its options are read (click-free: :mod:`tt_viz.cli` parses
them): resolve the sources, run the batch, print the sessions' table and the outputs, and give
the exit code (0 all done, 1 any session failed)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

from tt_viz.batch.cluster import BatchError, BatchResult, run_batch
from tt_viz.batch.sources import BatchOptions, scan_sources
from tt_viz.io.errors import InputError

__all__ = ["batch_command", "report_lines"]


def batch_command(
    sources: list[Path],
    tests: list[Path],
    out: Path,
    workers: int | None,
    scheduler: str | None,
    force: bool,
    echo: Callable[[str], object],
    report: Callable[[str], object],
    **options: object,
) -> int:
    """Run ``tt-viz batch``; ``options`` are :class:`BatchOptions`' fields (``task_frames`` as
    the comma-separated text of ``--task-frames``); returns the exit code. Status lines go to
    ``echo`` (silent with ``--quiet``), the summary of what was done to ``report``.

    Raises
    ------
    InputError
        Bad sources or options, nothing to test, no Dask, no scheduler at ``scheduler``.
    """
    if workers is not None and scheduler is not None:
        raise InputError("--workers starts a local cluster, --scheduler uses a running one")
    frames = options.pop("task_frames", None)
    if frames is not None:
        from tt_viz.learn.task_frames import check_task_frames

        names = tuple(k.strip() for k in str(frames).split(",") if k.strip())
        try:
            options["task_frames"] = check_task_frames(names)
        except ValueError:
            raise InputError(
                f"--task-frames: expected distinct names of tissue, image, region:J; got {frames!r}"
            ) from None
    opts = BatchOptions(**options)  # type: ignore[arg-type]
    from tt_viz.learn.choices import averaging

    averaging(opts.average, opts.no_average, opts.select)  # InputError before any work
    found = scan_sources(sources, tests)
    specs = found.specs
    if opts.test_frames is None and not any(s.held_out for s in specs):
        raise InputError(
            "nothing to test: give --test SESSION, --test-frames N or a manifest split 'test'"
        )
    quiet = bool(getattr(echo, "quiet", False))
    try:
        result = run_batch(
            specs,
            opts,
            out,
            workers=workers,
            scheduler=scheduler,
            force=force,
            quiet=quiet,
            echo=echo,
        )
    except BatchError as err:
        if err.code != 1:
            raise
        echo(f"Error: {err}")
        return 1
    for line in report_lines(result, out, found.ignored):
        report(line)
    return 1 if result.failed else 0


def report_lines(result: BatchResult, out: Path, ignored: Sequence[Path] = ()) -> list[str]:
    """The batch's summary for the terminal: one line per session, the folders passed over
    (``ignored``: no frames, video or ``landmarks.json``), the tasks run, the files."""
    lines = [
        "",
        "tt-viz batch: done" if not result.failed else "tt-viz batch: some sessions failed",
        "",
    ]
    width = max((len(n) for n in result.sessions), default=7)
    for name, s in result.sessions.items():
        if s["status"] == "failed":
            detail = f"Error: {s['error']}"
        else:
            px = s.get("test_position_px") if s["split"] == "test" else s.get("train_position_px")
            deg = s.get("test_angle_deg") if s["split"] == "test" else s.get("train_angle_deg")
            detail = "" if px is None else f"{s['split']} {px:.2f} px / {deg:.2f} deg"
        lines.append(f"  {name:<{width}}  {s['split']:<5}  {s['status']:<7}  {detail}".rstrip())
    if ignored:
        lines += [
            "",
            f"  ignored (no images/, video or landmarks.json): {', '.join(map(str, ignored))}",
        ]
    m = result.metrics or {}
    test = m.get("test") if isinstance(m.get("test"), dict) else None
    if test and test.get("position_px") is not None:
        lines += [
            "",
            f"  test: {test['position_px']:.2f} px / {test['angle_deg']:.2f} deg (all sessions)",
        ]
    ran = ", ".join(f"{k} {v}" for k, v in result.tasks.items() if not k.endswith("_computed"))
    took = ", ".join(f"{k} {v:.1f} s" for k, v in result.seconds.items())
    lines += [
        "",
        f"  tasks        {ran}",
        f"  time         {took}",
        f"  sessions     {out / 'sessions'}/NAME/ (tracks.npz, predictions.csv, recording.rrd)",
        f"  predictions  {out / 'predictions.csv'}",
        f"  metrics      {out / 'metrics.json'}",
        f"  summary      {out / 'summary.rrd'}   (tt-viz replay {out / 'summary.rrd'})",
        "",
    ]
    return lines
