"""The stages wired together: tracks -> regions -> Gaussians -> reference frames -> tool poses ->
TP-GMM -> GMR prediction -> errors.

The pipeline hands each stage's result to an :class:`Observer` (the rerun logger, or
:class:`NullObserver` to log nothing); it never imports the logging layer itself.
"""

from __future__ import annotations

import itertools
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import NDArray

from tt_viz.depth_stage import GeometrySettings, contact_summary, predict_contact, session_geometry
from tt_viz.evaluate import Errors, holdout_last, session_errors, summarise
from tt_viz.geometry import angle_from_direction
from tt_viz.interaction import Demonstration, PosePrediction, ToolTissueModel, normalised_time
from tt_viz.io.landmarks import Annotation
from tt_viz.io.tracks import ToolPose, Tracks
from tt_viz.online import OnlinePrediction, OnlinePredictor
from tt_viz.selection import ModelSelection, SelectionResult
from tt_viz.session3d import Session3D
from tt_viz.tissue import (
    PROCESS_NOISE_PX2,
    RegionGaussians,
    Regions,
    TissueFrames,
    assign_regions,
    frame_conditioning_summary,
    frame_ranges,
    isotropy_message,
    region_gaussians,
    tissue_frames,
)

if TYPE_CHECKING:
    from tt_viz.geometry.camera import Pinhole
    from tt_viz.io.session import Session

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
    horizons : frames ahead of the online predictions (:mod:`tt_viz.online`), none by default.
    online : settings of the :class:`~tt_viz.online.OnlinePredictor`.
    geometry : the 3D stage's (:mod:`tt_viz.depth_stage`), for sessions with depth.
    """

    test_frames: int | None = None
    n_clusters: int | None = None
    min_region_points: int = 3
    process_noise_px2: float = PROCESS_NOISE_PX2
    horizons: tuple[int, ...] = ()
    online: dict[str, object] = field(default_factory=dict)
    geometry: GeometrySettings = field(default_factory=GeometrySettings)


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
    and its errors. ``geometry`` is the session in 3D (:class:`~tt_viz.session3d.Session3D`,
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
    :class:`tt_viz.selection.ModelSelection`) the selection's table."""

    sessions: tuple[SessionResult, ...]
    model: ToolTissueModel
    metrics: dict[str, object]
    selection: SelectionResult | None = None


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


def _runs(segments: NDArray[np.integer]) -> list[slice]:
    """The runs of equal consecutive labels of ``segments`` (T,) as slices."""
    seg = np.asarray(segments)
    edges = np.concatenate([[0], np.flatnonzero(seg[1:] != seg[:-1]) + 1, [seg.size]])
    return [slice(int(a), int(b)) for a, b in itertools.pairwise(edges)]


def tissue_stage(
    annotation: Annotation,
    tracks: Tracks,
    settings: Settings,
    *,
    session: str | None = None,
    segments: NDArray[np.integer] | None = None,
) -> tuple[Regions, RegionGaussians, TissueFrames]:
    """Regions, per-region Gaussians and the PCA reference frame of one session's tracks.

    Never raises because points are hidden: regions with too few visible points keep their last
    Gaussian (see :func:`tt_viz.tissue.region_gaussians`) and do not turn the reference frame
    (their ``valid`` flags weight the rotation estimate). ``session`` names the session in the
    warnings about a region never valid and about a layout too isotropic for a PCA frame (see
    :func:`frame_conditioning_summary`). With ``segments`` (T,) (e.g. 0 for training frames, 1
    for held-out ones), the Gaussians are made separately in each run of equal labels, so a
    carried Gaussian never crosses a train/test boundary, and the reference frame's axes are
    taken from a frame of the first run (the frame at ``t`` depends on that frame and ``t``
    only), so no earlier frame depends on a later run."""
    regions = assign_regions(annotation, settings.n_clusters)
    idx = regions.landmark_index
    runs = [slice(0, tracks.n_frames)] if segments is None else _runs(segments)
    parts = [
        region_gaussians(
            tracks.xy[run, idx],
            tracks.visible[run, idx],
            regions.labels,
            regions.n_regions,
            min_points=settings.min_region_points,
            process_noise_px2=settings.process_noise_px2,
            names=[f"{session}/{r}" if session else r for r in regions.names],
        )
        for run in runs
    ]
    gaussians = parts[0] if len(parts) == 1 else _concatenate_gaussians(parts)
    candidates = np.zeros(tracks.n_frames, dtype=bool)
    candidates[runs[0]] = True
    frames = tissue_frames(
        gaussians.means, gaussians.covariances, weights=gaussians.valid, candidates=candidates
    )
    summary = frame_conditioning_summary(frames)
    if summary["too_isotropic"]:
        warnings.warn(isotropy_message(session, frames), stacklevel=2)
    return regions, gaussians, frames


