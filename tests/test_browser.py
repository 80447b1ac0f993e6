"""The web viewer in a real browser: a demo recording served on loopback, opened in Debian's
headless Chromium through Playwright, and its frame view checked to be drawn.

Needs a Chromium (``apt-get install -y chromium``; found on PATH or named by ``$TT_VIZ_CHROMIUM``,
see ``browser.py`` beside this file) and the ``playwright`` package (``pip install playwright``;
its own browser download, ``playwright install``, is not used).
Software WebGL makes the viewer take tens of seconds of real time to draw the video.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
from browser import CHROMIUM_ENV, capture_viewer, find_chromium, png_to_rgb, region_stats

from tt_viz.interaction import ToolTissueModel
from tt_viz.pipeline import run_pipeline
from tt_viz.synthetic import make_demonstrations, session_input
from tt_viz.viz import open_recording, serve_web
from tt_viz.viz.replay import free_port

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(
        find_chromium() is None, reason=f"no Chromium on PATH and {CHROMIUM_ENV} unset"
    ),
    pytest.mark.skipif(
        importlib.util.find_spec("playwright") is None, reason="playwright is not installed"
    ),
]


def _demo_recording(path: Path) -> None:
    # 26 frames: the viewer opens on the last one, a keyframe (one per second at 25 fps), so
    # software decoding in the headless browser has one frame to decode, not a whole GOP.
    scenes = make_demonstrations(2, n_frames=26, seed=0)
    sessions = [session_input(s, held_out=i == len(scenes) - 1) for i, s in enumerate(scenes)]
    obs = open_recording(save=path, sessions=[s.name for s in sessions])
    run_pipeline(sessions, ToolTissueModel(n_components=4), observer=obs)
    obs.close()


def test_web_viewer_draws_the_frame_view(tmp_path):
    rrd = tmp_path / "demo.rrd"
    _demo_recording(rrd)
    shot = tmp_path / "viewer.png"
    with serve_web(rrd, web_port=free_port(), grpc_port=free_port()) as url:
        assert url.startswith("http://127.0.0.1:")
        capture = capture_viewer(url, shot, timeout_s=150.0)
    (tmp_path / "loading.png").write_bytes(capture.first_png)
    history = [(round(t), s.tissue_fraction, s.distinct_colours) for t, s in capture.history]
    assert capture.stats.rendered, f"frame view not drawn after {capture.seconds:.0f} s: {history}"
    # The loading screen, taken right after the page opened, is neither tissue nor texture.
    assert not capture.first.rendered
    assert capture.stats.tissue_fraction > capture.first.tissue_fraction + 0.1
    assert capture.stats.distinct_colours > 10 * max(capture.first.distinct_colours, 1)
    # The saved file is what was measured.
    again = region_stats(png_to_rgb(shot.read_bytes()))
    assert again == capture.stats
