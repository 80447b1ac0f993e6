"""The LK tracker's points that do not move with their group, mixed into
:class:`~tt_viz.tracking.lk_state.TrackState`: the hypotheses of points whose own flow and
appearance disagree with their group's, the points followed on their own evidence (re-found,
rejoining), and the rigid groups (an instrument's points tracked together, see
:mod:`~tt_viz.tracking.rigid`) — the tool landmarks without masks, the tissue labels on one
piece of the mask, and points followed on their own evidence that move as one body.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np
from numpy.typing import NDArray

from tt_viz.tracking.base import Array
from tt_viz.tracking.lk_patches import along_axis, on_mask
from tt_viz.tracking.lk_settings import LKSettings
from tt_viz.tracking.preprocess import TrackerFrame
from tt_viz.tracking.rigid import RigidGroup, pyramid

__all__ = ["OwnEvidence"]


class OwnEvidence:
    """Own-evidence tracking and rigid groups for :class:`~tt_viz.tracking.lk_state.TrackState`."""

    settings: LKSettings
    size: tuple[int, int]
    groups: NDArray[np.intp]
    small: NDArray[np.bool_]
    on_tool: NDArray[np.bool_]
    occluded: NDArray[np.bool_]
    own: NDArray[np.bool_]
    own_streak: NDArray[np.intp]
    agree_streak: NDArray[np.intp]
    differ_streak: NDArray[np.intp]
    shadow: Array
    shadow_v: Array
    velocity: Array
    recent: Array
    own_age: NDArray[np.intp]
    in_group: NDArray[np.bool_]
    dynamic: set[int]
    prev: TrackerFrame
    prev_xy: Array
    lk: dict[str, object]

    def _setup_groups(
        self,
        first: TrackerFrame,
        query_xy: Array,
        groups: NDArray[np.intp],
        mask_q: NDArray[np.bool_] | None,
    ) -> None:
        """The rigid groups known from the start: the points of groups too small to check one
        another (the tool landmarks without masks: two or more move as one rigid body; a point
        alone gets plain LK), and the points given on one piece of the tool mask."""
        settings = self.settings
        n = len(query_xy)
        self.rigid: list[tuple[NDArray[np.intp], RigidGroup]] = []
        first_pyramid: list[NDArray[np.float32]] = []  # made once, where a group needs it

        def rigid_group(
            members: NDArray[np.intp], support: NDArray[np.bool_] | None = None
        ) -> RigidGroup:
            if not first_pyramid:
                first_pyramid.extend(pyramid(first.plain, settings.group_levels + 1))
            return RigidGroup(
                first_pyramid,
                query_xy[members],
                half=settings.group_half,
                levels=settings.group_levels,
                support=support,
                min_ncc=settings.group_ncc,
                search_px=settings.group_search_px,
            )

        for g in np.unique(groups[self.small]):
            members = np.flatnonzero(groups == g)
            if members.size >= 2:
                self.rigid.append((members, rigid_group(members)))
        self.plain_lk = self.small.copy()
        for members, _ in self.rigid:
            self.plain_lk[members] = False
        # Points given on the tool, two or more on one piece of the mask: one rigid instrument,
        # tracked together by its appearance between them (only its pixels), visible while on
        # the mask; a point alone on its piece is followed on its own evidence.
        self.on_mask_rigid = np.zeros(n, bool)
        if mask_q is not None and self.on_tool.sum() >= 2:
            _, labels = cv2.connectedComponents(mask_q.astype(np.uint8), connectivity=8)
            px = np.clip(
                np.floor(query_xy).astype(np.intp), 0, [self.size[0] - 1, self.size[1] - 1]
            )
            lab = np.where(self.on_tool, labels[px[:, 1], px[:, 0]], 0)
            for piece in np.unique(lab[lab > 0]):
                members = np.flatnonzero(lab == piece)
                if members.size < 2:
                    continue
                members = along_axis(members, query_xy[members])
                group = rigid_group(members, support=labels == piece)
                if group.n_samples < 16:
                    continue
                self.rigid.append((members, group))
                self.on_mask_rigid[members] = True
                self.in_group[members] = True

    def _own_evidence(
        self,
        frame: TrackerFrame,
        idx: NDArray[np.intp],
        at: Array,
        flow_ok: NDArray[np.bool_],
        new_xy: Array,
    ) -> NDArray[np.bool_]:
        """Which of points ``idx`` their own appearance follows to ``at`` (M, 2): the patch
        there correlates with the point's recent appearance (``update_ncc``) and clearly better
        (``own_margin``) than at the estimate of its group's trusted flows."""
        settings = self.settings
        if idx.size == 0:
            return np.zeros(0, bool)
        src = np.flatnonzero(flow_ok & ~self.own)
        disp, _ = self._neighbours(src, idx, self.prev_xy, new_xy)
        at_group = self.prev_xy[idx] + disp
        own = self._scores(frame.stack, self.adaptive, idx, at)
        group = self._scores(frame.stack, self.adaptive, idx, at_group)
        group_ncc = np.where(group["support"] >= settings.min_support, group["ncc"], -1.0)
        win = (own["support"] >= settings.min_support) & (own["ncc"] >= settings.update_ncc)
        return win & (own["ncc"] > group_ncc + settings.own_margin)

    def _hypotheses(
        self,
        frame: TrackerFrame,
        raw: Array,
        fb: Array,
        flow_ok: NDArray[np.bool_],
        incoherent: NDArray[np.bool_],
        new_xy: Array,
        covered: Callable[[Array], NDArray[np.bool_]],
    ) -> NDArray[np.bool_]:
        """The points' own hypotheses (``self.shadow``): running ones follow their own flow
        while the point's appearance does; new ones start from flows that disagree with their
        group's; one held for ``own_after`` frames takes over where the point's annotated
        patch correlates there too (``min_ncc``; ``new_xy`` updated, the point followed on its
        own evidence from then on). Returns which points took their hypothesis this frame."""
        settings = self.settings
        n = len(raw)
        live = np.isfinite(self.shadow[:, 0])
        idx = np.flatnonzero(live)
        if idx.size:
            at = self.shadow[idx]
            p1, err, ran = self._lk(frame, at, at + self.shadow_v[idx])
            keep = ran & (err < settings.fb_threshold) & self._inside(p1)
            full = new_xy.copy()
            full[idx] = p1
            keep &= ~covered(full)[idx]
            keep[keep] = self._own_evidence(frame, idx[keep], p1[keep], flow_ok, new_xy)
            self.shadow_v[idx] = p1 - at
            self.shadow[idx] = np.where(keep[:, None], p1, np.nan)
            self.own_streak[idx] = np.where(keep, self.own_streak[idx] + 1, 0)
        cand = incoherent & ~self.own & ~self.small & self.has_template & ~self.occluded & ~live
        cand &= (fb < settings.fb_threshold) & self._inside(raw) & ~covered(raw)
        idx = np.flatnonzero(cand)
        if idx.size:
            win = self._own_evidence(frame, idx, raw[idx], flow_ok, new_xy)
            new = idx[win]
            self.shadow[new] = raw[new]
            self.shadow_v[new] = raw[new] - self.prev_xy[new]
            self.own_streak[new] = 1
        switched = np.zeros(n, bool)
        ready = np.flatnonzero(
            np.isfinite(self.shadow[:, 0]) & (self.own_streak >= settings.own_after)
        )
        if ready.size:
            at = self.shadow[ready]
            sc = self._scores(frame.stack, self.templates, ready, at)
            ok = (sc["ncc"] >= settings.min_ncc) & (sc["support"] >= settings.min_support)
            took = ready[ok]
            new_xy[took] = at[ok]
            self.velocity[took] = self.shadow_v[took]
            switched[took] = True
            self.own[took] = True
            self.occluded[took] = False
            self.shadow[took] = np.nan
            # A hypothesis whose annotated patch is never found is let go.
            stale = ready[~ok & (self.own_streak[ready] >= 3 * settings.own_after)]
            self.shadow[stale] = np.nan
            self.own_streak[took] = 0
            self.own_streak[stale] = 0
        return switched

    def _lone(
        self,
        frame: TrackerFrame,
        lone: NDArray[np.bool_],
        new_xy: Array,
        raw: Array,
        fb: Array,
        src: NDArray[np.intp],
        anchored: NDArray[np.bool_],
        accepted: NDArray[np.bool_],
        covered: Callable[[Array], NDArray[np.bool_]],
    ) -> None:
        """Points followed on their own evidence without a trusted flow this frame (``lone``):
        looked for at their group's estimate (found there, they rejoin the group), then where
        their own last motion takes them, then along their raw flow (taken where the patch
        there still looks like itself); elsewhere they move on by their own last motion, which
        fades. Updates ``new_xy``, ``anchored`` and ``accepted`` in place."""
        settings = self.settings
        prev_xy = self.prev_xy
        idx = np.flatnonzero(lone & ~self.on_tool)
        if idx.size and src.size:
            disp, _ = self._neighbours(src, idx, prev_xy, new_xy)
            trial = new_xy.copy()
            trial[idx] = prev_xy[idx] + disp
            idx = idx[self._inside(trial[idx]) & ~covered(trial)[idx]]
            if idx.size:
                found = self._refind(frame, idx, trial, src)
                back = idx[found]
                new_xy[back] = trial[back]
                anchored[back] = True
                self.own[back] = False
                self.agree_streak[back] = 0
        none = np.zeros(0, np.intp)
        left = lone & ~anchored
        new_xy[left] = prev_xy[left] + self.velocity[left]
        idx = np.flatnonzero(left & self._inside(new_xy) & ~covered(new_xy))
        if idx.size:
            found = self._refind(frame, idx, new_xy, none)
            anchored[idx[found]] = True
        idx = np.flatnonzero(lone & ~anchored & np.isfinite(fb))
        if idx.size:
            same = self._looks_like(frame, idx, raw[idx]) >= settings.min_ncc
            same &= self._inside(raw[idx]) & ~covered(raw)[idx]
            same &= ~self.occluded[idx] | (fb[idx] < settings.fb_threshold)
            accepted[idx[same]] = True
            new_xy[idx[same]] = raw[idx[same]]

    def _rejoin(
        self,
        prev_xy: Array,
        new_xy: Array,
        good: NDArray[np.bool_],
        apart: NDArray[np.bool_],
    ) -> None:
        """A point followed on its own evidence whose motion agrees with its group's trusted
        flows again (within ``coherence_tol``) for ``own_rejoin`` frames in a row rejoins its
        group (a point given on the tool never does)."""
        settings = self.settings
        idx = np.flatnonzero(self.own & ~self.on_tool & good)
        agree = np.zeros(len(good), bool)
        differ = np.zeros(len(good), bool)
        if idx.size and settings.coherence_tol is not None:
            src = np.flatnonzero(good & ~apart)
            if src.size >= 3:
                disp, _ = self._neighbours(src, idx, prev_xy, new_xy)
                res = np.linalg.norm(new_xy[idx] - prev_xy[idx] - disp, axis=1)
                agree[idx] = res < settings.coherence_tol
                # Faster than tissue moves unlike its neighbours: an instrument's motion.
                differ[idx] = res > 3.0 * settings.coherence_tol
        self.agree_streak = np.where(agree, self.agree_streak + 1, 0)
        self.differ_streak = np.where(differ, self.differ_streak + 1, 0)
        back = self.own & (self.agree_streak >= settings.own_rejoin)
        if back.any():
            self.own &= ~back
            self.agree_streak[back] = 0

    def _history(self, frame: TrackerFrame, xy: Array, visible: NDArray[np.bool_]) -> None:
        """Keep the last ``own_after + 1`` positions of the points followed on their own
        evidence; two or more of one group that have moved as one rigid body over them (their
        distances unchanged within ``coherence_tol``, each moving more than a pixel a frame and
        unlike its group's trusted flows by more than ``3 coherence_tol`` in each of those
        frames) are one instrument: from the next frame on they are tracked together by its
        appearance between them (a rigid group cut from this frame; let go again when it has been
        lost for ``own_after`` frames)."""
        settings = self.settings
        w = settings.own_after
        if w <= 0:
            return
        self.recent = np.concatenate([self.recent[1:], xy[None]], axis=0)
        alive = self.own & visible & ~self.in_group
        self.own_age = np.where(alive, self.own_age + 1, 0)
        # Moving together, and unlike their group, over the whole window.
        ready = np.flatnonzero((self.own_age > w) & (self.differ_streak >= w))
        if ready.size < 2:
            return
        path = self.recent[:, ready]  # (w + 1, M, 2)
        moving = np.linalg.norm(np.diff(path, axis=0), axis=-1).min(axis=0) > 1.0
        d = np.linalg.norm(path[:, :, None] - path[:, None, :], axis=-1)  # (w + 1, M, M)
        tol = settings.coherence_tol if settings.coherence_tol is not None else 1.5
        rigid = (d.max(axis=0) - d.min(axis=0)) < tol
        same = self.groups[ready][:, None] == self.groups[ready][None, :]
        link = rigid & same & moving[:, None] & moving[None, :]
        np.fill_diagonal(link, False)
        # Connected sets of linked points (a handful of points: a few matrix products).
        reach = link | np.eye(ready.size, dtype=bool)
        for _ in range(ready.size):
            reach = (reach.astype(np.int64) @ reach.astype(np.int64)) > 0
        done = np.zeros(ready.size, bool)
        for i in range(ready.size):
            members = np.flatnonzero(reach[i] & ~done)
            done |= reach[i]
            if members.size < 2:
                continue
            ids = along_axis(ready[members], xy[ready[members]])
            group = RigidGroup(
                pyramid(frame.plain, settings.group_levels + 1),
                xy[ids],
                half=settings.group_half,
                levels=settings.group_levels,
                min_ncc=settings.group_ncc,
                search_px=settings.group_search_px,
            )
            if group.n_samples < 16:
                continue
            step = self.recent[-1, ids] - self.recent[-2, ids]
            group.velocity[2:] = step.mean(axis=0)
            self.rigid.append((ids, group))
            self.in_group[ids] = True
            self.dynamic.add(id(group))

    def _rigid(
        self, frame: TrackerFrame, new_xy: Array, visible: NDArray[np.bool_], conf: Array
    ) -> tuple[Array, NDArray[np.bool_], Array]:
        """Points of rigid groups (see :mod:`~tt_viz.tracking.rigid`): each group's similarity
        from its instrument's appearance; visible where the group was found and inside the image,
        with the match's correlation as confidence."""
        stacks = pyramid(frame.plain, self.settings.group_levels + 1)
        new_xy, visible, conf = new_xy.copy(), visible.copy(), conf.copy()
        # A group found while tracking that is lost for a few frames was no instrument (or has
        # left): its points are followed one by one again.
        keep = []
        for members, group in self.rigid:
            if id(group) in self.dynamic and group.lost >= self.settings.own_after:
                self.dynamic.discard(id(group))
                self.in_group[members] = False
            else:
                keep.append((members, group))
        self.rigid = keep
        for members, group in self.rigid:
            pose = group.step(stacks)
            new_xy[members] = pose.xy
            seen = pose.found & self._inside(pose.xy)
            if self.on_mask_rigid[members[0]]:
                seen &= on_mask(frame.mask, pose.xy)
            visible[members] = seen
            self.occluded[members] = ~seen
            conf[members] = np.where(seen, float(np.clip(pose.ncc, 0.0, 1.0)), 0.0)
        return new_xy, visible, conf

    def _plain(
        self,
        frame: TrackerFrame,
        new_xy: Array,
        visible: NDArray[np.bool_],
        conf: Array,
        covered: Callable[[Array], NDArray[np.bool_]],
    ) -> tuple[Array, NDArray[np.bool_], Array]:
        """Points of small groups: plain pyramidal LK on the plain grey frames from their last
        position (OpenCV's answer as it is, as :class:`~tt_viz.tracking.baselines.PlainLKTracker`
        gives it); visible where LK found them with a
        forward–backward error below ``fb_lost``, inside the image and off the tool mask."""
        settings = self.settings
        idx = np.flatnonzero(self.plain_lk)
        # OpenCV's pixel centres are at whole coordinates (ours at +0.5).
        p0 = (self.prev_xy[idx] - 0.5).astype(np.float32).reshape(-1, 1, 2)
        lk = self.lk
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(self.prev.plain, frame.plain, p0, None, **lk)
        p0b, st2, _ = cv2.calcOpticalFlowPyrLK(
            frame.plain, self.prev.plain, p1, p0.copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk
        )
        p1 = p1.reshape(-1, 2).astype(np.float64) + 0.5
        found = (st1.ravel() == 1) & np.isfinite(p1).all(axis=1)
        fb = np.linalg.norm(p0b.reshape(-1, 2) - p0.reshape(-1, 2), axis=1)
        fb = np.where(found & (st2.ravel() == 1), fb, np.inf)
        xy = np.where(np.isfinite(p1).all(axis=1)[:, None], p1, self.prev_xy[idx])
        new_xy = new_xy.copy()
        new_xy[idx] = xy
        seen = (fb < settings.fb_lost) & self._inside(xy) & ~covered(new_xy)[idx]
        visible = visible.copy()
        visible[idx] = seen
        self.occluded[idx] = ~seen
        conf = conf.copy()
        conf[idx] = np.where(seen, np.exp(-np.minimum(fb, 1e3) / settings.fb_threshold), 0.0)
        return new_xy, visible, conf
