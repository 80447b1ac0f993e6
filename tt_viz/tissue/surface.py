"""The tissue surface from a depth map: point clouds, landmarks lifted to 3D, the tool tip's
distance from the surface and the frames of contact.

Everything is in camera space (OpenCV axes, the scene's unit; see
:mod:`tt_viz.geometry.camera`). Depth maps are (H, W) with NaN where invalid (as
:func:`tt_viz.io.depth.read_depth` gives them); tool masks are (H, W) bool, True = tool.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tt_viz.geometry.camera import Pinhole

Array = NDArray[np.float64]

POINT_BUDGET = 4_000
"""Default number of points of a frame's cloud (a 640x512 frame has 327,680 pixels): about
60 kB a frame as float32 positions and RGB colours, so a recording logs it sparsely in time."""

SAMPLE_RADIUS = 3
"""Half size, pixels, of the window a tissue point's depth is the median of (7x7)."""

TIP_RADIUS = 6
"""Half size, pixels, of the window of tool pixels whose depth plane gives the tip's depth."""

SURFACE_RADIUS = 48
"""Radius, pixels, of the tissue pixels around the tip that the local surface plane is fitted to."""

MIN_SURFACE_PIXELS = 50
"""Fewest valid tissue pixels near the tip for a surface plane (else the distance is NaN)."""

__all__ = [
    "MIN_SURFACE_PIXELS",
    "POINT_BUDGET",
    "SAMPLE_RADIUS",
    "SURFACE_RADIUS",
    "TIP_RADIUS",
    "PointCloud",
    "SurfacePatch",
    "contact_frames",
    "lift_points",
    "lift_tracks",
    "point_cloud",
    "sample_depth",
    "surface_near",
    "surface_point",
    "tool_distances",
    "tool_surface_distance",
    "tool_tip_depth",
]


@dataclass(frozen=True)
class PointCloud:
    """A frame's coloured tissue points.

    Attributes
    ----------
    positions : shape (N, 3) float32, camera space.
    colors : shape (N, 3) uint8, RGB of the pixels they were seen at.
    pixels : shape (N, 2) int32, their pixel (column, row) in the image.
    """

    positions: NDArray[np.float32]
    colors: NDArray[np.uint8]
    pixels: NDArray[np.int32]

    @property
    def n_points(self) -> int:
        return int(self.positions.shape[0])


def _valid(depth: NDArray, mask: NDArray[np.bool_] | None) -> NDArray[np.bool_]:
    ok = np.isfinite(depth) & (depth > 0)
    return ok if mask is None else ok & ~np.asarray(mask, dtype=bool)


