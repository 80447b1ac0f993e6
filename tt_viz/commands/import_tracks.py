"""What ``tt-viz import-tracks`` does once its options are read: another tracker's output (or the
click-to-cluster front end's CSV) read, matched to a session's landmarks and written as its
tracks.npz, with the clusters written into landmarks.json where it had none."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from tt_viz.io.tracks import Tracks

__all__ = [
    "ImportReport",
    "import_into_session",
]


@dataclass(frozen=True)
class ImportReport:
    """Where the tracks went, the tracks, and what else was done or left out (lines to print)."""

    dest: Path
    tracks: Tracks
    notes: tuple[str, ...]


def import_into_session(
    file: Path,
    fmt: str,
    session_dir: Path,
    *,
    match: str = "order",
    tolerance: float = 3.0,
    video_size: tuple[float, float] | None = None,
    tool_tracks: Path | None = None,
    out: Path | None = None,
) -> ImportReport:
    """Import ``file`` (``fmt``: ``locotrack``, ``tapir``, ``cotracker`` or ``cluster-csv``)
    into the session folder ``session_dir``: written to ``out``, by default
    ``SESSION/tracks.npz``. ``tool_tracks`` (a tracks.npz) gives the tool landmarks a
    cluster CSV lacks.

    Raises
    ------
    InputError
        For unreadable files, points that do not match the landmarks, or clusters that disagree
        with the annotation's regions.
    """
    from tt_viz.io.atomic import atomic_destination
    from tt_viz.io.cluster_csv import import_cluster_csv
    from tt_viz.io.importers import import_tracks
    from tt_viz.io.landmarks import write_landmarks
    from tt_viz.io.session import load_session
    from tt_viz.io.tracks import read_tracks, write_tracks

    s = load_session(session_dir)
    dest = out if out is not None else session_dir / "tracks.npz"
    notes: list[str] = []
    if fmt == "cluster-csv":
        res = import_cluster_csv(
            file,
            s.annotation,
            tolerance=tolerance,
            video_size=video_size,
            frame_size=s.size,
            n_frames=s.n_frames,
            tool_tracks=None if tool_tracks is None else read_tracks(tool_tracks),
        )
        tracks = res.tracks
        write_tracks(dest, tracks)
        if res.new_clusters:
            landmarks = s.path / "landmarks.json"
            with atomic_destination(landmarks, suffix=".json") as tmp:
                write_landmarks(tmp, res.annotated(s.annotation))
            names = sorted(set(res.clusters.values()))
            notes.append(f"wrote the file's clusters {names} into {landmarks} as the regions")
        if res.dropped:
            notes.append(
                f"left out {len(res.dropped)} point(s) of {file} matched to no landmark: "
                f"{list(res.dropped[:5])}"
            )
    else:
        tracks = import_tracks(
            file,
            fmt,
            s.annotation,
            match=match,
            tolerance=tolerance,
            video_size=video_size,
            frame_size=s.size,
            n_frames=s.n_frames,
        )
        write_tracks(dest, tracks)
    return ImportReport(dest, tracks, tuple(notes))
