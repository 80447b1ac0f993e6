"""The batch's own files: ``DIR/predictions.csv`` (and ``predictions_online.csv``),
``DIR/metrics.json`` and ``DIR/summary.rrd``, from every session that got through, in the batch's
order (training sessions, then held-out ones), with the same functions as ``tt-viz run``."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from tt_viz.batch.outputs import load_cached, sessions_table
from tt_viz.batch.sources import BatchOptions
from tt_viz.batch.tasks import Fitted
from tt_viz.io.atomic import RunFolder, atomic_write_text
from tt_viz.io.outputs import metrics_json
from tt_viz.metrics import run_metrics
from tt_viz.records import RunResult, SessionResult
from tt_viz.report import write_run_outputs

__all__ = [
    "SESSION_FIELDS",
    "summary_task",
]


SESSION_FIELDS = ("test_position_px", "test_angle_deg", "train_position_px", "train_angle_deg")


def summary_task(
    items: Sequence[SessionResult | tuple[Path, str]],
    fitted: Fitted,
    options: BatchOptions,
    sessions: dict[str, dict[str, object]],
    out: Path,
) -> tuple[dict[str, object] | None, dict[str, dict[str, object]]]:
    """Write the batch's files; ``items`` are the sessions' results or, for sessions skipped
    as current, ``(result.pkl, output key)`` to read them from. ``sessions`` (each one's split
    and status) goes into ``metrics["batch"]`` with the errors per session; returns the metrics
    (None when no session got through) and ``sessions`` with their errors."""
    from tt_viz.viz.log_batch import record_summary

    results = []
    for item in items:
        r = load_cached(*item) if isinstance(item, tuple) else item
        if r is None:
            raise RuntimeError(f"{item[0]}: missing or stale result cache")
        results.append(r)
    sessions = {name: dict(s) for name, s in sessions.items()}
    failed = [n for n, s in sessions.items() if s["status"] == "failed"]
    if not results:
        atomic_write_text(out / "metrics.json", metrics_json({"batch": _block(sessions, failed)}))
        return None, sessions
    metrics = run_metrics(
        results, fitted.model, options.settings(), online=fitted.online, selection=fitted.selection
    )
    per = metrics["sessions"]
    assert isinstance(per, dict)
    for name, m in per.items():
        sessions[name].update({k: m[k] for k in SESSION_FIELDS})
    metrics["batch"] = _block(sessions, failed)
    folder = RunFolder(out)
    try:
        run = RunResult(tuple(results), fitted.model, metrics, fitted.selection)
        write_run_outputs(folder.tmp, run, tracks=False)
        record_summary(
            folder.tmp / "summary.rrd",
            results,
            fitted.model,
            metrics,
            sessions_table(sessions),
            fitted.selection,
        )
        folder.commit()
    except BaseException:
        folder.discard()
        raise
    return metrics, sessions


def _block(sessions: dict[str, dict[str, object]], failed: list[str]) -> dict[str, object]:
    """metrics.json's ``batch``: every session's split, status, errors or error message."""
    return {"sessions": sessions, "failed": failed}
