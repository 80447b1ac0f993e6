"""Real endoscopic frames: the frame and the in-vivo clip shipped in the package (tt_viz/data)."""

from __future__ import annotations

import functools
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = [
    "BUNDLED_FRAME",
    "REAL_CLIP",
    "SHARED_CLIP",
    "bundled_frame",
    "default_bases",
    "load_real_frames",
]

_PACKAGE = Path(__file__).resolve().parents[1]  # tt_viz/
BUNDLED_FRAME = _PACKAGE / "data" / "real_tissue_640x512.jpg"
# The real in-vivo clip (10 frames of side-by-side stereo), shipped in the package.
REAL_CLIP = _PACKAGE / "data" / "surgt_in_vivo_stereo_10f.mp4"
SHARED_CLIP = REAL_CLIP  # the former name, kept for code that still uses it


def load_real_frames(
    path: str | Path | None = None, *, size: tuple[int, int] = (640, 512)
) -> NDArray[np.uint8]:
    """Frames of a side-by-side stereo clip: the left eye, downscaled.

    Parameters
    ----------
    path : the video (default: :data:`REAL_CLIP`, ``tt_viz/data/surgt_in_vivo_stereo_10f.mp4``,
        2560 x 1024 side-by-side stereo, 10 frames).
    size : output ``(width, height)`` in pixels; the left half of each frame is resized to it with
        ``INTER_AREA``.

    Returns
    -------
    ndarray of uint8, shape (F, height, width, 3)
        RGB frames.

    Raises
    ------
    FileNotFoundError
        If the file does not exist.
    ValueError
        If it holds no decodable frame.
    """
    path = Path(path) if path is not None else REAL_CLIP
    if not path.is_file():
        raise FileNotFoundError(f"{path}: video file not found")
    cap = cv2.VideoCapture(str(path))
    frames = []
    try:
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            left = bgr[:, : bgr.shape[1] // 2]
            small = cv2.resize(left, size, interpolation=cv2.INTER_AREA)
            frames.append(cv2.cvtColor(small, cv2.COLOR_BGR2RGB))
    finally:
        cap.release()
    if not frames:
        raise ValueError(f"{path}: no decodable frame")
    return np.stack(frames)


@functools.lru_cache(maxsize=1)
def _bundled() -> NDArray[np.uint8]:
    bgr = cv2.imread(str(BUNDLED_FRAME), cv2.IMREAD_COLOR)
    if bgr is None:
        raise FileNotFoundError(f"{BUNDLED_FRAME}: bundled frame missing from the package")
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    rgb.setflags(write=False)
    return rgb


def bundled_frame() -> NDArray[np.uint8]:
    """The real in-vivo frame shipped in the package (``tt_viz/data``), RGB (512, 640, 3) uint8.

    The left eye of frame 0 of the SurgT sample clip, downscaled to 640 x 512 (see
    ``tt_viz/data/README.md`` for its origin and licence).
    """
    return _bundled().copy()


def default_bases() -> list[NDArray[np.uint8]]:
    """Base frames: the bundled frame, then frames 1-9 of the shipped clip (:data:`REAL_CLIP`).

    Each is RGB (512, 640, 3) uint8. Where the clip is missing (a copy of the package without
    it) only the bundled frame.
    """
    bases = [bundled_frame()]
    if REAL_CLIP.is_file():
        bases.extend(load_real_frames(REAL_CLIP)[1:])
    return bases
