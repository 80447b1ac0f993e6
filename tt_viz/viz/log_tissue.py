"""Logging the tissue stages: tracked landmarks, region Gaussians, the PCA reference frame (2D,
its conditioning, and the 3D tissue frame).

Pure functions of the stage results, written through a :class:`~tt_viz.viz.writer.Writer`.
"""

from __future__ import annotations

import numpy as np
import rerun as rr
from numpy.typing import NDArray

from tt_viz.io.tracks import Tracks
from tt_viz.tissue.frames import TissueFrames
from tt_viz.tissue.layout import align_to_layout, mapped_layout
from tt_viz.tissue.regions import RegionGaussians, Regions
from tt_viz.viz import paths, shapes
from tt_viz.viz.columns import Columns, gaussian_parts
from tt_viz.viz.style import (
    CARRIED_COLOR,
    CLASS_REGION,
    E1_COLOR,
    E2_COLOR,
    HIDDEN,
    LANDMARK_RADIUS,
    LAYOUT_COLOR,
    SIGMAS,
    region_color,
)
from tt_viz.viz.writer import Array, Writer

__all__ = [
    "OWN_MOTION_SCALE",
    "log_frame_conditioning",
    "log_landmarks",
    "log_layout",
    "log_reference_frame",
    "log_region_gaussians",
    "log_region_series",
    "log_tissue_frame_3d",
    "log_tracks",
]


#: How much larger a landmark followed on its own evidence is drawn.
OWN_MOTION_SCALE = 1.6


def log_tracks(out: Writer, name: str, tracks: Tracks) -> None:
    """What the tracks give before any region exists: each landmark's label (static) and its
    trail: per frame the step each landmark made into it (a segment from its position in the
    frame before; at frame 0 a point). A view shows an entity's latest row, but of the trails
    the rows of the last :data:`~tt_viz.viz.style.TRAIL_FRAMES` frames (the blueprint's visible
    time range on this entity, :func:`~tt_viz.viz.blueprint.trail_time_ranges`): together the
    landmark's last steps, 2 points a landmark and frame where the whole trail re-sent each
    frame took ``TRAIL_FRAMES + 1``."""
    T, N = tracks.visible.shape
    out.static(
        paths.landmarks(name),
        rr.Points2D.from_fields(
            labels=tracks.ids.tolist(), radii=[LANDMARK_RADIUS], show_labels=False
        ),
    )
    out.send(
        Columns.of(
            paths.trails(name),
            rr.LineStrips2D,
            {"strips": shapes.steps(tracks.xy).reshape(T * N, 2, 2)},
            np.arange(T),
            T,
            np.full(T, N),
        )
    )


def log_landmarks(out: Writer, name: str, tracks: Tracks, classes: NDArray[np.uint16]) -> None:
    """Landmarks per frame coloured by confidence, with their classes ``classes`` (N,) (tool
    part or region, dimmed where hidden); a hidden one's dot has radius 0 (not drawn) and it is
    a hollow circle at its estimate instead; a point the tracker followed on its own evidence
    (``tracks.own_motion``) is drawn larger; the trails' classes (static)."""
    T, N = tracks.visible.shape
    k = np.arange(T)
    vis = tracks.visible
    conf = tracks.effective_confidence
    cls = np.where(vis, classes[None, :], classes[None, :] + HIDDEN)
    colors = shapes.confidence_colors(conf)
    dot = np.full((T, N), LANDMARK_RADIUS)
    if tracks.own_motion is not None:
        dot = np.where(tracks.own_motion, OWN_MOTION_SCALE * LANDMARK_RADIUS, dot)
    radii = np.where(vis, dot, 0.0)  # a transparent dot is drawn black: none at all
    out.send(
        Columns.of(
            paths.landmarks(name),
            rr.Points2D,
            {
                "positions": tracks.xy.reshape(-1, 2),
                "class_ids": cls.reshape(-1),
                "colors": colors.reshape(-1, 4),
                "radii": radii.reshape(-1),
            },
            k,
            T,
            np.full(T, N),
        )
    )
    # Hidden points: a ring at the estimate, as many per frame as are hidden (0 clears).
    lost_entity = paths.lost(name)
    out.static(lost_entity, rr.Ellipses2D.from_fields(line_radii=[1.0], show_labels=False))
    hidden = ~vis  # row-major: frame by frame, like the rows
    n_hidden = hidden.sum(axis=1)
    out.send(
        Columns.of(
            lost_entity,
            rr.Ellipses2D,
            {
                "centers": tracks.xy[hidden],
                "half_sizes": np.full((int(n_hidden.sum()), 2), LANDMARK_RADIUS),
                "colors": shapes.confidence_colors(conf[hidden]),
                "class_ids": np.broadcast_to(classes[None, :], (T, N))[hidden],
            },
            k,
            T,
            n_hidden,
        )
    )
    out.static(
        paths.trails(name),
        rr.LineStrips2D.from_fields(class_ids=classes, radii=[1.0], show_labels=False),
    )


