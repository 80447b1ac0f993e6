"""The viewer layout stored in every recording (built in one function, as rerun's examples do).

One tab per session, so every view shows the same session: choosing a tab moves the frame view,
the plots and the 3D views together. The session the viewer opens on comes first and is the
active tab: the first held-out session (else the first with test frames, else the first); its
tab is named ``<s> (held out)`` (or ``<s> (test from frame k)``).

Each tab: the frame view (video with every 2D overlay) beside the session's note and the
legend, above the time series (x, y, angle with their GMR bands; position errors in px and
angle errors in degrees apart; the regions' visible points and reliability with the reference
frame's conditioning, and for a session with depth the tool's distance from the tissue); on
the right, for a session with depth, its 3D camera space (the camera with the video as its image,
the surface, landmarks, regions, 3D tissue frame and tool), then the 3D reference frame, the
model per task frame and the run summary. Only views with data are laid out: a session without
a tool has no pose plots or errors, a recording without a model no model or 3D views (its note
says so), a session without depth no camera space. The time panel opens paused on the
``frame`` timeline at its first frame, the test frames selected.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import rerun.blueprint as rrb

from tt_viz.viz import paths
from tt_viz.viz.columns import FRAME, TIME
from tt_viz.viz.style import TRAIL_FRAMES

__all__ = [
    "LEGEND_SHARE",
    "NOTE_CHARS",
    "Bounds",
    "Eye",
    "SessionLayout",
    "camera_space_view",
    "eye_for",
    "frame_view",
    "make_blueprint",
    "model_view",
    "note_lines",
    "note_share",
    "opening_order",
    "reference_frame_view",
    "series_views",
    "session_tab",
    "text_view",
    "time_panel",
]


Bounds = tuple[tuple[float, float, float], tuple[float, float, float]]
"""(lowest corner, highest corner) of a 3D view's content, in view coordinates."""
Eye = tuple[tuple[float, float, float], tuple[float, float, float]]
"""(eye position, look target) of a 3D view, in view coordinates."""


@dataclass(frozen=True)
class SessionLayout:
    """What one session's tab shows, read from what was logged.

    Attributes
    ----------
    name : the session.
    held_out : a cross-session test session (every frame a test frame).
    test_range : (first, last) test frame, or None when the session has none (or it is unknown).
    has_tool : the tool pose was seen in some frame (observed pose, x / y / angle, errors).
    has_prediction : the model predicted the session (GMR bands, the 3D tissue frame).
    regions : the session's region names, in colour order (for its note).
    space_eye : for a session with depth, where its camera-space view looks from and at
        ((eye position, look target), scene units), or None: no camera-space view, no
        distance plot.
    n_frames : the session's frame count (its trails' time range on ``t``), or None.
    """

    name: str
    held_out: bool = False
    test_range: tuple[int, int] | None = None
    has_tool: bool = True
    has_prediction: bool = True
    regions: tuple[str, ...] = ()
    space_eye: Eye | None = None
    n_frames: int | None = None

    @property
    def has_depth(self) -> bool:
        """The session was lifted to 3D camera space (it has depth and a camera)."""
        return self.space_eye is not None

    @property
    def title(self) -> str:
        """The tab's title: the name, marked ``(held out)`` or ``(test from frame k)``."""
        if self.held_out:
            return f"{self.name} (held out)"
        if self.test_range is not None:
            return f"{self.name} (test from frame {self.test_range[0]})"
        return self.name


def opening_order(sessions: Sequence[SessionLayout]) -> list[SessionLayout]:
    """The sessions in tab order: the one to open on first, the others as given."""
    ranked = [s for s in sessions if s.held_out] or [s for s in sessions if s.test_range]
    first = ranked[0] if ranked else sessions[0]
    return [first, *[s for s in sessions if s is not first]]


