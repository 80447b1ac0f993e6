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
from tt_viz.viz.video import EncodingError, VideoSample, h264_samples, jpeg_frames, mp4_samples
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
VIDEO_BATCH = 32
"""H.264 samples sent per ``send_columns`` call while the encoder runs (bounds the memory
held: about 0.3 MB of 640x512 samples)."""
VIDEO_MODES = ("h264", "jpeg", "none")
"""``none`` logs no frames."""


def log_video(out: Writer, session: SessionInput, video: str = "h264") -> int:
    """The session's frames: with ``video="h264"`` an H.264 video stream, its samples sent as
    they are encoded (JPEG frames if the encoder cannot start); with ``"jpeg"`` JPEG frames.
    Returns the bytes stored."""
    entity = paths.video(session.name)
    assert session.iter_frames is not None
    if video == "h264":
        samples = h264_samples(session.iter_frames(), fps=session.fps)
        try:
            first = next(samples)
        except EncodingError as err:
            log.warning("%s: %s; storing JPEG frames instead", session.name, err)
        else:
            return log_h264_samples(out, entity, chain([first], samples), session.n_frames)
    return log_jpeg(out, session, entity)


def log_h264(out: Writer, entity: str, data: bytes) -> int:
    """An H.264 MP4 (``data``, e.g. :func:`~tt_viz.viz.video.encode_h264`'s) as the video
    stream at ``entity``, one sample per frame; returns the samples' bytes."""
    n = sum(1 for _ in mp4_samples(data))
    return log_h264_samples(out, entity, mp4_samples(data), n)


def log_h264_samples(
    out: Writer,
    entity: str,
    samples: Iterable[VideoSample],
    n_frames: int | None,
    *,
    batch: int = VIDEO_BATCH,
) -> int:
    """H.264 samples as a ``VideoStream`` at ``entity``: the codec once (static), then the
    samples, ``batch`` per ``send_columns`` call as they arrive, at their frame on the
    ``frame`` and ``t`` timelines. Returns the bytes sent.

    A sample's time is its presentation time, so on ``t`` (per-mille, which repeats values in
    sessions of over 1,001 frames) only the last frame of each value gets a sample: the frame
    that the other entities' latest rows at that time show. ``n_frames`` (for ``t``) None
    holds every sample until the end to count them. An encoder failing midway ends the video
    at the last sample sent, with a warning.
    """
    if n_frames is None:
        samples = list(samples)
        n_frames = len(samples)
    out.static(entity, rr.VideoStream(codec=rr.VideoCodec.H264))
    sent = 0
    try:
        for chunk in _batches(samples, batch):
            _send_samples(out, entity, chunk, n_frames)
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


def _send_samples(out: Writer, entity: str, chunk: list[VideoSample], n_frames: int) -> None:
    k = np.array([s.frame for s in chunk], dtype=np.int64)
    last_of_t = t_permille(k, n_frames) != t_permille(k + 1, n_frames)
    last_of_t |= k >= n_frames - 1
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
