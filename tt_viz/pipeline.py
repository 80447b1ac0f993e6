"""The stages wired together: tracks -> regions -> Gaussians -> reference frames -> tool poses ->
TP-GMM -> GMR prediction -> errors, and for a session with depth the 3D stage (the session lifted
to camera space after its tool stage, the predicted contact point after its prediction).

Each stage is a function of its own (:func:`tissue_stage`, :func:`tool_stage`, the cross-session
alignment :func:`shared_layout` / :func:`anchor_session`, :func:`fit_model`,
:func:`predict_session`, :func:`session_geometry` / :func:`predict_contact`), which ``tt-viz
batch`` runs as tasks; :func:`run_pipeline` runs them in order. The pipeline hands each stage's
result to an :class:`Observer` (the rerun logger, or :class:`NullObserver` to log nothing); it never
imports the logging layer itself.
"""

from __future__ import annotations

import itertools
import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from tt_viz.io.landmarks import Annotation
from tt_viz.io.tracks import Tracks
from tt_viz.learn.candidates import SelectionError, SelectionFailure, SelectionResult
from tt_viz.learn.estimator import Demonstration, ToolTissueModel, normalised_time
from tt_viz.learn.evaluate import Errors, holdout_last, session_errors
from tt_viz.learn.online import OnlinePrediction, OnlinePredictor
from tt_viz.learn.selection import ModelSelection, paper_fallback
from tt_viz.metrics import run_metrics
from tt_viz.records import (
    NullObserver,
    Observer,
    PreparedSession,
    ProgressFactory,
    RunResult,
    SessionInput,
    SessionResult,
    Settings,
    Tracker,
)
from tt_viz.tissue.frames import (
    TissueFrames,
    frame_conditioning_summary,
    isotropy_message,
    tissue_frames,
)
from tt_viz.tissue.layout import RegionLayout, fit_layout
from tt_viz.tissue.lift import GeometrySettings, lift_session, surface_points
from tt_viz.tissue.regions import RegionGaussians, Regions, assign_regions, region_gaussians
from tt_viz.tissue.session3d import Session3D
from tt_viz.tracking.tool import tool_pose_from_tracks

__all__ = [
    "anchor_demonstration",
    "anchor_session",
    "corresponding_names",
    "fit_model",
    "observe_prepared",
    "predict_contact",
    "predict_session",
    "prepare_session",
    "run_pipeline",
    "session_geometry",
    "shared_layout",
    "split_of",
    "tissue_stage",
    "tool_stage",
    "training_demonstrations",
]

Array = NDArray[np.float64]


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
    Gaussian (see :func:`tt_viz.tissue.regions.region_gaussians`) and do not turn the reference
    frame (their ``valid`` flags weight the rotation estimate). ``session`` names the session in the
    warnings about a region never valid and about a layout too isotropic for a PCA frame (see
    :func:`frame_conditioning_summary`). With ``segments`` (T,) (e.g. 0 for training frames, 1 for
    held-out ones), the Gaussians are made separately in each run of equal labels, so a carried
    Gaussian never crosses a train/test boundary, and the reference frame's axes are those of the
    session's own layout over the first run's frames (:mod:`tt_viz.tissue.layout`), so no earlier
    frame depends on a later run (:func:`anchor_session` later aligns sessions whose regions
    correspond to one layout shared by them)."""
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
    first = np.zeros(tracks.n_frames, dtype=bool)
    first[runs[0]] = True
    frames = tissue_frames(
        gaussians.means, gaussians.covariances, weights=gaussians.valid, layout_frames=first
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


def tool_stage(
    name: str,
    annotation: Annotation,
    tracks: Tracks,
    frames: TissueFrames,
    region_means: Array | None = None,
    region_valid: NDArray[np.bool_] | None = None,
) -> Demonstration:
    """The demonstration of one session: times, the observed tool pose (seen flags and
    confidence with it, see :func:`~tt_viz.tracking.tool.tool_pose_from_tracks`), the tissue frames,
    the region means (T, R, 2) (the origins of the ``"region:j"`` task frames) and where they were
    measured (T, R)."""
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
        region_valid=region_valid,
    )


def split_of(n_frames: int, held_out: bool, settings: Settings) -> NDArray[np.bool_]:
    """The test mask (T,) of a session: all frames when held out, else the last
    ``settings.test_frames`` when set, else none."""
    if held_out:
        return np.ones(n_frames, dtype=bool)
    if settings.test_frames:
        return holdout_last(n_frames, settings.test_frames)
    return np.zeros(n_frames, dtype=bool)


def _check_horizons(horizons: Sequence[int]) -> tuple[int, ...]:
    """Distinct horizons in increasing order; each an integer >= 1."""
    ks = tuple(sorted(set(horizons)))
    if any(not isinstance(k, int | np.integer) or k < 1 for k in ks):
        raise ValueError(f"horizons must be integers >= 1 frame, got {list(horizons)}")
    return tuple(int(k) for k in ks)


def prepare_session(
    s: SessionInput,
    settings: Settings,
    *,
    tracker: Tracker | None = None,
    observer: Observer | None = None,
) -> PreparedSession:
    """One session through the model-independent stages: tracks (``s.tracks``, or from
    ``tracker`` within each split), regions, Gaussians, the session's own reference frames and
    the demonstration. The observer gets ``session_started`` and ``tracks_ready``; the tissue
    and tool stages are handed to it by :func:`observe_prepared` once the frames are final
    (:func:`anchor_session`)."""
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
    demo = tool_stage(s.name, s.annotation, tracks, frames, gaussians.means, gaussians.valid)
    return PreparedSession(s.name, s.held_out, tracks, regions, gaussians, frames, demo, test)


def observe_prepared(obs: Observer, s: SessionInput, p: PreparedSession) -> None:
    """Hand a prepared session's tissue and tool stages to the observer."""
    obs.tissue_ready(s, p.tracks, p.regions, p.gaussians, p.tissue_frames)
    obs.tool_ready(s, p.demonstration)


