"""Headless-Chromium screenshots of the web viewer, and a check that its frame view is drawn.

A helper of ``tests/test_browser.py`` and ``scripts/screenshot.py`` (not part of the package);
needs the optional ``playwright`` package (``pip install tt-viz[browser]``) and a Chromium binary
(Debian: ``apt-get install chromium``), found by :func:`find_chromium`. Playwright drives that
Chromium (``executable_path``); ``playwright install`` is not needed.

The web viewer renders with software WebGL in a headless browser and needs tens of seconds of
real time before the video is decoded and drawn, so :func:`capture_viewer` polls screenshots
until the frame view shows the tissue, instead of relying on Chromium's virtual time.
"""

from __future__ import annotations

import io
import os
import shutil
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

CHROMIUM_ENV = "TT_VIZ_CHROMIUM"
"""Environment variable naming the Chromium binary; otherwise it is looked up on PATH."""
CHROMIUM_NAMES = ("chromium", "chromium-browser")
CHROMIUM_ARGS = (
    "--headless",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
)


def find_chromium() -> str | None:
    """The Chromium binary: ``$TT_VIZ_CHROMIUM`` if set, else the first of
    :data:`CHROMIUM_NAMES` on PATH; None when there is none."""
    given = os.environ.get(CHROMIUM_ENV)
    if given:
        return given
    for name in CHROMIUM_NAMES:
        found = shutil.which(name)
        if found is not None:
            return found
    return None


def chromium_args() -> list[str]:
    """Chromium's command-line flags here."""
    args = list(CHROMIUM_ARGS)
    # Chromium refuses to start as root with its sandbox on (containers, CI runners): only
    # there is it turned off. The page it opens is the viewer served on 127.0.0.1.
    if hasattr(os, "geteuid") and os.geteuid() == 0:
        args.append("--no-sandbox")
    return args


VIEWPORT = (1600, 1000)
FRAME_VIEW_BOX = (0.01, 0.09, 0.41, 0.58)
"""Where the default blueprint puts the frame view: (left, top, right, bottom) as fractions of
the viewport (left column, upper part, below the session tabs and the view's title)."""
LEGEND_BOX = (0.45, 0.25, 0.595, 0.58)
"""The legend beside the frame view (below the session's note)."""
PLOTS_BOX = (0.0, 0.62, 0.595, 0.95)
VIEW_3D_BOX = (0.61, 0.09, 0.99, 0.35)
TAB_BAR_ROWS = (0.044, 0.056)
"""The session tabs' row (fractions of the viewport height), just below rerun's top bar."""
MIN_TISSUE_FRACTION = 0.10
MIN_DISTINCT_COLOURS = 2000


@dataclass(frozen=True)
class ViewStats:
    """Pixel statistics of a screenshot region.

    Attributes
    ----------
    tissue_fraction : share of pixels with a tissue-like red hue (R > 100, R exceeding G and B
        by 40).
    distinct_colours : number of distinct RGB values.
    std : standard deviation of the grey levels.
    """

    tissue_fraction: float
    distinct_colours: int
    std: float

    @property
    def rendered(self) -> bool:
        """Whether the region shows a video frame (tissue colours, rich texture)."""
        return (
            self.tissue_fraction >= MIN_TISSUE_FRACTION
            and self.distinct_colours >= MIN_DISTINCT_COLOURS
        )


def region_stats(
    rgb: NDArray[np.uint8], box: tuple[float, float, float, float] = FRAME_VIEW_BOX
) -> ViewStats:
    """:class:`ViewStats` of ``box`` (fractions of the image) in an RGB screenshot (H, W, 3)."""
    h, w = rgb.shape[:2]
    x0, y0, x1, y1 = (round(f * s) for f, s in zip(box, (w, h, w, h), strict=True))
    a = np.asarray(rgb[y0:y1, x0:x1, :3], dtype=np.int32)
    r, g, b = a[..., 0], a[..., 1], a[..., 2]
    tissue = (r > 100) & (r > g + 40) & (r > b + 40)
    packed = (r << 16) | (g << 8) | b
    return ViewStats(
        tissue_fraction=float(tissue.mean()),
        distinct_colours=int(np.unique(packed).size),
        std=float(a.mean(axis=-1).std()),
    )


