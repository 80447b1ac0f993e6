"""The recording's text documents: what is where (``run/readme``), what each colour means
(``run/legend``), each session's note (``run/sessions/<s>``), the run (``run/summary``) and its
metrics as JSON (``run/metrics``).
"""

from __future__ import annotations

from collections.abc import Sequence

import rerun as rr

from tt_viz.io.outputs import metrics_json
from tt_viz.records import RunResult
from tt_viz.report import summary_markdown
from tt_viz.viz import paths
from tt_viz.viz.blueprint import SessionLayout
from tt_viz.viz.style import (
    CAMERA_COLOR,
    CARRIED_COLOR,
    CONTACT_COLOR,
    E1_COLOR,
    E2_COLOR,
    LAYOUT_COLOR,
    NORMAL_COLOR,
    OBSERVED_COLOR,
    PREDICTED_COLOR,
    TASK_FRAME_COLORS,
    TEST_COLOR,
    TIME_SCALE_PX,
    TOOL_SHAFT_COLOR,
    TOOL_TIP_COLOR,
    TRAIL_FRAMES,
    TRAIN_COLOR,
    color_name,
    region_color_name,
)
from tt_viz.viz.writer import Writer

__all__ = [
    "legend_markdown",
    "log_legend",
    "log_readme",
    "log_run",
    "log_session_note",
    "readme_markdown",
    "session_markdown",
]


def readme_markdown() -> str:
    """The static description of the recording: what is where, units, timelines."""
    return f"""# tt-viz recording

Tool–tissue interaction learned with a time-conditioned TP-GMM over the tool's SE(2) pose in a
PCA tissue reference frame. Every stage of the pipeline is logged here.

**Timelines**: `frame` is the frame number k; `t` is normalised time k / (T − 1) in
**per-mille** (0 … 1000), so sessions of different lengths line up on `t`.

**Coordinates**: image pixels, x to the right, y down. Angles are in degrees in the plots.

- `sessions/<s>/video`: the video (H.264) with overlays: tracked landmarks coloured by the
  tracker's confidence (red 0, yellow 0.5, green 1), hidden ones drawn hollow at their estimated
  positions (`landmarks/lost`), with {TRAIL_FRAMES}-frame trails; each region's Gaussian as its
  1σ and 2σ ellipses and mean, grey where too few of its points are visible and the last
  Gaussian is carried (its covariance growing); the PCA reference frame (e1 red, e2 green, each
  scaled by the spread of the region means along it); the tool pose, observed (yellow) and
  predicted by GMR (blue, with its 1σ / 2σ position ellipses and each task frame's own
  prediction); with `--horizon K`, the online prediction K frames ahead
  (`tool/predicted_online/h<K>`, from the tool poses seen up to K frames before, with its
  ellipses).
- `sessions/<s>/tissue_frame`: 3D transform hierarchy image → tissue reference frame (scaled as
  the model's, with `--scale`) → tool (observed `tool`, where it was seen; predicted
  `tool_predicted`): the poses under it are the model's own local samples.
- `sessions/<s>/camera_space` (sessions with depth and a camera only): the camera space in
  scene units (mm for EndoNeRF; x right, y down, z forward), the camera a `Pinhole` on
  `sessions/<s>/video` so the video is its image; the tissue surface as coloured points
  back-projected from the depth maps (every few frames, tool pixels left out), the landmarks
  lifted onto it, each region's 3D Gaussian (1σ ellipsoid), the 3D tissue frame (the plane
  through the region means), the tool's shaft and tip, and the predicted tip put on the
  surface (`predicted_contact`); `plots/<s>/contact`: the tip's signed distance from the
  surface, the contact threshold and the frames in contact.
- `model/<frame>`: the TP-GMM components (1σ ellipsoids) in each task frame over (x, y, t), with
  the training samples and the GMR mean. **t is scaled to {TIME_SCALE_PX:g} px** (t = 1 is drawn
  {TIME_SCALE_PX:g} px deep) so it is visible beside positions in pixels; the arrows are the
  components' mean tool directions.
- `plots/<s>`: x, y and angle over time: observed, and `gmr` (the GMR mean and ±2σ); per-frame
  position and angle errors, train and test frames as separate series; per region (a series
  each in `plots/<s>/regions/visible_points` and `reliable`) its visible landmarks and 1 where
  its Gaussian is valid, 0 where carried; `plots/<s>/frame`: its `conditioning`, how well the
  region means define PCA axes, 0 (isotropic: the frame carries its orientation with the
  regions' rotation) to 1 (collinear), with its `threshold` and the layout's residual.
- `run/summary`: sessions, settings and metrics; `run/metrics`: the same metrics as JSON.
"""


