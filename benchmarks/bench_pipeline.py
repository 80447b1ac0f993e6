"""Speed and memory of ``tt-viz run`` end to end, beside only decoding the same frames.

Run by hand: ``python benchmarks/bench_pipeline.py [--sessions 5] [--frames 156]
[--lengths 156,1560,3120] [--tracemalloc] [--memory-only]``.

Writes synthetic sessions (EndoNeRF layout, PNG, 640x512, no tracks.npz) to a temporary folder,
then in one run:

1. decode-only: read every frame and mask from disk once, as the session loader does;
2. the whole ``tt-viz run`` (tracking from landmarks.json, fitting, prediction, recording with
   H.264 video, output files), with a per-stage breakdown taken from the observer hooks;
3. the run's own memory for one session of 1x, 10x and 20x the frames (``--lengths``), each in
   a fresh process: the resident set (``/proc/self/statm``) is sampled on a thread every 10 ms
   while the run goes, and its peak is reported above the process's own baseline taken after
   the imports (``--tracemalloc`` adds tracemalloc's peak of traced allocations, which slows
   the run). The process's lifetime high-water mark (``ru_maxrss``) is printed beside it: it
   includes the setup, so it cannot show the run's growth on its own.

Targets: the whole run within 3x of decode-only and under 30 s for 5 x 156 frames; the run's
memory growth flat in the number of frames (the marginal MB per 1000 frames near zero).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
import tracemalloc
from pathlib import Path

import cv2


def write_sessions(root: Path, n: int, frames: int) -> list[Path]:
    from tt_viz.synthetic import make_demonstrations, write_session

    return [
        write_session(s, root / s.name, layout="endonerf", image_format="png", tracks=False)
        for s in make_demonstrations(n, n_frames=frames, seed=0)
    ]


def decode_only(dirs: list[Path]) -> float:
    from tt_viz.io.session import load_session

    start = time.perf_counter()
    for d in dirs:
        s = load_session(d)
        for _ in s.iter_frames():
            pass
        for _ in s.iter_masks():
            pass
    return time.perf_counter() - start


class _Timer:
    """Wraps an observer and charges wall time to the stage each hook ends."""

    def __init__(self, inner: object) -> None:
        self.inner = inner
        self.stages: dict[str, float] = {}
        self._last = time.perf_counter()

    def _mark(self, stage: str) -> None:
        now = time.perf_counter()
        self.stages[stage] = self.stages.get(stage, 0.0) + now - self._last
        self._last = now

    def __getattr__(self, name: str):
        hook = getattr(self.inner, name)
        stage = {
            "session_started": "session start (video encode on a worker thread)",
            "tracks_ready": "tracks handed over",
            "tissue_ready": "regions + frames (+ logging)",
            "tool_ready": "tool pose (+ logging)",
            "model_fitted": "TP-GMM fit (+ logging)",
            "prediction_ready": "GMR predict + errors (+ logging)",
            "run_finished": "summary (+ logging)",
            "close": "flush recording",
        }.get(name)

        def wrapped(*args, **kwargs):
            if stage is not None:
                self._mark("tracking" if name == "tracks_ready" else "(between hooks)")
            result = hook(*args, **kwargs)
            if stage is not None:
                self._mark(stage)
            return result

        return wrapped


def timed_run(dirs: list[Path], out: Path) -> tuple[float, dict[str, float]]:
    from click.testing import CliRunner

    import tt_viz.cli as cli
    import tt_viz.commands.run as run_command

    timers: list[_Timer] = []
    original = run_command._open_observer

    def open_observer(*args, **kwargs):
        timer = _Timer(original(*args, **kwargs))
        timers.append(timer)
        return timer

    run_command._open_observer = open_observer
    try:
        start = time.perf_counter()
        if len(dirs) > 1:
            split = [*map(str, dirs[:-1]), "--test", str(dirs[-1])]
        else:
            split = [str(dirs[0]), "--test-frames", str(28)]
        args = ["run", *split, "--out", str(out), "-q"]
        res = CliRunner().invoke(cli.main, args, catch_exceptions=False)
        total = time.perf_counter() - start
    finally:
        run_command._open_observer = original
    if res.exit_code != 0:
        raise SystemExit(res.output)
    return total, timers[0].stages


def rss_mb() -> float:
    """This process's resident set now, in MB (Linux ``/proc/self/statm``)."""
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


class RssSampler:
    """Samples :func:`rss_mb` on a daemon thread every ``interval_s`` and keeps the peak."""

    def __init__(self, interval_s: float = 0.01) -> None:
        self.interval_s = interval_s
        self.peak_mb = rss_mb()
        self.samples = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def _loop(self) -> None:
        while not self._stop.is_set():
            self.peak_mb = max(self.peak_mb, rss_mb())
            self.samples += 1
            self._stop.wait(self.interval_s)

    def __enter__(self) -> RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.peak_mb = max(self.peak_mb, rss_mb())


