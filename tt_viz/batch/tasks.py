"""The functions a batch's Dask tasks run, one stage each; plain functions of picklable values
(no Dask here, but for the fold fits' client inside :func:`fit_task`).

Bad input (what ``tt-viz run`` stops on with a one-line error) comes back as a :class:`Failure`,
so one bad session does not stop the others; anything else raises, and Dask retries the task.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

from tt_viz.batch import keys
from tt_viz.batch.outputs import (
    commit_session,
    is_complete,
    load_cached,
    session_dir,
    store_cached,
)
from tt_viz.batch.sources import BatchOptions, SessionSpec
from tt_viz.batch.video import FramesTee
from tt_viz.io.errors import InputError
from tt_viz.io.session import Session, load_session
from tt_viz.io.tracks import write_tracks
from tt_viz.learn.candidates import SelectionFailure, SelectionResult
from tt_viz.learn.choices import model_and_selection
from tt_viz.learn.estimator import Demonstration, ToolTissueModel
from tt_viz.learn.online import OnlinePredictor
from tt_viz.metrics import run_metrics
from tt_viz.pipeline import (
    anchor_demonstration,
    anchor_session,
    corresponding_names,
    fit_model,
    predict_contact,
    predict_session,
    prepare_session,
    session_geometry,
    shared_layout,
    training_demonstrations,
)
from tt_viz.records import PreparedSession, RunResult, SessionInput, SessionResult
from tt_viz.report import write_run_outputs
from tt_viz.tissue.layout import RegionLayout
from tt_viz.tissue.regions import Regions
from tt_viz.tissue.session3d import Session3D

__all__ = [
    "BAD_INPUT",
    "Failure",
    "Fitted",
    "Prepared",
    "Recorded",
    "Status",
    "Training",
    "fit_task",
    "key_task",
    "open_session",
    "predict_task",
    "prepare_task",
    "record_task",
    "session_key",
    "session_metrics",
    "status",
    "training_task",
]


BAD_INPUT = (InputError, ValueError)


@dataclass(frozen=True)
class Failure:
    """A session (or the model) that could not be made: its name and the one-line error."""

    name: str
    message: str


@dataclass(frozen=True)
class Prepared:
    """A prepared session with its input key; ``computed`` False when read from the cache;
    the warnings its stages gave; its frames as an H.264 MP4 (None where encoding failed: the
    record task then stores them as ``tt-viz run`` does on failure)."""

    prepared: PreparedSession
    key: str
    computed: bool
    warnings: tuple[str, ...] = ()
    video: bytes | None = None
    geometry: Session3D | None = None


@dataclass(frozen=True)
class Fitted:
    """The fitted model, its selection's table, the online predictor (with horizons), the model
    key, the training sessions ``(name, input key)`` it was fitted on, and the regions' layout
    shared by the sessions whose regions correspond (None: each session keeps its own)."""

    model: ToolTissueModel
    selection: SelectionResult | SelectionFailure | None
    online: OnlinePredictor | None
    key: str
    training: tuple[tuple[str, str], ...]
    n_regions: int
    layout: RegionLayout | None = None


@dataclass(frozen=True)
class Recorded:
    """A session's outputs as written: its name and files; ``computed`` False when skipped."""

    name: str
    files: tuple[str, ...] = field(default=())
    computed: bool = True


def open_session(spec: SessionSpec, options: BatchOptions) -> Session:
    """The session folder, validated as ``tt-viz run`` validates it."""
    s = load_session(spec.path, video=spec.video, crop=spec.crop, depth_scale=options.depth_scale)
    t = options.test_frames
    if t is not None and not spec.held_out and t >= s.n_frames:
        raise InputError(
            f"{spec.path}: --test-frames {t} needs more frames than the session's {s.n_frames}"
        )
    if options.use_tracks and s.tracks_path is None:
        raise InputError(f"{spec.path / 'tracks.npz'}: not found (--use-tracks)")
    return s


def session_key(spec: SessionSpec, options: BatchOptions, session: Session) -> str:
    """The input key of ``session`` opened from ``spec`` (hashing its files)."""
    files = keys.session_files(session, options.use_tracks)
    settings = {**options.prepare_fingerprint(), "crop": spec.crop}
    return keys.input_key(spec.name, spec.held_out, files, settings)


def key_task(spec: SessionSpec, options: BatchOptions) -> str | Failure:
    """The session's input key (:func:`tt_viz.batch.keys.input_key`)."""
    try:
        return session_key(spec, options, open_session(spec, options))
    except (*BAD_INPUT, OSError) as err:
        return Failure(spec.name, str(err))


def _session_input(spec: SessionSpec, options: BatchOptions, s: Session) -> SessionInput:
    tracks = s.read_tracks() if options.use_tracks else None
    return SessionInput.from_session(s, held_out=spec.held_out, tracks=tracks)


