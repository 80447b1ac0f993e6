"""The annotation page in Debian's headless Chromium (Playwright): clicks against the written
``landmarks.json``.

Where the page drew the image is read from screenshots, not from the page's own state: the
marker session's frame has black 3x3 squares centred on known pixel centres, so a square's
centroid in a screenshot is where that image point lies on the screen. A click there must
come back as that point, to the pixel at zoom 1 and to a tenth of a pixel zoomed in.
"""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
from annotate_session import MARKERS, SIZE, marker_session, texture_session, valid_document
from browser import CHROMIUM_ENV, chromium_args, find_chromium, png_to_rgb
from scipy import ndimage

from tt_viz.annotate import open_workspace, running
from tt_viz.io.landmarks import read_landmarks

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(
        find_chromium() is None, reason=f"no Chromium on PATH and {CHROMIUM_ENV} unset"
    ),
    pytest.mark.skipif(
        importlib.util.find_spec("playwright") is None, reason="playwright is not installed"
    ),
]

VIEWPORT = {"width": 1100, "height": 700}


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=find_chromium(), args=chromium_args())
        try:
            yield b
        finally:
            b.close()


@pytest.fixture
def open_page(browser):
    contexts = []

    def _open(url: str, dpr: float = 1.0):
        ctx = browser.new_context(viewport=VIEWPORT, device_scale_factor=dpr)
        contexts.append(ctx)
        page = ctx.new_page()
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.errors = errors
        page.goto(url)
        page.wait_for_selector("body[data-ready='1']")
        return page

    yield _open
    for ctx in contexts:
        ctx.close()


def _settle(page) -> None:
    page.evaluate("() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")


def find_markers(page, dpr: float) -> list[tuple[float, float, float]]:
    """Dark squares in a screenshot of the canvas: (x, y, side) in page CSS pixels, the centre
    of each square and its side length."""
    _settle(page)
    rgb = png_to_rgb(page.screenshot()).astype(int)
    box = page.locator("#canvas").bounding_box()
    dark = (rgb.max(axis=2) < 6).astype(np.uint8)  # the markers are black, the border #111
    x0, y0 = int(np.ceil(box["x"] * dpr)), int(np.ceil(box["y"] * dpr))
    x1, y1 = int((box["x"] + box["width"]) * dpr), int((box["y"] + box["height"]) * dpr)
    inside = np.zeros_like(dark)
    inside[y0:y1, x0:x1] = dark[y0:y1, x0:x1]
    labels, _ = ndimage.label(inside)
    found = []
    for sl in ndimage.find_objects(labels):
        rows, cols = sl
        w = (cols.stop - cols.start) / dpr
        found.append(((cols.start + cols.stop) / 2 / dpr, (rows.start + rows.stop) / 2 / dpr, w))
    return found


def marker_screen_points(page, dpr: float = 1.0) -> list[tuple[float, float]]:
    """Where the page shows each of :data:`MARKERS` (CSS pixels), in their order, at 1:1."""
    found = sorted(find_markers(page, dpr), key=lambda f: (f[0], f[1]))
    assert len(found) == len(MARKERS), found
    assert all(abs(f[2] - 3) < 1e-9 for f in found), found  # 3 image px = 3 CSS px at 1:1
    # Order them like MARKERS: by their image offsets from the first one's.
    ox = found[0][0] - sorted(MARKERS)[0][0]
    oy = found[0][1] - sorted(MARKERS)[0][1]
    by_image = {(round(x - ox, 1), round(y - oy, 1)): (x, y) for x, y, _ in found}
    return [by_image[(round(mx, 1), round(my, 1))] for mx, my in MARKERS]


def role(page, name: str) -> None:
    page.check(f"input[name=role][value={name}]")


def new_region(page, name: str) -> None:
    page.fill("#new-region", name)
    page.click("#add-region")


def save(page) -> str:
    page.click("#save")
    page.wait_for_function("() => !document.getElementById('message').textContent.endsWith('…')")
    return page.inner_text("#message")


def table(page) -> list[list[str]]:
    rows = page.locator("#list tbody tr")
    return [rows.nth(i).inner_text().split("\t") for i in range(rows.count())]


