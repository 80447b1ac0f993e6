"""The rerun observer: each pipeline stage's result written to a recording as it is computed.

:class:`RecordingObserver` implements :class:`tt_viz.pipeline.Observer`. It only reads the
stage results (logging changes no number) and writes them to its own ``rr.RecordingStream``
(never the global one), so several recordings can be made in one process. Static context
(descriptions, annotation contexts, styles) goes first with ``static=True``; per-frame data goes
in with one ``send_columns`` per entity on two timelines, ``frame`` (k) and ``t`` (normalised
time in per-mille). The entity tree is described in :mod:`tt_viz.viz.paths`.
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import uuid
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
from numpy.typing import NDArray

from tt_viz.frames import ReferenceFrames, RegionGaussians, Regions, frame_ranges
from tt_viz.interaction import Demonstration, ToolTissueModel
from tt_viz.io.tracks import Tracks
from tt_viz.model import gmr
from tt_viz.pipeline import RunResult, SessionInput, SessionResult
from tt_viz.selection import SelectionResult
from tt_viz.viz import paths, shapes
from tt_viz.viz.blueprint import make_blueprint
from tt_viz.viz.columns import Columns, log_rows, send, t_permille, time_indexes
from tt_viz.viz.binary import rerun_binary
from tt_viz.viz.replay import ViewerError, has_display
from tt_viz.viz.video import EncodingError, encode_h264, jpeg_frames

log = logging.getLogger(__name__)
Array = NDArray[np.float64]

APPLICATION_ID = "tt-viz"
TIME_SCALE_PX = 400.0
"""Pixels per unit of normalised time in the model views: t in [0, 1] is drawn over 400 px."""
TRAIL_FRAMES = 8
"""Frames in a landmark's trail."""
TOOL_ARROW_PX = 60.0
"""Length of the drawn tool arrows (pixels); the arrow ends at the tip."""
JPEG_QUALITY = 75
JPEG_BATCH = 32
"""JPEG fallback frames sent per ``send_columns`` call (bounds the memory held)."""

# Class ids of the annotation context logged at each session's root.
CLASS_TOOL_TIP = 1
CLASS_TOOL_SHAFT = 2
CLASS_REGION = 10
"""Region r has class ``CLASS_REGION + r``."""
HIDDEN = 1000
"""Added to a landmark's class where it is not visible (drawn dimmed)."""
LANDMARK_RADIUS = 4.0
"""Radius of a drawn landmark, pixels; a hidden one is a hollow circle of this radius."""
CARRIED_COLOR = (150, 150, 150)
"""A region's ellipses and mean where its Gaussian is carried (unreliable)."""

REGION_COLORS = (
    (46, 204, 113),
    (155, 89, 255),
    (52, 172, 255),
    (255, 105, 200),
    (190, 255, 60),
    (0, 210, 180),
    (235, 235, 235),
    (255, 150, 40),
)
TOOL_TIP_COLOR = (255, 210, 0)
TOOL_SHAFT_COLOR = (0, 230, 255)
OBSERVED_COLOR = (255, 210, 0)
PREDICTED_COLOR = (40, 120, 255)
ONLINE_COLORS = ((0, 200, 200), (200, 0, 200), (255, 120, 0), (120, 220, 80))
"""Online predictions, by horizon rank (cycled)."""
FRAME_KIND_COLORS = {"tissue": (255, 0, 255), "image": (200, 200, 200)}
E1_COLOR, E2_COLOR = (255, 60, 60), (60, 255, 60)
ERROR_COLORS = {
    ("position_px", "train"): (40, 200, 90),
    ("position_px", "test"): (255, 80, 40),
    ("angle_deg", "train"): (150, 110, 255),
    ("angle_deg", "test"): (255, 200, 50),
}
SESSION_COLORS = (
    (255, 99, 71),
    (65, 105, 225),
    (50, 205, 50),
    (238, 130, 238),
    (255, 165, 0),
    (0, 206, 209),
    (218, 165, 32),
    (199, 21, 133),
)
SIGMAS = (1.0, 2.0)


def region_color(r: int) -> tuple[int, int, int]:
    return REGION_COLORS[r % len(REGION_COLORS)]


def landmark_classes(
    roles: Sequence[str], regions: Regions | None, n_landmarks: int
) -> NDArray[np.uint16]:
    """Class id of each landmark, shape (N,): tool tip, tool shaft, or its tissue region."""
    cls = np.zeros(n_landmarks, dtype=np.uint16)
    for i, role in enumerate(roles):
        if role == "tool_tip":
            cls[i] = CLASS_TOOL_TIP
        elif role == "tool_shaft":
            cls[i] = CLASS_TOOL_SHAFT
    if regions is not None:
        cls[regions.landmark_index] = CLASS_REGION + regions.labels
    return cls


def annotation_context(regions: Regions) -> rr.AnnotationContext:
    """Class names and colours: tool parts and regions, each also dimmed as ``(hidden)``."""
    classes = [
        (CLASS_TOOL_TIP, "tool tip", TOOL_TIP_COLOR),
        (CLASS_TOOL_SHAFT, "tool shaft", TOOL_SHAFT_COLOR),
    ]
    classes += [(CLASS_REGION + r, name, region_color(r)) for r, name in enumerate(regions.names)]
    descriptions = []
    for cid, label, color in classes:
        descriptions.append(rr.AnnotationInfo(id=cid, label=label, color=(*color, 255)))
        descriptions.append(
            rr.AnnotationInfo(id=cid + HIDDEN, label=f"{label} (hidden)", color=(*color, 70))
        )
    return rr.AnnotationContext(descriptions)


