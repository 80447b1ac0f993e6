"""The web viewer in a real browser: a demo recording served on loopback, opened in Debian's
headless Chromium through Playwright: its frame view is drawn, it opens paused on the held-out
session's first test frame, choosing another session's tab moves every view, the legend is
there, the same in every tab, and the video follows the time cursor to a middle frame; and
the recording ``tt-viz demo`` saves shows its first frame within :data:`FIRST_FRAME_BUDGET_S`.

Needs a Chromium (``apt-get install -y chromium``; found on PATH or named by ``$TT_VIZ_CHROMIUM``,
see ``browser.py`` beside this file) and the ``playwright`` package (``pip install playwright``;
its own browser download, ``playwright install``, is not used).
Software WebGL makes the viewer take tens of seconds of real time to draw the video.
"""

from __future__ import annotations

import importlib.util
import os
import time
from pathlib import Path

import numpy as np
import pytest
from browser import (
    CHROMIUM_ENV,
    FRAME_VIEW_BOX,
    LEGEND_BOX,
    PLOTS_BOX,
    VIEW_3D_BOX,
    capture_viewer,
    find_chromium,
    frame_similarity,
    image_box,
    png_to_rgb,
    region_stats,
    screenshot,
    tab_centres,
    tab_highlighted,
    text_rows,
    time_cursor_frame,
    viewer_page,
    wait_until,
)
from click.testing import CliRunner

from tt_viz.cli import main
from tt_viz.learn.estimator import ToolTissueModel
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

FIRST_FRAME_BUDGET_S = float(os.environ.get("TT_VIZ_FIRST_FRAME_BUDGET_S", "75"))
"""Seconds from opening the page to the demo's first frame drawn. The target is 30 s; on the
2-core development machine, shared with other work, it took 26 to 55 s (median 48 s, 6 runs)
and a 2-session x 26-frame recording 43 to 61 s (median 47 s): the viewer's own start-up
with software WebGL is most of it (docs/viewer.md, "Opening"). Set
``TT_VIZ_FIRST_FRAME_BUDGET_S=30`` on a machine with nothing else running."""


def _demo_recording(path: Path, n_sessions: int = 2) -> list:
    """A recording of ``n_sessions`` x 26 frames, the last held out; returns the sessions."""
    scenes = make_demonstrations(n_sessions, n_frames=26, seed=0)
    sessions = [session_input(s, held_out=i == len(scenes) - 1) for i, s in enumerate(scenes)]
    obs = open_recording(save=path, sessions=[s.name for s in sessions])
    run_pipeline(sessions, ToolTissueModel(n_components=4), observer=obs)
    obs.close()
    return sessions


def _box_px(rgb, box):
    h, w = rgb.shape[:2]
    x0, y0, x1, y1 = (round(f * s) for f, s in zip(box, (w, h, w, h), strict=True))
    return rgb[y0:y1, x0:x1].astype(int)


def _changed(a, b, box) -> float:
    """Share of the pixels of ``box`` that differ by more than 40 grey levels."""
    return float((np.abs(_box_px(a, box) - _box_px(b, box)).max(axis=-1) > 40).mean())


def _similarities(rgb, firsts) -> list[float]:
    box = image_box(rgb)
    return [frame_similarity(rgb, f, box) for f in firsts]


def _frame_view_drawn(page):
    """The page's screenshot once the frame view is drawn (waited for in real time)."""
    opened, seconds, ok = wait_until(
        page, lambda rgb: region_stats(rgb, FRAME_VIEW_BOX).rendered, timeout_s=150.0
    )
    assert ok, f"frame view not drawn after {seconds:.0f} s"
    return opened


def _choose_tab(page, x: int, y: int, *, attempts: int = 4, wait_s: float = 20.0) -> int:
    """Click the tab at (x, y) until rerun draws it selected; returns the clicks it took.

    A click that reaches the page while the software-rendered viewer is busy decoding can be
    lost: the tab's selected fill tells a click taken from one that was not.
    """
    for clicks in range(1, attempts + 1):
        page.mouse.click(x, y)
        _, _, ok = wait_until(page, lambda rgb: tab_highlighted(rgb, x), timeout_s=wait_s)
        if ok:
            return clicks
    raise AssertionError(f"the tab at x={x} was not selected after {attempts} clicks")


def _step_to(page, target: int, n_frames: int, *, pause_s: float = 0.3) -> int | None:
    """Step the paused viewer's time cursor with the arrow key until it reads ``target``
    (a key press lost by a busy viewer is made up for); returns the frame it ends on."""
    at = time_cursor_frame(screenshot(page), n_frames)
    for _ in range(3 * target):
        if at is None or at >= target:
            break
        for _ in range(target - at):
            page.keyboard.press("ArrowRight")
            time.sleep(pause_s)
        time.sleep(1.0)
        at = time_cursor_frame(screenshot(page), n_frames)
    return at


