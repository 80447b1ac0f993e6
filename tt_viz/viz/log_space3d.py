"""Logging a session in 3D camera space: the camera, the tissue surface, the lifted landmarks,
the regions' 3D Gaussians, the 3D tissue frame, the tool, the predicted contact and the tool's
distance from the tissue.

Pure functions of a :class:`~tt_viz.tissue.session3d.Session3D`, written through a
:class:`~tt_viz.viz.writer.Writer`; only sessions with depth get them. Camera space is the
session's root space (``sessions/<s>``, OpenCV axes: x right, y down, z forward, scene units).
The camera is a ``Pinhole`` logged at the video's entity, so the video (and its 2D overlays)
is the camera's image: the 3D view shows the same H.264 frames in the frustum, nothing is
logged twice. Sizes drawn in 3D are fractions of the scene's depth (:func:`scene_depth`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import rerun as rr
from numpy.typing import NDArray

from tt_viz.tissue.session3d import Session3D
from tt_viz.viz import paths, shapes
from tt_viz.viz.blueprint import Eye
from tt_viz.viz.columns import Columns
from tt_viz.viz.style import (
    CAMERA_COLOR,
    CARRIED_COLOR,
    CLASS_REGION,
    COMPONENT_FILL_ALPHA,
    CONTACT_COLOR,
    E1_COLOR,
    E2_COLOR,
    NORMAL_COLOR,
    OBSERVED_COLOR,
    PREDICTED_COLOR,
    TOOL_SHAFT_COLOR,
    region_color,
)
from tt_viz.viz.writer import Array, Writer

__all__ = [
    "CLOUD_FILL",
    "EYE_DISTANCE",
    "EYE_TARGET",
    "FRAME_AXES",
    "IMAGE_PLANE_SHARE",
    "LANDMARK_SHARE",
    "TOOL_SHARE",
    "cloud_radius",
    "frame_axis_length",
    "log_camera",
    "log_distance",
    "log_landmarks_3d",
    "log_predicted_contact",
    "log_regions_3d",
    "log_session3d",
    "log_surface",
    "log_tissue_frame",
    "log_tool_3d",
    "scene_depth",
    "tool_strips",
    "view_eye",
]


IMAGE_PLANE_SHARE = 0.25
"""The camera's image is drawn this share of the scene's depth in front of it."""
LANDMARK_SHARE = 0.018
"""Radius of a lifted landmark, share of the scene's depth (1.4 mm at 80 mm)."""
TOOL_SHARE = 0.006
"""Radius of the tool's line strip, share of the scene's depth."""
CLOUD_FILL = 0.4
"""A surface point's radius, share of the spacing of the cloud's grid (small gaps between
them, so the landmarks and ellipses on the surface show through)."""
FRAME_AXES = 1.5
"""The drawn 3D frame's axes, in in-plane spreads of the region means."""
EYE_ABOVE, EYE_RIGHT = 0.6, 0.8
"""The view's eye: how far above and to the right of the tissue's normal it looks from."""
EYE_DISTANCE = 1.5
"""The eye's distance from its target, share of the tissue's distance from the camera."""
EYE_TARGET = 0.8
"""Where the eye looks: this share of the way from the camera to the tissue."""


def scene_depth(geometry: Session3D) -> float:
    """The scene's typical depth: the median z of the lifted landmarks (else of the cloud),
    scene units; 1 when there is none."""
    z = geometry.landmarks[..., 2]
    z = z[np.isfinite(z)]
    if z.size == 0:
        z = geometry.cloud_positions[:, 2].astype(np.float64)
        z = z[np.isfinite(z)]
    return float(np.median(z)) if z.size else 1.0


def cloud_radius(geometry: Session3D) -> float:
    """Radius of a surface point, scene units: :data:`CLOUD_FILL` of the grid's spacing at the
    scene's depth (the grid's step in pixels is that of the largest frame's cloud)."""
    cam = geometry.camera
    counts = np.bincount(geometry.cloud_frames) if geometry.cloud_frames.size else np.ones(1)
    step_px = np.sqrt(cam.width * cam.height / max(int(counts.max()), 1))
    return float(CLOUD_FILL * step_px * scene_depth(geometry) / cam.fx)