def png_to_rgb(data: bytes) -> NDArray[np.uint8]:
    """Decode a PNG screenshot to RGB (H, W, 3)."""
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        return np.asarray(im.convert("RGB"))


@dataclass
class Capture:
    """What :func:`capture_viewer` saw.

    Attributes
    ----------
    path : the final screenshot (PNG).
    stats : its frame-view statistics.
    first : the statistics of the first screenshot (taken right after the page opened: the
        loading screen).
    first_png : that first screenshot's bytes.
    seconds : real time until the frame view was drawn (or until the timeout).
    history : (seconds, stats) of every poll.
    """

    path: Path
    stats: ViewStats
    first: ViewStats
    first_png: bytes
    seconds: float
    history: list[tuple[float, ViewStats]] = field(default_factory=list)


def capture_viewer(
    url: str,
    out: str | Path,
    *,
    timeout_s: float = 150.0,
    poll_s: float = 3.0,
    settle_s: float = 3.0,
    viewport: tuple[int, int] = VIEWPORT,
    chromium: str | None = None,
) -> Capture:
    """Open ``url`` in headless Chromium, wait in real time until the frame view is drawn, and
    save a screenshot to ``out``.

    Polls a screenshot every ``poll_s`` seconds until :attr:`ViewStats.rendered` (or
    ``timeout_s``), waits ``settle_s`` more and takes the final one. A fresh user-data directory
    is used and removed afterwards; the browser is always closed. ``chromium`` is the binary
    (default: :func:`find_chromium`).

    Raises
    ------
    FileNotFoundError
        If no Chromium binary is given or found.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    history: list[tuple[float, ViewStats]] = []
    t0 = time.monotonic()
    with viewer_page(url, viewport=viewport, chromium=chromium) as page:
        first_png = page.screenshot()
        first = region_stats(png_to_rgb(first_png))
        stats = first
        while time.monotonic() - t0 < timeout_s:
            time.sleep(poll_s)
            stats = region_stats(png_to_rgb(page.screenshot()))
            history.append((time.monotonic() - t0, stats))
            if stats.rendered:
                break
        seconds = time.monotonic() - t0
        if stats.rendered:
            time.sleep(settle_s)
        png = page.screenshot()
        stats = region_stats(png_to_rgb(png))
        out.write_bytes(png)
    return Capture(out, stats, first, first_png, seconds, history)


def image_box(
    rgb: NDArray[np.uint8], box: tuple[float, float, float, float] = FRAME_VIEW_BOX
) -> tuple[int, int, int, int]:
    """Pixel box (x0, y0, x1, y1) of the video frame drawn in ``box``: the rows and columns
    where most pixels have a tissue-like hue."""
    h, w = rgb.shape[:2]
    bx0, by0, bx1, by1 = (round(f * s) for f, s in zip(box, (w, h, w, h), strict=True))
    a = np.asarray(rgb[by0:by1, bx0:bx1, :3], dtype=np.int32)
    r, g, b = a[..., 0], a[..., 1], a[..., 2]
    tissue = (r > 100) & (r > g + 40) & (r > b + 40)
    cols = np.flatnonzero(tissue.mean(axis=0) > 0.3)
    rows = np.flatnonzero(tissue.mean(axis=1) > 0.3)
    if cols.size == 0 or rows.size == 0:
        return (bx0, by0, bx1, by1)
    return (bx0 + cols[0], by0 + rows[0], bx0 + cols[-1] + 1, by0 + rows[-1] + 1)


def frame_similarity(
    rgb: NDArray[np.uint8], frame: NDArray[np.uint8], box: tuple[int, int, int, int]
) -> float:
    """Normalised cross-correlation of the grey levels of the screenshot's pixel ``box`` and
    ``frame`` (H, W, 3) resized to it: about 1 for the same picture, about 0 for unrelated
    textures (the overlays drawn over the frame lower it a little)."""
    from PIL import Image

    x0, y0, x1, y1 = box
    shot = np.asarray(rgb[y0:y1, x0:x1, :3], dtype=np.float64).mean(axis=-1)
    ref = Image.fromarray(np.asarray(frame, dtype=np.uint8)).resize((x1 - x0, y1 - y0))
    ref_g = np.asarray(ref, dtype=np.float64).mean(axis=-1)
    a, b = shot - shot.mean(), ref_g - ref_g.mean()
    return float((a * b).sum() / (np.sqrt((a * a).sum() * (b * b).sum()) or 1.0))


def tab_centres(rgb: NDArray[np.uint8], rows: tuple[float, float] = TAB_BAR_ROWS) -> list[int]:
    """x of each session tab's title: runs of dark text pixels in the tab row, split where
    more than 12 px of background separate them."""
    h = rgb.shape[0]
    grey = np.asarray(rgb[round(rows[0] * h) : round(rows[1] * h), :, :3], dtype=float)
    xs = np.flatnonzero((grey.mean(axis=-1) < 150).any(axis=0))
    if xs.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(xs) > 12)
    starts = np.concatenate([[xs[0]], xs[breaks + 1]])
    ends = np.concatenate([xs[breaks], [xs[-1]]])
    return [int((a + b) // 2) for a, b in zip(starts, ends, strict=True)]


def tab_highlighted(
    rgb: NDArray[np.uint8], x: int, rows: tuple[float, float] = TAB_BAR_ROWS
) -> bool:
    """Whether the tab whose title is centred at ``x`` is drawn selected (rerun's blue fill)."""
    h = rgb.shape[0]
    row = np.asarray(rgb[round(rows[0] * h) : round(rows[1] * h), max(0, x - 30) : x + 30])
    blue = (row[..., 2].astype(int) > 180) & (row[..., 0].astype(int) < 120)
    return bool(blue.mean() > 0.3)


def time_cursor_frame(rgb: NDArray[np.uint8], n_frames: int) -> int | None:
    """The frame the time panel's cursor is on, read from its position along the time bar.

    The bar (rerun's blue data range at the bottom of the viewport) spans frames 0 to
    ``n_frames - 1``; the cursor is the dark line that crosses the whole bar. None when no bar
    or no cursor is found.
    """
    h = rgb.shape[0]
    band = np.asarray(rgb[round(0.955 * h) :, :, :3], dtype=int)
    blue = (band[..., 2] > 200) & (band[..., 0] > 80) & (band[..., 0] < 160)
    cols = np.flatnonzero(blue.mean(axis=0) > 0.3)
    if cols.size < 2:
        return None
    x0, x1 = int(cols[0]), int(cols[-1])
    rows = np.flatnonzero(blue[:, x0 : x1 + 1].mean(axis=1) > 0.5)
    if rows.size < 5:
        return None
    lo = max(x0 - 4, 0)
    bar = band[rows[0] : rows[-1] + 1, lo : x1 + 5]
    line = np.flatnonzero((bar.mean(axis=-1) < 90).mean(axis=0) > 0.7)
    if line.size == 0:
        return None
    x = float(np.median(line)) + lo
    return int(np.clip(round((x - x0) / (x1 - x0) * (n_frames - 1)), 0, n_frames - 1))


def text_rows(
    rgb: NDArray[np.uint8], box: tuple[float, float, float, float] = LEGEND_BOX
) -> tuple[float, int]:
    """(share of light pixels, number of text lines) in ``box``: a text panel is mostly light
    with lines of dark glyphs separated by light rows."""
    h, w = rgb.shape[:2]
    x0, y0, x1, y1 = (round(f * s) for f, s in zip(box, (w, h, w, h), strict=True))
    grey = np.asarray(rgb[y0:y1, x0:x1, :3], dtype=float).mean(axis=-1)
    inked = (grey < 130).sum(axis=1) >= 2
    lines = int(np.count_nonzero(inked[1:] & ~inked[:-1]) + inked[0])
    return float((grey > 200).mean()), lines


@contextmanager
def viewer_page(
    url: str,
    *,
    viewport: tuple[int, int] = VIEWPORT,
    chromium: str | None = None,
    init_script: str | None = None,
):
    """A Playwright page on ``url`` in headless Chromium (fresh profile, closed afterwards);
    ``init_script`` runs in the page before the viewer's own scripts (e.g.
    :data:`DECODER_LOG_JS`)."""
    from playwright.sync_api import sync_playwright

    chromium = chromium or find_chromium()
    if chromium is None:
        raise FileNotFoundError(
            f"no Chromium found: set {CHROMIUM_ENV} or put one of {CHROMIUM_NAMES} on PATH"
        )
    with tempfile.TemporaryDirectory(prefix="tt-viz-chromium-") as profile, sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            profile,
            executable_path=chromium,
            headless=True,
            args=chromium_args(),
            viewport={"width": viewport[0], "height": viewport[1]},
        )
        try:
            if init_script is not None:
                ctx.add_init_script(init_script)
            page = ctx.new_page()
            page.goto(url, wait_until="load")
            yield page
        finally:
            ctx.close()


