"""What the annotation page works on: one session's frames and masks, its ``landmarks.json``
read, checked, saved (with a backup) and tracked ahead for a preview.

The checks are :func:`tt_viz.io.landmarks.parse_annotation`, the code ``tt-viz run`` reads the
file with, so the page shows the messages ``run`` would give.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from tt_viz.io.atomic import atomic_copy, atomic_destination
from tt_viz.io.errors import InputError
from tt_viz.io.frames import ImageFolder, VideoFile, read_mask
from tt_viz.io.landmarks import Annotation, parse_annotation, write_landmarks
from tt_viz.io.session import find_mask_paths, open_frames

__all__ = [
    "BACKUP",
    "LANDMARKS",
    "MASK_RGBA",
    "MAX_PREVIEW_FRAMES",
    "MOVED_PX",
    "Existing",
    "Saved",
    "Workspace",
    "check_document",
    "check_moved",
    "document",
    "frame_png",
    "load_existing",
    "mask_png",
    "open_workspace",
    "other_frame_warning",
    "preview_tracks",
    "read_frame",
    "save_document",
    "unmoved",
]


LANDMARKS = "landmarks.json"
BACKUP = "landmarks.json.bak"
MAX_PREVIEW_FRAMES = 200
MASK_RGBA = (0, 220, 255, 255)
"""Colour of tool pixels in the mask overlay (the page draws it faint)."""


@dataclass(frozen=True)
class Workspace:
    """A session folder opened for annotation (``landmarks.json`` may be missing or invalid).

    Attributes
    ----------
    path : the session folder, resolved.
    frames : the frame source (image folder or one video file).
    mask_paths : tool mask per frame (frame order), or None without ``masks/``.
    """

    path: Path
    frames: ImageFolder | VideoFile
    mask_paths: tuple[Path, ...] | None

    @property
    def n_frames(self) -> int:
        return self.frames.n_frames

    @property
    def size(self) -> tuple[int, int]:
        """Frame size (width, height) in pixels."""
        return self.frames.size

    @property
    def landmarks_path(self) -> Path:
        return self.path / LANDMARKS

    @property
    def backup_path(self) -> Path:
        return self.path / BACKUP


def open_workspace(path: str | Path) -> Workspace:
    """Open a session folder's frames (``images/`` or its one video file) and masks."""
    path = Path(path)
    if not path.is_dir():
        raise InputError(f"{path}: session folder not found")
    path = path.resolve()
    frames = open_frames(path)
    mask_paths = find_mask_paths(path, frames.numbers)
    return Workspace(path=path, frames=frames, mask_paths=mask_paths)


def _inside(ws: Workspace, file: Path) -> Path:
    """``file`` if it resolves inside the session folder (a symlink out of it is refused)."""
    real = file.resolve()
    if not real.is_relative_to(ws.path):
        raise PermissionError(f"{file.name} lies outside the session folder")
    return real


def read_frame(ws: Workspace, k: int) -> NDArray[np.uint8]:
    """Frame ``k`` (0-based) as RGB (H, W, 3) uint8."""
    if not 0 <= k < ws.n_frames:
        raise IndexError(k)
    if isinstance(ws.frames, ImageFolder):
        _inside(ws, ws.frames.paths[k])
        return ws.frames.read(k)
    cap = cv2.VideoCapture(str(_inside(ws, ws.frames.path)))
    try:
        cap.set(cv2.CAP_PROP_POS_FRAMES, k)
        ok, bgr = cap.read()
    finally:
        cap.release()
    if not ok:
        raise InputError(f"{ws.frames.path}: frame {k} could not be decoded")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _png(image: NDArray[np.uint8]) -> bytes:
    ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    assert ok
    return buf.tobytes()


def frame_png(ws: Workspace, k: int) -> bytes:
    """Frame ``k`` encoded as PNG (lossless: the pixels the tracker reads)."""
    return _png(cv2.cvtColor(read_frame(ws, k), cv2.COLOR_RGB2BGR))


def mask_png(ws: Workspace, k: int) -> bytes:
    """Frame ``k``'s tool mask as an RGBA PNG: :data:`MASK_RGBA` on the tool, transparent
    elsewhere."""
    if ws.mask_paths is None or not 0 <= k < ws.n_frames:
        raise IndexError(k)
    mask = read_mask(_inside(ws, ws.mask_paths[k]), ws.size)
    rgba = np.zeros((*mask.shape, 4), np.uint8)
    rgba[mask] = MASK_RGBA
    return _png(cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))


def check_document(ws: Workspace, doc: object) -> Annotation:
    """The annotation a page sent (a ``landmarks.json`` document), checked as ``tt-viz run``
    checks the file (and its frame against the session's frames).

    Raises
    ------
    InputError
        With ``run``'s message, naming the session's ``landmarks.json``.
    """
    source = str(ws.landmarks_path)
    ann = parse_annotation(doc, source, image_size=ws.size)
    if ann.frame >= ws.n_frames:
        raise InputError(
            f"{source}: annotated frame {ann.frame} is past the last frame ({ws.n_frames - 1})"
        )
    return ann


def document(ann: Annotation) -> dict:
    """``ann`` as a ``landmarks.json`` document (what :func:`write_landmarks` writes)."""
    items = []
    for lm in ann.landmarks:
        item: dict[str, object] = {"id": lm.id, "role": lm.role}
        if lm.cluster is not None:
            item["cluster"] = lm.cluster
        item["xy"] = [lm.xy[0], lm.xy[1]]
        items.append(item)
    return {"version": 1, "frame": ann.frame, "landmarks": items}


