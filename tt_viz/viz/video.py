"""Video frames for a recording: H.264 samples (PyAV), JPEG frames as the fallback.

Frames are consumed one at a time from an iterator and :func:`h264_samples` yields each frame's
compressed sample as soon as the encoder gives it, so neither a session's raw frames nor its
whole compressed stream need be in memory. :func:`encode_h264` muxes a whole session into an
in-memory MP4 instead (a file to cache or to measure seeking on); :func:`mp4_samples` turns such
an MP4 back into samples.
"""

from __future__ import annotations

import io
import logging
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from fractions import Fraction

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "CRF",
    "KEYFRAME_INTERVAL",
    "TUNE",
    "EncodedVideo",
    "EncodingError",
    "SeekCost",
    "VideoSample",
    "encode_h264",
    "even_crop",
    "h264_samples",
    "jpeg_frames",
    "mp4_samples",
    "seek_cost",
]


log = logging.getLogger(__name__)

CRF = 32
"""x264 constant rate factor: with keyframes 10 frames apart, 30.6 dB mean PSNR on demo
sessions 0 and 4, where every frame a keyframe with ``fastdecode`` at crf 29 (the previous
default) gave 29.6 dB at 4.9 times the bytes (docs/benchmarks.md, "Recording")."""
KEYFRAME_INTERVAL = 10
"""Frames from one keyframe to the next (1: every frame is one; None: x264's default, up to 250
frames). A viewer seeking to a frame decodes from the keyframe before it: 5.3 frames on average
here, 10 at most, where every frame a keyframe made 2.6 times the bytes. In rerun's web viewer
a seek's time grows with the frames it decodes; with 10 the seeks were no slower than with 5,
and faster than with 20 or 30 (the trade, measured in the web viewer: docs/benchmarks.md,
"Recording")."""
TUNE: str | None = None
"""x264's ``tune``; None: none. ``fastdecode`` (no CABAC, no deblocking) decodes faster at more
bytes: 1.4 to 1.6 times the bytes at 1.1 dB less with keyframes 10 frames apart, where the
browser's decoder is not what a seek waits for (its drawing is)."""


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


@dataclass(frozen=True)
class VideoSample:
    """One frame's H.264 access unit, Annex B (start codes; a keyframe carries its SPS and PPS).

    Attributes
    ----------
    frame : the frame number k (0-based), also its presentation order.
    data : the sample's bytes.
    keyframe : True for an IDR frame (decodable with no earlier sample).
    """

    frame: int
    data: bytes
    keyframe: bool


def _x264_options(crf: int, keyframe_interval: int | None, tune: str | None) -> dict:
    # One thread: x264's output depends on its thread count (by default 1.5 per core), so the
    # same frames give the same bytes on every machine, in `run` and in a batch's workers alike;
    # the encoder runs beside the tracker, which takes about three times as long per frame.
    options = {"crf": str(crf), "preset": "veryfast", "bf": "0", "threads": "1"}
    # No lookahead: each frame's sample comes out as the next frame goes in (x264's default at
    # this preset holds 10 frames back to plan its bits: 9% more bytes at 0.3 dB more).
    params = ["rc-lookahead=0"]
    if keyframe_interval is not None:
        # No scene-cut keyframes in between: a keyframe every keyframe_interval frames exactly.
        options["g"] = str(max(1, int(keyframe_interval)))
        params.append("scenecut=0")
    options["x264-params"] = ":".join(params)
    if tune:
        options["tune"] = tune
    return options


def h264_samples(
    frames: Iterable[NDArray[np.uint8]],
    fps: float = 25.0,
    *,
    crf: int = CRF,
    keyframe_interval: int | None = KEYFRAME_INTERVAL,
    tune: str | None = TUNE,
) -> Iterator[VideoSample]:
    """Encode RGB frames (H, W, 3) uint8 to H.264 Annex B samples, yielding each as it is made.

    The encoder (x264 through PyAV's codec context, no container) gets the settings of
    :func:`encode_h264`; frames of odd size lose their last row / column (:func:`even_crop`).
    Without B-frames the encoder gives the samples in frame order, one per frame; with these
    settings each comes out at most one input frame later (measured), so a consumer that sends
    them on holds a bounded number of frames whatever the video's length.

    Raises
    ------
    EncodingError
        If PyAV or an H.264 encoder is missing, or encoding fails (possibly after some samples
        were yielded).
    ValueError
        If a frame has the wrong shape or dtype, or frames differ in size.
    """
    try:
        import av
    except ImportError as err:  # pragma: no cover - av is a declared dependency
        raise EncodingError(f"PyAV is not installed ({err})") from None
    rate = Fraction(fps).limit_denominator(1001)
    codec = None
    size: tuple[int, int] | None = None
    n = 0

    def packets(frame: object) -> Iterator[VideoSample]:
        nonlocal n
        try:
            out = codec.encode(frame)  # type: ignore[union-attr]
        except Exception as err:  # av raises its own error types (FFmpegError, ...)
            raise EncodingError(f"H.264 encoding failed at frame {n}: {err}") from err
        for p in out:
            yield VideoSample(frame=n, data=bytes(p), keyframe=bool(p.is_keyframe))
            n += 1

    for k, frame in enumerate(frames):
        rgb = even_crop(_check_frame(frame, k))
        if codec is None:
            size = (rgb.shape[1], rgb.shape[0])
            try:
                codec = av.CodecContext.create("libx264", "w")
                codec.width, codec.height = size
                codec.pix_fmt = "yuv420p"
                codec.time_base = 1 / rate
                codec.framerate = rate
                codec.max_b_frames = 0
                codec.options = _x264_options(crf, keyframe_interval, tune)
                codec.open()
            except Exception as err:
                raise EncodingError(f"H.264 encoding failed: {err}") from err
        elif (rgb.shape[1], rgb.shape[0]) != size:
            raise ValueError(f"frame {k} has size {rgb.shape[1::-1]}, frame 0 had {size}")
        vf = av.VideoFrame.from_ndarray(rgb, format="rgb24")
        vf.pts = k
        yield from packets(vf)
    if codec is None:
        raise EncodingError("no frames to encode")
    yield from packets(None)