def _track(session: SessionInput, segments) -> object:
    from tt_viz.tracking import track_landmarks

    if session.iter_frames is None or session.n_frames is None:
        raise ValueError(f"session {session.name!r} has no frames to track")
    return track_landmarks(
        session.annotation,
        session.iter_frames,
        session.n_frames,
        session.iter_masks,
        segments=segments,
    )


def prepare_task(
    spec: SessionSpec, options: BatchOptions, key: str | None, out: Path, force: bool
) -> Prepared | Failure:
    """Tracks, regions, frames and the demonstration of one session (frames streamed from
    disk); read from ``prepared.pkl`` when it was made under ``key`` (unless ``force``). With
    ``key`` None (a session new to ``out``) its files are hashed here, on a thread beside the
    tracking, for the key the result is stored under."""
    cache = session_dir(out, spec.name) / "prepared.pkl"
    hit = None if force or key is None else load_cached(cache, key)
    if isinstance(hit, tuple) and len(hit) == 3:  # (prepared session, video, 3D)
        return Prepared(hit[0], key, False, video=hit[1], geometry=hit[2])
    try:
        with warnings.catch_warnings(record=True) as caught, ThreadPoolExecutor(2) as pool:
            warnings.simplefilter("always")
            session = open_session(spec, options)
            hashed = None if key is not None else pool.submit(session_key, spec, options, session)
            s = _session_input(spec, options, session)
            # the video is encoded on a thread, from the frames as the tracker reads them
            tee = FramesTee(s.iter_frames, s.fps, pool) if s.iter_frames is not None else None
            try:
                prepared = prepare_session(
                    s if tee is None else replace(s, iter_frames=tee.frames),
                    options.settings(),
                    tracker=None if options.use_tracks else _track,
                )
            except BaseException:
                if tee is not None:
                    tee.finish(ok=False)
                raise
            encoded = None if tee is None else tee.result()
            geometry = session_geometry(s, prepared, options.settings().geometry)
            key = key if hashed is None else _hashed(hashed)
    except BAD_INPUT as err:
        return Failure(spec.name, str(err))
    store_cached(cache, key, (prepared, encoded, geometry))
    noted = tuple(dict.fromkeys(str(w.message) for w in caught))
    return Prepared(prepared, key, True, noted, encoded, geometry)


@dataclass(frozen=True)
class Status:
    """A small summary of a task's result for the client: the ``error`` (None when it
    worked); of a prepared session its number of tissue regions, warnings and input key;
    whether it was ``computed`` (not read from a cache or skipped)."""

    error: str | None
    n_regions: int | None = None
    computed: bool = True
    warnings: tuple[str, ...] = ()
    key: str | None = None


def _hashed(future: Future[str]) -> str:
    """A key hashed on a thread; a file that cannot be read is bad input, as in
    :func:`key_task`."""
    try:
        return future.result()
    except OSError as err:
        raise InputError(str(err)) from None


def status(item: object) -> Status:
    """The :class:`Status` of a task's result."""
    if isinstance(item, Failure):
        return Status(item.message)
    if isinstance(item, Prepared):
        p = item.prepared
        return Status(None, p.regions.n_regions, item.computed, item.warnings, item.key)
    return Status(None, computed=bool(getattr(item, "computed", True)))


def _dask_mapper() -> Callable:
    """A ``map`` whose calls run as tasks on the cluster this task runs on, or the builtin map
    outside a Dask worker and on a cluster of one thread (where the tasks could only run one
    after another, here, after a round trip each through the scheduler)."""
    try:
        from distributed import get_client, get_worker, worker_client

        get_worker()
    except (ImportError, ValueError):
        return map
    if sum(get_client().nthreads().values()) <= 1:
        return map

    def mapper(fn: Callable, jobs: Sequence[object]) -> list[object]:
        jobs = list(jobs)
        with worker_client() as client:
            # Each demonstration goes to every worker once (fresh keys per stage), not once per
            # job that uses it. A fold's job needs all demonstrations but one, so every worker
            # that runs one fetches them anyway; sent up front, they do not tie the jobs to this
            # worker, which left another idle until Dask's work stealing moved some (a second
            # or more of a 15 s selection on 2 workers; Dask's task stream).
            demos = {id(d): d for job in jobs for d in _demonstrations(job)}
            scattered = client.scatter(list(demos.values()), hash=False, broadcast=True)
            futures = dict(zip(demos, scattered, strict=True))
            refs = [_replaced(job, futures) for job in jobs]
            return client.gather(client.map(fn, refs, pure=False, retries=2))

    return mapper


def _demonstrations(item: object) -> Iterator[Demonstration]:
    """The demonstrations in ``item`` and the tuples and lists inside it."""
    if isinstance(item, Demonstration):
        yield item
    elif isinstance(item, tuple | list):
        for x in item:
            yield from _demonstrations(x)


def _replaced(item: object, futures: dict[int, object]) -> object:
    """``item`` with each demonstration in it (and its tuples and lists) replaced by its
    future; Dask hands the task the demonstration itself."""
    if isinstance(item, Demonstration):
        return futures[id(item)]
    if isinstance(item, tuple | list):
        return type(item)(_replaced(x, futures) for x in item)
    return item