def trail_time_ranges(n_frames: int | None = None) -> rrb.VisibleTimeRanges:
    """The landmarks' trails as the frame view shows them: the steps of the last
    :data:`~tt_viz.viz.style.TRAIL_FRAMES` frames up to the time cursor on ``frame`` (each row
    of the trails entity is one step, :func:`~tt_viz.viz.log_tissue.log_tracks`), and on ``t``
    as many per-mille as those frames span in a session of ``n_frames`` (when known)."""
    ranges = [
        rrb.VisibleTimeRange(
            FRAME,
            start=rrb.TimeRangeBoundary.cursor_relative(seq=-(TRAIL_FRAMES - 1)),
            end=rrb.TimeRangeBoundary.cursor_relative(seq=0),
        )
    ]
    if n_frames is not None and n_frames > 1:
        span = round(1000.0 * (TRAIL_FRAMES - 1) / (n_frames - 1))
        ranges.append(
            rrb.VisibleTimeRange(
                TIME,
                start=rrb.TimeRangeBoundary.cursor_relative(seq=-span),
                end=rrb.TimeRangeBoundary.cursor_relative(seq=0),
            )
        )
    return rrb.VisibleTimeRanges(ranges)


def frame_view(
    name: str, n_frames: int | None = None, *, root: str = "", title: str | None = None
) -> rrb.Spatial2DView:
    """The video with its overlays (landmarks and their trails, regions, reference frame, tool
    poses); ``root`` the subtree the session is under (a merged recording's side), ``title``
    the view's name."""
    trails = f"/{root}/{paths.trails(name)}" if root else f"/{paths.trails(name)}"
    return rrb.Spatial2DView(
        origin=f"{root}/{paths.video(name)}" if root else paths.video(name),
        name=title or f"{name}: frame",
        overrides={trails: trail_time_ranges(n_frames)},
    )


def reference_frame_view(name: str) -> rrb.Spatial3DView:
    """3D: image plane -> tissue reference frame -> tool (observed and predicted)."""
    return rrb.Spatial3DView(
        origin=paths.session(name),
        contents=["+ $origin/tissue_frame/**", "+ $origin/region_means/**"],
        name=f"{name}: reference frame (3D)",
    )


def camera_space_view(name: str, eye: Eye) -> rrb.Spatial3DView:
    """3D camera space of a session with depth: the camera (its frustum with the video as its
    image), the tissue surface, the lifted landmarks and regions, the 3D tissue frame, the
    tool and the predicted contact; an orbiting eye at ``eye`` (position, look target)."""
    return rrb.Spatial3DView(
        origin=paths.session(name),
        contents=["+ $origin/video", f"+ $origin/{paths.CAMERA_SPACE}/**"],
        name=f"{name}: camera space (3D, depth)",
        eye_controls=rrb.archetypes.EyeControls3D(
            kind=rrb.components.Eye3DKind.Orbital,
            position=list(eye[0]),
            look_target=list(eye[1]),
            eye_up=[0.0, -1.0, 0.0],
        ),
    )


def eye_for(bounds: Bounds) -> rrb.archetypes.EyeControls3D:
    """An orbiting eye that frames ``bounds`` whole, from the +x side, above and in front
    (y is down), so the depth axis (time in the model views) runs left to right on screen."""
    lo, hi = np.asarray(bounds[0], dtype=float), np.asarray(bounds[1], dtype=float)
    centre = (lo + hi) / 2.0
    size = float(np.linalg.norm(hi - lo)) or 1.0
    direction = np.array([0.75, -0.35, -0.55])
    position = centre + 0.75 * size * direction / np.linalg.norm(direction)
    return rrb.archetypes.EyeControls3D(
        kind=rrb.components.Eye3DKind.Orbital,
        position=position.tolist(),
        look_target=centre.tolist(),
        eye_up=[0.0, -1.0, 0.0],
    )


