"""``tt-viz batch`` on 1 and 2 Dask workers beside ``tt-viz run`` on the same sessions.

Run by hand: ``python benchmarks/bench_batch.py [--sessions 16] [--frames 156] [--repeat 3]``.

Writes synthetic sessions (EndoNeRF layout, PNG, 640x512, no tracks.npz) to a temporary folder,
the last one held out, then in one run, each command in a fresh process:

1. ``tt-viz run`` on every session (tracking from landmarks.json, model selection, fit,
   prediction, one recording with every session's video);
2. ``tt-viz batch --workers 1`` and ``--workers 2`` (a LocalCluster started and stopped by the
   command, its start-up included; a fresh output folder each, so nothing is skipped).

It prints the wall times and the CPU time of each command (its processes together: with a
machine shared with other work the CPU times are the steadier figure), the wall time of each
stage of the batches (``start``: the cluster; ``other``: the process's start and the cluster's
stop), the speed-up from 1 to 2 workers (with the cores each batch kept busy, and the speed-up
that 2 workers' CPU time spread evenly over the cores would give: its ceiling on this machine,
since one worker's tracking, encoding and BLAS threads already use more than one core), the
overhead of ``batch --workers 1`` over ``run``, the peak resident memory of each worker process
(sampled every 50 ms) and checks that the three ``predictions.csv`` are the same bytes. With
``--repeat N`` the three commands run N rounds, one after another, and each command's round of
median wall time is reported. Targets (2-core machine, nothing else running, 16 x 156): speed-up
at least 1.6x, overhead at most 10 %.

With ``--pin`` each command runs pinned to as many cores as it has workers (its CPU affinity,
which its processes inherit and the batch counts its cores by): ``run`` and ``batch --workers
1`` on one core, ``--workers 2`` on two. One worker then cannot spread its tracking, encoding
and hashing threads over a second core, so the speed-up is the batch's own scaling from one
core to two (the work's own threads set aside), and the overhead that of one worker over
``run`` on one core.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import psutil

CLI = [sys.executable, "-c", "from tt_viz.cli import main; main()"]


def write_sessions(root: Path, n: int, frames: int) -> list[Path]:
    from tt_viz.synthetic import make_demonstrations, write_session

    return [
        write_session(s, root / s.name, layout="endonerf", image_format="png", tracks=False)
        for s in make_demonstrations(n, n_frames=frames, seed=0)
    ]


@dataclass(frozen=True)
class Timed:
    """A command's wall and CPU seconds, the peak RSS (MB) of each of its descendant processes
    that ran a Dask worker, its own peak RSS (MB) and what it wrote (stdout and stderr)."""

    wall: float
    cpu: float
    workers: dict[int, float]
    own_mb: int
    output: str

    def stages(self) -> dict[str, float]:
        """The batch's wall time per stage, from the ``time`` line of its summary."""
        line = next(ln for ln in self.output.splitlines() if ln.startswith("  time "))
        parts = (p.split() for p in line.split(None, 1)[1].split(","))
        return {name: float(v) for name, v, _ in parts}


def cpu_of_children() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def pinned_to(cores: set[int] | None) -> Callable[[], None] | None:
    """For ``subprocess.Popen(preexec_fn=...)``: the child runs on ``cores`` (None: anywhere)."""
    return None if cores is None else lambda: os.sched_setaffinity(0, cores)


