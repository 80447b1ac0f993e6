"""Logging a session's video frames: an H.264 ``VideoStream`` (one sample per frame, sent in
batches while the encoder runs) or, when encoding fails or is not wanted, JPEG frames.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from itertools import chain
from typing import TypeVar

import numpy as np
import rerun as rr

from tt_viz.records import SessionInput
from tt_viz.viz import paths
from tt_viz.viz.columns import FRAME, t_permille, time_indexes
from tt_viz.viz.video import (
    KEYFRAME_INTERVAL,
    EncodingError,
    VideoSample,
    h264_samples,
    jpeg_frames,
    mp4_samples,
)
from tt_viz.viz.writer import Writer

__all__ = [
    "JPEG_BATCH",
    "JPEG_QUALITY",
    "VIDEO_BATCH",
    "VIDEO_MODES",
    "log_h264",
    "log_h264_samples",
    "log_jpeg",
    "log_video",
]


log = logging.getLogger(__name__)
T = TypeVar("T")

JPEG_QUALITY = 75
JPEG_BATCH = 32
"""JPEG fallback frames sent per ``send_columns`` call (bounds the memory held)."""
VIDEO_BATCH = 64
"""H.264 samples sent per ``send_columns`` call while the encoder runs (bounds the memory
held: about 0.2 MB of 640x512 samples with keyframes 10 frames apart, 0.6 MB with every frame
one); each call is a chunk of the recording, of about 2 kB besides its samples."""
VIDEO_MODES = ("h264", "jpeg", "none")
"""``none`` logs no frames."""
DISTINCT_T = 1001
"""Frames a session can have with a ``t`` of its own each (per-mille: 0..1000); longer
sessions repeat values of ``t``, and their video on ``t`` has only the last frame of each."""


def keyframe_interval(n_frames: int | None) -> int:
    """The keyframe interval of a session's video: :data:`~tt_viz.viz.video.KEYFRAME_INTERVAL`,
    or every frame a keyframe where ``t`` repeats values (over :data:`DISTINCT_T` frames, or a
    length not known): there the video on ``t`` skips frames, which a frame decoded from the
    one before it cannot."""
    if n_frames is None or n_frames > DISTINCT_T:
        return 1
    return KEYFRAME_INTERVAL


def log_video(out: Writer, session: SessionInput, video: str = "h264") -> int:
    """The session's frames: with ``video="h264"`` an H.264 video stream, its samples sent as
    they are encoded (JPEG frames if the encoder cannot start); with ``"jpeg"`` JPEG frames.
    Returns the bytes stored."""
    entity = paths.video(session.name)
    assert session.iter_frames is not None
    if video == "h264":
        samples = h264_samples(
            session.iter_frames(),
            fps=session.fps,
            keyframe_interval=keyframe_interval(session.n_frames),
        )
        try:
            first = next(samples)
        except EncodingError as err:
            log.warning("%s: %s; storing JPEG frames instead", session.name, err)
        else:
            return log_h264_samples(out, entity, chain([first], samples), session.n_frames)
    return log_jpeg(out, session, entity)


def log_h264(out: Writer, entity: str, data: bytes) -> int:
    """An H.264 MP4 (``data``, e.g. :func:`~tt_viz.viz.video.encode_h264`'s) as the video
    stream at ``entity``, one sample per frame; returns the samples' bytes.

    A video of over :data:`DISTINCT_T` frames with frames between its keyframes goes on the
    ``frame`` timeline only (on ``t`` it would skip frames it cannot decode without), with a
    warning."""
    keys = [s.keyframe for s in mp4_samples(data)]
    on_t = len(keys) <= DISTINCT_T or all(keys)
    if not on_t:
        log.warning(
            "%s: %d frames with keyframes %d apart: the video is on the frame timeline only",
            entity,
            len(keys),
            keys.index(True, 1) if True in keys[1:] else len(keys),
        )
    return log_h264_samples(out, entity, mp4_samples(data), len(keys), on_t=on_t)


def log_h264_samples(
    out: Writer,
    entity: str,
    samples: Iterable[VideoSample],
    n_frames: int | None,
    *,
    batch: int = VIDEO_BATCH,
    on_t: bool = True,
) -> int:
    """H.264 samples as a ``VideoStream`` at ``entity``: the codec once (static), then the
    samples, ``batch`` per ``send_columns`` call as they arrive, at their frame on the
    ``frame`` and ``t`` timelines. Returns the bytes sent.

    A sample's time is its presentation time, so on ``t`` (per-mille, which repeats values in
    sessions of over 1,001 frames) only the last frame of each value gets a sample: the frame
    that the other entities' latest rows at that time show. ``n_frames`` (for ``t``) None
    holds every sample until the end to count them. ``on_t`` False puts the samples on
    ``frame`` only. An encoder failing midway ends the video at the last sample sent, with a
    warning.
    """
    if n_frames is None:
        samples = list(samples)
        n_frames = len(samples)
    out.static(entity, rr.VideoStream(codec=rr.VideoCodec.H264))
    sent = 0
    try:
        for chunk in _batches(samples, batch):
            _send_samples(out, entity, chunk, n_frames, on_t)
            sent += sum(len(s.data) for s in chunk)
    except EncodingError as err:
        log.warning("%s: %s; the video stops there", entity, err)
    return sent


def _batches(items: Iterable[T], size: int) -> Iterator[list[T]]:
    chunk: list[T] = []
    for s in items:
        chunk.append(s)
        if len(chunk) == size:
            yield chunk
            chunk = []
    if chunk:
        yield chunk


def _send_samples(
    out: Writer, entity: str, chunk: list[VideoSample], n_frames: int, on_t: bool = True
) -> None:
    k = np.array([s.frame for s in chunk], dtype=np.int64)
    last_of_t = t_permille(k, n_frames) != t_permille(k + 1, n_frames)
    last_of_t |= k >= n_frames - 1
    last_of_t &= on_t
    for rows, with_t in ((last_of_t, True), (~last_of_t, False)):
        if not rows.any():
            continue
        ks = k[rows]
        indexes = time_indexes(ks, n_frames) if with_t else [rr.TimeColumn(FRAME, sequence=ks)]
        picked = [s for s, r in zip(chunk, rows, strict=True) if r]
        out.rec.send_columns(
            entity,
            indexes=indexes,
            columns=rr.VideoStream.columns(
                sample=[s.data for s in picked], is_keyframe=[s.keyframe for s in picked]
            ),
        )


def log_jpeg(out: Writer, session: SessionInput, entity: str) -> int:
    """JPEG frames, compressed one at a time and sent :data:`JPEG_BATCH` at a time (held
    until the end only when the session's frame count is unknown); returns their bytes."""
    assert session.iter_frames is not None
    blobs: Iterable[bytes] = jpeg_frames(session.iter_frames(), quality=JPEG_QUALITY)
    n = session.n_frames
    if n is None:
        blobs = list(blobs)
        n = len(blobs)
    sent, k0 = 0, 0
    for chunk in _batches(blobs, JPEG_BATCH):
        out.rec.send_columns(
            entity,
            indexes=time_indexes(np.arange(k0, k0 + len(chunk)), n),
            columns=rr.EncodedImage.columns(blob=chunk, media_type=["image/jpeg"] * len(chunk)),
        )
        sent += sum(len(b) for b in chunk)
        k0 += len(chunk)
    return sent
