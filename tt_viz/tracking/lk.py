"""The default CPU point tracker: OpenCV pyramidal Lucas–Kanade made robust for real tissue.

Real endoscopic video has what clean synthetic scenes lack: illumination that changes as the light
moves, specular highlights that move with the light and not with the tissue, blur, smoke, and
tissue whose appearance changes as it deforms. The tracker therefore trusts plain frame-to-frame
LK as long as nothing says otherwise, and declares a point occluded only on evidence.

Per frame, for all points at once:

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
5. *Occlusion, on evidence only.* A point is occluded where the tool mask (grown by
   ``mask_margin``) covers it, where its appearance jumped, or where its flow failed outright
   (LK lost it, or forward–backward error above ``fb_lost``) and it was not re-found; it stays
   occluded until it is re-found. Anything else — slow drift, a failed anchor, an incoherent flow,
   a highlight — lowers its confidence, not its visibility. Hidden points keep a finite estimate.

With a query frame after frame 0 the tracker runs forward from the query frame, then backward to
frame 0 from the same start, reading the earlier frames in bounded chunks (``memory_mb``); memory
is otherwise flat in the number of frames.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from tt_viz.tracking._affine import (
    AffineMatch,
    Templates,
    frame_stack,
    make_templates,
    match_affine,
    patch_scores,
)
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

__all__ = [
    "LKTracker",
    "glare_mask",
    "local_mean",
    "neighbour_displacement",
    "normalise_contrast",
]


def _disc_offsets(radius: float, step: float = 2.0) -> NDArray[np.intp]:
    """Integer pixel offsets (K, 2) covering a disc of ``radius`` px with spacing ``step``."""
    r = int(np.ceil(radius))
    if r <= 0:
        return np.zeros((1, 2), dtype=np.intp)
    g = np.arange(-r, r + 1, max(1, int(step)))
    g = np.unique(np.concatenate([g, [-r, 0, r]]))
    ox, oy = np.meshgrid(g, g)
    keep = ox**2 + oy**2 <= radius**2 + 1e-9
    return np.stack([ox[keep], oy[keep]], axis=-1).astype(np.intp)


def _touches(mask: NDArray[np.bool_], xy: Array, offsets: NDArray[np.intp]) -> NDArray[np.bool_]:
    """Whether any pixel at ``xy + offsets`` is set in ``mask``; xy (N, 2) -> (N,) bool."""
    h, w = mask.shape
    px = np.floor(xy).astype(np.intp)
    px = np.clip(px, [-(2**20), -(2**20)], [2**20, 2**20])
    pts = px[:, None, :] + offsets[None, :, :]  # (N, K, 2)
    inside = (pts[..., 0] >= 0) & (pts[..., 0] < w) & (pts[..., 1] >= 0) & (pts[..., 1] < h)
    xs = np.clip(pts[..., 0], 0, w - 1)
    ys = np.clip(pts[..., 1], 0, h - 1)
    return (mask[ys, xs] & inside).any(axis=1)


def _grow(mask: NDArray[np.bool_] | None, px: int) -> NDArray[np.bool_] | None:
    """The mask dilated by ``px`` pixels (None stays None)."""
    if mask is None or px <= 0:
        return mask
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    return cv2.dilate(mask.astype(np.uint8), k) > 0


def neighbour_displacement(
    src_xy: Array,
    src_disp: Array,
    dst_xy: Array,
    *,
    k: int = 8,
    ridge: float = 0.1,
    exclude: NDArray[np.intp] | None = None,
    return_gradient: bool = False,
) -> Array | tuple[Array, Array]:
    """Displacements at ``dst_xy`` interpolated from displacements known at ``src_xy``.

    For each destination point a weighted affine model ``d(p) = t + G (p - p0)`` is fitted to its
    ``k`` nearest sources (Gaussian weights at the scale of their mean squared distance), with a
    ridge penalty ``ridge`` (relative to the total weight) on ``G``, so that one or two neighbours
    give their (weighted) mean translation and collinear ones stay well posed. The ridge pulls
    ``G`` towards the gradient of one affine field fitted to all sources (rather than zero), so a
    global rotation or scaling of the tissue carries over to points whose neighbours all lie on
    one side.

    Parameters
    ----------
    src_xy : ndarray, shape (V, 2)
        Where the displacement is known, pixels.
    src_disp : ndarray, shape (V, 2)
        The displacements there, pixels.
    dst_xy : ndarray, shape (U, 2)
        Where it is wanted.
    k : int
        Neighbours per destination point.
    ridge : float
        Regularisation of the affine part (dimensionless; 0 = plain weighted least squares).
    exclude : ndarray of int, shape (U,), optional
        For each destination, a source index to leave out (-1 for none): a leave-one-out
        prediction when the destinations are sources themselves.
    return_gradient : bool
        Also return the fitted local gradients ``G``, shape (U, 2, 2).

    Returns
    -------
    ndarray, shape (U, 2)
        Displacements; zero when there are no sources. With ``return_gradient``, a tuple of the
        displacements and the gradients (U, 2, 2) (``G[u, i, j] = d disp_i / d x_j``).
    """
    src_xy = np.asarray(src_xy, dtype=np.float64).reshape(-1, 2)
    src_disp = np.asarray(src_disp, dtype=np.float64).reshape(-1, 2)
    dst_xy = np.asarray(dst_xy, dtype=np.float64).reshape(-1, 2)
    n_src, n_dst = src_xy.shape[0], dst_xy.shape[0]
    if n_dst == 0 or n_src == 0:
        zero = np.zeros((n_dst, 2))
        return (zero, np.zeros((n_dst, 2, 2))) if return_gradient else zero
    kk = min(k, n_src)
    rel = src_xy[None, :, :] - dst_xy[:, None, :]  # (U, V, 2)
    d2 = np.einsum("uvi,uvi->uv", rel, rel)
    if exclude is not None:
        exclude = np.asarray(exclude, dtype=np.intp)
        if n_src == 1:
            d = np.where((exclude >= 0)[:, None], 0.0, src_disp[0])
            return (d, np.zeros((n_dst, 2, 2))) if return_gradient else d
        rows_x = np.flatnonzero(exclude >= 0)
        d2[rows_x, exclude[rows_x]] = np.inf
        kk = min(kk, n_src - 1)
    if kk < n_src:
        idx = np.argpartition(d2, kk - 1, axis=1)[:, :kk]
    else:
        idx = np.broadcast_to(np.arange(n_src), (n_dst, n_src))
    rows = np.arange(n_dst)[:, None]
    dn = d2[rows, idx]  # (U, k)
    finite = np.isfinite(dn)
    scale2 = np.maximum(np.where(finite, dn, 0.0).sum(1) / np.maximum(finite.sum(1), 1), 1.0)
    w = np.exp(-0.5 * dn / scale2[:, None])  # excluded sources (inf) get weight 0
    w = np.where(finite, w, 0.0)
    r = rel[rows, idx] / np.sqrt(scale2)[:, None, None]  # (U, k, 2), dimensionless
    x = np.concatenate([np.ones((n_dst, kk, 1)), r], axis=2)  # (U, k, 3)
    m = np.einsum("uk,uki,ukj->uij", w, x, x)
    lam = ridge * w.sum(axis=1)  # (U,)
    m[:, 1, 1] += lam
    m[:, 2, 2] += lam
    m += 1e-12 * np.eye(3)
    b = np.einsum("uk,uki,ukj->uij", w, x, src_disp[idx])  # (U, 3, 2)
    # The ridge pulls the local gradient towards the global one (in the scaled coordinates).
    g0 = _global_gradient(src_xy, src_disp, exclude, n_dst)  # (U, 2, 2): d = t + g0 @ p
    b[:, 1:, :] += lam[:, None, None] * np.sqrt(scale2)[:, None, None] * np.transpose(g0, (0, 2, 1))
    beta = np.linalg.solve(m, b)
    if return_gradient:
        grad = np.transpose(beta[:, 1:, :], (0, 2, 1)) / np.sqrt(scale2)[:, None, None]
        return beta[:, 0, :], grad
    return beta[:, 0, :]


def _global_gradient(
    src_xy: Array, src_disp: Array, exclude: NDArray[np.intp] | None, n_dst: int
) -> Array:
    """Gradients (U, 2, 2) of the least-squares affine displacement field ``t + G p`` of all
    sources, each leaving out its excluded source (zero where fewer than 3 sources remain or they
    are collinear)."""
    n = src_xy.shape[0]
    s1 = src_xy.sum(axis=0)
    d1 = src_disp.sum(axis=0)
    spp = src_xy.T @ src_xy
    spd = src_xy.T @ src_disp
    cnt = np.full(n_dst, float(n))
    s1u = np.broadcast_to(s1, (n_dst, 2)).copy()
    d1u = np.broadcast_to(d1, (n_dst, 2)).copy()
    sppu = np.broadcast_to(spp, (n_dst, 2, 2)).copy()
    spdu = np.broadcast_to(spd, (n_dst, 2, 2)).copy()
    if exclude is not None:
        rows = np.flatnonzero(exclude >= 0)
        p, d = src_xy[exclude[rows]], src_disp[exclude[rows]]
        cnt[rows] -= 1.0
        s1u[rows] -= p
        d1u[rows] -= d
        sppu[rows] -= p[:, :, None] * p[:, None, :]
        spdu[rows] -= p[:, :, None] * d[:, None, :]
    safe = np.maximum(cnt, 1.0)[:, None, None]
    mu = s1u / safe[:, :, 0]
    md = d1u / safe[:, :, 0]
    cov = sppu - safe * mu[:, :, None] * mu[:, None, :]
    cross = spdu - safe * mu[:, :, None] * md[:, None, :]
    tr = np.trace(cov, axis1=1, axis2=2)
    det = np.linalg.det(cov)
    ok = (cnt >= 3) & (det > 1e-8 * np.maximum(tr, 1e-12) ** 2)
    out = np.zeros((n_dst, 2, 2))
    if ok.any():
        out[ok] = np.transpose(np.linalg.solve(cov[ok], cross[ok]), (0, 2, 1))
    return out


@dataclass(frozen=True)
class _Step:
    xy: Array
    visible: NDArray[np.bool_]
    confidence: Array


@dataclass(frozen=True)
class _Frame:
    """One frame as the tracker sees it: normalised grey (uint8, for LK), its float stack (grey
    and derivatives, for patch matches), the tool mask and the highlights (None where absent),
    and the plain grey levels (for the plain-LK groups)."""

    gray: NDArray[np.uint8]
    stack: NDArray[np.float32]
    mask: NDArray[np.bool_] | None
    glare: NDArray[np.bool_] | None
    plain: NDArray[np.uint8]


class _State:
    """The tracker's state while it runs through the frames in one direction."""

    def __init__(
        self, tracker: LKTracker, first: _Frame, query_xy: Array, groups: NDArray[np.intp]
    ):
        self.tk = tracker
        self.groups = groups
        self.size = (first.gray.shape[1], first.gray.shape[0])
        self.gray_q = first.gray
        self.q_xy = query_xy
        self.q_pts = query_xy.astype(np.float32).reshape(-1, 1, 2)
        n = len(query_xy)
        mask_q = first.mask
        hidden = np.zeros(n, bool)
        if mask_q is not None:
            hidden = _touches(mask_q, query_xy, tracker._off_vis)
        # A point needs its own appearance in the query frame to be anchored and re-found.
        self.has_template = self._inside(query_xy) & ~hidden
        self.prev = first
        self.prev_xy = query_xy.copy()
        self.occluded = ~self.has_template
        self.since_anchor = 0
        self.off_vis = tracker._off_vis
        self.off_trust = tracker._off_trust
        self.lk = tracker._lk_params
        self.off_wide = _disc_offsets(tracker._trust_radius * 2**tracker.refind_levels, 4.0)
        exclude = _union(_grow(mask_q, tracker.edge_px), first.glare)
        half = tracker.window // 2
        self.templates = make_templates(
            first.stack[..., 0], query_xy, half, exclude, step=tracker.patch_step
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
        # Groups too small to check one another (tool landmarks tracked without masks): plain LK.
        sizes = np.bincount(groups, minlength=int(groups.max()) + 1 if n else 1)
        self.small = (sizes[groups] < tracker.min_group) & (sizes.size > 1)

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
        params = dict(self.lk, maxLevel=min(levels, self.tk.levels))
        q = self.q_pts[idx]
        g = guess.astype(np.float32).reshape(-1, 1, 2)
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
        a, st1, _ = cv2.calcOpticalFlowPyrLK(self.gray_q, gray, q, g, flags=flags, **params)
        qb, st2, _ = cv2.calcOpticalFlowPyrLK(gray, self.gray_q, a, q.copy(), flags=flags, **params)
        a = a.reshape(-1, 2).astype(np.float64)
        err = np.linalg.norm(qb.reshape(-1, 2) - self.q_xy[idx], axis=1)
        ok = (st1.ravel() == 1) & (st2.ravel() == 1) & np.isfinite(a).all(axis=1)
        return a, ok & (err < self.tk.fb_threshold)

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
        tk = self.tk
        m = match_affine(
            stack, templates, idx, guess, linear, self.exclude,
            iterations=tk.match_iterations, tol=tk.match_tol,
        )  # fmt: skip
        sv = np.linalg.svd(m.linear, compute_uv=False)  # (M, 2)
        sane = (sv[:, 1] > 0.5) & (sv[:, 0] < 2.0) & (sv[:, 0] < 1.5 * sv[:, 1])
        sane &= np.linalg.det(m.linear) > 0
        # A confident match may correct a flow dragged off by more than drift_tol.
        wide = np.full(idx.size, lost) | (m.ncc >= tk.sure_ncc)
        radius = np.where(wide, tk.refind_radius, tk.drift_tol)
        # A patch that is flat or an edge (say, half a vessel beside the tool) does not pin the
        # position along the edge: such a match would slide; keep the flow / neighbour estimate.
        ok = m.converged & sane & (m.ncc >= tk.min_ncc) & (m.support >= tk.min_support)
        ok &= m.isotropy >= tk.min_isotropy
        ok &= np.linalg.norm(m.xy - start, axis=1) < radius
        self.linear[idx[ok]] = m.linear[ok]
        return ok, m

    def _refind(
        self, frame: _Frame, idx: NDArray[np.intp], new_xy: Array, src: NDArray[np.intp]
    ) -> NDArray[np.bool_]:
        """Look for points ``idx`` near their estimates ``new_xy[idx]`` (updated in place where
        found), against their adaptive templates, then their query-frame ones; ``src`` are the
        points placed reliably this frame. Returns which were found.

        The affine match starts at the estimate, with the warp of the neighbours' deformation
        since the query frame; where it fails, a translation LK from the query frame (at a coarser
        level where the tool is far enough not to drag it) widens the basin and the query-frame
        match is tried from there.
        """
        tk = self.tk
        start = new_xy[idx]
        linear = self.linear[idx].copy()
        if src.size >= 3:
            _, g = self._neighbours(src, idx, self.q_xy, new_xy, return_gradient=True)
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
        ids, st = idx[retry], start[retry]
        guess = st.copy()
        wide = np.ones(retry.size, bool)
        if frame.mask is not None:
            wide = ~_touches(frame.mask, st, self.off_wide)
        for sel, levels in ((wide, tk.refind_levels), (~wide, 0)):
            if not sel.any():
                continue
            a, good = self._lk_from_query(frame.gray, ids[sel], st[sel], levels)
            good &= np.linalg.norm(a - st[sel], axis=1) < tk.refind_radius
            guess[np.flatnonzero(sel)[good]] = a[good]
        moved = np.linalg.norm(guess - st, axis=1) > 0.5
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
        return_gradient: bool = False,
    ) -> tuple[Array, Array]:
        """Displacement (``to - from``) at points ``dst`` interpolated from points ``src``, within
        each group only. Returns displacements (D, 2) and gradients (D, 2, 2) (zeros unless
        ``return_gradient``). ``leave_out``: a point in both sets does not predict itself."""
        tk = self.tk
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
                k=tk.neighbours,
                ridge=tk.neighbour_ridge,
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
        tk = self.tk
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
                tol = max(tk.coherence_tol, tk.coherence_factor * float(np.median(res[~flagged])))
                flagged = res > tol
                if not flagged.any():
                    break  # nothing to leave out: a second round would give the same
            out[src] = flagged
        return out

    def first(self) -> _Step:
        vis = self.has_template.copy()
        return _Step(self.q_xy.copy(), vis, vis.astype(np.float64))

    def _flow(self, frame: _Frame) -> tuple[Array, Array, NDArray[np.bool_], Array]:
        """Frame-to-frame LK of every point with a template, checked forward–backward.

        Returns the positions (N, 2) of the trusted flows (previous positions elsewhere), the raw
        forward positions (N, 2) (previous ones where LK did not run or lost the point), which
        flows are trusted (not occluded, forward–backward error below ``fb_threshold``, clear of
        the tool, coherent with the neighbours), and the forward–backward errors (N,) (inf where
        LK lost the point).
        """
        tk = self.tk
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
            ok = (err < tk.fb_threshold) & ~self.occluded[idx]
            new_xy[idx[ok]] = p1[ok]
            flow_ok[idx[ok]] = True
        if frame.mask is not None:
            # The pyramid's coarse levels see a nearby tool and are dragged by it.
            near = _touches(frame.mask, new_xy, self.off_trust)
            near |= _touches(frame.mask, prev_xy, self.off_trust)
            flow_ok &= ~near
        flow_ok &= self._inside(new_xy, 1.0)
        if tk.coherence_tol is not None:
            flow_ok &= ~self._incoherent(prev_xy, new_xy, flow_ok)
        return new_xy, raw, flow_ok, fb

    def _looks_like(self, frame: _Frame, idx: NDArray[np.intp], xy: Array) -> Array:
        """Correlation (M,) of points ``idx``'s adaptive templates with the frame at ``xy``
        (M, 2); 1 where too little of the patch is off the tool and the highlights to tell."""
        if idx.size == 0:
            return np.ones(0)
        sc = patch_scores(frame.stack, self.adaptive, idx, xy, self.linear[idx], self.exclude)
        return np.where(sc["support"] >= self.tk.min_support, sc["ncc"], 1.0)

    def step(self, frame: _Frame) -> _Step:
        """Track from the previous frame to ``frame``."""
        tk = self.tk
        n = self.q_xy.shape[0]
        prev_xy = self.prev_xy
        mask = frame.mask
        no = np.zeros(n, bool)
        exclude = _union(_grow(mask, tk.edge_px), frame.glare)
        # Converted once: every patch match of this frame samples it.
        self.exclude = None if exclude is None else exclude.astype(np.float32)

        def covered(xy: Array) -> NDArray[np.bool_]:
            return _touches(mask, xy, self.off_vis) if mask is not None else no

        # 1. Flow of every point; trusted where it passes the checks.
        new_xy, raw, flow_ok, fb = self._flow(frame)

        # 2. Anchor the trusted ones against their appearance in the query frame.
        anchored = no.copy()
        self.since_anchor += 1
        if self.since_anchor >= tk.refine_every:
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
                same = self._looks_like(frame, idx, raw[idx]) >= tk.min_ncc
                same &= self._inside(raw[idx])
                # An occluded point is taken back only on a clean flow.
                same &= ~self.occluded[idx] | (fb[idx] < tk.fb_threshold)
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
        jumped = (ncc < tk.jump_ncc) & ~anchored

        # 5. Occlusion on evidence only; an occluded point stays so until it is re-found.
        on_tool = covered(new_xy)
        lost_flow = ~(fb < tk.fb_lost) & ~anchored & ~accepted & ~flow_ok
        self.occluded = (
            (self.occluded & ~anchored) | lost_flow | jumped | on_tool | ~self.has_template
        )
        visible = ~self.occluded & inside
        confident = visible & (anchored | flow_ok) & (ncc >= tk.update_ncc)
        upd = np.flatnonzero(confident)
        if upd.size:
            fresh = make_templates(
                frame.stack[..., 0],
                new_xy[upd],
                tk.window // 2,
                self.exclude,
                step=tk.patch_step,
            )
            self.adaptive.values[upd] = fresh.values
            self.adaptive.weights[upd] = fresh.weights
        quality = np.clip((ncc - tk.jump_ncc) / (1.0 - tk.jump_ncc), 0.0, 1.0)
        flow_conf = np.exp(-np.minimum(fb, 1e3) / tk.fb_threshold)
        conf = np.where(anchored, 1.0, np.where(flow_ok, flow_conf, 0.5)) * quality
        conf = np.where(visible, conf, 0.0)
        if self.small.any():
            new_xy, visible, conf = self._plain(frame, new_xy, visible, conf, covered)
        self.prev = frame
        self.prev_xy = new_xy
        return _Step(new_xy.copy(), visible, conf)

    def _plain(self, frame, new_xy, visible, conf, covered):
        """Points of small groups: plain pyramidal LK on the plain grey frames from their last
        position (OpenCV's answer as it is, as :class:`~tt_viz.tracking.baselines.PlainLKTracker`
        gives it); visible where LK found them with a
        forward–backward error below ``fb_lost``, inside the image and off the tool mask."""
        tk = self.tk
        idx = np.flatnonzero(self.small)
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
        seen = (fb < tk.fb_lost) & self._inside(xy) & ~covered(new_xy)[idx]
        visible = visible.copy()
        visible[idx] = seen
        self.occluded[idx] = ~seen
        conf = conf.copy()
        conf[idx] = np.where(seen, np.exp(-np.minimum(fb, 1e3) / tk.fb_threshold), 0.0)
        return new_xy, visible, conf


