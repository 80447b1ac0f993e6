"""A session with depth lifted to 3D camera space in one pass (a :class:`Session3D`): its
tissue landmarks, regions and 3D tissue frame, the tool and the tip's distance from the tissue
surface, colour clouds; pixels put on the surface (the predicted contact point); the 3D stage's
settings. :func:`tt_viz.pipeline.session_geometry` runs this on a session's records.

Memory is one frame: the depth maps, masks and frames are read through their iterators frame by
frame, and nothing is kept of a frame but the few points computed from it (each cloud's points
are copies), so a 156-frame 640x512 session holds one depth map, one mask and one frame at a
time. The lifting is one pass over depth, masks and frames; the predicted contact, known only
after the model is fitted, is a second pass over depth and masks.

Lengths are the scene's unit: millimetres with ``--depth-scale`` giving millimetres per stored
depth value (EndoNeRF: 1).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tt_viz.geometry.camera import Pinhole
from tt_viz.io.landmarks import Annotation
from tt_viz.io.tracks import Tracks
from tt_viz.tissue.frame3d import region_means_3d, tissue_frames_3d
from tt_viz.tissue.regions import Regions
from tt_viz.tissue.session3d import Session3D
from tt_viz.tissue.surface import (
    SAMPLE_RADIUS,
    lift_points,
    point_cloud,
    sample_depth,
    surface_point,
    tool_surface_distance,
    tool_tip_depth,
)

Array = NDArray[np.float64]

CLOUD_POINTS = 1_000
"""Default most points of a frame's tissue cloud (of 327,680 pixels at 640x512)."""
CLOUD_STRIDE = 10
"""Default frames between two clouds (frames 0, 10, 20, ...): 16 clouds of a 156-frame session,
about 0.25 MB of the recording (``benchmarks/bench_recording.py --space3d``)."""
CONTACT_THRESHOLD_MM = 1.0
"""Default distance (mm) of the tool tip from the tissue surface below which it touches."""
UNIT = "mm"
"""The unit of the 3D lengths (``metrics.json``'s contact block says it)."""

__all__ = [
    "CLOUD_POINTS",
    "CLOUD_STRIDE",
    "CONTACT_THRESHOLD_MM",
    "UNIT",
    "GeometrySettings",
    "contact_error",
    "lift_session",
    "region_covariances",
    "surface_points",
]


@dataclass(frozen=True)
class GeometrySettings:
    """Settings of the 3D stage.

    Attributes
    ----------
    contact_threshold : distance (mm) below which the tip touches the tissue, > 0.
    cloud_points : most points of a frame's cloud, >= 1.
    cloud_stride : a cloud every ``cloud_stride`` frames (frame 0 first), >= 1.
    """

    contact_threshold: float = CONTACT_THRESHOLD_MM
    cloud_points: int = CLOUD_POINTS
    cloud_stride: int = CLOUD_STRIDE

    def __post_init__(self) -> None:
        if not (np.isfinite(self.contact_threshold) and self.contact_threshold > 0):
            raise ValueError(f"contact threshold must be > 0 mm, got {self.contact_threshold:g}")
        if self.cloud_points < 1 or self.cloud_stride < 1:
            raise ValueError(
                f"expected cloud_points >= 1 and cloud_stride >= 1, got {self.cloud_points}, "
                f"{self.cloud_stride}"
            )


def region_covariances(points: Array, labels: NDArray[np.intp], n_regions: int) -> Array:
    """Each region's covariance (ddof 1, as in 2D) of its finite points per frame, (T, K, 3, 3);
    NaN where fewer than two of its points are finite.

    ``points`` (T, M, 3) are the lifted tissue landmarks, ``labels`` (M,) their regions."""
    T = points.shape[0]
    out = np.full((T, n_regions, 3, 3), np.nan)
    finite = np.isfinite(points).all(axis=-1)
    for j in range(n_regions):
        p = points[:, labels == j]
        f = finite[:, labels == j]
        n = f.sum(axis=1)
        ok = n >= 2
        if not ok.any():
            continue
        q = np.where(f[..., None], p, 0.0)
        mean = q.sum(axis=1) / np.maximum(n, 1)[:, None]
        d = np.where(f[..., None], p - mean[:, None], 0.0)
        cov = np.einsum("tmi,tmj->tij", d, d) / np.maximum(n - 1, 1)[:, None, None]
        out[ok, j] = cov[ok]
    return out


