"""A session: one demonstration folder laid out like an EndoNeRF sequence (see docs/formats.md)."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from tt_viz.geometry.camera import CameraPoses
from tt_viz.io.depth import DEPTH_DIR, POSES_FILE, read_depth, read_poses_bounds
from tt_viz.io.errors import InputError
from tt_viz.io.frames import CroppedFrames, ImageFolder, VideoFile, numbered_images, read_mask
from tt_viz.io.landmarks import Annotation, read_landmarks
from tt_viz.io.tracks import Tracks, read_tracks

__all__ = [
    "VIDEO_SUFFIXES",
    "Session",
    "find_mask_paths",
    "load_session",
    "open_frames",
    "session_names",
]


VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v")


@dataclass(frozen=True)
class Session:
    """A session on disk; frames and masks are read lazily.

    Attributes
    ----------
    name : the folder's name (used in predictions.csv).
    frames : the frame source (image folder or video file, or a crop of one).
    annotation : the validated ``landmarks.json``.
    mask_paths : tool mask per frame (same order as frames), or None without masks.
    tracks_path : ``tracks.npz`` if present.
    depth_paths : depth map per frame (``depth/``, same order as frames), or None without.
    camera : the camera from ``poses_bounds.npy`` (intrinsics of the cropped frames where the
        session is cropped), or None without that file.
    depth_scale : scene units per stored depth value (see :mod:`tt_viz.io.depth`).
    """

    name: str
    path: Path
    frames: ImageFolder | VideoFile | CroppedFrames
    annotation: Annotation
    mask_paths: tuple[Path, ...] | None
    tracks_path: Path | None
    depth_paths: tuple[Path, ...] | None = None
    camera: CameraPoses | None = None
    depth_scale: float = 1.0

    @property
    def has_depth(self) -> bool:
        """Whether the session has depth maps and a camera to lift them with."""
        return self.depth_paths is not None and self.camera is not None

    @property
    def n_frames(self) -> int:
        return self.frames.n_frames

    @property
    def fps(self) -> float:
        """Frame rate: the video's, or 25 for a folder of images."""
        return float(getattr(self.frames, "fps", 25.0))

    @property
    def size(self) -> tuple[int, int]:
        """Frame size (width, height) in pixels."""
        return self.frames.size

    def iter_frames(self) -> Iterator[NDArray[np.uint8]]:
        """RGB frames (H, W, 3) uint8, one at a time."""
        return iter(self.frames)

    def iter_masks(self) -> Iterator[NDArray[np.bool_]]:
        """Tool masks (H, W) bool, one at a time; raises if the session has none."""
        if self.mask_paths is None:
            raise InputError(f"{self.path}: session has no masks/ folder")
        view = self.frames if isinstance(self.frames, CroppedFrames) else None
        for p in self.mask_paths:
            if view is None:
                yield read_mask(p, self.size)
            else:  # masks pair with the uncropped frames: cropped alike
                yield view.crop.apply(read_mask(p, view.source.size))

    def read_depth(self, index: int) -> NDArray[np.float32]:
        """Depth map (H, W) of frame ``index`` in scene units, NaN where invalid (see
        :func:`~tt_viz.io.depth.read_depth`); raises if the session has no ``depth/``."""
        if self.depth_paths is None:
            raise InputError(f"{self.path}: session has no depth/ folder")
        path = self.depth_paths[index]
        if not isinstance(self.frames, CroppedFrames):
            return read_depth(path, self.size, self.depth_scale)
        view = self.frames
        return view.crop.apply(read_depth(path, view.source.size, self.depth_scale))

    def iter_depth(self) -> Iterator[NDArray[np.float32]]:
        """Depth maps (H, W) float32 of every frame in order, one at a time."""
        if self.depth_paths is None:
            raise InputError(f"{self.path}: session has no depth/ folder")
        for k in range(len(self.depth_paths)):
            yield self.read_depth(k)

    def read_tracks(self) -> Tracks:
        """``tracks.npz`` ordered like the landmarks, checked against them and the frames."""
        if self.tracks_path is None:
            raise InputError(f"{self.path / 'tracks.npz'}: file not found (needed by --use-tracks)")
        source = str(self.tracks_path)
        tracks = read_tracks(self.tracks_path).select(self.annotation.ids, source)
        if tracks.n_frames != self.n_frames:
            raise InputError(
                f"{source}: tracks have {tracks.n_frames} frames, the session has {self.n_frames}"
            )
        return tracks


def open_frames(path: Path, video: str | Path | None = None) -> ImageFolder | VideoFile:
    """A session folder's frames: ``video`` when given, else ``images/``, else the folder's one
    video file.

    Raises
    ------
    InputError
        With no frames found, or several videos and no ``images/``.
    """
    images = path / "images"
    if video is None and not images.is_dir():
        videos = sorted(p for p in path.iterdir() if p.suffix.lower() in VIDEO_SUFFIXES)
        if len(videos) == 1:
            video = videos[0]
        elif len(videos) > 1:
            raise InputError(f"{path}: no images/ folder and several videos; name one with --video")
    if video is not None:
        return VideoFile.open(video)
    if not images.is_dir():
        raise InputError(f"{images}: folder not found (or give a video file)")
    return ImageFolder.open(images)


