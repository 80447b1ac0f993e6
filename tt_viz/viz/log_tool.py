"""Logging the tool: observed and predicted poses over the video (arrow, tip, trajectory, the
prediction's ellipses and per-task-frame predictions), in the tissue frame (3D), and as time
series with the per-frame errors.

Pure functions of the stage results, written through a :class:`~tt_viz.viz.writer.Writer`.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np
import rerun as rr
from numpy.typing import NDArray

from tt_viz.learn.estimator import Demonstration
from tt_viz.records import SessionResult
from tt_viz.tissue.regions import frame_ranges
from tt_viz.viz import paths, shapes
from tt_viz.viz.columns import Columns, gaussian_parts
from tt_viz.viz.style import (
    ERROR_COLORS,
    OBSERVED_COLOR,
    PREDICTED_COLOR,
    SIGMAS,
    TASK_FRAME_COLORS,
    TOOL_ARROW_PX,
)
from tt_viz.viz.writer import Array, Writer

__all__ = [
    "log_errors",
    "log_frame_predictions",
    "log_gmr_series",
    "log_observed_series",
    "log_predicted_covariance",
    "log_tool_3d",
    "log_tool_pose",
]


def log_tool_pose(
    out: Writer,
    name: str,
    which: str,
    frames: NDArray[np.integer],
    n_frames: int,
    xy: Array,
    angle: Array,
    seen: NDArray[np.bool_] | None = None,
) -> None:
    """Tool pose per frame: an arrow along the shaft angle ending at the tip, and the tip.

    ``frames`` (F,) are the frames drawn, ``xy`` (F, 2) and ``angle`` (F,) their poses; with
    ``seen`` (n_frames,) the static path is broken where the tool was not seen."""
    entity = paths.tool(name, which)
    color = OBSERVED_COLOR if which == "observed" else PREDICTED_COLOR
    out.static(
        entity,
        rr.Arrows2D.from_fields(
            colors=[color], radii=[3.0], labels=[f"tool {which}"], show_labels=False
        ),
        rr.Points2D.from_fields(
            colors=[color], radii=[5.0], labels=[f"tip {which}"], show_labels=False
        ),
    )
    # The whole trajectory, as in the paper's figure (observed vs predicted), one strip per
    # run of frames where the tool was seen.
    strips = [np.asarray(xy)]
    if seen is not None:
        runs = frame_ranges(seen)
        first = np.cumsum(np.concatenate([[0], runs[:, 1] - runs[:, 0] + 1]))
        strips = [np.asarray(xy)[a:b] for a, b in itertools.pairwise(first)]
    out.static(paths.tool_path(name, which), rr.LineStrips2D(strips, colors=[color], radii=[1.0]))
    origins, vectors = shapes.pose_arrows(xy, angle, TOOL_ARROW_PX)
    parts = (
        (rr.Arrows2D, {"origins": origins, "vectors": vectors}),
        (rr.Points2D, {"positions": np.asarray(xy)}),
    )
    out.send(Columns(entity, parts, frames, n_frames))


def log_predicted_covariance(
    out: Writer, name: str, frames: NDArray[np.integer], n_frames: int, xy: Array, cov: Array
) -> None:
    """1σ and 2σ ellipses of the predicted tip position, per frame (an ``Ellipses2D`` under a
    per-frame ``Transform3D``, :func:`~tt_viz.viz.columns.gaussian_parts`)."""
    entity = paths.tool_covariance(name)
    out.static(
        entity,
        rr.Ellipses2D.from_fields(
            colors=[PREDICTED_COLOR],
            line_radii=[1.5, 1.0],
            labels=[f"{s:g}σ" for s in SIGMAS],
            show_labels=False,
        ),
    )
    out.send(Columns(entity, gaussian_parts(xy, cov, SIGMAS), frames, n_frames))


def log_frame_predictions(
    out: Writer,
    name: str,
    frames: NDArray[np.integer],
    n_frames: int,
    frame_xy: Array,
    task_frames: Sequence[str] = (),
) -> None:
    """Each task frame's own position prediction (before the product), per frame: ``frame_xy``
    (P, F, 2); ``task_frames`` (P,) name the task frames (``frame_<m>`` when not given)."""
    P, T = frame_xy.shape[:2]
    task_frames = tuple(task_frames) or tuple(f"frame_{m}" for m in range(P))
    entity = paths.tool_frames(name)
    out.static(
        entity,
        rr.Points2D.from_fields(
            labels=[f"{f} frame" for f in task_frames],
            show_labels=False,
            colors=[TASK_FRAME_COLORS.get(f, (255, 255, 255)) for f in task_frames],
            radii=[3.0],
        ),
    )
    xy = np.swapaxes(frame_xy, 0, 1).reshape(T * P, 2)
    out.send(Columns.of(entity, rr.Points2D, {"positions": xy}, frames, n_frames, np.full(T, P)))


def log_tool_3d(
    out: Writer,
    name: str,
    which: str,
    frames: NDArray[np.integer],
    n_frames: int,
    rel_xy: Array,
    rel_angle: Array,
) -> None:
    """Transform3D tissue frame -> tool (tip at the origin, x along the shaft), per frame."""
    entity = paths.tool_3d(name, which)
    color = OBSERVED_COLOR if which == "observed" else PREDICTED_COLOR
    out.static(
        entity,
        rr.Arrows3D(
            origins=[[-TOOL_ARROW_PX, 0.0, 0.0]],
            vectors=[[TOOL_ARROW_PX, 0.0, 0.0]],
            colors=[color],
            radii=[2.5],
            labels=[f"tool {which}"],
            show_labels=False,
        ),
        rr.TransformAxes3D(axis_length=25.0),
    )
    T = len(frames)
    out.send(
        Columns.of(
            entity,
            rr.Transform3D,
            {
                "translation": np.column_stack([rel_xy, np.zeros(T)]),
                "quaternion": shapes.quaternions_about_z(rel_angle),
            },
            frames,
            n_frames,
        )
    )


def log_observed_series(out: Writer, name: str, demo: Demonstration) -> None:
    """Observed x, y (px) and angle (degrees) over time, where the tool was seen."""
    T = len(demo)
    seen = demo.tool_visible
    values = {
        "x": demo.tool_xy[seen, 0],
        "y": demo.tool_xy[seen, 1],
        "angle": np.degrees(demo.tool_angle[seen]),
    }
    for q in paths.QUANTITIES:
        out.series(
            paths.plot(name, q, "observed"),
            values[q],
            demo.frame[seen],
            T,
            label=f"{q} observed",
            color=OBSERVED_COLOR,
            width=2.0,
        )


def log_gmr_series(out: Writer, name: str, result: SessionResult) -> None:
    """GMR mean and ±2σ bands of x, y (px) and angle (degrees) over time: per quantity one
    entity ``plots/<s>/<q>/gmr`` of three series (:data:`~tt_viz.viz.paths.GMR_SERIES`)."""
    d, p = result.demonstration, result.prediction
    T = len(d)
    std = p.xy_std
    bands = {
        "x": (p.xy[:, 0], std[:, 0]),
        "y": (p.xy[:, 1], std[:, 1]),
        "angle": (np.degrees(p.angle), np.degrees(p.angle_std)),
    }
    for q in paths.QUANTITIES:
        mean, sd = bands[q]
        out.multi_series(
            paths.gmr_plot(name, q),
            np.column_stack([mean, mean + 2.0 * sd, mean - 2.0 * sd]),
            d.frame,
            T,
            labels=[f"{q} GMR mean", f"{q} GMR +2σ", f"{q} GMR −2σ"],
            colors=[PREDICTED_COLOR] * 3,
            widths=[2.0, 1.0, 1.0],
        )


def log_errors(out: Writer, name: str, result: SessionResult) -> None:
    """Per-frame position (px) and angle (degrees) errors, train and test frames apart, in
    the frames scored (the tool seen)."""
    d, e = result.demonstration, result.errors
    T = len(d)
    for kind, values in (("position_px", e.position_px), ("angle_deg", e.angle_deg)):
        for split, mask in (
            ("train", ~result.test & e.scored),
            ("test", result.test & e.scored),
        ):
            if not mask.any():
                continue
            out.series(
                paths.error_plot(name, kind, split),
                values[mask],
                d.frame[mask],
                T,
                label=f"{kind} {split}",
                color=ERROR_COLORS[kind, split],
            )