class LKTracker:
    """Pyramidal Lucas–Kanade point tracker with drift control, evidence-based occlusion and
    tool-mask gating, for real endoscopic video (see the module docstring).

    Parameters
    ----------
    window : int
        LK window side, pixels (odd); also the side of the matched patches.
    levels : int
        Pyramid levels above the full image (``maxLevel``).
    fb_threshold : float
        Largest forward–backward error of a trusted frame-to-frame flow (and of the translation
        search that widens a re-find), pixels.
    fb_lost : float
        A flow whose forward–backward error exceeds this (or that LK could not compute) has lost
        its point: evidence of occlusion unless the point is re-found, pixels.
    drift_tol : float
        Largest correction of a flow estimate by the anchor match, pixels.
    refind_radius : float
        Largest distance between a point's neighbour estimate and its re-found position, pixels.
    refine_every : int
        Anchor every point against the query frame every this many frames (1 = each frame;
        untrusted and occluded points are looked for every frame).
    refind_levels : int
        Pyramid levels of the translation search that widens a re-find.
    mask_margin : float
        A point within this distance of the tool mask is occluded, pixels.
    trust_margin : float or None
        A frame-to-frame flow within this distance of the tool is not trusted (default: the
        window side); such points move with their neighbours and are re-found by the masked match.
    neighbours : int
        Neighbours used to move an untrusted or occluded point.
    neighbour_ridge : float
        Ridge penalty of the neighbours' affine fit (see :func:`neighbour_displacement`).
    coherence_tol : float or None
        A flow is untrusted when it differs from its neighbours' (leave-one-out) motion by more
        than this many pixels in one frame *and* by more than ``coherence_factor`` times the
        median difference of its group; None = no coherence check.
    coherence_factor : float
        See ``coherence_tol``.
    min_ncc : float
        Least normalised cross-correlation of an accepted template match (anchor or re-find).
    sure_ncc : float
        A match at least this good may move a tracked point by up to ``refind_radius``.
    jump_ncc : float
        A point whose patch correlates less than this with its adaptive template (its appearance
        in the last frame where it was tracked with confidence) has been covered: occluded.
    update_ncc : float
        The adaptive template is renewed where the point is tracked and correlates at least this
        well with it.
    min_isotropy : float
        Least ratio of the smaller to the larger eigenvalue of a matched patch's structure
        tensor: an edge-like patch pins the position across the edge only.
    min_support : float
        Least fraction of a patch's (Gaussian) weight off the tool and highlights and inside the
        image for a match to count, or for its appearance to be judged.
    edge_px : int
        Matches leave out pixels within this distance of the tool mask (its outline and shadow).
    patch_step : int
        Sample spacing of the matched patches over the ``window``, pixels.
    normalise_sigma : float
        Scale of the local contrast normalisation, pixels (0 = plain grey levels, scaled to the
        query frame's mean brightness over the tissue).
    min_group : int
        A group of fewer points than this (with ``groups``, e.g. the tool landmarks tracked
        without masks beside the tissue) has too few points to check one another: its points
        are tracked by plain pyramidal LK on the plain grey frames (kept where LK loses them,
        hidden where it fails the forward–backward check or leaves the image).
    normalise_floor : float
        Least local standard deviation of the normalisation, grey levels: flat areas are not
        amplified into noise (see :func:`normalise_contrast`).
    glare_value, glare_saturation : int
        Specular highlights are pixels at least this bright (HSV value, 0–255) and at most this
        saturated (HSV saturation, 0–255); they are left out of every patch comparison.
    match_iterations, match_tol : int, float
        Gauss–Newton steps and convergence tolerance (pixels) of the affine template match.
    max_iter, epsilon : LK termination criteria.
    memory_mb : float
        Budget for the frames held during the backward pass (query frame after 0), megabytes.
    """

    def __init__(
        self,
        *,
        window: int = 21,
        levels: int = 3,
        fb_threshold: float = 1.0,
        fb_lost: float = 4.0,
        drift_tol: float = 3.0,
        refind_radius: float = 10.0,
        refine_every: int = 1,
        refind_levels: int = 1,
        mask_margin: float = 2.0,
        trust_margin: float | None = None,
        neighbours: int = 8,
        neighbour_ridge: float = 0.1,
        coherence_tol: float | None = 1.5,
        coherence_factor: float = 4.0,
        min_ncc: float = 0.8,
        sure_ncc: float = 0.9,
        jump_ncc: float = 0.5,
        update_ncc: float = 0.8,
        min_isotropy: float = 0.1,
        min_support: float = 0.5,
        edge_px: int = 3,
        patch_step: int = 2,
        normalise_sigma: float = 24.0,
        normalise_floor: float = 10.0,
        min_group: int = 4,
        glare_value: int = 235,
        glare_saturation: int = 60,
        match_iterations: int = 10,
        match_tol: float = 0.05,
        max_iter: int = 30,
        epsilon: float = 0.01,
        memory_mb: float = 128.0,
    ) -> None:
        if window < 3 or window % 2 == 0:
            raise ValueError(f"Expected an odd window >= 3, got {window}")
        if levels < 0:
            raise ValueError(f"Expected levels >= 0, got {levels}")
        if min(fb_threshold, drift_tol, refind_radius) <= 0:
            raise ValueError("fb_threshold, drift_tol and refind_radius must be positive")
        if fb_lost < fb_threshold:
            raise ValueError(f"fb_lost ({fb_lost}) must be at least fb_threshold ({fb_threshold})")
        if refine_every < 1:
            raise ValueError(f"Expected refine_every >= 1, got {refine_every}")
        if mask_margin < 0 or (trust_margin is not None and trust_margin < 0):
            raise ValueError("mask_margin and trust_margin must be non-negative")
        if not -1.0 <= jump_ncc < update_ncc <= 1.0:
            raise ValueError(
                f"Expected -1 <= jump_ncc < update_ncc <= 1, got {jump_ncc} and {update_ncc}"
            )
        if normalise_sigma < 0:
            raise ValueError(f"Expected normalise_sigma >= 0, got {normalise_sigma}")
        self.window = window
        self.levels = levels
        self.fb_threshold = fb_threshold
        self.fb_lost = fb_lost
        self.drift_tol = drift_tol
        self.refind_radius = refind_radius
        self.refine_every = refine_every
        self.refind_levels = refind_levels
        self.mask_margin = mask_margin
        self.trust_margin = trust_margin
        self.neighbours = neighbours
        self.neighbour_ridge = neighbour_ridge
        self.coherence_tol = coherence_tol
        self.coherence_factor = coherence_factor
        self.min_ncc = min_ncc
        self.sure_ncc = sure_ncc
        self.jump_ncc = jump_ncc
        self.update_ncc = update_ncc
        self.min_isotropy = min_isotropy
        self.min_support = min_support
        self.edge_px = edge_px
        self.patch_step = patch_step
        self.normalise_sigma = normalise_sigma
        self.normalise_floor = normalise_floor
        self.min_group = min_group
        self.glare_value = glare_value
        self.glare_saturation = glare_saturation
        self.match_iterations = match_iterations
        self.match_tol = match_tol
        self.max_iter = max_iter
        self.epsilon = epsilon
        self.memory_mb = memory_mb

    @property
    def _lk_params(self) -> dict[str, object]:
        return {
            "winSize": (self.window, self.window),
            "maxLevel": self.levels,
            "criteria": (
                cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT,
                self.max_iter,
                self.epsilon,
            ),
        }

    @property
    def _off_vis(self) -> NDArray[np.intp]:
        return _disc_offsets(self.mask_margin, 1.0)

    @property
    def _trust_radius(self) -> float:
        return float(self.window if self.trust_margin is None else self.trust_margin)

    @property
    def _off_trust(self) -> NDArray[np.intp]:
        # Sparse samples are enough to see a tool (more than 4 px across) within the radius.
        return _disc_offsets(self._trust_radius, 4.0)

    def _frame(
        self, rgb: NDArray[np.uint8], mask: NDArray[np.bool_] | None, ref_mean: float | None
    ) -> _Frame:
        """The tracker's view of one RGB (or grey) frame."""
        if mask is not None and not cv2.countNonZero(mask.view(np.uint8)):
            mask = None  # an empty mask hides nothing, and costs a dilation per frame
        plain = _gray_plain(rgb)
        glare = glare_mask(rgb, self.glare_value, self.glare_saturation)
        gray = plain
        if self.normalise_sigma > 0:
            gray = normalise_contrast(plain, self.normalise_sigma, self.normalise_floor)
        elif ref_mean is not None:
            m = _tissue_mean(plain, mask)
            if m > 1.0:
                gray = cv2.convertScaleAbs(plain, alpha=ref_mean / m)
        return _Frame(gray=gray, stack=frame_stack(gray), mask=mask, glare=glare, plain=plain)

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
            the point's recent appearance; 0 where not visible.
        """
        q = check_queries(query_xy, query_frame, n_frames)
        grp = np.zeros(q.shape[0], np.intp) if groups is None else np.asarray(groups, np.intp)
        if grp.shape != (q.shape[0],):
            raise ValueError(f"Expected groups of shape ({q.shape[0]},), got {grp.shape}")
        report = ProgressReporter(progress)
        T, N = n_frames, q.shape[0]
        xy = np.zeros((T, N, 2))
        vis = np.zeros((T, N), bool)
        conf = np.zeros((T, N))
        if N == 0:
            report.advance(T)
            return TrackResult(xy=xy, visible=vis, confidence=conf)

        state: _State | None = None
        ref_mean: float | None = None
        before: deque = deque()
        chunk = 1
        k = -1
        first: _Frame | None = None
        for k, (rgb, mask) in enumerate(paired(frames, masks)):
            if k >= T:
                break
            mask = None if mask is None else np.asarray(mask, dtype=bool)
            if k < query_frame:
                if k == 0:
                    h, w = rgb.shape[:2]
                    chunk = max(1, int(self.memory_mb * 2**20 // (rgb.size + h * w)))
                    before = deque(maxlen=chunk)
                before.append((np.ascontiguousarray(rgb), mask))
                continue
            if k == query_frame:
                ref_mean = _tissue_mean(_gray_plain(rgb), mask)
                first = self._frame(rgb, mask, None)
                state = _State(self, first, q, grp)
                s = state.first()
            else:
                assert state is not None
                s = state.step(self._frame(rgb, mask, ref_mean))
            xy[k], vis[k], conf[k] = s.xy, s.visible, s.confidence
            report.advance()
        if k + 1 < T:
            raise ValueError(f"the frame source gave {k + 1} frames, expected {T}")

        if query_frame > 0:
            assert first is not None
            state = _State(self, first, q, grp)

            def source():
                for rgb, mask in paired(frames, masks):
                    yield rgb, None if mask is None else np.asarray(mask, bool)

            for k, (rgb, mask) in reversed_before(source, query_frame, chunk, cached=before):
                s = state.step(self._frame(rgb, mask, ref_mean))
                xy[k], vis[k], conf[k] = s.xy, s.visible, s.confidence
                report.advance()
        return TrackResult(xy=xy, visible=vis, confidence=conf)


def normalise_contrast(
    gray: NDArray[np.uint8], sigma: float, floor: float = 10.0
) -> NDArray[np.uint8]:
    """Local contrast normalisation of a grey image, (H, W) uint8 -> (H, W) uint8.

    ``z = (I - G * I) / sqrt(G * (I - G * I)^2 + floor^2)`` with ``G`` a smoothing of about
    ``sigma`` pixels (see :func:`local_mean`), stored as ``128 + 32 z`` (clipped to 0..255): a
    local gain and offset (illumination, vignetting, haze) cancel out, texture stays. ``floor``
    (grey levels) keeps flat areas (a metal shaft, a saturated highlight) from being amplified
    into noise.
    """
    g = gray.astype(np.float32)
    d = g - local_mean(g, sigma)
    sd = local_mean(d * d, sigma)
    sd += floor * floor
    np.sqrt(sd, out=sd)
    d *= 32.0
    d /= sd
    d += 128.0
    np.clip(d, 0.0, 255.0, out=d)
    return d.astype(np.uint8)


def local_mean(img: NDArray[np.float32], sigma: float) -> NDArray[np.float32]:
    """Gaussian-weighted local mean of ``img`` (H, W) at about ``sigma`` pixels, computed on an
    image pyramid (each ``pyrDown`` halves the size with a 5-tap Gaussian) and brought back to
    full size bilinearly: a few times faster than a full-size Gaussian of that width, and
    unbiased (a linear ramp comes back as itself away from the borders)."""
    h, w = img.shape[:2]
    small, f = img, 1
    while sigma / f >= 4.0 and min(small.shape[:2]) >= 64:
        small = cv2.pyrDown(small)
        f *= 2
    # Each pyrDown level contributes a Gaussian of about 1 px at its own scale.
    rest = np.sqrt(max((sigma / f) ** 2 - (1.0 if f > 1 else 0.0), 0.25))
    small = cv2.GaussianBlur(small, (0, 0), rest)
    if f == 1:
        return small
    # pyrDown's sample j sits on input pixel f * j (not at the centre of a block, as
    # cv2.resize assumes): map full-size pixel x to x / f.
    to_small = np.array([[1.0 / f, 0.0, 0.0], [0.0, 1.0 / f, 0.0]])
    return cv2.warpAffine(
        small, to_small, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )  # fmt: skip


def glare_mask(
    rgb: NDArray[np.uint8], value: int = 235, saturation: int = 60, grow: int = 2
) -> NDArray[np.bool_] | None:
    """Specular highlights of an RGB frame (H, W, 3): pixels at least ``value`` bright (the HSV
    value, the largest channel, 0–255) and at most ``saturation`` saturated (HSV saturation,
    0–255), grown by ``grow`` pixels; None where there are none. A grey frame: pixels at least
    ``value`` bright."""
    if rgb.ndim == 2:
        m = cv2.inRange(rgb, value, 255)
    else:
        hsv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)
        m = cv2.inRange(hsv, (0, 0, value), (255, saturation, 255))
    if not cv2.countNonZero(m):
        return None
    return _grow(m > 0, grow)


def _union(a: NDArray[np.bool_] | None, b: NDArray[np.bool_] | None) -> NDArray[np.bool_] | None:
    if a is None:
        return b
    if b is None:
        return a
    return a | b


def _gray_plain(rgb: NDArray[np.uint8]) -> NDArray[np.uint8]:
    if rgb.ndim == 2:
        return np.ascontiguousarray(rgb, dtype=np.uint8)
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)


def _tissue_mean(gray: NDArray[np.uint8], mask: NDArray[np.bool_] | None) -> float:
    if mask is None:
        return float(cv2.mean(gray)[0])
    keep = (~mask).astype(np.uint8)
    if not keep.any():
        return float(cv2.mean(gray)[0])
    return float(cv2.mean(gray, mask=keep)[0])
