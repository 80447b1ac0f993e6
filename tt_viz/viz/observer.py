"""The rerun observer: each pipeline stage's result written to a recording as its event arrives.

:class:`RecordingObserver` subclasses :class:`tt_viz.pipeline.Observer` and dispatches each stage
to the pure logging functions of :mod:`~tt_viz.viz.log_tissue`, :mod:`~tt_viz.viz.log_tool`,
:mod:`~tt_viz.viz.log_online`, :mod:`~tt_viz.viz.log_model`, :mod:`~tt_viz.viz.log_video` and
:mod:`~tt_viz.viz.documents`. It only reads the stage results (logging changes no number) and
writes them to its own ``rr.RecordingStream`` (never the global one), so several recordings can
be made in one process. Static context (descriptions, annotation contexts, styles) goes with
``static=True``; per-frame data goes in with one ``send_columns`` per entity on two timelines,
``frame`` (k) and ``t`` (normalised time in per-mille). The entity tree is described in
:mod:`tt_viz.viz.paths`.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor

import rerun as rr

from tt_viz.interaction import Demonstration, ToolTissueModel
from tt_viz.io.tracks import Tracks
from tt_viz.pipeline import Observer, RunResult, SessionInput, SessionResult
from tt_viz.tissue import RegionGaussians, Regions, TissueFrames
from tt_viz.viz import documents, log_model, log_online, log_tissue, log_tool, log_video, paths
from tt_viz.viz.blueprint import make_blueprint
from tt_viz.viz.columns import log_rows, send
from tt_viz.viz.style import annotation_context, landmark_classes
from tt_viz.viz.writer import Writer

log = logging.getLogger(__name__)


class RecordingObserver(Observer):
    """Writes every stage's result to a rerun recording.

    Parameters
    ----------
    rec : the recording stream to write to, with its sinks already set (see
        :func:`~tt_viz.viz.sinks.open_recording`).
    blueprint_sent : True when the blueprint already went out with the sinks; otherwise it is
        sent when the run finishes (once the sessions and task frames are known).
    blueprint_kinds : the task frames of the blueprint that went out (it is sent again at the
        end when the model's differ, e.g. chosen by model selection).
    columnar : False logs per-frame data with one ``rr.log`` per frame instead of
        ``send_columns`` (same content; only for benchmarks).
    video : ``"h264"`` (JPEG on failure), ``"jpeg"``, or ``"none"`` to log no frames.
    """

    def __init__(
        self,
        rec: rr.RecordingStream,
        *,
        blueprint_sent: bool = False,
        blueprint_kinds: Sequence[str] | None = None,
        columnar: bool = True,
        video: str = "h264",
    ) -> None:
        if video not in log_video.VIDEO_MODES:
            raise ValueError(f"video must be 'h264', 'jpeg' or 'none', got {video!r}")
        self.rec = rec
        self.out = Writer(rec, send if columnar else log_rows)
        self.video = video
        self._blueprint_sent = blueprint_sent
        self._blueprint_kinds = tuple(blueprint_kinds) if blueprint_kinds is not None else None
        self._closed = False
        self._roles: dict[str, tuple[str, ...]] = {}
        """Per session: each landmark's role (tool tip, shaft, tissue), for its class."""
        self._frame_kinds: tuple[str, ...] = ()
        self.video_bytes: dict[str, int] = {}
        """Encoded video size per session (bytes), for reports and benchmarks."""
        # Videos are decoded and encoded on a worker thread while the pipeline tracks and
        # models (PyAV and OpenCV release the GIL): the two stages overlap on two cores.
        self._video_pool: ThreadPoolExecutor | None = None
        self._video_jobs: list[Future[None]] = []
        documents.log_readme(self.out)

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

    # -- the stages -------------------------------------------------------------------------

    def session_started(self, session: SessionInput) -> None:
        """Static context of the session's spaces, then its video frames (on a worker)."""
        self._roles[session.name] = tuple(session.annotation.roles.tolist())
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
        self.out.static(paths.session(name), annotation_context(regions))
        roles = self._roles.get(name, ())
        classes = landmark_classes(roles, regions, len(roles))
        log_tissue.log_landmarks(self.out, name, tracks, classes)
        log_tissue.log_region_gaussians(self.out, name, regions, gaussians)
        log_tissue.log_reference_frame(self.out, name, tissue_frames)
        log_tissue.log_frame_conditioning(self.out, name, tissue_frames)

    def tool_ready(self, session: SessionInput, demonstration: Demonstration) -> None:
        """The observed tool pose where it was seen: 2D arrow and tip and time series (nothing
        is drawn in the frames where it was not seen)."""
        name, d = session.name, demonstration
        seen = d.tool_visible
        if not seen.any():
            return
        T = len(d)
        log_tool.log_tool_pose(
            self.out, name, "observed", d.frame[seen], T, d.tool_xy[seen], d.tool_angle[seen], seen
        )
        log_tool.log_observed_series(self.out, name, d)

    def model_fitted(self, model: ToolTissueModel, training: Sequence[Demonstration]) -> None:
        """The TP-GMM in each task frame, with its training data and GMR mean (static)."""
        self._frame_kinds = log_model.log_model(self.out, model)

    def prediction_ready(self, result: SessionResult) -> None:
        """The 3D tissue frame as the fitted model measures it (scaled with its ``scale``) with
        the observed pose in it; the predicted pose (2D, covariance, per task frame, 3D), GMR
        bands and errors, and the online predictions."""
        out, name = self.out, result.name
        d, p = result.demonstration, result.prediction
        T = len(d)
        log_tissue.log_tissue_frame_3d(
            out, name, result.regions, result.gaussians, result.tissue_frames, result.tissue_scale
        )
        seen = d.tool_visible
        if seen.any():
            rel_xy, rel_angle = result.relative_xy[seen], result.relative_angle[seen]
            log_tool.log_tool_3d(out, name, "observed", d.frame[seen], T, rel_xy, rel_angle)
        log_tool.log_tool_pose(out, name, "predicted", d.frame, T, p.xy, p.angle)
        log_tool.log_predicted_covariance(out, name, d.frame, T, p.xy, p.xy_covariance)
        log_tool.log_frame_predictions(out, name, d.frame, T, p.frame_xy, self._frame_kinds)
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

    def run_finished(self, result: RunResult) -> None:
        """Summary and metrics documents, the model selection's scores; the blueprint if it
        did not go out with the sinks or its task frames are not the model's."""
        self.wait_for_video()
        documents.log_run(self.out, result)
        if result.selection is not None:
            log_model.log_selection(self.out, result.selection)
        kinds = tuple(result.model.task_frames_)
        stale = self._blueprint_kinds is not None and kinds != self._blueprint_kinds
        if not self._blueprint_sent or stale:  # selection may have chosen other task frames
            names = [s.name for s in result.sessions]
            self.rec.send_blueprint(
                make_blueprint(names, frame_kinds=kinds), make_active=True, make_default=True
            )
            self._blueprint_sent = True
        self.rec.flush()