def _concatenate_gaussians(parts: Sequence[RegionGaussians]) -> RegionGaussians:
    """Region Gaussians of consecutive runs of frames, joined along time."""
    return RegionGaussians(
        means=np.concatenate([g.means for g in parts]),
        covariances=np.concatenate([g.covariances for g in parts]),
        n_visible=np.concatenate([g.n_visible for g in parts]),
        valid=np.concatenate([g.valid for g in parts]),
        frames_since_valid=np.concatenate([g.frames_since_valid for g in parts]),
        min_visible=parts[0].min_visible,
    )


def tool_pose_from_tracks(annotation: Annotation, tracks: Tracks) -> ToolPose:
    """The tool pose per frame: the tracker's own (``tracks.tool_pose``, from the masks) where
    it has one, else from the tool landmarks.

    From the landmarks, the tool is seen where the tip and at least one shaft landmark are
    visible; the angle is the direction from the centroid of the visible shaft landmarks to the
    tip, the confidence the smaller of the tip's and the visible shaft landmarks' mean
    confidence. Where not seen the pose is NaN: nothing is filled in.
    """
    if tracks.tool_pose is not None:
        return tracks.tool_pose
    tip = annotation.indices("tool_tip")[0]
    shaft = annotation.indices("tool_shaft")
    vis = tracks.visible
    conf = tracks.effective_confidence
    w = vis[:, shaft].astype(np.float64)  # (T, S)
    n = w.sum(axis=1)
    seen = vis[:, tip] & (n >= 1)
    centroid = np.einsum("ts,tsd->td", w, tracks.xy[:, shaft]) / np.maximum(n, 1.0)[:, None]
    angle = angle_from_direction(tracks.xy[:, tip] - centroid)
    shaft_conf = (w * conf[:, shaft]).sum(axis=1) / np.maximum(n, 1.0)
    return ToolPose(
        tip=np.where(seen[:, None], tracks.xy[:, tip], np.nan),
        angle=np.where(seen, angle, np.nan),
        seen=seen,
        confidence=np.where(seen, np.minimum(conf[:, tip], shaft_conf), 0.0),
    )


def tool_stage(
    name: str,
    annotation: Annotation,
    tracks: Tracks,
    frames: TissueFrames,
    region_means: Array | None = None,
) -> Demonstration:
    """The demonstration of one session: times, the observed tool pose (seen flags and
    confidence with it, see :func:`tool_pose_from_tracks`), the tissue frames and the region
    means (T, R, 2) (the origins of the ``"region:j"`` task frames)."""
    pose = tool_pose_from_tracks(annotation, tracks)
    T = tracks.n_frames
    k = np.arange(T)
    return Demonstration(
        name=name,
        frame=k,
        t=normalised_time(k, T),
        tool_xy=pose.tip,
        tool_angle=pose.angle,
        tissue_frames=frames,
        tool_visible=pose.seen,
        tool_confidence=pose.confidence,
        region_means=region_means,
    )


def split_of(n_frames: int, held_out: bool, settings: Settings) -> NDArray[np.bool_]:
    """The test mask (T,) of a session: all frames when held out, else the last
    ``settings.test_frames`` when set, else none."""
    if held_out:
        return np.ones(n_frames, dtype=bool)
    if settings.test_frames:
        return holdout_last(n_frames, settings.test_frames)
    return np.zeros(n_frames, dtype=bool)


