"""What a batch runs: its sessions (from SOURCE arguments: a session folder, a folder of session
folders, or a CSV / JSON manifest) and the options shared by every task."""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

from tt_viz.io.errors import InputError
from tt_viz.tissue.lift import CONTACT_THRESHOLD_MM, GeometrySettings

if TYPE_CHECKING:
    from tt_viz.records import Settings


__all__ = [
    "MANIFEST_FIELDS",
    "BatchOptions",
    "SessionSpec",
    "Sources",
    "is_session_folder",
    "looks_like_session",
    "read_manifest",
    "resolve_sources",
    "scan_sources",
]


MANIFEST_FIELDS = ("session", "split", "video", "crop")
"""A manifest's columns (CSV header, JSON keys): the session folder (relative to the manifest's
folder), ``train`` or ``test`` (default ``train``), an optional video file for its frames
(relative to the manifest's folder) and an optional crop of its frames and masks (``left``,
``right`` or ``x,y,w,h``, as ``tt-viz track --crop``; ``landmarks.json`` is then in the
cropped image's pixels). Only ``session`` is required; a CSV may leave any other column out."""


@dataclass(frozen=True)
class SessionSpec:
    """One session of a batch: its folder, whether it is held out, a video to take its
    frames from instead of ``images/`` (None: the folder's own), and the crop of its frames
    and masks (None: whole frames; see :meth:`tt_viz.io.frames.Crop.parse`)."""

    name: str
    path: Path
    held_out: bool = False
    video: Path | None = None
    crop: str | None = None


@dataclass(frozen=True)
class BatchOptions:
    """The settings of every task: those of ``tt-viz run`` (see its options)."""

    test_frames: int | None = None
    use_tracks: bool = False
    n_clusters: int | None = None
    horizons: tuple[int, ...] = ()
    n_components: int | None = None
    task_frames: tuple[str, ...] | None = None
    scale: bool | None = None
    select: bool = True
    average: float | None = None
    no_average: bool = False
    depth_scale: float = 1.0
    contact_threshold: float = CONTACT_THRESHOLD_MM

    def settings(self) -> Settings:
        from tt_viz.records import Settings

        return Settings(
            test_frames=self.test_frames,
            n_clusters=self.n_clusters,
            horizons=self.horizons,
            geometry=GeometrySettings(contact_threshold=self.contact_threshold),
        )

    def prepare_fingerprint(self) -> dict[str, object]:
        """What a session's preparation (tracks, regions, frames) depends on, besides its files."""
        s = self.settings()
        return {
            "test_frames": s.test_frames,
            "use_tracks": self.use_tracks,
            "n_clusters": s.n_clusters,
            "min_region_points": s.min_region_points,
            "process_noise_px2": s.process_noise_px2,
            "depth_scale": self.depth_scale,
            "geometry": [
                s.geometry.contact_threshold,
                s.geometry.cloud_points,
                s.geometry.cloud_stride,
            ],
        }

    def model_fingerprint(self) -> dict[str, object]:
        """What the model depends on, besides its training sessions."""
        return {
            "n_components": self.n_components,
            "task_frames": list(self.task_frames) if self.task_frames is not None else None,
            "scale": self.scale,
            "select": self.select,
            **({} if self.average is None else {"average": self.average}),
            **({"no_average": True} if self.no_average else {}),
        }


def is_session_folder(path: Path) -> bool:
    return (path / "landmarks.json").is_file()


def looks_like_session(path: Path) -> bool:
    """A folder with ``landmarks.json``, ``images/`` or a video file: a session, maybe a bad one
    (one without ``landmarks.json`` is that session's error, not a folder to pass over)."""
    from tt_viz.io.session import VIDEO_SUFFIXES

    if is_session_folder(path) or (path / "images").is_dir():
        return True
    try:
        return any(p.suffix.lower() in VIDEO_SUFFIXES and p.is_file() for p in path.iterdir())
    except OSError:
        return False


@dataclass(frozen=True)
class Sources:
    """What the SOURCE arguments hold: the sessions (see :func:`resolve_sources`), and the
    sub-folders of a folder of sessions that are no session (no frames, video or
    ``landmarks.json``), passed over."""

    specs: list[SessionSpec]
    ignored: list[Path]


