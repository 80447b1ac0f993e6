"""The end of a tissue-only recording (``tt-viz track``): the 3D tissue frame, the summary
documents and a layout with only what such a run has (no tool, no model).

A finished tissue-only recording holds ``run/tissue`` (the tissue summary as JSON) and
``run/summary`` (markdown), and no ``run/metrics`` or ``model/`` entities.
"""

from __future__ import annotations

import rerun as rr
import rerun.blueprint as rrb

from tt_viz.tissue.frames import TissueFrames
from tt_viz.tissue.regions import RegionGaussians, Regions
from tt_viz.viz import log_tissue, paths
from tt_viz.viz.blueprint import frame_view
from tt_viz.viz.columns import FRAME
from tt_viz.viz.observer import RecordingObserver

__all__ = [
    "log_tissue_run",
    "tissue_blueprint",
]


def tissue_blueprint(name: str, n_frames: int | None = None) -> rrb.Blueprint:
    """The frame view with its overlays and the regions' plots (left); the 3D tissue frame and
    the summary (right); ``n_frames`` the session's frame count (its trails on ``t``)."""
    left = rrb.Vertical(
        frame_view(name, n_frames),
        rrb.TimeSeriesView(
            origin=paths.region_plots(name),
            contents=["+ $origin/**", f"+ /{paths.frame_plots(name)}/**"],
            name=(
                f"{name}: visible points per region; reliable 1 / carried 0; "
                "frame conditioning (0 isotropic, 1 collinear) and its threshold"
            ),
            plot_legend=rrb.PlotLegend(rrb.Corner2D.LeftTop),
        ),
        row_shares=[3, 2],
    )
    right = rrb.Vertical(
        rrb.Spatial3DView(
            origin=paths.session(name),
            contents=["+ $origin/tissue_frame/**", "+ $origin/region_means/**"],
            name=f"{name}: reference frame (3D)",
        ),
        rrb.Tabs(
            rrb.TextDocumentView(origin=paths.SUMMARY, name="tissue summary"),
            rrb.TextDocumentView(origin=paths.README, name="about this recording"),
            name="text",
        ),
        row_shares=[3, 2],
    )
    return rrb.Blueprint(
        rrb.Horizontal(left, right, column_shares=[3, 2]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline=FRAME),
        auto_views=False,
    )


def log_tissue_run(
    observer: RecordingObserver,
    name: str,
    regions: Regions,
    gaussians: RegionGaussians,
    frames: TissueFrames,
    summary_json: str,
    summary_markdown: str,
) -> None:
    """After the observer's ``tissue_ready``: the unscaled 3D tissue frame with the region
    means, ``run/summary`` and ``run/tissue``, the tissue-only layout; waits for the video."""
    out = observer.out
    log_tissue.log_tissue_frame_3d(out, name, regions, gaussians, frames)
    out.static(paths.SUMMARY, rr.TextDocument(summary_markdown, media_type="text/markdown"))
    out.static(paths.TISSUE, rr.TextDocument(summary_json, media_type="application/json"))
    observer.wait_for_video()
    blueprint = tissue_blueprint(name, gaussians.means.shape[0])
    observer.rec.send_blueprint(blueprint, make_active=True, make_default=True)
    observer.rec.flush()