def screenshot(page) -> NDArray[np.uint8]:
    """The page as RGB (H, W, 3)."""
    return png_to_rgb(page.screenshot())


def wait_until(page, check, *, timeout_s: float = 150.0, poll_s: float = 3.0):
    """Poll screenshots until ``check(rgb)`` is true; returns (rgb, seconds, ok)."""
    t0 = time.monotonic()
    rgb = screenshot(page)
    while not check(rgb) and time.monotonic() - t0 < timeout_s:
        time.sleep(poll_s)
        rgb = screenshot(page)
    return rgb, time.monotonic() - t0, bool(check(rgb))


# --- seeking the video in the web viewer --------------------------------------------------------

DECODER_LOG_JS = """(() => {
  // The viewer decodes the video with WebCodecs: note each sample it decodes, each frame the
  // decoder gives back (with the sample's timestamp), each reset, each click and each frame the
  // page draws, on the page's clock (performance.now(), ms), in window.__ttviz_log.
  const log = [];
  window.__ttviz_log = log;
  const Decoder = window.VideoDecoder;
  if (Decoder) {
    window.VideoDecoder = class extends Decoder {
      constructor(init) {
        const output = init.output;
        super({...init, output: (f) => {
          log.push(["out", performance.now(), f.timestamp]);
          output(f);
        }});
      }
      decode(c) {
        log.push(["dec", performance.now(), c.timestamp, c.type]);
        return super.decode(c);
      }
      reset() { log.push(["reset", performance.now()]); return super.reset(); }
    };
  }
  addEventListener("pointerdown", () => log.push(["click", performance.now()]), true);
  const frame = (t) => { log.push(["raf", t]); requestAnimationFrame(frame); };
  requestAnimationFrame(frame);
})();"""
"""The page script that makes :func:`seek` measurable: pass it as ``viewer_page``'s
``init_script``."""
VIDEO_US_PER_FRAME = 1e6 / 30
"""The video time rerun 0.41's web viewer gives frame k of a sequence timeline, per frame
(k / 30 s: the timeline's default 30 fps; read from the decoder's samples)."""


