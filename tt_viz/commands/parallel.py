"""What ``tt-viz run`` does side by side, on the cores it may use: each session's frames decoded
once, a few ahead of the tracker, for both the tracker and the recording's video
(:class:`SharedFrames`), and the model selection's fits on a pool of worker processes
(:func:`fit_pool`). Neither changes a number: the video is the same frames in the same order,
and the fits are the same jobs, their results in the order of the serial ``map``.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import threading
import warnings
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

import cv2

from tt_viz.io.tee import FrameTee, read_ahead
from tt_viz.io.tracks import Tracks
from tt_viz.records import Observer, SessionInput

__all__ = ["SharedFrames", "fit_pool"]

WORKER_MODULES = ("tt_viz.learn.selection", "tt_viz.commands.parallel")
"""What the workers import before their first fit (once, in the fork server they fork from)."""


class SharedFrames:
    """The run's observer, through which each session's frames are decoded once: the sessions
    handed to the pipeline (:meth:`session`) read their frames and masks a few frames ahead on
    a thread (:func:`~tt_viz.io.tee.read_ahead`), and the tracker's pass over the frames also
    feeds the observer's video (a :class:`~tt_viz.io.tee.FrameTee`: the observer gets the
    session with the tee's stream as its frames), which the observer encodes on its own thread.
    Every other event goes on to ``observer`` unchanged. :meth:`stop` (the run failed) ends
    the streams.

    As a context manager (around the pipeline): OpenCV on one thread inside (the decoding and
    encoding threads take the other core: alone, the tracker on two OpenCV threads took 1.5
    times the CPU time for 13 % less wall time, time the other threads then lack; its tracks
    are the same), and the streams stopped on an error."""

    def __init__(self, observer: Observer) -> None:
        self._observer = observer
        self._tees: dict[str, FrameTee] = {}
        self._threads = cv2.getNumThreads()

    def __getattr__(self, name: str):
        return getattr(self._observer, name)

    def __enter__(self) -> SharedFrames:
        self._threads = cv2.getNumThreads()
        cv2.setNumThreads(1)
        return self

    def __exit__(self, kind: type[BaseException] | None, *_: object) -> None:
        cv2.setNumThreads(self._threads)
        if kind is not None:
            self.stop()

    def session(self, s: SessionInput) -> SessionInput:
        """``s`` for the pipeline: frames and masks read ahead, the frames' first pass teed."""
        if s.iter_frames is None:
            return s
        tee = FrameTee(read_ahead(s.iter_frames))
        self._tees[s.name] = tee
        masks = read_ahead(s.iter_masks) if s.iter_masks is not None else None
        return replace(s, iter_frames=tee.frames, iter_masks=masks)

    def session_started(self, session: SessionInput) -> None:
        tee = self._tees.get(session.name)
        if tee is not None:
            session = replace(session, iter_frames=tee.stream)
        self._observer.session_started(session)

    def tracks_ready(self, session: SessionInput, tracks: Tracks) -> None:
        tee = self._tees.get(session.name)
        if tee is not None:  # the tracker's pass is over: the video reads the rest itself
            tee.finish()
        self._observer.tracks_ready(session, tracks)

    def stop(self) -> None:
        """The run failed: every video stream ends (its job raises, unreported)."""
        for tee in self._tees.values():
            tee.finish(ok=False)


def _limit_blas_threads() -> None:
    """A worker's initializer: one BLAS thread (the workers fill the cores between them). The
    OpenMP threads (scikit-learn's k-means) stay as many as in the parent, whose serial fits
    they must match to the bit: k-means sums its samples in one partial sum per thread."""
    with contextlib.suppress(ImportError):
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=1, user_api="blas")


def _ready() -> bool:
    return True


def _recorded(job: tuple[Callable, object]) -> tuple[object, list[tuple[str, type[Warning]]]]:
    """``fn(item)`` in a worker, with the warnings it raised, for the parent to raise again."""
    fn, item = job
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = fn(item)
    return result, [(str(w.message), w.category) for w in caught]


@contextlib.contextmanager
def fit_pool(workers: int) -> Iterator[Callable]:
    """A ``map`` for the model selection's fits (:class:`~tt_viz.learn.selection.ModelSelection`
    ``mapper``): with two workers or more, on a pool of ``workers`` processes, forked from a
    server that imported the fits' modules once (``spawn`` where there is no fork server); the
    pool starts on a thread at once, so that it is ready by the time the tracking is done. Its
    results come in the jobs' order, each the serial fit's (the warnings a fit raised are raised
    again here). With fewer workers, or where the pool cannot start (with a warning), the
    builtin ``map``."""
    if workers < 2:
        yield map
        return
    methods = multiprocessing.get_all_start_methods()
    context = multiprocessing.get_context("forkserver" if "forkserver" in methods else "spawn")
    if context.get_start_method() == "forkserver":
        context.set_forkserver_preload(list(WORKER_MODULES))
    pool = ProcessPoolExecutor(workers, mp_context=context, initializer=_limit_blas_threads)
    failed: list[BaseException] = []

    def launch() -> None:
        try:
            pool.submit(_ready).result()
        except Exception as err:  # e.g. no semaphores in a sandbox: the fits run here
            failed.append(err)

    start = threading.Thread(target=launch, name="tt-viz-fit-pool", daemon=True)
    start.start()  # the workers start beside the tracking

    def mapper(fn: Callable, jobs: Iterable[object]) -> Iterator[object]:
        jobs = list(jobs)
        start.join()
        if len(jobs) < 2 or failed:
            yield from map(fn, jobs)
            return
        for result, caught in pool.map(_recorded, [(fn, job) for job in jobs]):
            for message, category in caught:
                warnings.warn(message, category, stacklevel=2)
            yield result

    try:
        yield mapper
    finally:
        start.join()
        pool.shutdown(wait=True, cancel_futures=True)
        if failed:
            warnings.warn(
                f"the model selection's fits ran in this process: no worker pool ({failed[0]})",
                RuntimeWarning,
                stacklevel=3,
            )
