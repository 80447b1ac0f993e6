"""Small session folders for the annotation tests, written by hand so every pixel is known.

A helper of ``tests/test_annotate*.py`` (not part of the package).

- :func:`texture_session`: a smooth random texture moving ``SHIFT`` px right per frame (so a
  tracker's answer is known), an optional tool mask (a rectangle), a valid ``landmarks.json``.
- :func:`marker_session`: a flat grey frame with black 3x3 squares centred on :data:`MARKERS`
  (pixel centres, at half-integers), to find where the page drew them in a screenshot.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

SIZE = (160, 120)  # (width, height)
SHIFT = 1.0  # texture motion, px per frame (x)
MASK_BOX = (130, 0, 160, 40)  # the tool: x0, y0, x1, y1
MARKERS = ((30.5, 25.5), (70.5, 40.5), (110.5, 30.5), (40.5, 90.5), (90.5, 85.5), (125.5, 100.5))
GREY = 128


def valid_document() -> dict:
    """A landmarks.json document ``tt-viz run`` accepts for :data:`SIZE`."""
    return {
        "version": 1,
        "frame": 0,
        "landmarks": [
            {"id": "tissue_0", "role": "tissue", "cluster": "a", "xy": [40.25, 50.5]},
            {"id": "tissue_1", "role": "tissue", "cluster": "a", "xy": [60.0, 70.75]},
            {"id": "tissue_2", "role": "tissue", "cluster": "b", "xy": [90.5, 45.0]},
            {"id": "tissue_3", "role": "tissue", "cluster": "b", "xy": [100.0, 80.0]},
            {"id": "tool_tip", "role": "tool_tip", "xy": [30.0, 30.0]},
            {"id": "tool_shaft_0", "role": "tool_shaft", "xy": [20.0, 22.0]},
        ],
    }


def _write(folder: Path, frames: list[np.ndarray], masks: list[np.ndarray] | None) -> Path:
    (folder / "images").mkdir(parents=True)
    for k, im in enumerate(frames):
        cv2.imwrite(str(folder / "images" / f"{k:06d}.png"), im)
    if masks is not None:
        (folder / "masks").mkdir()
        for k, m in enumerate(masks):
            cv2.imwrite(str(folder / "masks" / f"{k:06d}.png"), m)
    return folder


def texture_session(folder: Path, n_frames: int = 8, masks: bool = True, landmarks=True) -> Path:
    """Write the moving-texture session (BGR PNG frames, plain names) and return its folder."""
    w, h = SIZE
    rng = np.random.default_rng(0)
    big = rng.uniform(0, 255, (h + 20, w + 40 + n_frames)).astype(np.float32)
    big = cv2.GaussianBlur(big, (0, 0), 2.0)
    big = cv2.normalize(big, None, 20, 235, cv2.NORM_MINMAX)
    # Frame k shows the texture moved SHIFT * k px to the right.
    frames = [
        np.repeat(big[10 : 10 + h, 20 - k : 20 - k + w, None], 3, axis=2).astype(np.uint8)
        for k in range(n_frames)
    ]
    mask = np.zeros((h, w), np.uint8)
    x0, y0, x1, y1 = MASK_BOX
    mask[y0:y1, x0:x1] = 255
    _write(folder, frames, [mask] * n_frames if masks else None)
    if landmarks:
        (folder / "landmarks.json").write_text(json.dumps(valid_document(), indent=1))
    return folder


def marker_session(folder: Path, n_frames: int = 3) -> Path:
    """Write the marker session (no landmarks.json, a mask on every frame)."""
    w, h = SIZE
    im = np.full((h, w, 3), GREY, np.uint8)
    for x, y in MARKERS:
        i, j = int(x), int(y)
        im[j - 1 : j + 2, i - 1 : i + 2] = 0
    mask = np.zeros((h, w), np.uint8)
    x0, y0, x1, y1 = MASK_BOX
    mask[y0:y1, x0:x1] = 255
    return _write(folder, [im] * n_frames, [mask] * n_frames)
