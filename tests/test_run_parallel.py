"""What ``tt-viz run`` does side by side: frames decoded once for two readers
(:mod:`tt_viz.io.tee`), each session's frames shared by its tracker and its video, and the model
selection's fits on worker processes (:mod:`tt_viz.commands.parallel`), none of it changing a
number."""

from __future__ import annotations

import itertools
import threading
import time
import warnings
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from doubles import Source, region_demo
from sklearn.exceptions import ConvergenceWarning

from tt_viz.batch.cluster import usable_cores
from tt_viz.commands.parallel import fit_pool
from tt_viz.io.tee import AHEAD_FRAMES, QUEUE_FRAMES, FrameTee, TeeStopped, read_ahead

N = 40


def _numbers(frames) -> list[int]:
    return [int(f[0, 0, 0]) for f in frames]


def _on_thread(fn):
    """Run ``fn`` on a thread; its result (or error) from ``.result()``."""
    box: list = []

    def run() -> None:
        try:
            box.append(("ok", fn()))
        except BaseException as err:
            box.append(("err", err))

    thread = threading.Thread(target=run, daemon=True)
    thread.start()

    def result(timeout: float = 30):
        thread.join(timeout)
        assert box, "the thread did not finish"
        kind, value = box[0]
        if kind == "err":
            raise value
        return value

    return result


@pytest.mark.parametrize("read", [0, 7, N])
def test_the_second_reader_gets_every_frame_in_order_whatever_the_first_read(read):
    src = Source()
    tee = FrameTee(src)
    second = _on_thread(lambda: _numbers(tee.stream()))
    first = tee.frames()
    assert _numbers(itertools.islice(first, read)) == list(range(read))
    if read == N:
        assert next(first, None) is None  # the pass ends: every frame went through
    tee.finish()
    assert second() == list(range(N))
    assert src.read == (N if read == N else read + N)  # the rest read by the second reader
    assert _numbers(tee.frames()) == list(range(N))  # a later pass reads the source again


def test_a_first_reader_waits_for_the_second_and_goes_on_when_it_leaves():
    src = Source(n=3 * QUEUE_FRAMES)
    tee = FrameTee(src)
    seen: list[int] = []
    first = _on_thread(lambda: [seen.append(int(f[0, 0, 0])) for f in tee.frames()])
    deadline = time.monotonic() + 30
    while len(seen) < QUEUE_FRAMES and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.3)  # time enough to run far past the queue, were it not bounded
    assert len(seen) == QUEUE_FRAMES and src.read == QUEUE_FRAMES + 1
    stream = tee.stream()
    assert _numbers(itertools.islice(stream, 5)) == list(range(5))
    stream.close()  # the second reader leaves early: the first no longer waits
    first()
    assert seen == list(range(3 * QUEUE_FRAMES))


def test_a_failed_first_reader_stops_the_second_and_a_restart_reads_the_source():
    tee = FrameTee(Source(bad_at=5))
    second = _on_thread(lambda: _numbers(tee.stream()))
    with pytest.raises(ValueError, match="frame 5"):
        list(tee.frames())
    tee.finish(ok=False)
    with pytest.raises(TeeStopped):
        second()
    # A second reader starting over (e.g. the JPEG fallback) reads the source itself, and the
    # first reader never waits for the stream it left.
    src = Source()
    tee = FrameTee(src)
    assert _numbers(itertools.islice(tee.stream(), 0)) == []
    again = tee.stream()
    assert _numbers(tee.frames()) == list(range(N))
    assert _numbers(again) == list(range(N))


def test_read_ahead_gives_the_same_items_and_raises_where_the_reader_reaches_an_error():
    src = Source()
    ahead = read_ahead(src)
    assert _numbers(ahead()) == list(range(N))
    assert _numbers(ahead()) == list(range(N))  # each call a fresh pass
    bad = read_ahead(Source(bad_at=5))()
    assert _numbers(itertools.islice(bad, 5)) == list(range(5))
    with pytest.raises(ValueError, match="frame 5"):
        next(bad)
    # A reader that stops early stops the thread, which got a few frames ahead at most.
    src = Source()
    it = read_ahead(src, frames=AHEAD_FRAMES)()
    assert _numbers(itertools.islice(it, 3)) == [0, 1, 2]
    time.sleep(0.2)
    assert src.read <= 3 + AHEAD_FRAMES + 1
    before = threading.active_count()
    it.close()
    assert threading.active_count() == before - 1


def _square(x: int) -> int:
    if x == 3:
        warnings.warn(f"three: {x}", UserWarning, stacklevel=1)
    return x * x


