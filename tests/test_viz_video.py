"""The session video as an H.264 ``VideoStream``: samples sent in batches while the encoder
runs (memory bounded whatever the length), one per frame, a keyframe every
``KEYFRAME_INTERVAL`` frames that decodes alone to its frame and the frames between decoded from
it; the ``t`` timeline with repeated values (there every frame a keyframe); an encoder failing
midway; an MP4 (tt-viz batch's cached encoding) logged as the same stream; and the other
per-frame columns, sent in slices for the same reason.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import weakref
from pathlib import Path

import av
import numpy as np
import pytest
import rerun as rr

from tt_viz.viz import paths
from tt_viz.viz.columns import t_permille
from tt_viz.viz.inspect import read_columns
from tt_viz.viz.log_video import DISTINCT_T, keyframe_interval, log_h264, log_h264_samples
from tt_viz.viz.video import (
    KEYFRAME_INTERVAL,
    EncodingError,
    VideoSample,
    encode_h264,
    h264_samples,
)
from tt_viz.viz.writer import Writer

ENTITY = paths.video("s")
SIZE = (96, 64)


def _frame(k: int) -> np.ndarray:
    """A smooth test picture whose content moves with ``k`` (H, W, 3) uint8."""
    y, x = np.mgrid[: SIZE[1], : SIZE[0]].astype(np.float64)
    a = 127 + 100 * np.sin((x + 3 * k) / 9.0) * np.cos((y - 2 * k) / 7.0)
    return np.stack([a, 0.6 * a + 40, 255 - a], axis=-1).astype(np.uint8)


def _decode(sample: bytes) -> np.ndarray:
    """One sample decoded with a fresh decoder (so it must be a keyframe): RGB (H, W, 3)."""
    decoder = av.CodecContext.create("h264", "r")
    (frame,) = decoder.decode(av.Packet(sample)) + decoder.decode(None)
    return frame.to_ndarray(format="rgb24")


def _decode_all(samples: list[bytes]) -> list[np.ndarray]:
    """Samples decoded in order by one decoder, one frame each as it goes in: RGB frames."""
    decoder = av.CodecContext.create("h264", "r")
    decoder.thread_count = 1  # no frame threads, whose output lags the input
    out = []
    for sample in samples:
        (frame,) = decoder.decode(av.Packet(sample))
        out.append(frame.to_ndarray(format="rgb24"))
    return out


def _keys(n: int) -> list[list[bool]]:
    """The ``is_keyframe`` rows of an n-frame video: a keyframe every KEYFRAME_INTERVAL."""
    return [[k % KEYFRAME_INTERVAL == 0] for k in range(n)]


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float(10 * np.log10(255.0**2 / mse))


class _Spy:
    """A recording stream that notes, at each ``send_columns``, how many frames the source
    had produced, and forwards everything to a real stream."""

    def __init__(self, rec: rr.RecordingStream, produced: list[int]) -> None:
        self.rec, self.produced, self.sends = rec, produced, []

    def log(self, *args, **kwargs) -> None:
        self.rec.log(*args, **kwargs)

    def send_columns(self, entity, indexes, columns) -> None:
        frames = indexes[0].times
        self.sends.append((self.produced[0], len(frames)))
        self.rec.send_columns(entity, indexes=indexes, columns=columns)


def _recording(path: Path) -> rr.RecordingStream:
    rec = rr.RecordingStream(application_id="tt-viz-test", recording_id=path.stem)
    rec.save(path)
    return rec


PSNR_DB = 26.0
"""These pictures decode at 27.5 dB and more against their own frame (measured, crf 32,
keyframes 10 apart, yuv420p); against the frame before or after at most 22.1."""


def test_samples_are_sent_in_batches_while_the_frames_are_encoded(tmp_path):
    n, batch = 40, 8
    produced, alive, most_alive = [0], [0], [0]

    def frames():
        for k in range(n):
            f = _frame(k)
            alive[0] += 1
            most_alive[0] = max(most_alive[0], alive[0])
            weakref.finalize(f, lambda: alive.__setitem__(0, alive[0] - 1))
            produced[0] += 1
            yield f
            del f

    path = tmp_path / "v.rrd"
    rec = _recording(path)
    spy = _Spy(rec, produced)
    sent = log_h264_samples(Writer(spy), ENTITY, h264_samples(frames()), n, batch=batch)
    rec.flush()
    rec.disconnect()
    # One call per batch, each sent after at most its own frames and one more were made: the
    # first went out with 9 of the 40 frames made, and raw frames never pile up.
    assert [rows for _, rows in spy.sends] == [batch] * (n // batch)
    for i, (made, _) in enumerate(spy.sends):
        assert made <= batch * (i + 1) + 1, spy.sends
    assert spy.sends[0][0] < n
    assert most_alive[0] <= 2
    rows = read_columns(path, ENTITY)
    assert rows["frame"] == list(range(n))
    assert rows["t"] == t_permille(np.arange(n), n).tolist()
    assert rows["VideoStream:is_keyframe"] == _keys(n)
    assert sent == sum(len(bytes(s[0])) for s in rows["VideoStream:sample"])
    static = read_columns(path, ENTITY, static=True)
    assert static["VideoStream:codec"] == [[int(rr.VideoCodec.H264.value)]]
    decoded = _decode_all([bytes(s[0]) for s in rows["VideoStream:sample"]])
    for k, rgb in enumerate(decoded):
        assert _psnr(rgb, _frame(k)) > PSNR_DB, k
        for other in (k - 1, k + 1):
            if 0 <= other < n:
                assert _psnr(rgb, _frame(other)) < PSNR_DB, (k, other)


def _nal_types(data: bytes) -> set[int]:
    return {data[i + 3] & 0x1F for i in range(len(data) - 3) if data[i : i + 3] == b"\0\0\1"}


def test_keyframes_are_annex_b_with_their_parameter_sets_every_interval():
    n = 2 * KEYFRAME_INTERVAL + 3
    samples = list(h264_samples(_frame(k) for k in range(n)))
    assert [s.frame for s in samples] == list(range(n))
    assert [[s.keyframe] for s in samples] == _keys(n)
    for s in samples:
        assert s.data[:4] == b"\x00\x00\x00\x01"
        if s.keyframe:
            assert {7, 8, 5} <= _nal_types(s.data)  # SPS, PPS, IDR slice: decodes with no other
            assert _psnr(_decode(s.data), _frame(s.frame)) > PSNR_DB
        else:
            assert 1 in _nal_types(s.data) and 5 not in _nal_types(s.data)  # a P slice
    # Every frame a keyframe where asked (sessions whose t repeats values).
    every = list(h264_samples((_frame(k) for k in range(4)), keyframe_interval=1))
    assert all(s.keyframe for s in every)


def test_every_frame_is_a_keyframe_where_t_repeats_values():
    assert keyframe_interval(DISTINCT_T) == KEYFRAME_INTERVAL
    assert keyframe_interval(DISTINCT_T + 1) == 1
    assert keyframe_interval(None) == 1


def test_a_long_mp4_with_frames_between_keyframes_is_on_the_frame_timeline_only(
    tmp_path, caplog, monkeypatch
):
    # An MP4 is logged as encoded (tt-viz batch's cache): one over DISTINCT_T frames with
    # P-frames cannot go on t, where only the last frame of each value would be.
    from tt_viz.viz import log_video

    monkeypatch.setattr(log_video, "DISTINCT_T", 12)
    n = 15
    mp4 = encode_h264((_frame(k) for k in range(n)), fps=10.0).data
    path = tmp_path / "long.rrd"
    rec = _recording(path)
    with caplog.at_level(logging.WARNING):
        log_h264(Writer(rec), ENTITY, mp4)
    rec.flush()
    rec.disconnect()
    rows = read_columns(path, ENTITY)
    assert rows["frame"] == list(range(n))
    assert rows.get("t", [None] * n) == [None] * n  # no row on t
    assert "frame timeline only" in caplog.text


def test_t_timeline_gets_the_last_frame_of_each_repeated_value(tmp_path):
    # 1,500 frames: normalised time in per-mille repeats values; a sample's time is its
    # presentation time, so each t value gets one sample, the frame the other entities'
    # latest rows at that t show (the last), and the frame timeline gets every frame.
    n = 1500
    samples = (VideoSample(k, k.to_bytes(2, "big"), True) for k in range(n))
    path = tmp_path / "t.rrd"
    rec = _recording(path)
    log_h264_samples(Writer(rec), ENTITY, samples, n, batch=64)
    rec.flush()
    rec.disconnect()
    rows = read_columns(path, ENTITY)
    assert rows["frame"] == list(range(n))
    t_all = t_permille(np.arange(n), n)
    with_t = [(f, t) for f, t in zip(rows["frame"], rows["t"], strict=True) if t is not None]
    assert [t for _, t in with_t] == list(range(1001))
    for f, t in with_t:
        assert f == int(np.flatnonzero(t_all == t)[-1])
    assert [int.from_bytes(bytes(s[0]), "big") for s in rows["VideoStream:sample"]] == list(
        range(n)
    )


def test_an_encoder_failing_midway_ends_the_video_there(tmp_path, caplog):
    def samples():
        for k in range(5):
            yield VideoSample(k, b"\0\0\0\1" + bytes([k]), True)
        raise EncodingError("H.264 encoding failed at frame 5: out of luck")

    path = tmp_path / "f.rrd"
    rec = _recording(path)
    with caplog.at_level(logging.WARNING):
        sent = log_h264_samples(Writer(rec), ENTITY, samples(), 10, batch=2)
    rec.flush()
    rec.disconnect()
    assert sent == 5 * 5 - 5  # the last, unsent batch (frame 4) is not counted
    assert read_columns(path, ENTITY)["frame"] == [0, 1, 2, 3]
    assert "frame 5" in caplog.text and "the video stops there" in caplog.text


def test_an_mp4_is_logged_as_the_same_stream(tmp_path):
    n = 12
    mp4 = encode_h264((_frame(k) for k in range(n)), fps=10.0).data
    path = tmp_path / "m.rrd"
    rec = _recording(path)
    sent = log_h264(Writer(rec), ENTITY, mp4)
    rec.flush()
    rec.disconnect()
    rows = read_columns(path, ENTITY)
    assert rows["frame"] == list(range(n))
    assert rows["VideoStream:is_keyframe"] == _keys(n)
    direct = list(h264_samples((_frame(k) for k in range(n)), fps=10.0))
    assert abs(sent - sum(len(s.data) for s in direct)) < 0.01 * sent
    samples = [bytes(s[0]) for s in rows["VideoStream:sample"]]
    assert all(s[:4] == b"\x00\x00\x00\x01" for s in samples)  # Annex B, not the MP4's lengths
    for k, (rgb, want) in enumerate(
        zip(_decode_all(samples), _decode_all([s.data for s in direct]), strict=True)
    ):
        np.testing.assert_array_equal(rgb, want)
        assert _psnr(rgb, _frame(k)) > PSNR_DB


def test_long_per_frame_columns_are_sent_in_slices(tmp_path, monkeypatch):
    # Not only the video: every entity's rows go out SEND_ROWS at a time, instances and all.
    from tt_viz.viz import columns

    n = 600
    lengths = np.arange(n) % 4  # 0..3 points a row
    xy = np.arange(2 * lengths.sum(), dtype=np.float64).reshape(-1, 2)
    cols = columns.Columns.of(
        "pts", rr.Points2D, {"positions": xy}, np.arange(n), n, lengths=lengths
    )
    path = tmp_path / "c.rrd"
    rec = _recording(path)
    spy = _Spy(rec, [0])
    columns.send(spy, cols)
    rec.flush()
    rec.disconnect()
    assert [rows for _, rows in spy.sends] == [256, 256, 88]
    rows = read_columns(path, "pts")
    assert rows["frame"] == list(range(n))
    assert [len(p or []) for p in rows["Points2D:positions"]] == lengths.tolist()
    back = [q for p in rows["Points2D:positions"] if p for q in p]
    np.testing.assert_array_equal(np.asarray(back), xy)


_ENCODE = """
import hashlib, os, sys
import numpy as np
if sys.argv[1] == "pinned":
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
from tt_viz.viz.video import encode_h264
base = np.random.default_rng(0).integers(0, 255, (128, 160, 3), dtype=np.uint8)
print(hashlib.sha1(encode_h264([np.roll(base, k, axis=1) for k in range(20)]).data).hexdigest())
"""


@pytest.mark.skipif(
    not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2,
    reason="needs two CPUs and CPU affinity",
)
def test_the_same_frames_give_the_same_bytes_whatever_the_cores():
    """x264 runs one thread: an encoder pinned to one CPU writes the bytes one with every CPU
    writes (x264's default, 1.5 threads per core, gave other bytes on one core than on two)."""
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    digests = []
    for cpus in ("pinned", "all"):
        done = subprocess.run(
            [sys.executable, "-c", _ENCODE, cpus], env=env, capture_output=True, text=True
        )
        assert done.returncode == 0, done.stderr
        digests.append(done.stdout.strip())
    assert len(digests[0]) == 40 and digests[0] == digests[1]