def lift_session(
    camera: Pinhole,
    depths: Iterable[NDArray],
    masks: Iterable[NDArray[np.bool_] | None],
    frames: Iterable[NDArray[np.uint8] | None],
    tracks: Tracks,
    annotation: Annotation,
    regions: Regions,
    tip_xy: Array,
    region_valid: NDArray[np.bool_] | None = None,
    settings: GeometrySettings = GeometrySettings(),
) -> Session3D:
    """A session lifted to 3D in one pass over its depth maps, masks and frames.

    Parameters
    ----------
    camera : the depth maps' intrinsics.
    depths, masks, frames : one (H, W) depth map (mm, NaN invalid), (H, W) bool tool mask (or
        None) and (H, W, 3) uint8 frame (or None: grey clouds) per frame, read one at a time.
    tracks : the landmark tracks (T, N); a landmark not visible in a frame is NaN there.
    annotation : the landmarks' roles (tissue lifted with tissue depth, the tool's with the
        tool's own depth pixels: the tip by :func:`~tt_viz.tissue.surface.tool_tip_depth`, the shaft
        by the median of the tool pixels near it).
    regions : the tissue regions (means and covariances of their lifted landmarks).
    tip_xy : shape (T, 2), the tool tip the model sees (NaN where unseen): its 3D point and
        signed distance from the surface (:func:`~tt_viz.tissue.surface.tool_surface_distance`).
    region_valid : shape (T, K), the 2D Gaussians' valid flags, the 3D frame's weights.
    settings : the contact threshold and the clouds' budget and stride.

    Raises
    ------
    ValueError
        From :func:`~tt_viz.tissue.frame3d.tissue_frames_3d`: fewer than three regions, or no frame
        with three regions lifted.
    """
    T, N = tracks.visible.shape
    tissue = regions.landmark_index
    tool_idx = np.concatenate([annotation.indices("tool_tip"), annotation.indices("tool_shaft")])
    landmarks = np.full((T, N, 3), np.nan)
    dist = np.full(T, np.nan)
    tip = np.full((T, 3), np.nan)
    clouds = []
    for k, depth, mask, rgb in zip(range(T), depths, masks, frames, strict=False):
        vis = tracks.visible[k]
        xy = tracks.xy[k]
        landmarks[k, tissue] = lift_points(camera, depth, xy[tissue], tool_mask=mask)
        tool_pixels = None if mask is None else ~np.asarray(mask, dtype=bool)
        z = sample_depth(depth, xy[tool_idx], radius=SAMPLE_RADIUS, exclude=tool_pixels)
        if tool_idx.size:
            z[0] = tool_tip_depth(depth, xy[tool_idx[0]], mask)
        landmarks[k, tool_idx] = camera.back_project(xy[tool_idx], z)
        landmarks[k, ~vis] = np.nan
        if np.isfinite(tip_xy[k]).all():
            dist[k], tip[k] = tool_surface_distance(camera, depth, tip_xy[k], mask)
        if k % settings.cloud_stride == 0:
            cloud = point_cloud(camera, depth, rgb, mask, budget=settings.cloud_points)
            clouds.append((k, cloud))
    lifted = landmarks[:, tissue]
    means = region_means_3d(lifted, regions.labels, regions.n_regions)
    weights = None if region_valid is None else np.asarray(region_valid, dtype=np.float64)
    frame = tissue_frames_3d(means, weights=weights)
    return Session3D(
        camera=camera,
        landmarks=landmarks,
        region_means=means,
        region_covariances=region_covariances(lifted, regions.labels, regions.n_regions),
        frame=frame,
        tool=landmarks[:, tool_idx],
        tip=tip,
        distance=dist,
        contact_threshold=float(settings.contact_threshold),
        cloud_positions=np.concatenate(
            [c.positions for _, c in clouds] or [np.empty((0, 3), np.float32)]
        ),
        cloud_colors=np.concatenate([c.colors for _, c in clouds] or [np.empty((0, 3), np.uint8)]),
        cloud_frames=np.concatenate(
            [np.full(c.n_points, k, np.int32) for k, c in clouds] or [np.empty(0, np.int32)]
        ),
    )


def surface_points(
    camera: Pinhole,
    depths: Iterable[NDArray],
    masks: Iterable[NDArray[np.bool_] | None],
    xy: Array,
) -> Array:
    """Pixels ``xy`` (T, P, 2) put on the tissue surface frame by frame
    (:func:`~tt_viz.tissue.surface.surface_point`), (T, P, 3); NaN where a pixel is NaN or the
    surface around it has too little depth."""
    out = np.full((*xy.shape[:-1], 3), np.nan)
    for k, depth, mask in zip(range(xy.shape[0]), depths, masks, strict=False):
        for i, p in enumerate(xy[k]):
            if np.isfinite(p).all():
                out[k, i] = surface_point(camera, depth, p, mask)
    return out


def contact_error(g: Session3D) -> Array:
    """Distance (T,), mm, of the predicted contact point from the observed tip's surface point;
    NaN where either is unknown (or before prediction)."""
    if g.predicted_tip is None or g.tip_surface is None:
        return np.full(g.n_frames, np.nan)
    return np.linalg.norm(g.predicted_tip - g.tip_surface, axis=-1)