def view_eye(geometry: Session3D) -> Eye:
    """Where the camera-space view looks from and at: (eye position, look target), scene units.

    The target lies between the camera and the middle of the 3D tissue frame's origins (else of
    the landmarks), :data:`EYE_TARGET` of the way to the tissue; the eye looks at the tissue's
    front (its normal points towards the camera) from above and to the right (OpenCV axes: y
    down), far enough for the camera, its image and the surface to be in view."""
    g = geometry
    o = g.frame.origin[np.isfinite(g.frame.origin).all(axis=1)]
    if o.size == 0:
        o = g.landmarks.reshape(-1, 3)
        o = o[np.isfinite(o).all(axis=1)]
    tissue = np.median(o, axis=0) if o.size else np.array([0.0, 0.0, 1.0])
    target = EYE_TARGET * tissue
    n = g.frame.normal[np.isfinite(g.frame.normal).all(axis=1)]
    normal = n.mean(axis=0) if n.size else -target
    normal /= np.linalg.norm(normal) or 1.0
    direction = (
        normal + EYE_ABOVE * np.array([0.0, -1.0, 0.0]) + EYE_RIGHT * np.array([1.0, 0.0, 0.0])
    )
    distance = EYE_DISTANCE * float(np.linalg.norm(tissue))
    eye = target + distance * direction / np.linalg.norm(direction)
    return tuple(eye.tolist()), tuple(target.tolist())  # type: ignore[return-value]


def log_camera(out: Writer, name: str, geometry: Session3D) -> None:
    """The camera as a ``Pinhole`` (intrinsics K, resolution, OpenCV's RDF axes) at the video's
    entity, static: the camera sits at the origin of the session's space (a still camera)."""
    cam = geometry.camera
    out.static(
        paths.video(name),
        rr.Pinhole(
            image_from_camera=cam.matrix,
            resolution=[cam.width, cam.height],
            camera_xyz=rr.ViewCoordinates.RDF,
            image_plane_distance=IMAGE_PLANE_SHARE * scene_depth(geometry),
            color=CAMERA_COLOR,
        ),
    )


def changed_clouds(geometry: Session3D) -> NDArray[np.bool_]:
    """Per cloud point, whether its frame's cloud is logged: a cloud equal to the last one
    logged (points and colours; a still scene) is not, the one before is held instead."""
    g = geometry
    _, starts = np.unique(g.cloud_frames, return_index=True)
    ends = np.append(starts[1:], g.cloud_frames.size)
    keep = np.zeros(g.cloud_frames.size, dtype=bool)
    last: tuple[NDArray, NDArray] | None = None
    for a, b in zip(starts, ends, strict=True):
        cloud = (g.cloud_positions[a:b], g.cloud_colors[a:b])
        if last is None or not (
            np.array_equal(cloud[0], last[0]) and np.array_equal(cloud[1], last[1])
        ):
            keep[a:b] = True
            last = cloud
    return keep


def log_surface(out: Writer, name: str, geometry: Session3D) -> None:
    """The tissue surface: each cloud's coloured points at its frame, held until the next; a
    cloud that did not change is not sent again (:func:`changed_clouds`)."""
    g = geometry
    if g.cloud_frames.size == 0:
        return
    keep = changed_clouds(g)
    frames, counts = np.unique(g.cloud_frames[keep], return_counts=True)
    entity = paths.camera_space_part(name, "surface")
    out.static(entity, rr.Points3D.from_fields(radii=[cloud_radius(g)]))
    out.send(
        Columns.of(
            entity,
            rr.Points3D,
            {"positions": g.cloud_positions[keep], "colors": g.cloud_colors[keep]},
            frames,
            g.n_frames,
            counts,
        )
    )


def log_landmarks_3d(out: Writer, name: str, geometry: Session3D, classes: NDArray) -> None:
    """The lifted landmarks per frame with their classes ``classes`` (N,) (region or tool part:
    the session's annotation context colours them); points without a 3D position are left
    out of their frame."""
    g = geometry
    ok = np.isfinite(g.landmarks).all(axis=-1)  # (T, N)
    T = g.n_frames
    entity = paths.camera_space_part(name, "landmarks")
    out.static(
        entity, rr.Points3D.from_fields(radii=[LANDMARK_SHARE * scene_depth(g)], show_labels=False)
    )
    cls = np.broadcast_to(np.asarray(classes, dtype=np.uint16)[None, :], ok.shape)
    out.send(
        Columns.of(
            entity,
            rr.Points3D,
            {"positions": g.landmarks[ok], "class_ids": cls[ok]},
            np.arange(T),
            T,
            ok.sum(axis=1),
        )
    )


