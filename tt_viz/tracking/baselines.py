"""Well-kept OpenCV trackers behind the :class:`~tt_viz.tracking.base.PointTracker` interface.

These are the candidates :class:`~tt_viz.tracking.lk.LKTracker` is measured against
(``benchmarks/bench_tracking.py``), usable on their own wherever a point tracker is taken:

- :class:`PlainLKTracker`: pyramidal Lucas–Kanade frame to frame, no checks at all.
- :class:`RLOFTracker`: OpenCV's robust local optical flow (``cv2.optflow``, the contrib build),
  sparse, made for illumination change, frame to frame (one point per call, see there: slow).
- :class:`DenseFlowTracker`: DIS or Farnebäck dense flow, sampled bilinearly at the points and
  chained frame to frame.
- :class:`CSRTTracker`: one CSRT correlation-filter tracker per point, on a square patch around
  it (centre of the box = the point).

RLOF and CSRT are in OpenCV's contrib build only (``opencv-contrib-python-headless``, the
``baselines`` extra, which replaces the plain ``opencv-python-headless`` that tt-viz depends on:
see docs/tracking.md). With the plain build, their ``unavailable()`` says why they cannot run (None
where they can), :func:`missing_contrib` lists both, and ``track`` raises
:class:`ContribMissingError`.

None of them uses the tool masks (as the interface allows) and none declares occlusion: a point
is visible while it is inside the image (and, for LK, RLOF and CSRT, while the method still
reports it found). They track forward from the query frame; with a query frame after 0 they
track backward over the earlier frames, read in bounded chunks.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import ClassVar, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from tt_viz.tracking.base import (
    Array,
    FrameSource,
    MaskSource,
    Progress,
    ProgressReporter,
    TrackResult,
    check_queries,
    reversed_before,
)

__all__ = [
    "CSRTTracker",
    "ContribMissingError",
    "DenseFlowTracker",
    "PlainLKTracker",
    "RLOFTracker",
    "missing_contrib",
]

CONTRIB_HINT = (
    "needs OpenCV's contrib build: install the `baselines` extra (opencv-contrib-python-headless) "
    "in place of opencv-python-headless (docs/tracking.md, installing the tracking baselines)"
)


class ContribMissingError(RuntimeError):
    """A tracker that needs OpenCV's contrib build, run with the plain build."""


def _csrt_factory() -> Callable[[], object] | None:
    """OpenCV's CSRT constructor where this build has one (``cv2.TrackerCSRT_create``, else the
    legacy ``cv2.legacy.TrackerCSRT_create``; both only in the contrib build), else None."""
    for owner in (cv2, getattr(cv2, "legacy", None)):
        make = getattr(owner, "TrackerCSRT_create", None)
        if make is not None:
            return make
    return None


def missing_contrib() -> dict[str, str]:
    """The trackers of this module that this OpenCV build cannot run, name -> why (empty with
    the contrib build)."""
    out = {"RLOF": RLOFTracker.unavailable(), "CSRT": CSRTTracker.unavailable()}
    return {name: why for name, why in out.items() if why is not None}


# A frame-to-frame step: (previous image, current image, points (N, 2), found (N,)) -> new
# points and which are still found. Images are whatever ``prepare`` made of the RGB frame.
_Step = Callable[[object, object, Array, NDArray[np.bool_]], tuple[Array, NDArray[np.bool_]]]


def _inside(xy: Array, size: tuple[int, int]) -> NDArray[np.bool_]:
    w, h = size
    return (xy[:, 0] >= 0) & (xy[:, 0] < w) & (xy[:, 1] >= 0) & (xy[:, 1] < h)


def _gray(rgb: NDArray[np.uint8]) -> NDArray[np.uint8]:
    if rgb.ndim == 2:
        return np.ascontiguousarray(rgb)
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)