def point_cloud(
    camera: Pinhole,
    depth: NDArray,
    rgb: NDArray[np.uint8] | None = None,
    tool_mask: NDArray[np.bool_] | None = None,
    *,
    budget: int = POINT_BUDGET,
) -> PointCloud:
    """The tissue's points of one frame: valid depth pixels off the tool, at most ``budget``.

    The pixels are taken on a regular grid whose step (the same in x and y) is the smallest
    that leaves at most ``budget`` valid ones, so the cloud covers the image evenly and the same
    grid is used while the valid area stays about the same (deterministic, no random draw).

    Parameters
    ----------
    camera : intrinsics of the depth map's image.
    depth : shape (H, W), scene units, NaN (or <= 0) where invalid.
    rgb : shape (H, W, 3) uint8, the frame (colours); default grey.
    tool_mask : shape (H, W) bool, True = tool (left out).
    budget : the most points, >= 1.
    """
    if budget < 1:
        raise ValueError(f"Expected a point budget >= 1, got {budget}")
    d = np.asarray(depth)
    if d.shape != (camera.height, camera.width):
        raise ValueError(f"Expected depth of {camera.height}x{camera.width}, got {d.shape}")
    valid = _valid(d, tool_mask)
    n = int(valid.sum())
    step = max(1, int(np.ceil(np.sqrt(n / budget)))) if n else 1
    while True:
        sub = valid[step // 2 :: step, step // 2 :: step]
        if int(sub.sum()) <= budget:
            break
        step += 1
    rows, cols = np.nonzero(sub)
    rows = rows * step + step // 2
    cols = cols * step + step // 2
    z = d[rows, cols].astype(np.float64)
    xy = np.stack([cols + 0.5, rows + 0.5], axis=-1)
    positions = camera.back_project(xy, z).astype(np.float32)
    if rgb is None:
        colors = np.full((rows.size, 3), 180, np.uint8)
    else:
        colors = np.asarray(rgb)[rows, cols, :3].astype(np.uint8)
    return PointCloud(positions, colors, np.stack([cols, rows], -1).astype(np.int32))


def _window(xy: Array, radius: int, shape: tuple[int, int]) -> tuple[slice, slice] | None:
    """The pixel window (rows, cols) of half size ``radius`` around the pixel holding ``xy``."""
    if not np.isfinite(xy).all():
        return None
    c, r = int(np.floor(xy[0])), int(np.floor(xy[1]))
    h, w = shape
    r0, r1 = max(r - radius, 0), min(r + radius + 1, h)
    c0, c1 = max(c - radius, 0), min(c + radius + 1, w)
    if r0 >= r1 or c0 >= c1:
        return None
    return slice(r0, r1), slice(c0, c1)


def sample_depth(
    depth: NDArray,
    xy: ArrayLike,
    *,
    radius: int = SAMPLE_RADIUS,
    exclude: NDArray[np.bool_] | None = None,
    min_valid: int = 3,
) -> Array:
    """Robust depth at points: the median of the valid depths in the (2r+1)^2 window around each.

    Parameters
    ----------
    depth : shape (H, W), NaN where invalid.
    xy : shape (..., 2), pixel coordinates.
    radius : the window's half size, pixels.
    exclude : shape (H, W) bool, pixels not to use (the tool, for tissue points).
    min_valid : fewest valid pixels in a window; fewer (or a point outside the image) gives NaN.

    Returns
    -------
    shape (...,), scene units.
    """
    d = np.asarray(depth)
    pts = np.asarray(xy, dtype=np.float64)
    flat = pts.reshape(-1, 2)
    ok = _valid(d, exclude)
    out = np.full(flat.shape[0], np.nan)
    for i, p in enumerate(flat):
        win = _window(p, radius, d.shape)
        if win is None:
            continue
        vals = d[win][ok[win]]
        if vals.size >= min_valid:
            out[i] = float(np.median(vals))
    return out.reshape(pts.shape[:-1])


def lift_points(
    camera: Pinhole,
    depth: NDArray,
    xy: ArrayLike,
    *,
    tool_mask: NDArray[np.bool_] | None = None,
    radius: int = SAMPLE_RADIUS,
) -> Array:
    """Tissue points (..., 2) of one frame lifted to camera space (..., 3) with
    :func:`sample_depth` (tool pixels left out); NaN where no valid depth is near."""
    z = sample_depth(depth, xy, radius=radius, exclude=tool_mask)
    return camera.back_project(xy, z)


def _plane_fit(points: Array) -> tuple[Array, Array, Array]:
    """Centroid (3,), unit normal (3,) (smallest principal axis) and singular values (3,)."""
    c = points.mean(axis=0)
    _, s, vt = np.linalg.svd(points - c, full_matrices=False)
    return c, vt[-1], s


def tool_tip_depth(
    depth: NDArray,
    tip_xy: ArrayLike,
    tool_mask: NDArray[np.bool_] | None = None,
    *,
    radius: int = TIP_RADIUS,
) -> float:
    """The tool's depth at its tip: the plane ``z = a + b x + c y`` fitted (least squares) to the
    valid tool pixels in the window around the tip, evaluated at the tip.

    A plane and not a median, because the tip is the end of the tool: the tool pixels around it
    lie on one side (along the shaft, whose depth changes), so their median is biased by half a
    window's depth change. Without a mask every valid pixel of the window is used. NaN where
    fewer than 6 pixels are valid.
    """
    d = np.asarray(depth)
    tip = np.asarray(tip_xy, dtype=np.float64)
    win = _window(tip, radius, d.shape)
    if win is None:
        return float("nan")
    ok = np.isfinite(d[win]) & (d[win] > 0)
    if tool_mask is not None:
        ok &= np.asarray(tool_mask, dtype=bool)[win]
    rows, cols = np.nonzero(ok)
    if rows.size < 6:
        return float("nan")
    x = cols + win[1].start + 0.5 - tip[0]
    y = rows + win[0].start + 0.5 - tip[1]
    a = np.stack([np.ones_like(x), x, y], axis=-1)
    coef, *_ = np.linalg.lstsq(a, d[win][ok].astype(np.float64), rcond=None)
    return float(coef[0])


@dataclass(frozen=True)
class SurfacePatch:
    """The tissue surface near a point, as a plane in camera space.

    Attributes
    ----------
    centre : shape (3,), the fitted pixels' centroid.
    normal : shape (3,), unit, pointing towards the camera (``normal . centre < 0``).
    n_pixels : how many tissue pixels the plane was fitted to.
    rms : root-mean-square distance of those points from the plane, scene units.
    """

    centre: Array
    normal: Array
    n_pixels: int
    rms: float

    def distance(self, point: ArrayLike) -> float:
        """Signed distance of a point (3,) from the plane, positive on the camera's side."""
        return float(np.dot(np.asarray(point, dtype=np.float64) - self.centre, self.normal))

    def intersect(self, ray: ArrayLike) -> Array:
        """Where the camera ray (3,) (through the origin) meets the plane, (3,); NaN if it
        runs parallel to it."""
        r = np.asarray(ray, dtype=np.float64)
        den = float(np.dot(r, self.normal))
        if abs(den) < 1e-12:
            return np.full(3, np.nan)
        return r * (float(np.dot(self.centre, self.normal)) / den)


def surface_near(
    camera: Pinhole,
    depth: NDArray,
    xy: ArrayLike,
    tool_mask: NDArray[np.bool_] | None = None,
    *,
    radius: int = SURFACE_RADIUS,
    min_pixels: int = MIN_SURFACE_PIXELS,
) -> SurfacePatch | None:
    """The plane of the tissue pixels (valid, off the tool) within ``radius`` px of ``xy`` (2,),
    fitted to their 3D points by PCA (the normal is their smallest principal axis); None where
    fewer than ``min_pixels`` are valid."""
    d = np.asarray(depth)
    p = np.asarray(xy, dtype=np.float64)
    win = _window(p, radius, d.shape)
    if win is None:
        return None
    ok = _valid(d[win], None if tool_mask is None else np.asarray(tool_mask)[win])
    rows, cols = np.nonzero(ok)
    px = np.stack([cols + win[1].start + 0.5, rows + win[0].start + 0.5], axis=-1)
    near = np.hypot(px[:, 0] - p[0], px[:, 1] - p[1]) <= radius
    if int(near.sum()) < max(min_pixels, 3):
        return None
    pts = camera.back_project(px[near], d[win][rows[near], cols[near]])
    centre, normal, s = _plane_fit(pts)
    if np.dot(normal, centre) > 0:
        normal = -normal
    rms = float(s[-1] / np.sqrt(pts.shape[0]))
    return SurfacePatch(centre, normal, int(pts.shape[0]), rms)


def tool_surface_distance(
    camera: Pinhole,
    depth: NDArray,
    tip_xy: ArrayLike,
    tool_mask: NDArray[np.bool_] | None = None,
    *,
    tip_radius: int = TIP_RADIUS,
    surface_radius: int = SURFACE_RADIUS,
) -> tuple[float, Array]:
    """The tool tip's distance from the tissue surface in one frame, along the surface normal.

    The tip's 3D point is its pixel back-projected with :func:`tool_tip_depth`; the surface is
    the plane of the tissue pixels around it (:func:`surface_near`: the tissue under the tool is
    hidden, so the plane is fitted around it and extends beneath). With a mask the tip's depth
    comes from tool pixels and the surface from the others; without one, the window's pixels
    serve both (only right where the tool does not cover the surrounding tissue).

    Returns
    -------
    distance : signed, scene units: positive above the surface (on the camera's side), about 0
        in contact, negative if the tip is measured beneath; NaN without enough valid depth.
    tip : shape (3,), the tip in camera space (NaN where its depth is unknown).
    """
    tip = np.asarray(tip_xy, dtype=np.float64)
    z = tool_tip_depth(depth, tip, tool_mask, radius=tip_radius)
    point = camera.back_project(tip, z)
    patch = surface_near(camera, depth, tip, tool_mask, radius=surface_radius)
    if patch is None or not np.isfinite(point).all():
        return float("nan"), point
    return patch.distance(point), point


def surface_point(
    camera: Pinhole,
    depth: NDArray,
    xy: ArrayLike,
    tool_mask: NDArray[np.bool_] | None = None,
    *,
    radius: int = SURFACE_RADIUS,
) -> Array:
    """The tissue surface's point (3,) seen at ``xy`` (2,): its ray met with the plane of the
    tissue pixels around it (so also under the tool, where the depth map shows the tool); NaN
    without enough tissue depth. A predicted tip put there is the predicted contact point."""
    patch = surface_near(camera, depth, xy, tool_mask, radius=radius)
    if patch is None:
        return np.full(3, np.nan)
    return patch.intersect(camera.rays(xy))


def lift_tracks(
    camera: Pinhole,
    depths: Iterable[NDArray],
    masks: Iterable[NDArray[np.bool_] | None],
    xy: ArrayLike,
    *,
    radius: int = SAMPLE_RADIUS,
) -> Array:
    """Tracked tissue points (T, N, 2) lifted frame by frame (:func:`lift_points`), (T, N, 3).

    ``depths`` and ``masks`` yield one map per frame (``Session.iter_depth()``,
    ``Session.iter_masks()``, or ``None`` masks), so only one frame is in memory at a time."""
    pts = np.asarray(xy, dtype=np.float64)
    out = np.full((*pts.shape[:-1], 3), np.nan)
    for k, (depth, mask) in enumerate(zip(depths, masks, strict=False)):
        if k >= pts.shape[0]:
            break
        out[k] = lift_points(camera, depth, pts[k], tool_mask=mask, radius=radius)
    return out


def tool_distances(
    camera: Pinhole,
    depths: Iterable[NDArray],
    masks: Iterable[NDArray[np.bool_] | None],
    tip_xy: ArrayLike,
) -> tuple[Array, Array]:
    """:func:`tool_surface_distance` per frame: distances (T,) and tips (T, 3) (NaN where the
    tip is unknown, e.g. a NaN tip pixel)."""
    tips = np.asarray(tip_xy, dtype=np.float64)
    dist = np.full(tips.shape[0], np.nan)
    points = np.full((tips.shape[0], 3), np.nan)
    for k, (depth, mask) in enumerate(zip(depths, masks, strict=False)):
        if k >= tips.shape[0]:
            break
        if np.isfinite(tips[k]).all():
            dist[k], points[k] = tool_surface_distance(camera, depth, tips[k], mask)
    return dist, points


def contact_frames(distance: ArrayLike, threshold: float) -> NDArray[np.bool_]:
    """Frames (T,) where the tip is within ``threshold`` (scene units, > 0) of the surface:
    ``distance < threshold`` (NaN: no contact known, False)."""
    if not threshold > 0:
        raise ValueError(f"Expected a contact threshold > 0, got {threshold}")
    d = np.asarray(distance, dtype=np.float64)
    return np.isfinite(d) & (d < threshold)
