"""The cross-session stage: one layout of the regions for sessions whose regions correspond,
and each demonstration's tissue frames aligned to it.

The tissue frame's axes come from a layout of the regions (:mod:`tt_viz.layout`). A session's own
layout (the Procrustes mean of its frames) makes the frame independent of any one frame, but two
sessions' own layouts can differ (their tissue deforms differently), and then so does the tissue
direction their frames' first axes point along. Where the regions are the expert's, with the same
names in every session, region j is the same tissue everywhere: one layout fitted over every
training frame of every training session, and every session's frames aligned to it, give one
tissue direction across sessions (a held-out session's frames too, each frame on its own, so
causally).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

from tt_viz.interaction import Demonstration
from tt_viz.layout import RegionLayout, fit_layout
from tt_viz.tissue import Regions, tissue_frames

__all__ = ["anchor_demonstration", "corresponding_names", "shared_layout"]


def corresponding_names(regions: Sequence[Regions]) -> tuple[str, ...] | None:
    """The region names when every session's regions are the expert's, with the same names
    (so region j is the same tissue in each), else None."""
    if not regions:
        return None
    names = {tuple(r.names) for r in regions}
    if len(names) != 1 or not all(bool(r.expert.all()) for r in regions):
        return None
    return next(iter(names))


def shared_layout(
    training: Sequence[Demonstration], names: tuple[str, ...] | None
) -> RegionLayout | None:
    """The layout of the training demonstrations' regions, fitted over all their frames
    (:func:`tt_viz.layout.fit_layout`), when their regions correspond (``names``, from
    :func:`corresponding_names`) and number two or more; else None (each session keeps its own).
    """
    if names is None or len(names) < 2 or not training:
        return None
    if any(d.region_means is None for d in training):
        return None
    return fit_layout(
        [d.region_means for d in training], [d.region_valid for d in training], names=names
    )


def anchor_demonstration(d: Demonstration, layout: RegionLayout | None) -> Demonstration:
    """The demonstration with its tissue frames aligned to ``layout`` (from its region means
    and where they were measured; the frames' origins and spreads are unchanged); unchanged
    when ``layout`` is None. The regions must be the layout's, in its order."""
    if layout is None:
        return d
    if d.region_means is None:
        raise ValueError(f"demonstration {d.name!r}: aligning to a layout needs region_means")
    f = tissue_frames(d.region_means, weights=d.region_valid, layout=layout)
    return replace(d, tissue_frames=f)