def log_region_gaussians(
    out: Writer, name: str, regions: Regions, gaussians: RegionGaussians
) -> None:
    """Per region, one entity: its 1σ and 2σ ellipses and its mean (a large dot), per frame, in
    the region's colour where the Gaussian is valid and grey where it is carried.

    The ellipses are an ``Ellipses2D`` under a per-frame ``Transform3D`` (the mean and the
    covariance's principal axes, :func:`~tt_viz.viz.columns.gaussian_parts`), and the mean a
    static point at that frame's origin: a row is a transform, two half sizes and colours."""
    T = gaussians.means.shape[0]
    k = np.arange(T)
    for r, region_name in enumerate(regions.names):
        color = np.where(
            gaussians.valid[:, r, None], np.array(region_color(r)), np.array(CARRIED_COLOR)
        ).astype(np.uint8)  # (T, 3)
        entity = paths.region(name, region_name)
        out.static(
            entity,
            rr.Ellipses2D.from_fields(
                labels=[f"{region_name} {s:g}σ" for s in SIGMAS],
                line_radii=[1.5, 1.0],
                show_labels=False,
            ),
            rr.Points2D([[0.0, 0.0]], radii=[6.0]),  # the mean, coloured per frame
        )
        parts = gaussian_parts(
            gaussians.means[:, r], gaussians.covariances[:, r], SIGMAS, colors=color
        )
        parts.append((rr.Points2D, {"colors": color}, None))
        out.send(Columns(entity, parts, k, T))
    log_region_series(out, name, regions, gaussians)


def log_region_series(out: Writer, name: str, regions: Regions, gaussians: RegionGaussians) -> None:
    """Each region's visible landmarks per frame and its reliability (1 valid, 0 carried): one
    entity per quantity (:data:`~tt_viz.viz.paths.REGION_SERIES`), series r the region r."""
    T = gaussians.means.shape[0]
    k = np.arange(T)
    K = len(regions.names)
    for series, values, width in (
        ("visible_points", gaussians.n_visible.astype(np.float64), 2.0),
        ("reliable", gaussians.valid.astype(np.float64), 1.0),
    ):
        out.multi_series(
            paths.region_plot(name, series),
            values[:, :K],
            k,
            T,
            labels=[f"{r} {series.replace('_', ' ')}" for r in regions.names],
            colors=[region_color(r) for r in range(K)],
            widths=[width] * K,
        )


def log_reference_frame(out: Writer, name: str, frames: TissueFrames) -> None:
    """The PCA frame as two arrows from its centre: spread_1 e1 and spread_2 e2."""
    T = frames.origin.shape[0]
    entity = paths.reference_frame(name)
    out.static(
        entity,
        rr.Arrows2D.from_fields(
            colors=[E1_COLOR, E2_COLOR], labels=["e1", "e2"], radii=[2.5], show_labels=False
        ),
    )
    origins, vectors = shapes.frame_arrows(frames.origin, frames.axes, frames.spread)
    out.send(
        Columns.of(
            entity,
            rr.Arrows2D,
            {"origins": origins.reshape(-1, 2), "vectors": vectors.reshape(-1, 2)},
            np.arange(T),
            T,
            np.full(T, 2),
        )
    )


