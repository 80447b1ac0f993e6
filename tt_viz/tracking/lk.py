"""The default CPU point tracker: OpenCV pyramidal Lucas–Kanade made robust for tissue.

Per frame, for all points at once (one ``calcOpticalFlowPyrLK`` call per direction, one batched
patch match):

1. *Flow.* Pyramidal LK from the previous frame, checked by LK back again (forward–backward error
   below ``fb_threshold``). A flow is not trusted where the tool mask comes within
   ``trust_margin`` of the point (the pyramid's coarse levels see the tool and are dragged by it),
   or where it disagrees with the leave-one-out motion of its neighbours (``coherence_tol``).
2. *Anchor (drift control).* Each trusted point is matched against its own patch in the annotated
   (query) frame: an affine Lucas–Kanade match with a gain and bias per patch, leaving out pixels
   on or next to the tool in either frame (``_affine.match_affine``). A match that converges,
   correlates (``min_ncc``), is well supported (``min_support``), pins the position in both
   directions (``min_isotropy``: not a lone edge) and lies within ``drift_tol`` of the flow
   (``refind_radius`` when very good) replaces it: frame-to-frame drift does not accumulate.
   A flow whose point keeps failing the match is suspect, and after ``patience`` frames lost
   (it follows something else: without masks, the tool).
3. *Neighbours and re-finding.* Points without a trusted flow (under or beside the tool, failed
   checks, out of view) move with their verified neighbours: a weighted local affine fit of the
   neighbours' displacements (ridge-regularised towards the global affine motion). Each is then
   looked for near there against its query-frame patch (within ``refind_radius``), so tracking
   resumes when it reappears.
4. *Visibility.* A point is visible where it is inside the image, off the tool mask grown by
   ``mask_margin`` and either tracked or right beside the tool (where the mask says it is seen);
   hidden points keep a finite estimate.

With a query frame after frame 0 the tracker runs forward from the query frame, then backward to
frame 0 from the same start, reading the earlier frames in bounded chunks (``memory_mb``); memory
is otherwise flat in the number of frames. Frames are tracked in grey, scaled to the query frame's
mean brightness over the tissue (endoscopic video flickers).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from tt_viz.tracking._affine import AffineMatch, frame_stack, make_templates, match_affine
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

__all__ = ["LKTracker", "neighbour_displacement"]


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


class _State:
    """The tracker's state while it runs through the frames in one direction."""

    def __init__(
        self,
        tracker: LKTracker,
        gray_q: NDArray[np.uint8],
        mask_q: NDArray[np.bool_] | None,
        query_xy: Array,
        groups: NDArray[np.intp],
    ):
        self.t = tracker
        self.groups = groups
        self.size = (gray_q.shape[1], gray_q.shape[0])
        self.gray_q = gray_q
        self.q_xy = query_xy
        self.q_pts = query_xy.astype(np.float32).reshape(-1, 1, 2)
        occluded = (
            _touches(mask_q, query_xy, tracker._off_vis)
            if mask_q is not None
            else np.zeros(len(query_xy), bool)
        )
        inside = self._inside(query_xy)
        # A point needs its own appearance in the query frame to be anchored and re-found.
        self.has_template = inside & ~occluded
        self.prev_gray = gray_q
        self.prev_xy = query_xy.copy()
        self.tracked = self.has_template.copy()
        self.since_anchor = 0
        self.off_vis = tracker._off_vis
        self.off_trust = tracker._off_trust
        self.lk = tracker._lk_params
        self.off_wide = _disc_offsets(tracker._trust_radius * 2**tracker.refind_levels, 4.0)
        self.templates = make_templates(
            gray_q,
            query_xy,
            tracker.window // 2,
            _grow(mask_q, tracker.edge_px),
            step=tracker.patch_step,
        )
        self.grown: NDArray[np.bool_] | None = None
        self.linear = np.broadcast_to(np.eye(2), (len(query_xy), 2, 2)).copy()
        self.fail_run = np.zeros(len(query_xy), dtype=np.intp)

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
        params = dict(self.lk, maxLevel=min(levels, self.t.levels))
        q = self.q_pts[idx]
        g = guess.astype(np.float32).reshape(-1, 1, 2)
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
        a, st1, _ = cv2.calcOpticalFlowPyrLK(self.gray_q, gray, q, g, flags=flags, **params)
        qb, st2, _ = cv2.calcOpticalFlowPyrLK(gray, self.gray_q, a, q.copy(), flags=flags, **params)
        a = a.reshape(-1, 2).astype(np.float64)
        err = np.linalg.norm(qb.reshape(-1, 2) - self.q_xy[idx], axis=1)
        ok = (st1.ravel() == 1) & (st2.ravel() == 1) & np.isfinite(a).all(axis=1)
        return a, ok & (err < self.t.fb_threshold)

    def _match(
        self,
        stack: NDArray[np.float32],
        mask: NDArray[np.bool_] | None,
        idx: NDArray[np.intp],
        start: Array,
        guess: Array,
        linear: Array,
        lost: bool,
    ) -> tuple[NDArray[np.bool_], AffineMatch]:
        """Affine-match the templates of points ``idx`` (from ``guess`` (M, 2), ``linear``
        (M, 2, 2)); accept matches close to ``start`` (M, 2); update the state's warps and
        failure counts; return which matched (M,) and the match."""
        t = self.t
        # Pixels at the tool's outline (antialiased, outside the mask) would drag the match.
        m = match_affine(stack, self.templates, idx, guess, linear, self.grown)
        sv = np.linalg.svd(m.linear, compute_uv=False)  # (M, 2)
        sane = (sv[:, 1] > 0.5) & (sv[:, 0] < 2.0) & (sv[:, 0] < 1.5 * sv[:, 1])
        sane &= np.linalg.det(m.linear) > 0
        # A confident match may correct a flow dragged off by more than drift_tol.
        wide = np.full(idx.size, lost) | (m.ncc >= t.sure_ncc)
        radius = np.where(wide, t.refind_radius, t.drift_tol)
        supported = m.support >= t.min_support
        # A patch that is flat or an edge (say, half a vessel beside the tool) does not pin the
        # position along the edge: such a match would slide; keep the flow / neighbour estimate.
        pinned = m.isotropy >= t.min_isotropy
        ok = m.converged & sane & (m.ncc >= t.min_ncc) & supported & pinned
        ok &= np.linalg.norm(m.xy - start, axis=1) < radius
        self.linear[idx[ok]] = m.linear[ok]
        # Evidence that a point no longer looks like itself (latched onto the tool, say).
        poor = supported & pinned & ~ok
        self.fail_run[idx] = np.where(ok, 0, self.fail_run[idx] + poor)
        return ok, m

    def _refind(
        self,
        gray: NDArray[np.uint8],
        stack: NDArray[np.float32],
        mask: NDArray[np.bool_] | None,
        idx: NDArray[np.intp],
        new_xy: Array,
        src: NDArray[np.intp],
    ) -> NDArray[np.bool_]:
        """Look for lost points ``idx`` near their estimates ``new_xy[idx]`` (updated in place
        where found); ``src`` are the points placed reliably this frame. Returns which were found.

        The affine match starts at the estimate, with the warp of the neighbours' deformation
        since the query frame; where it fails, a translation LK (at a coarser level where the
        tool is far enough not to drag it) widens the basin and the match is tried from there.
        """
        t = self.t
        start = new_xy[idx]
        linear = self.linear[idx].copy()
        if src.size >= 3:
            _, g = self._neighbours(src, idx, self.q_xy, new_xy, return_gradient=True)
            linear = np.eye(2) + g
        ok, m = self._match(stack, mask, idx, start, start, linear, lost=True)
        new_xy[idx[ok]] = m.xy[ok]
        # Widen the search only where the point does not look like itself at the estimate.
        retry = np.flatnonzero(~ok & ((m.ncc < t.min_ncc) | ~m.converged))
        if retry.size == 0:
            return ok
        ids, st = idx[retry], start[retry]
        guess = st.copy()
        wide = np.ones(retry.size, bool)
        if mask is not None:
            wide = ~_touches(mask, st, self.off_wide)
        for sel, levels in ((wide, t.refind_levels), (~wide, 0)):
            if not sel.any():
                continue
            a, good = self._lk_from_query(gray, ids[sel], st[sel], levels)
            good &= np.linalg.norm(a - st[sel], axis=1) < t.refind_radius
            guess[np.flatnonzero(sel)[good]] = a[good]
        moved = np.linalg.norm(guess - st, axis=1) > 0.5
        if moved.any():
            sub = retry[moved]
            ok2, m2 = self._match(
                stack, mask, idx[sub], start[sub], guess[moved], linear[sub], lost=True
            )
            new_xy[idx[sub[ok2]]] = m2.xy[ok2]
            ok[sub[ok2]] = True
        return ok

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
        t = self.t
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
                k=t.neighbours,
                ridge=t.neighbour_ridge,
                exclude=exclude,
                return_gradient=True,
            )
            disp[sel], grad[sel] = res
        return disp, grad

    def _incoherent(
        self, prev_xy: Array, new_xy: Array, ok: NDArray[np.bool_]
    ) -> NDArray[np.bool_]:
        """Flows that disagree with their neighbours' motion by more than ``coherence_tol``.

        Leave-one-out prediction of each flow from the others of its group, twice: the second
        round leaves out the flows the first one flagged, so one dragged point does not condemn
        its neighbours. Groups with fewer than 4 trusted flows are not checked.
        """
        t = self.t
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
                flagged = np.linalg.norm(disp - pred, axis=1) > t.coherence_tol
                if not flagged.any():
                    break  # nothing to leave out: a second round would give the same
            out[src] = flagged
        return out

    def first(self) -> _Step:
        vis = self.has_template.copy()
        return _Step(self.q_xy.copy(), vis, vis.astype(np.float64))

    def _flow(
        self, gray: NDArray[np.uint8], mask: NDArray[np.bool_] | None
    ) -> tuple[Array, NDArray[np.bool_], Array]:
        """Frame-to-frame LK of the tracked points with a forward-backward check; returns the
        positions (N, 2) (previous ones where no flow), which flows are trusted, and the
        forward-backward errors (N,) (inf where none)."""
        t = self.t
        n = self.q_xy.shape[0]
        prev_xy = self.prev_xy
        flow_ok = np.zeros(n, bool)
        fb = np.full(n, np.inf)
        new_xy = prev_xy.copy()
        idx = np.flatnonzero(self.tracked)
        if idx.size:
            lk = self.lk
            p0 = prev_xy[idx].astype(np.float32).reshape(-1, 1, 2)
            p1, st1, _ = cv2.calcOpticalFlowPyrLK(self.prev_gray, gray, p0, None, **lk)
            p0b, st2, _ = cv2.calcOpticalFlowPyrLK(
                gray, self.prev_gray, p1, p0.copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk
            )
            p1 = p1.reshape(-1, 2).astype(np.float64)
            err = np.linalg.norm(p0b.reshape(-1, 2) - p0.reshape(-1, 2), axis=1)
            ok = (st1.ravel() == 1) & (st2.ravel() == 1) & np.isfinite(p1).all(axis=1)
            ok &= err < t.fb_threshold
            new_xy[idx[ok]] = p1[ok]
            fb[idx] = np.where(ok, err, np.inf)
            flow_ok[idx[ok]] = True
        if mask is not None:
            # The pyramid's coarse levels see a nearby tool and are dragged by it.
            flow_ok &= ~_touches(mask, new_xy, self.off_trust)
            flow_ok &= ~_touches(mask, prev_xy, self.off_trust)
        flow_ok &= self._inside(new_xy, 1.0)
        if t.coherence_tol is not None:
            flow_ok &= ~self._incoherent(prev_xy, new_xy, flow_ok)
        return new_xy, flow_ok, fb

    def step(self, gray: NDArray[np.uint8], mask: NDArray[np.bool_] | None) -> _Step:
        """Track from the previous frame to ``gray`` (with its tool mask or None)."""
        t = self.t
        n = self.q_xy.shape[0]
        prev_xy = self.prev_xy
        no = np.zeros(n, bool)

        def seen(xy: Array) -> NDArray[np.bool_]:
            occluded = _touches(mask, xy, self.off_vis) if mask is not None else no
            return self.has_template & self._inside(xy) & ~occluded

        self.grown = _grow(mask, t.edge_px)

        # 1. Flow of the tracked points.
        new_xy, flow_ok, fb = self._flow(gray, mask)

        # 2. Anchor them against their appearance in the query frame (affine, masked by the tool).
        stack = frame_stack(gray)
        anchored = no.copy()
        self.since_anchor += 1
        if self.since_anchor >= t.refine_every:
            self.since_anchor = 0
            idx = np.flatnonzero(flow_ok & seen(new_xy))
            if idx.size:
                start = new_xy[idx]
                ok, m = self._match(stack, mask, idx, start, start, self.linear[idx], False)
                new_xy[idx[ok]] = m.xy[ok]
                anchored[idx[ok]] = True
        # A flow whose point does not match its own appearance is suspect: the point moves with
        # its neighbours instead; after ``patience`` frames in a row it is lost (its flow follows
        # something else, such as the tool).
        suspect = flow_ok & (self.fail_run > 0)
        flow_ok &= self.fail_run < t.patience

        # 3. The rest move with their neighbours (verified ones where there are enough), and are
        # looked for near there.
        lost = ~flow_ok | suspect
        if lost.any():
            src = np.flatnonzero(anchored if anchored.sum() >= 3 else flow_ok & ~suspect)
            disp, _ = self._neighbours(src, np.flatnonzero(lost), prev_xy, new_xy)
            new_xy[lost] = prev_xy[lost] + disp
            idx = np.flatnonzero(lost & seen(new_xy))
            if idx.size:
                found = self._refind(gray, stack, mask, idx, new_xy, src)
                anchored[idx[found]] = True

        # 4. Visibility and the state for the next frame.
        inside = self._inside(new_xy)
        occluded = no
        near_tool = no
        if mask is not None:
            occluded = _touches(mask, new_xy, self.off_vis)
            near_tool = _touches(mask, new_xy, self.off_trust)
        tracked = (flow_ok | anchored) & inside & ~occluded
        # Beside the tool a point is seen (the mask says so) though it moves with its neighbours.
        visible = (tracked | near_tool) & self.has_template & inside & ~occluded
        conf = np.where(
            anchored, 1.0, np.where(flow_ok, np.exp(-np.minimum(fb, 1e3) / t.fb_threshold), 0.0)
        )
        conf = np.where(tracked, conf, np.where(visible, 0.5, 0.0))
        self.prev_gray = gray
        self.prev_xy = new_xy
        self.tracked = tracked
        return _Step(new_xy.copy(), visible, conf)