def tracking_summary(
    tracks: Tracks,
    regions: Regions,
    gaussians: RegionGaussians,
    tool_seen: NDArray[np.bool_] | None = None,
) -> dict[str, object]:
    """How much of the session was seen: visible fractions, and per region the frames whose
    Gaussian was carried from another frame (too few visible points): their count and inclusive
    ``[start, end]`` ranges; regions never reliable in the session are listed apart. With
    ``tool_seen`` (T,), the share of frames with a tool pose and the ranges without one."""
    vis = tracks.visible
    tissue = regions.landmark_index
    tool = np.setdiff1d(np.arange(vis.shape[1]), tissue)
    g = gaussians
    carried = (~g.valid).sum(axis=0)
    names = regions.names
    seen: dict[str, object] = {}
    if tool_seen is not None:
        seen["tool_seen"] = float(tool_seen.mean())
        seen["tool_unseen_ranges"] = frame_ranges(~tool_seen).tolist()
    return {
        "tissue_visible": float(vis[:, tissue].mean()),
        "tool_visible": float(vis[:, tool].mean()) if tool.size else None,
        **seen,
        "tissue_confidence": float(tracks.effective_confidence[:, tissue].mean()),
        "region_frames_carried": {name: int(n) for name, n in zip(names, carried, strict=True)},
        "region_carried_ranges": {
            name: frame_ranges(~g.valid[:, j]).tolist() for j, name in enumerate(names)
        },
        "region_min_visible": {name: int(n) for name, n in zip(names, g.min_visible, strict=True)},
        "regions_never_valid": [name for name, v in zip(names, g.never_valid, strict=True) if v],
    }


def _check_horizons(horizons: Sequence[int]) -> tuple[int, ...]:
    """Distinct horizons in increasing order; each an integer >= 1."""
    ks = tuple(sorted(set(horizons)))
    if any(not isinstance(k, int | np.integer) or k < 1 for k in ks):
        raise ValueError(f"horizons must be integers >= 1 frame, got {list(horizons)}")
    return tuple(int(k) for k in ks)


def model_settings(model: ToolTissueModel) -> dict[str, object]:
    """The model's parameters as metrics.json's ``model`` block holds them: the task frames as a
    list under the file's key ``frames``."""
    params = model.get_params()
    return {"frames": list(params.pop("task_frames")), **params}


def online_summary(
    results: Sequence[SessionResult],
    offline: dict[str, dict[str, float | int | None]],
    predictor: OnlinePredictor,
) -> dict[str, object]:
    """Metrics ``online``: the predictor's settings and, per horizon (key ``str(K)``), the errors
    per split as :func:`~tt_viz.evaluate.summarise` gives them plus ``frames_fallback`` (frames
    predicted offline: too few poses seen), and ``offline_over_online``: the offline over the
    online mean position error per split (None where either is missing)."""
    horizons = sorted({k for r in results for k in r.online})
    params = predictor.get_params()
    params["rate_bounds"] = list(params["rate_bounds"])
    out: dict[str, object] = {"settings": params, "horizons": {}}
    per: dict[str, object] = {}
    for k in horizons:
        s = summarise({r.name: r.online[k][1] for r in results})
        for split, want in (("train", False), ("test", True)):
            s[split]["frames_fallback"] = int(
                sum(int((r.online[k][0].fallback & (r.test == want)).sum()) for r in results)
            )
        s.pop("position_ratio", None)
        s["test"].pop("position_ratio", None)
        ratio: dict[str, float | None] = {}
        for split in ("train", "test"):
            off, on = offline[split]["position_px"], s[split]["position_px"]
            ratio[split] = float(off / on) if off is not None and on else None
        per[str(k)] = {**s, "offline_over_online": ratio}
    out["horizons"] = per
    return out


def _extrapolated(r: SessionResult) -> list[list[int]]:
    """Inclusive ``[start, end]`` frame ranges where the prediction extrapolated in time."""
    ext = r.prediction.extrapolated
    return [] if ext is None else frame_ranges(ext).tolist()


def prepare_session(
    s: SessionInput,
    settings: Settings,
    *,
    tracker: Tracker | None = None,
    observer: Observer | None = None,
) -> PreparedSession:
    """One session through the model-independent stages: tracks (``s.tracks``, or from
    ``tracker`` within each split), regions, Gaussians, reference frames and the demonstration."""
    obs: Observer = observer if observer is not None else NullObserver()
    obs.session_started(s)
    tracks = s.tracks
    if tracks is None:
        if tracker is None:
            raise ValueError(f"session {s.name!r} has no tracks and no tracker was given")
        known = (
            split_of(s.n_frames, s.held_out, settings).astype(np.intp)
            if s.n_frames is not None
            else None
        )
        tracks = tracker(s, known)
    obs.tracks_ready(s, tracks)
    test = split_of(tracks.n_frames, s.held_out, settings)
    regions, gaussians, frames = tissue_stage(
        s.annotation, tracks, settings, session=s.name, segments=test.astype(np.intp)
    )
    obs.tissue_ready(s, tracks, regions, gaussians, frames)
    demo = tool_stage(s.name, s.annotation, tracks, frames, gaussians.means)
    obs.tool_ready(s, demo)
    return PreparedSession(s.name, s.held_out, tracks, regions, gaussians, frames, demo, test)


