"""Speed and memory of ``tt-viz run`` end to end, beside only decoding the same frames.

Run by hand: ``python benchmarks/bench_pipeline.py [--sessions 5] [--frames 156]``.

Writes synthetic sessions (EndoNeRF layout, PNG, 640x512, no tracks.npz) to a temporary folder,
then in one run:

1. decode-only: read every frame and mask from disk once, as the session loader does;
2. the whole ``tt-viz run`` (tracking from landmarks.json, fitting, prediction, recording with
   H.264 video, output files), with a per-stage breakdown taken from the observer hooks;
3. peak memory (max RSS) of the run for clips of 1x, 2x and 4x the frames, each in a fresh
   process.

Targets: the whole run within 3x of decode-only and under 30 s for 5 x 156 frames; peak memory
flat in the number of frames.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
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

    timers: list[_Timer] = []
    original = cli._open_observer

    def open_observer(*args, **kwargs):
        timer = _Timer(original(*args, **kwargs))
        timers.append(timer)
        return timer

    cli._open_observer = open_observer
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
        cli._open_observer = original
    if res.exit_code != 0:
        raise SystemExit(res.output)
    return total, timers[0].stages


def child(session: Path) -> None:
    """Run once on a session written by the parent; print this process's peak RSS."""
    import tt_viz.cli  # noqa: F401  (imports count as setup)

    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with tempfile.TemporaryDirectory() as tmp:
        timed_run([session], Path(tmp) / "out")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(json.dumps({"before_mb": base / 1024, "peak_mb": peak / 1024}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=5)
    ap.add_argument("--frames", type=int, default=156)
    ap.add_argument("--child", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child is not None:
        child(args.child)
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
    print("\npeak memory of the run, fresh process per clip length (1 session):")
    for frames in (args.frames, 2 * args.frames, 4 * args.frames):
        with tempfile.TemporaryDirectory() as tmp:
            (session,) = write_sessions(Path(tmp), 1, frames)
            proc = subprocess.run(
                [sys.executable, __file__, "--child", str(session)],
                check=True,
                capture_output=True,
                text=True,
            )
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        print(
            f"  {frames:4d} frames: peak RSS {r['peak_mb']:7.1f} MB "
            f"(after imports {r['before_mb']:.1f} MB)"
        )


if __name__ == "__main__":
    main()
