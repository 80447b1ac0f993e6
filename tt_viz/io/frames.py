"""Frame sources: a folder of images (EndoNeRF or plain names) or a video file, read lazily,
and a cropped view of either (one eye of a side-by-side stereo video, or any rectangle)."""

from __future__ import annotations

import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray
from PIL import Image as PILImage

from tt_viz.io.errors import InputError

__all__ = [
    "IMAGE_SUFFIXES",
    "Crop",
    "CroppedFrames",
    "ImageFolder",
    "VideoFile",
    "frame_number",
    "numbered_images",
    "read_image",
    "read_mask",
]


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
_NUMBER = re.compile(r"(\d+)")


def frame_number(path: Path) -> int:
    """Frame number of an image file: the first run of digits in its name.

    ``frame-000012.color.png`` and ``000012.png`` both give 12.
    """
    match = _NUMBER.search(path.name)
    if match is None:
        raise InputError(f"{path}: file name holds no frame number")
    return int(match.group(1))


def numbered_images(folder: Path) -> dict[int, Path]:
    """Images in ``folder`` keyed by frame number (error on two files with one number)."""
    if not folder.is_dir():
        raise InputError(f"{folder}: folder not found")
    found: dict[int, Path] = {}
    for path in sorted(folder.iterdir()):
        if path.suffix.lower() not in IMAGE_SUFFIXES or path.name.startswith("."):
            continue
        k = frame_number(path)
        if k in found:
            raise InputError(f"{folder}: frame {k} appears twice ({found[k].name}, {path.name})")
        found[k] = path
    return dict(sorted(found.items()))


@dataclass(frozen=True)
class ImageFolder:
    """Frames stored one image per file; ``paths`` sorted by frame number."""

    paths: tuple[Path, ...]
    numbers: tuple[int, ...]
    size: tuple[int, int]  # (width, height)

    @classmethod
    def open(cls, folder: str | Path) -> ImageFolder:
        folder = Path(folder)
        images = numbered_images(folder)
        if not images:
            raise InputError(f"{folder}: no frames (expected .png or .jpg files)")
        first = next(iter(images.values()))
        size = _image_size(first)
        _check_headers(images.values(), size)
        return cls(paths=tuple(images.values()), numbers=tuple(images), size=size)

    @property
    def n_frames(self) -> int:
        return len(self.paths)

    def read(self, index: int) -> NDArray[np.uint8]:
        """Frame ``index`` (0-based position in the sequence) as RGB uint8 (H, W, 3)."""
        path = self.paths[index]
        bgr = read_image(path, cv2.IMREAD_COLOR)
        h, w = bgr.shape[:2]
        if (w, h) != self.size:
            raise InputError(
                f"{path}: frame is {w}x{h}, but the first frame is {self.size[0]}x{self.size[1]}"
            )
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def __iter__(self) -> Iterator[NDArray[np.uint8]]:
        for i in range(self.n_frames):
            yield self.read(i)


@dataclass(frozen=True)
class VideoFile:
    """Frames decoded from a video file with OpenCV, one at a time (never all in memory)."""

    path: Path
    n_frames: int
    size: tuple[int, int]
    fps: float

    @classmethod
    def open(cls, path: str | Path) -> VideoFile:
        path = Path(path)
        if not path.is_file():
            raise InputError(f"{path}: video file not found")
        cap = cv2.VideoCapture(str(path))
        try:
            if not cap.isOpened():
                raise InputError(f"{path}: not a readable video")
            n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            w = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
            h = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
            fps = float(cap.get(cv2.CAP_PROP_FPS)) or 25.0
            ok, _ = cap.read()
            if not ok or w <= 0 or h <= 0:
                raise InputError(f"{path}: video has no decodable frame")
        finally:
            cap.release()
        return cls(path=path, n_frames=n, size=(w, h), fps=fps)

    @property
    def numbers(self) -> tuple[int, ...]:
        return tuple(range(self.n_frames))

    def __iter__(self) -> Iterator[NDArray[np.uint8]]:
        cap = cv2.VideoCapture(str(self.path))
        try:
            for _ in range(self.n_frames):
                ok, bgr = cap.read()
                if not ok:
                    break
                yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        finally:
            cap.release()