@dataclass(frozen=True)
class Training:
    """What the fit needs of a training session: its training frames' demonstration (None
    when it has none: all its frames held out), its name, input key and region count; not its
    tracks, so that the fit task's memory grows with the frames only, not the landmarks."""

    name: str
    key: str
    demonstration: Demonstration | None
    n_regions: int
    regions: Regions | None = None


def training_task(prepared: Prepared) -> Training:
    """A prepared training session's share of the fit (see :class:`Training`)."""
    p = prepared.prepared
    try:
        (demo,) = training_demonstrations([p])
    except ValueError:  # no training frames in this session
        demo = None
    return Training(p.name, prepared.key, demo, p.regions.n_regions, p.regions)


def fit_task(
    training: Sequence[Training], options: BatchOptions, key: str, parallel: bool = True
) -> Fitted | Failure:
    """Model selection (each fold fit a task of its own with ``parallel``) and the fit on the
    training sessions' training frames, in the order given, as ``tt-viz run`` fits them (their
    frames first aligned to the layout they share where their regions correspond)."""
    demos = [t.demonstration for t in training if t.demonstration is not None]
    names = corresponding_names([t.regions for t in training if t.regions is not None])
    if any(t.regions is None for t in training):
        names = None
    model, selection = model_and_selection(
        options.n_components,
        options.task_frames,
        options.scale,
        options.select,
        options.average,
        options.no_average,
    )
    try:
        if not demos:
            raise ValueError("no training frames: every session is held out")
        layout = shared_layout(demos, names)
        demos = [anchor_demonstration(d, layout) for d in demos]
        chosen = fit_model(
            demos, model, selection=selection, mapper=_dask_mapper() if parallel else map
        )
        settings = options.settings()
        online = OnlinePredictor(**settings.online).fit(model, demos) if options.horizons else None
    except BAD_INPUT as err:
        return Failure("model", str(err))
    pairs = tuple((t.name, t.key) for t in training)
    return Fitted(model, chosen, online, key, pairs, training[0].n_regions, layout)


def predict_task(
    prepared: Prepared, fitted: Fitted, options: BatchOptions, spec: SessionSpec | None = None
) -> SessionResult | Failure:
    """The fitted model's predictions and errors for one session (with depth, and ``spec`` to
    read its depth maps again, the predicted contact point: ``SessionResult.geometry``)."""
    p = prepared.prepared
    if p.regions.n_regions != fitted.n_regions:
        return Failure(
            p.name,
            f"session {p.name!r} has {p.regions.n_regions} tissue regions, the model's "
            f"training sessions {fitted.n_regions}",
        )
    try:
        p = anchor_session(p, fitted.layout)
        result = predict_session(
            p, fitted.model, tuple(sorted(set(options.horizons))), fitted.online
        )
        if prepared.geometry is None or spec is None:
            return result
        s = _session_input(spec, options, open_session(spec, options))
        return predict_contact(s, result, prepared.geometry)
    except BAD_INPUT as err:
        return Failure(p.name, str(err))


def session_metrics(result: SessionResult, fitted: Fitted, options: BatchOptions) -> dict:
    """The session's own metrics.json (as ``tt-viz run`` on it alone would score it)."""
    return run_metrics(
        [result], fitted.model, options.settings(), online=fitted.online, selection=fitted.selection
    )


def record_task(
    spec: SessionSpec,
    options: BatchOptions,
    result: SessionResult,
    fitted: Fitted,
    input_key: str,
    out: Path,
    prepared: Prepared | None = None,
) -> Recorded | Failure:
    """Write the session's outputs (see :mod:`tt_viz.batch.outputs`), with its recording (the
    video ``prepared`` encoded, else the frames encoded here); nothing when they are already
    complete and current."""
    from tt_viz.viz.log_batch import record_session

    folder = session_dir(out, spec.name)
    key = keys.output_key(input_key, fitted.key, options.horizons)
    if is_complete(folder, key):  # a rerun of a task whose first run finished its writing
        return Recorded(spec.name, computed=False)
    metrics = session_metrics(result, fitted, options)

    def write(tmp: Path) -> None:
        run = RunResult((result,), fitted.model, metrics, fitted.selection)
        write_run_outputs(tmp, run, tracks=False)
        write_tracks(tmp / "tracks.npz", result.tracks)
        store_cached(tmp / "result.pkl", key, result)
        s = SessionInput.from_session(
            open_session(spec, options), held_out=spec.held_out, tracks=result.tracks
        )
        video = prepared.video if prepared is not None else None
        record_session(
            tmp / "recording.rrd", s, result, fitted.model, metrics, fitted.selection, video
        )

    info = {"output": key, "input": input_key, "model": fitted.key}
    try:
        files = commit_session(folder, info, write)
    except BAD_INPUT as err:
        return Failure(spec.name, str(err))
    return Recorded(spec.name, tuple(files))
