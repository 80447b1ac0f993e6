"""The rerun observer: each pipeline stage's result written to a recording as its event arrives.

:class:`RecordingObserver` subclasses :class:`tt_viz.records.Observer` and dispatches each stage
to the pure logging functions of :mod:`~tt_viz.viz.log_tissue`, :mod:`~tt_viz.viz.log_tool`,
:mod:`~tt_viz.viz.log_online`, :mod:`~tt_viz.viz.log_model`, :mod:`~tt_viz.viz.log_video`,
:mod:`~tt_viz.viz.log_space3d` (sessions with depth) and :mod:`~tt_viz.viz.documents`. It
only reads the stage results (logging changes no number) and writes them to its own
``rr.RecordingStream`` (never the global one), so several recordings can be made in one
process. Static context (descriptions, annotation contexts, styles) goes with
``static=True``; per-frame data goes in with one ``send_columns`` per entity on two timelines,
``frame`` (k) and ``t`` (normalised time in per-mille). The entity tree is described in
:mod:`tt_viz.viz.paths`.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import replace

import numpy as np
import rerun as rr
from numpy.typing import NDArray

from tt_viz.io.tracks import Tracks
from tt_viz.learn.estimator import Demonstration, ToolTissueModel
from tt_viz.records import Observer, RunResult, SessionInput, SessionResult
from tt_viz.tissue.frames import TissueFrames
from tt_viz.tissue.regions import RegionGaussians, Regions
from tt_viz.tissue.session3d import Session3D
from tt_viz.viz import (
    documents,
    log_model,
    log_online,
    log_space3d,
    log_tissue,
    log_tool,
    log_video,
    paths,
)
from tt_viz.viz.blueprint import Bounds, SessionLayout, make_blueprint
from tt_viz.viz.columns import log_rows, send
from tt_viz.viz.style import annotation_context, landmark_classes
from tt_viz.viz.writer import Writer

__all__ = [
    "RecordingObserver",
]


log = logging.getLogger(__name__)


class RecordingObserver(Observer):
    """Writes every stage's result to a rerun recording.

    Parameters
    ----------
    rec : the recording stream to write to, with its sinks already set (see
        :func:`~tt_viz.viz.sinks.open_recording`).
    sessions : the session names in the order of their tabs (others are added as they start).
    blueprint_sent : True when a blueprint for ``sessions`` (each shown whole, none held out)
        already went out with the sinks. The blueprint is built from what was logged (which
        session is held out, which has a tool, a prediction, a model) and sent when the run
        finishes or the observer closes, unless it equals the one that went out.
    blueprint_task_frames : the task frames of the blueprint that went out.
    columnar : False logs per-frame data with one ``rr.log`` per frame instead of
        ``send_columns`` (same content; only for benchmarks).
    video : ``"h264"`` (JPEG on failure), ``"jpeg"``, or ``"none"`` to log no frames.
    """

    def __init__(
        self,
        rec: rr.RecordingStream,
        *,
        sessions: Sequence[str] | None = None,
        blueprint_sent: bool = False,
        blueprint_task_frames: Sequence[str] | None = None,
        columnar: bool = True,
        video: str = "h264",
    ) -> None:
        if video not in log_video.VIDEO_MODES:
            raise ValueError(f"video must be 'h264', 'jpeg' or 'none', got {video!r}")
        self.rec = rec
        self.out = Writer(rec, send if columnar else log_rows)
        self.video = video
        self._closed = False
        self._roles: dict[str, tuple[str, ...]] = {}
        """Per session: each landmark's role (tool tip, shaft, tissue), for its class."""
        self._shared_context: tuple[str, ...] | None = None
        """The region names of the annotation context logged at ``sessions`` (the first
        session's), which every session with the same regions uses."""
        self._classes: dict[str, tuple[NDArray[np.uint16], tuple[str, ...]]] = {}
        """Per session with regions: each landmark's class and the region names."""
        self._order: list[str] = list(sessions or ())
        self._given_task_frames = tuple(blueprint_task_frames or ToolTissueModel().task_frames)
        self._layouts: dict[str, SessionLayout] = {}
        """Per session that started: what was logged of it (for the blueprint and its note)."""
        self._n_frames: dict[str, int] = {}
        self._model_bounds: dict[str, Bounds] = {}
        self._task_frames: tuple[str, ...] = ()
        self._summary = False
        self._sent_blueprint = self._layout_spec() if blueprint_sent else None
        self._published: object = None
        self.video_bytes: dict[str, int] = {}
        """Encoded video size per session (bytes), for reports and benchmarks."""
        # Videos are decoded and encoded on a worker thread while the pipeline tracks and
        # models (PyAV and OpenCV release the GIL): the two stages overlap on two cores.
        self._video_pool: ThreadPoolExecutor | None = None
        self._video_jobs: list[Future[None]] = []
        documents.log_readme(self.out)
        self._legend = documents.log_legend(self.out)  # every item, until the run says more

    # -- plumbing ---------------------------------------------------------------------------

    @property
    def recording_id(self) -> str:
        return str(self.rec.get_recording_id())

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
            self._publish_layout()
            self.rec.flush()
        except RuntimeError as err:  # e.g. a gRPC sink whose viewer went away; files are kept
            log.warning("rerun: not every sink could be flushed: %s", err)
        finally:
            self.rec.disconnect()

    def __enter__(self) -> RecordingObserver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _log_video(self, session: SessionInput) -> None:
        self.video_bytes[session.name] = log_video.log_video(self.out, session, self.video)

    def _update(self, name: str, **changes: object) -> None:
        # A session may arrive without session_started (tt-viz batch's summary.rrd logs only
        # the predictions): its layout starts empty.
        if name not in self._order:
            self._order.append(name)
        layout = self._layouts.get(name, SessionLayout(name))
        self._layouts[name] = replace(layout, **changes)  # type: ignore[arg-type]

    def _layout_spec(self) -> tuple[tuple[SessionLayout, ...], tuple[str, ...], tuple, bool]:
        """What the blueprint shows: before any session started, every view of the sessions
        given; after, what was logged (the model's views only once a model was fitted)."""
        observed = bool(self._layouts)
        layouts = tuple(self._layouts.get(n, SessionLayout(n)) for n in self._order)
        task_frames = self._task_frames if observed else self._given_task_frames
        return layouts, task_frames, tuple(sorted(self._model_bounds.items())), self._summary

    def _publish_layout(self) -> None:
        """The sessions' notes and the blueprint for what was logged (sent when it differs
        from the one that went out); once per change."""
        spec = self._layout_spec()
        layouts, task_frames, bounds, summary = spec
        if not layouts or spec == self._published:
            return
        notes = {
            layout.name: documents.log_session_note(
                self.out, layout, self._n_frames.get(layout.name)
            )
            for layout in layouts
            if layout.name in self._layouts
        }
        observed = [layout for layout in layouts if layout.name in self._layouts]
        marked = any(r != "tissue" for roles in self._roles.values() for r in roles)
        if observed and documents.legend_markdown(observed, marked) != self._legend:
            self._legend = documents.log_legend(self.out, observed, marked)  # what is there
        if spec != self._sent_blueprint:
            blueprint = make_blueprint(
                layouts,
                task_frames=task_frames,
                model_bounds=dict(bounds),
                summary=summary,
                notes=notes,
            )
            self.rec.send_blueprint(blueprint, make_active=True, make_default=True)
            self._sent_blueprint = spec
        self._published = spec

    # -- the stages -------------------------------------------------------------------------

    def session_started(self, session: SessionInput) -> None:
        """Static context of the session's spaces, then its video frames (on a worker)."""
        self._roles[session.name] = tuple(session.annotation.roles.tolist())
        if session.name not in self._order:
            self._order.append(session.name)
        self._layouts[session.name] = SessionLayout(
            session.name,
            held_out=session.held_out,
            has_tool=False,
            has_prediction=False,
            n_frames=session.n_frames,
        )
        if session.n_frames is not None:
            self._n_frames[session.name] = session.n_frames
        self.out.static(paths.session(session.name), rr.ViewCoordinates.RDF)
        if session.iter_frames is not None and self.video != "none":
            if self._video_pool is None:
                self._video_pool = ThreadPoolExecutor(1, thread_name_prefix="tt-viz-video")
            self._video_jobs.append(self._video_pool.submit(self._log_video, session))

    def tracks_ready(self, session: SessionInput, tracks: Tracks) -> None:
        """The landmarks' labels and trails."""
        log_tissue.log_tracks(self.out, session.name, tracks)

    def tissue_ready(
        self,
        session: SessionInput,
        tracks: Tracks,
        regions: Regions,
        gaussians: RegionGaussians,
        tissue_frames: TissueFrames,
    ) -> None:
        """The landmark points coloured by their regions, the region Gaussians and the PCA
        frame (2D), and the frame's conditioning."""
        name = session.name
        self._update(name, regions=tuple(regions.names), n_frames=tracks.n_frames)
        self._n_frames[name] = tracks.n_frames
        # One annotation context for every session with the same regions, at their parent;
        # a session whose regions differ gets its own (the nearest ancestor's applies).
        context = tuple(regions.names)
        if self._shared_context is None:
            self.out.static(paths.SESSIONS, annotation_context(regions))
            self._shared_context = context
        elif context != self._shared_context:
            self.out.static(paths.session(name), annotation_context(regions))
        roles = self._roles.get(name, ())
        classes = landmark_classes(roles, regions, len(roles))
        self._classes[name] = (classes, tuple(regions.names))
        log_tissue.log_landmarks(self.out, name, tracks, classes)
        log_tissue.log_region_gaussians(self.out, name, regions, gaussians)
        log_tissue.log_reference_frame(self.out, name, tissue_frames)
        log_tissue.log_layout(self.out, name, gaussians, tissue_frames)
        log_tissue.log_frame_conditioning(self.out, name, tissue_frames)

    def tool_ready(self, session: SessionInput, demonstration: Demonstration) -> None:
        """The observed tool pose where it was seen: 2D arrow and tip and time series (nothing
        is drawn in the frames where it was not seen)."""
        name, d = session.name, demonstration
        seen = d.tool_visible
        if not seen.any():
            return
        self._update(name, has_tool=True)
        T = len(d)
        log_tool.log_tool_pose(
            self.out, name, "observed", d.frame[seen], T, d.tool_xy[seen], d.tool_angle[seen], seen
        )
        log_tool.log_observed_series(self.out, name, d)

    def geometry_ready(self, session: SessionInput, geometry: Session3D) -> None:
        """A session with depth in 3D camera space: the camera (a Pinhole at the video, so the
        video is its image), the surface, the lifted landmarks, the regions' ellipsoids, the 3D
        tissue frame, the tool and its distance from the tissue."""
        name = session.name
        roles = self._roles.get(name, tuple(session.annotation.roles.tolist()))
        classes, regions = self._classes.get(
            name, (landmark_classes(roles, None, geometry.landmarks.shape[1]), ())
        )
        log_space3d.log_session3d(self.out, name, geometry, classes, regions)
        self._update(name, space_eye=log_space3d.view_eye(geometry))

    def model_fitted(self, model: ToolTissueModel, training: Sequence[Demonstration]) -> None:
        """The TP-GMM in each task frame, with its training data and GMR mean (static)."""
        self._task_frames = log_model.log_model(self.out, model)
        self._model_bounds = log_model.model_bounds(model)

    def prediction_ready(self, result: SessionResult) -> None:
        """The 3D tissue frame as the fitted model measures it (scaled with its ``scale``) with
        the observed pose in it; the predicted pose (2D, covariance, per task frame, 3D), GMR
        bands and errors, and the online predictions."""
        out, name = self.out, result.name
        d, p = result.demonstration, result.prediction
        T = len(d)
        test = np.flatnonzero(result.test)
        self._update(
            name,
            has_prediction=True,
            held_out=result.held_out,
            test_range=(int(test[0]), int(test[-1])) if test.size else None,
        )
        log_tissue.log_tissue_frame_3d(
            out, name, result.regions, result.gaussians, result.tissue_frames, result.tissue_scale
        )
        seen = d.tool_visible
        if seen.any():
            rel_xy, rel_angle = result.relative_xy[seen], result.relative_angle[seen]
            log_tool.log_tool_3d(out, name, "observed", d.frame[seen], T, rel_xy, rel_angle)
        log_tool.log_tool_pose(out, name, "predicted", d.frame, T, p.xy, p.angle)
        log_tool.log_predicted_covariance(out, name, d.frame, T, p.xy, p.xy_covariance)
        log_tool.log_frame_predictions(out, name, d.frame, T, p.frame_xy, self._task_frames)
        log_tool.log_tool_3d(
            out,
            name,
            "predicted",
            d.frame,
            T,
            result.predicted_relative_xy,
            result.predicted_relative_angle,
        )
        log_tool.log_gmr_series(out, name, result)
        log_tool.log_errors(out, name, result)
        log_online.log_online(out, name, result)
        if result.geometry is not None and self._layouts[name].space_eye is not None:
            log_space3d.log_predicted_contact(out, name, result.geometry)

    def run_finished(self, result: RunResult) -> None:
        """Summary and metrics documents, the model selection's scores; the sessions' notes
        and the blueprint for what was logged."""
        self.wait_for_video()
        documents.log_run(self.out, result)
        if result.selection is not None:
            log_model.log_selection(self.out, result.selection)
        self._summary = True
        for r in result.sessions:  # what the run made, whichever stages this observer saw
            if r.name not in self._order:
                self._order.append(r.name)
            test = np.flatnonzero(r.test)
            before = self._layouts.get(r.name)  # the 3D view only where geometry_ready came
            space = before.space_eye if before is not None else None
            self._layouts[r.name] = SessionLayout(
                r.name,
                held_out=r.held_out,
                test_range=(int(test[0]), int(test[-1])) if test.size else None,
                has_tool=bool(r.demonstration.tool_visible.any()),
                has_prediction=True,
                regions=tuple(r.regions.names),
                space_eye=space,
            )
            self._n_frames[r.name] = len(r.demonstration)
        self._task_frames = tuple(result.model.task_frames_)
        if not self._model_bounds:
            self._model_bounds = log_model.model_bounds(result.model)
        self._publish_layout()
        self.rec.flush()