def _run(
    frames: FrameSource,
    n_frames: int,
    query_xy: Array,
    query_frame: int,
    progress: Progress | None,
    prepare: Callable[[NDArray[np.uint8]], object],
    make_step: Callable[[object, Array], _Step],
    chunk: int = 64,
) -> TrackResult:
    """Shared driver: forward from the query frame, then backward to frame 0.

    ``make_step(first_image, query_xy)`` returns a fresh stepping function for one direction
    (trackers with state, such as CSRT, are initialised on the query frame there).
    """
    q = check_queries(query_xy, query_frame, n_frames)
    report = ProgressReporter(progress)
    T, N = n_frames, q.shape[0]
    xy = np.zeros((T, N, 2))
    found = np.zeros((T, N), bool)
    size = (0, 0)
    first = None
    k = -1
    prev = None
    cur_xy, cur_ok = q.copy(), np.ones(N, bool)
    step: _Step | None = None
    for k, rgb in enumerate(frames()):
        if k >= T:
            break
        if k < query_frame:
            continue
        img = prepare(rgb)
        if k == query_frame:
            size = (int(rgb.shape[1]), int(rgb.shape[0]))
            first = img
            step = make_step(img, q)
        else:
            assert step is not None
            cur_xy, cur_ok = step(prev, img, cur_xy, cur_ok)
        xy[k], found[k] = cur_xy, cur_ok
        prev = img
        report.advance()
    if k + 1 < T:
        raise ValueError(f"the frame source gave {k + 1} frames, expected {T}")
    if query_frame > 0:
        step = make_step(first, q)
        prev, cur_xy, cur_ok = first, q.copy(), np.ones(N, bool)

        def source() -> Iterator[NDArray[np.uint8]]:
            return iter(frames())

        for k, rgb in reversed_before(source, query_frame, chunk):
            img = prepare(rgb)
            cur_xy, cur_ok = step(prev, img, cur_xy, cur_ok)
            xy[k], found[k] = cur_xy, cur_ok
            prev = img
            report.advance()
    visible = found & np.stack([_inside(p, size) for p in xy])
    return TrackResult(xy=xy, visible=visible, confidence=visible.astype(np.float64))


class PlainLKTracker:
    """OpenCV pyramidal Lucas–Kanade, frame to frame, with no checks at all.

    Parameters
    ----------
    window : LK window side, pixels.
    levels : pyramid levels above the full image.
    """

    def __init__(self, *, window: int = 21, levels: int = 3) -> None:
        self.window = window
        self.levels = levels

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
        """See :class:`~tt_viz.tracking.base.PointTracker`; ``masks`` and ``groups`` are
        ignored."""
        params = {"winSize": (self.window, self.window), "maxLevel": self.levels}

        def make_step(_first: object, _q: Array) -> _Step:
            def step(prev, cur, p, ok):
                p0 = (p - 0.5).astype(np.float32).reshape(-1, 1, 2)
                p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p0, None, **params)
                return p1.reshape(-1, 2).astype(np.float64) + 0.5, ok & (st.ravel() == 1)

            return step

        return _run(frames, n_frames, query_xy, query_frame, progress, _gray, make_step)


class RLOFTracker:
    """OpenCV's sparse robust local optical flow (RLOF, ``cv2.optflow``), frame to frame, with
    its default parameters (illumination-robust model, adaptive support region). Needs OpenCV's
    contrib build (see :meth:`unavailable`)."""

    @staticmethod
    def unavailable() -> str | None:
        """Why this OpenCV build cannot run RLOF (``cv2.optflow`` is in the contrib build only),
        None where it can."""
        if hasattr(getattr(cv2, "optflow", None), "calcOpticalFlowSparseRLOF"):
            return None
        return f"RLOF (cv2.optflow) {CONTRIB_HINT}"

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
        """See :class:`~tt_viz.tracking.base.PointTracker`; ``masks`` and ``groups`` are
        ignored."""
        why = self.unavailable()
        if why is not None:
            raise ContribMissingError(why)

        def make_step(_first: object, _q: Array) -> _Step:
            def step(prev, cur, p, ok):
                # One point per call: with several points, the Python binding returns its
                # input points unchanged or garbage (opencv_contrib issue #2663, open; measured
                # with OpenCV 5.1 and 4.10), with one it is right. It is slow for that reason.
                p0 = (p - 0.5).astype(np.float32).reshape(-1, 1, 1, 2)
                p1 = p.copy()
                good = ok.copy()
                for i in np.flatnonzero(ok):
                    nxt, st, _ = cv2.optflow.calcOpticalFlowSparseRLOF(prev, cur, p0[i], None)
                    nxt = nxt.reshape(2).astype(np.float64) + 0.5
                    good[i] = bool(st.ravel()[0] == 1) and bool(np.isfinite(nxt).all())
                    if good[i]:
                        p1[i] = nxt
                return p1, good

            return step

        def prepare(rgb: NDArray[np.uint8]) -> NDArray[np.uint8]:
            return np.ascontiguousarray(
                rgb if rgb.ndim == 3 else cv2.cvtColor(rgb, cv2.COLOR_GRAY2RGB)
            )

        return _run(frames, n_frames, query_xy, query_frame, progress, prepare, make_step)


