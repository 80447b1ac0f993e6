"""Logging a session's video frames: H.264 (one asset and a frame reference per frame) or, when
encoding fails or is not wanted, JPEG frames.
"""

from __future__ import annotations

import logging

import numpy as np
import rerun as rr

from tt_viz.pipeline import SessionInput
from tt_viz.viz import paths
from tt_viz.viz.columns import time_indexes
from tt_viz.viz.video import EncodingError, encode_h264, jpeg_frames
from tt_viz.viz.writer import Writer

log = logging.getLogger(__name__)

JPEG_QUALITY = 75
JPEG_BATCH = 32
"""JPEG fallback frames sent per ``send_columns`` call (bounds the memory held)."""
VIDEO_MODES = ("h264", "jpeg", "none")
"""``none`` logs no frames."""


def log_video(out: Writer, session: SessionInput, video: str = "h264") -> int:
    """The session's frames: with ``video="h264"`` an H.264 asset and one frame reference per
    frame (JPEG frames if encoding fails); with ``"jpeg"`` JPEG frames. Returns the bytes
    stored."""
    entity = paths.video(session.name)
    assert session.iter_frames is not None
    if video == "h264":
        try:
            enc = encode_h264(session.iter_frames(), fps=session.fps)
        except EncodingError as err:
            log.warning("%s: %s; storing JPEG frames instead", session.name, err)
        else:
            return log_h264(out, entity, enc.data)
    return log_jpeg(out, session, entity)


def log_h264(out: Writer, entity: str, data: bytes) -> int:
    """An H.264 MP4 (``data``) as the video asset at ``entity``, one frame reference per frame;
    returns its bytes."""
    asset = rr.AssetVideo(contents=data, media_type="video/mp4")
    out.rec.log(entity, asset, static=True)
    ts = np.asarray(asset.read_frame_timestamps_nanos(), dtype=np.int64)
    k = np.arange(ts.size)
    out.rec.send_columns(
        entity,
        indexes=time_indexes(k, ts.size),
        columns=rr.VideoFrameReference.columns_nanos(ts),
    )
    return len(data)


def log_jpeg(out: Writer, session: SessionInput, entity: str) -> int:
    """JPEG frames (compressed one at a time; only the JPEG bytes are kept); returns their
    bytes."""
    assert session.iter_frames is not None
    blobs = list(jpeg_frames(session.iter_frames(), quality=JPEG_QUALITY))
    n = len(blobs)
    for k0 in range(0, n, JPEG_BATCH):
        chunk = blobs[k0 : k0 + JPEG_BATCH]
        out.rec.send_columns(
            entity,
            indexes=time_indexes(np.arange(k0, k0 + len(chunk)), n),
            columns=rr.EncodedImage.columns(blob=chunk, media_type=["image/jpeg"] * len(chunk)),
        )
    return sum(len(b) for b in blobs)
