"""Sessions on disk in EndoNeRF's layout, through the whole pipeline, into a recording.

    python examples/endonerf_session.py [SESSION ...] [--test SESSION] [--out DIR]

Each SESSION folder holds ``images/frame-000000.color.png ...``, optionally
``masks/frame-000000.mask.png ...`` (255 = tool) and ``landmarks.json``. Without arguments, three
synthetic sessions are written in that layout to OUT/sessions first. The landmarks are
tracked (Lucas-Kanade with the tool masks), the model is fit on all but the last session and
predicts the last one; the recording is saved as OUT/recording.rrd. This is what
``tt-viz run A B --test C`` does, written out with the library.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from tt_viz import SessionInput, ToolTissueModel, load_session, run_pipeline, track_landmarks
from tt_viz.io.tracks import Tracks
from tt_viz.viz import open_recording


def track(s: SessionInput, segments: NDArray[np.intp] | None) -> Tracks:
    """Track a session; tool landmarks without a mask pose are filled within their split."""
    return track_landmarks(s.annotation, s.iter_frames, s.n_frames, s.iter_masks, segments=segments)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sessions", nargs="*", type=Path)
    ap.add_argument("--out", type=Path, default=Path("out/example_endonerf"))
    args = ap.parse_args()
    folders = list(args.sessions)
    if not folders:
        from tt_viz.synthetic import make_demonstrations, write_session

        root = args.out / "sessions"
        for s in make_demonstrations(3, n_frames=60, seed=1):
            folders.append(write_session(s, root / s.name, layout="endonerf", tracks=False))
        print(f"wrote 3 synthetic EndoNeRF-layout sessions to {root}")
    if len(folders) < 2:
        raise SystemExit("give at least two sessions: the last one is held out")
    sessions = [load_session(f) for f in folders]
    inputs = [
        SessionInput.from_session(s, held_out=i == len(sessions) - 1)
        for i, s in enumerate(sessions)
    ]
    args.out.mkdir(parents=True, exist_ok=True)
    observer = open_recording(save=args.out / "recording.rrd", sessions=[s.name for s in inputs])
    try:
        result = run_pipeline(
            inputs, ToolTissueModel(n_components=6), observer=observer, tracker=track
        )
    finally:
        observer.close()
    for split in ("train", "test"):
        m = result.metrics[split]
        print(
            f"{split}: {m['frames']} frames, position {m['position_px']:.2f} px, "
            f"angle {m['angle_deg']:.2f}°"
        )
    print(f"recording: {args.out / 'recording.rrd'}  (tt-viz replay it)")


if __name__ == "__main__":
    main()