class DenseFlowTracker:
    """Dense optical flow sampled bilinearly at the points, chained frame to frame.

    Parameters
    ----------
    method : ``"dis-ultrafast"``, ``"dis-fast"``, ``"dis-medium"`` (OpenCV's DIS presets) or
        ``"farneback"`` (OpenCV's defaults with a 15 px window, 3 levels).
    """

    _DIS: ClassVar[dict[str, int]] = {
        "dis-ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
        "dis-fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
        "dis-medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
    }

    def __init__(
        self, method: Literal["dis-ultrafast", "dis-fast", "dis-medium", "farneback"] = "dis-medium"
    ) -> None:
        if method not in (*self._DIS, "farneback"):
            raise ValueError(f"unknown dense flow method {method!r}")
        self.method = method

    def _flow(self) -> Callable[[NDArray[np.uint8], NDArray[np.uint8]], NDArray[np.float32]]:
        if self.method == "farneback":
            return lambda a, b: cv2.calcOpticalFlowFarneback(a, b, None, 0.5, 3, 15, 3, 5, 1.2, 0)
        dis = cv2.DISOpticalFlow_create(self._DIS[self.method])
        return lambda a, b: dis.calc(a, b, None)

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
        """See :class:`~tt_viz.tracking.base.PointTracker`; ``masks`` and ``groups`` are
        ignored."""

        def make_step(_first: object, _q: Array) -> _Step:
            flow_of = self._flow()

            def step(prev, cur, p, ok):
                flow = flow_of(prev, cur)
                m = (p - 0.5).astype(np.float32).reshape(-1, 1, 2)
                d = cv2.remap(flow, m[..., 0], m[..., 1], cv2.INTER_LINEAR, cv2.BORDER_REPLICATE)
                return p + d.reshape(-1, 2).astype(np.float64), ok

            return step

        return _run(frames, n_frames, query_xy, query_frame, progress, _gray, make_step)


class CSRTTracker:
    """One OpenCV CSRT tracker per point (``cv2.TrackerCSRT``), on a ``patch`` x ``patch`` box
    centred on it; the point is the box's centre.

    Needs OpenCV's contrib build (see :meth:`unavailable`).

    Parameters
    ----------
    patch : box side, pixels.
    """

    def __init__(self, *, patch: int = 31) -> None:
        self.patch = patch

    @staticmethod
    def unavailable() -> str | None:
        """Why this OpenCV build cannot run CSRT (in the contrib build only), None where it can."""
        if _csrt_factory() is not None:
            return None
        return f"CSRT (cv2.TrackerCSRT) {CONTRIB_HINT}"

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
        """See :class:`~tt_viz.tracking.base.PointTracker`; ``masks`` and ``groups`` are
        ignored."""
        create = _csrt_factory()
        if create is None:
            raise ContribMissingError(str(self.unavailable()))
        half = self.patch / 2.0

        def prepare(rgb: NDArray[np.uint8]) -> NDArray[np.uint8]:
            bgr = rgb if rgb.ndim == 3 else np.repeat(rgb[..., None], 3, axis=2)
            return np.ascontiguousarray(bgr[..., ::-1])

        def make_step(first: object, q: Array) -> _Step:
            trackers = []
            for x, y in q:
                tr = create()
                box = (round(x - half), round(y - half), self.patch, self.patch)
                tr.init(first, box)
                trackers.append(tr)

            def step(_prev, cur, p, ok):
                out = p.copy()
                good = ok.copy()
                for i, tr in enumerate(trackers):
                    if not good[i]:
                        continue
                    found, (bx, by, bw, bh) = tr.update(cur)
                    if found:
                        out[i] = (bx + bw / 2.0, by + bh / 2.0)
                    good[i] = bool(found)
                return out, good

            return step

        return _run(frames, n_frames, query_xy, query_frame, progress, prepare, make_step)