class LKTracker:
    """Pyramidal Lucas–Kanade point tracker with drift control and tool-mask gating.

    Parameters
    ----------
    window : int
        LK window side, pixels (odd).
    levels : int
        Pyramid levels above the full image (``maxLevel``).
    fb_threshold : float
        Largest forward–backward error of an accepted frame-to-frame flow (and of the
        translation search that widens a re-find), pixels.
    drift_tol : float
        Largest correction of a flow estimate by the anchor match, pixels.
    refind_radius : float
        Largest distance between a lost point's neighbour estimate and its re-found position.
    refine_every : int
        Anchor every point against the query frame every this many frames (1 = each frame; lost
        points are tried every frame).
    refind_levels : int
        Pyramid levels of the match that re-finds a lost point (the anchor of a tracked point uses
        the full-resolution image only: it starts close, and coarse levels would let a nearby
        tool drag it).
    mask_margin : float
        A point within this distance of the tool mask is occluded (pixels).
    trust_margin : float or None
        A frame-to-frame flow within this distance of the tool is not trusted: the pyramid's coarse
        levels see the tool and drag the point along (default: the window side). Such points are
        placed by their neighbours and the masked anchor match.
    neighbours : int
        Neighbours used to move a lost point.
    neighbour_ridge : float
        Ridge penalty of the neighbours' affine fit (see :func:`neighbour_displacement`).
    coherence_tol : float or None
        A flow that differs from its neighbours' (leave-one-out) motion by more than this many
        pixels in one frame is rejected as dragged (by the tool edge, a highlight); None = off.
    min_ncc : float
        Least normalised cross-correlation between a point's query-frame patch and its affine
        match for the anchor to be accepted.
    sure_ncc : float
        A match at least this good may move a tracked point by up to ``refind_radius`` (it
        corrects a flow that was dragged off), a weaker one by ``drift_tol`` only.
    min_isotropy : float
        Least ratio of the smaller to the larger eigenvalue of the matched patch's structure
        tensor: an edge-like patch pins the position across the edge only, and its match is not
        used.
    min_support : float
        Least fraction of the patch's (Gaussian) weight off the tool and inside the image.
    edge_px : int
        The anchor match leaves out pixels within this distance of the tool mask (the tool's
        antialiased outline and shadow are not tissue).
    patience : int
        A point whose anchor match fails (on enough support, with a patch that pins the position)
        this many frames in a row is lost: its flow follows something else (without masks, the
        tool); meanwhile it moves with its neighbours.
    patch_step : int
        Sample spacing of the anchor's patch (pixels) over the ``window``; 2 keeps a quarter of
        the pixels, for speed.
    gain_compensation : bool
        Scale each frame's grey levels to the query frame's mean brightness (tissue pixels).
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
        drift_tol: float = 3.0,
        refind_radius: float = 10.0,
        refine_every: int = 1,
        refind_levels: int = 1,
        mask_margin: float = 2.0,
        trust_margin: float | None = None,
        neighbours: int = 8,
        neighbour_ridge: float = 0.1,
        coherence_tol: float | None = 1.5,
        min_ncc: float = 0.8,
        sure_ncc: float = 0.9,
        min_isotropy: float = 0.1,
        min_support: float = 0.5,
        edge_px: int = 3,
        patience: int = 3,
        patch_step: int = 2,
        gain_compensation: bool = True,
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
        if refine_every < 1:
            raise ValueError(f"Expected refine_every >= 1, got {refine_every}")
        if mask_margin < 0 or (trust_margin is not None and trust_margin < 0):
            raise ValueError("mask_margin and trust_margin must be non-negative")
        self.window = window
        self.levels = levels
        self.fb_threshold = fb_threshold
        self.drift_tol = drift_tol
        self.refind_radius = refind_radius
        self.refine_every = refine_every
        self.refind_levels = refind_levels
        self.mask_margin = mask_margin
        self.trust_margin = trust_margin
        self.neighbours = neighbours
        self.neighbour_ridge = neighbour_ridge
        self.coherence_tol = coherence_tol
        self.min_ncc = min_ncc
        self.sure_ncc = sure_ncc
        self.min_isotropy = min_isotropy
        self.min_support = min_support
        self.edge_px = edge_px
        self.patience = patience
        self.patch_step = patch_step
        self.gain_compensation = gain_compensation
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

    def _gray(
        self, rgb: NDArray[np.uint8], mask: NDArray[np.bool_] | None, ref_mean: float | None
    ) -> NDArray[np.uint8]:
        if rgb.ndim == 2:
            gray = np.ascontiguousarray(rgb, dtype=np.uint8)
        else:
            gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        if self.gain_compensation and ref_mean is not None:
            m = _tissue_mean(gray, mask)
            if m > 1.0:
                gray = cv2.convertScaleAbs(gray, alpha=ref_mean / m)
        return gray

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
            together without masks): a lost point moves with the neighbours of its own group only,
            and flows are checked for coherence within their group.

        Returns
        -------
        TrackResult
            ``xy`` (T, N, 2) pixels, ``visible`` (T, N), ``confidence`` (T, N) in [0, 1]: 1 for an
            anchor match, ``exp(-fb_error / fb_threshold)`` for flow only, 0.5 for a point seen
            beside the tool but placed by its neighbours, 0 where not visible.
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
        for k, (rgb, mask) in enumerate(paired(frames, masks)):
            if k >= T:
                break
            mask = None if mask is None else np.asarray(mask, dtype=bool)
            if k < query_frame:
                if k == 0:
                    h, w = rgb.shape[:2]
                    chunk = max(1, int(self.memory_mb * 2**20 // (2 * h * w)))
                    before = deque(maxlen=chunk)
                before.append((_gray_plain(rgb), mask))
                continue
            if k == query_frame:
                g0 = _gray_plain(rgb)
                ref_mean = _tissue_mean(g0, mask) if self.gain_compensation else None
                state = _State(self, g0, mask, q, grp)
                s = state.first()
                gray_q = g0
                mask_q = mask
            else:
                assert state is not None
                s = state.step(self._gray(rgb, mask, ref_mean), mask)
            xy[k], vis[k], conf[k] = s.xy, s.visible, s.confidence
            report.advance()
        if k + 1 < T:
            raise ValueError(f"the frame source gave {k + 1} frames, expected {T}")

        if query_frame > 0:
            state = _State(self, gray_q, mask_q, q, grp)

            def source():
                for rgb, mask in paired(frames, masks):
                    yield _gray_plain(rgb), None if mask is None else np.asarray(mask, bool)

            for k, (g, mask) in reversed_before(source, query_frame, chunk, cached=before):
                if self.gain_compensation:
                    g = self._gray(g, mask, ref_mean)
                s = state.step(g, mask)
                xy[k], vis[k], conf[k] = s.xy, s.visible, s.confidence
                report.advance()
        return TrackResult(xy=xy, visible=vis, confidence=conf)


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