def read_manifest(path: Path) -> list[SessionSpec]:
    """The sessions a CSV or JSON manifest lists (see :data:`MANIFEST_FIELDS`).

    Raises
    ------
    InputError
        Unreadable file, an unknown column, a row without ``session`` or a bad ``split``.
    """
    try:
        text = path.read_text(encoding="utf-8")
        if path.suffix.lower() == ".json":
            data = json.loads(text)
            rows = data.get("sessions") if isinstance(data, dict) else data
            if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
                raise InputError(
                    f"{path}: expected a list of sessions (objects) or {{'sessions': [...]}}"
                )
        else:
            rows = list(csv.DictReader(text.splitlines()))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, csv.Error) as err:
        raise InputError(f"{path}: cannot read the manifest ({err})") from None
    specs = []
    for i, row in enumerate(rows, start=1):
        if None in row:  # csv's key for the values past the header's columns
            n, columns = len(row) - 1 + len(row[None]), len(row) - 1
            raise InputError(
                f'{path}: session {i}: {n} values for {columns} columns (quote a crop: "x,y,w,h")'
            )
        unknown = sorted(set(row) - set(MANIFEST_FIELDS))
        if unknown:
            raise InputError(
                f"{path}: session {i}: unknown field(s) {unknown}; known: {list(MANIFEST_FIELDS)}"
            )
        folder, split, video = row.get("session"), row.get("split") or "train", row.get("video")
        crop = str(row.get("crop") or "").strip() or None  # checked on the session's frames
        if not folder:
            raise InputError(f"{path}: session {i} has no 'session' (its folder)")
        if split not in ("train", "test"):
            raise InputError(f"{path}: session {i}: split must be train or test, got {split!r}")
        where = path.parent / str(folder)
        specs.append(
            SessionSpec(
                name=where.resolve().name,
                path=where,
                held_out=split == "test",
                video=path.parent / str(video) if video else None,
                crop=crop,
            )
        )
    return specs


def resolve_sources(sources: list[Path], tests: list[Path] = ()) -> list[SessionSpec]:
    """The batch's sessions (:func:`scan_sources`' ``specs``)."""
    return scan_sources(sources, tests).specs


def scan_sources(sources: list[Path], tests: list[Path] = ()) -> Sources:
    """The batch's sessions: training sessions in the order given, then the held-out ones;
    and the sub-folders passed over.

    A SOURCE is a session folder (it has ``landmarks.json``, ``images/`` or a video), a folder
    of session folders (each sub-folder with ``landmarks.json``, ``images/`` or a video, in name
    order; the others are ``ignored``) or a manifest (``.csv`` / ``.json``). A session folder
    without ``landmarks.json`` is a session all the same, whose preparation fails with that
    one-line error. A ``--test`` value names a session of the sources (by folder name or path)
    or is a session folder of its own; either way it is held out.

    Raises
    ------
    InputError
        A source that is none of these, a folder without sessions, a ``--test`` that is neither,
        or two sessions of one name.
    """
    specs: list[SessionSpec] = []
    ignored: list[Path] = []
    for src in sources:
        if src.is_file() and src.suffix.lower() in (".csv", ".json"):
            specs += read_manifest(src)
        elif src.is_dir() and is_session_folder(src):
            specs.append(SessionSpec(src.resolve().name, src))
        elif src.is_dir():
            folders = sorted(p for p in src.iterdir() if p.is_dir())
            found = [p for p in folders if looks_like_session(p)]
            if not found and looks_like_session(src):  # a session folder without landmarks
                specs.append(SessionSpec(src.resolve().name, src))
                continue
            if not found:
                raise InputError(
                    f"{src}: no session folders (with images/, a video or landmarks.json) in it"
                )
            specs += [SessionSpec(p.resolve().name, p) for p in found]
            ignored += [p for p in folders if p not in found and not p.name.startswith(".")]
        else:
            raise InputError(f"{src}: not a session folder, a folder of sessions or a manifest")
    for t in tests:
        hit = [
            i
            for i, s in enumerate(specs)
            if s.name == t.name and (not t.exists() or s.path.resolve() == t.resolve())
        ]
        if hit:
            specs = [replace(s, held_out=True) if i in hit else s for i, s in enumerate(specs)]
        elif t.is_dir() and looks_like_session(t):
            specs.append(SessionSpec(t.resolve().name, t, True))
        else:
            raise InputError(
                f"{t}: --test names no session of the sources and is no session folder"
            )
    names = [s.name for s in specs]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise InputError(f"two sessions of one name: {', '.join(twice)} (names must be distinct)")
    ordered = [s for s in specs if not s.held_out] + [s for s in specs if s.held_out]
    return Sources(ordered, ignored)