def test_viewer_opens_on_the_held_out_session_tabs_move_every_view_and_video_seeks(tmp_path):
    rrd = tmp_path / "three.rrd"
    sessions = _demo_recording(rrd, 3)
    firsts = [next(iter(s.iter_frames())) for s in sessions]
    held_out_frames = list(sessions[-1].iter_frames())
    with (
        serve_web(rrd, web_port=free_port(), grpc_port=free_port()) as url,
        viewer_page(url) as page,
    ):
        opened = _frame_view_drawn(page)
        time.sleep(5.0)
        opened = screenshot(page)
        (tmp_path / "opened.png").write_bytes(page.screenshot())
        # The held-out session (the last given) is shown, on frame 0 (its first test frame),
        # and the viewer is paused: five seconds later the frame view is the same.
        sim = _similarities(opened, firsts)
        assert int(np.argmax(sim)) == 2 and sim[2] > 0.5, sim
        assert sim[2] > frame_similarity(opened, held_out_frames[-1], image_box(opened)), sim
        time.sleep(5.0)
        assert _changed(opened, screenshot(page), FRAME_VIEW_BOX) < 0.01
        assert time_cursor_frame(opened, len(held_out_frames)) == 0
        # The legend beside the frame view: a light text panel with many lines.
        light, lines = text_rows(opened, LEGEND_BOX)
        assert light > 0.7 and lines >= 8, (light, lines)
        # One tab per session, the held-out one first; choose the second (synthetic_00).
        tabs = tab_centres(opened)
        assert len(tabs) == 3, tabs
        clicks = _choose_tab(page, tabs[1], round(0.05 * opened.shape[0]))
        moved, seconds, ok = wait_until(
            page,
            lambda rgb: (
                int(np.argmax(_similarities(rgb, firsts))) == 0
                and region_stats(rgb, FRAME_VIEW_BOX).rendered
            ),
            timeout_s=120.0,
        )
        (tmp_path / "moved.png").write_bytes(page.screenshot())
        assert ok, (
            f"frame view still not on synthetic_00 {seconds:.0f} s after the tab was taken"
            f" ({clicks} click(s)): similarities {np.round(_similarities(moved, firsts), 2)}"
        )
        time.sleep(3.0)
        moved = screenshot(page)
        # Every view moved with the tab: the plots and the 3D view show the other session.
        assert _changed(opened, moved, PLOTS_BOX) > 0.003
        assert _changed(opened, moved, VIEW_3D_BOX) > 0.003
        # The same legend in that tab.
        assert _changed(opened, moved, LEGEND_BOX) < 0.002
        # The video is an H.264 stream of keyframes: stepping the paused viewer to a middle
        # frame shows that frame's picture (not a neighbour's), as the overlays drawn over it.
        frames = list(sessions[0].iter_frames())
        target = len(frames) // 2
        assert time_cursor_frame(moved, len(frames)) == 0
        h, w = moved.shape[:2]
        page.mouse.click(0.2 * w, 0.3 * h)  # into the frame view, so the keys go to the viewer
        at = _step_to(page, target, len(frames))
        assert at == target, f"the time cursor is on frame {at}, not {target}"
        # Off the frame view, so that no hover tooltip covers the picture compared.
        page.mouse.move(0.47 * w, 0.14 * h)
        sought, _, ok = wait_until(
            page,
            lambda rgb: int(np.argmax(_similarities(rgb, frames))) == target,
            timeout_s=60.0,
        )
        (tmp_path / "sought.png").write_bytes(page.screenshot())
    sim = _similarities(sought, frames)
    assert ok, f"frame {int(np.argmax(sim))} shown, not {target}: {np.round(sim, 2)}"
    assert region_stats(sought, FRAME_VIEW_BOX).rendered
    assert sim[target] > max(sim[0], sim[-1]) + 0.05, np.round(sim, 2)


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


def test_the_demo_recording_shows_its_first_frame_within_the_budget(tmp_path):
    rrd = tmp_path / "demo.rrd"
    args = ["demo", "--out", str(tmp_path / "out"), "--save", str(rrd), "--quiet"]
    result = CliRunner().invoke(main, args, catch_exceptions=False)
    assert result.exit_code == 0, result.output
    with serve_web(rrd, web_port=free_port(), grpc_port=free_port()) as url:
        capture = capture_viewer(
            url, tmp_path / "first.png", timeout_s=FIRST_FRAME_BUDGET_S + 60.0, poll_s=1.0
        )
    history = [(round(t), s.tissue_fraction, s.distinct_colours) for t, s in capture.history]
    assert capture.stats.rendered, f"frame view not drawn after {capture.seconds:.0f} s: {history}"
    assert capture.seconds <= FIRST_FRAME_BUDGET_S, (
        f"the demo's first frame took {capture.seconds:.1f} s (budget {FIRST_FRAME_BUDGET_S:g} s)"
    )