@dataclass(frozen=True)
class Existing:
    """The session's ``landmarks.json`` as the page opens it.

    Attributes
    ----------
    document : its landmarks (None when there is no file or it cannot be read at all).
    error : why ``tt-viz run`` would refuse it (None when it would not).
    """

    document: dict | None
    error: str | None


def load_existing(ws: Workspace) -> Existing:
    """Read the session's ``landmarks.json``, keeping what can be read of an invalid one."""
    path = ws.landmarks_path
    if not path.is_file():
        return Existing(None, None)
    source = str(path)
    try:
        raw = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as err:
        return Existing(None, f"{source}: not valid JSON ({err})")
    try:
        return Existing(document(check_document(ws, raw)), None)
    except InputError as err:
        error = str(err)
    try:
        return Existing(document(parse_annotation(raw, source, check=False)), error)
    except InputError:
        return Existing(None, error)


MOVED_PX = 1e-3
"""A landmark closer than this (px) to where ``landmarks.json`` has it was not moved (the page
rounds positions to a thousandth of a pixel)."""


def unmoved(ws: Workspace, ann: Annotation) -> tuple[int, list[str]]:
    """The annotated frame of the session's ``landmarks.json`` and the ids of ``ann``'s
    landmarks still where that file has them, when ``ann`` is on another frame (else no ids):
    points placed on one frame, not moved onto the frame they would be saved as."""
    existing = load_existing(ws).document
    if existing is None or existing["frame"] == ann.frame:
        return ann.frame, []
    placed = {lm["id"]: lm["xy"] for lm in existing["landmarks"]}
    ids = [
        lm.id
        for lm in ann.landmarks
        if lm.id in placed
        and max(abs(lm.xy[0] - placed[lm.id][0]), abs(lm.xy[1] - placed[lm.id][1])) < MOVED_PX
    ]
    return int(existing["frame"]), ids


def other_frame_warning(ws: Workspace, frame: int) -> str | None:
    """What the page says when it opens on ``frame`` with landmarks placed on another one."""
    existing = load_existing(ws).document
    if existing is None or existing["frame"] == frame or not existing["landmarks"]:
        return None
    placed = existing["frame"]
    return (
        f"These landmarks were placed on frame {placed}, not on frame {frame} shown under them: "
        f"move each onto frame {frame} before saving (Save refuses the points left where they "
        f"were), or go back to frame {placed}."
    )


def check_moved(ws: Workspace, ann: Annotation) -> None:
    """Refuse an annotation that would save another frame's points as this frame's (see
    :func:`unmoved`).

    Raises
    ------
    InputError
        Naming the session's ``landmarks.json``, the frames and the landmarks not moved.
    """
    placed, ids = unmoved(ws, ann)
    if ids:
        shown = ", ".join(ids[:5]) + (", ..." if len(ids) > 5 else "")
        raise InputError(
            f"{ws.landmarks_path}: {len(ids)} of {len(ann.landmarks)} landmarks ({shown}) are "
            f"where this file has them on frame {placed}: move them onto frame {ann.frame} "
            f"before saving, or go back to frame {placed}"
        )


@dataclass(frozen=True)
class Saved:
    """Where :func:`save_document` wrote: the file, and the previous file's copy (or None)."""

    path: Path
    backup: Path | None


def save_document(ws: Workspace, doc: object) -> Saved:
    """Check ``doc`` (:func:`check_document`) and write it as the session's ``landmarks.json``.

    The previous file is first copied to ``landmarks.json.bak`` (one backup, replaced at each
    save); both writes are atomic (a temporary file, then a rename). Nothing is written when the
    check fails, or when the document is on another frame than the file and some of its
    landmarks are still where the file has them (:func:`check_moved`).
    """
    ann = check_document(ws, doc)
    check_moved(ws, ann)
    backup = None
    if ws.landmarks_path.is_file():
        atomic_copy(ws.landmarks_path, ws.backup_path)
        backup = ws.backup_path
    with atomic_destination(ws.landmarks_path, suffix=".json") as tmp:
        write_landmarks(tmp, ann)
    return Saved(ws.landmarks_path, backup)


def preview_tracks(ws: Workspace, doc: object, n_frames: int) -> dict:
    """Track ``doc``'s landmarks with the default tracker (``tt-viz run``'s) over the
    ``n_frames`` frames from the annotated one.

    Returns
    -------
    dict
        ``start`` (the annotated frame), ``ids`` (N,), ``xy`` (T', N, 2) pixels and
        ``visible`` (T', N), with T' = ``n_frames`` or fewer at the end of the video.
    """
    from tt_viz.tracking import track_landmarks

    ann = check_document(ws, doc)
    if not 2 <= n_frames <= MAX_PREVIEW_FRAMES:
        raise InputError(f"preview: frames must be from 2 to {MAX_PREVIEW_FRAMES}, got {n_frames}")
    start = ann.frame
    n = min(n_frames, ws.n_frames - start)
    if n < 2:
        raise InputError(f"preview: frame {start} is the last frame; nothing to track")

    def frames():
        return (read_frame(ws, k) for k in range(start, start + n))

    masks = None
    if ws.mask_paths is not None:
        paths = ws.mask_paths[start : start + n]

        def masks():
            return (read_mask(_inside(ws, p), ws.size) for p in paths)

    local = Annotation(frame=0, landmarks=ann.landmarks)
    tracks = track_landmarks(local, frames, n, masks)
    return {
        "start": start,
        "ids": [str(i) for i in tracks.ids],
        "xy": np.round(tracks.xy, 3).tolist(),
        "visible": tracks.visible.tolist(),
    }
