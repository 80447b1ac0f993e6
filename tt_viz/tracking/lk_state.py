"""The LK tracker's per-point state in one direction of a run, and its step to the next frame.

:class:`TrackState` holds, for every point, its templates (the query frame's patch and an
adaptive one), its last position and whether it is occluded; :meth:`TrackState.step` does, for
all points at once, the flow, anchor, neighbour re-find, appearance and occlusion stages
described in :mod:`tt_viz.tracking.lk`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from tt_viz.tracking._affine import Templates, make_templates
from tt_viz.tracking.base import Array
from tt_viz.tracking.lk_own import OwnEvidence
from tt_viz.tracking.lk_patches import PatchMatching, disc_offsets, off_tool, on_mask, touches
from tt_viz.tracking.lk_settings import LKSettings
from tt_viz.tracking.neighbours import neighbour_displacement
from tt_viz.tracking.preprocess import TrackerFrame, grow_mask, union

__all__ = ["Step", "TrackState"]


@dataclass(frozen=True)
class Step:
    """The points in one frame: positions (N, 2) pixels, visibility (N,), confidence (N,) in
    [0, 1], and which are followed on their own evidence (N,) (not pulled to their group)."""

    xy: Array
    visible: NDArray[np.bool_]
    confidence: Array
    own: NDArray[np.bool_] | None = None


class TrackState(PatchMatching, OwnEvidence):
    """The tracker's state while it runs through the frames in one direction."""

    def __init__(
        self,
        settings: LKSettings,
        first: TrackerFrame,
        query_xy: Array,
        groups: NDArray[np.intp],
    ) -> None:
        self.settings = settings
        self.groups = groups
        self.size = (first.gray.shape[1], first.gray.shape[0])
        self.gray_q = first.gray
        self.q_xy = query_xy
        self.q_pts = query_xy.astype(np.float32).reshape(-1, 1, 2)
        n = len(query_xy)
        mask_q = first.mask
        self.off_vis = disc_offsets(settings.mask_margin, 1.0)
        # Sparse samples are enough to see a tool (more than 4 px across) within the radius.
        self.off_trust = disc_offsets(settings.trust_radius, 4.0)
        self.off_wide = disc_offsets(settings.trust_radius * 2**settings.refind_levels, 4.0)
        self.lk = settings.lk_params
        hidden = np.zeros(n, bool)
        # Points given on the tool mask (a "tissue" label on an instrument) are followed on the
        # instrument: their own flow, their patch on the tool (the tissue around left out), and
        # they are visible while on the mask.
        self.on_tool = np.zeros(n, bool)
        if mask_q is not None:
            self.on_tool = self._inside(query_xy) & on_mask(mask_q, query_xy)
            hidden = touches(mask_q, query_xy, self.off_vis) & ~self.on_tool
        # A point needs its own appearance in the query frame to be anchored and re-found.
        self.has_template = self._inside(query_xy) & ~hidden
        self.prev = first
        self.prev_xy = query_xy.copy()
        self.occluded = ~self.has_template
        self.since_anchor = 0
        # Followed on its own evidence (not pulled to its group: see step); the streaks count
        # the frames its motion disagreed, or (while own) agreed, with its group's.
        self.own = self.on_tool.copy()
        self.own_streak = np.zeros(n, np.intp)
        self.shadow = np.full((n, 2), np.nan)  # the points' own hypotheses (NaN: none)
        # The last positions of the points followed on their own evidence, for finding those
        # that move as one instrument (see _history).
        self.recent = np.broadcast_to(query_xy, (max(settings.own_after, 0) + 1, n, 2)).copy()
        self.own_age = np.zeros(n, np.intp)
        self.in_group = np.zeros(n, bool)
        self.dynamic: set[int] = set()  # rigid groups found while tracking (see _history)
        self.shadow_v = np.zeros((n, 2))
        self.agree_streak = np.zeros(n, np.intp)
        self.differ_streak = np.zeros(n, np.intp)
        self.velocity = np.zeros((n, 2))
        self.hidden_for = np.zeros(n, np.intp)  # frames since last seen
        exclude = union(grow_mask(mask_q, settings.edge_px), first.glare)
        self.exclude_tool: NDArray[np.float32] | None = None
        half = settings.window // 2
        self.templates = make_templates(
            first.stack[..., 0], query_xy, half, exclude, step=settings.patch_step
        )
        if self.on_tool.any():
            assert mask_q is not None
            idx = np.flatnonzero(self.on_tool)
            on = make_templates(
                first.stack[..., 0], query_xy[idx], half, off_tool(mask_q, settings, first.glare),
                step=settings.patch_step,
            )  # fmt: skip
            self.templates.values[idx] = on.values
            self.templates.weights[idx] = on.weights
        # The adaptive templates start as the query ones and follow the point's appearance.
        self.adaptive = Templates(
            offsets=self.templates.offsets,
            values=self.templates.values.copy(),
            weights=self.templates.weights.copy(),
            window_sum=self.templates.window_sum,
        )
        self.exclude: NDArray[np.float32] | None = None
        self.linear = np.broadcast_to(np.eye(2), (n, 2, 2)).copy()
        # Groups too small to check one another (tool landmarks tracked without masks): two or
        # more points move as one rigid body (RigidGroup); a point alone gets plain LK.
        sizes = np.bincount(groups, minlength=int(groups.max()) + 1 if n else 1)
        self.small = (sizes[groups] < settings.min_group) & (sizes.size > 1)
        self._setup_groups(first, query_xy, groups, mask_q)

    def _neighbours(
        self,
        src: NDArray[np.intp],
        dst: NDArray[np.intp],
        from_xy: Array,
        to_xy: Array,
        *,
        leave_out: bool = False,
    ) -> tuple[Array, Array]:
        """Displacement (``to - from``) at points ``dst`` interpolated from points ``src``, within
        each group only. Returns displacements (D, 2) and their gradients (D, 2, 2) (zero for a
        group without sources). ``leave_out``: a point in both sets does not predict itself."""
        settings = self.settings
        disp = np.zeros((dst.size, 2))
        grad = np.zeros((dst.size, 2, 2))
        for g in np.unique(self.groups[dst]):
            s = src[self.groups[src] == g]
            sel = np.flatnonzero(self.groups[dst] == g)
            d = dst[sel]
            exclude = None
            if leave_out:
                pos = np.full(self.groups.size, -1, dtype=np.intp)
                pos[s] = np.arange(s.size)
                exclude = pos[d]
            res = neighbour_displacement(
                from_xy[s],
                to_xy[s] - from_xy[s],
                from_xy[d],
                k=settings.neighbours,
                ridge=settings.neighbour_ridge,
                exclude=exclude,
                return_gradient=True,
            )
            disp[sel], grad[sel] = res
        return disp, grad

    def _incoherent(
        self, prev_xy: Array, new_xy: Array, ok: NDArray[np.bool_]
    ) -> NDArray[np.bool_]:
        """Flows that disagree with their neighbours' motion by more than ``coherence_tol`` and
        by more than ``coherence_factor`` times the median disagreement of their group.

        Leave-one-out prediction of each flow from the others of its group, twice: the second
        round leaves out the flows the first one flagged, so one dragged point does not condemn
        its neighbours. Groups with fewer than 4 trusted flows are not checked.
        """
        settings = self.settings
        out = np.zeros(len(ok), bool)
        for g in np.unique(self.groups[ok]):
            src = np.flatnonzero(ok & (self.groups == g))
            if src.size < 4:
                continue
            flagged = np.zeros(src.size, bool)
            disp = new_xy[src] - prev_xy[src]
            for _ in range(2):
                keep = src[~flagged]
                if keep.size < 3:
                    break
                pred, _ = self._neighbours(keep, src, prev_xy, new_xy, leave_out=True)
                res = np.linalg.norm(disp - pred, axis=1)
                tol = max(
                    settings.coherence_tol,
                    settings.coherence_factor * float(np.median(res[~flagged])),
                )
                flagged = res > tol
                if not flagged.any():
                    break  # nothing to leave out: a second round would give the same
            out[src] = flagged
        return out

    def first(self) -> Step:
        """The query frame: each point where it was given, visible (confidence 1) where it has a
        template."""
        vis = self.has_template.copy()
        return Step(self.q_xy.copy(), vis, vis.astype(np.float64), self.own.copy())

    def _flow(
        self, frame: TrackerFrame
    ) -> tuple[Array, Array, NDArray[np.bool_], Array, NDArray[np.bool_]]:
        """Frame-to-frame LK of every point with a template, checked forward–backward.

        Returns the positions (N, 2) of the trusted flows (previous positions elsewhere), the raw
        forward positions (N, 2) (previous ones where LK did not run or lost the point), which
        flows are trusted (not occluded, forward–backward error below ``fb_threshold``, clear of
        the tool, coherent with the neighbours), the forward–backward errors (N,) (inf where
        LK lost the point) and which flows failed the coherence check alone.

        A point followed on its own evidence that moved in the last frame is also tracked from
        where that motion takes it (a fast instrument); the better of its two flows stands. Its
        flow is not checked against its group's, nor does it take part in their check.
        """
        settings = self.settings
        n = self.q_xy.shape[0]
        prev_xy = self.prev_xy
        fb = np.full(n, np.inf)
        raw = prev_xy.copy()
        idx = np.flatnonzero(self.has_template)
        if idx.size:
            p1, err, ran = self._lk(frame, prev_xy[idx], None)
            raw[idx[ran]] = p1[ran]
            fb[idx] = err
        fast = self.own & self.has_template & (np.linalg.norm(self.velocity, axis=1) > 0.5)
        idx = np.flatnonzero(fast)
        if idx.size:
            p1, err, ran = self._lk(frame, prev_xy[idx], prev_xy[idx] + self.velocity[idx])
            better = ran & (err < fb[idx])
            raw[idx[better]] = p1[better]
            fb[idx[better]] = err[better]
        flow_ok = (fb < settings.fb_threshold) & ~self.occluded
        new_xy = np.where(flow_ok[:, None], raw, prev_xy)
        if frame.mask is not None:
            # The pyramid's coarse levels see a nearby tool and are dragged by it.
            near = touches(frame.mask, new_xy, self.off_trust)
            near |= touches(frame.mask, prev_xy, self.off_trust)
            flow_ok &= ~(near & ~self.on_tool)
        flow_ok &= self._inside(new_xy, 1.0)
        incoherent = np.zeros(n, bool)
        if settings.coherence_tol is not None:
            incoherent = self._incoherent(prev_xy, new_xy, flow_ok & ~self.own)
            flow_ok &= ~incoherent
        return new_xy, raw, flow_ok, fb, incoherent

    def _lk(
        self, frame: TrackerFrame, p: Array, guess: Array | None
    ) -> tuple[Array, Array, NDArray[np.bool_]]:
        """Pyramidal LK of points ``p`` (M, 2) from the previous frame (from ``guess`` where
        given), checked back: positions (M, 2), forward–backward errors (M,) (inf where LK lost
        the point) and where LK ran (M,)."""
        lk = self.lk
        p0 = p.astype(np.float32).reshape(-1, 1, 2)
        if guess is None:
            p1, st1, _ = cv2.calcOpticalFlowPyrLK(self.prev.gray, frame.gray, p0, None, **lk)
        else:
            g = guess.astype(np.float32).reshape(-1, 1, 2)
            p1, st1, _ = cv2.calcOpticalFlowPyrLK(
                self.prev.gray, frame.gray, p0, g, flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk
            )
        p0b, st2, _ = cv2.calcOpticalFlowPyrLK(
            frame.gray, self.prev.gray, p1, p0.copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk
        )
        p1 = p1.reshape(-1, 2).astype(np.float64)
        err = np.linalg.norm(p0b.reshape(-1, 2) - p0.reshape(-1, 2), axis=1)
        ran = (st1.ravel() == 1) & np.isfinite(p1).all(axis=1)
        return p1, np.where(ran & (st2.ravel() == 1), err, np.inf), ran

    def step(self, frame: TrackerFrame) -> Step:
        """Track from the previous frame to ``frame``."""
        settings = self.settings
        n = self.q_xy.shape[0]
        prev_xy = self.prev_xy
        mask = frame.mask
        no = np.zeros(n, bool)
        exclude = union(grow_mask(mask, settings.edge_px), frame.glare)
        # Converted once: every patch match of this frame samples it.
        self.exclude = None if exclude is None else exclude.astype(np.float32)
        if self.on_tool.any():
            off = (
                off_tool(mask, settings, frame.glare)
                if mask is not None
                else np.ones(frame.gray.shape, bool)
            )
            self.exclude_tool = off.astype(np.float32)

        def hidden_at(xy: Array, idx: NDArray[np.intp]) -> NDArray[np.bool_]:
            """Whether points ``idx`` would be hidden at ``xy`` (M, 2) by the tool: a tissue
            point under the (grown) mask, a point on the tool off it."""
            tool = self.on_tool[idx]
            out = touches(mask, xy, self.off_vis) if mask is not None else np.zeros(len(xy), bool)
            if tool.any():
                out[tool] = ~on_mask(mask, xy[tool])
            return out

        every = np.arange(n)

        def covered(xy: Array) -> NDArray[np.bool_]:
            return hidden_at(xy, every) if mask is not None or self.on_tool.any() else no

        # 1. Flow of every point; trusted where it passes the checks.
        new_xy, raw, flow_ok, fb, incoherent = self._flow(frame)

        # 1b. A flow that disagrees with its group's but that the point's own appearance follows
        # (a tissue label on an instrument, tissue moving unlike its region) starts a hypothesis
        # of its own, followed by its own flow beside the point's usual tracking; one that its
        # own appearance keeps following for own_after frames, and where the point's annotated
        # patch is then found, takes over: the point is followed on its own evidence from then
        # on (self.own), no longer pulled to its group.
        switched = no.copy()
        if settings.own_after > 0:
            switched = self._hypotheses(frame, raw, fb, flow_ok, incoherent, new_xy, covered)
            flow_ok |= switched
        apart = self.own | np.isfinite(self.shadow[:, 0])  # not sources for their groups

        # 2. Anchor the trusted ones against their appearance in the query frame.
        anchored = no.copy()
        self.since_anchor += 1
        if self.since_anchor >= settings.refine_every:
            self.since_anchor = 0
            idx = np.flatnonzero(flow_ok & ~covered(new_xy) & ~switched)
            if idx.size:
                start = new_xy[idx]
                ok, m = self._match(
                    frame.stack, self.templates, idx, start, start, self.linear[idx], False
                )
                new_xy[idx[ok]] = m.xy[ok]
                anchored[idx[ok]] = True
        anchored |= switched

        # 3. The rest move with their group's trusted neighbours and are looked for there, then,
        # where that fails, along their own raw flow (which re-acquires a point that reappears).
        # A group with fewer than 3 trusted flows (a fast instrument tracked without masks) has
        # only its raw flows: its points follow them (plain LK's answer), visible where the
        # patch still looks like itself. A point followed on its own evidence moves on by its
        # own last motion instead, and is looked for there.
        moved = ~flow_ok
        accepted = no.copy()
        if moved.any():
            trusted = anchored if (anchored & ~apart).sum() >= 3 else flow_ok
            trusted = trusted & ~apart
            # Fewer than 3 trusted neighbours cannot give a group's rotation: no better than
            # each point's own flow.
            n_trusted = np.bincount(self.groups[trusted], minlength=self.groups.max() + 1)
            alone = (n_trusted[self.groups] < 3) & ~self.own
            idx = np.flatnonzero(moved & alone & self.has_template & np.isfinite(fb))
            if idx.size:
                same = self._looks_like(frame, idx, raw[idx]) >= settings.min_ncc
                same &= self._inside(raw[idx])
                # An occluded point is taken back only on a clean flow.
                same &= ~self.occluded[idx] | (fb[idx] < settings.fb_threshold)
                accepted[idx[same]] = True
            # Nothing better than plain LK in such a group: its points follow their raw flow.
            follow = moved & alone & self.has_template
            new_xy[follow] = raw[follow]
            src = np.flatnonzero(trusted | accepted)
            rest = moved & ~accepted & ~follow & ~self.own
            dst = np.flatnonzero(rest)
            disp, _ = self._neighbours(src, dst, prev_xy, new_xy)
            new_xy[dst] = prev_xy[dst] + disp
            look = rest & self.has_template & self._inside(new_xy) & ~covered(new_xy)
            idx = np.flatnonzero(look)
            if idx.size:
                found = self._refind(frame, idx, new_xy, src)
                anchored[idx[found]] = True
            second = rest & ~anchored & self.has_template & self._inside(raw) & ~covered(raw)
            second &= np.linalg.norm(raw - new_xy, axis=1) > 1.0
            idx = np.flatnonzero(second)
            if idx.size:
                trial = new_xy.copy()
                trial[idx] = raw[idx]
                found = self._refind(frame, idx, trial, src)
                new_xy[idx[found]] = trial[idx[found]]
                anchored[idx[found]] = True
            lone = moved & self.own & self.has_template
            if lone.any():
                self._lone(frame, lone, new_xy, raw, fb, src, anchored, accepted, covered)
            # 3b. A lost point (hidden, or its flow lost this frame) is looked for again at
            # once, further than a match reaches, wherever around its estimate nothing covers
            # it any more.
            lost = (rest | lone) & ~anchored & ~accepted & self.has_template
            lost &= (self.occluded | ~(fb < settings.fb_lost)) & self._inside(new_xy)
            lost &= ~covered(new_xy)
            idx = np.flatnonzero(lost)
            if idx.size:
                found = self._reacquire(frame, idx, new_xy, src, hidden_at)
                anchored[idx[found]] = True

        # 4. Appearance against the adaptive templates: a sudden change means something covers
        # the point.
        inside = self._inside(new_xy)
        check = np.flatnonzero(self.has_template & inside)
        ncc = np.ones(n)
        ncc[check] = self._looks_like(frame, check, new_xy[check])
        jumped = (ncc < settings.jump_ncc) & ~anchored

        # 5. Occlusion on evidence only; an occluded point stays so until it is re-found.
        on_tool = covered(new_xy)
        lost_flow = ~(fb < settings.fb_lost) & ~anchored & ~accepted & ~flow_ok
        self.occluded = (
            (self.occluded & ~anchored) | lost_flow | jumped | on_tool | ~self.has_template
        )
        visible = ~self.occluded & inside
        confident = visible & (anchored | flow_ok) & (ncc >= settings.update_ncc)
        upd = np.flatnonzero(confident)
        if upd.size:
            fresh = self._cut(frame, upd, new_xy[upd])
            self.adaptive.values[upd] = fresh.values
            self.adaptive.weights[upd] = fresh.weights
        self._rejoin(prev_xy, new_xy, flow_ok & visible, apart)
        tracked = visible & (anchored | flow_ok | accepted)
        self.velocity = np.where(tracked[:, None], new_xy - prev_xy, 0.5 * self.velocity)
        self.hidden_for = np.where(visible, 0, self.hidden_for + 1)
        quality = np.clip((ncc - settings.jump_ncc) / (1.0 - settings.jump_ncc), 0.0, 1.0)
        flow_conf = np.exp(-np.minimum(fb, 1e3) / settings.fb_threshold)
        conf = np.where(anchored, 1.0, np.where(flow_ok, flow_conf, 0.5)) * quality
        # On its own evidence alone (no group to back it): said by the confidence.
        conf = np.where(self.own, settings.own_confidence * conf, conf)
        conf = np.where(visible, conf, 0.0)
        if self.plain_lk.any():
            new_xy, visible, conf = self._plain(frame, new_xy, visible, conf, covered)
        if self.rigid:
            new_xy, visible, conf = self._rigid(frame, new_xy, visible, conf)
        self._history(frame, new_xy, visible)
        self.prev = frame
        self.prev_xy = new_xy
        return Step(new_xy.copy(), visible, conf, self.own.copy())
