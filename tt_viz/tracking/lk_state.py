"""The LK tracker's per-point state in one direction of a run, and its step to the next frame.

:class:`TrackState` holds, for every point, its templates (the query frame's patch and an
adaptive one), its last position and whether it is occluded; :meth:`TrackState.step` does, for
all points at once, the flow, anchor, neighbour re-find, appearance and occlusion stages
described in :mod:`tt_viz.tracking.lk`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from tt_viz.tracking._affine import (
    AffineMatch,
    Templates,
    make_templates,
    match_affine,
    patch_scores,
)
from tt_viz.tracking.base import Array
from tt_viz.tracking.lk_settings import LKSettings
from tt_viz.tracking.neighbours import neighbour_displacement
from tt_viz.tracking.preprocess import TrackerFrame, grow_mask, union
from tt_viz.tracking.rigid import RigidGroup, pyramid

__all__ = ["Step", "TrackState", "disc_offsets", "touches"]


def disc_offsets(radius: float, step: float = 2.0) -> NDArray[np.intp]:
    """Integer pixel offsets (K, 2) covering a disc of ``radius`` px with spacing ``step``."""
    r = int(np.ceil(radius))
    if r <= 0:
        return np.zeros((1, 2), dtype=np.intp)
    g = np.arange(-r, r + 1, max(1, int(step)))
    g = np.unique(np.concatenate([g, [-r, 0, r]]))
    ox, oy = np.meshgrid(g, g)
    keep = ox**2 + oy**2 <= radius**2 + 1e-9
    return np.stack([ox[keep], oy[keep]], axis=-1).astype(np.intp)


def touches(mask: NDArray[np.bool_], xy: Array, offsets: NDArray[np.intp]) -> NDArray[np.bool_]:
    """Whether any pixel at ``xy + offsets`` is set in ``mask``; xy (N, 2) -> (N,) bool."""
    h, w = mask.shape
    px = np.floor(xy).astype(np.intp)
    px = np.clip(px, [-(2**20), -(2**20)], [2**20, 2**20])
    pts = px[:, None, :] + offsets[None, :, :]  # (N, K, 2)
    inside = (pts[..., 0] >= 0) & (pts[..., 0] < w) & (pts[..., 1] >= 0) & (pts[..., 1] < h)
    xs = np.clip(pts[..., 0], 0, w - 1)
    ys = np.clip(pts[..., 1], 0, h - 1)
    return (mask[ys, xs] & inside).any(axis=1)


@dataclass(frozen=True)
class Step:
    """The points in one frame: positions (N, 2) pixels, visibility (N,), confidence (N,) in
    [0, 1]."""

    xy: Array
    visible: NDArray[np.bool_]
    confidence: Array


class TrackState:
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
        if mask_q is not None:
            hidden = touches(mask_q, query_xy, self.off_vis)
        # A point needs its own appearance in the query frame to be anchored and re-found.
        self.has_template = self._inside(query_xy) & ~hidden
        self.prev = first
        self.prev_xy = query_xy.copy()
        self.occluded = ~self.has_template
        self.since_anchor = 0
        exclude = union(grow_mask(mask_q, settings.edge_px), first.glare)
        half = settings.window // 2
        self.templates = make_templates(
            first.stack[..., 0], query_xy, half, exclude, step=settings.patch_step
        )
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
        self.rigid: list[tuple[NDArray[np.intp], RigidGroup]] = []
        rigid_levels = settings.group_levels + 1
        first_pyramid = None
        for g in np.unique(groups[self.small]):
            members = np.flatnonzero(groups == g)
            if members.size < 2:
                continue
            if first_pyramid is None:
                first_pyramid = pyramid(first.plain, rigid_levels)
            group = RigidGroup(
                first_pyramid,
                query_xy[members],
                half=settings.group_half,
                levels=settings.group_levels,
                min_ncc=settings.group_ncc,
                search_px=settings.group_search_px,
            )
            self.rigid.append((members, group))
        self.plain_lk = self.small.copy()
        for members, _ in self.rigid:
            self.plain_lk[members] = False

    def _inside(self, xy: Array, margin: float = 0.0) -> NDArray[np.bool_]:
        w, h = self.size
        return (
            (xy[:, 0] >= margin)
            & (xy[:, 0] < w - margin)
            & (xy[:, 1] >= margin)
            & (xy[:, 1] < h - margin)
        )

    def _lk_from_query(
        self, gray: NDArray[np.uint8], idx: NDArray[np.intp], guess: Array, levels: int
    ) -> tuple[Array, NDArray[np.bool_]]:
        """Translation LK from the query frame to ``gray`` for points ``idx`` from ``guess``
        (M, 2), checked back against the query positions; positions (M, 2) and which passed."""
        params = dict(self.lk, maxLevel=min(levels, self.settings.levels))
        q = self.q_pts[idx]
        g = guess.astype(np.float32).reshape(-1, 1, 2)
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
        a, st1, _ = cv2.calcOpticalFlowPyrLK(self.gray_q, gray, q, g, flags=flags, **params)
        qb, st2, _ = cv2.calcOpticalFlowPyrLK(gray, self.gray_q, a, q.copy(), flags=flags, **params)
        a = a.reshape(-1, 2).astype(np.float64)
        err = np.linalg.norm(qb.reshape(-1, 2) - self.q_xy[idx], axis=1)
        ok = (st1.ravel() == 1) & (st2.ravel() == 1) & np.isfinite(a).all(axis=1)
        return a, ok & (err < self.settings.fb_threshold)

    def _match(
        self,
        stack: NDArray[np.float32],
        templates: Templates,
        idx: NDArray[np.intp],
        start: Array,
        guess: Array,
        linear: Array,
        lost: bool,
    ) -> tuple[NDArray[np.bool_], AffineMatch]:
        """Affine-match ``templates`` of points ``idx`` (from ``guess`` (M, 2), ``linear``
        (M, 2, 2)); accept matches close to ``start`` (M, 2); keep the accepted warps; return
        which matched (M,) and the match."""
        settings = self.settings
        m = match_affine(
            stack, templates, idx, guess, linear, self.exclude,
            iterations=settings.match_iterations, tol=settings.match_tol,
        )  # fmt: skip
        sv = np.linalg.svd(m.linear, compute_uv=False)  # (M, 2)
        sane = (sv[:, 1] > 0.5) & (sv[:, 0] < 2.0) & (sv[:, 0] < 1.5 * sv[:, 1])
        sane &= np.linalg.det(m.linear) > 0
        # A confident match may correct a flow dragged off by more than drift_tol.
        wide = np.full(idx.size, lost) | (m.ncc >= settings.sure_ncc)
        radius = np.where(wide, settings.refind_radius, settings.drift_tol)
        # A patch that is flat or an edge (say, half a vessel beside the tool) does not pin the
        # position along the edge: such a match would slide; keep the flow / neighbour estimate.
        ok = m.converged & sane & (m.ncc >= settings.min_ncc) & (m.support >= settings.min_support)
        ok &= m.isotropy >= settings.min_isotropy
        ok &= np.linalg.norm(m.xy - start, axis=1) < radius
        self.linear[idx[ok]] = m.linear[ok]
        return ok, m

    def _refind(
        self, frame: TrackerFrame, idx: NDArray[np.intp], new_xy: Array, src: NDArray[np.intp]
    ) -> NDArray[np.bool_]:
        """Look for points ``idx`` near their estimates ``new_xy[idx]`` (updated in place where
        found), against their adaptive templates, then their query-frame ones; ``src`` are the
        points placed reliably this frame. Returns which were found.

        The affine match starts at the estimate, with the warp of the neighbours' deformation
        since the query frame; where it fails, a translation LK from the query frame (at a coarser
        level where the tool is far enough not to drag it) widens the basin and the query-frame
        match is tried from there.
        """
        settings = self.settings
        start = new_xy[idx]
        linear = self.linear[idx].copy()
        if src.size >= 3:
            _, g = self._neighbours(src, idx, self.q_xy, new_xy)
            linear = np.eye(2) + g
        found = np.zeros(idx.size, bool)
        for templates in (self.adaptive, self.templates):
            todo = np.flatnonzero(~found)
            if todo.size == 0:
                return found
            ok, m = self._match(
                frame.stack, templates, idx[todo], start[todo], start[todo], linear[todo], True
            )
            new_xy[idx[todo[ok]]] = m.xy[ok]
            found[todo[ok]] = True
        # Widen the search only where the point does not look like itself at the estimate.
        retry = np.flatnonzero(~found)
        if retry.size == 0:
            return found
        ids, est = idx[retry], start[retry]
        guess = est.copy()
        wide = np.ones(retry.size, bool)
        if frame.mask is not None:
            wide = ~touches(frame.mask, est, self.off_wide)
        for sel, levels in ((wide, settings.refind_levels), (~wide, 0)):
            if not sel.any():
                continue
            a, good = self._lk_from_query(frame.gray, ids[sel], est[sel], levels)
            good &= np.linalg.norm(a - est[sel], axis=1) < settings.refind_radius
            guess[np.flatnonzero(sel)[good]] = a[good]
        moved = np.linalg.norm(guess - est, axis=1) > 0.5
        if moved.any():
            sub = retry[moved]
            ok2, m2 = self._match(
                frame.stack, self.templates, idx[sub], start[sub], guess[moved], linear[sub], True
            )
            new_xy[idx[sub[ok2]]] = m2.xy[ok2]
            found[sub[ok2]] = True
        return found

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
        return Step(self.q_xy.copy(), vis, vis.astype(np.float64))

    def _flow(self, frame: TrackerFrame) -> tuple[Array, Array, NDArray[np.bool_], Array]:
        """Frame-to-frame LK of every point with a template, checked forward–backward.

        Returns the positions (N, 2) of the trusted flows (previous positions elsewhere), the raw
        forward positions (N, 2) (previous ones where LK did not run or lost the point), which
        flows are trusted (not occluded, forward–backward error below ``fb_threshold``, clear of
        the tool, coherent with the neighbours), and the forward–backward errors (N,) (inf where
        LK lost the point).
        """
        settings = self.settings
        n = self.q_xy.shape[0]
        prev_xy = self.prev_xy
        flow_ok = np.zeros(n, bool)
        fb = np.full(n, np.inf)
        new_xy = prev_xy.copy()
        raw = prev_xy.copy()
        idx = np.flatnonzero(self.has_template)
        if idx.size:
            lk = self.lk
            p0 = prev_xy[idx].astype(np.float32).reshape(-1, 1, 2)
            p1, st1, _ = cv2.calcOpticalFlowPyrLK(self.prev.gray, frame.gray, p0, None, **lk)
            p0b, st2, _ = cv2.calcOpticalFlowPyrLK(
                frame.gray, self.prev.gray, p1, p0.copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk
            )
            p1 = p1.reshape(-1, 2).astype(np.float64)
            err = np.linalg.norm(p0b.reshape(-1, 2) - p0.reshape(-1, 2), axis=1)
            ran = (st1.ravel() == 1) & np.isfinite(p1).all(axis=1)
            err = np.where(ran & (st2.ravel() == 1), err, np.inf)
            raw[idx[ran]] = p1[ran]
            fb[idx] = err
            ok = (err < settings.fb_threshold) & ~self.occluded[idx]
            new_xy[idx[ok]] = p1[ok]
            flow_ok[idx[ok]] = True
        if frame.mask is not None:
            # The pyramid's coarse levels see a nearby tool and are dragged by it.
            near = touches(frame.mask, new_xy, self.off_trust)
            near |= touches(frame.mask, prev_xy, self.off_trust)
            flow_ok &= ~near
        flow_ok &= self._inside(new_xy, 1.0)
        if settings.coherence_tol is not None:
            flow_ok &= ~self._incoherent(prev_xy, new_xy, flow_ok)
        return new_xy, raw, flow_ok, fb

    def _looks_like(self, frame: TrackerFrame, idx: NDArray[np.intp], xy: Array) -> Array:
        """Correlation (M,) of points ``idx``'s adaptive templates with the frame at ``xy``
        (M, 2); 1 where too little of the patch is off the tool and the highlights to tell."""
        if idx.size == 0:
            return np.ones(0)
        sc = patch_scores(frame.stack, self.adaptive, idx, xy, self.linear[idx], self.exclude)
        return np.where(sc["support"] >= self.settings.min_support, sc["ncc"], 1.0)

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

        def covered(xy: Array) -> NDArray[np.bool_]:
            return touches(mask, xy, self.off_vis) if mask is not None else no

        # 1. Flow of every point; trusted where it passes the checks.
        new_xy, raw, flow_ok, fb = self._flow(frame)

        # 2. Anchor the trusted ones against their appearance in the query frame.
        anchored = no.copy()
        self.since_anchor += 1
        if self.since_anchor >= settings.refine_every:
            self.since_anchor = 0
            idx = np.flatnonzero(flow_ok & ~covered(new_xy))
            if idx.size:
                start = new_xy[idx]
                ok, m = self._match(
                    frame.stack, self.templates, idx, start, start, self.linear[idx], False
                )
                new_xy[idx[ok]] = m.xy[ok]
                anchored[idx[ok]] = True

        # 3. The rest move with their group's trusted neighbours and are looked for there, then,
        # where that fails, along their own raw flow (which re-acquires a point that reappears).
        # A group with fewer than 3 trusted flows (a fast instrument tracked without masks) has
        # only its raw flows: its points follow them (plain LK's answer), visible where the
        # patch still looks like itself.
        moved = ~flow_ok
        accepted = no.copy()
        if moved.any():
            trusted = anchored if anchored.sum() >= 3 else flow_ok
            # Fewer than 3 trusted neighbours cannot give a group's rotation: no better than
            # each point's own flow.
            n_trusted = np.bincount(self.groups[trusted], minlength=self.groups.max() + 1)
            alone = n_trusted[self.groups] < 3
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
            rest = moved & ~accepted & ~follow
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
            fresh = make_templates(
                frame.stack[..., 0],
                new_xy[upd],
                settings.window // 2,
                self.exclude,
                step=settings.patch_step,
            )
            self.adaptive.values[upd] = fresh.values
            self.adaptive.weights[upd] = fresh.weights
        quality = np.clip((ncc - settings.jump_ncc) / (1.0 - settings.jump_ncc), 0.0, 1.0)
        flow_conf = np.exp(-np.minimum(fb, 1e3) / settings.fb_threshold)
        conf = np.where(anchored, 1.0, np.where(flow_ok, flow_conf, 0.5)) * quality
        conf = np.where(visible, conf, 0.0)
        if self.plain_lk.any():
            new_xy, visible, conf = self._plain(frame, new_xy, visible, conf, covered)
        if self.rigid:
            new_xy, visible, conf = self._rigid(frame, new_xy, visible, conf)
        self.prev = frame
        self.prev_xy = new_xy
        return Step(new_xy.copy(), visible, conf)

    def _rigid(
        self, frame: TrackerFrame, new_xy: Array, visible: NDArray[np.bool_], conf: Array
    ) -> tuple[Array, NDArray[np.bool_], Array]:
        """Points of rigid groups (see :mod:`~tt_viz.tracking.rigid`): each group's similarity
        from its instrument's appearance; visible where the group was found and inside the image,
        with the match's correlation as confidence."""
        stacks = pyramid(frame.plain, self.settings.group_levels + 1)
        new_xy, visible, conf = new_xy.copy(), visible.copy(), conf.copy()
        for members, group in self.rigid:
            pose = group.step(stacks)
            new_xy[members] = pose.xy
            seen = pose.found & self._inside(pose.xy)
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