def timed(args: list[str], cores: set[int] | None = None) -> Timed:
    """Run a command, on ``cores`` where given (see :class:`Timed`)."""
    cpu0 = cpu_of_children()
    start = time.perf_counter()
    proc = subprocess.Popen(
        [*CLI, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        preexec_fn=pinned_to(cores),
    )
    peaks: dict[int, float] = {}
    own = [0.0]

    def sample() -> None:
        main = psutil.Process(proc.pid)
        while proc.poll() is None:
            try:
                own[0] = max(own[0], main.memory_info().rss / 2**20)
                for c in main.children(recursive=True):
                    if "spawn_main" in " ".join(c.cmdline()):
                        peaks[c.pid] = max(peaks.get(c.pid, 0.0), c.memory_info().rss / 2**20)
            except psutil.Error:
                pass
            time.sleep(0.05)

    watcher = threading.Thread(target=sample, daemon=True)
    watcher.start()
    err, _ = proc.communicate()
    elapsed = time.perf_counter() - start
    cpu = cpu_of_children() - cpu0
    watcher.join()
    if proc.returncode != 0:
        sys.exit(f"{' '.join(args[:2])} failed ({proc.returncode}):\n{err.decode()[-2000:]}")
    # the multiprocessing helper (resource tracker) is small; workers hold numpy, rerun, OpenCV
    workers = {pid: mb for pid, mb in peaks.items() if mb > 150}
    return Timed(elapsed, cpu, workers, int(own[0]), err.decode(errors="replace"))


def median_of(runs: list[Timed]) -> Timed:
    """The run of median wall time among ``runs`` (an odd count gives the middle one)."""
    return sorted(runs, key=lambda t: t.wall)[(len(runs) - 1) // 2]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=16)
    ap.add_argument("--frames", type=int, default=156)
    ap.add_argument(
        "--repeat",
        type=int,
        default=1,
        help="rounds of the three commands, one after another; each command's median round is "
        "reported (a shared machine's noise is often 10 %% between rounds)",
    )
    ap.add_argument(
        "--pin",
        action="store_true",
        help="run each command on as many cores as it has workers (run on one)",
    )
    args = ap.parse_args()
    from tt_viz.batch.cluster import usable_cores

    cores = usable_cores()
    free = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if args.pin and len(free) < 2:
        sys.exit("--pin needs a CPU affinity to set and at least 2 cores")

    def on(n: int) -> set[int] | None:
        return set(free[:n]) if args.pin else None

    with tempfile.TemporaryDirectory(prefix="tt-viz-bench-batch.") as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        dirs = write_sessions(root / "sessions", args.sessions, args.frames)
        took = time.perf_counter() - t0
        print(f"{args.sessions} sessions x {args.frames} frames written in {took:.1f} s")
        rounds: dict[str, list[Timed]] = {"run": [], "1": [], "2": []}
        for r in range(args.repeat):
            out = root / f"run{r}"
            rounds["run"].append(
                timed(
                    ["run", *map(str, dirs[:-1]), "--test", str(dirs[-1]), "--out", str(out), "-q"],
                    on(1),
                )
            )
            for n in (1, 2):
                rounds[str(n)].append(
                    timed(
                        [
                            *("batch", str(root / "sessions"), "--test", dirs[-1].name),
                            *("--out", str(root / f"batch{n}-{r}"), "--workers", str(n)),
                        ],
                        on(n),
                    )
                )
            if args.repeat > 1:
                walls = ", ".join(f"{k} {v[-1].wall:.1f} s" for k, v in rounds.items())
                print(f"round {r + 1}: {walls}")
        run = median_of(rounds["run"])
        batch = {n: median_of(rounds[str(n)]) for n in (1, 2)}
        label = f" (median of {args.repeat})" if args.repeat > 1 else ""
        if args.pin:
            print("pinned: run and --workers 1 on one core, --workers 2 on two")
        print(f"tt-viz run:              {run.wall:7.1f} s   CPU {run.cpu:6.1f} s   "
              f"(peak {run.own_mb} MB){label}")  # fmt: skip
        for n, b in batch.items():
            per = ", ".join(f"{mb:.0f}" for mb in sorted(b.workers.values()))
            print(
                f"tt-viz batch --workers {n}: {b.wall:7.1f} s   CPU {b.cpu:6.1f} s   "
                f"(workers' peak MB: {per}; client {b.own_mb} MB){label}"
            )
        print()
        stages = {n: b.stages() for n, b in batch.items()}
        print(f"{'stage (wall s)':<16}" + "".join(f"{f'{n} worker(s)':>14}" for n in batch))
        for name in stages[1]:
            print(f"{name:<16}" + "".join(f"{stages[n].get(name, 0.0):14.1f}" for n in batch))
        other = {n: batch[n].wall - sum(stages[n].values()) for n in batch}
        print(f"{'other':<16}" + "".join(f"{other[n]:14.1f}" for n in batch))
        mems = {n: b.workers for n, b in batch.items()}
        first = (root / "run0" / "predictions.csv").read_bytes()
        same = all(
            (root / d / "predictions.csv").read_bytes() == first
            for d in [f"run{r}" for r in range(args.repeat)]
            + [f"batch{n}-{r}" for n in (1, 2) for r in range(args.repeat)]
        )
        speedup = batch[1].wall / batch[2].wall
        overhead = batch[1].wall / run.wall - 1.0
        print()
        print(f"speed-up 1 -> 2 workers:       {speedup:.2f}x   (target >= 1.6x)")
        # one worker's tracking, video encoding and BLAS share its cores: it is not one core's
        # work, and two workers can at best spread their CPU time over the machine's cores
        of_two = len(on(2) or ()) or cores  # the cores the 2-worker batch ran on
        ceiling = batch[1].wall * of_two / batch[2].cpu
        print(
            f"  one worker kept {batch[1].cpu / batch[1].wall:.2f} cores busy, two "
            f"{batch[2].cpu / batch[2].wall:.2f} of {of_two}; with two's CPU time spread "
            f"evenly over {of_two} cores the speed-up would be {ceiling:.2f}x"
        )
        print(f"overhead of --workers 1 / run: {100 * overhead:+.1f} %   (target <= 10 %)")
        cpu = batch[1].cpu / run.cpu - 1.0
        print(f"CPU time of --workers 1 / run: {100 * cpu:+.1f} %")
        if args.repeat > 1:  # each round's own ratios: the commands of a round ran back to back
            pairs = list(zip(rounds["1"], rounds["run"], rounds["2"], strict=True))
            over = sorted(a.wall / r.wall - 1.0 for a, r, _ in pairs)
            ups = sorted(a.wall / b.wall for a, _, b in pairs)
            mid = (args.repeat - 1) // 2
            print(
                f"per round: overhead {', '.join(f'{100 * o:+.1f} %' for o in over)} (median "
                f"{100 * over[mid]:+.1f} %); speed-up {', '.join(f'{u:.2f}x' for u in ups)} "
                f"(median {ups[mid]:.2f}x)"
            )
        peak = max(max(m.values(), default=0) for m in mems.values())
        print(f"peak memory per worker:        {peak:.0f} MB")
        print(f"predictions.csv identical to run's: {'yes' if same else 'NO'}")
        if not same:
            sys.exit(1)


if __name__ == "__main__":
    main()