def model_view(task_frame: str, bounds: Bounds | None = None) -> rrb.Spatial3DView:
    """3D: the TP-GMM in one task frame over (x, y, t scaled to pixels), framed on
    ``bounds`` (its data) when given."""
    return rrb.Spatial3DView(
        origin=paths.model(task_frame),
        name=f"model: {task_frame} frame",
        eye_controls=eye_for(bounds) if bounds is not None else None,
    )


def text_view(origin: str, name: str) -> rrb.TextDocumentView:
    return rrb.TextDocumentView(origin=origin, name=name)


NOTE_CHARS = 40
"""Characters in a line of the session's note in its pane at the reference viewport (1600 x
1000, the browser tests'), a list item's bullet and indent included."""
NOTE_ROW_PX, NOTE_FRAME_PX, COLUMN_PX = 15.5, 50.0, 538.0
"""At the reference viewport: a line of the note, the note pane's title bar and padding, and
the column of the note and the legend beside the frame view (CSS pixels)."""
LEGEND_SHARE = 2.4
"""The legend's share of that column; the note's is :func:`note_share`."""


def note_lines(text: str, chars: int = NOTE_CHARS) -> int:
    """The lines a markdown note takes, wrapped at ``chars`` (less a list item's indent; bold
    text counted a tenth wider), with the blank line under its first paragraph."""
    rows = 0
    for i, line in enumerate(text.strip().splitlines()):
        item = line.startswith("- ")
        parts = line.removeprefix("- ").split("**")  # bold between the odd parts
        length = len("".join(parts)) + len("".join(parts[1::2])) // 10
        rows += max(1, -(-length // (chars - 3 if item else chars))) + (1 if i == 0 else 0)
    return rows


def note_share(note: str | None) -> float:
    """The share of the session's note pane beside the legend's :data:`LEGEND_SHARE`, so that
    the note's lines (:func:`note_lines`, and half a line to spare) fit at the reference
    viewport; the legend keeps two fifths of the column at least (no note: a share of 1)."""
    if not note:
        return 1.0
    px = min(NOTE_FRAME_PX + NOTE_ROW_PX * (note_lines(note) + 0.5), 0.6 * COLUMN_PX)
    return max(1.0, LEGEND_SHARE * px / (COLUMN_PX - px))


def series_views(session: SessionLayout) -> rrb.Grid:
    """The session's time series that have data: x, y, angle (observed, GMR mean ±2σ), the
    position (px) and angle (°) errors, and each region's visible points and reliability with
    the reference frame's conditioning."""
    name = session.name
    units = {"x": "x (px)", "y": "y (px)", "angle": "angle (°)"}
    views: list[rrb.TimeSeriesView] = []
    if session.has_tool or session.has_prediction:
        shown = (
            ("observed (yellow)", session.has_tool),
            ("GMR ±2σ (blue)", session.has_prediction),
        )
        what = " vs ".join(label for label, present in shown if present)
        views += [
            rrb.TimeSeriesView(
                origin=paths.quantity_plots(name, q),
                name=f"{units[q]}: {what}",
                plot_legend=rrb.PlotLegend(visible=False),
            )
            for q in paths.QUANTITIES
        ]
    if session.has_tool and session.has_prediction:
        views += [
            rrb.TimeSeriesView(
                origin=f"{paths.error_plots(name)}/{kind}",
                name=f"{label} error: train (green) / test (orange-red)",
                plot_legend=rrb.PlotLegend(visible=False),
            )
            for kind, label in (("position_px", "position (px)"), ("angle_deg", "angle (°)"))
        ]
    if session.has_depth:
        views.append(
            rrb.TimeSeriesView(
                origin=paths.contact_plots(name),
                name="tip to tissue distance; contact threshold; contact frames (red)",
                plot_legend=rrb.PlotLegend(visible=False),
            )
        )
    views.append(
        rrb.TimeSeriesView(
            origin=paths.region_plots(name),
            contents=["+ $origin/**", f"+ /{paths.frame_plots(name)}/**"],
            name=(
                "visible points per region; reliable 1 / carried 0; "
                "frame conditioning (0 isotropic, 1 collinear), its threshold; layout residual (px)"
            ),
            plot_legend=rrb.PlotLegend(rrb.Corner2D.LeftTop),
        )
    )
    return rrb.Grid(*views, grid_columns=2 if len(views) > 1 else 1, name=f"{name}: plots")


def session_tab(
    session: SessionLayout,
    task_frames: Sequence[str],
    model_bounds: Mapping[str, Bounds],
    summary: bool = True,
    note: str | None = None,
) -> rrb.Horizontal:
    """Everything about one session, in one container (one tab); the pane of its note sized
    to ``note`` (its text, :func:`note_share`)."""
    name = session.name
    top = rrb.Horizontal(
        frame_view(name, session.n_frames),
        rrb.Vertical(
            text_view(paths.session_note(name), f"{name}: about this session"),
            text_view(paths.LEGEND, "legend"),
            row_shares=[note_share(note), LEGEND_SHARE],
        ),
        column_shares=[3, 1.3],
    )
    left = rrb.Vertical(top, series_views(session), row_shares=[3, 2])
    right: list[rrb.Container | rrb.View] = []
    shares: list[float] = []
    if session.space_eye is not None:
        right.append(camera_space_view(name, session.space_eye))
        shares.append(3)
    if session.has_prediction:
        right.append(reference_frame_view(name))
        shares.append(2)
    if task_frames:
        models = [model_view(k, model_bounds.get(k)) for k in task_frames]
        right.append(rrb.Tabs(*models, name="model"))
        shares.append(3)
    texts = [text_view(paths.SUMMARY, "run summary")] if summary else []
    texts.append(text_view(paths.README, "about this recording"))
    right.append(rrb.Tabs(*texts, name="text"))
    shares.append(2)
    return rrb.Horizontal(
        left,
        rrb.Vertical(*right, row_shares=shares),
        column_shares=[3, 2],
        name=session.title,
    )


def time_panel(shown: SessionLayout) -> rrb.TimePanel:
    """The time panel on ``frame``, paused, the shown session's test frames selected.

    rerun 0.41's blueprint cannot set the time cursor: a paused viewer starts at the
    timeline's end while it "follows" the data, and at its first frame when a loop mode is
    set. So the loop mode is set (the test frames, or all frames without a test split):
    the viewer opens paused on frame 0, the first test frame of a held-out session.
    """
    selection = None
    if shown.test_range is not None:
        first, last = shown.test_range
        selection = rrb.components.AbsoluteTimeRange(min=int(first), max=int(last))
    return rrb.TimePanel(
        state="collapsed",
        timeline=FRAME,
        play_state="paused",
        loop_mode="selection" if selection is not None else "all",
        time_selection=selection,
    )


def make_blueprint(
    sessions: Sequence[str | SessionLayout],
    *,
    task_frames: Sequence[str] = ("tissue", "image"),
    model_bounds: Mapping[str, Bounds] | None = None,
    summary: bool = True,
    notes: Mapping[str, str] | None = None,
) -> rrb.Blueprint:
    """The layout for a recording of ``sessions`` (names, or what each has) with a model over
    ``task_frames`` (none: no model views), its views framed on ``model_bounds`` per task frame;
    ``summary`` False leaves the run summary out (a recording of no finished run); ``notes``:
    each session's note, which its pane is sized to."""
    layouts = [s if isinstance(s, SessionLayout) else SessionLayout(s) for s in sessions]
    if not layouts:
        raise ValueError("make_blueprint needs at least one session name")
    ordered = opening_order(layouts)
    bounds = dict(model_bounds or {})
    notes = dict(notes or {})
    tabs = [session_tab(s, tuple(task_frames), bounds, summary, notes.get(s.name)) for s in ordered]
    return rrb.Blueprint(
        rrb.Tabs(*tabs, active_tab=0, name="sessions"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        time_panel(ordered[0]),
        auto_views=False,
    )
