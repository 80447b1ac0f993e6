"""The viewer layout stored in every recording (built in one function, as rerun's examples do).

Left: the frame view (video with every 2D overlay), one tab per session, above the time series
(x, y, angle with their GMR bands, the errors, the regions' visible points and reliability
with the reference frame's conditioning).
Right: the 3D reference-frame view per session, the model view per task frame and the run
summary, each in tabs. The blueprint and selection panels start collapsed; the time panel shows
its compact scrubber on the ``frame`` timeline.
"""

from __future__ import annotations

from collections.abc import Sequence

import rerun.blueprint as rrb

from tt_viz.viz import paths
from tt_viz.viz.columns import FRAME


def frame_view(name: str) -> rrb.Spatial2DView:
    """The video with its overlays (landmarks, regions, reference frame, tool poses)."""
    return rrb.Spatial2DView(origin=paths.video(name), name=f"{name}: frame")


def reference_frame_view(name: str) -> rrb.Spatial3DView:
    """3D: image plane -> tissue reference frame -> tool (observed and predicted)."""
    return rrb.Spatial3DView(
        origin=paths.session(name),
        contents=["+ $origin/tissue_frame/**", "+ $origin/region_means/**"],
        name=f"{name}: reference frame (3D)",
    )


def model_view(kind: str) -> rrb.Spatial3DView:
    """3D: the TP-GMM in one task frame over (x, y, t scaled to pixels)."""
    return rrb.Spatial3DView(origin=paths.model(kind), name=f"model: {kind} frame")


def series_views(name: str) -> rrb.Grid:
    """The session's time series: x, y, angle (observed, GMR mean ±2σ), the errors, and each
    region's visible points and reliability with the reference frame's conditioning."""
    units = {"x": "x (px)", "y": "y (px)", "angle": "angle (°)"}
    views: list[rrb.TimeSeriesView] = [
        rrb.TimeSeriesView(
            origin=paths.quantity_plots(name, q),
            name=f"{name}: {units[q]}, observed (yellow) vs GMR ±2σ (blue)",
            plot_legend=rrb.PlotLegend(visible=False),
        )
        for q in paths.QUANTITIES
    ]
    views.append(
        rrb.TimeSeriesView(
            origin=paths.error_plots(name),
            name=f"{name}: position (px) and angle (°) errors, train / test",
            plot_legend=rrb.PlotLegend(rrb.Corner2D.LeftTop),
        )
    )
    views.append(
        rrb.TimeSeriesView(
            origin=paths.region_plots(name),
            contents=["+ $origin/**", f"+ /{paths.frame_plots(name)}/**"],
            name=(
                f"{name}: visible points per region; reliable 1 / carried 0; "
                "frame conditioning (0 isotropic, 1 collinear) and its threshold"
            ),
            plot_legend=rrb.PlotLegend(rrb.Corner2D.LeftTop),
        )
    )
    return rrb.Grid(*views, grid_columns=2, name=f"{name}: plots")


def make_blueprint(
    session_names: Sequence[str], *, frame_kinds: Sequence[str] = ("tissue", "image")
) -> rrb.Blueprint:
    """The layout for a recording of ``session_names`` with a model over ``frame_kinds``."""
    names = list(session_names)
    if not names:
        raise ValueError("make_blueprint needs at least one session name")
    left = rrb.Vertical(
        rrb.Tabs(*[frame_view(n) for n in names], name="frames"),
        rrb.Tabs(*[series_views(n) for n in names], name="time series"),
        row_shares=[3, 2],
    )
    right = rrb.Vertical(
        rrb.Tabs(*[reference_frame_view(n) for n in names], name="reference frames"),
        rrb.Tabs(*[model_view(k) for k in frame_kinds], name="model"),
        rrb.Tabs(
            rrb.TextDocumentView(origin=paths.SUMMARY, name="run summary"),
            rrb.TextDocumentView(origin=paths.README, name="about this recording"),
            name="text",
        ),
        row_shares=[2, 2, 1.5],
    )
    return rrb.Blueprint(
        rrb.Horizontal(left, right, column_shares=[3, 2]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline=FRAME),
        auto_views=False,
    )
