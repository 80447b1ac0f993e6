"""Landmarks of the procedural families: the tissue landmarks picked on the texture, and the
annotation (frame 0) and exact tracks of every landmark."""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np
from numpy.typing import NDArray

from tt_viz.io.landmarks import Annotation, Landmark
from tt_viz.io.tracks import Tracks
from tt_viz.synthetic.scene import SceneConfig, inside

__all__ = [
    "ground_truth",
    "pick_landmarks",
]


Array = NDArray[np.float64]


def _balanced_subset(points: Array, centre: Array, n: int, gap: float) -> Array | None:
    """``n`` of ``points`` (K, 2), pairwise over ``gap`` apart, with their mean near ``centre``.

    Greedy (each new point keeps the running mean closest to the centre), then single swaps that
    bring the mean closer. None if no ``n`` points keep the spacing.
    """
    far = np.linalg.norm(points[:, None] - points[None], axis=-1) > gap
    picked: list[int] = []
    allowed = np.ones(len(points), bool)
    while len(picked) < n:
        ok = np.flatnonzero(allowed)
        if ok.size == 0:
            return None
        target = (len(picked) + 1) * centre - points[picked].sum(axis=0)
        best = ok[np.argmin(np.linalg.norm(points[ok] - target, axis=-1))]
        picked.append(int(best))
        allowed &= far[best]
    for _ in range(4 * n):
        total = points[picked].sum(axis=0)
        error = np.linalg.norm(total / n - centre)
        best_gain, swap = 1e-9, None
        for j, out in enumerate(picked):
            rest = picked[:j] + picked[j + 1 :]
            ok = np.flatnonzero(far[rest].all(axis=0))
            if ok.size == 0:
                continue
            e = np.linalg.norm((total - points[out] + points[ok]) / n - centre, axis=-1)
            k = int(np.argmin(e))
            if error - e[k] > best_gain:
                best_gain, swap = error - e[k], (j, int(ok[k]))
        if swap is None:
            break
        picked[swap[0]] = swap[1]
    return points[picked]


def pick_landmarks(
    cfg: SceneConfig,
    region_centres: Array,
    blob_radius: float,
    texture: NDArray[np.uint8],
    to_image0: Callable[[Array], Array],
    tool_mask0: NDArray[np.bool_],
    rng: np.random.Generator,
) -> Array:
    """Tissue landmarks (R * P, 2) in tissue coords, P per region.

    Candidates are textured spots (high Shi-Tomasi score) in the region's blob (``blob_radius``
    around each of ``region_centres`` (R, 2)), away from the tool in frame 0 (``to_image0`` maps
    tissue points (N, 2) to frame 0's image; ``tool_mask0`` is its tool mask) and spread out;
    among them the points are chosen so that their mean stays on the region's nominal centre
    (within about a pixel), so that the PCA frame of the region means is the same tissue frame
    in every session.
    """
    grey = cv2.cvtColor(texture, cv2.COLOR_RGB2GRAY).astype(np.float32)
    score = cv2.cornerMinEigenVal(grey, blockSize=7, ksize=3)
    near_tool = cv2.dilate(tool_mask0.astype(np.uint8), np.ones((13, 13), np.uint8)) > 0
    r = blob_radius
    n = cfg.points_per_region
    chosen = []
    for centre in region_centres:
        rad = r * np.sqrt(rng.uniform(0.0, 1.0, 400))
        ang = rng.uniform(0.0, 2.0 * np.pi, 400)
        cand = centre + rad[:, None] * np.stack([np.cos(ang), np.sin(ang)], -1)
        ix = np.clip(cand.astype(int), 0, [score.shape[1] - 1, score.shape[0] - 1])
        s = score[ix[:, 1], ix[:, 0]]
        px = np.clip(np.floor(to_image0(cand)).astype(int), 0, [cfg.width - 1, cfg.height - 1])
        free = ~near_tool[px[:, 1], px[:, 0]]
        picked = None
        for top, gap in ((0.4, 0.35 * r), (0.7, 0.25 * r), (1.0, 0.1 * r), (1.0, 0.0)):
            pool = np.flatnonzero(free | (gap == 0.0))
            pool = pool[np.argsort(-s[pool], kind="stable")][: max(int(top * pool.size), n)]
            picked = _balanced_subset(cand[pool], centre, n, gap)
            if picked is not None:
                break
        assert picked is not None  # gap 0 always succeeds
        chosen.extend(picked)
    return np.array(chosen)


def ground_truth(
    cfg: SceneConfig,
    tissue_xy: Array,
    tool_pts: Array,
    tool_mask: Callable[[int], NDArray[np.bool_]],
    source: str,
) -> tuple[Annotation, Tracks]:
    """The annotation (frame 0) and exact tracks of a scene.

    Parameters
    ----------
    tissue_xy : shape (T, M, 2), tissue landmarks in pixels, ``points_per_region`` per region.
    tool_pts : shape (T, 1 + S, 2), the tool tip and its shaft landmarks in pixels.
    tool_mask : frame index -> the tool mask (H, W) bool; a tissue point under it is hidden.
    source : names the scene in a validation error.
    """
    T, m = tissue_xy.shape[:2]
    visible = np.ones((T, m + tool_pts.shape[1]), bool)
    for k in range(T):
        mask = tool_mask(k)
        px = np.floor(tissue_xy[k]).astype(int)
        in_image = inside(tissue_xy[k], cfg, 0.0) & (px[:, 0] < cfg.width) & (px[:, 1] < cfg.height)
        pxc = np.clip(px, 0, [cfg.width - 1, cfg.height - 1])
        visible[k, :m] = in_image & ~mask[pxc[:, 1], pxc[:, 0]]
        visible[k, m:] = inside(tool_pts[k], cfg, 0.0)
    P = cfg.points_per_region
    ids = [f"tissue_{i // P}_{i % P}" for i in range(m)]
    ids += ["tool_tip"] + [f"tool_shaft_{i}" for i in range(len(cfg.shaft_landmarks_px))]
    roles = ["tissue"] * m + ["tool_tip"] + ["tool_shaft"] * len(cfg.shaft_landmarks_px)
    xy = np.concatenate([tissue_xy, tool_pts], axis=1)
    landmarks = tuple(
        Landmark(
            id=lid,
            role=role,
            xy=(float(p[0]), float(p[1])),
            cluster=f"region_{i // P}" if role == "tissue" else None,
        )
        for i, (lid, role, p) in enumerate(zip(ids, roles, xy[0], strict=True))
    )
    annotation = Annotation(frame=0, landmarks=landmarks)
    annotation.validate(image_size=cfg.size, source=source)
    return annotation, Tracks(xy=xy, visible=visible, ids=np.array(ids, dtype=str)).validate()
