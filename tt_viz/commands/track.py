"""What ``tt-viz track`` does: the tissue half of the pipeline on one session, no tool needed.

The session's landmarks are tracked through its frames, its tissue landmarks grouped into regions
(the expert's clusters, or KMeans for unlabelled points), a Gaussian fitted per region and frame,
and the tissue reference frame built from them; the output folder receives the tracks
(``tracks/<session>.npz``), the tissue summary (``tissue.json``) and the recording
(``recording.rrd``), all at once, so a failed run leaves the folder as it was. Click-free:
:mod:`tt_viz.cli` parses the options and calls :func:`execute_track`.

The tissue summary mirrors ``metrics.json``'s per-session block: ``tissue_only`` (True),
``sessions/<s>`` with ``frames``, ``image_size``, ``crop``, ``landmarks``, ``regions``,
``tracking`` (:func:`tt_viz.metrics.tracking_summary`), ``frame_conditioning``
(:func:`tt_viz.tissue.frames.frame_conditioning_summary`) and ``reference_frame`` (how far the frame
moved and turned), then ``tracker`` and ``settings``.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tt_viz.commands.progress import landmark_tracker
from tt_viz.commands.run import recorded_run
from tt_viz.io.atomic import atomic_write_text
from tt_viz.io.errors import InputError
from tt_viz.io.frames import Crop, CroppedFrames
from tt_viz.io.outputs import metrics_json
from tt_viz.io.session import load_session
from tt_viz.io.tracks import Tracks, write_tracks
from tt_viz.metrics import tracking_summary
from tt_viz.pipeline import tissue_stage
from tt_viz.records import Echo, Observer, SessionInput, Settings
from tt_viz.report import TISSUE_SUMMARY_FILE, tissue_summary_lines, tissue_summary_text
from tt_viz.tissue.frames import TissueFrames, frame_conditioning_summary
from tt_viz.tissue.regions import RegionGaussians, Regions
from tt_viz.tracking.base import PointTracker
from tt_viz.tracking.choice import Tracking

__all__ = [
    "TissueRun",
    "execute_track",
    "load_tissue_session",
    "reference_motion",
    "tissue_summary",
    "track_tissue",
]


@dataclass(frozen=True)
class TissueRun:
    """One session through the tissue stages: its tracks, regions, region Gaussians, tissue
    reference frames and the tissue summary (see the module docstring)."""

    name: str
    tracks: Tracks
    regions: Regions
    gaussians: RegionGaussians
    tissue_frames: TissueFrames
    summary: dict[str, Any]


def load_tissue_session(
    path: Path,
    *,
    video: Path | None = None,
    crop: str | None = None,
    n_clusters: int | None = None,
) -> tuple[SessionInput, Crop | None]:
    """A session folder for the tissue stages: ``landmarks.json`` may hold tissue landmarks
    only, in the coordinates of the frames cropped by ``crop`` (see
    :meth:`tt_viz.io.frames.Crop.parse`); returns the session and its crop.

    Raises
    ------
    InputError
        For a bad session, crop or annotation, or tissue landmarks without a ``cluster`` when
        ``n_clusters`` is None.
    """
    s = load_session(path, video=video, crop=crop, require_tool=False)
    unlabelled = sum(lm.role == "tissue" and lm.cluster is None for lm in s.annotation.landmarks)
    if unlabelled and n_clusters is None:
        raise InputError(
            f"{s.path / 'landmarks.json'}: {unlabelled} tissue landmarks have no 'cluster'; "
            "give the number of automatic regions (--clusters K)"
        )
    cut = s.frames.crop if isinstance(s.frames, CroppedFrames) else None
    return SessionInput.from_session(s), cut


def reference_motion(frames: TissueFrames) -> dict[str, float]:
    """How the tissue frame moved over the session: ``moved_px`` (its origin's displacement from
    the first to the last frame), ``path_px`` (the length of the origin's path) and
    ``turned_deg`` (the range of its unwrapped angle)."""
    origin = frames.origin
    steps = np.linalg.norm(np.diff(origin, axis=0), axis=1)
    return {
        "moved_px": float(np.linalg.norm(origin[-1] - origin[0])),
        "path_px": float(steps.sum()),
        "turned_deg": float(np.degrees(np.ptp(np.unwrap(frames.angle)))),
    }


def tissue_summary(
    session: SessionInput,
    tracks: Tracks,
    regions: Regions,
    gaussians: RegionGaussians,
    frames: TissueFrames,
    settings: Settings,
    *,
    crop: Crop | None = None,
    tracker: dict[str, object] | None = None,
) -> dict[str, Any]:
    """The tissue summary of one session (see the module docstring); ``crop`` the rectangle of
    the source frames the session's frames were cut from, ``tracker`` a description of the
    point tracker (default: LK)."""
    roles = session.annotation.roles
    labels = regions.labels
    block = {
        "frames": int(tracks.n_frames),
        "image_size": list(session.image_size),
        "crop": None if crop is None else [crop.x, crop.y, crop.width, crop.height],
        "landmarks": {
            "tissue": int((roles == "tissue").sum()),
            "tool": int((roles != "tissue").sum()),
            "annotated_frame": int(session.annotation.frame),
        },
        "regions": {n: int((labels == r).sum()) for r, n in enumerate(regions.names)},
        "tracking": tracking_summary(tracks, regions, gaussians),
        "frame_conditioning": frame_conditioning_summary(frames),
        "reference_frame": reference_motion(frames),
    }
    return {
        "tissue_only": True,
        "sessions": {session.name: block},
        "tracker": tracker if tracker is not None else {"name": "lk"},
        "settings": {
            "n_clusters": settings.n_clusters,
            "min_region_points": settings.min_region_points,
            "process_noise_px2": settings.process_noise_px2,
            "regions": list(regions.names),
        },
    }


def _tissue_tracker(quiet: bool, point_tracker: PointTracker | None) -> Callable[..., Tracks]:
    """Tracks a session whose annotation has tissue landmarks only, its masks (if any) marking
    the occluder; with tool landmarks, :func:`tt_viz.commands.progress.landmark_tracker` places
    them."""
    from tqdm import tqdm

    from tt_viz.tracking.lk import LKTracker

    with_tool = landmark_tracker(quiet, point_tracker)

    def track(session: SessionInput) -> Tracks:
        ann = session.annotation
        if (ann.roles != "tissue").any() or session.iter_masks is None:
            return with_tool(session, None)
        assert session.iter_frames is not None and session.n_frames is not None
        tracker = point_tracker if point_tracker is not None else LKTracker()
        with tqdm(
            total=session.n_frames,
            desc=f"tracking {session.name}",
            unit="frame",
            file=sys.stderr,
            disable=quiet,
            leave=False,
        ) as bar:
            res = tracker.track(
                session.iter_frames, session.n_frames, ann.xy, ann.frame, session.iter_masks, bar
            )
        conf = None if res.confidence is None else np.clip(np.nan_to_num(res.confidence), 0, 1)
        return Tracks(xy=res.xy, visible=res.visible, ids=ann.ids, confidence=conf).validate(
            "tracking"
        )

    return track


def track_tissue(
    session: SessionInput,
    settings: Settings,
    *,
    observer: Observer | None = None,
    track: Callable[[SessionInput], Tracks] | None = None,
    crop: Crop | None = None,
    tracker_info: dict[str, object] | None = None,
) -> TissueRun:
    """The tissue stages of one session, each result handed to ``observer``.

    ``session.tracks`` are used when given, else ``track(session)`` makes them.

    Raises
    ------
    ValueError
        With neither tracks nor ``track``, or for regions that cannot be formed.
    """
    obs = observer if observer is not None else Observer()
    obs.session_started(session)
    tracks = session.tracks
    if tracks is None:
        if track is None:
            raise ValueError(f"session {session.name!r} has no tracks and no tracker was given")
        tracks = track(session)
    obs.tracks_ready(session, tracks)
    regions, gaussians, frames = tissue_stage(
        session.annotation, tracks, settings, session=session.name
    )
    obs.tissue_ready(session, tracks, regions, gaussians, frames)
    summary = tissue_summary(
        session, tracks, regions, gaussians, frames, settings, crop=crop, tracker=tracker_info
    )
    return TissueRun(session.name, tracks, regions, gaussians, frames, summary)


def execute_track(
    session: SessionInput,
    settings: Settings,
    out: Path,
    save: Path | None = None,
    spawn: bool = False,
    connect: str | None = None,
    echo: Echo = print,
    quiet: bool = False,
    tracking: Tracking | None = None,
    crop: Crop | None = None,
    command: str = "tt-viz",
    report: Echo = print,
) -> TissueRun:
    """Track ``session`` (unless it has tracks), build its tissue frames and write
    ``out/tracks/<session>.npz``, ``out/tissue.json`` and ``out/recording.rrd`` (copied to
    ``save`` too), with the point tracker of ``tracking`` (default LK); status lines go to
    ``echo``, then the summary to ``report`` (as ``tt-viz run``'s: stdout, with ``-q`` too).

    Raises
    ------
    tt_viz.viz.ViewerError
        When the recording's sinks cannot be opened.
    ValueError, InputError
        On bad input; ``out`` is then left as it was.
    """
    from tt_viz.viz import open_recording
    from tt_viz.viz.tissue_run import log_tissue_run

    tracking = tracking if tracking is not None else Tracking()
    w, h = session.image_size
    echo(
        f"tt-viz track: {session.name}, {session.n_frames} frames of {w}x{h}, "
        f"{len(session.annotation.landmarks)} landmarks, tracker {tracking.info['name']}"
    )
    open_observer = functools.partial(open_recording, spawn=spawn, connect=connect)
    with recorded_run(out, save, lambda rrd: open_observer(save=rrd)) as (folder, observer):
        run = track_tissue(
            session,
            settings,
            observer=observer,
            track=_tissue_tracker(quiet, tracking.tracker),
            crop=crop,
            tracker_info=tracking.info,
        )
        log_tissue_run(
            observer,
            run.name,
            run.regions,
            run.gaussians,
            run.tissue_frames,
            metrics_json(run.summary),
            "\n".join(tissue_summary_lines(run.name, run.summary, markdown=True)) + "\n",
        )
        write_tracks(folder / "tracks" / f"{run.name}.npz", run.tracks)
        atomic_write_text(folder / TISSUE_SUMMARY_FILE, metrics_json(run.summary, sort_keys=False))
    report(tissue_summary_text(run.name, run.summary, out, save, command))
    return run
