"""The records the pipeline's stages hand on, and the observer that receives them: one
module below the stages, so that the stages, the metrics, the logging layer and the batch share
one definition of each.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import NDArray

from tt_viz.io.landmarks import Annotation
from tt_viz.io.tracks import Tracks
from tt_viz.learn.candidates import SelectionFailure, SelectionResult
from tt_viz.learn.estimator import Demonstration, PosePrediction, ToolTissueModel
from tt_viz.learn.evaluate import Errors
from tt_viz.learn.online import OnlinePrediction
from tt_viz.tissue.frames import TissueFrames
from tt_viz.tissue.lift import GeometrySettings
from tt_viz.tissue.regions import PROCESS_NOISE_PX2, RegionGaussians, Regions
from tt_viz.tissue.session3d import Session3D

if TYPE_CHECKING:
    from tt_viz.geometry.camera import Pinhole
    from tt_viz.io.session import Session

__all__ = [
    "Echo",
    "NullObserver",
    "Observer",
    "PreparedSession",
    "ProgressBar",
    "ProgressFactory",
    "RunResult",
    "SessionInput",
    "SessionResult",
    "Settings",
    "Tracker",
]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class SessionInput:
    """One session handed to the pipeline.

    Attributes
    ----------
    name : session name.
    annotation : its landmarks.json.
    tracks : tracks ordered like ``annotation.ids``, or None to track them with ``tracker``.
    image_size : (width, height) in pixels.
    held_out : True for a cross-session test session.
    iter_frames : returns an iterator over the RGB frames (H, W, 3) uint8, in order, or None.
    iter_masks : returns an iterator over the tool masks (H, W) bool, or None without masks.
    fps : frame rate of the video, for the recording's time axis.
    n_frames : number of frames (needed by a tracker when ``tracks`` is None; taken from the
        tracks when they are given, and must agree with them).
    iter_depth : returns an iterator over the depth maps (H, W) float32 (NaN: no depth), or None
        without depth.
    camera : the camera the depth maps are lifted with, or None without depth.
    """

    name: str
    annotation: Annotation
    tracks: Tracks | None
    image_size: tuple[int, int]
    held_out: bool = False
    iter_frames: Callable[[], Iterator[NDArray[np.uint8]]] | None = None
    iter_masks: Callable[[], Iterator[NDArray[np.bool_]]] | None = None
    fps: float = 25.0
    n_frames: int | None = None
    iter_depth: Callable[[], Iterator[NDArray[np.float32]]] | None = None
    camera: Pinhole | None = None

    def __post_init__(self) -> None:
        # One frame count: the tracks' where they are given, checked against the video's.
        if self.tracks is None:
            return
        if self.n_frames is None:
            object.__setattr__(self, "n_frames", self.tracks.n_frames)
        elif self.n_frames != self.tracks.n_frames:
            raise ValueError(
                f"session {self.name!r}: the tracks have {self.tracks.n_frames} frames, the "
                f"session has {self.n_frames}"
            )

    @classmethod
    def from_session(
        cls, session: Session, *, held_out: bool = False, tracks: Tracks | None = None
    ) -> SessionInput:
        """A session folder on disk (frames and masks read lazily); ``tracks`` None: track it."""
        return cls(
            name=session.name,
            annotation=session.annotation,
            tracks=tracks,
            image_size=session.size,
            held_out=held_out,
            iter_frames=session.iter_frames,
            iter_masks=session.iter_masks if session.mask_paths is not None else None,
            fps=session.fps,
            n_frames=session.n_frames,
            iter_depth=session.iter_depth if session.has_depth else None,
            camera=session.camera.intrinsics if session.has_depth else None,
        )


@dataclass(frozen=True)
class Settings:
    """Pipeline settings (the model's own are in :class:`ToolTissueModel`).

    Attributes
    ----------
    test_frames : hold out the last N frames of each training session (paper protocol), or None.
    n_clusters : automatic regions for tissue landmarks without an expert cluster.
    min_region_points : fewest visible points for a region's Gaussian at a frame (lowered to the
        region's landmark count for smaller regions, never below 2).
    process_noise_px2 : growth of a carried region Gaussian's covariance, px^2 per frame.
    horizons : frames ahead of the online predictions (:mod:`tt_viz.learn.online`), none by default.
    online : settings of the :class:`~tt_viz.learn.online.OnlinePredictor`.
    geometry : the 3D stage's (:mod:`tt_viz.tissue.lift`), for sessions with depth.
    seed : the seed the sessions were made from (``tt-viz demo``), for the metrics' record;
        None for sessions read from disk.
    """

    test_frames: int | None = None
    n_clusters: int | None = None
    min_region_points: int = 3
    process_noise_px2: float = PROCESS_NOISE_PX2
    horizons: tuple[int, ...] = ()
    online: dict[str, object] = field(default_factory=dict)
    geometry: GeometrySettings = field(default_factory=GeometrySettings)
    seed: int | None = None


@dataclass(frozen=True)
class PreparedSession:
    """A session through the model-independent stages: tracks, tissue regions and their
    Gaussians, the tissue reference frames, the model's inputs and the test mask (T,)."""

    name: str
    held_out: bool
    tracks: Tracks
    regions: Regions
    gaussians: RegionGaussians
    tissue_frames: TissueFrames
    demonstration: Demonstration
    test: NDArray[np.bool_]


@dataclass(frozen=True)
class SessionResult(PreparedSession):
    """Everything computed for one session: its :class:`PreparedSession` and what the fitted
    model made of it.

    ``relative_xy`` (T, 2) / ``relative_angle`` (T,) are the observed tool pose in the tissue
    frame as the fitted model measures it (:meth:`ToolTissueModel.tissue_pose`: scaled with the
    model's ``scale``; NaN where the tool was not seen), ``tissue_scale`` (T,) that frame's
    scale, and ``predicted_relative_xy`` / ``predicted_relative_angle`` the prediction in the
    same frame. ``online`` maps each horizon of ``Settings.horizons`` to the online prediction
    and its errors. ``geometry`` is the session in 3D (:class:`~tt_viz.tissue.session3d.Session3D`,
    with the predicted contact point) for sessions with depth, else None.
    """

    relative_xy: Array
    relative_angle: Array
    tissue_scale: Array
    prediction: PosePrediction
    errors: Errors
    predicted_relative_xy: Array
    predicted_relative_angle: Array
    online: dict[int, tuple[OnlinePrediction, Errors]] = field(default_factory=dict)
    geometry: Session3D | None = None


@dataclass(frozen=True)
class RunResult:
    """The sessions' results, the fitted model, the metrics and (when the model was chosen by
    :class:`tt_viz.learn.selection.ModelSelection`) the selection's table."""

    sessions: tuple[SessionResult, ...]
    model: ToolTissueModel
    metrics: dict[str, object]
    selection: SelectionResult | SelectionFailure | None = None


class Observer:
    """Receives each stage's result as it is computed; this base class does nothing with them.

    Loggers subclass it and override the stages they draw (:class:`NullObserver` is this class
    under the name that says so). Each event carries what its stage made, nothing computed
    later: what depends on the fitted model (the pose in the model's tissue frame, that frame's
    scale) arrives with :meth:`prediction_ready`, since model selection may change the frame.
    """

    def session_started(self, session: SessionInput) -> None:
        """A session's inputs, before tracking."""

    def tracks_ready(self, session: SessionInput, tracks: Tracks) -> None:
        """The session's landmark tracks."""

    def tissue_ready(
        self,
        session: SessionInput,
        tracks: Tracks,
        regions: Regions,
        gaussians: RegionGaussians,
        tissue_frames: TissueFrames,
    ) -> None:
        """The session's tissue regions (with the tracks they group), their Gaussians per frame
        and the tissue reference frames."""

    def tool_ready(self, session: SessionInput, demonstration: Demonstration) -> None:
        """The model's inputs: times and the observed tool pose in the image."""

    def geometry_ready(self, session: SessionInput, geometry: Session3D) -> None:
        """A session with depth lifted to 3D (after its tool stage; without the prediction)."""

    def model_fitted(self, model: ToolTissueModel, training: Sequence[Demonstration]) -> None:
        """The model fitted on the training demonstrations."""

    def prediction_ready(self, result: SessionResult) -> None:
        """A session's predictions and errors."""

    def run_finished(self, result: RunResult) -> None:
        """Every session, the model and the metrics."""


class NullObserver(Observer):
    """Logs nothing."""


Tracker = Callable[[SessionInput, "NDArray[np.intp] | None"], Tracks]
"""Tracks a session: ``tracker(session, segments)``, ``segments`` (T,) labelling each frame's
split (0 train, 1 test; None when the frame count is unknown before tracking) so that anything
the tracker fills in stays within a split."""


class ProgressBar(Protocol):
    """What :func:`run_pipeline` needs of a progress bar (tqdm has it)."""

    def update(self, n: int = 1) -> object: ...
    def close(self) -> None: ...


ProgressFactory = Callable[[str, int], ProgressBar]
"""Makes a progress bar: ``progress(description, total)``."""

Echo = Callable[[str], object]
"""Where a line of text goes (the command line's: status lines to stderr, the summary to stdout)."""
