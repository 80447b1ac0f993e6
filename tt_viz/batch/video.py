"""A session's video encoded from the frames its tracker reads: each frame is decoded once,
not once for the tracker and again for the encoder (a 640x512 PNG frame takes about 7 ms to
decode, as much CPU time as a third of its tracking).

:class:`FramesTee` hands a session's frame source to the tracker and passes the frames of its
first pass, as the tracker reads them, to H.264 encoding on a thread through a bounded queue
(memory: :data:`QUEUE_FRAMES` frames at most). Whatever that pass did not read (no tracking
with ``--use-tracks``, or a pass stopped early) the encoder reads itself, so the video is always
every frame of the source, in order, and the same bytes as encoding the source directly.
"""

from __future__ import annotations

import itertools
import queue
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "QUEUE_FRAMES",
    "Frames",
    "FramesTee",
]


Frames = Callable[[], Iterator[NDArray[np.uint8]]]
QUEUE_FRAMES = 16
"""Frames waiting for the encoder at most (16 MB at 640x512); a tracker that gets this far
ahead waits for it."""


@dataclass(frozen=True)
class _End:
    """The first pass is over: ``n`` frames were queued; ``whole`` when they were every frame
    of the source; ``ok`` False when the preparation failed (the encoder then stops)."""

    n: int
    whole: bool
    ok: bool


class FramesTee:
    """A frame source (``source()``: a fresh iterator over the frames each call) for a tracker,
    whose first pass also feeds the encoder running in ``pool``; :meth:`result` gives the MP4.

    Use :attr:`frames` as the session's frame source, then call :meth:`finish` (``ok`` False
    when the preparation failed) before :meth:`result`.
    """

    def __init__(self, source: Frames, fps: float, pool: ThreadPoolExecutor) -> None:
        self._source = source
        self._queue: queue.Queue[NDArray[np.uint8] | _End] = queue.Queue(QUEUE_FRAMES)
        self._first = True
        self._queued = 0
        self._whole = False
        self._ended = False
        self._stopped = threading.Event()  # the encoder takes no more frames
        self._future: Future[bytes | None] = pool.submit(self._encode, fps)

    def frames(self) -> Iterator[NDArray[np.uint8]]:
        """An iterator over the frames; the first one's frames go to the encoder too."""
        if not self._first:
            return self._source()
        self._first = False
        return self._teed()

    def _teed(self) -> Iterator[NDArray[np.uint8]]:
        for frame in self._source():
            if not self._ended:
                self._put(frame)
                self._queued += 1
            yield frame
        self._whole = not self._ended

    def finish(self, ok: bool = True) -> None:
        """End the first pass (once): the encoder reads the frames it did not get itself
        (``ok``), or stops (not ``ok``)."""
        if not self._ended:
            self._ended = True
            self._put(_End(self._queued, self._whole, ok))

    def result(self) -> bytes | None:
        """The MP4 of every frame (None where it cannot be encoded: no H.264 encoder); raises
        what reading a frame raised."""
        self.finish()
        return self._future.result()

    def _put(self, item: NDArray[np.uint8] | _End) -> None:
        while not self._stopped.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def _encode(self, fps: float) -> bytes | None:
        from tt_viz.viz.video import EncodingError, encode_h264

        try:
            return encode_h264(self._stream(), fps=fps).data
        except (EncodingError, _Stop):
            return None
        finally:
            self._stopped.set()

    def _stream(self) -> Iterator[NDArray[np.uint8]]:
        while not isinstance(item := self._queue.get(), _End):
            yield item
        if not item.ok:
            raise _Stop
        if not item.whole:  # the rest of the source, read here
            yield from itertools.islice(self._source(), item.n, None)


class _Stop(Exception):
    """The preparation failed: no video."""
