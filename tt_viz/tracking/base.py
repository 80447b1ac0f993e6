"""The point-tracker interface shared by the LK tracker and the learned-model adapter.

A tracker follows ``N`` query points, given on one frame, through a video that it reads as a
stream: ``frames()`` returns a fresh iterator over the frames each time it is called, so a tracker
may make several passes (forward from the query frame, then backward to frame 0) without ever
holding the whole video in memory.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "FrameSource",
    "MaskSource",
    "PointTracker",
    "Progress",
    "ProgressReporter",
    "TrackResult",
    "check_queries",
    "paired",
    "reversed_before",
]


Array = NDArray[np.float64]
FrameSource = Callable[[], Iterator[NDArray[np.uint8]]]
MaskSource = Callable[[], Iterator[NDArray[np.bool_]]]
Progress = Callable[[int], Any] | Any


@dataclass(frozen=True)
class TrackResult:
    """What a point tracker returns.

    Attributes
    ----------
    xy : ndarray, shape (T, N, 2)
        Positions in pixels (x right, y down, origin at the top-left pixel's corner); finite
        everywhere: a hidden point carries an estimate.
    visible : ndarray of bool, shape (T, N)
        Whether each point is seen (inside the image, not occluded) in each frame.
    confidence : ndarray, shape (T, N), optional
        A score in [0, 1] per point and frame (tracker specific), or None.
    own_motion : ndarray of bool, shape (T, N), optional
        Where each point was followed on its own evidence (its motion disagreed with its
        group's for long enough: its own flow and templates, not its neighbours), or None
        (trackers that track every point on its own).
    """

    xy: Array
    visible: NDArray[np.bool_]
    confidence: Array | None = None
    own_motion: NDArray[np.bool_] | None = None

    def __post_init__(self) -> None:
        if self.xy.ndim != 3 or self.xy.shape[-1] != 2:
            raise ValueError(f"Expected xy of shape (T, N, 2), got {self.xy.shape}")
        if self.visible.shape != self.xy.shape[:2]:
            raise ValueError(
                f"Expected visible of shape {self.xy.shape[:2]}, got {self.visible.shape}"
            )
        if self.confidence is not None and self.confidence.shape != self.xy.shape[:2]:
            raise ValueError(
                f"Expected confidence of shape {self.xy.shape[:2]}, got {self.confidence.shape}"
            )
        if self.own_motion is not None and self.own_motion.shape != self.xy.shape[:2]:
            raise ValueError(
                f"Expected own_motion of shape {self.xy.shape[:2]}, got {self.own_motion.shape}"
            )

    @property
    def n_frames(self) -> int:
        return int(self.xy.shape[0])

    @property
    def n_points(self) -> int:
        return int(self.xy.shape[1])


@runtime_checkable
class PointTracker(Protocol):
    """Anything that tracks query points through a streamed video."""

    def track(
        self,
        frames: FrameSource,
        n_frames: int,
        query_xy: Array,
        query_frame: int = 0,
        masks: MaskSource | None = None,
        progress: Progress | None = None,
        *,
        groups: NDArray[np.intp] | None = None,
    ) -> TrackResult:
        """Track ``query_xy`` (given on frame ``query_frame``) through all ``n_frames`` frames.

        Parameters
        ----------
        frames : callable
            Each call returns a fresh iterator over the RGB frames, shape (H, W, 3) uint8, in order
            from frame 0.
        n_frames : int
            Number of frames ``T`` to track through.
        query_xy : ndarray, shape (N, 2)
            The points on frame ``query_frame``, pixels.
        query_frame : int
            Frame index of the queries, ``0 <= query_frame < n_frames``.
        masks : callable, optional
            Like ``frames`` but over occluder masks, shape (H, W) bool, True where the tool hides
            the scene. Trackers that cannot use masks ignore them.
        progress : callable or tqdm-like, optional
            Told how many frames are done: ``progress(n_done)`` for a callable, or ``update(n)``
            increments on an object that has an ``update`` method (tqdm).
        groups : ndarray of int, shape (N,), optional
            A label per point: points of different groups move independently (e.g. tissue and
            tool landmarks tracked together without masks). Trackers that track each point on
            its own ignore them.

        Returns
        -------
        TrackResult
            With ``xy`` of shape (T, N, 2), ``visible`` of shape (T, N) and, where the tracker
            has one, ``confidence`` of shape (T, N) (None otherwise).
        """
        ...


class ProgressReporter:
    """Reports frames done to a callable (cumulative count) or a tqdm-like object (increments)."""

    def __init__(self, progress: Progress | None) -> None:
        self._progress = progress
        self._done = 0

    def advance(self, n: int = 1) -> None:
        """Record ``n`` more frames done."""
        if n <= 0 or self._progress is None:
            return
        self._done += n
        update = getattr(self._progress, "update", None)
        if callable(update):
            update(n)
        else:
            self._progress(self._done)


def check_queries(query_xy: Array, query_frame: int, n_frames: int) -> Array:
    """Validate tracker queries and return them as float64, shape (N, 2).

    Raises
    ------
    ValueError
        On a wrong shape, non-finite values or a query frame outside ``[0, n_frames)``.
    """
    q = np.asarray(query_xy, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 2:
        raise ValueError(f"Expected query_xy of shape (N, 2), got {q.shape}")
    if not np.isfinite(q).all():
        raise ValueError("query_xy has non-finite values")
    if n_frames < 1:
        raise ValueError(f"n_frames must be at least 1, got {n_frames}")
    if not 0 <= query_frame < n_frames:
        raise ValueError(f"query_frame {query_frame} is outside [0, {n_frames})")
    return q


def paired(frames: FrameSource, masks: MaskSource | None) -> Iterator[tuple[Any, Any]]:
    """Iterate ``(frame, mask)`` pairs from frame 0 (mask None without masks)."""
    if masks is None:
        for frame in frames():
            yield frame, None
    else:
        yield from zip(frames(), masks(), strict=False)


def reversed_before(
    source: Callable[[], Iterator[Any]],
    stop: int,
    chunk: int,
    cached: deque[Any] | None = None,
) -> Iterator[tuple[int, Any]]:
    """Yield ``(k, item)`` for ``k = stop - 1, ..., 0`` from a forward-only source.

    Memory stays bounded by ``chunk`` items: the items are read in chunks of ``chunk``, each
    chunk by a fresh pass over ``source()`` (about ``stop**2 / (2 * chunk)`` reads in all when
    ``stop > chunk``; one pass when ``stop <= chunk``).

    Parameters
    ----------
    source : callable returning a forward iterator over the items from index 0.
    stop : yield the items before this index.
    chunk : most items held at once (>= 1).
    cached : the items ``stop - len(cached), ..., stop - 1`` already read (e.g. kept during an
        earlier forward pass), used before any new pass.
    """
    chunk = max(1, int(chunk))
    end = stop
    if cached:
        start = stop - len(cached)
        while cached:
            end -= 1
            yield end, cached.pop()
        end = start
    while end > 0:
        start = max(0, end - chunk)
        buf: list[Any] = []
        for k, item in enumerate(source()):
            if k >= start:
                buf.append(item)
            if k + 1 >= end:
                break
        if len(buf) != end - start:
            raise ValueError(f"the frame source ended before frame {end - 1}")
        for item in reversed(buf):
            end -= 1
            yield end, item
        del buf
