"""A batch session's video encoded from the frames its tracker reads: each frame is decoded
once, not once for the tracker and again for the encoder (a 640x512 PNG frame takes about 4 ms
to decode, a third of its tracking's CPU time).

:class:`FramesTee` hands a session's frame source to the tracker and passes the frames of its
first pass, as the tracker reads them, to H.264 encoding on a thread through a bounded queue
(:class:`tt_viz.io.tee.FrameTee`: :data:`~tt_viz.io.tee.QUEUE_FRAMES` frames at most).
Whatever that pass did not read (no tracking with ``--use-tracks``, or a pass stopped early)
the encoder reads itself, so the video is always every frame of the source, in order, and the
same bytes as encoding the source directly. The whole MP4 is kept: the batch caches it with
the prepared session.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np
from numpy.typing import NDArray

from tt_viz.io.tee import FrameTee, TeeStopped

__all__ = [
    "Frames",
    "FramesTee",
]


Frames = Callable[[], Iterator[NDArray[np.uint8]]]


class FramesTee:
    """A frame source (``source()``: a fresh iterator over the frames each call) for a tracker,
    whose first pass also feeds the encoder running in ``pool`` (a
    :class:`~tt_viz.io.tee.FrameTee`); :meth:`result` gives the MP4.

    Use :attr:`frames` as the session's frame source, then call :meth:`finish` (``ok`` False
    when the preparation failed) before :meth:`result`.
    """

    def __init__(self, source: Frames, fps: float, pool: ThreadPoolExecutor) -> None:
        self._tee: FrameTee[NDArray[np.uint8]] = FrameTee(source)
        self._future: Future[bytes | None] = pool.submit(self._encode, fps)

    def frames(self) -> Iterator[NDArray[np.uint8]]:
        """An iterator over the frames; the first one's frames go to the encoder too."""
        return self._tee.frames()

    def finish(self, ok: bool = True) -> None:
        """End the first pass (once): the encoder reads the frames it did not get itself
        (``ok``), or stops (not ``ok``)."""
        self._tee.finish(ok)

    def result(self) -> bytes | None:
        """The MP4 of every frame (None where it cannot be encoded: no H.264 encoder); raises
        what reading a frame raised."""
        self.finish()
        return self._future.result()

    def _encode(self, fps: float) -> bytes | None:
        from tt_viz.viz.video import EncodingError, encode_h264

        try:
            return encode_h264(self._tee.stream(), fps=fps).data
        except (EncodingError, TeeStopped):
            return None
        finally:
            self._tee.close()
