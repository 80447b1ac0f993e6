"""The cluster a batch runs on, and what the batch did (:class:`BatchResult`): a
:class:`distributed.LocalCluster` of worker processes, started and stopped here (Ctrl-C too),
or a running scheduler's. Light to import: the task graph's modules (:mod:`tt_viz.batch.graph`,
the pipeline) load on a thread while the cluster starts. Dask (``distributed``) is imported
only when a batch runs: ``pip install "tt-viz[batch]"``.

With a scheduler address, the running cluster's workers do the work: they need tt-viz installed
and the session folders and ``--out`` at the same paths.
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

from tt_viz.batch.sources import BatchOptions, SessionSpec
from tt_viz.io.errors import InputError

if TYPE_CHECKING:
    from tt_viz.records import Echo

__all__ = [
    "PRELOAD",
    "SPAWN_ENVIRON",
    "THREAD_VARIABLES",
    "BatchError",
    "BatchResult",
    "connect",
    "run_batch",
    "usable_cores",
    "worker_settings",
]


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


SPAWN_ENVIRON = "distributed.nanny.pre-spawn-environ"
THREAD_VARIABLES = (
    "OMP_NUM_THREADS",
    "MKL_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "OPENCV_FOR_THREADS_NUM",
)
"""The thread pools sized per worker: OpenMP's, the BLAS libraries' and OpenCV's own."""
PRELOAD = ("tt_viz.batch.tasks", "tt_viz.viz.log_batch")
"""The modules a local cluster's workers import as they start: the tasks' and the recording's."""


def usable_cores() -> int:
    """The cores this process may run on: the machine's, fewer where its CPU affinity
    (``taskset``, a batch scheduler's allocation) or a cgroup quota (a container) limits it, as
    Dask counts them (:func:`dask.system.cpu_count`), without importing Dask (``tt-viz run``
    sizes its fit pool by it too)."""
    count = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    count = count or 1
    quota = _cgroup_quota()
    return max(1, min(count, quota)) if quota else count


def _cgroup_quota() -> int | None:
    """The cgroup's CPU quota in cores (rounded up), None where none is set (or not Linux)."""
    if not sys.platform.startswith("linux"):
        return None
    files = [
        (f"/sys/fs/cgroup/{d}/cpu.cfs_quota_us", f"/sys/fs/cgroup/{d}/cpu.cfs_period_us")
        for d in ("cpuacct,cpu", "cpu,cpuacct")
    ]
    for quota_file, period_file in files:  # cgroup v1
        with contextlib.suppress(OSError, ValueError):
            with open(quota_file) as q, open(period_file) as p:
                quota, period = int(q.read()), int(p.read())
            return math.ceil(quota / period) if quota > 0 and period > 0 else None
    with contextlib.suppress(OSError, ValueError):  # cgroup v2
        with open("/proc/self/cgroup") as f:
            group = f.read().strip().split(":")[-1].rstrip("/")
        with open(f"/sys/fs/cgroup{group}/cpu.max") as f:
            quota_text, period_text = f.read().split()
        if quota_text != "max" and int(period_text) > 0:
            return math.ceil(int(quota_text) / int(period_text))
    return None


def worker_settings(n_workers: int, cores: int | None = None) -> dict[str, object]:
    """Dask settings for a LocalCluster of ``n_workers`` worker processes on ``cores`` cores
    (default: :func:`usable_cores`), where Dask's defaults cost a batch time (measured with
    ``benchmarks/bench_batch.py``): ``cores // n_workers`` threads each (at least 1) for the
    numerical libraries and OpenCV (:data:`THREAD_VARIABLES`), not Dask's 1 (one worker on two
    cores fitted on one) nor OpenCV's one per core in every worker (one session's tracking took
    a quarter more CPU time on 2 OpenCV threads than on 1, for 8 % less wall time with a core
    to spare: CPU time that workers on every core take from each other); glibc's own memory
    trimming, not ``MALLOC_TRIM_THRESHOLD_=65536`` (which turned every frame-sized array into a
    fresh mapping: 45x the page faults, 40 % more CPU time to prepare a session); and no
    statistical profiler sampling the workers' stacks every 10 ms (16 % more CPU time; the
    dashboard's Profile page stays empty). Variables set in the user's environment still win.
    Each worker imports the tasks' modules (:data:`PRELOAD`) as it starts, beside the client
    importing its own, not in its first task."""
    threads = str(max(1, (cores or usable_cores()) // max(1, n_workers)))
    return {
        f"{SPAWN_ENVIRON}.MALLOC_TRIM_THRESHOLD_": None,
        **{f"{SPAWN_ENVIRON}.{k}": threads for k in THREAD_VARIABLES},
        "distributed.worker.profile.enabled": False,
        "distributed.worker.preload": list(PRELOAD),
    }


@contextmanager
def connect(workers: int | None, scheduler: str | None) -> Iterator[object]:
    """A Dask client: on the scheduler at ``scheduler``, or on a LocalCluster of ``workers``
    processes (default: one per core this process may use, :func:`usable_cores`), one thread
    each, closed on the way out."""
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
    cores = usable_cores()
    n = workers or cores
    with _environ_kept():
        try:
            with _sigint_deferred(), dask.config.set(worker_settings(n, cores)):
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
    """Run the batch (:func:`tt_viz.batch.graph.run_on`) on a new LocalCluster or a running
    scheduler (see :func:`connect`); its ``seconds`` start with ``start``, the time to start the
    cluster or reach the scheduler. The pipeline's modules load on a thread meanwhile (about as
    long as the cluster takes to start)."""
    t0 = time.perf_counter()
    with ThreadPoolExecutor(1, thread_name_prefix="tt-viz-import") as pool:
        graph = pool.submit(importlib.import_module, "tt_viz.batch.graph")
        with _sigint_restored(), connect(workers, scheduler) as client:
            run_on = graph.result().run_on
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