def test_the_fit_pool_maps_in_order_and_raises_the_workers_warnings():
    assert usable_cores() >= 1
    with fit_pool(1) as mapper:
        assert mapper is map
    with fit_pool(2) as mapper:
        with pytest.warns(UserWarning, match="three: 3"):
            assert list(mapper(_square, range(10))) == [x * x for x in range(10)]
        assert list(mapper(_square, [4])) == [16]  # one job: here


def test_model_selection_on_the_pool_is_the_serial_one():
    from tt_viz.learn.estimator import ToolTissueModel
    from tt_viz.learn.selection import ModelSelection

    rng = np.random.default_rng(3)
    demos = [region_demo(rng, f"d{i}", T=40, noise_px=1.0) for i in range(3)]
    new = region_demo(rng, "new", T=40, noise_px=1.0)
    grid = {"n_components": (2, 3), "reg_covar": (1e-3,)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        serial = ModelSelection(**grid).fit(demos)
        with fit_pool(2) as mapper:
            pooled = ModelSelection(**grid).fit(demos, mapper=mapper)
            model = ToolTissueModel(**pooled.best_params_).fit(demos, mapper=mapper)
    assert pooled.result_ == serial.result_ and pooled.best_params_ == serial.best_params_
    alone = ToolTissueModel(**serial.best_params_).fit(demos).predict(new)
    assert np.array_equal(model.predict(new).xy, alone.xy)


@pytest.mark.slow
def test_a_run_decodes_each_frame_once_for_its_tracker_and_its_video(tmp_path, monkeypatch):
    import tt_viz.io.frames as frames_io
    from tt_viz.cli import main
    from tt_viz.commands import parallel
    from tt_viz.synthetic import make_demonstrations, write_session
    from tt_viz.viz import paths
    from tt_viz.viz.inspect import read_columns

    scenes = make_demonstrations(3, n_frames=30, seed=3)
    dirs = [write_session(s, tmp_path / s.name, tracks=False) for s in scenes]
    args = ["run", *map(str, dirs[:2]), "--test", str(dirs[2]), "-q"]
    reads: Counter[Path] = Counter()
    read_image = frames_io.read_image

    def counted(path, *a, **k):
        reads[Path(path)] += 1
        return read_image(path, *a, **k)

    monkeypatch.setattr(frames_io, "read_image", counted)
    res = CliRunner().invoke(main, [*args, "--out", str(tmp_path / "shared")])
    assert res.exit_code == 0, res.output
    images = {p: n for p, n in reads.items() if p.parent.name == "images"}
    assert len(images) == 3 * 30
    first = {d / "images" / sorted(p.name for p in (d / "images").iterdir())[0] for d in dirs}
    assert all(n == (2 if p in first else 1) for p, n in images.items())  # + the size, on open
    # The same run with every reader decoding its own frames: the same files and video.
    monkeypatch.setattr(parallel.SharedFrames, "session", lambda self, s: s)
    monkeypatch.setattr(parallel.SharedFrames, "tracks_ready", lambda self, *a: None)
    res = CliRunner().invoke(main, [*args, "--out", str(tmp_path / "alone")])
    assert res.exit_code == 0, res.output
    for name in ("predictions.csv", "metrics.json"):
        assert (tmp_path / "shared" / name).read_bytes() == (tmp_path / "alone" / name).read_bytes()
    for s in scenes:
        video = [
            read_columns(tmp_path / o / "recording.rrd", paths.video(s.name))
            for o in ("shared", "alone")
        ]
        assert video[0] == video[1] and len(video[0]["frame"]) == 30


class _Seen:
    """An observer that keeps the sessions it is told of."""

    def __init__(self) -> None:
        self.started = []

    def session_started(self, session) -> None:
        self.started.append(session)


def test_shared_frames_run_opencv_on_one_thread_and_end_the_video_on_an_error():
    import cv2

    from tt_viz.commands.parallel import SharedFrames
    from tt_viz.io.landmarks import Annotation
    from tt_viz.records import SessionInput

    before = cv2.getNumThreads()
    src = Source()
    session = SessionInput("s", Annotation(0, ()), None, (8, 8), iter_frames=src, n_frames=N)
    seen = _Seen()
    with pytest.raises(RuntimeError, match="tracker failed"):
        with SharedFrames(seen) as shared:
            assert cv2.getNumThreads() == 1
            given = shared.session(session)
            shared.session_started(given)
            video = _on_thread(lambda: _numbers(seen.started[0].iter_frames()))
            assert _numbers(itertools.islice(given.iter_frames(), 5)) == list(range(5))
            raise RuntimeError("tracker failed")
    assert cv2.getNumThreads() == before
    with pytest.raises(TeeStopped):
        video()  # the video's stream ends: it does not wait for frames that never come
