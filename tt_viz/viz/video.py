"""Video frames for a recording: H.264 in an MP4 (PyAV), JPEG frames as the fallback.

Frames are consumed one at a time from an iterator, so a session's raw frames are never all in
memory; only the compressed stream is.
"""

from __future__ import annotations

import io
import logging
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from fractions import Fraction

import numpy as np
from numpy.typing import NDArray

log = logging.getLogger(__name__)

CRF = 23
"""x264 constant rate factor (visually near-lossless here: ~0.5 MB per 156-frame session)."""
KEYFRAME_S = 1.0
"""Seconds between keyframes: a viewer seeking to a frame decodes from the keyframe before it,
so short groups of pictures keep scrubbing fast (at ~40 % more bytes than x264's default)."""


class EncodingError(RuntimeError):
    """The video could not be encoded (no H.264 encoder, or an encoder failure)."""


@dataclass(frozen=True)
class EncodedVideo:
    """An MP4 (H.264, yuv420p, no B-frames) in memory.

    Attributes
    ----------
    data : the file's bytes.
    n_frames : frames encoded.
    width, height : encoded size (the frames' size rounded down to even numbers).
    """

    data: bytes
    n_frames: int
    width: int
    height: int


def even_crop(rgb: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """Crop the last row / column of an odd-sized frame (yuv420p needs even sizes).

    Cropping at the bottom-right keeps pixel coordinates unchanged for everything drawn over it.
    """
    h, w = rgb.shape[:2]
    return rgb[: h - h % 2, : w - w % 2]


def _check_frame(rgb: NDArray, k: int) -> NDArray[np.uint8]:
    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise ValueError(
            f"frame {k}: expected RGB uint8 of shape (H, W, 3), got {a.dtype} {a.shape}"
        )
    return a


def encode_h264(
    frames: Iterable[NDArray[np.uint8]],
    fps: float = 25.0,
    *,
    crf: int = CRF,
    keyframe_s: float = KEYFRAME_S,
) -> EncodedVideo:
    """Encode RGB frames (H, W, 3) uint8 to an in-memory H.264 MP4, one frame at a time.

    Frame ``k`` gets presentation time ``k / fps``; yuv420p, no B-frames (rerun decodes frames in
    order), a keyframe every ``keyframe_s`` seconds.

    Raises
    ------
    EncodingError
        If PyAV or an H.264 encoder is missing, or encoding fails.
    ValueError
        If a frame has the wrong shape or dtype, or frames differ in size.
    """
    try:
        import av
    except ImportError as err:  # pragma: no cover - av is a declared dependency
        raise EncodingError(f"PyAV is not installed ({err})") from None
    buf = io.BytesIO()
    n = 0
    size: tuple[int, int] | None = None
    try:
        container = av.open(buf, mode="w", format="mp4")
        try:
            stream = None
            for k, frame in enumerate(frames):
                rgb = even_crop(_check_frame(frame, k))
                if stream is None:
                    size = (rgb.shape[1], rgb.shape[0])
                    stream = container.add_stream(
                        "libx264", rate=Fraction(fps).limit_denominator(1001)
                    )
                    stream.width, stream.height = size
                    stream.pix_fmt = "yuv420p"
                    stream.codec_context.max_b_frames = 0
                    gop = max(1, round(fps * keyframe_s))
                    stream.options = {
                        "crf": str(crf),
                        "preset": "veryfast",
                        "bf": "0",
                        "g": str(gop),
                    }
                elif (rgb.shape[1], rgb.shape[0]) != size:
                    raise ValueError(f"frame {k} has size {rgb.shape[1::-1]}, frame 0 had {size}")
                for packet in stream.encode(av.VideoFrame.from_ndarray(rgb, format="rgb24")):
                    container.mux(packet)
                n += 1
            if stream is not None:
                for packet in stream.encode():
                    container.mux(packet)
        finally:
            container.close()
    except ValueError:
        raise
    except Exception as err:  # av raises its own error types (FFmpegError, UnknownCodecError...)
        raise EncodingError(f"H.264 encoding failed: {err}") from err
    if size is None:
        raise EncodingError("no frames to encode")
    return EncodedVideo(data=buf.getvalue(), n_frames=n, width=size[0], height=size[1])


def jpeg_frames(frames: Iterable[NDArray[np.uint8]], *, quality: int = 75) -> Iterator[bytes]:
    """JPEG-encode RGB frames one at a time (OpenCV), yielding each file's bytes."""
    import cv2

    for k, frame in enumerate(frames):
        rgb = _check_frame(frame, k)
        ok, data = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:
            raise EncodingError(f"frame {k}: JPEG encoding failed")
        yield data.tobytes()