def find_mask_paths(path: Path, numbers: Sequence[int]) -> tuple[Path, ...] | None:
    """The ``masks/`` files of frames ``numbers`` (paired by frame number), None without
    ``masks/``.

    Raises
    ------
    InputError
        If a frame has no mask.
    """
    masks_dir = path / "masks"
    if not masks_dir.is_dir():
        return None
    masks = numbered_images(masks_dir)
    missing = [k for k in numbers if k not in masks]
    if missing:
        raise InputError(f"{masks_dir}: no mask for frame(s) {missing[:5]}")
    return tuple(masks[k] for k in numbers)


def load_session(
    path: str | Path,
    video: str | Path | None = None,
    *,
    crop: str | None = None,
    require_tool: bool = True,
    depth_scale: float = 1.0,
) -> Session:
    """Open a session folder (validating landmarks.json against the frames).

    Parameters
    ----------
    path : the session folder (``images/`` or ``video``, ``landmarks.json``, optional ``masks/``
        and ``tracks.npz``).
    video : a video file to take the frames from instead of ``images/``.
    crop : ``left``, ``right`` or ``x,y,w,h``: crop every frame and mask (see
        :meth:`~tt_viz.io.frames.Crop.parse`); the landmarks are in the cropped image.
    require_tool : False accepts a ``landmarks.json`` without tool landmarks (tissue only).
    depth_scale : scene units per stored value of the ``depth/`` maps (EndoNeRF: 1).

    Optional ``depth/`` (paired with the frames by number, like ``masks/``) and
    ``poses_bounds.npy`` are read when present (an empty ``depth/`` is none; see
    :mod:`tt_viz.io.depth`): the camera is read and checked here, the first depth map too, the
    others when read.
    """
    path = Path(path)
    if not path.is_dir():
        raise InputError(f"{path}: session folder not found")
    frames: ImageFolder | VideoFile | CroppedFrames = open_frames(path, video)
    if crop is not None:
        frames = CroppedFrames.of(frames, crop)
    annotation = read_landmarks(
        path / "landmarks.json", image_size=frames.size, require_tool=require_tool
    )
    if annotation.frame >= frames.n_frames:
        raise InputError(
            f"{path / 'landmarks.json'}: annotated frame {annotation.frame} is past the last "
            f"frame ({frames.n_frames - 1})"
        )
    mask_paths = find_mask_paths(path, frames.numbers)
    depth_paths, camera = _depth_and_camera(path, frames, depth_scale)
    tracks_path = path / "tracks.npz"
    return Session(
        name=path.resolve().name,
        path=path,
        frames=frames,
        annotation=annotation,
        mask_paths=mask_paths,
        tracks_path=tracks_path if tracks_path.is_file() else None,
        depth_paths=depth_paths,
        camera=camera,
        depth_scale=float(depth_scale),
    )


def _depth_and_camera(
    path: Path, frames: ImageFolder | VideoFile | CroppedFrames, depth_scale: float
) -> tuple[tuple[Path, ...] | None, CameraPoses | None]:
    """The session's depth map paths and camera, each None where the session has none."""
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise InputError(f"depth scale must be > 0, got {depth_scale:g}")
    source = frames.source if isinstance(frames, CroppedFrames) else frames
    depth_paths = None
    depth_dir = path / DEPTH_DIR
    maps = numbered_images(depth_dir) if depth_dir.is_dir() else {}
    if maps:  # an empty depth/ is no depth
        missing = [k for k in frames.numbers if k not in maps]
        if missing:
            raise InputError(f"{depth_dir}: no depth map for frame(s) {missing[:5]}")
        depth_paths = tuple(maps[k] for k in frames.numbers)
        read_depth(depth_paths[0], source.size, depth_scale)
    camera = None
    poses = path / POSES_FILE
    if poses.is_file():
        camera = read_poses_bounds(poses, frames.n_frames, source.size)
        if isinstance(frames, CroppedFrames):
            c = frames.crop
            camera = camera.cropped(c.x, c.y, c.width, c.height)
    return depth_paths, camera


def session_names(paths: Sequence[str | Path]) -> list[str]:
    """A distinct name per session folder: its folder name, or where two folders share one, the
    shortest end of each path that tells them apart (``day1/s1`` and ``day2/s1``).

    Raises
    ------
    InputError
        If one folder is given twice.
    """
    parts = [Path(p).resolve().parts for p in paths]
    first: dict[tuple[str, ...], Path] = {}
    for p, rp in zip(paths, parts, strict=True):
        if rp in first:
            raise InputError(f"{p}: session folder given twice (also as {first[rp]})")
        first[rp] = Path(p)
    depth = [1] * len(parts)
    while True:
        names = ["/".join(rp[-d:]).lstrip("/") for rp, d in zip(parts, depth, strict=True)]
        counts = Counter(names)
        clashes = [i for i, n in enumerate(names) if counts[n] > 1]
        if not clashes:
            return names
        for i in clashes:
            depth[i] += 1
