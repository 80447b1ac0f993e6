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

Targets: the whole run within 2x of decode-only for 5 x 156 frames, nothing else running (each
frame is decoded once in a run, on a thread beside the tracker: decode-only is its floor on one
core); the run's memory growth flat in the number of frames (the marginal MB per 1000 frames
near zero).
"""

from __future__ import annotations

import argparse
import cProfile
import gc
import json
import os
import pstats
import resource
import statistics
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


def _sessions(root: Path, n: int, frames: int) -> list[Path]:
    """The sessions under ``root``: those written there before with the same counts, or new."""
    stamp = root / "written.json"
    if stamp.exists() and json.loads(stamp.read_text()) == [n, frames]:
        return sorted(p for p in root.iterdir() if p.is_dir())
    dirs = write_sessions(root, n, frames)
    stamp.write_text(json.dumps([n, frames]))
    return dirs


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


STAGES = {
    "session_started": "regions, frames, tool pose, 3D",
    "tracks_ready": "tracking (frames + masks decoded, LK)",
    "tissue_ready": "regions, frames, tool pose, 3D",
    "tool_ready": "regions, frames, tool pose, 3D",
    "geometry_ready": "regions, frames, tool pose, 3D",
    "model_fitted": "EM fit of the chosen model(s)",
    "prediction_ready": "predictions (GMR, online, contact)",
    "run_finished": "metrics",
    "close": "output files written",
}
"""The stage charged with the time up to each observer hook (from the mark before), by the
hook's name (the first ``session_started``: the start); the hooks' own time is the recording's
logging, except ``run_finished``'s, which waits for the video thread first."""


class _Timer:
    """Wraps an observer and charges wall and CPU time (this process's) to the stage that ends
    at each hook (:data:`STAGES`); ``mark(stage)`` charges a stage between hooks."""

    def __init__(self, inner: object, since: tuple[float, float]) -> None:
        self.inner = inner
        self.stages: dict[str, list[float]] = {}
        self._last = since  # (wall, CPU) when the run started

    def mark(self, stage: str) -> None:
        now = (time.perf_counter(), time.process_time())
        wall, cpu = self.stages.get(stage, (0.0, 0.0))
        self.stages[stage] = [wall + now[0] - self._last[0], cpu + now[1] - self._last[1]]
        self._last = now

    def __getattr__(self, name: str):
        hook = getattr(self.inner, name)
        if name not in STAGES:
            return hook

        def wrapped(*args, **kwargs):
            first = name == "session_started" and not self.stages
            self.mark("start: imports, recording opened" if first else STAGES[name])
            result = hook(*args, **kwargs)
            after = {"run_finished": "video thread awaited, summary logged"}
            self.mark(after.get(name, "recording (logging, flush)"))
            return result

        return wrapped


def timed_run(
    dirs: list[Path], out: Path
) -> tuple[float, float, dict[str, list[float]], dict[str, float]]:
    """One ``tt-viz run`` in this process: its wall time, CPU time (this process and the workers
    it waited for), the per-stage wall and CPU time, and the run's ``video_bytes``."""
    from click.testing import CliRunner

    import tt_viz.cli as cli
    import tt_viz.commands.run as run_command
    from tt_viz.learn.selection import ModelSelection

    timers: list[_Timer] = []
    original, select = run_command._open_observer, ModelSelection.fit

    def open_observer(*args, **kwargs):
        timer = _Timer(original(*args, **kwargs), since)
        timers.append(timer)
        return timer

    def selection_fit(self, *args, **kwargs):
        timers[-1].mark(STAGES["tissue_ready"])
        try:
            return select(self, *args, **kwargs)
        finally:
            timers[-1].mark("model selection (fold fits)")

    run_command._open_observer = open_observer
    ModelSelection.fit = selection_fit
    try:
        cpu0 = _cpu()
        start = time.perf_counter()
        since = (start, time.process_time())
        if len(dirs) > 1:
            split = [*map(str, dirs[:-1]), "--test", str(dirs[-1])]
        else:
            split = [str(dirs[0]), "--test-frames", str(28)]
        args = ["run", *split, "--out", str(out), "-q"]
        res = CliRunner().invoke(cli.main, args, catch_exceptions=False)
        total = time.perf_counter() - start
        cpu = _cpu() - cpu0
        _stop_fork_server()
    finally:
        run_command._open_observer = original
        ModelSelection.fit = select
    if res.exit_code != 0:
        raise SystemExit(res.output)
    timers[0].mark("run folder committed, summary")
    return total, cpu, timers[0].stages, dict(timers[0].inner.video_bytes)