def time_bar(rgb: NDArray[np.uint8]) -> tuple[float, float, float] | None:
    """(x of frame 0, x of the last frame, y) of the collapsed time panel's bar (its blue
    selected range, at the bottom of the viewport): where a click puts the time cursor."""
    h = rgb.shape[0]
    y0 = max(h - 45, 0)
    band = np.asarray(rgb[y0:, :, :3], dtype=int)
    blue = (band[..., 2] > 200) & (band[..., 0] > 80) & (band[..., 0] < 160)
    cols = np.flatnonzero(blue.mean(axis=0) > 0.3)
    rows = np.flatnonzero(blue.mean(axis=1) > 0.3)
    if cols.size < 2 or rows.size == 0:
        return None
    return float(cols[0]), float(cols[-1]), y0 + (rows[0] + rows[-1]) / 2.0


@dataclass(frozen=True)
class Seek:
    """One click on the time bar, as the page's log saw it.

    Attributes
    ----------
    target : the frame clicked.
    keyframe : the frame of the first keyframe the viewer decoded after the click (None: it
        decoded on from before, the target being ahead of where it was).
    decoded : frames the decoder gave back from the click until the target (the target
        included).
    ms : from the click to the first page frame drawn after the decoder gave back the target
        (None: not within the wait).
    decode_ms : from the first sample the decoder was given after the click to the target
        given back: the decoding alone, what the keyframe interval changes (None: not within
        the wait).
    draw_ms : the median time between the page's frames meanwhile (the viewer draws one frame
        per decoded frame it takes: software GL makes each slow).
    """

    target: int
    keyframe: int | None
    decoded: int
    ms: float | None
    decode_ms: float | None
    draw_ms: float | None


