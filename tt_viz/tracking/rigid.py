"""Points on one rigid instrument, tracked together: one similarity per frame for the group.

A surgical instrument is smooth metal in front of textured tissue: a small window around a point
on it holds more tissue texture than metal, so frame-to-frame LK of each point follows the tissue
behind the instrument (or slides along the shaft, where the metal shows no structure along its
axis). The instrument as a whole is distinctive: its jaws, clevis and rings, its edges. So the
points of a rigid group (an instrument's tip and shaft landmarks tracked without masks) are
tracked as one body, by the appearance of the instrument between them:

- *Template.* The annotated frame's plain grey levels sampled over a strip around the polyline
  through the group's points, in the order given (tip, then the shaft points: the instrument's
  axis), ``half`` pixels either side of it, on an image pyramid; a strip sample off the mask (where
  there are masks) is left out.
- *Prediction.* The last frame's similarity moved on by its last frame-to-frame motion (constant
  velocity): a fast instrument starts close to where it is.
- *Match.* Gauss–Newton on the similarity (rotation, scale, translation) and a gain and bias,
  coarse to fine over the pyramid, with Huber weights on the residuals (tissue seen through a
  sample near the instrument's outline changes from frame to frame, and the metal's highlight
  moves): the strip's structure along the axis (jaws, rings) pins the position along it, the
  outline and shading across it.
- *Re-detection.* Where the match does not correlate (``min_ncc``), the group is looked for
  afresh around its last position: an exhaustive normalised cross-correlation of the strip, at
  a few rotations, on a coarse level (``cv2.matchTemplate``), over a radius that grows with the
  instrument's speed; then the match again from the best place.
- *Visibility.* The points are visible while the match correlates (``min_ncc``, and not much
  less than it has recently: tissue correlates with a strip of metal up to about 0.67) and they
  are inside the image; a group that is not found keeps its last pose, hidden, until it is.

The points' positions are the similarity applied to their annotated positions in the group's
frame, so they stay rigid with one another.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from tt_viz.tracking._affine import frame_stack
from tt_viz.tracking.base import Array

__all__ = ["GroupPose", "RigidGroup", "pyramid"]


def pyramid(gray: NDArray[np.uint8], levels: int) -> list[NDArray[np.float32]]:
    """Frame stacks (grey level and its derivatives, see
    :func:`~tt_viz.tracking._affine.frame_stack`) of ``gray`` and ``levels`` halvings of it."""
    out = [frame_stack(gray)]
    g = gray
    for _ in range(levels):
        g = cv2.pyrDown(g)
        out.append(frame_stack(g))
    return out


def _apply(p: Array, ab: Array) -> Array:
    """Similarity ``p = (alpha, beta, tx, ty)`` (``x = [[alpha, -beta], [beta, alpha]] ab + t``)
    applied to points ``ab`` (K, 2)."""
    al, be, tx, ty = p
    return np.stack([al * ab[:, 0] - be * ab[:, 1] + tx, be * ab[:, 0] + al * ab[:, 1] + ty], -1)


def _level(p: Array, f: float) -> Array:
    """The similarity at pyramid scale ``f`` (the translation scales, the linear part not)."""
    return p * np.array([1.0, 1.0, f, f])


def _sample(stack: NDArray[np.float32], xy: Array) -> Array:
    """Bilinear samples (K, C) of ``stack`` at points ``xy`` (K, 2), pixel-corner coordinates."""
    m = (xy - 0.5).astype(np.float32).reshape(1, -1, 2)
    s = cv2.remap(
        stack, m[..., 0], m[..., 1], interpolation=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )  # fmt: skip
    return s.reshape(xy.shape[0], -1).astype(np.float64)


def _inside(xy: Array, size: tuple[int, int]) -> NDArray[np.bool_]:
    w, h = size
    return (xy[:, 0] >= 0.5) & (xy[:, 0] <= w - 0.5) & (xy[:, 1] >= 0.5) & (xy[:, 1] <= h - 0.5)


def _ncc(a: Array, b: Array, w: Array) -> float:
    sw = max(float(w.sum()), 1e-9)
    da = a - (w * a).sum() / sw
    db = b - (w * b).sum() / sw
    den = np.sqrt((w * da * da).sum() * (w * db * db).sum())
    return float((w * da * db).sum() / den) if den > 1e-9 else 0.0


def strip_samples(points: Array, half: float, step: float = 2.0) -> Array:
    """Sample points (K, 2) within ``half`` of the polyline through ``points`` (M, 2), on a grid of
    spacing ``step``: the strip a rigid group is matched by (one point: a square patch)."""
    lo = points.min(axis=0) - half
    hi = points.max(axis=0) + half
    gx = np.arange(lo[0], hi[0] + 1e-9, step)
    gy = np.arange(lo[1], hi[1] + 1e-9, step)
    xx, yy = np.meshgrid(gx, gy)
    grid = np.stack([xx.ravel(), yy.ravel()], -1)
    if len(points) == 1:
        return grid
    a, b = points[:-1], points[1:]  # segments (S, 2)
    d = b - a
    t = np.einsum("ksi,si->ks", grid[:, None] - a[None], d) / np.maximum((d * d).sum(1), 1e-12)
    t = np.clip(t, 0.0, 1.0)
    near = a[None] + t[..., None] * d[None]
    dist = np.linalg.norm(grid[:, None] - near, axis=-1).min(axis=1)
    return grid[dist <= half + 1e-9]


@dataclass(frozen=True)
class GroupPose:
    """A rigid group's state in one frame: positions (M, 2), whether it was found (visible where
    inside the image), the match's correlation."""

    xy: Array
    found: bool
    ncc: float


