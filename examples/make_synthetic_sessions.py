"""Write synthetic demonstrations (exact ground truth) as session folders.

Each session lands in ``OUT/synthetic_<i>/`` laid out like an EndoNeRF sequence (``images/``,
``masks/``, ``landmarks.json``, ``tracks.npz``, ``ground_truth.npz``), ready for ``tt-viz run``,
``track`` and ``annotate``::

    python examples/make_synthetic_sessions.py --out sessions    # writes sessions/synthetic_*/
    tt-viz run sessions/synthetic_0{0,1,2,3} --test sessions/synthetic_04

(``tt-viz demo --write-sessions DIR`` writes the demo's own sessions the same way.)
"""

from __future__ import annotations

import argparse
import shlex
import time
from pathlib import Path

from tt_viz.synthetic import make_demonstrations, write_session


def main(
    out_dir: str | Path = "out/synthetic_sessions", n: int = 5, n_frames: int = 156, seed: int = 0
) -> list[Path]:
    """Write ``n`` demonstrations of the synthetic cutting task (``n_frames`` each, from
    ``seed``) under ``out_dir``; one line per session, then the command that runs them."""
    out = Path(out_dir)
    written = []
    for session in make_demonstrations(n, n_frames=n_frames, seed=seed):
        start = time.perf_counter()
        folder = write_session(session, out / session.name)
        hidden = 1.0 - session.tracks.visible.mean()
        print(
            f"{folder}: {session.n_frames} frames, {len(session.tracks.ids)} landmarks "
            f"({hidden:.1%} of points hidden by the tool), {time.perf_counter() - start:.1f} s"
        )
        written.append(folder)
    names = [shlex.quote(str(p)) for p in written]
    if len(names) > 1:  # the last held out, as in tt-viz demo
        print(f"try: tt-viz run {' '.join(names[:-1])} --test {names[-1]}")
    else:  # the paper's protocol: the last 28 of 156 frames held out
        print(f"try: tt-viz run {names[0]} --test-frames {max(1, n_frames * 28 // 156)}")
    return written


def cli(argv: list[str] | None = None) -> list[Path]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/synthetic_sessions"), help="folder")
    ap.add_argument("--sessions", type=int, default=5, help="how many (default 5)")
    ap.add_argument("--n-frames", type=int, default=156, help="frames each (default 156)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.sessions < 1 or args.n_frames < 10:
        ap.error("--sessions must be at least 1 and --n-frames at least 10")
    return main(args.out, args.sessions, args.n_frames, args.seed)


if __name__ == "__main__":
    cli()