def _json_safe(obj: Any) -> Any:
    """Metrics as plain JSON: numpy scalars to Python, NaN / infinity to None."""
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def metrics_json(metrics: dict[str, object]) -> str:
    """The run's metrics as the JSON text stored at ``run/metrics``."""
    return json.dumps(_json_safe(metrics), indent=2, sort_keys=True, allow_nan=False)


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
- `model/<frame>`: the TP-GMM components (1σ ellipsoids) in each task frame over (x, y, t), with
  the training samples and the GMR mean. **t is scaled to {TIME_SCALE_PX:g} px** (t = 1 is drawn
  {TIME_SCALE_PX:g} px deep) so it is visible beside positions in pixels; the arrows are the
  components' mean tool directions.
- `plots/<s>`: x, y and angle over time: observed, GMR mean and ±2σ; per-frame position and angle
  errors, train and test frames as separate series; per region (`plots/<s>/regions/<r>`) its
  visible landmarks and `reliable` (1 where its Gaussian is valid, 0 where carried);
  `plots/<s>/frame/conditioning`: how well the region means define PCA axes, 0 (isotropic: the
  frame carries its orientation with the regions' rotation) to 1 (collinear), with its
  `threshold`.
- `run/summary`: sessions, settings and metrics; `run/metrics`: the same metrics as JSON.
"""


@dataclass
class _Session:
    """What the observer keeps about a session between stages."""

    name: str
    roles: tuple[str, ...] = ()
    tracks: Tracks | None = None


class RecordingObserver:
    """Writes every stage's result to a rerun recording (implements the pipeline's Observer).

    Parameters
    ----------
    rec : the recording stream to write to, with its sinks already set (see
        :func:`open_recording`).
    blueprint_sent : True when the blueprint already went out with the sinks; otherwise it is
        sent when the run finishes (once the sessions and task frames are known).
    columnar : False logs per-frame data with one ``rr.log`` per frame instead of
        ``send_columns`` (same content; only for benchmarks).
    video : ``"h264"`` (JPEG on failure), ``"jpeg"``, or ``"none"`` to log no frames.
    """

    def __init__(
        self,
        rec: rr.RecordingStream,
        *,
        blueprint_sent: bool = False,
        columnar: bool = True,
        video: str = "h264",
    ) -> None:
        if video not in ("h264", "jpeg", "none"):
            raise ValueError(f"video must be 'h264', 'jpeg' or 'none', got {video!r}")
        self.rec = rec
        self.columnar = columnar
        self.video = video
        self._blueprint_sent = blueprint_sent
        self._sessions: dict[str, _Session] = {}
        self._closed = False
        self._frame_kinds: tuple[str, ...] = ()
        self._blueprint_kinds: tuple[str, ...] | None = None
        self.video_bytes: dict[str, int] = {}
        """Encoded video size per session (bytes), for reports and benchmarks."""
        # Videos are decoded and encoded on a worker thread while the pipeline tracks and
        # models (PyAV and OpenCV release the GIL): the two stages overlap on two cores.
        self._video_pool: ThreadPoolExecutor | None = None
        self._video_jobs: list[Future[None]] = []
        self._log_readme()

    # -- plumbing ---------------------------------------------------------------------------

    @property
    def recording_id(self) -> str:
        return str(self.rec.get_recording_id())

    def _send(self, cols: Columns) -> None:
        if self.columnar:
            send(self.rec, cols)
        else:
            log_rows(self.rec, cols)

    def _static(self, entity: str, *archetypes: Any) -> None:
        for a in archetypes:
            self.rec.log(entity, a, static=True)

    def _state(self, name: str) -> _Session:
        if name not in self._sessions:
            self._sessions[name] = _Session(name=name)
        return self._sessions[name]

    def wait_for_video(self) -> None:
        """Block until every session's video is logged; re-raise the first encoding error."""
        jobs, self._video_jobs = self._video_jobs, []
        errors = [err for err in (job.exception() for job in jobs) if err is not None]
        if errors:
            raise errors[0]

    def close(self) -> None:
        """Wait for the videos, flush everything to the sinks and disconnect (safe twice)."""
        if self._closed:
            return
        self._closed = True
        try:
            try:
                self.wait_for_video()
            except Exception as err:  # already reported by run_finished on the normal path
                log.warning("rerun: a video could not be logged: %s", err)
            if self._video_pool is not None:
                self._video_pool.shutdown(wait=True, cancel_futures=True)
            self.rec.flush()
        except RuntimeError as err:  # e.g. a gRPC sink whose viewer went away; files are kept
            log.warning("rerun: not every sink could be flushed: %s", err)
        finally:
            self.rec.disconnect()

    def __enter__(self) -> RecordingObserver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- Observer protocol ------------------------------------------------------------------

    def session_started(self, session: SessionInput) -> None:
        """Static context of the session's spaces, then its video frames."""
        st = self._state(session.name)
        st.roles = tuple(session.annotation.roles.tolist())
        self._static(paths.session(session.name), rr.ViewCoordinates.RDF)
        if session.iter_frames is not None and self.video != "none":
            if self._video_pool is None:
                self._video_pool = ThreadPoolExecutor(1, thread_name_prefix="tt-viz-video")
            self._video_jobs.append(self._video_pool.submit(self._log_video, session))

    def tracks_ready(self, session: SessionInput, tracks: Tracks) -> None:
        """Keep the tracks: they are drawn with their regions when the tissue stage is done."""
        self._state(session.name).tracks = tracks

    def tissue_ready(
        self,
        session: SessionInput,
        regions: Regions,
        gaussians: RegionGaussians,
        frames: ReferenceFrames,
        tissue_scale: Array | None = None,
    ) -> None:
        """Landmarks (with their regions), region Gaussians, the PCA frame, 2D and 3D (the 3D
        tissue frame scaled by ``tissue_scale`` (T,), the model's, when given)."""
        st = self._state(session.name)
        name = session.name
        self._static(paths.session(name), annotation_context(regions))
        if st.tracks is not None:
            self._log_landmarks(name, st.tracks, landmark_classes(st.roles, regions, len(st.roles)))
        self._log_region_gaussians(name, regions, gaussians)
        self._log_reference_frame(name, frames)
        self._log_frame_conditioning(name, frames)
        self._log_tissue_frame_3d(name, regions, gaussians, frames, tissue_scale)

    def tool_ready(
        self,
        session: SessionInput,
        demonstration: Demonstration,
        relative_xy: Array,
        relative_angle: Array,
    ) -> None:
        """The observed tool pose where it was seen: 2D arrow and tip, 3D pose in the model's
        tissue frame, time series (nothing is drawn in the frames where it was not seen)."""
        name = session.name
        d = demonstration
        seen = d.tool_visible
        T = len(d)
        if not seen.any():
            return
        self._log_tool_pose(
            name, "observed", d.frame[seen], T, d.tool_xy[seen], d.tool_angle[seen], seen
        )
        self._log_tool_3d(
            name, "observed", d.frame[seen], T, relative_xy[seen], relative_angle[seen]
        )
        self._log_observed_series(name, d)

    def model_fitted(self, model: ToolTissueModel, training: Sequence[Demonstration]) -> None:
        """The TP-GMM in each task frame, with its training data and GMR mean (static)."""
        self._log_model(model, training)

    def prediction_ready(self, result: SessionResult) -> None:
        """The predicted pose (2D, covariance, per task frame, 3D), GMR bands and errors."""
        name = result.name
        d, p = result.demonstration, result.prediction
        T = len(d)
        self._log_tool_pose(name, "predicted", d.frame, T, p.xy, p.angle)
        self._log_predicted_covariance(name, d.frame, T, p.xy, p.xy_covariance)
        self._log_frame_predictions(name, d.frame, T, p.frame_xy)
        self._log_tool_3d(
            name,
            "predicted",
            d.frame,
            T,
            result.predicted_relative_xy,
            result.predicted_relative_angle,
        )
        self._log_gmr_series(name, result)
        self._log_errors(name, result)
        self._log_online(name, result)

    def run_finished(self, result: RunResult) -> None:
        """Summary and metrics documents; the blueprint if it did not go out with the sinks."""
        self.wait_for_video()
        self._log_summary(result)
        self._static(
            paths.METRICS,
            rr.TextDocument(metrics_json(result.metrics), media_type="application/json"),
        )
        if result.selection is not None:
            self._log_selection(result.selection)
        kinds = tuple(result.model.frame_kinds_)
        stale = self._blueprint_kinds is not None and kinds != self._blueprint_kinds
        if not self._blueprint_sent or stale:  # selection may have chosen other task frames
            names = [s.name for s in result.sessions]
            self.rec.send_blueprint(
                make_blueprint(names, frame_kinds=result.model.frame_kinds_),
                make_active=True,
                make_default=True,
            )
            self._blueprint_sent = True
        self.rec.flush()

    def _log_selection(self, selection: SelectionResult) -> None:
        """Held-out log-likelihood and BIC over the components, one series per regularisation
        level (the chosen frames) and per frame set compared (on the ``n_components`` timeline)."""
        groups: dict[str, list[tuple[int, float, float | None]]] = {}
        for sc in selection.scores:
            c = sc.candidate
            key = f"reg_{c.reg_covar:.0e}" if sc.stage == 2 else f"frames/{c.frames_label}"
            groups.setdefault(key, []).append((c.n_components, sc.heldout_ll, sc.bic))
        for j, (key, rows) in enumerate(groups.items()):
            rows.sort()
            K = np.array([r[0] for r in rows], dtype=np.int64)
            for score, col in (("heldout_ll", 1), ("bic", 2)):
                v = np.array([np.nan if r[col] is None else r[col] for r in rows], dtype=float)
                v[~np.isfinite(v)] = np.nan
                entity = paths.selection_plot(score, key)
                self._static(
                    entity,
                    rr.SeriesLines(colors=[region_color(j)], names=[key], widths=[1.5]),
                )
                self.rec.send_columns(
                    entity,
                    indexes=[rr.TimeColumn("n_components", sequence=K)],
                    columns=rr.Scalars.columns(scalars=v),
                )

    # -- static text ------------------------------------------------------------------------

    def _log_readme(self) -> None:
        self._static(paths.README, rr.TextDocument(readme_markdown(), media_type="text/markdown"))

    def _log_summary(self, result: RunResult) -> None:
        self._static(
            paths.SUMMARY, rr.TextDocument(summary_markdown(result), media_type="text/markdown")
        )

    # -- video ------------------------------------------------------------------------------

    def _log_video(self, session: SessionInput) -> None:
        """H.264 asset + one frame reference per frame; JPEG frames if encoding fails."""
        entity = paths.video(session.name)
        assert session.iter_frames is not None
        if self.video == "h264":
            try:
                enc = encode_h264(session.iter_frames(), fps=session.fps)
            except EncodingError as err:
                log.warning("%s: %s; storing JPEG frames instead", session.name, err)
            else:
                asset = rr.AssetVideo(contents=enc.data, media_type="video/mp4")
                self.rec.log(entity, asset, static=True)
                ts = np.asarray(asset.read_frame_timestamps_nanos(), dtype=np.int64)
                k = np.arange(ts.size)
                self.rec.send_columns(
                    entity,
                    indexes=time_indexes(k, ts.size),
                    columns=rr.VideoFrameReference.columns_nanos(ts),
                )
                self.video_bytes[session.name] = len(enc.data)
                return
        self._log_jpeg(session, entity)

    def _log_jpeg(self, session: SessionInput, entity: str) -> None:
        """JPEG frames (compressed one at a time; only the JPEG bytes are kept)."""
        assert session.iter_frames is not None
        blobs = list(jpeg_frames(session.iter_frames(), quality=JPEG_QUALITY))
        n = len(blobs)
        for k0 in range(0, n, JPEG_BATCH):
            chunk = blobs[k0 : k0 + JPEG_BATCH]
            self.rec.send_columns(
                entity,
                indexes=time_indexes(np.arange(k0, k0 + len(chunk)), n),
                columns=rr.EncodedImage.columns(blob=chunk, media_type=["image/jpeg"] * len(chunk)),
            )
        self.video_bytes[session.name] = sum(len(b) for b in blobs)

    # -- tissue -----------------------------------------------------------------------------

    def _log_landmarks(self, name: str, tracks: Tracks, classes: NDArray[np.uint16]) -> None:
        """Landmarks per frame coloured by confidence (class dimmed and the point transparent
        where hidden), hidden ones as hollow circles at their estimates, and the trails."""
        T, N = tracks.visible.shape
        k = np.arange(T)
        entity = paths.landmarks(name)
        self._static(
            entity,
            rr.Points2D.from_fields(
                labels=tracks.ids.tolist(), radii=[LANDMARK_RADIUS], show_labels=False
            ),
        )
        vis = tracks.visible
        conf = tracks.effective_confidence
        cls = np.where(vis, classes[None, :], classes[None, :] + HIDDEN)
        colors = shapes.confidence_colors(conf, np.where(vis, 255, 0))
        self._send(
            Columns.of(
                entity,
                rr.Points2D,
                {
                    "positions": tracks.xy.reshape(-1, 2),
                    "class_ids": cls.reshape(-1),
                    "colors": colors.reshape(-1, 4),
                },
                k,
                T,
                np.full(T, N),
            )
        )
        # Hidden points: a ring at the estimate, as many per frame as are hidden (0 clears).
        lost_entity = paths.lost(name)
        self._static(lost_entity, rr.Ellipses2D.from_fields(line_radii=[1.0]))
        hidden = ~vis  # row-major: frame by frame, like the rows
        n_hidden = hidden.sum(axis=1)
        self._send(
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
        trail_entity = paths.trails(name)
        self._static(trail_entity, rr.LineStrips2D.from_fields(class_ids=classes, radii=[1.0]))
        strips = shapes.trails(tracks.xy, TRAIL_FRAMES)
        self._send(
            Columns.of(
                trail_entity,
                rr.LineStrips2D,
                {"strips": strips.reshape(T * N, TRAIL_FRAMES + 1, 2)},
                k,
                T,
                np.full(T, N),
            )
        )

    def _log_region_gaussians(
        self, name: str, regions: Regions, gaussians: RegionGaussians
    ) -> None:
        """Per region: its 1σ and 2σ ellipses (closed polylines) and its mean, per frame, in the
        region's colour where the Gaussian is valid and grey where it is carried."""
        T = gaussians.means.shape[0]
        k = np.arange(T)
        for r, region_name in enumerate(regions.names):
            mean = gaussians.means[:, r]
            cov = gaussians.covariances[:, r]
            color = np.where(
                gaussians.valid[:, r, None], np.array(region_color(r)), np.array(CARRIED_COLOR)
            ).astype(np.uint8)  # (T, 3)
            entity = paths.region(name, region_name)
            cid = CLASS_REGION + r
            self._static(
                entity,
                rr.LineStrips2D.from_fields(
                    class_ids=[cid] * len(SIGMAS),
                    labels=[f"{region_name} {s:g}σ" for s in SIGMAS],
                    radii=[1.5, 1.0],
                    show_labels=False,
                ),
            )
            strips = np.stack([shapes.ellipse_polylines(mean, cov, s) for s in SIGMAS], axis=1)
            self._send(
                Columns.of(
                    entity,
                    rr.LineStrips2D,
                    {
                        "strips": strips.reshape(T * len(SIGMAS), -1, 2),
                        "colors": np.repeat(color, len(SIGMAS), axis=0),
                    },
                    k,
                    T,
                    np.full(T, len(SIGMAS)),
                )
            )
            mean_entity = paths.region_mean(name, region_name)
            self._static(
                mean_entity,
                rr.Points2D.from_fields(
                    class_ids=[cid], labels=[region_name], radii=[6.0], show_labels=False
                ),
            )
            self._send(
                Columns.of(mean_entity, rr.Points2D, {"positions": mean, "colors": color}, k, T)
            )
            self._log_region_series(name, r, region_name, gaussians)

    def _log_region_series(
        self, name: str, r: int, region_name: str, gaussians: RegionGaussians
    ) -> None:
        """The region's visible landmarks per frame and its reliability (1 valid, 0 carried)."""
        T = gaussians.means.shape[0]
        k = np.arange(T)
        for series, values, width in (
            ("visible_points", gaussians.n_visible[:, r].astype(np.float64), 2.0),
            ("reliable", gaussians.valid[:, r].astype(np.float64), 1.0),
        ):
            self._series(
                paths.region_plot(name, region_name, series),
                values,
                k,
                T,
                label=f"{region_name} {series.replace('_', ' ')}",
                color=region_color(r),
                width=width,
            )

    def _log_reference_frame(self, name: str, frames: ReferenceFrames) -> None:
        """The PCA frame as two arrows from its centre: spread_1 e1 and spread_2 e2."""
        T = frames.origin.shape[0]
        entity = paths.reference_frame(name)
        self._static(
            entity,
            rr.Arrows2D.from_fields(
                colors=[E1_COLOR, E2_COLOR], labels=["e1", "e2"], radii=[2.5], show_labels=True
            ),
        )
        origins, vectors = shapes.frame_arrows(frames.origin, frames.axes, frames.spread)
        self._send(
            Columns.of(
                entity,
                rr.Arrows2D,
                {"origins": origins.reshape(-1, 2), "vectors": vectors.reshape(-1, 2)},
                np.arange(T),
                T,
                np.full(T, 2),
            )
        )

    def _log_frame_conditioning(self, name: str, frames: ReferenceFrames) -> None:
        """The frame's conditioning per frame (0 isotropic, 1 collinear) and its threshold."""
        if frames.conditioning is None:
            return
        T = frames.origin.shape[0]
        k = np.arange(T)
        for series, values, color, width in (
            ("conditioning", frames.conditioning, E1_COLOR, 2.0),
            ("threshold", np.full(T, frames.min_conditioning), CARRIED_COLOR, 1.0),
        ):
            self._series(
                paths.frame_plot(name, series),
                values,
                k,
                T,
                label=f"frame {series}",
                color=color,
                width=width,
            )

    def _log_tissue_frame_3d(
        self,
        name: str,
        regions: Regions,
        gaussians: RegionGaussians,
        frames: ReferenceFrames,
        tissue_scale: Array | None = None,
    ) -> None:
        """Transform3D image -> tissue reference frame per frame (with the model's scale, so
        the tool poses under it are the model's own local coordinates), and the region means
        in 3D."""
        T = frames.origin.shape[0]
        k = np.arange(T)
        entity = paths.tissue_frame(name)
        self._static(entity, rr.TransformAxes3D(axis_length=80.0))
        translation = np.column_stack([frames.origin, np.zeros(T)])
        s = np.ones(T) if tissue_scale is None else np.asarray(tissue_scale, dtype=np.float64)
        self._send(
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
        self._static(
            means_entity,
            rr.Points3D.from_fields(
                class_ids=CLASS_REGION + np.arange(K), labels=list(regions.names), radii=[5.0]
            ),
        )
        xyz = np.concatenate([gaussians.means, np.zeros((T, K, 1))], axis=-1)
        self._send(
            Columns.of(
                means_entity, rr.Points3D, {"positions": xyz.reshape(-1, 3)}, k, T, np.full(T, K)
            )
        )

    # -- tool -------------------------------------------------------------------------------

    def _log_tool_pose(
        self,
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
        self._static(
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
        self._static(f"{entity}/path", rr.LineStrips2D(strips, colors=[color], radii=[1.0]))
        origins, vectors = shapes.pose_arrows(xy, angle, TOOL_ARROW_PX)
        parts = (
            (rr.Arrows2D, {"origins": origins, "vectors": vectors}),
            (rr.Points2D, {"positions": np.asarray(xy)}),
        )
        self._send(Columns(entity, parts, frames, n_frames))

    def _log_predicted_covariance(
        self, name: str, frames: NDArray[np.integer], n_frames: int, xy: Array, cov: Array
    ) -> None:
        """1σ and 2σ ellipses of the predicted tip position, per frame."""
        entity = f"{paths.tool(name, 'predicted')}/covariance"
        self._static(
            entity,
            rr.LineStrips2D.from_fields(
                colors=[PREDICTED_COLOR],
                radii=[1.5, 1.0],
                labels=[f"{s:g}σ" for s in SIGMAS],
                show_labels=False,
            ),
        )
        strips = np.stack([shapes.ellipse_polylines(xy, cov, s) for s in SIGMAS], axis=1)
        T = len(frames)
        self._send(
            Columns.of(
                entity,
                rr.LineStrips2D,
                {"strips": strips.reshape(T * len(SIGMAS), -1, 2)},
                frames,
                n_frames,
                np.full(T, len(SIGMAS)),
            )
        )

    def _log_frame_predictions(
        self,
        name: str,
        frames: NDArray[np.integer],
        n_frames: int,
        frame_xy: Array,
    ) -> None:
        """Each task frame's own position prediction (before the product), per frame."""
        P, T = frame_xy.shape[:2]
        kinds = self._frame_kinds or tuple(f"frame_{m}" for m in range(P))
        entity = f"{paths.tool(name, 'predicted')}/frames"
        self._static(
            entity,
            rr.Points2D.from_fields(
                labels=[f"{kind} frame" for kind in kinds],
                show_labels=False,
                colors=[FRAME_KIND_COLORS.get(kind, (255, 255, 255)) for kind in kinds],
                radii=[3.0],
            ),
        )
        xy = np.swapaxes(frame_xy, 0, 1).reshape(T * P, 2)
        self._send(
            Columns.of(entity, rr.Points2D, {"positions": xy}, frames, n_frames, np.full(T, P))
        )

    def _log_tool_3d(
        self,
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
        self._static(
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
        self._send(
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

    # -- model ------------------------------------------------------------------------------

    def _log_model(self, model: ToolTissueModel, training: Sequence[Demonstration]) -> None:
        """Per task frame: components over (x, y, t·s), their directions, data and GMR mean."""
        tp = model.tpgmm_
        kinds = tuple(model.frame_kinds_)
        self._frame_kinds = kinds
        local = model.training_samples_  # per demonstration, (n, P, 5): what EM ran on
        for m, kind in enumerate(kinds):
            root = paths.model(kind)
            self._static(root, rr.ViewCoordinates.RDF)
            mu, cov = tp.means_[:, m], tp.covariances_[:, m]  # (K, 5), (K, 5, 5): t, x, y, c, s
            self._log_components(root, tp.weights_, mu, cov)
            self._log_component_directions(root, mu)
            self._log_training_data(root, [z[:, m, :3] for z in local])
            self._log_gmr_curve(root, tp.weights_, mu, cov)

    def _log_components(self, root: str, weights: Array, mu: Array, cov: Array) -> None:
        """The components' (t, x, y) marginals as 1σ ellipsoids, t scaled to pixels."""
        half, quat = shapes.ellipsoids(model_space_covariance(cov[:, :3, :3]))
        K = weights.shape[0]
        self._static(
            f"{root}/components",
            rr.Ellipsoids3D(
                centers=model_space(mu[:, :3]),
                half_sizes=half,
                quaternions=quat,
                colors=[region_color(j) for j in range(K)],
                labels=[f"component {j} (w={w:.2f})" for j, w in enumerate(weights)],
                show_labels=False,
                fill_mode=rr.components.FillMode.MajorWireframe,
            ),
        )

    def _log_component_directions(self, root: str, mu: Array) -> None:
        """Each component's mean tool direction (cos, sin) as an arrow from its centre."""
        K = mu.shape[0]
        self._static(
            f"{root}/orientation",
            rr.Arrows3D(
                origins=model_space(mu[:, :3]),
                vectors=TOOL_ARROW_PX * np.column_stack([mu[:, 3], mu[:, 4], np.zeros(K)]),
                colors=[region_color(j) for j in range(K)],
                radii=[1.5],
            ),
        )

    def _log_training_data(self, root: str, per_demo: Sequence[Array]) -> None:
        """The training samples (t, x, y) in the task frame, one colour per demonstration."""
        pts = [model_space(z) for z in per_demo]
        colors = np.concatenate(
            [
                np.tile(SESSION_COLORS[i % len(SESSION_COLORS)], (len(p), 1))
                for i, p in enumerate(pts)
            ]
        ).astype(np.uint8)
        self._static(f"{root}/data", rr.Points3D(np.concatenate(pts), colors=colors, radii=[1.5]))

    def _log_gmr_curve(self, root: str, weights: Array, mu: Array, cov: Array) -> None:
        """GMR of (x, y) on t in the task frame itself, over t in [0, 1] (101 points)."""
        t_grid = np.linspace(0.0, 1.0, 101)
        mean, _, _ = gmr(weights, mu, cov, t_grid, in_idx=(0,), out_idx=(1, 2))
        curve = model_space(np.column_stack([t_grid, mean]))
        self._static(f"{root}/gmr", rr.LineStrips3D([curve], colors=[PREDICTED_COLOR], radii=[2.0]))

    # -- plots ------------------------------------------------------------------------------

    def _series(
        self,
        entity: str,
        values: Array,
        frames: NDArray[np.integer],
        n_frames: int,
        *,
        label: str,
        color: tuple[int, int, int],
        width: float = 1.5,
    ) -> None:
        self._static(entity, rr.SeriesLines(colors=[color], names=[label], widths=[width]))
        self._send(
            Columns.of(entity, rr.Scalars, {"scalars": np.asarray(values)}, frames, n_frames)
        )

    def _log_observed_series(self, name: str, demo: Demonstration) -> None:
        """Observed x, y (px) and angle (degrees) over time, where the tool was seen."""
        T = len(demo)
        seen = demo.tool_visible
        values = {
            "x": demo.tool_xy[seen, 0],
            "y": demo.tool_xy[seen, 1],
            "angle": np.degrees(demo.tool_angle[seen]),
        }
        for q in paths.QUANTITIES:
            self._series(
                paths.plot(name, q, "observed"),
                values[q],
                demo.frame[seen],
                T,
                label=f"{q} observed",
                color=OBSERVED_COLOR,
                width=2.0,
            )

    def _log_gmr_series(self, name: str, result: SessionResult) -> None:
        """GMR mean and ±2σ bands of x, y (px) and angle (degrees) over time."""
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
            for series, values, label, width in (
                ("gmr_mean", mean, f"{q} GMR mean", 2.0),
                ("gmr_upper", mean + 2.0 * sd, f"{q} GMR +2σ", 1.0),
                ("gmr_lower", mean - 2.0 * sd, f"{q} GMR −2σ", 1.0),
            ):
                self._series(
                    paths.plot(name, q, series),
                    values,
                    d.frame,
                    T,
                    label=label,
                    color=PREDICTED_COLOR,
                    width=width,
                )

    def _log_online(self, name: str, result: SessionResult) -> None:
        """Each online prediction: pose and ellipses over the video, x / y / angle series, the
        phase it was predicted at and its errors (scored frames)."""
        if not result.online:
            return
        d = result.demonstration
        T = len(d)
        self._series(
            paths.phase_plot(name, "time"), d.t, d.frame, T, label="t", color=PREDICTED_COLOR
        )
        for rank, (k, (o, e)) in enumerate(sorted(result.online.items())):
            color = ONLINE_COLORS[rank % len(ONLINE_COLORS)]
            series = paths.online_series(k)
            entity = paths.tool_online(name, k)
            p = o.pose
            self._static(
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
            self._send(Columns(entity, parts, d.frame, T))
            self._static(
                f"{entity}/covariance",
                rr.LineStrips2D.from_fields(colors=[color], radii=[1.0, 0.7]),
            )
            strips = np.stack(
                [shapes.ellipse_polylines(p.xy, p.xy_covariance, s) for s in SIGMAS], 1
            )
            self._send(
                Columns.of(
                    f"{entity}/covariance",
                    rr.LineStrips2D,
                    {"strips": strips.reshape(T * len(SIGMAS), -1, 2)},
                    d.frame,
                    T,
                    np.full(T, len(SIGMAS)),
                )
            )
            values = {"x": p.xy[:, 0], "y": p.xy[:, 1], "angle": np.degrees(p.angle)}
            for q in paths.QUANTITIES:
                self._series(
                    paths.plot(name, q, series),
                    values[q],
                    d.frame,
                    T,
                    label=f"{q} online {k} ahead",
                    color=color,
                )
            self._series(
                paths.phase_plot(name, series),
                o.phase,
                d.frame,
                T,
                label=f"phase online {k} ahead",
                color=color,
            )
            for kind, v in (("position_px", e.position_px), ("angle_deg", e.angle_deg)):
                if e.scored.any():
                    self._series(
                        paths.error_plot(name, kind, series),
                        v[e.scored],
                        d.frame[e.scored],
                        T,
                        label=f"{kind} online {k} ahead",
                        color=color,
                    )

    def _log_errors(self, name: str, result: SessionResult) -> None:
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
                self._series(
                    paths.error_plot(name, kind, split),
                    values[mask],
                    d.frame[mask],
                    T,
                    label=f"{kind} {split}",
                    color=ERROR_COLORS[kind, split],
                )


def model_space(tz: Array) -> Array:
    """Model-view coordinates (x, y, s·t) of (..., 3) points given as (t, x, y)."""
    tz = np.asarray(tz, dtype=np.float64)
    return np.stack([tz[..., 1], tz[..., 2], TIME_SCALE_PX * tz[..., 0]], axis=-1)


def model_space_covariance(cov: Array) -> Array:
    """Covariances over (t, x, y), shape (..., 3, 3), in model-view coordinates (x, y, s·t)."""
    S = np.zeros((3, 3))
    S[0, 1] = S[1, 2] = 1.0
    S[2, 0] = TIME_SCALE_PX
    return S @ np.asarray(cov, dtype=np.float64) @ S.T


def _fmt(v: object, unit: str = "") -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.2f}{unit}"
    return f"{v}{unit}"


def isotropic_session_lines(metrics: dict[str, object]) -> list[str]:
    """Markdown lines naming the sessions whose region layout is too isotropic for a PCA frame
    (metrics ``sessions/<s>/frame_conditioning``); none when there are none."""
    sessions = metrics.get("sessions", {})
    lines = []
    for name, s in sessions.items() if isinstance(sessions, dict) else ():
        fc = s.get("frame_conditioning") or {}
        if fc.get("too_isotropic"):
            lines.append(
                f"- {name}: conditioning below {fc['threshold']} in {fc['fraction_below']:.0%} of "
                f"frames (median {fc['median']:.2f}); orientation from frame "
                f"{fc['reference_frame']}'s PCA axes"
            )
    if lines:
        lines = ["", "## Layouts too isotropic for a PCA frame", "", *lines]
    return lines


def summary_markdown(result: RunResult) -> str:
    """The run in markdown: metrics, sessions, model settings."""
    m = result.metrics
    lines = ["# Run summary", "", "## Errors (mean over frames)", ""]
    lines += ["| split | frames | position | angle |", "|---|---:|---:|---:|"]
    for split in ("train", "test"):
        s = m.get(split, {})
        if isinstance(s, dict):
            lines.append(
                f"| {split} | {s.get('frames', '–')} | {_fmt(s.get('position_px'), ' px')} | "
                f"{_fmt(s.get('angle_deg'), '°')} |"
            )
    test = m.get("test", {})
    if isinstance(test, dict) and test.get("position_ratio") is not None:
        lines += ["", f"Test / train position error: {test['position_ratio']:.2f}×"]
    lines += ["", "## Sessions", ""]
    lines += [
        "| session | frames | held out | test frames | train position | test position "
        "| train angle | test angle |",
        "|---|---:|---|---:|---:|---:|---:|---:|",
    ]
    sessions = m.get("sessions", {})
    if isinstance(sessions, dict):
        for name, s in sessions.items():
            lines.append(
                f"| {name} | {s.get('frames')} | {'yes' if s.get('held_out') else 'no'} | "
                f"{s.get('test_frames')} | {_fmt(s.get('train_position_px'), ' px')} | "
                f"{_fmt(s.get('test_position_px'), ' px')} | {_fmt(s.get('train_angle_deg'), '°')} "
                f"| {_fmt(s.get('test_angle_deg'), '°')} |"
            )
    lines += isotropic_session_lines(m)
    for section in ("model", "settings"):
        block = m.get(section)
        if isinstance(block, dict):
            lines += ["", f"## {section.capitalize()}", ""]
            lines += [f"- `{k}`: {_fmt(v)}" for k, v in block.items()]
    lines += ["", "Machine-readable: `run/metrics` (JSON)."]
    return "\n".join(lines) + "\n"


def open_recording(
    *,
    save: Path | str | None = None,
    also_save: Path | str | None = None,
    spawn: bool = False,
    connect: str | None = None,
    recording_id: str | None = None,
    sessions: Sequence[str] | None = None,
    frame_kinds: Sequence[str] | None = None,
    spawn_port: int = 9876,
) -> RecordingObserver:
    """A :class:`RecordingObserver` on a new recording stream with its sinks set.

    Any combination of sinks is allowed; they are set at once with ``set_sinks``.

    Parameters
    ----------
    save, also_save : write the recording to these ``.rrd`` files (parents are created).
    spawn : start a native viewer (``rerun``) and stream to it while the pipeline computes.
    connect : stream to a viewer already running, e.g. ``rerun+http://127.0.0.1:9876/proxy``.
    recording_id : the recording's id (a random UUID when None).
    sessions : session names; with them the blueprint goes out with the sinks (stored in the
        ``.rrd`` as its default blueprint); without, it is sent when the run finishes.
    frame_kinds : task frames given a model view in that early blueprint (pass the model's
        ``frames``; default: :class:`ToolTissueModel`'s default).
    spawn_port : port of the spawned viewer's gRPC server.

    With no sink at all, the data is kept in memory (and dropped at close).
    """
    if spawn and not has_display():
        raise ViewerError(
            "cannot spawn a viewer: no display (DISPLAY / WAYLAND_DISPLAY unset); save the "
            "recording and open it with `tt-viz replay FILE --web`, or use --connect"
        )
    rec = rr.RecordingStream(
        application_id=APPLICATION_ID, recording_id=recording_id or str(uuid.uuid4())
    )
    sinks: list[Any] = []
    files: list[Path] = []
    for path in (save, also_save):
        if path is not None and Path(path).resolve() not in files:
            p = Path(path)
            p.parent.mkdir(parents=True, exist_ok=True)
            files.append(p.resolve())
            sinks.append(rr.FileSink(str(p)))
    if spawn:
        rr.spawn(port=spawn_port, connect=False, executable_path=_rerun_binary(), recording=rec)
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{spawn_port}/proxy"))
    if connect is not None:
        if not spawn or connect != f"rerun+http://127.0.0.1:{spawn_port}/proxy":
            sinks.append(rr.GrpcSink(connect))
    kinds = tuple(frame_kinds) if frame_kinds is not None else tuple(ToolTissueModel().frames)
    blueprint = make_blueprint(sessions, frame_kinds=kinds) if sessions else None
    if sinks:
        rec.set_sinks(*sinks, default_blueprint=blueprint)
    else:
        rec.memory_recording()
    observer = RecordingObserver(rec, blueprint_sent=blueprint is not None and bool(sinks))
    observer._blueprint_kinds = kinds if observer._blueprint_sent else None
    return observer


def _rerun_binary() -> str | None:
    """The real viewer binary shipped in the rerun-sdk wheel (not the Python wrapper script)."""
    try:
        return str(rerun_binary())
    except FileNotFoundError:
        return None


# Re-exported for readers of recordings.
__all__ = [
    "APPLICATION_ID",
    "TIME_SCALE_PX",
    "RecordingObserver",
    "annotation_context",
    "landmark_classes",
    "metrics_json",
    "model_space",
    "model_space_covariance",
    "open_recording",
    "summary_markdown",
    "t_permille",
]
