"""The batch as a Dask task graph: per session a prepare task (tracking, regions, frames; frames
streamed inside it; a session an earlier batch left outputs of gets a key task first, hashing
its files, to tell whether they are current), once every training session is ready the fit task
(model selection's fold fits as tasks of their own), then per session a predict and a record
task, and a summary task for the batch's files. The cluster is :mod:`tt_viz.batch.cluster`'s.
"""

from __future__ import annotations

import sys
import time
import uuid
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

from tt_viz.batch import keys
from tt_viz.batch.cluster import BatchError, BatchResult
from tt_viz.batch.outputs import (
    KEY_FILE,
    has_outputs,
    is_complete,
    load_cached,
    remove_leftovers,
    session_dir,
    store_cached,
)
from tt_viz.batch.sources import BatchOptions, SessionSpec
from tt_viz.batch.summary import summary_task
from tt_viz.batch.tasks import (
    Failure,
    Fitted,
    Status,
    fit_task,
    key_task,
    predict_task,
    prepare_task,
    record_task,
    status,
    training_task,
)
from tt_viz.records import Echo

__all__ = [
    "RETRIES",
    "run_on",
]


RETRIES = 2
"""Reruns of a task that raised (a worker that dies has its tasks rerun by the scheduler)."""


def _has_bokeh() -> bool:
    try:
        import bokeh  # noqa: F401
    except ImportError:
        return False
    return True


def _bar(desc: str, total: int, quiet: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=f"{desc:<8}", unit="session", file=sys.stderr, disable=quiet)


def _wait(futures: Sequence[object], desc: str, quiet: bool, seconds: dict[str, float]) -> None:
    """Wait for ``futures`` with a progress bar (one step per finished task); the wall time
    from the previous stage's end goes into ``seconds[desc]``."""
    from distributed import as_completed

    if futures:
        with _bar(desc, len(futures), quiet) as bar:
            for _ in as_completed(list(futures)):
                bar.update(1)
    now = time.perf_counter()
    seconds[desc] = now - seconds.pop("_last", now)
    seconds["_last"] = now


