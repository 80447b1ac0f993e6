"""The LK tracker's patch comparisons, mixed into :class:`~tt_viz.tracking.lk_state.TrackState`:
the affine template match and its acceptance, the re-find around an estimate, the exhaustive
search for a lost point, and each point's exclusion (a tissue point leaves out the tool and the
highlights, a point given on the tool leaves out the tissue).
"""

from __future__ import annotations

from collections.abc import Callable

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
from tt_viz.tracking.preprocess import TrackerFrame, union
from tt_viz.tracking.search import search_templates

__all__ = ["PatchMatching", "along_axis", "disc_offsets", "off_tool", "on_mask", "touches"]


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


def on_mask(mask: NDArray[np.bool_] | None, xy: Array) -> NDArray[np.bool_]:
    """Whether the pixel under each point (N, 2) is set in ``mask`` (False outside the image or
    without a mask)."""
    if mask is None:
        return np.zeros(len(xy), bool)
    h, w = mask.shape
    px = np.floor(np.clip(xy, -1.0, [w, h])).astype(np.intp)
    inside = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
    px = np.clip(px, 0, [w - 1, h - 1])
    return mask[px[:, 1], px[:, 0]] & inside


def along_axis(members: NDArray[np.intp], xy: Array) -> NDArray[np.intp]:
    """``members`` ordered along the principal axis of their points ``xy`` (M, 2): the polyline
    through them does not zigzag."""
    d = xy - xy.mean(axis=0)
    _, vecs = np.linalg.eigh(d.T @ d)
    return members[np.argsort(d @ vecs[:, -1], kind="stable")]


def off_tool(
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


class PatchMatching:
    """Patch matching for :class:`~tt_viz.tracking.lk_state.TrackState` (its state: settings,
    templates, warps, exclusion masks)."""

    settings: LKSettings
    size: tuple[int, int]
    gray_q: NDArray[np.uint8]
    q_xy: Array
    q_pts: NDArray[np.float32]
    lk: dict[str, object]
    on_tool: NDArray[np.bool_]
    templates: Templates
    adaptive: Templates
    linear: Array
    hidden_for: NDArray[np.intp]
    exclude: NDArray[np.float32] | None
    exclude_tool: NDArray[np.float32] | None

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

    def _looks_like(self, frame: TrackerFrame, idx: NDArray[np.intp], xy: Array) -> Array:
        """Correlation (M,) of points ``idx``'s adaptive templates with the frame at ``xy``
        (M, 2); 1 where too little of the patch is off the tool and the highlights to tell."""
        if idx.size == 0:
            return np.ones(0)
        sc = self._scores(frame.stack, self.adaptive, idx, xy)
        return np.where(sc["support"] >= self.settings.min_support, sc["ncc"], 1.0)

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
