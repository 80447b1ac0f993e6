"""The batch as a Dask task graph: per session a key task (content hashes), a prepare task
(tracking, regions, frames; frames streamed inside it), once every training session is ready the
fit task (model selection's fold fits as tasks of their own), then per session a predict and a
record task, and a summary task for the batch's files. Dask (``distributed``) is imported here
only, when a batch runs: ``pip install "tt-viz[batch]"``.

Without a scheduler address a :class:`distributed.LocalCluster` of worker processes is started
and stopped at the end (Ctrl-C too); with one, the running cluster's workers do the work: they
need tt-viz installed and the session folders and ``--out`` at the same paths.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import time
import uuid
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path

from tt_viz.batch import keys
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
from tt_viz.io.errors import InputError

Echo = Callable[[str], object]
RETRIES = 2
"""Reruns of a task that raised (a worker that dies has its tasks rerun by the scheduler)."""


class BatchError(InputError):
    """The batch could not run: one line for the user, and the exit code (2: no Dask or no
    scheduler; 1: no model, as every training session failed)."""

    def __init__(self, message: str, code: int = 2) -> None:
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class BatchResult:
    """What a batch did: each session's ``split``, ``status`` (``done``, ``skipped`` or
    ``failed``) and ``error``; the tasks run per stage; the batch's metrics (None when no
    session got through), the dashboard's address, the number of workers, the preparation's
    warnings, and the wall time of each stage in seconds (from the end of the one before:
    ``keys``, ``prepare``, ``fit``, ``predict``, ``record``, ``summary``)."""

    sessions: dict[str, dict[str, object]]
    tasks: dict[str, int]
    metrics: dict[str, object] | None = None
    dashboard: str | None = None
    workers: int = 0
    warnings: tuple[str, ...] = field(default=())
    seconds: dict[str, float] = field(default_factory=dict)

    @property
    def failed(self) -> list[str]:
        return [n for n, s in self.sessions.items() if s["status"] == "failed"]


def _has_bokeh() -> bool:
    try:
        import bokeh  # noqa: F401
    except ImportError:
        return False
    return True


SPAWN_ENVIRON = "distributed.nanny.pre-spawn-environ"
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def worker_settings(n_workers: int, cores: int | None = None) -> dict[str, object]:
    """Dask settings for a LocalCluster of ``n_workers`` worker processes on ``cores`` cores
    (default: the machine's), where Dask's defaults cost a batch time (measured with
    ``benchmarks/bench_batch.py``): ``cores // n_workers`` threads each (at least 1) for the
    numerical libraries, not Dask's 1 (one worker on two cores fitted on one); glibc's own memory
    trimming, not ``MALLOC_TRIM_THRESHOLD_=65536`` (which turned every frame-sized array into a
    fresh mapping: 45x the page faults, 40 % more CPU time to prepare a session); and no
    statistical profiler sampling the workers' stacks every 10 ms (16 % more CPU time; the
    dashboard's Profile page stays empty). Variables set in the user's environment still win."""
    threads = str(max(1, (cores or os.cpu_count() or 1) // max(1, n_workers)))
    return {
        f"{SPAWN_ENVIRON}.MALLOC_TRIM_THRESHOLD_": None,
        **{f"{SPAWN_ENVIRON}.{k}": threads for k in THREAD_VARIABLES},
        "distributed.worker.profile.enabled": False,
    }


@contextmanager
def connect(workers: int | None, scheduler: str | None) -> Iterator[object]:
    """A Dask client: on the scheduler at ``scheduler``, or on a LocalCluster of ``workers``
    processes (default: the machine's cores), one thread each, closed on the way out."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise BatchError(
            'tt-viz batch needs Dask\'s distributed scheduler: pip install "tt-viz[batch]"'
        ) from None
    if scheduler is not None:
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError, ValueError) as err:
            raise BatchError(f"cannot reach the Dask scheduler at {scheduler}: {err}") from None
        try:
            yield client
        finally:
            client.close()
        return
    import dask

    cluster = None
    n = workers or os.cpu_count() or 1
    with _environ_kept():
        try:
            with _sigint_deferred(), dask.config.set(worker_settings(n)):
                # a Ctrl-C while it starts stops it once it has started
                cluster = LocalCluster(
                    n_workers=n,
                    threads_per_worker=1,
                    processes=True,
                    dashboard_address=":0",
                    silence_logs=logging.CRITICAL,
                )
            client = Client(cluster)
            try:
                yield client
            finally:
                client.close()
        finally:
            if cluster is not None:
                cluster.close()


@contextmanager
def _environ_kept() -> Iterator[None]:
    """Undo, on the way out, what Dask's nannies write into this process's environment before
    spawning a worker (so the next cluster's workers see the user's environment, not ours)."""
    names = ("MALLOC_TRIM_THRESHOLD_", "PYTHONHASHSEED", *THREAD_VARIABLES)
    kept = {k: os.environ.get(k) for k in names}
    try:
        yield
    finally:
        for k, v in kept.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@contextmanager
def _sigint_deferred() -> Iterator[None]:
    """Hold SIGINT back inside the block (main thread only) and raise KeyboardInterrupt after
    it when one came."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got: list[int] = []
    old = signal.signal(signal.SIGINT, lambda signum, frame: got.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
    if got:
        raise KeyboardInterrupt


def run_batch(
    specs: Sequence[SessionSpec],
    options: BatchOptions,
    out: Path,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    force: bool = False,
    quiet: bool = False,
    echo: Echo = print,
) -> BatchResult:
    """Run the batch on a new LocalCluster or a running scheduler (see :func:`connect`); its
    ``seconds`` start with ``start``, the time to start the cluster or reach the scheduler."""
    t0 = time.perf_counter()
    with _sigint_restored(), connect(workers, scheduler) as client:
        start = time.perf_counter() - t0
        result = run_on(client, specs, options, out, force=force, quiet=quiet, echo=echo)
        return replace(result, seconds={"start": start, **result.seconds})


@contextmanager
def _sigint_restored() -> Iterator[None]:
    """Ctrl-C raises KeyboardInterrupt inside the block (main thread only), even when the
    process was started with SIGINT ignored (a shell script's background job inherits that)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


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
        need = [
            s for s in ok if not is_complete(session_dir(out, s.name), out_key(s.name, fitted.key))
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
