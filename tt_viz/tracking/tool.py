"""The tool's pose: from its landmarks (:func:`tool_pose`; a session's tracks,
:func:`tool_pose_from_tracks`) and from the tool mask, independent of the (shiny, textureless)
instrument's appearance.

The instrument enters the image from its border: in each mask the tool is the largest connected
component touching the border. Its shaft axis is the principal axis of the component's pixels,
refined on the midpoints of cross-sections away from the border (where the image border cuts the
shaft obliquely and would tilt a plain principal axis). The tip is the extreme mask point along
the axis at the end away from the border; the angle follows docs/formats.md: the direction from the
shaft towards the tip, ``atan2(dy, dx)`` in pixels.

:func:`fuse_tool_landmarks` turns per-frame mask poses into the annotation's tool landmarks: the
tip keeps its annotated offset from the mask's extreme point (in the tool's own frame, measured on
the annotated frame: the mask's extreme point is the jaws' end, an annotator may click a little
behind it), and each shaft landmark sits on the axis at its annotated distance from the tip. Where
tracked tool landmarks are given too, frames where the two disagree are flagged.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from tt_viz.geometry import angle_from_direction, direction_from_angle, wrap_angle
from tt_viz.io.landmarks import Annotation
from tt_viz.io.tracks import ToolPose, Tracks
from tt_viz.tracking.base import Array, Progress, ProgressReporter

__all__ = [
    "MaskPoses",
    "ToolLandmarks",
    "fuse_tool_landmarks",
    "tool_pose",
    "tool_pose_from_mask",
    "tool_pose_from_tracks",
    "tool_poses_from_masks",
]


def tool_pose(
    tip: ArrayLike,
    shaft: ArrayLike,
    *,
    tip_visible: ArrayLike | None = None,
    shaft_visible: ArrayLike | None = None,
    tip_confidence: ArrayLike | None = None,
    shaft_confidence: ArrayLike | None = None,
) -> ToolPose:
    """The tool's SE(2) pose per frame from its landmarks.

    The tool is seen where the tip and at least one shaft landmark are visible; the angle is the
    direction from the centroid of the visible shaft landmarks to the tip, ``atan2(dy, dx)``, the
    confidence the smaller of the tip's and the visible shaft landmarks' mean confidence. Where
    not seen the pose is NaN: nothing is filled in.

    Parameters
    ----------
    tip : shape (T, 2), the tool tip, pixels.
    shaft : shape (T, S, 2), the tool-shaft landmarks.
    tip_visible : shape (T,), default all visible; shaft_visible : shape (T, S), likewise.
    tip_confidence : shape (T,), default 1; shaft_confidence : shape (T, S), likewise.
    """
    tip = np.asarray(tip, dtype=np.float64)
    shaft = np.asarray(shaft, dtype=np.float64)
    T, S = shaft.shape[:2]
    tip_vis = np.ones(T, bool) if tip_visible is None else np.asarray(tip_visible, bool)
    vis = np.ones((T, S), bool) if shaft_visible is None else np.asarray(shaft_visible, bool)
    tip_conf = np.ones(T) if tip_confidence is None else np.asarray(tip_confidence, np.float64)
    conf = np.ones((T, S)) if shaft_confidence is None else np.asarray(shaft_confidence, np.float64)
    w = vis.astype(np.float64)  # (T, S)
    n = w.sum(axis=1)
    seen = tip_vis & (n >= 1)
    centroid = np.einsum("ts,tsd->td", w, shaft) / np.maximum(n, 1.0)[:, None]
    angle = angle_from_direction(tip - centroid)
    shaft_conf = (w * conf).sum(axis=1) / np.maximum(n, 1.0)
    return ToolPose(
        tip=np.where(seen[:, None], tip, np.nan),
        angle=np.where(seen, angle, np.nan),
        seen=seen,
        confidence=np.where(seen, np.minimum(tip_conf, shaft_conf), 0.0),
    )


def tool_pose_from_tracks(annotation: Annotation, tracks: Tracks) -> ToolPose:
    """A session's tool pose per frame: the tracker's own (``tracks.tool_pose``, from the masks)
    where it has one, else :func:`tool_pose` of the tracked tool landmarks (their visibility and
    effective confidence)."""
    if tracks.tool_pose is not None:
        return tracks.tool_pose
    tip = annotation.indices("tool_tip")[0]
    shaft = annotation.indices("tool_shaft")
    conf = tracks.effective_confidence
    return tool_pose(
        tracks.xy[:, tip],
        tracks.xy[:, shaft],
        tip_visible=tracks.visible[:, tip],
        shaft_visible=tracks.visible[:, shaft],
        tip_confidence=conf[:, tip],
        shaft_confidence=conf[:, shaft],
    )


def tool_pose_from_mask(
    mask: NDArray[np.bool_],
    *,
    min_area: int = 200,
    min_elongation: float = 1.5,
    hint_angle: float | None = None,
    bin_px: float = 4.0,
) -> tuple[Array, float, bool]:
    """Tip position and shaft angle of the tool in one mask.

    Parameters
    ----------
    mask : ndarray of bool, shape (H, W)
        True on the tool.
    min_area : int
        Fewest pixels of a tool component.
    min_elongation : float
        Least ratio of the component's principal standard deviations (a tool is long).
    hint_angle : float, optional
        Expected angle (radians), e.g. the previous frame's: decides the direction when the tool
        does not touch the image border.
    bin_px : float
        Length of the cross-section bins used to refine the axis, pixels.

    Returns
    -------
    tip_xy : ndarray, shape (2,)
        The extreme mask point along the axis, taken on the axis, pixels (NaN when no tool is
        found).
    angle_rad : float
        Direction from the shaft towards the tip, radians in (-pi, pi] (NaN when no tool).
    ok : bool
        False when no tool component is found, it is not elongated, the tip lies on the image
        border (out of view), or its direction could not be told (no border contact, no hint).
    """
    nan = np.full(2, np.nan)
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"Expected a mask of shape (H, W), got {mask.shape}")
    h, w = mask.shape
    m8 = mask.astype(np.uint8)
    # Each component's outer boundary: area and moments from the polygon, extremes from its
    # points (the cross-sections' ends and the tip lie on the boundary).
    contours, _ = cv2.findContours(m8, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    best, best_area, best_border = None, 0.0, False
    for c in contours:
        mom = cv2.moments(c)
        area = mom["m00"]
        if area < min_area:
            continue
        p = c.reshape(-1, 2)
        on_edge = bool(
            ((p[:, 0] == 0) | (p[:, 1] == 0) | (p[:, 0] == w - 1) | (p[:, 1] == h - 1)).any()
        )
        # The tool enters from the border: prefer components touching it, then the largest.
        if (on_edge, area) > (best_border, best_area):
            best, best_area, best_border = (c, mom), area, on_edge
    if best is None:
        return nan, float("nan"), False
    contour, mom = best
    on_border = best_border
    ip = contour.reshape(-1, 2)
    border = (ip[:, 0] == 0) | (ip[:, 1] == 0) | (ip[:, 0] == w - 1) | (ip[:, 1] == h - 1)
    pts = ip.astype(np.float64) + 0.5  # pixel centres

    centre = np.array([mom["m10"], mom["m01"]]) / mom["m00"] + 0.5
    cov = np.array([[mom["mu20"], mom["mu11"]], [mom["mu11"], mom["mu02"]]]) / mom["m00"]
    evals, evecs = np.linalg.eigh(cov)
    elongated = bool(evals[0] > 0 and np.sqrt(evals[1] / max(evals[0], 1e-12)) >= min_elongation)
    u = evecs[:, 1]
    # Point the axis away from the border (towards the tip).
    if on_border:
        if ((pts[border] - centre) @ u).mean() > 0:
            u = -u
        directed = True
    elif hint_angle is not None and np.isfinite(hint_angle):
        if u @ direction_from_angle(hint_angle) < 0:
            u = -u
        directed = True
    else:
        directed = False
    u, centre = _refine_axis(pts, border, centre, u, bin_px)

    s = (pts - centre) @ u
    s_max = s.max()
    end = s >= s_max - 1.0
    # On the axis, at the extreme boundary pixel centres plus the half pixel to the outline.
    tip = centre + (s_max + 0.5) * u
    tip_on_border = bool(border[end].any())
    angle = float(angle_from_direction(u))
    ok = elongated and directed and not tip_on_border
    return tip, angle, ok


def _refine_axis(
    pts: Array, border: NDArray[np.bool_], centre: Array, u: Array, bin_px: float
) -> tuple[Array, Array]:
    """Refit the axis through the midpoints of cross-sections that the image border does not cut.

    Returns the unit axis (pointing the same way as ``u``) and a point on it.
    """
    for _ in range(2):
        v = np.array([-u[1], u[0]])
        s = (pts - centre) @ u
        lat = (pts - centre) @ v
        b = np.floor((s - s.min()) / bin_px).astype(np.intp)
        nb = int(b.max()) + 1
        if nb < 4:
            break
        count = np.bincount(b, minlength=nb)
        cut = np.bincount(b, weights=border.astype(np.float64), minlength=nb) > 0
        lo = np.full(nb, np.inf)
        hi = np.full(nb, -np.inf)
        np.minimum.at(lo, b, lat)
        np.maximum.at(hi, b, lat)
        keep = (count > 0) & ~cut
        # Also skip the bins right next to a cut one (partly clipped pixels).
        keep &= ~np.convolve(cut, np.ones(3), mode="same").astype(bool)
        if keep.sum() < 4:
            break
        mid_s = np.bincount(b, weights=s, minlength=nb)[keep] / count[keep]
        mid_l = 0.5 * (lo[keep] + hi[keep])
        wts = np.ones(int(keep.sum()))
        mids = centre + mid_s[:, None] * u + mid_l[:, None] * v
        c = (wts[:, None] * mids).sum(axis=0) / wts.sum()
        d = mids - c
        cov = (wts[:, None, None] * d[:, :, None] * d[:, None, :]).sum(axis=0)
        _, evecs = np.linalg.eigh(cov)
        new_u = evecs[:, 1]
        if new_u @ u < 0:
            new_u = -new_u
        if new_u @ u < np.cos(np.deg2rad(20.0)):
            break  # not a shaft-like shape: keep the principal axis
        u, centre = new_u, c
    return u, centre


@dataclass(frozen=True)
class MaskPoses:
    """Tool pose per frame from the masks.

    Attributes
    ----------
    tip : shape (T, 2), extreme mask point along the axis, pixels (NaN where no tool).
    angle : shape (T,), radians (NaN where no tool).
    ok : shape (T,), see :func:`tool_pose_from_mask`.
    """

    tip: Array
    angle: Array
    ok: NDArray[np.bool_]

    @property
    def n_frames(self) -> int:
        return int(self.tip.shape[0])


def tool_poses_from_masks(
    masks: Iterable[NDArray[np.bool_]],
    n_frames: int | None = None,
    *,
    progress: Progress | None = None,
    **kwargs: float,
) -> MaskPoses:
    """:func:`tool_pose_from_mask` over a stream of masks (each frame hinted by the last pose).

    Parameters
    ----------
    masks : iterable of (H, W) bool arrays, in frame order.
    n_frames : read at most this many masks (and require that many).
    progress : callable(n_done) or tqdm-like, told of each mask done.
    kwargs : passed to :func:`tool_pose_from_mask`.
    """
    report = ProgressReporter(progress)
    tips, angles, oks = [], [], []
    hint: float | None = None
    for k, mask in enumerate(masks):
        if n_frames is not None and k >= n_frames:
            break
        tip, angle, ok = tool_pose_from_mask(mask, hint_angle=hint, **kwargs)
        if ok:
            hint = angle
        tips.append(tip)
        angles.append(angle)
        oks.append(ok)
        report.advance()
    if n_frames is not None and len(tips) != n_frames:
        raise ValueError(f"the mask source gave {len(tips)} masks, expected {n_frames}")
    return MaskPoses(
        tip=np.array(tips, dtype=np.float64).reshape(-1, 2),
        angle=np.array(angles, dtype=np.float64),
        ok=np.array(oks, dtype=bool),
    )


@dataclass(frozen=True)
class ToolLandmarks:
    """The annotation's tool landmarks placed from the mask poses.

    Attributes
    ----------
    index : shape (M,), indices of the tool landmarks in the annotation (tip first, then shafts
        in annotation order).
    xy : shape (T, M, 2), positions, pixels; finite everywhere (frames without a usable mask
        carry the tracked landmarks where given and seen, else, hidden, the nearest frame's pose
        within the same segment, or the annotated landmarks where the segment has none).
    visible : shape (T, M).
    angle : shape (T,), the tool angle, radians.
    from_mask : shape (T,), frames placed from the mask.
    disagreement : shape (T,), distance between the mask tip and the tracked tip, pixels (NaN
        where either is missing).
    angle_disagreement : shape (T,), absolute angle difference, radians (NaN where missing).
    flagged : shape (T,), frames where mask and tracked landmarks disagree by more than the
        thresholds.
    has_pose : shape (T,), frames with a measured pose (from the mask, or from the tracked
        landmarks where seen); the others carry a filled, hidden placement.
    """

    index: NDArray[np.intp]
    xy: Array
    visible: NDArray[np.bool_]
    angle: Array
    from_mask: NDArray[np.bool_]
    disagreement: Array
    angle_disagreement: Array
    flagged: NDArray[np.bool_]
    has_pose: NDArray[np.bool_]

    @property
    def pose(self) -> ToolPose:
        """The measured tool pose: tip and angle where :attr:`has_pose`, NaN (not filled)
        elsewhere; confidence 1 where measured, 0 elsewhere."""
        seen = self.has_pose
        return ToolPose(
            tip=np.where(seen[:, None], self.xy[:, 0], np.nan),
            angle=np.where(seen, self.angle, np.nan),
            seen=seen.copy(),
            confidence=seen.astype(np.float64),
        )


def fuse_tool_landmarks(
    annotation: Annotation,
    poses: MaskPoses,
    image_size: tuple[int, int],
    tracked_xy: Array | None = None,
    tracked_visible: NDArray[np.bool_] | None = None,
    *,
    keep_offset: bool = True,
    max_offset_px: float = 20.0,
    flag_px: float = 15.0,
    flag_deg: float = 15.0,
    segments: NDArray[np.integer] | None = None,
) -> ToolLandmarks:
    """Tool landmarks per frame from mask poses (and, optionally, tracked tool landmarks).

    Parameters
    ----------
    annotation : the landmarks, annotated on frame ``annotation.frame``.
    poses : mask poses of every frame, from :func:`tool_poses_from_masks`.
    image_size : ``(width, height)``, pixels.
    tracked_xy : shape (T, M, 2), optional
        Tool landmarks tracked otherwise (same order as ``index``: tip, then shafts), to fill frames
        without a usable mask and to check against.
    tracked_visible : shape (T, M), optional
        Their visibility (all True if not given).
    keep_offset : bool
        Keep the annotated tip's offset from the mask's extreme point (measured on the annotated
        frame, in the tool's frame) when it is at most ``max_offset_px``.
    flag_px, flag_deg : float
        Disagreement thresholds of the check against ``tracked_xy``.
    segments : shape (T,), optional
        A label per frame (e.g. 0 for training frames, 1 for held-out ones): a frame without a
        pose is filled only from frames of its own segment, so no placement crosses a train/test
        boundary. Default: one segment.

    Returns
    -------
    ToolLandmarks
    """
    tip_i = annotation.indices("tool_tip")
    shaft_i = annotation.indices("tool_shaft")
    if tip_i.size != 1 or shaft_i.size < 1:
        raise ValueError("the annotation needs one tool_tip and at least one tool_shaft landmark")
    index = np.concatenate([tip_i, shaft_i])
    T = poses.n_frames
    q = annotation.frame
    if not 0 <= q < T:
        raise ValueError(f"annotated frame {q} is outside the {T} mask poses")
    ann = annotation.xy
    tip_a, shaft_a = ann[tip_i[0]], ann[shaft_i]
    if poses.ok[q]:
        u_q = direction_from_angle(poses.angle[q])
        v_q = np.array([-u_q[1], u_q[0]])
        delta = tip_a - poses.tip[q]
        offset = np.array([delta @ u_q, delta @ v_q])
        if not keep_offset or np.hypot(*offset) > max_offset_px:
            offset = np.zeros(2)
        dist = (tip_a - shaft_a) @ u_q
    else:
        offset = np.zeros(2)
        dist = np.linalg.norm(tip_a - shaft_a, axis=1)

    ok = poses.ok & np.isfinite(poses.tip).all(axis=1) & np.isfinite(poses.angle)
    u = direction_from_angle(np.where(ok, poses.angle, 0.0))  # (T, 2)
    v = np.stack([-u[:, 1], u[:, 0]], axis=-1)
    tip = np.where(ok[:, None], poses.tip, 0.0) + offset[0] * u + offset[1] * v
    xy = np.empty((T, index.size, 2))
    xy[:, 0] = tip
    xy[:, 1:] = tip[:, None, :] - dist[None, :, None] * u[:, None, :]
    angle = np.where(ok, poses.angle, np.nan)
    w, h = image_size
    inside = (xy[..., 0] >= 0) & (xy[..., 0] < w) & (xy[..., 1] >= 0) & (xy[..., 1] < h)
    visible = ok[:, None] & inside

    disagreement = np.full(T, np.nan)
    angle_dis = np.full(T, np.nan)
    if tracked_xy is not None:
        tracked_xy = np.asarray(tracked_xy, dtype=np.float64)
        if tracked_xy.shape != (T, index.size, 2):
            raise ValueError(
                f"Expected tracked_xy of shape {(T, index.size, 2)}, got {tracked_xy.shape}"
            )
        tv = (
            np.ones((T, index.size), bool)
            if tracked_visible is None
            else np.asarray(tracked_visible, dtype=bool)
        )
        seen = tv[:, 0]
        both = ok & seen
        disagreement[both] = np.linalg.norm(tip[both] - tracked_xy[both, 0], axis=1)
        t_angle = angle_from_direction(tracked_xy[:, 0] - tracked_xy[:, 1:].mean(axis=1))
        angle_dis[both] = np.abs(wrap_angle(angle[both] - t_angle[both]))
        # Without a usable mask, take the tracked landmarks where they are seen.
        fill = ~ok & seen
        xy[fill] = tracked_xy[fill]
        angle[fill] = t_angle[fill]
        visible[fill] = tv[fill]
        have = ok | fill
    else:
        have = ok
    flagged = (disagreement > flag_px) | (angle_dis > np.deg2rad(flag_deg))

    # Frames with nothing: the nearest frame of the same segment that has a pose, else the
    # annotated landmarks (hidden, but finite).
    seg = np.zeros(T, np.intp) if segments is None else np.asarray(segments)
    if seg.shape != (T,):
        raise ValueError(f"Expected segments of shape ({T},), got {seg.shape}")
    missing = ~have
    if missing.any():
        nearest = _nearest_true(have, seg)
        take = missing & (nearest >= 0)
        none = missing & (nearest < 0)
        xy[take] = xy[nearest[take]]
        angle[take] = angle[nearest[take]]
        xy[none] = np.concatenate([tip_a[None], shaft_a])[None]
        angle[none] = angle_from_direction(tip_a - shaft_a.mean(axis=0))
        visible[missing] = False
    return ToolLandmarks(
        index=index,
        xy=xy,
        visible=visible,
        angle=angle,
        from_mask=ok,
        disagreement=disagreement,
        angle_disagreement=angle_dis,
        flagged=flagged,
        has_pose=have.copy(),
    )


def _nearest_true(flags: NDArray[np.bool_], segments: NDArray[np.integer]) -> NDArray[np.intp]:
    """For each index, the nearest index of the same segment where ``flags`` is True (the earlier
    one on ties), or -1 where its segment has none; ``flags`` and ``segments`` of shape (T,)."""
    out = np.full(flags.size, -1, dtype=np.intp)
    for label in np.unique(segments):
        k = np.flatnonzero(segments == label)
        src = k[flags[k]]
        if src.size == 0:
            continue
        j = np.searchsorted(src, k)  # first source at or after k
        before = src[np.clip(j - 1, 0, src.size - 1)]
        after = src[np.clip(j, 0, src.size - 1)]
        out[k] = np.where(np.abs(k - before) <= np.abs(after - k), before, after)
    return out