def mp4_samples(data: bytes) -> Iterator[VideoSample]:
    """The H.264 samples of an MP4 (:func:`encode_h264`) in Annex B, one per frame in
    presentation order (the file has no B-frames, so that is its storage order).

    Raises
    ------
    EncodingError
        If ``data`` is not an MP4 with an H.264 stream.
    """
    import av

    try:
        with av.open(io.BytesIO(data)) as container:
            stream = container.streams.video[0]
            if stream.codec_context.name != "h264":
                raise EncodingError(f"the video is {stream.codec_context.name}, not H.264")
            bsf = av.BitStreamFilterContext("h264_mp4toannexb", stream)
            n = 0
            for packet in container.demux(stream):
                for p in bsf.filter(packet if packet.size else None):
                    yield VideoSample(frame=n, data=bytes(p), keyframe=bool(p.is_keyframe))
                    n += 1
    except EncodingError:
        raise
    except Exception as err:
        raise EncodingError(f"the MP4 could not be read: {err}") from err


def encode_h264(
    frames: Iterable[NDArray[np.uint8]],
    fps: float = 25.0,
    *,
    crf: int = CRF,
    keyframe_interval: int | None = KEYFRAME_INTERVAL,
    tune: str | None = TUNE,
    scale: int = 1,
) -> EncodedVideo:
    """Encode RGB frames (H, W, 3) uint8 to an in-memory H.264 MP4, one frame at a time.

    Frame ``k`` gets presentation time ``k / fps``; yuv420p, no B-frames (rerun decodes frames in
    order), a keyframe every ``keyframe_interval`` frames (1: every frame; None: x264's default,
    at most 250 frames apart), x264's ``tune`` (``fastdecode``: no CABAC, no deblocking; None:
    none); ``scale`` > 1
    divides the size (for measurements only: the overlays are drawn in full-size pixels).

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
                rgb = _check_frame(frame, k)
                if scale > 1:
                    rgb = rgb[::scale, ::scale]
                rgb = even_crop(rgb)
                if stream is None:
                    size = (rgb.shape[1], rgb.shape[0])
                    stream = container.add_stream(
                        "libx264", rate=Fraction(fps).limit_denominator(1001)
                    )
                    stream.width, stream.height = size
                    stream.pix_fmt = "yuv420p"
                    stream.codec_context.max_b_frames = 0
                    stream.options = _x264_options(crf, keyframe_interval, tune)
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


@dataclass(frozen=True)
class SeekCost:
    """What jumping to a frame costs a decoder that starts at the keyframe before it.

    Attributes
    ----------
    frames_decoded : mean frames decoded per seek (1 = the target is a keyframe).
    ms : mean wall time per seek, milliseconds (libavcodec, one thread).
    keyframes : keyframes in the stream.
    """

    frames_decoded: float
    ms: float
    keyframes: int


def seek_cost(data: bytes, targets: Sequence[int]) -> SeekCost:
    """Seek an MP4 (:func:`encode_h264`) to each frame of ``targets`` as a video player does:
    from the keyframe at or before it, decoding every frame up to it."""
    import av

    with av.open(io.BytesIO(data)) as probe:
        packets = [p for p in probe.demux(probe.streams.video[0]) if p.pts is not None]
        pts = sorted(p.pts for p in packets)
        keyframes = sum(bool(p.is_keyframe) for p in packets)
    decoded, seconds = 0, 0.0
    with av.open(io.BytesIO(data)) as container:
        stream = container.streams.video[0]
        stream.thread_type = "SLICE"
        stream.codec_context.thread_count = 1
        for k in targets:
            t0 = time.perf_counter()
            container.seek(pts[k], stream=stream, backward=True, any_frame=False)
            n = 0
            for frame in container.decode(stream):
                n += 1
                if frame.pts is not None and frame.pts >= pts[k]:
                    frame.to_ndarray(format="rgb24")  # what a viewer uploads
                    break
            seconds += time.perf_counter() - t0
            decoded += n
    m = max(len(targets), 1)
    return SeekCost(frames_decoded=decoded / m, ms=1000.0 * seconds / m, keyframes=keyframes)