def seek(page, target: int, n_frames: int, *, timeout_s: float = 40.0) -> Seek:
    """Click frame ``target`` on the time bar of a viewer opened with :data:`DECODER_LOG_JS`
    and wait until the decoder has given it back and the page drawn once more (or
    ``timeout_s``); the mouse then rests on the top bar, off every view."""
    rgb = screenshot(page)
    bar = time_bar(rgb)
    if bar is None:
        raise AssertionError("no time bar found")
    x0, x1, y = bar
    start = page.evaluate("window.__ttviz_log.length")
    page.mouse.click(x0 + target / max(n_frames - 1, 1) * (x1 - x0), y)
    page.mouse.move(rgb.shape[1] - 300, 15)
    us = target * VIDEO_US_PER_FRAME

    def is_target(e: list) -> bool:
        return e[0] == "out" and abs(e[2] - us) < VIDEO_US_PER_FRAME / 2

    t0 = time.monotonic()
    log: list = []
    shown = None
    while time.monotonic() - t0 < timeout_s:
        time.sleep(0.25)
        log = page.evaluate(f"window.__ttviz_log.slice({start})")
        out = next(
            (e for e in log if e[0] == "out" and abs(e[2] - us) < VIDEO_US_PER_FRAME / 2), None
        )
        if out is not None:
            shown = next((e[1] for e in log if e[0] == "raf" and e[1] > out[1]), None)
            if shown is not None:
                break
    click = next(e[1] for e in log if e[0] == "click") if log else None
    outs = [e for e in log if e[0] == "out"]
    hit = next((i for i, e in enumerate(outs) if is_target(e)), None)
    key = next((e[2] for e in log if e[0] == "dec" and e[3] == "key"), None)
    first_dec = next((e[1] for e in log if e[0] == "dec"), None)
    out_at = outs[hit][1] if hit is not None else None
    frames = [e[1] for e in log if e[0] == "raf" and (shown is None or e[1] <= shown)]
    return Seek(
        target=target,
        keyframe=None if key is None else round(key / VIDEO_US_PER_FRAME),
        decoded=len(outs) if hit is None else hit + 1,
        ms=None if shown is None or click is None else shown - click,
        decode_ms=None if out_at is None or first_dec is None else out_at - first_dec,
        draw_ms=float(np.median(np.diff(frames))) if len(frames) > 2 else None,
    )