def child(session: Path, trace: bool) -> None:
    """Run once on a session written by the parent; print the run's memory as JSON (MB)."""
    import tt_viz.cli  # noqa: F401  (imports count as setup)

    gc.collect()
    base = rss_mb()
    if trace:
        tracemalloc.start()
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp, RssSampler() as sampler:
        timed_run([session], Path(tmp) / "out")
    seconds = time.perf_counter() - start
    traced = tracemalloc.get_traced_memory()[1] / 2**20 if trace else None
    out = {
        "baseline_mb": base,
        "peak_mb": sampler.peak_mb,
        "growth_mb": sampler.peak_mb - base,
        "after_mb": rss_mb(),
        "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "tracemalloc_peak_mb": traced,
        "samples": sampler.samples,
        "seconds": seconds,
    }
    print(json.dumps(out))


def memory_table(lengths: list[int], trace: bool) -> None:
    """The run's memory above its own baseline, one fresh process per clip length."""
    print(
        "\nthe run's memory, 1 session, fresh process per clip length "
        "(RSS sampled every 10 ms during the run):"
    )
    head = "  frames  baseline    peak  growth  kB/frame  after  maxrss   run s"
    print(head + ("  tracemalloc" if trace else ""))
    rows = []
    for frames in lengths:
        with tempfile.TemporaryDirectory() as tmp:
            (session,) = write_sessions(Path(tmp), 1, frames)
            cmd = [sys.executable, __file__, "--child", str(session)]
            proc = subprocess.run(
                cmd + (["--tracemalloc"] if trace else []),
                capture_output=True,
                text=True,
            )
            if proc.returncode != 0:
                raise SystemExit(f"{frames} frames: the run failed\n{proc.stderr}")
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        rows.append((frames, r))
        line = (
            f"  {frames:6d}  {r['baseline_mb']:8.1f}  {r['peak_mb']:6.1f}  {r['growth_mb']:6.1f}"
            f"  {1024 * r['growth_mb'] / frames:8.1f}  {r['after_mb']:5.0f}  {r['maxrss_mb']:6.0f}"
            f"  {r['seconds']:6.1f}"
        )
        if trace:
            line += f"  {r['tracemalloc_peak_mb']:11.1f}"
        print(line, flush=True)
    (f0, r0) = rows[0]
    for frames, r in rows[1:]:
        slope = 1000 * (r["growth_mb"] - r0["growth_mb"]) / (frames - f0)
        print(
            f"  {frames} vs {f0} frames: {frames / f0:.1f}x the frames, "
            f"{r['growth_mb'] / max(r0['growth_mb'], 1e-9):.2f}x the growth, "
            f"{r['peak_mb'] / r0['peak_mb']:.2f}x the peak; "
            f"marginal {slope:+.1f} MB per 1000 frames"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=5)
    ap.add_argument("--frames", type=int, default=156)
    ap.add_argument(
        "--lengths",
        type=lambda v: [int(x) for x in v.split(",")],
        default=None,
        help="clip lengths (frames) for the memory table; default 1x, 10x and 20x --frames",
    )
    ap.add_argument("--tracemalloc", action="store_true", help="also trace Python allocations")
    ap.add_argument("--memory-only", action="store_true", help="only the memory table")
    ap.add_argument("--child", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child is not None:
        child(args.child, args.tracemalloc)
        return
    lengths = args.lengths or [args.frames, 10 * args.frames, 20 * args.frames]
    if args.memory_only:
        memory_table(lengths, args.tracemalloc)
        return
    cv2.setNumThreads(cv2.getNumThreads())
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        dirs = write_sessions(Path(tmp) / "sessions", args.sessions, args.frames)
        print(
            f"wrote {args.sessions} sessions x {args.frames} frames (640x512 PNG) in "
            f"{time.perf_counter() - t0:.1f} s"
        )
        decode = decode_only(dirs)
        decode = min(decode, decode_only(dirs))
        total, stages = timed_run(dirs, Path(tmp) / "out")
        size = (Path(tmp) / "out" / "recording.rrd").stat().st_size / 1e6
    n = args.sessions * args.frames
    print(f"\ndecode only (frames + masks): {decode:6.2f} s  ({n / decode:.0f} frames/s)")
    print(
        f"tt-viz run, whole:            {total:6.2f} s  ({n / total:.0f} frames/s), "
        f"recording {size:.1f} MB"
    )
    print(f"run / decode-only:            {total / decode:6.2f}x   (target <= 3x)")
    print(f"under 30 s:                   {'yes' if total < 30 else 'NO'}")
    print("\nper stage (wall s):")
    for stage, seconds in sorted(stages.items(), key=lambda kv: -kv[1]):
        print(f"  {stage:<36}{seconds:7.2f}")
    memory_table(lengths, args.tracemalloc)


if __name__ == "__main__":
    main()
