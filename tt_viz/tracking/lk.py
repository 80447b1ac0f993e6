"""The default CPU point tracker: OpenCV pyramidal Lucas–Kanade made robust for real tissue.

Real endoscopic video has what clean synthetic scenes lack: illumination that changes as the light
moves, specular highlights that move with the light and not with the tissue, blur, smoke, and
tissue whose appearance changes as it deforms. The tracker therefore trusts plain frame-to-frame
LK as long as nothing says otherwise, and declares a point occluded only on evidence.

Per frame, for all points at once (the names in brackets are fields of :class:`LKSettings`;
stage 0 is in :mod:`~tt_viz.tracking.preprocess`, stages 1-5 in
:class:`~tt_viz.tracking.lk_state.TrackState`, the neighbour fits in
:mod:`~tt_viz.tracking.neighbours`):

0. *Images.* Grey levels with their local contrast normalised (a difference from the Gaussian
   local mean, divided by the local standard deviation, ``normalise_sigma``): slow illumination
   changes, vignetting and haze cancel out. Specular highlights (bright, unsaturated pixels,
   ``glare_value`` / ``glare_saturation``) are found and left out of every patch comparison.
1. *Flow.* Pyramidal LK from the previous frame for every point not declared occluded, checked
   by LK back again (forward–backward error below ``fb_threshold``). A flow is not trusted where
   the tool mask comes within ``trust_margin`` of the point (the pyramid's coarse levels see the
   tool), or where it disagrees with its neighbours' motion by more than ``coherence_tol`` and
   by more than ``coherence_factor`` times the group's median disagreement (real tissue deforms:
   the tolerance scales with how well the neighbours explain each other).
2. *Anchor (drift control).* Each trusted point is matched against its own patch in the annotated
   (query) frame: an affine Lucas–Kanade match with a gain and bias per patch, leaving out the
   tool, its outline and highlights (``_affine.match_affine``). A match that converges, correlates
   (``min_ncc``), is supported (``min_support``), pins the position (``min_isotropy``) and lies
   within ``drift_tol`` of the flow (``refind_radius`` when very good) replaces it, so drift does
   not accumulate while the point still looks as annotated. Where it does not (its appearance has
   changed), the flow stands: a failed anchor is no reason to lose a point.
3. *Appearance.* Each point keeps an adaptive template, its patch in the last frame where it was
   tracked with confidence. A patch that no longer correlates with it (``jump_ncc``) has changed
   suddenly: something covers the point.
4. *Neighbours and re-finding.* Points without a trusted flow, and occluded ones, move with their
   trusted neighbours (a weighted local affine fit of their displacements, ridge-regularised
   towards the global affine motion) and are looked for there, against the query-frame and the
   adaptive templates (within ``refind_radius``): an occluded point found again is visible again.
   A lost point (hidden, or its flow lost) whose estimate nothing covers any more is looked for at
   once further than a match reaches: an exhaustive correlation of its templates over a disc that
   grows with the frames it has been hidden (``search_px``, ``search_growth``, ``search_max``),
   away from the tool, its best places verified by the affine match
   (:mod:`~tt_viz.tracking.search`).
5. *Occlusion, on evidence only.* A point is occluded where the tool mask (grown by
   ``mask_margin``) covers it, where its appearance jumped, or where its flow failed outright
   (LK lost it, or forward–backward error above ``fb_lost``) and it was not re-found; it stays
   occluded until it is re-found. Anything else — slow drift, a failed anchor, an incoherent flow,
   a highlight — lowers its confidence, not its visibility. Hidden points keep a finite estimate.

*Any point, any role.* A point need not move with its group:

- A flow that fails the coherence check but that the point's own appearance follows (its patch
  there correlates with its recent appearance, and clearly better than at the group's estimate)
  starts a hypothesis of its own, followed by its own flow beside the point's usual tracking;
  held for ``own_after`` frames, with the annotated patch found there, it takes over: the point is
  *followed on its own evidence* (its own flow, forward–backward check and templates), not pulled
  to its group nor used to move or check the group's other points, and its confidence is scaled
  by ``own_confidence``. It rejoins its group when it is found again at the group's estimate, or
  moves with it for ``own_rejoin`` frames. ``TrackResult.own_motion`` says where.
- A point given on the tool mask (a tissue label on an instrument) is followed on the instrument
  from the start: its patch leaves the tissue out instead of the tool, and it is visible while on
  the mask. Two or more on one piece of the mask are one rigid instrument (below).
- *Rigid groups.* Points on one instrument — the tool's tip and shaft landmarks tracked without
  masks (a group smaller than ``min_group``), the tissue labels on one piece of the mask, points
  followed on their own evidence that have moved as one body — are tracked together by the
  instrument's appearance between them: one similarity per frame (:mod:`~tt_viz.tracking.rigid`).

With a query frame after frame 0 the tracker runs forward from the query frame, then backward to
frame 0 from the same start, reading the earlier frames in bounded chunks (``memory_mb``); memory
is otherwise flat in the number of frames.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator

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
    paired,
    reversed_before,
)
from tt_viz.tracking.lk_settings import LKSettings
from tt_viz.tracking.lk_state import TrackState
from tt_viz.tracking.preprocess import TrackerFrame, plain_gray, prepare_frame, tissue_mean

__all__ = ["LKTracker"]


class LKTracker:
    """Pyramidal Lucas–Kanade point tracker with drift control, evidence-based occlusion and
    tool-mask gating, for real endoscopic video (see the module docstring).

    Parameters
    ----------
    settings : LKSettings, optional
        The tracker's settings (default ``LKSettings()``), documented field by field there.
    """

    def __init__(self, *, settings: LKSettings | None = None) -> None:
        self.settings = LKSettings() if settings is None else settings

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
        """Track ``query_xy`` on frame ``query_frame`` through ``n_frames`` frames.

        See :class:`tt_viz.tracking.base.PointTracker` for the parameters. With ``masks``, the
        points are tissue points and the masks mark the tool that hides them.

        Parameters
        ----------
        groups : ndarray of int, shape (N,), optional
            Points of different groups move independently (e.g. tissue and tool points tracked
            together without masks): an untrusted point moves with the neighbours of its own
            group only, and flows are checked for coherence within their group.

        Returns
        -------
        TrackResult
            ``xy`` (T, N, 2) pixels, ``visible`` (T, N), ``confidence`` (T, N) in [0, 1]: 1 for
            an anchor match, ``exp(-fb_error / fb_threshold)`` for a trusted flow, 0.5 for a
            visible point placed by its neighbours, each times how well the patch still matches
            the point's recent appearance and, for a point followed on its own evidence, times
            ``own_confidence``; for a rigid group, its match's correlation; 0 where not
            visible. ``own_motion`` (T, N): where a point was followed on its own evidence.
        """
        settings = self.settings
        q = check_queries(query_xy, query_frame, n_frames)
        grp = np.zeros(q.shape[0], np.intp) if groups is None else np.asarray(groups, np.intp)
        if grp.shape != (q.shape[0],):
            raise ValueError(f"Expected groups of shape ({q.shape[0]},), got {grp.shape}")
        report = ProgressReporter(progress)
        T, N = n_frames, q.shape[0]
        xy = np.zeros((T, N, 2))
        vis = np.zeros((T, N), bool)
        conf = np.zeros((T, N))
        own = np.zeros((T, N), bool)
        if N == 0:
            report.advance(T)
            return TrackResult(xy=xy, visible=vis, confidence=conf, own_motion=own)

        state: TrackState | None = None
        ref_mean: float | None = None
        before: deque = deque()
        chunk = 1
        k = -1
        first: TrackerFrame | None = None
        for k, (rgb, mask) in enumerate(paired(frames, masks)):
            if k >= T:
                break
            mask = None if mask is None else np.asarray(mask, dtype=bool)
            if k < query_frame:
                if k == 0:
                    h, w = rgb.shape[:2]
                    chunk = max(1, int(settings.memory_mb * 2**20 // (rgb.size + h * w)))
                    before = deque(maxlen=chunk)
                before.append((np.ascontiguousarray(rgb), mask))
                continue
            if k == query_frame:
                ref_mean = tissue_mean(plain_gray(rgb), mask)
                first = prepare_frame(rgb, mask, None, settings)
                state = TrackState(settings, first, q, grp)
                est = state.first()
            else:
                assert state is not None
                est = state.step(prepare_frame(rgb, mask, ref_mean, settings))
            xy[k], vis[k], conf[k], own[k] = est.xy, est.visible, est.confidence, est.own
            report.advance()
        if k + 1 < T:
            raise ValueError(f"the frame source gave {k + 1} frames, expected {T}")

        if query_frame > 0:
            assert first is not None
            state = TrackState(settings, first, q, grp)

            def source() -> Iterator[tuple[NDArray[np.uint8], NDArray[np.bool_] | None]]:
                for rgb, mask in paired(frames, masks):
                    yield rgb, None if mask is None else np.asarray(mask, bool)

            for k, (rgb, mask) in reversed_before(source, query_frame, chunk, cached=before):
                est = state.step(prepare_frame(rgb, mask, ref_mean, settings))
                xy[k], vis[k], conf[k], own[k] = est.xy, est.visible, est.confidence, est.own
                report.advance()
        return TrackResult(xy=xy, visible=vis, confidence=conf, own_motion=own)
