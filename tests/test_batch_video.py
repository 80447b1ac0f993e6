"""A batch session's video encoded from the frames its tracker reads (tt_viz.batch.video): the
same MP4 as encoding the frames directly, each frame read once, whatever the tracker reads."""

from __future__ import annotations

import itertools
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from doubles import Source

from tt_viz.batch.video import FramesTee
from tt_viz.io.tee import QUEUE_FRAMES
from tt_viz.viz.video import encode_h264

N = 40


def _pattern(k: int) -> np.ndarray:
    """Frame ``k``: (48, 64, 3) uint8, a different pattern each."""
    return np.random.default_rng(k).integers(0, 256, (48, 64, 3), dtype=np.uint8)


def _source(n: int = N, bad_at: int | None = None) -> Source:
    return Source(n, bad_at, frame=_pattern)


@pytest.fixture(scope="module")
def direct() -> bytes:
    return encode_h264(_source()(), fps=25.0).data


def test_a_tracker_pass_feeds_the_encoder(direct):
    src = _source()
    with ThreadPoolExecutor(1) as pool:
        tee = FramesTee(src, 25.0, pool)
        seen = [f.sum() for f in tee.frames()]  # the tracker's pass
        again = sum(1 for _ in tee.frames())  # a second pass reads the source again
        video = tee.result()
    assert len(seen) == N and again == N
    assert video == direct
    assert src.read == 2 * N  # the two passes; none for the encoder


@pytest.mark.parametrize("read", [0, 7, N - 1])
def test_frames_the_tracker_did_not_read_the_encoder_reads(direct, read):
    """No tracking (``--use-tracks``), or a first pass stopped early: the video still holds
    every frame, in order."""
    src = _source()
    with ThreadPoolExecutor(1) as pool:
        tee = FramesTee(src, 25.0, pool)
        if read:
            first = tee.frames()
            assert len(list(itertools.islice(first, read))) == read
        video = tee.result()
    assert video == direct


def test_a_tracker_far_ahead_waits_and_a_failed_preparation_stops_the_encoder(monkeypatch):
    # An encoder held back: the tracker's pass gets QUEUE_FRAMES frames ahead of it and waits
    # there (the next frame read, not handed on); let go, the encoder catches up and the pass
    # goes on to the end, the video the same as encoding the frames directly.
    import tt_viz.viz.video as video

    go, encode = threading.Event(), video.encode_h264

    def held(frames, fps):
        assert go.wait(30)
        return encode(frames, fps=fps)

    monkeypatch.setattr(video, "encode_h264", held)
    n = 3 * QUEUE_FRAMES
    src = _source(n=n)
    seen: list[int] = []
    with ThreadPoolExecutor(1) as pool:
        tee = FramesTee(src, 25.0, pool)
        tracker = threading.Thread(target=lambda: seen.extend(1 for _ in tee.frames()))
        tracker.start()
        deadline = time.monotonic() + 30
        while len(seen) < QUEUE_FRAMES and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.3)  # time enough to run far past the queue, were it not bounded
        assert len(seen) == QUEUE_FRAMES and tracker.is_alive()
        assert src.read == QUEUE_FRAMES + 1
        go.set()
        tracker.join(30)
        assert len(seen) == n and not tracker.is_alive()
        mp4 = tee.result()
    assert mp4 == encode(_source(n=n)(), fps=25.0).data
    assert src.read == n  # and the encoder read nothing itself
    monkeypatch.setattr(video, "encode_h264", encode)
    src = _source(n=n)
    with ThreadPoolExecutor(1) as pool:
        tee = FramesTee(src, 25.0, pool)
        assert sum(1 for _ in tee.frames()) == n
        tee.finish(ok=False)
        assert tee.result() is None
    src = _source(bad_at=5)
    with ThreadPoolExecutor(1) as pool:
        tee = FramesTee(src, 25.0, pool)
        with pytest.raises(ValueError, match="frame 5: unreadable"):
            list(tee.frames())
        tee.finish(ok=False)
        assert tee.result() is None
    assert src.read == 5