def anchor_session(p: PreparedSession, layout: RegionLayout | None) -> PreparedSession:
    """The prepared session with its tissue frames aligned to ``layout`` (the demonstration's
    too); unchanged when ``layout`` is None or does not name this session's regions (expert
    regions of the same names, in the same order)."""
    if layout is None or layout.names != tuple(p.regions.names) or not p.regions.expert.all():
        return p
    g = p.gaussians
    frames = tissue_frames(g.means, g.covariances, weights=g.valid, layout=layout)
    demo = replace(p.demonstration, tissue_frames=frames)
    return replace(p, tissue_frames=frames, demonstration=demo)


# The cross-session stage. The tissue frame's axes come from a layout of the regions
# (tt_viz.tissue.layout). A session's own layout (the Procrustes mean of its frames) makes the
# frame independent of any one frame, but two sessions' own layouts can differ (their tissue
# deforms differently), and then so does the tissue direction their frames' first axes point
# along. Where the regions are the expert's, with the same names in every session, region j is the
# same tissue everywhere: one layout fitted over every training frame of every training session,
# and every session's frames aligned to it, give one tissue direction across sessions (a held-out
# session's frames too, each frame on its own, so causally).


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
    (:func:`tt_viz.tissue.layout.fit_layout`), when their regions correspond (``names``, from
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
) -> SelectionResult | SelectionFailure | None:
    """Fit ``model`` on the training demonstrations, after choosing its settings with
    ``selection`` when given (its fold fits and the averaged members' fits go through ``mapper``,
    e.g. a Dask client's); returns the selection's table (None without one).

    Where the selection cannot score any candidate (too few training frames for its folds, or
    every fold fit failing), the paper's model is fitted instead
    (:func:`~tt_viz.learn.selection.paper_fallback`), with a warning, and the returned
    :class:`~tt_viz.learn.candidates.SelectionFailure` says so."""
    chosen: SelectionResult | SelectionFailure | None = None
    if selection is not None:
        try:
            chosen = selection.fit(training, mapper=mapper).result_
            model.set_params(**selection.best_params_)
        except SelectionError as err:
            fallback = paper_fallback(training, int(getattr(model, "n_components", 8)))
            model.set_params(**fallback.params(), average_frames=())
            chosen = SelectionFailure(str(err), fallback)
            warnings.warn(chosen.table_lines()[0], stacklevel=2)
    if progress is None:
        model.fit(training, mapper=mapper)
    else:
        bar = progress("fitting TP-GMM (EM iterations)", int(getattr(model, "max_iter", 0)))
        try:
            model.fit(training, progress=lambda i, ll: bar.update(1), mapper=mapper)
        finally:
            bar.close()
    return chosen


def _masks(session: SessionInput) -> Iterable[NDArray[np.bool_] | None]:
    return session.iter_masks() if session.iter_masks is not None else itertools.repeat(None)