def run_on(
    client,
    specs: Sequence[SessionSpec],
    options: BatchOptions,
    out: Path,
    *,
    force: bool = False,
    quiet: bool = False,
    echo: Echo = print,
) -> BatchResult:
    """The batch on ``client``'s cluster; see the module's docstring for the graph."""
    run_id = uuid.uuid4().hex[:8]
    out.mkdir(parents=True, exist_ok=True)
    remove_leftovers(out)
    dashboard = client.dashboard_link if _has_bokeh() else None
    n_workers = len(client.scheduler_info().get("workers", {}))
    echo(f"tt-viz batch: {len(specs)} sessions on {n_workers} Dask workers")
    echo(f"  dashboard: {dashboard or 'not served (the Dask dashboard needs bokeh)'}")
    split = {s.name: "test" if s.held_out else "train" for s in specs}
    errors: dict[str, str] = {}
    tasks: Counter[str] = Counter()
    seconds: dict[str, float] = {"_last": time.perf_counter()}

    def submit(stage: str, name: str, fn, *args):
        tasks[stage] += 1
        return client.submit(fn, *args, key=f"{stage}-{name}-{run_id}", retries=RETRIES)

    def statuses(futs: dict[str, object], stage: str) -> dict[str, Status]:
        got = dict(zip(futs, client.gather(client.map(status, list(futs.values()))), strict=True))
        for name, st in got.items():
            if st.error is not None:
                errors.setdefault(name, st.error)
            elif st.computed:
                tasks[f"{stage}_computed"] += 1
        return got

    # keys: the input key of each session an earlier batch left outputs or caches of (hashing
    # its files); a session new to ``out`` has its files hashed by its prepare task instead,
    # beside its tracking
    earlier = [s for s in specs if not force and has_outputs(session_dir(out, s.name))]
    key_futs = {s.name: submit("key", s.name, key_task, s, options) for s in earlier}
    _wait(list(key_futs.values()), "keys", quiet, seconds)
    input_keys: dict[str, str] = {}
    for name, k in zip(key_futs, client.gather(list(key_futs.values())), strict=True):
        if isinstance(k, Failure):
            errors[name] = k.message
        else:
            input_keys[name] = k
    ok = [s for s in specs if s.name not in errors]
    train = [s for s in ok if not s.held_out]

    def out_key(name: str, fitted_key: str) -> str:
        return keys.output_key(input_keys[name], fitted_key, options.horizons)

    fitted: Fitted | None = None
    if not force and all(s.name in input_keys for s in train):
        expected = keys.model_key(
            [(s.name, input_keys[s.name]) for s in train], options.model_fingerprint()
        )
        fitted = load_cached(out / "model.pkl", expected)
    if fitted is not None:
        need = [  # new to ``out`` (no key yet), or not complete under the current keys
            s
            for s in ok
            if s.name not in input_keys
            or not is_complete(session_dir(out, s.name), out_key(s.name, fitted.key))
        ]
    else:
        need = list(ok)
    # prepare: tracking, regions, frames (cached per session under its input key)
    prep_futs = {
        s.name: submit(
            "prepare", s.name, prepare_task, s, options, input_keys.get(s.name), out, force
        )
        for s in need
    }
    _wait(list(prep_futs.values()), "prepare", quiet, seconds)
    prep = statuses(prep_futs, "prepare")
    input_keys.update({n: st.key for n, st in prep.items() if st.key is not None})
    warned = tuple(dict.fromkeys(w for st in prep.values() for w in st.warnings))
    for w in warned:
        echo(f"warning: {w}")
    if fitted is None:
        ready = [s for s in train if s.name in prep and prep[s.name].error is None]
        if not ready:
            raise BatchError("no training session could be prepared: " + _first(errors), 1)
        regions = [prep[s.name].n_regions for s in ready]
        counts = Counter(regions)
        n_regions = max(counts, key=lambda n: (counts[n], -regions.index(n)))
        for s in ready:
            if prep[s.name].n_regions != n_regions:
                errors[s.name] = (
                    f"session {s.name!r} has {prep[s.name].n_regions} tissue regions, the other "
                    f"training sessions {n_regions}"
                )
        ready = [s for s in ready if s.name not in errors]
        actual = keys.model_key(
            [(s.name, input_keys[s.name]) for s in ready], options.model_fingerprint()
        )
        fitted = None if force else load_cached(out / "model.pkl", actual)
        if fitted is None:
            demo_futs = {
                s.name: submit("training", s.name, training_task, prep_futs[s.name]) for s in ready
            }
            fit_fut = submit(
                "fit", "model", fit_task, [demo_futs[s.name] for s in ready], options, actual
            )
            _wait([fit_fut], "fit", quiet, seconds)
            fitted = fit_fut.result()
            if isinstance(fitted, Failure):
                raise BatchError(f"the model could not be fitted: {fitted.message}", 1)
            store_cached(out / "model.pkl", actual, fitted)
        else:
            fit_fut = client.scatter(fitted)
    else:
        fit_fut = client.scatter(fitted)
    todo = [
        s
        for s in need
        if s.name not in errors
        and (force or not is_complete(session_dir(out, s.name), out_key(s.name, fitted.key)))
    ]
    if force:  # redone from scratch; a record task run twice then still writes once
        for s in todo:
            (session_dir(out, s.name) / KEY_FILE).unlink(missing_ok=True)
    # predict, then record: per session
    pred_futs = {
        s.name: submit("predict", s.name, predict_task, prep_futs[s.name], fit_fut, options, s)
        for s in todo
    }
    _wait(list(pred_futs.values()), "predict", quiet, seconds)
    statuses(pred_futs, "predict")
    rec_futs = {
        s.name: submit(
            "record",
            s.name,
            record_task,
            s,
            options,
            pred_futs[s.name],
            fit_fut,
            input_keys[s.name],
            out,
            prep_futs[s.name],
        )
        for s in todo
        if s.name not in errors
    }
    _wait(list(rec_futs.values()), "record", quiet, seconds)
    statuses(rec_futs, "record")
    sessions: dict[str, dict[str, object]] = {}
    items = []
    for s in specs:
        if s.name in errors:
            sessions[s.name] = {"split": split[s.name], "status": "failed", "error": errors[s.name]}
            continue
        done = s.name in rec_futs
        sessions[s.name] = {"split": split[s.name], "status": "done" if done else "skipped"}
        path = session_dir(out, s.name) / "result.pkl"
        items.append(pred_futs[s.name] if done else (path, out_key(s.name, fitted.key)))
    summary = submit("summary", "batch", summary_task, items, fit_fut, options, sessions, out)
    _wait([summary], "summary", quiet, seconds)
    metrics, sessions = summary.result()
    remove_leftovers(out)
    seconds.pop("_last")
    return BatchResult(sessions, dict(tasks), metrics, dashboard, n_workers, warned, seconds)


def _first(errors: dict[str, str]) -> str:
    return next(iter(errors.values()), "no training sessions")