def log_layout(out: Writer, name: str, gaussians: RegionGaussians, frames: TissueFrames) -> None:
    """The regions' layout mapped onto each frame by the similarity its axes come from, as a
    closed polygon through the regions in order (nothing for frames without a layout)."""
    if frames.layout is None:
        return
    T = frames.origin.shape[0]
    alignment = align_to_layout(gaussians.means, frames.layout, gaussians.valid)
    pts = mapped_layout(frames.layout, alignment)  # (T, K, 2)
    strips = np.concatenate([pts, pts[:, :1]], axis=1)
    entity = paths.layout(name)
    out.static(
        entity,
        rr.LineStrips2D.from_fields(
            colors=[LAYOUT_COLOR], radii=[1.0], labels=["region layout"], show_labels=False
        ),
    )
    out.send(Columns.of(entity, rr.LineStrips2D, {"strips": strips}, np.arange(T), T))


def log_frame_conditioning(out: Writer, name: str, frames: TissueFrames) -> None:
    """The frame's conditioning per frame (0 isotropic, 1 collinear), its threshold, and the
    region means' distance from the mapped layout (px): one entity, ``plots/<s>/frame``, its
    series in the order of :data:`~tt_viz.viz.paths.FRAME_SERIES` (no residual without a
    layout)."""
    if frames.conditioning is None:
        return
    T = frames.origin.shape[0]
    rows = [
        (frames.conditioning, E1_COLOR, 2.0, "frame conditioning"),
        (np.full(T, frames.min_conditioning), CARRIED_COLOR, 1.0, "frame threshold"),
    ]
    if frames.residual is not None:
        rows.append((frames.residual, LAYOUT_COLOR, 1.0, "layout residual (px)"))
    out.multi_series(
        paths.frame_plots(name),
        np.column_stack([values for values, *_ in rows]),
        np.arange(T),
        T,
        labels=[label for *_, label in rows],
        colors=[color for _, color, _, _ in rows],
        widths=[width for _, _, width, _ in rows],
    )


def log_tissue_frame_3d(
    out: Writer,
    name: str,
    regions: Regions,
    gaussians: RegionGaussians,
    frames: TissueFrames,
    tissue_scale: Array | None = None,
) -> None:
    """Transform3D image -> tissue reference frame per frame (with the model's scale, so
    the tool poses under it are the model's own local coordinates), and the region means
    in 3D."""
    T = frames.origin.shape[0]
    k = np.arange(T)
    entity = paths.tissue_frame(name)
    out.static(entity, rr.TransformAxes3D(axis_length=80.0))
    translation = np.column_stack([frames.origin, np.zeros(T)])
    s = np.ones(T) if tissue_scale is None else np.asarray(tissue_scale, dtype=np.float64)
    out.send(
        Columns.of(
            entity,
            rr.Transform3D,
            {
                "translation": translation,
                "quaternion": shapes.quaternions_about_z(frames.angle),
                "scale": np.repeat(s[:, None], 3, axis=1),
            },
            k,
            T,
        )
    )
    K = regions.n_regions
    means_entity = paths.region_means_3d(name)
    out.static(
        means_entity,
        rr.Points3D.from_fields(
            class_ids=CLASS_REGION + np.arange(K),
            labels=list(regions.names),
            radii=[5.0],
            show_labels=False,
        ),
    )
    xyz = np.concatenate([gaussians.means, np.zeros((T, K, 1))], axis=-1)
    out.send(
        Columns.of(
            means_entity, rr.Points3D, {"positions": xyz.reshape(-1, 3)}, k, T, np.full(T, K)
        )
    )