def _cpu() -> float:
    """CPU seconds of this process, of its children that ended, and of the fork server's
    (``tt-viz run``'s fit workers are forked from it, which reaps them): its own and its ended
    children's, from ``/proc`` (Linux)."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime + _fork_server_cpu()


def _fork_server_cpu() -> float:
    from multiprocessing import forkserver

    pid = getattr(forkserver._forkserver, "_forkserver_pid", None)
    if pid is None:
        return 0.0
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return sum(int(f) for f in fields[11:15]) / os.sysconf("SC_CLK_TCK")  # utime .. cstime


def _stop_fork_server() -> None:
    """Stop the fork server a run started, so that the next run starts its own, as a fresh
    ``tt-viz run`` process does."""
    from multiprocessing import forkserver

    stop = getattr(forkserver._forkserver, "_stop", None)
    if stop is not None:
        stop()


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


def profiled_run(dirs: list[Path], out: Path, top: int) -> None:
    """One more run under cProfile (every thread of this process, the main one apart), its
    ``top`` functions by own CPU time (each thread's: what a loaded machine takes from the run
    is not counted); the fit workers are not profiled."""
    threads: list[tuple[str, cProfile.Profile]] = []
    run = threading.Thread.run

    def profiled(self: threading.Thread) -> None:
        prof = cProfile.Profile(time.thread_time)
        threads.append((self.name, prof))
        prof.enable()
        try:
            run(self)
        finally:
            prof.disable()

    main = cProfile.Profile(time.thread_time)
    threading.Thread.run = profiled  # type: ignore[method-assign]
    try:
        main.enable()
        total, cpu, _, _ = timed_run(dirs, out)
        main.disable()
    finally:
        threading.Thread.run = run  # type: ignore[method-assign]
    print(f"\ncProfile of one more run ({total:.1f} s wall, {cpu:.1f} s CPU, profiled):")
    print("main thread, by own CPU time:")
    _print_stats(pstats.Stats(main), top)
    others = [p for _, p in threads if p.getstats()]
    if others:
        stats = pstats.Stats(others[0])
        for p in others[1:]:
            stats.add(p)
        print(f"the other {len(others)} threads ({', '.join(sorted({n for n, _ in threads}))}):")
        _print_stats(stats, top // 2)


def _print_stats(stats: pstats.Stats, top: int) -> None:
    rows = sorted(stats.stats.items(), key=lambda kv: -kv[1][2])[:top]  # type: ignore[attr-defined]
    print("    own s  cumul s    calls  function")
    for (file, line, name), (_, calls, own, cumulative, _) in rows:
        where = name if file == "~" else f"{Path(file).name}:{line}({name})"
        print(f"  {own:7.2f}  {cumulative:7.2f}  {calls:7d}  {where}")


def _median(values: list[float]) -> float:
    return statistics.median(values)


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
    ap.add_argument("--repeat", type=int, default=1, help="rounds of decode-only and run")
    ap.add_argument("--profile", type=int, default=0, metavar="N", help="cProfile's top N")
    ap.add_argument("--tracemalloc", action="store_true", help="also trace Python allocations")
    ap.add_argument("--memory-only", action="store_true", help="only the memory table")
    ap.add_argument("--no-memory", action="store_true", help="no memory table")
    ap.add_argument(
        "--sessions-dir", type=Path, default=None, help="write the sessions here, or reuse them"
    )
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
    n = args.sessions * args.frames
    rounds: list[tuple[float, float, float, dict[str, list[float]]]] = []
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        dirs = _sessions(args.sessions_dir or Path(tmp) / "sessions", args.sessions, args.frames)
        print(
            f"{args.sessions} sessions x {args.frames} frames (640x512 PNG) in "
            f"{time.perf_counter() - t0:.1f} s"
        )
        print("\nround  decode-only s   run s  run CPU s  run / decode-only")
        for r in range(args.repeat):
            decode = min(decode_only(dirs), decode_only(dirs))
            total, cpu, stages, _ = timed_run(dirs, Path(tmp) / f"out{r}")
            size = (Path(tmp) / f"out{r}" / "recording.rrd").stat().st_size / 1e6
            rounds.append((decode, total, cpu, stages))
            print(
                f"  {r + 1:3d}  {decode:13.2f}  {total:6.2f}  {cpu:9.1f}  {total / decode:8.2f}x",
                flush=True,
            )
        if args.profile:
            profiled_run(dirs, Path(tmp) / "profiled", args.profile)
    decode = _median([d for d, *_ in rounds])
    total = _median([t for _, t, *_ in rounds])
    ratio = _median([t / d for d, t, *_ in rounds])
    print(f"\n{len(rounds)} round(s), medians:")
    print(f"decode only (frames + masks): {decode:6.2f} s  ({n / decode:.0f} frames/s)")
    print(
        f"tt-viz run, whole:            {total:6.2f} s  ({n / total:.0f} frames/s), "
        f"recording {size:.1f} MB"
    )
    print(f"run / decode-only:            {ratio:6.2f}x   (target <= 2x)")
    print("\nper stage (median wall s, CPU s of this process; CPU / wall > 1: threads overlap):")
    names = {name for *_, stages in rounds for name in stages}
    table = {
        name: (
            _median([st.get(name, [0.0, 0.0])[0] for *_, st in rounds]),
            _median([st.get(name, [0.0, 0.0])[1] for *_, st in rounds]),
        )
        for name in names
    }
    for name, (wall, cpu) in sorted(table.items(), key=lambda kv: -kv[1][0]):
        print(f"  {name:<42}{wall:7.2f}  {cpu:7.2f}")
    if not args.no_memory:
        memory_table(lengths, args.tracemalloc)


if __name__ == "__main__":
    main()
