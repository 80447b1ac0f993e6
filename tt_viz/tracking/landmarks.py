"""Tracking an annotation's landmarks through a video: what the pipeline calls.

Tissue landmarks are tracked by a :class:`~tt_viz.tracking.base.PointTracker`; tool landmarks
are placed from the tool masks when there are masks
(:func:`~tt_viz.tracking.tool.fuse_tool_landmarks`), by the point tracker otherwise (in a group
of their own: ``groups`` of the tracker). The masks are decoded once: the tool pose of each is
measured as the tracker reads it.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from numpy.typing import NDArray

from tt_viz.io.landmarks import Annotation
from tt_viz.io.tracks import Tracks
from tt_viz.tracking.base import FrameSource, MaskSource, PointTracker, Progress, TrackResult
from tt_viz.tracking.lk import LKTracker
from tt_viz.tracking.tool import MaskPoses, fuse_tool_landmarks, tool_pose_from_mask

__all__ = ["track_landmarks"]


class _PoseRecorder:
    """A mask source that also computes the tool pose of each mask as the tracker reads it, so the
    masks are decoded once for both; :meth:`poses` fills in any frames the tracker did not read."""

    def __init__(self, masks: MaskSource, n_frames: int) -> None:
        self._masks = masks
        self._n = n_frames
        self._tip = np.full((n_frames, 2), np.nan)
        self._angle = np.full(n_frames, np.nan)
        self._ok = np.zeros(n_frames, bool)
        self._done = np.zeros(n_frames, bool)
        self.size: tuple[int, int] | None = None

    def _record(self, k: int, mask: NDArray[np.bool_], hint: float | None) -> float | None:
        if k < self._n and not self._done[k]:
            tip, angle, ok = tool_pose_from_mask(mask, hint_angle=hint)
            self._tip[k], self._angle[k], self._ok[k] = tip, angle, ok
            self._done[k] = True
            if self.size is None:
                self.size = (int(mask.shape[1]), int(mask.shape[0]))
        if k < self._n and self._ok[k]:
            return float(self._angle[k])
        return hint

    def __call__(self) -> Iterator[NDArray[np.bool_]]:
        hint: float | None = None
        for k, mask in enumerate(self._masks()):
            mask = np.asarray(mask, dtype=bool)
            hint = self._record(k, mask, hint)
            yield mask

    def poses(self) -> MaskPoses:
        if not self._done.all():
            for _ in zip(range(self._n), self(), strict=False):
                pass
        if not self._done.all():
            missing = int(np.flatnonzero(~self._done)[0])
            raise ValueError(f"the mask source ended before frame {missing}")
        return MaskPoses(tip=self._tip.copy(), angle=self._angle.copy(), ok=self._ok.copy())


def track_landmarks(
    annotation: Annotation,
    frames: FrameSource,
    n_frames: int,
    masks: MaskSource | None = None,
    *,
    tracker: PointTracker | None = None,
    progress: Progress | None = None,
    segments: NDArray[np.integer] | None = None,
) -> Tracks:
    """Track every landmark of ``annotation`` through the video.

    With masks, tissue landmarks are tracked by ``tracker`` with the masks marking the tool that
    hides them, and the tool landmarks are placed from the masks (:func:`fuse_tool_landmarks`);
    without masks, all landmarks are tracked by ``tracker``.

    Parameters
    ----------
    annotation : the landmarks, annotated on frame ``annotation.frame``.
    frames : callable returning a fresh iterator over the RGB frames (H, W, 3) uint8 from frame 0.
    n_frames : number of frames T.
    masks : callable returning a fresh iterator over the tool masks (H, W) bool, or None.
    tracker : the point tracker (default :class:`LKTracker` with its default settings).
    progress : callable(n_done) or tqdm-like object, told of the frames tracked (T in all).
    segments : shape (T,), optional: a label per frame (e.g. train 0 / test 1); tool landmarks
        of frames without a mask pose are filled only from frames of the same segment.

    Returns
    -------
    Tracks
        ``xy`` (T, N, 2), ``visible`` (T, N), ``ids`` (N,) in the annotation's order, and
        ``confidence`` (T, N): the point tracker's (clipped to [0, 1]; 1 where visible, 0 where
        not for a tracker that gives none) and, for tool landmarks placed from the masks, 1 where
        the frame's mask gave a pose and 0 where the pose was carried from another frame. Without
        masks and a tracker that gives no confidence, ``confidence`` is None. ``own_motion``
        (T, N): where the tracker followed a point on its own evidence (False for the tool
        landmarks placed from the masks; None for a tracker that does not say). With masks,
        ``tool_pose`` is the pose measured from them (seen only where a mask, or nothing else,
        gave it; never filled), for the model to take as it is.
    """
    tracker = tracker if tracker is not None else LKTracker()
    ids = annotation.ids
    all_xy = annotation.xy
    n = all_xy.shape[0]
    if masks is None:
        # Tissue and tool move independently: keep them apart (trackers that use neighbours).
        groups = (annotation.roles != "tissue").astype(np.intp)
        res = tracker.track(
            frames, n_frames, all_xy, annotation.frame, None, progress, groups=groups
        )
        conf = None if res.confidence is None else _confidence(res)
        return Tracks(
            xy=res.xy, visible=res.visible, ids=ids, confidence=conf, own_motion=res.own_motion
        ).validate("tracking")

    tissue = annotation.indices("tissue")
    recorder = _PoseRecorder(masks, n_frames)
    res = tracker.track(frames, n_frames, all_xy[tissue], annotation.frame, recorder, progress)
    poses = recorder.poses()
    assert recorder.size is not None
    tool = fuse_tool_landmarks(annotation, poses, recorder.size, segments=segments)
    xy = np.empty((n_frames, n, 2))
    visible = np.zeros((n_frames, n), bool)
    confidence = np.zeros((n_frames, n))
    xy[:, tissue] = res.xy
    visible[:, tissue] = res.visible
    confidence[:, tissue] = _confidence(res)
    xy[:, tool.index] = tool.xy
    visible[:, tool.index] = tool.visible
    confidence[:, tool.index] = tool.from_mask[:, None]
    own = None
    if res.own_motion is not None:
        own = np.zeros((n_frames, n), bool)
        own[:, tissue] = res.own_motion
    return Tracks(
        xy=xy, visible=visible, ids=ids, confidence=confidence, tool_pose=tool.pose, own_motion=own
    ).validate("tracking")


def _confidence(res: TrackResult) -> NDArray[np.float64]:
    """A tracker's confidence as a (T, N) array in [0, 1] (NaN -> 0); from ``visible`` if none."""
    if res.confidence is None:
        return res.visible.astype(np.float64)
    return np.clip(np.nan_to_num(np.asarray(res.confidence, dtype=np.float64), nan=0.0), 0.0, 1.0)