def test_place_every_role_drag_assign_regions_save_and_reload(tmp_path, open_page):
    session = marker_session(tmp_path / "m")
    with running(open_workspace(session)) as url:
        page = open_page(url)
        page.click("#one")
        screen = marker_screen_points(page)
        new_region(page, "left")
        page.mouse.click(*screen[0])
        page.mouse.click(*screen[1])
        new_region(page, "right")
        page.mouse.click(*screen[2])
        page.mouse.click(*screen[3])
        role(page, "tool_tip")
        page.mouse.click(*screen[4])
        role(page, "tool_shaft")
        page.mouse.click(*screen[5])
        # Drag the second landmark by (12.5, -7.25) CSS px = image px at 1:1.
        page.mouse.move(*screen[1])
        page.mouse.down()
        page.mouse.move(screen[1][0] + 6, screen[1][1] - 3, steps=3)
        page.mouse.move(screen[1][0] + 12.5, screen[1][1] - 7.25, steps=3)
        page.mouse.up()
        # Move the fourth landmark to region "left": "right" keeps one point, which run refuses.
        page.locator("#list tbody tr").nth(3).click()
        page.select_option("#region", "left")
        message = save(page)
        assert "not saved" in message
        assert "cluster 'right' has 1 landmark; each cluster needs at least 2" in message
        assert not (session / "landmarks.json").exists()
        # Undo puts it back in "right"; now it saves.
        page.click("#undo")
        assert table(page)[3][2] == "right"
        assert "saved landmarks.json" in save(page)
        ann = read_landmarks(session / "landmarks.json", image_size=SIZE)
        assert ann.frame == 0
        assert [lm.role for lm in ann.landmarks] == ["tissue"] * 4 + ["tool_tip", "tool_shaft"]
        assert ann.clusters == ["left", "left", "right", "right", None, None]
        assert len(set(ann.ids)) == 6
        expected = np.array(MARKERS)
        expected[1] += (12.5, -7.25)
        np.testing.assert_allclose(ann.xy, expected, atol=0.5)
        assert np.abs(ann.xy - expected).max() < 0.02  # the measured error, for the record
        # Reload: the page shows what was saved.
        page.reload()
        page.wait_for_selector("body[data-ready='1']")
        rows = table(page)
        assert [r[0] for r in rows] == ann.ids.tolist()
        assert [r[2] for r in rows] == ["left", "left", "right", "right", "", ""]
        shown = np.array([[float(r[3]), float(r[4])] for r in rows])
        np.testing.assert_allclose(shown, ann.xy, atol=0.005 + 1e-9)
        # Delete one, then undo it; saving again backs up the first file.
        page.locator("#list tbody tr").nth(5).click()
        page.keyboard.press("Delete")
        assert len(table(page)) == 5
        page.keyboard.press("Control+z")
        assert len(table(page)) == 6
        first = (session / "landmarks.json").read_bytes()
        assert "landmarks.json.bak" in save(page)
        assert (session / "landmarks.json.bak").read_bytes() == first
        assert page.errors == []


@pytest.mark.parametrize("dpr", [1.0, 2.0])
def test_placement_under_zoom_is_sub_pixel(tmp_path, open_page, dpr):
    session = marker_session(tmp_path / "m")
    with running(open_workspace(session)) as url:
        page = open_page(url, dpr=dpr)
        page.click("#one")
        screen = marker_screen_points(page, dpr)
        new_region(page, "a")
        for i, r in [(0, "tissue"), (1, "tissue"), (4, "tool_tip"), (5, "tool_shaft")]:
            role(page, r)
            page.mouse.click(*screen[i])
        page.keyboard.press("Escape")
        # Zoom in on marker 2 with the wheel, then find its (now large) square again.
        page.mouse.move(*screen[2])
        for _ in range(20):  # (Chromium's wheel steps are smaller at a higher pixel ratio)
            page.mouse.wheel(0, -300)
            page.wait_for_timeout(50)
            if page.evaluate("() => S.view.s") > 7:
                break
        cx, cy, side = min(
            find_markers(page, dpr),
            key=lambda f: np.hypot(f[0] - screen[2][0], f[1] - screen[2][1]),
        )
        scale = side / 3  # screen px per image px, measured
        assert scale > 6
        offset = np.array([0.37, -0.23])  # image px from the marker's centre
        role(page, "tissue")
        page.select_option("#region", "")
        page.mouse.click(cx + offset[0] * scale, cy + offset[1] * scale)
        assert "saved" in save(page)
        ann = read_landmarks(session / "landmarks.json", image_size=SIZE)
        placed = dict(zip(ann.ids.tolist(), ann.xy, strict=True))
        got = placed["tissue_2"]
        np.testing.assert_allclose(got, np.array(MARKERS[2]) + offset, atol=0.1)
        np.testing.assert_allclose(placed["tool_tip"], MARKERS[4], atol=0.5)
        assert ann.landmarks[-1].cluster is None
        assert page.errors == []


