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
from tt_viz.tracking.search import search_templates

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


def _on_mask(mask: NDArray[np.bool_] | None, xy: Array) -> NDArray[np.bool_]:
    """Whether the pixel under each point (N, 2) is set in ``mask`` (False outside the image or
    without a mask)."""
    if mask is None:
        return np.zeros(len(xy), bool)
    h, w = mask.shape
    px = np.floor(np.clip(xy, -1.0, [w, h])).astype(np.intp)
    inside = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
    px = np.clip(px, 0, [w - 1, h - 1])
    return mask[px[:, 1], px[:, 0]] & inside


def _along_axis(members: NDArray[np.intp], xy: Array) -> NDArray[np.intp]:
    """``members`` ordered along the principal axis of their points ``xy`` (M, 2): the polyline
    through them does not zigzag."""
    d = xy - xy.mean(axis=0)
    _, vecs = np.linalg.eigh(d.T @ d)
    return members[np.argsort(d @ vecs[:, -1], kind="stable")]


def _off_tool(
    mask: NDArray[np.bool_] | None, settings: LKSettings, glare: NDArray[np.bool_] | None
) -> NDArray[np.bool_]:
    """What a point on the tool leaves out of its patch: everything off the mask and within
    ``edge_px`` of its outline (the tissue behind moves otherwise), and the highlights."""
    if mask is None:
        raise ValueError("a point on the tool needs the tool mask")
    k = 2 * settings.edge_px + 1
    inner = cv2.erode(mask.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
    out = union(~inner, glare)
    assert out is not None
    return out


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
    [0, 1], and which are followed on their own evidence (N,) (not pulled to their group)."""

    xy: Array
    visible: NDArray[np.bool_]
    confidence: Array
    own: NDArray[np.bool_] | None = None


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
        # Points given on the tool mask (a "tissue" label on an instrument) are followed on the
        # instrument: their own flow, their patch on the tool (the tissue around left out), and
        # they are visible while on the mask.
        self.on_tool = np.zeros(n, bool)
        if mask_q is not None:
            self.on_tool = self._inside(query_xy) & _on_mask(mask_q, query_xy)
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
                first.stack[..., 0], query_xy[idx], half, _off_tool(mask_q, settings, first.glare),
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
                members = _along_axis(members, query_xy[members])
                if first_pyramid is None:
                    first_pyramid = pyramid(first.plain, rigid_levels)
                group = RigidGroup(
                    first_pyramid,
                    query_xy[members],
                    half=settings.group_half,
                    levels=settings.group_levels,
                    support=labels == piece,
                    min_ncc=settings.group_ncc,
                    search_px=settings.group_search_px,
                )
                if group.n_samples < 16:
                    continue
                self.rigid.append((members, group))
                self.on_mask_rigid[members] = True
                self.in_group[members] = True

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
        m = self._affine(stack, templates, idx, guess, linear)
        sv = np.linalg.svd(m.linear, compute_uv=False)  # (M, 2)
        # Stretched tissue: a strongly anisotropic warp is believed where it matches very well.
        aniso = np.where(m.ncc >= settings.sure_ncc, 2.0, 1.5)
        sane = (sv[:, 1] > 0.5) & (sv[:, 0] < 2.0) & (sv[:, 0] < aniso * sv[:, 1])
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

    def _parts(
        self, idx: NDArray[np.intp]
    ) -> list[tuple[NDArray[np.bool_], NDArray[np.float32] | None]]:
        """Points ``idx`` split by what their patches leave out: (selection, exclusion mask) for
        the tissue points (the tool and highlights) and the points on the tool (the tissue)."""
        tool = self.on_tool[idx]
        if not tool.any():
            return [(np.ones(idx.size, bool), self.exclude)]
        parts = [(tool, self.exclude_tool)]
        if not tool.all():
            parts.insert(0, (~tool, self.exclude))
        return parts

    def _affine(
        self,
        stack: NDArray[np.float32],
        templates: Templates,
        idx: NDArray[np.intp],
        guess: Array,
        linear: Array,
    ) -> AffineMatch:
        """:func:`~tt_viz.tracking._affine.match_affine` of points ``idx``, each leaving out what
        its patch should (see :meth:`_parts`)."""
        settings = self.settings
        kw = {"iterations": settings.match_iterations, "tol": settings.match_tol}
        parts = self._parts(idx)
        if len(parts) == 1:
            return match_affine(stack, templates, idx, guess, linear, parts[0][1], **kw)
        out: dict[str, NDArray] = {}
        for sel, excl in parts:
            m = match_affine(stack, templates, idx[sel], guess[sel], linear[sel], excl, **kw)
            for name, value in vars(m).items():
                if name not in out:
                    out[name] = np.zeros((idx.size, *value.shape[1:]), value.dtype)
                out[name][sel] = value
        return AffineMatch(**out)

    def _scores(
        self, stack: NDArray[np.float32], templates: Templates, idx: NDArray[np.intp], xy: Array
    ) -> dict[str, Array]:
        """:func:`~tt_viz.tracking._affine.patch_scores` of points ``idx`` at ``xy``, each
        leaving out what its patch should."""
        parts = self._parts(idx)
        if len(parts) == 1:
            return patch_scores(stack, templates, idx, xy, self.linear[idx], parts[0][1])
        out = {k: np.zeros(idx.size) for k in ("ncc", "support", "texture", "isotropy")}
        for sel, excl in parts:
            sc = patch_scores(stack, templates, idx[sel], xy[sel], self.linear[idx[sel]], excl)
            for k in out:
                out[k][sel] = sc[k]
        return out

    def _cut(self, frame: TrackerFrame, idx: NDArray[np.intp], xy: Array) -> Templates:
        """Fresh patches of points ``idx`` at ``xy`` (for the adaptive templates)."""
        settings = self.settings
        half = settings.window // 2
        parts = self._parts(idx)
        if len(parts) == 1:
            step = settings.patch_step
            return make_templates(frame.stack[..., 0], xy, half, parts[0][1], step=step)
        values = np.zeros((idx.size, self.templates.offsets.shape[0]), np.float32)
        weights = np.zeros((idx.size, self.templates.offsets.shape[0]))
        for sel, excl in parts:
            t = make_templates(frame.stack[..., 0], xy[sel], half, excl, step=settings.patch_step)
            values[sel], weights[sel] = t.values, t.weights
        return Templates(self.templates.offsets, values, weights, self.templates.window_sum)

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

    def _looks_like(self, frame: TrackerFrame, idx: NDArray[np.intp], xy: Array) -> Array:
        """Correlation (M,) of points ``idx``'s adaptive templates with the frame at ``xy``
        (M, 2); 1 where too little of the patch is off the tool and the highlights to tell."""
        if idx.size == 0:
            return np.ones(0)
        sc = self._scores(frame.stack, self.adaptive, idx, xy)
        return np.where(sc["support"] >= self.settings.min_support, sc["ncc"], 1.0)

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

    def _reacquire(
        self,
        frame: TrackerFrame,
        idx: NDArray[np.intp],
        new_xy: Array,
        src: NDArray[np.intp],
        blocked: Callable[[Array, NDArray[np.intp]], NDArray[np.bool_]],
    ) -> NDArray[np.bool_]:
        """Look for lost points ``idx`` further than a match reaches: an exhaustive search of
        their adaptive and annotated templates around their estimates ``new_xy[idx]`` (updated
        in place where found), over a radius that grows with the frames they have been hidden
        (``search_px`` + ``search_growth`` per frame, at most ``search_max``) and leaves out the
        places where the tool would hide them. The best few places of each are verified by the
        affine match (from the warp of the neighbours ``src``, as a re-find); a point is found
        where one verifies clearly better (``search_margin``) than any other place apart from
        it. Returns which were found."""
        settings = self.settings
        found = np.zeros(idx.size, bool)
        if idx.size == 0 or settings.search_max <= 0:
            return found
        radius = np.minimum(
            settings.search_px + settings.search_growth * self.hidden_for[idx], settings.search_max
        )
        gray = frame.stack[..., 0]
        cands, owners = [], []
        for templates in (self.adaptive, self.templates):
            res = search_templates(
                gray, templates, idx, new_xy[idx], radius, settings.patch_step,
                lambda places, j: blocked(places, idx[j : j + 1].repeat(len(places))),
                floor=settings.jump_ncc,
            )  # fmt: skip
            have = res.score > -1.0  # (M, K)
            rows, cols = np.nonzero(have)
            cands.append(res.xy[rows, cols])
            owners.append(rows)
        start = np.concatenate(cands)
        rows = np.concatenate(owners)
        if rows.size == 0:
            return found
        linear = self.linear[idx].copy()
        if src.size >= 3:
            _, g = self._neighbours(src, idx, self.q_xy, new_xy)
            linear = np.eye(2) + g
        ids = idx[rows]
        best_xy = np.full((rows.size, 2), np.nan)
        best_ncc = np.full(rows.size, -1.0)
        for templates in (self.adaptive, self.templates):
            ok, m = self._match(frame.stack, templates, ids, start, start, linear[rows], True)
            ok &= ~blocked(m.xy, ids) & (m.ncc >= settings.sure_ncc)
            better = ok & (m.ncc > best_ncc)
            best_xy[better], best_ncc[better] = m.xy[better], m.ncc[better]
        for j in np.unique(rows[best_ncc > -1.0]):
            mine = np.flatnonzero((rows == j) & (best_ncc > -1.0))
            top = mine[int(np.argmax(best_ncc[mine]))]
            apart = np.linalg.norm(best_xy[mine] - best_xy[top], axis=1) > 2.0 * settings.patch_step
            rival = best_ncc[mine][apart].max() if apart.any() else -1.0
            if best_ncc[top] - rival >= settings.search_margin:
                new_xy[idx[j]] = best_xy[top]
                found[j] = True
        return found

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
                _off_tool(mask, settings, frame.glare)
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
                out[tool] = ~_on_mask(mask, xy[tool])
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
            ids = _along_axis(ready[members], xy[ready[members]])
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
                seen &= _on_mask(frame.mask, pose.xy)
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