def training_demonstrations(prepared: Sequence[PreparedSession]) -> list[Demonstration]:
    """The training frames of each session that has any, in order; ValueError when none has or
    the sessions disagree on the number of tissue regions."""
    n_regions = {p.regions.n_regions for p in prepared}
    if len(n_regions) != 1:
        raise ValueError(f"sessions disagree on the number of tissue regions: {sorted(n_regions)}")
    training = [p.demonstration.subset(~p.test) for p in prepared if (~p.test).any()]
    if not training:
        raise ValueError("no training frames: every session is held out")
    return training


def fit_model(
    training: Sequence[Demonstration],
    model: ToolTissueModel,
    *,
    selection: ModelSelection | None = None,
    progress: ProgressFactory | None = None,
    mapper: Callable = map,
) -> SelectionResult | None:
    """Fit ``model`` on the training demonstrations, after choosing its settings with
    ``selection`` when given (its fold fits and the averaged members' fits go through ``mapper``,
    e.g. a Dask client's); returns the selection's table (None without one)."""
    chosen: SelectionResult | None = None
    if selection is not None:
        chosen = selection.fit(training, mapper=mapper).result_
        model.set_params(**selection.best_params_)
    if progress is None:
        model.fit(training, mapper=mapper)
    else:
        bar = progress("fitting TP-GMM (EM iterations)", int(getattr(model, "max_iter", 0)))
        try:
            model.fit(training, progress=lambda i, ll: bar.update(1), mapper=mapper)
        finally:
            bar.close()
    return chosen


def predict_session(
    p: PreparedSession,
    model: ToolTissueModel,
    horizons: Sequence[int] = (),
    online: OnlinePredictor | None = None,
) -> SessionResult:
    """The fitted model's prediction for one prepared session, its errors, the poses in the
    tissue frame, and the online predictions per horizon (``online`` fitted when any)."""
    d = p.demonstration
    pred = model.predict(d)

    def errors(xy: Array, angle: Array) -> Errors:
        return session_errors(xy, angle, d.tool_xy, d.tool_angle, p.test, seen=d.tool_visible)

    ahead: dict[int, tuple[OnlinePrediction, Errors]] = {}
    for k in horizons:
        assert online is not None
        o = online.predict(d, k)
        ahead[k] = (o, errors(o.pose.xy, o.pose.angle))
    rel_xy, rel_angle = model.tissue_pose(d)
    pred_rel_xy, pred_rel_angle = model.tissue_pose(d, pred.xy, pred.angle)
    return SessionResult(
        **vars(p),
        relative_xy=rel_xy,
        relative_angle=rel_angle,
        tissue_scale=model.tissue_scale(p.tissue_frames),
        prediction=pred,
        errors=errors(pred.xy, pred.angle),
        predicted_relative_xy=pred_rel_xy,
        predicted_relative_angle=pred_rel_angle,
        online=ahead,
    )


