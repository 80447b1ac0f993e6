"""Frames decoded once for two readers, and frames decoded ahead of their reader.

A 640x512 PNG frame takes about 4 ms to decode, a third of its tracking's CPU time. Where a run
both tracks a session and encodes its video, :class:`FrameTee` hands the frames of the tracker's
first pass, as it reads them, to a second reader on another thread (the video encoder) through a
bounded queue (:data:`QUEUE_FRAMES` frames at most), so that each frame is decoded once; whatever
that pass did not read (no tracking, a pass stopped early) the second reader reads itself, so it
always gets every frame of the source, in order, the same arrays. :func:`read_ahead` decodes a
source's frames on a thread of their own, a few frames ahead of the reader (the decoders release
the GIL: decoding and tracking overlap on two cores). Memory stays flat in the number of frames.
"""

from __future__ import annotations

import itertools
import queue
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Generic, TypeVar

__all__ = [
    "AHEAD_FRAMES",
    "QUEUE_FRAMES",
    "FrameTee",
    "TeeStopped",
    "read_ahead",
]

T = TypeVar("T")

QUEUE_FRAMES = 16
"""Frames waiting for the second reader at most (16 MB at 640x512); a first reader that gets
this far ahead waits for it."""
AHEAD_FRAMES = 4
"""Frames :func:`read_ahead` decodes ahead of its reader at most."""
_POLL_S = 0.1


class TeeStopped(Exception):
    """The first reader failed (:meth:`FrameTee.finish` with ``ok`` False): no more frames."""


@dataclass(frozen=True)
class _End:
    """The first pass is over: ``n`` frames were queued; ``whole`` when they were every frame
    of the source; ``ok`` False when the first reader failed (the second then stops)."""

    n: int
    whole: bool
    ok: bool


def _put(q: queue.Queue, item: object, stopped: threading.Event) -> bool:
    """Put ``item`` on the bounded ``q``, waiting while it is full, unless ``stopped`` is set
    (then False: nobody reads the queue any more)."""
    while not stopped.is_set():
        try:
            q.put(item, timeout=_POLL_S)
            return True
        except queue.Full:
            continue
    return False


class FrameTee(Generic[T]):
    """A frame source (``source()``: a fresh iterator over the frames each call) read once for
    two readers: :meth:`frames` for the first (e.g. the tracker), whose first pass also feeds
    :meth:`stream`, the second's (on another thread: e.g. the video encoder).

    The first reader calls :meth:`finish` once its pass is over (``ok`` False when it failed);
    the second reader's :meth:`stream` gives every frame of the source in order and ends it
    (:meth:`close` too, once the second reader goes away before the end: the first one then
    never waits for it again).
    """

    def __init__(self, source: Callable[[], Iterator[T]], queue_frames: int = QUEUE_FRAMES) -> None:
        self._source = source
        self._queue: queue.Queue[T | _End] = queue.Queue(queue_frames)
        self._first = True
        self._streamed = False
        self._queued = 0
        self._whole = False
        self._ended = False
        self._stopped = threading.Event()  # the second reader takes no more frames

    def frames(self) -> Iterator[T]:
        """An iterator over the frames; the first one's frames go to :meth:`stream` too."""
        if not self._first:
            return self._source()
        self._first = False
        return self._teed()

    def _teed(self) -> Iterator[T]:
        for frame in self._source():
            if not self._ended and _put(self._queue, frame, self._stopped):
                self._queued += 1
            yield frame
        self._whole = not self._ended and not self._stopped.is_set()

    def finish(self, ok: bool = True) -> None:
        """End the first pass (once): the second reader reads the frames it did not get itself
        (``ok``), or stops (not ``ok``: :meth:`stream` raises :class:`TeeStopped`)."""
        if not self._ended:
            self._ended = True
            _put(self._queue, _End(self._queued, self._whole, ok), self._stopped)

    def close(self) -> None:
        """The second reader takes no more frames: the first one no longer waits for it."""
        self._stopped.set()

    def stream(self) -> Iterator[T]:
        """Every frame of the source, in order, for the second reader: those the first pass
        read, as it reads them, then the rest read here. A second call (a reader starting
        over) reads the whole source itself."""
        if self._streamed:
            self.close()
            return self._source()
        self._streamed = True
        return self._stream()

    def _stream(self) -> Iterator[T]:
        try:
            while not isinstance(item := self._queue.get(), _End):
                yield item
            if not item.ok:
                raise TeeStopped("the first reader failed")
            if not item.whole:  # the rest of the source, read here
                yield from itertools.islice(self._source(), item.n, None)
        finally:
            self.close()


class _Failure:
    """An error raised while reading ahead, for the reader to raise."""

    def __init__(self, error: BaseException) -> None:
        self.error = error


_DONE = object()


def read_ahead(
    source: Callable[[], Iterator[T]], frames: int = AHEAD_FRAMES
) -> Callable[[], Iterator[T]]:
    """``source`` read on a thread, ``frames`` frames ahead of its reader at most: each call
    gives a fresh iterator over the same items, in order (an error reading one is raised where
    the reader reaches it); a reader that stops early stops the thread."""

    def ahead() -> Iterator[T]:
        q: queue.Queue[object] = queue.Queue(frames)
        stopped = threading.Event()

        def read() -> None:
            items = source()
            try:
                for item in items:
                    if not _put(q, item, stopped):
                        return
                _put(q, _DONE, stopped)
            except BaseException as err:  # handed to the reader
                _put(q, _Failure(err), stopped)
            finally:
                close = getattr(items, "close", None)
                if close is not None:
                    close()

        thread = threading.Thread(target=read, name="tt-viz-read-ahead", daemon=True)
        thread.start()
        try:
            while (item := q.get()) is not _DONE:
                if isinstance(item, _Failure):
                    raise item.error
                yield item  # type: ignore[misc]
        finally:
            stopped.set()
            thread.join()

    return ahead
