"""Logging the online prediction, per horizon K: the pose K frames ahead over the video with its
ellipses, its x / y / angle series, the phase it was predicted at, and its errors.

Pure functions of the stage results, written through a :class:`~tt_viz.viz.writer.Writer`.
"""

from __future__ import annotations

import numpy as np
import rerun as rr

from tt_viz.records import SessionResult
from tt_viz.viz import paths, shapes
from tt_viz.viz.columns import Columns, gaussian_parts
from tt_viz.viz.style import ONLINE_COLORS, PREDICTED_COLOR, SIGMAS, TOOL_ARROW_PX
from tt_viz.viz.writer import Writer

__all__ = [
    "log_online",
]


def log_online(out: Writer, name: str, result: SessionResult) -> None:
    """Each online prediction: pose and ellipses over the video, x / y / angle series, the
    phase it was predicted at and its errors (scored frames)."""
    if not result.online:
        return
    d = result.demonstration
    T = len(d)
    out.series(paths.phase_plot(name, "time"), d.t, d.frame, T, label="t", color=PREDICTED_COLOR)
    for rank, (k, (o, e)) in enumerate(sorted(result.online.items())):
        color = ONLINE_COLORS[rank % len(ONLINE_COLORS)]
        series = paths.online_series(k)
        entity = paths.tool_online(name, k)
        p = o.pose
        out.static(
            entity,
            rr.Arrows2D.from_fields(
                colors=[color], radii=[2.0], labels=[f"online {k} ahead"], show_labels=False
            ),
            rr.Points2D.from_fields(
                colors=[color], radii=[4.0], labels=[f"tip online {k}"], show_labels=False
            ),
        )
        origins, vectors = shapes.pose_arrows(p.xy, p.angle, TOOL_ARROW_PX)
        parts = (
            (rr.Arrows2D, {"origins": origins, "vectors": vectors}),
            (rr.Points2D, {"positions": np.asarray(p.xy)}),
        )
        out.send(Columns(entity, parts, d.frame, T))
        out.static(
            paths.online_covariance(name, k),
            rr.Ellipses2D.from_fields(colors=[color], line_radii=[1.0, 0.7]),
        )
        ellipses = gaussian_parts(p.xy, p.xy_covariance, SIGMAS)
        out.send(Columns(paths.online_covariance(name, k), ellipses, d.frame, T))
        values = {"x": p.xy[:, 0], "y": p.xy[:, 1], "angle": np.degrees(p.angle)}
        for q in paths.QUANTITIES:
            out.series(
                paths.plot(name, q, series),
                values[q],
                d.frame,
                T,
                label=f"{q} online {k} ahead",
                color=color,
            )
        out.series(
            paths.phase_plot(name, series),
            o.phase,
            d.frame,
            T,
            label=f"phase online {k} ahead",
            color=color,
        )
        for kind, v in (("position_px", e.position_px), ("angle_deg", e.angle_deg)):
            if e.scored.any():
                out.series(
                    paths.error_plot(name, kind, series),
                    v[e.scored],
                    d.frame[e.scored],
                    T,
                    label=f"{kind} online {k} ahead",
                    color=color,
                )