@dataclass(frozen=True)
class Crop:
    """A rectangle of the frame: left column ``x``, top row ``y``, ``width`` x ``height`` pixels."""

    x: int
    y: int
    width: int
    height: int

    @classmethod
    def parse(cls, spec: str, size: tuple[int, int]) -> Crop:
        """The crop ``spec`` names on frames of ``size`` (width, height).

        ``spec`` is ``left`` or ``right`` (that half of a side-by-side stereo frame; the right
        half starts at column ``W - W // 2``) or ``x,y,w,h`` in pixels.

        Raises
        ------
        ValueError
            If ``spec`` is none of these forms, or the rectangle is empty or leaves the frame.
        """
        w, h = size
        text = spec.strip().lower()
        if text == "left":
            return cls(0, 0, w // 2, h)
        if text == "right":
            return cls(w - w // 2, 0, w // 2, h)
        try:
            x, y, cw, ch = (int(v) for v in text.split(","))
        except ValueError:
            raise ValueError(f"expected left, right or x,y,w,h in pixels, got {spec!r}") from None
        if x < 0 or y < 0 or cw <= 0 or ch <= 0:
            raise ValueError(f"crop {spec!r}: x, y must be >= 0 and w, h > 0")
        if x + cw > w or y + ch > h:
            raise ValueError(
                f"crop {spec!r} reaches ({x + cw}, {y + ch}), outside the {w}x{h} frames"
            )
        return cls(x, y, cw, ch)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the cropped frames."""
        return self.width, self.height

    def apply(self, image: NDArray) -> NDArray:
        """The crop of ``image`` (H, W, ...) as a contiguous array (h, w, ...)."""
        view = image[self.y : self.y + self.height, self.x : self.x + self.width]
        return np.ascontiguousarray(view)


@dataclass(frozen=True)
class CroppedFrames:
    """A view of a frame source with every frame cropped to ``crop`` (coordinates in the view
    are those of the cropped image: the crop's top-left corner is (0, 0))."""

    source: ImageFolder | VideoFile
    crop: Crop

    @classmethod
    def of(cls, source: ImageFolder | VideoFile, spec: str) -> CroppedFrames:
        """``source`` cropped by ``spec`` (see :meth:`Crop.parse`).

        Raises
        ------
        InputError
            If ``spec`` is malformed or does not fit the source's frames (naming the source).
        """
        where = getattr(source, "path", None) or (
            source.paths[0].parent if isinstance(source, ImageFolder) else "frames"
        )
        try:
            return cls(source, Crop.parse(spec, source.size))
        except ValueError as err:
            raise InputError(f"{where}: {err}") from None

    @property
    def size(self) -> tuple[int, int]:
        return self.crop.size

    @property
    def n_frames(self) -> int:
        return self.source.n_frames

    @property
    def numbers(self) -> tuple[int, ...]:
        return self.source.numbers

    @property
    def fps(self) -> float:
        return float(getattr(self.source, "fps", 25.0))

    def __iter__(self) -> Iterator[NDArray[np.uint8]]:
        for frame in self.source:
            yield self.crop.apply(frame)


_PNG_END = b"IEND\xaeB`\x82"  # the last chunk of every complete PNG file
_JPEG_END = b"\xff\xd9"  # end-of-image marker


def read_image(path: Path, flags: int, what: str = "image") -> NDArray[np.uint8]:
    """Decode an image file with OpenCV; a PNG or JPEG cut short is refused before decoding
    (the decoders would print their own messages on stderr, or fill the rest with grey).

    Raises
    ------
    InputError
        For a missing, truncated or undecodable file.
    """
    try:
        data = path.read_bytes()
    except OSError as err:
        raise InputError(f"{path}: unreadable {what} ({err.strerror})") from None
    suffix = path.suffix.lower()
    end = data.rstrip(b"\x00")[-16:]
    if (suffix == ".png" and data[:4] == b"\x89PNG" and not end.endswith(_PNG_END)) or (
        suffix in (".jpg", ".jpeg") and data[:2] == b"\xff\xd8" and not end.endswith(_JPEG_END)
    ):
        raise InputError(f"{path}: truncated {what} (the file ends before the image does)")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags) if data else None
    if img is None:
        raise InputError(f"{path}: unreadable {what}")
    return img


def _image_size(path: Path) -> tuple[int, int]:
    img = read_image(path, cv2.IMREAD_UNCHANGED)
    return int(img.shape[1]), int(img.shape[0])


def _check_headers(paths: Iterable[Path], size: tuple[int, int]) -> None:
    """Check every image's size from its header (no decoding), so bad frames fail up front."""
    for path in paths:
        try:
            with PILImage.open(path) as im:
                got = im.size
        except (OSError, PILImage.DecompressionBombError) as err:
            raise InputError(f"{path}: unreadable image ({err.__class__.__name__})") from None
        if got != size:
            raise InputError(
                f"{path}: frame is {got[0]}x{got[1]}, but the first frame is {size[0]}x{size[1]}"
            )


def read_mask(path: Path, size: tuple[int, int]) -> NDArray[np.bool_]:
    """Tool mask (H, W) bool, True = tool (EndoNeRF: 255 = tool, 0 = tissue)."""
    m = read_image(path, cv2.IMREAD_GRAYSCALE, "mask")
    if (m.shape[1], m.shape[0]) != size:
        raise InputError(
            f"{path}: mask is {m.shape[1]}x{m.shape[0]}, frames are {size[0]}x{size[1]}"
        )
    return m > 127