def legend_markdown(
    sessions: Sequence[SessionLayout] | None = None, tool_landmarks: bool | None = None
) -> str:
    """What each colour and mark of the views means, the colours named as in
    :mod:`~tt_viz.viz.style` (one legend for every view). With ``sessions`` (what the recording
    holds), only the items it has: the tool pose's where a session has one, GMR and the 3D
    views where one was predicted, the camera space where one has depth, the tool landmarks'
    trails where there are tool landmarks (``tool_landmarks``; None: where a pose was seen);
    ``sessions`` None: every item."""
    c = color_name
    tool = sessions is None or any(s.has_tool for s in sessions)
    predicted = sessions is None or any(s.has_prediction for s in sessions)
    depth = sessions is None or any(s.has_depth for s in sessions)
    marked = tool if tool_landmarks is None else tool_landmarks or tool
    tool_trails = f"{c(TOOL_TIP_COLOR)} tool tip, {c(TOOL_SHAFT_COLOR)} shaft, " if marked else ""
    frame = [
        "**Frame view**",
        "- dots: landmarks by tracker confidence, red 0, yellow 0.5, green 1; larger dots: "
        "followed on their own evidence (moving unlike their region, e.g. a tissue label on an "
        "instrument)",
        "- red rings: hidden (occluded) landmarks",
        f"- thin lines: {TRAIL_FRAMES}-frame trails, {tool_trails}region colour",
        f"- ellipses 1σ, 2σ and large dot: region Gaussians ({c(CARRIED_COLOR)}: carried)",
        f"- {c(E1_COLOR)} e1, {c(E2_COLOR)} e2: PCA reference frame; {c(LAYOUT_COLOR)} polygon: "
        "the regions' layout mapped onto the frame (its axes come from the layout)",
    ]
    if tool:
        frame.append(f"- {c(OBSERVED_COLOR)}: tool observed (arrow, tip, path)")
    if predicted:
        frame += [
            f"- {c(PREDICTED_COLOR)}: tool predicted by GMR, 1σ and 2σ ellipses",
            f"- small dots: {c(TASK_FRAME_COLORS['tissue'])} tissue, "
            f"{c(TASK_FRAME_COLORS['image'])} image frame's own prediction",
        ]
    parts = ["\n".join(frame)]
    plots = [f"{c(OBSERVED_COLOR)} observed"] if tool else []
    if predicted:
        plots.append(f"{c(PREDICTED_COLOR)} GMR ±2σ")
    if tool and predicted:
        plots[-1] += f"; errors {c(TRAIN_COLOR)} train, {c(TEST_COLOR)} test frames"
    if plots:
        parts.append(f"**Plots**: {', '.join(plots)}")
    if predicted:
        observed = f"{c(OBSERVED_COLOR)} observed, " if tool else ""
        parts.append(
            f"**3D**: tool {observed}{c(PREDICTED_COLOR)} predicted; model components in region "
            f"colours, {c(PREDICTED_COLOR)} GMR mean"
        )
    if depth:
        shaft = f"tool {c(TOOL_SHAFT_COLOR)} shaft, {c(OBSERVED_COLOR)} tip; " if marked else ""
        contact = f"{c(PREDICTED_COLOR)} predicted contact point; " if predicted else ""
        distance = (
            f" Distance plot: {c(OBSERVED_COLOR)} distance, {c(CARRIED_COLOR)} threshold, "
            f"{c(CONTACT_COLOR)} frames in contact"
            if tool
            else ""
        )
        parts.append(
            "**Camera space** (sessions with depth): surface points in the video's colours; "
            f"landmarks and ellipsoids in region colours; tissue frame {c(E1_COLOR)} e1, "
            f"{c(E2_COLOR)} e2, {c(NORMAL_COLOR)} normal; {shaft}{contact}{c(CAMERA_COLOR)} "
            f"camera.{distance}"
        )
    return "\n\n".join(parts) + "\n"


def session_markdown(layout: SessionLayout, n_frames: int | None = None) -> str:
    """The session's note: its split, its regions' colours, and what it does not have; short
    phrases, so that it fits its pane beside the frame view (which the blueprint sizes to it:
    :func:`~tt_viz.viz.blueprint.note_share`)."""
    frames = f"frames 0–{n_frames - 1}" if n_frames else "all frames"
    if layout.held_out:
        split = f": held out, {frames} all test frames"
    elif layout.test_range is not None:
        first, last = layout.test_range
        split = f": training, test frames {first}–{last}"
    elif layout.has_prediction:
        split = f": training, {frames}"
    else:
        split = ""
    lines = [f"**{layout.name}**{split}"]
    if layout.regions:
        named = ", ".join(f"{r} {region_color_name(i)}" for i, r in enumerate(layout.regions))
        lines.append(f"- regions: {named}")
    if layout.has_depth:
        lines.append("- depth: 3D camera space, tip-to-tissue distance plot")
    if not layout.has_tool:
        lines.append("- no tool seen: no pose plots, no errors")
    if not layout.has_prediction:
        lines.append("- no model applied: no GMR, 3D tissue frame or model views")
    return "\n".join(lines) + "\n"


def log_legend(
    out: Writer,
    sessions: Sequence[SessionLayout] | None = None,
    tool_landmarks: bool | None = None,
) -> str:
    """The legend (:func:`legend_markdown`, of what ``sessions`` have), static; returns it."""
    text = legend_markdown(sessions, tool_landmarks)
    out.static(paths.LEGEND, rr.TextDocument(text, media_type="text/markdown"))
    return text


def log_session_note(out: Writer, layout: SessionLayout, n_frames: int | None = None) -> str:
    """The session's note (:func:`session_markdown`), static; returns it."""
    text = session_markdown(layout, n_frames)
    out.static(paths.session_note(layout.name), rr.TextDocument(text, media_type="text/markdown"))
    return text


def log_readme(out: Writer) -> None:
    """The static description of the recording (:func:`readme_markdown`)."""
    out.static(paths.README, rr.TextDocument(readme_markdown(), media_type="text/markdown"))


def log_run(out: Writer, result: RunResult) -> None:
    """The run summary (markdown) and the metrics (JSON)."""
    out.static(paths.SUMMARY, rr.TextDocument(summary_markdown(result), media_type="text/markdown"))
    out.static(
        paths.METRICS,
        rr.TextDocument(metrics_json(result.metrics), media_type="application/json"),
    )
