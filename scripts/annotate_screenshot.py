"""Make ``docs/annotate.png``: the ``tt-viz annotate`` page on a synthetic session, from headless
Chromium, with a tracking preview drawn and one landmark selected.

    .venv/bin/python scripts/annotate_screenshot.py [--out docs/annotate.png]

The session (640x512, 40 frames, its landmarks, tool masks) is written to a temporary folder;
the page is served on 127.0.0.1 and stopped at the end. Needs a Chromium (on PATH, or named by
``$TT_VIZ_CHROMIUM``) and the ``playwright`` package.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from tt_viz.annotate import open_workspace, running
from tt_viz.synthetic import SceneConfig, make_session, write_session

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from browser import chromium_args, find_chromium


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/annotate.png"))
    args = parser.parse_args(argv)
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as tmp:
        scene = make_session(0, name="synthetic_0", config=SceneConfig(n_frames=40))
        folder = write_session(scene, Path(tmp) / "synthetic_0", layout="plain")
        with running(open_workspace(folder)) as url, sync_playwright() as p:
            browser = p.chromium.launch(executable_path=find_chromium(), args=chromium_args())
            try:
                page = browser.new_page(viewport={"width": 1280, "height": 720})
                page.goto(url)
                page.wait_for_selector("body[data-ready='1']")
                page.fill("#preview-n", "40")
                page.click("#preview")
                page.wait_for_function(
                    "() => document.getElementById('message').textContent.includes('tracked')"
                )
                page.locator("#list tbody tr").nth(2).click()
                page.mouse.move(5, 700)
                args.out.parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(args.out))
            finally:
                browser.close()
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
