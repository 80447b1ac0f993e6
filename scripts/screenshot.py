"""Make ``docs/screenshot.png``: the web viewer showing a demo recording, from headless Chromium.

    .venv/bin/python scripts/screenshot.py [--rrd FILE] [--out docs/screenshot.png]

Without ``--rrd`` a demo recording (5 synthetic sessions x 156 frames, the last held out) is made
in a temporary folder first. The web viewer is served on 127.0.0.1 only and stopped at the end.
Needs a Chromium (on PATH, or named by ``$TT_VIZ_CHROMIUM``) and the ``playwright`` package; the
browser helper is the browser test's, ``tests/browser.py``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from tt_viz import ToolTissueModel, run_pipeline
from tt_viz.synthetic import make_demonstrations, session_input
from tt_viz.viz import open_recording, serve_web
from tt_viz.viz.replay import free_port

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from browser import capture_viewer


def demo_recording(path: Path, n_sessions: int = 5, n_frames: int = 156) -> None:
    """Run the pipeline on synthetic sessions and save the recording to ``path``."""
    scenes = make_demonstrations(n_sessions, n_frames=n_frames, seed=0)
    sessions = [session_input(s, held_out=i == n_sessions - 1) for i, s in enumerate(scenes)]
    obs = open_recording(save=path, sessions=[s.name for s in sessions])
    run_pipeline(sessions, ToolTissueModel(n_components=8), observer=obs)
    obs.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rrd", type=Path, default=None, help="recording to show")
    parser.add_argument("--out", type=Path, default=Path("docs/screenshot.png"))
    parser.add_argument("--timeout", type=float, default=180.0, help="seconds to wait")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        rrd = args.rrd
        if rrd is None:
            rrd = Path(tmp) / "demo.rrd"
            print("making a demo recording ...", file=sys.stderr)
            demo_recording(rrd)
        with serve_web(rrd, web_port=free_port(), grpc_port=free_port()) as url:
            print(f"serving {url}; waiting for the viewer to draw ...", file=sys.stderr)
            capture = capture_viewer(url, args.out, timeout_s=args.timeout)
    s = capture.stats
    print(
        f"{args.out}: frame view {'drawn' if s.rendered else 'NOT drawn'} after "
        f"{capture.seconds:.0f} s (tissue {s.tissue_fraction:.0%}, {s.distinct_colours} colours)",
        file=sys.stderr,
    )
    return 0 if s.rendered else 1


if __name__ == "__main__":
    sys.exit(main())