def log_regions_3d(out: Writer, name: str, geometry: Session3D, regions: Sequence[str]) -> None:
    """Each region's 3D Gaussian per frame: an ellipsoid at its mean with 1σ half sizes along
    the covariance's principal axes (a flat disc on a flat tissue), in the region's colour;
    regions without a finite mean and covariance are left out of their frame."""
    g = geometry
    T, R = g.region_means.shape[:2]
    ok = np.isfinite(g.region_means).all(axis=-1) & np.isfinite(g.region_covariances).all(
        axis=(-2, -1)
    )
    half, quat = shapes.ellipsoids(np.where(ok[..., None, None], g.region_covariances, 0.0))
    colors = np.array([(*region_color(r), COMPONENT_FILL_ALPHA) for r in range(R)], dtype=np.uint8)
    entity = paths.camera_space_part(name, "regions")
    out.static(
        entity,
        rr.Ellipsoids3D.from_fields(
            line_radii=[0.25 * TOOL_SHARE * scene_depth(g)],
            fill_mode=rr.components.FillMode.TransparentFillMajorWireframe,
            show_labels=False,
        ),
    )
    rid = np.broadcast_to(np.arange(R)[None, :], (T, R))[ok]
    labels = [regions[r] if r < len(regions) else f"region {r}" for r in rid]
    out.send(
        Columns.of(
            entity,
            rr.Ellipsoids3D,
            {
                "centers": g.region_means[ok],
                "half_sizes": half[ok],
                "quaternions": quat[ok],
                "colors": colors[rid],
                "class_ids": (CLASS_REGION + rid).astype(np.uint16),
                "labels": labels,
            },
            np.arange(T),
            T,
            ok.sum(axis=1),
        )
    )


def frame_axis_length(geometry: Session3D) -> float:
    """Length of the drawn 3D frame's axes: :data:`FRAME_AXES` times the median in-plane spread
    of the region means (scene units), so the axes span the layout; the scene's depth / 10
    without one."""
    s = geometry.frame.spread[:, :2].mean(axis=1)
    s = s[np.isfinite(s) & (s > 0)]
    return FRAME_AXES * float(np.median(s)) if s.size else 0.1 * scene_depth(geometry)


def log_tissue_frame(out: Writer, name: str, geometry: Session3D) -> None:
    """The 3D tissue frame per frame: arrows e1 (red), e2 (green), n (light blue) of
    :func:`frame_axis_length` from its origin; frames without a finite frame are empty."""
    f = geometry.frame
    T = f.origin.shape[0]
    ok = np.isfinite(f.origin).all(axis=1) & np.isfinite(f.axes).all(axis=(1, 2))
    length = frame_axis_length(geometry)
    entity = paths.camera_space_part(name, "tissue_frame")
    out.static(
        entity,
        rr.Arrows3D.from_fields(
            colors=[E1_COLOR, E2_COLOR, NORMAL_COLOR],
            labels=["e1", "e2", "n"],
            radii=[TOOL_SHARE * scene_depth(geometry)],
            show_labels=False,
        ),
    )
    origins = np.repeat(f.origin[ok], 3, axis=0)
    vectors = length * np.swapaxes(f.axes[ok], 1, 2).reshape(-1, 3)  # rows e1, e2, n
    out.send(
        Columns.of(
            entity,
            rr.Arrows3D,
            {"origins": origins, "vectors": vectors},
            np.arange(T),
            T,
            np.where(ok, 3, 0),
        )
    )


