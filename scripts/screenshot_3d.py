"""Make ``docs/camera_space.png``: a session with depth in the web viewer, its 3D camera space
beside its frame view, from headless Chromium.

    .venv/bin/python scripts/screenshot_3d.py [--out docs/camera_space.png] [--save FILE.rrd]

Three synthetic sessions (the last held out) with their exact 3D truth (``tests/scene3d.py``:
the scene's depth maps and camera, clouds of 1,000 points every 5th frame) go through the
pipeline and tt-viz's recording observer, which gets each session's geometry after its tool
stage and the predicted contact with its prediction. The recording holds tt-viz's own layout;
the screenshot's layout (the frame view, the camera space and the distance plot of the held-out
session) is sent last. The web viewer is served on 127.0.0.1 only and stopped at the end. Needs
a Chromium and the ``playwright`` package, as ``scripts/screenshot.py`` does.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import rerun as rr
import rerun.blueprint as rrb

from tt_viz import ToolTissueModel, run_pipeline
from tt_viz.synthetic import make_demonstrations, session_input
from tt_viz.viz import paths, serve_web
from tt_viz.viz.blueprint import camera_space_view, frame_view
from tt_viz.viz.log_space3d import view_eye
from tt_viz.viz.replay import free_port
from tt_viz.viz.sinks import APPLICATION_ID

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from browser import png_to_rgb, region_stats, viewer_page, wait_until
from scene3d import GeometryObserver, exact_session3d

VIEWPORT = (1600, 900)
FRAME_BOX = (0.02, 0.12, 0.40, 0.60)
SPACE_BOX = (0.48, 0.12, 0.98, 0.60)


def make_recording(path: Path, n_sessions: int, n_frames: int) -> str:
    """The recording of ``n_sessions`` synthetic sessions with depth; returns the held-out
    session's name."""
    scenes = make_demonstrations(n_sessions, n_frames=n_frames, seed=0)
    sessions = [session_input(s, held_out=i == n_sessions - 1) for i, s in enumerate(scenes)]
    geometry = {s.name: exact_session3d(s)[0] for s in scenes}
    rec = rr.RecordingStream(application_id=APPLICATION_ID, recording_id="camera-space")
    rec.save(path)
    obs = GeometryObserver(rec, geometry, sessions=[s.name for s in sessions])
    run_pipeline(sessions, ToolTissueModel(n_components=5), observer=obs)
    held = sessions[-1].name
    eye = view_eye(geometry[held])
    rec.send_blueprint(
        rrb.Blueprint(
            rrb.Vertical(
                rrb.Horizontal(
                    frame_view(held), camera_space_view(held, eye), column_shares=[1, 1.25]
                ),
                rrb.TimeSeriesView(
                    origin=paths.contact_plots(held),
                    name="tip to tissue distance (mm), contact threshold, contact frames",
                    plot_legend=rrb.PlotLegend(visible=False),
                ),
                row_shares=[3, 1],
            ),
            rrb.BlueprintPanel(state="collapsed"),
            rrb.SelectionPanel(state="collapsed"),
            rrb.TimePanel(
                state="collapsed", timeline="frame", play_state="paused", loop_mode="all"
            ),
            auto_views=False,
        ),
        make_active=True,
        make_default=True,
    )
    obs.close()  # the observer's layout went out with run_finished: this one stays last
    return held


def drawn(rgb) -> bool:
    """The frame view shows the video and the 3D view the coloured surface."""
    return (
        region_stats(rgb, FRAME_BOX).rendered
        and region_stats(rgb, SPACE_BOX).tissue_fraction > 0.05
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/camera_space.png"))
    parser.add_argument("--save", type=Path, default=None, help="keep the recording here")
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--timeout", type=float, default=180.0, help="seconds to wait")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        rrd = Path(tmp) / "camera_space.rrd"
        print("making a recording with depth ...", file=sys.stderr)
        make_recording(rrd, 3, args.frames)
        if args.save is not None:
            shutil.copyfile(rrd, args.save)
        with serve_web(rrd, web_port=free_port(), grpc_port=free_port()) as url:
            print(f"serving {url}; waiting for the viewer to draw ...", file=sys.stderr)
            with viewer_page(url, viewport=VIEWPORT) as page:
                rgb, seconds, ok = wait_until(page, drawn, timeout_s=args.timeout)
                if ok:
                    time.sleep(5.0)
                png = page.screenshot()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_bytes(png)
    rgb = png_to_rgb(png)
    print(
        f"{args.out}: {'drawn' if ok else 'NOT drawn'} after {seconds:.0f} s (3D view tissue "
        f"{region_stats(rgb, SPACE_BOX).tissue_fraction:.0%})",
        file=sys.stderr,
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