def test_a_point_outside_the_image_shows_runs_message_and_writes_nothing(tmp_path, open_page):
    session = texture_session(tmp_path / "s", n_frames=3)
    before = (session / "landmarks.json").read_bytes()
    with running(open_workspace(session)) as url:
        page = open_page(url)
        assert len(table(page)) == len(valid_document()["landmarks"])
        page.click("#one")
        box = page.locator("#canvas").bounding_box()
        page.mouse.click(box["x"] + 5, box["y"] + 5)  # the dark border around the frame
        message = save(page)
    assert "not saved" in message and "lies outside the 160x120 image" in message
    assert (session / "landmarks.json").read_bytes() == before
    assert not (session / "landmarks.json.bak").exists()


def test_preview_tracking_draws_where_the_points_go(tmp_path, open_page):
    session = texture_session(tmp_path / "s", n_frames=8, masks=False)
    with running(open_workspace(session)) as url:
        page = open_page(url)
        page.click("#one")
        box = page.locator("#canvas").bounding_box()
        view = page.evaluate("() => S.view")
        # Where the first landmark's path ends: 7 frames x 1 px to the right of it.
        x0, y0 = valid_document()["landmarks"][0]["xy"]
        end = (box["x"] + view["ox"] + x0 + 7, box["y"] + view["oy"] + y0)
        before = _pixel(page, end)
        page.fill("#preview-n", "8")
        page.click("#preview")
        page.wait_for_function(
            "() => document.getElementById('message').textContent.includes('tracked')"
        )
        message = page.inner_text("#message")
        assert "frames 0–7 tracked" in message
        preview = page.evaluate("() => S.preview")
        after = _pixel(page, end)
    xy = np.array(preview["xy"])
    start = np.array([lm["xy"] for lm in valid_document()["landmarks"]])
    np.testing.assert_allclose(xy[-1], start + np.array([7.0, 0.0]), atol=0.2)
    assert preview["visible"] == [[True] * 6] * 8
    # The path's end is drawn there, in the landmark's region colour (the palette's first).
    region_a = np.array([0xE6, 0x19, 0x4B])
    assert np.abs(after - region_a).max() < 30, after
    assert np.abs(before - region_a).max() > 60, before


def _pixel(page, p: tuple[float, float]) -> np.ndarray:
    _settle(page)
    rgb = png_to_rgb(page.screenshot()).astype(int)
    return rgb[int(p[1]), int(p[0])]


def test_points_of_another_frame_are_warned_of_and_not_saved(tmp_path, open_page):
    """Opened on frame 5 with landmarks annotated on frame 0: the page says so, the check
    line says what to do, and Save writes nothing until the points are moved."""
    session = texture_session(tmp_path / "s", n_frames=8)
    before = (session / "landmarks.json").read_bytes()
    with running(open_workspace(session), frame=5) as url:
        page = open_page(url)
        message = page.inner_text("#message")
        assert "These landmarks were placed on frame 0, not on frame 5" in message
        page.wait_for_function("() => document.getElementById('cursor').dataset.check")
        assert "move them onto frame 5" in page.inner_text("#cursor")
        message = save(page)
        assert "not saved" in message and "6 of 6 landmarks" in message
        assert page.errors == []
    assert (session / "landmarks.json").read_bytes() == before