def tool_strips(tool: Array) -> tuple[list[Array], NDArray[np.bool_]]:
    """The tool per frame as a polyline from its farthest shaft point to the tip: the finite
    landmarks (tip first in ``tool`` (T, L, 3)) ordered by their distance from the tip. Returns
    the strips of the frames with a finite tip and another point, and those frames (T,)."""
    strips: list[Array] = []
    ok = np.zeros(tool.shape[0], dtype=bool)
    for k, pts in enumerate(tool):
        tip, shaft = pts[0], pts[1:][np.isfinite(pts[1:]).all(axis=1)]
        if not np.isfinite(tip).all() or shaft.shape[0] == 0:
            continue
        order = np.argsort(-np.linalg.norm(shaft - tip, axis=1))
        strips.append(np.vstack([shaft[order], tip]))
        ok[k] = True
    return strips, ok


def log_tool_3d(out: Writer, name: str, geometry: Session3D) -> None:
    """The tool in 3D per frame: its shaft as a line strip ending at the tip, and the tip as a
    point; nothing in frames where the tip is not known in 3D."""
    g = geometry
    T = g.n_frames
    strips, ok = tool_strips(g.tool)
    entity = paths.camera_space_part(name, "tool")
    depth = scene_depth(g)
    out.static(
        entity,
        rr.LineStrips3D.from_fields(
            colors=[TOOL_SHAFT_COLOR], radii=[TOOL_SHARE * depth], show_labels=False
        ),
        rr.Points3D.from_fields(
            colors=[OBSERVED_COLOR], radii=[1.5 * LANDMARK_SHARE * depth], show_labels=False
        ),
    )
    lengths = ok.astype(np.int64)
    tips = np.array([s[-1] for s in strips]).reshape(-1, 3)
    out.send(
        Columns(
            entity,
            ((rr.LineStrips3D, {"strips": strips}), (rr.Points3D, {"positions": tips})),
            np.arange(T),
            T,
            lengths,
        )
    )


def log_predicted_contact(out: Writer, name: str, geometry: Session3D) -> None:
    """The predicted contact point per frame (the predicted tip put on the tissue surface), in
    the prediction's blue; nothing where it is unknown or before a prediction."""
    g = geometry
    if g.predicted_tip is None:
        return
    T = g.n_frames
    ok = np.isfinite(g.predicted_tip).all(axis=1)
    entity = paths.camera_space_part(name, "predicted_contact")
    out.static(
        entity,
        rr.Points3D.from_fields(
            colors=[PREDICTED_COLOR],
            radii=[1.5 * LANDMARK_SHARE * scene_depth(g)],
            labels=["predicted contact"],
            show_labels=False,
        ),
    )
    out.send(
        Columns.of(
            entity,
            rr.Points3D,
            {"positions": g.predicted_tip[ok]},
            np.arange(T),
            T,
            ok.astype(np.int64),
        )
    )


def log_distance(out: Writer, name: str, geometry: Session3D) -> None:
    """The tip's signed distance from the tissue surface per frame (where known), the contact
    threshold, and the frames in contact as markers on the distance (scene units)."""
    g = geometry
    T = g.n_frames
    k = np.arange(T)
    known = np.isfinite(g.distance)
    if known.any():
        out.series(
            paths.contact_plot(name, "distance"),
            g.distance[known],
            k[known],
            T,
            label="tip to tissue distance",
            color=OBSERVED_COLOR,
            width=2.0,
        )
    out.series(
        paths.contact_plot(name, "threshold"),
        np.full(T, g.contact_threshold),
        k,
        T,
        label="contact threshold",
        color=CARRIED_COLOR,
        width=1.0,
    )
    touch = g.contact
    if touch.any():
        entity = paths.contact_plot(name, "contact")
        out.static(
            entity,
            rr.SeriesPoints(
                colors=[CONTACT_COLOR],
                markers=[rr.components.MarkerShape.Circle],
                names=["contact"],
                marker_sizes=[4.0],
            ),
        )
        out.send(Columns.of(entity, rr.Scalars, {"scalars": g.distance[touch]}, k[touch], T))


def log_session3d(
    out: Writer, name: str, geometry: Session3D, classes: NDArray, regions: Sequence[str]
) -> None:
    """Everything of a session in 3D (the predicted contact too, when it is there)."""
    log_camera(out, name, geometry)
    log_surface(out, name, geometry)
    log_landmarks_3d(out, name, geometry, classes)
    log_regions_3d(out, name, geometry, regions)
    log_tissue_frame(out, name, geometry)
    log_tool_3d(out, name, geometry)
    log_predicted_contact(out, name, geometry)
    log_distance(out, name, geometry)