def run_metrics(
    results: Sequence[SessionResult],
    model: ToolTissueModel,
    settings: Settings,
    *,
    online: OnlinePredictor | None = None,
    selection: SelectionResult | None = None,
) -> dict[str, object]:
    """metrics.json of a run: the errors over ``results`` (in their order), per session, the
    model, the extrapolation, the settings, online errors and the selection's table."""
    summary = summarise({r.name: r.errors for r in results})
    metrics: dict[str, object] = {
        **summary,
        "sessions": {
            r.name: {
                "held_out": r.held_out,
                "frames": int(r.test.size),
                "test_frames": int(r.test.sum()),
                **{
                    f"{split}_{key}": (float(v[mask].mean()) if mask.any() else None)
                    for split, mask in (
                        ("train", ~r.test & r.errors.scored),
                        ("test", r.test & r.errors.scored),
                    )
                    for key, v in (
                        ("position_px", r.errors.position_px),
                        ("angle_deg", r.errors.angle_deg),
                    )
                },
                **{
                    f"{split}_frames_{what}": int((mask & (r.errors.scored == want)).sum())
                    for split, mask in (("train", ~r.test), ("test", r.test))
                    for what, want in (("scored", True), ("unseen", False))
                },
                "extrapolated_frames": _extrapolated(r),
                "tracking": tracking_summary(
                    r.tracks, r.regions, r.gaussians, r.demonstration.tool_visible
                ),
                "frame_conditioning": frame_conditioning_summary(r.tissue_frames),
                **contact_summary(r),
            }
            for r in results
        },
        "model": {
            **model_settings(model),
            "n_iter": int(model.tpgmm_.n_iter_),
            "converged": bool(model.tpgmm_.converged_),
            "training_frames": model.n_training_frames_,
            "training_frames_unseen": model.n_unseen_frames_,
        },
        "extrapolation": {
            "rule": model.extrapolation,
            "training_time_range": list(model.time_range_),
            "frames": {
                split: int(
                    sum(int((r.prediction.extrapolated & (r.test == want)).sum()) for r in results)
                )
                for split, want in (("train", False), ("test", True))
            },
        },
        "settings": {
            "test_frames": settings.test_frames,
            "n_clusters": settings.n_clusters,
            "min_region_points": settings.min_region_points,
            "process_noise_px2": settings.process_noise_px2,
            "regions": list(results[0].regions.names),
        },
    }
    if online is not None:
        metrics["online"] = online_summary(results, summary, online)
    if selection is not None:
        metrics["model_selection"] = selection.to_dict()
    return metrics


def run_pipeline(
    sessions: Sequence[SessionInput],
    model: ToolTissueModel,
    settings: Settings = Settings(),
    *,
    observer: Observer | None = None,
    tracker: Tracker | None = None,
    progress: ProgressFactory | None = None,
    selection: ModelSelection | None = None,
) -> RunResult:
    """Run every stage on the sessions, fit on the training frames, predict all frames.

    Training frames are all frames of the sessions not ``held_out``, less the last
    ``settings.test_frames`` of each when that is set; EM sees those where the tool was seen.
    Nothing computed for a training frame depends on a held-out frame: region Gaussians are
    carried, and the tracker fills tool landmarks, only within a split. Predictions are made for
    every frame of every session from that session's own tissue frames; errors are scored where
    the tool was seen (``frames_scored`` / ``frames_unseen`` in the metrics). With
    ``settings.horizons``, every frame is also predicted online from the session's tool poses
    ``K`` frames back (:class:`~tt_viz.online.OnlinePredictor`, aligned on the training
    demonstrations), scored alike (metrics ``online``, see :func:`online_summary`).
    ``progress(description, total)``, if given, makes a progress bar for the EM iterations
    (trackers report their own). With ``selection``, the model's components, regularisation and
    task frames are first chosen by it on the training demonstrations (never a test frame) and
    set on ``model``; its table goes into ``metrics["model_selection"]``.
    """
    obs: Observer = observer if observer is not None else NullObserver()
    if not sessions:
        raise ValueError("no sessions given")
    names = [s.name for s in sessions]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ValueError(
            f"two sessions are named {twice[0]}: give each session a name of its own "
            "(SessionInput.name; tt-viz run names folders by the shortest distinct end of "
            "their paths)"
        )
    prepared, lifted = [], []
    for s in sessions:  # each session's 3D stage right after its tool stage
        prepared.append(prepare_session(s, settings, tracker=tracker, observer=obs))
        lifted.append(session_geometry(s, prepared[-1], settings.geometry, obs.geometry_ready))
    training = training_demonstrations(prepared)
    chosen = fit_model(training, model, selection=selection, progress=progress)
    obs.model_fitted(model, training)
    horizons = _check_horizons(settings.horizons)
    online = OnlinePredictor(**settings.online).fit(model, training) if horizons else None
    results = []
    for s, p, g in zip(sessions, prepared, lifted, strict=True):
        result = predict_contact(s, predict_session(p, model, horizons, online), g)
        obs.prediction_ready(result)
        results.append(result)
    metrics = run_metrics(results, model, settings, online=online, selection=chosen)
    run = RunResult(sessions=tuple(results), model=model, metrics=metrics, selection=chosen)
    obs.run_finished(run)
    return run