def session_geometry(
    session: SessionInput,
    prepared: PreparedSession,
    settings: GeometrySettings = GeometrySettings(),  # noqa: B008 (frozen)
    ready: Callable[[SessionInput, Session3D], object] | None = None,
) -> Session3D | None:
    """The 3D stage of one session after its tool stage: :func:`~tt_viz.tissue.lift.lift_session`
    on its depth (handed to ``ready(session, geometry)``, the observer's ``geometry_ready``, when
    made), or None for a session without depth (and, with a warning, one whose regions give no
    3D frame: fewer than three, or never three with depth)."""
    if session.iter_depth is None or session.camera is None:
        return None
    frames = session.iter_frames() if session.iter_frames is not None else itertools.repeat(None)
    try:
        geometry = lift_session(
            session.camera,
            session.iter_depth(),
            _masks(session),
            frames,
            prepared.tracks,
            session.annotation,
            prepared.regions,
            prepared.demonstration.tool_xy,
            prepared.gaussians.valid,
            settings,
        )
    except ValueError as err:
        warnings.warn(f"session {session.name!r}: no 3D view ({err})", stacklevel=2)
        return None
    if ready is not None:
        ready(session, geometry)
    return geometry


def predict_contact(
    session: SessionInput, result: SessionResult, geometry: Session3D | None
) -> SessionResult:
    """``result`` with ``geometry`` (the session's :func:`session_geometry`) and in it
    ``predicted_tip`` (the predicted tip pixel put on the tissue surface: the predicted contact
    point) and ``tip_surface`` (the observed tip pixel put there the same way), from one more
    pass over the depth maps and masks; ``result`` itself for a session without geometry."""
    g = geometry
    if g is None or session.iter_depth is None:
        return result
    xy = np.stack([result.prediction.xy, result.demonstration.tool_xy], axis=1)
    both = surface_points(g.camera, session.iter_depth(), _masks(session), xy)
    g = replace(g, predicted_tip=both[:, 0], tip_surface=both[:, 1])
    return replace(result, geometry=g)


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


def run_pipeline(
    sessions: Sequence[SessionInput],
    model: ToolTissueModel,
    settings: Settings = Settings(),  # noqa: B008 (frozen)
    *,
    observer: Observer | None = None,
    tracker: Tracker | None = None,
    progress: ProgressFactory | None = None,
    selection: ModelSelection | None = None,
    mapper: Callable = map,
) -> RunResult:
    """Run every stage on the sessions, fit on the training frames, predict all frames.

    Where every session's regions are the expert's with the same names, the tissue frames of
    all sessions are aligned to one layout of the regions, fitted over every training frame of
    every training session (:func:`shared_layout`), so that the frame means the same tissue
    direction in each; otherwise each session's frames come from its own layout.

    Training frames are all frames of the sessions not ``held_out``, less the last
    ``settings.test_frames`` of each when that is set; EM sees those where the tool was seen.
    Nothing computed for a training frame depends on a held-out frame: region Gaussians are
    carried, and the tracker fills tool landmarks, only within a split. Predictions are made for
    every frame of every session from that session's own tissue frames; errors are scored where
    the tool was seen (``frames_scored`` / ``frames_unseen`` in the metrics). With
    ``settings.horizons``, every frame is also predicted online from the session's tool poses
    ``K`` frames back (:class:`~tt_viz.learn.online.OnlinePredictor`, aligned on the training
    demonstrations), scored alike (metrics ``online``, see :func:`online_summary`).
    ``progress(description, total)``, if given, makes a progress bar for the EM iterations
    (trackers report their own). With ``selection``, the model's components, regularisation and
    task frames are first chosen by it on the training demonstrations (never a test frame) and
    set on ``model``; its table goes into ``metrics["model_selection"]``. The selection's fits
    and the averaged members' go through ``mapper`` (:func:`fit_model`).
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
    for s in sessions:  # each session's 3D stage right after its tracks
        prepared.append(prepare_session(s, settings, tracker=tracker, observer=obs))
        lifted.append(session_geometry(s, prepared[-1], settings.geometry))
    names = corresponding_names([p.regions for p in prepared if (~p.test).any()])
    layout = shared_layout(training_demonstrations(prepared), names)
    prepared = [anchor_session(p, layout) for p in prepared]
    for s, p, g in zip(sessions, prepared, lifted, strict=True):
        observe_prepared(obs, s, p)
        if g is not None:
            obs.geometry_ready(s, g)
    training = training_demonstrations(prepared)
    chosen = fit_model(training, model, selection=selection, progress=progress, mapper=mapper)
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