class RigidGroup:
    """One rigid group of points, tracked by its instrument's appearance (see the module
    docstring).

    Parameters
    ----------
    first : the annotated frame's pyramid (:func:`pyramid` of its plain grey levels).
    points : shape (M, 2), the group's points on the annotated frame, px (M >= 2), in order
        along the instrument (its tip first).
    half : the strip's half width, px.
    levels : pyramid levels used by the match (the first stack is level 0).
    support : where the strip may sample on the annotated frame (H, W) bool (the instrument's
        mask), or None: everywhere.
    min_ncc, search_px, iterations : see :class:`~tt_viz.tracking.lk_settings.LKSettings`
        (``group_ncc``, ``group_search_px``), and the Gauss–Newton steps per level.
    sure_ncc : a match from the prediction that correlates at least this well is kept as it
        is; a weaker one is also tried from the re-detection's best place.
    drop : the group is found where its match correlates at least ``min_ncc`` and no more than
        this below its recent level (the mean of its last matches, halved towards each new
        one; it sinks towards ``min_ncc`` while the group is lost).
    """

    def __init__(
        self,
        first: list[NDArray[np.float32]],
        points: Array,
        *,
        half: float = 8.0,
        levels: int = 2,
        support: NDArray[np.bool_] | None = None,
        min_ncc: float = 0.7,
        sure_ncc: float = 0.85,
        drop: float = 0.2,
        search_px: float = 24.0,
        iterations: int = 12,
    ) -> None:
        points = np.asarray(points, np.float64)
        if points.ndim != 2 or points.shape[0] < 2:
            raise ValueError(f"Expected at least 2 points (M, 2), got {points.shape}")
        self.levels = min(levels, len(first) - 1)
        self.coarse = len(first) - 1
        self.min_ncc = min_ncc
        self.sure_ncc = sure_ncc
        self.search_px = search_px
        self.iterations = iterations
        self.size = (first[0].shape[1], first[0].shape[0])
        tip = points[0]
        u = tip - points[1:].mean(axis=0)
        u = u / max(float(np.linalg.norm(u)), 1e-9)
        # The group's frame: origin at its first point, x along the axis (towards the tip).
        self.pose0 = np.array([u[0], u[1], tip[0], tip[1]])
        rel = points - tip
        self.ab_points = np.stack([rel @ u, rel @ np.array([-u[1], u[0]])], -1)
        ab = strip_samples(self.ab_points, half)
        xy = _apply(self.pose0, ab)
        keep = _inside(xy, self.size)
        if support is not None:
            px = np.clip(np.floor(xy).astype(np.intp), 0, [self.size[0] - 1, self.size[1] - 1])
            keep &= support[px[:, 1], px[:, 0]]
        self.ab = ab[keep]
        self.values = [
            _sample(first[lv][..., :1], _apply(_level(self.pose0, 0.5**lv), self.ab * 0.5**lv))[
                :, 0
            ]
            for lv in range(len(first))
        ]
        self.pose = self.pose0.copy()
        self.velocity = np.zeros(4)
        self.found = True
        self.lost = 0
        self.level = 1.0  # the recent correlation of its matches
        self.drop = drop

    @property
    def n_samples(self) -> int:
        return int(self.ab.shape[0])

    def positions(self, pose: Array | None = None) -> Array:
        """The points (M, 2) under ``pose`` (default: the current one)."""
        return _apply(self.pose if pose is None else pose, self.ab_points)

    def _match(
        self, stacks: list[NDArray[np.float32]], start: Array, top: int
    ) -> tuple[Array, float]:
        """Coarse-to-fine Gauss–Newton from ``start`` over levels ``top`` .. 0; the pose and the
        level-0 correlation."""
        pose = start.copy()
        ncc = -1.0
        for lv in range(top, -1, -1):
            f = 0.5**lv
            p, ncc = self._gauss_newton(stacks[lv], self.values[lv], self.ab * f, _level(pose, f))
            if not np.isfinite(p).all():
                return start, -1.0
            pose = _level(p, 1.0 / f)
        return pose, ncc

    def _gauss_newton(
        self, stack: NDArray[np.float32], tv: Array, ab: Array, pose: Array
    ) -> tuple[Array, float]:
        size = (stack.shape[1], stack.shape[0])
        p = pose.copy()
        scale0 = float(np.hypot(p[0], p[1]))
        gain, bias = 1.0, 0.0
        w0 = np.ones(len(tv))
        for it in range(self.iterations):
            x = _apply(p, ab)
            s = _sample(stack, x)
            iv, gx, gy = s[:, 0], s[:, 1], s[:, 2]
            w = w0 * _inside(x, size)
            if w.sum() < 0.25 * len(tv):
                return p, -1.0  # mostly outside the image
            sw = w.sum()
            if it == 0:
                mi, mt = (w * iv).sum() / sw, (w * tv).sum() / sw
                si = np.sqrt(max((w * (iv - mi) ** 2).sum() / sw, 1e-6))
                st = np.sqrt(max((w * (tv - mt) ** 2).sum() / sw, 1e-6))
                gain = float(np.clip(st / si, 0.5, 2.0))
                bias = mt - gain * mi
            r = gain * iv + bias - tv
            if it in (0, 2, 5):
                # Huber's threshold from the residuals' spread (renewed as the match settles).
                ar = np.abs(r[w > 0] - np.median(r[w > 0]))
                c = 1.5 * (1.4826 * float(np.median(ar)) + 1e-3)
            w = w * np.minimum(1.0, c / np.maximum(np.abs(r), 1e-12))
            jx, jy = gain * gx, gain * gy
            jac = np.stack(
                [jx * ab[:, 0] + jy * ab[:, 1], jy * ab[:, 0] - jx * ab[:, 1], jx, jy, iv,
                 np.ones_like(iv)], -1,
            )  # fmt: skip
            jw = jac * w[:, None]
            hess = jw.T @ jac
            hess += np.eye(6) * (1e-6 * np.trace(hess) + 1e-9)
            step = -np.linalg.solve(hess, jw.T @ r)
            if not np.isfinite(step).all():
                return p, -1.0
            p = p + step[:4]
            gain = float(np.clip(gain + step[4], 0.25, 4.0))
            bias += step[5]
            scale = float(np.hypot(p[0], p[1]))
            if not 0.7 * scale0 < scale < 1.4 * scale0:
                return p, -1.0
            if np.hypot(step[2], step[3]) < 0.01 and np.abs(step[:2]).max() < 1e-4:
                break
        x = _apply(p, ab)
        w = w0 * _inside(x, size)
        return p, _ncc(_sample(stack, x)[:, 0], tv, w)

    def _search(
        self, stacks: list[NDArray[np.float32]], around: Array, radius: float
    ) -> tuple[Array, float]:
        """Exhaustive normalised cross-correlation of the strip on the coarsest level within
        ``radius`` (px, full resolution) of ``around``'s place, at five rotations about it; the
        best pose (at full resolution) and its coarse correlation."""
        lv = self.coarse
        f = 0.5**lv
        stack = stacks[lv]
        img = np.ascontiguousarray(stack[..., 0])
        h, w = img.shape
        ab = self.ab * f
        mid = self.ab.mean(axis=0)
        centre = _apply(around, mid[None])[0] * f
        best = (-2.0, around)
        r = int(np.ceil(radius * f)) + 1
        theta0 = np.arctan2(around[1], around[0])
        scale = float(np.hypot(around[0], around[1]))
        for dt in np.deg2rad((-10.0, -5.0, 0.0, 5.0, 10.0)):
            th = theta0 + dt
            lin = scale * np.array([np.cos(th), np.sin(th)])
            # The template: the strip's samples drawn at this rotation around its centre.
            pts = _apply(np.array([lin[0], lin[1], 0.0, 0.0]), ab - mid * f)
            lo = np.floor(pts.min(axis=0)).astype(int) - 1
            hi = np.ceil(pts.max(axis=0)).astype(int) + 1
            tw, th_ = hi - lo + 1
            tmpl = np.zeros((th_, tw), np.float32)
            mask = np.zeros((th_, tw), np.float32)
            ij = np.rint(pts - lo).astype(int)
            tmpl[ij[:, 1], ij[:, 0]] = self.values[lv]
            mask[ij[:, 1], ij[:, 0]] = 1.0
            # The search window: the template's placements with its centre within r.
            x0 = int(np.floor(centre[0])) + lo[0] - r
            y0 = int(np.floor(centre[1])) + lo[1] - r
            x1, y1 = x0 + tw + 2 * r, y0 + th_ + 2 * r
            if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
                cx0, cy0 = max(x0, 0), max(y0, 0)
                cx1, cy1 = min(x1, w), min(y1, h)
                if cx1 - cx0 < tw or cy1 - cy0 < th_:
                    continue
                x0, y0, x1, y1 = cx0, cy0, cx1, cy1
            score = cv2.matchTemplate(img[y0:y1, x0:x1], tmpl, cv2.TM_CCOEFF_NORMED, mask=mask)
            score = np.nan_to_num(score, nan=-1.0, posinf=-1.0, neginf=-1.0)
            j = int(np.argmax(score))
            sy, sx = divmod(j, score.shape[1])
            if score[sy, sx] > best[0]:
                # Template pixel (i, j) holds the sample at pts + mid: its centre's offset.
                c = np.array([x0 + sx - lo[0], y0 + sy - lo[1]], np.float64) + 0.5
                t = c / f - _apply(np.array([lin[0], lin[1], 0.0, 0.0]), mid[None])[0]
                best = (float(score[sy, sx]), np.array([lin[0], lin[1], t[0], t[1]]))
        return best[1], best[0]

    def step(self, stacks: list[NDArray[np.float32]]) -> GroupPose:
        """Track the group into the frame whose pyramid is ``stacks``."""
        predicted = self.pose + self.velocity
        pose, ncc = self._match(stacks, predicted, self.levels)
        # The coarse search as well (it costs little): a match from the prediction can settle
        # on a wrong minimum (one ring for the next) where the instrument turns back.
        speed = float(np.hypot(self.velocity[2], self.velocity[3]))
        radius = self.search_px + 2.0 * speed + self.search_px * self.lost
        around, _ = self._search(stacks, self.pose, radius)
        if ncc < self.sure_ncc and np.abs(self.positions(around) - self.positions(pose)).max() > 1:
            pose2, ncc2 = self._match(stacks, around, self.levels)
            if ncc2 > ncc:
                pose, ncc = pose2, ncc2
        # Found where it correlates about as well as it has been (a drop of more than
        # ``drop`` from its recent level is something else: the instrument has gone).
        self.found = ncc >= max(self.min_ncc, self.level - self.drop)
        if self.found:
            self.velocity = pose - self.pose
            self.pose = pose
            self.lost = 0
            self.level = 0.5 * (self.level + ncc)
        else:
            self.lost += 1
            self.level = max(self.min_ncc, self.level - 0.5 * self.drop)
        return GroupPose(xy=self.positions(), found=self.found, ncc=ncc)
