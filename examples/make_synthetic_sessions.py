"""Write synthetic demonstrations (exact ground truth) as session folders.

Each session lands in ``OUT/synthetic_<i>/`` laid out like an EndoNeRF sequence (``images/``,
``masks/``, ``landmarks.json``, ``tracks.npz``, ``ground_truth.npz``), ready for ``tt-viz run``::

    python examples/make_synthetic_sessions.py          # writes ./synthetic_sessions/
"""

from __future__ import annotations

import time
from pathlib import Path

from tt_viz.synthetic import make_demonstrations, write_session


def main(out_dir: str | Path = "synthetic_sessions", n: int = 5) -> list[Path]:
    """Write ``n`` demonstrations of the synthetic cutting task under ``out_dir``."""
    out = Path(out_dir)
    written = []
    for session in make_demonstrations(n):
        start = time.perf_counter()
        folder = write_session(session, out / session.name)
        hidden = 1.0 - session.tracks.visible.mean()
        print(
            f"{folder}: {session.n_frames} frames, {len(session.tracks.ids)} landmarks "
            f"({hidden:.1%} of points hidden by the tool), {time.perf_counter() - start:.1f} s"
        )
        written.append(folder)
    return written


if __name__ == "__main__":
    main("synthetic_sessions")
