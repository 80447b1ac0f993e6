"""The own family's procedural tissue texture: pink-red tissue with multi-scale colour noise, pale
fatty patches, branching vessels and fine grain. Its pixels are the tissue coordinates."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from tt_viz.synthetic.scene import SceneConfig, scene_scale, texture_shape

__all__ = [
    "make_texture",
]


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], cell: float) -> NDArray:
    """Zero-mean, unit-variance noise with features about ``cell`` px wide, float32."""
    h, w = shape
    if cell <= 3.0:
        n = rng.standard_normal((h, w), dtype=np.float32)
        n = cv2.GaussianBlur(n, (0, 0), 0.4 * cell)
    else:
        # A coarse random grid, smoothed and stretched over the image (cells need not be square).
        g = rng.standard_normal((int(np.ceil(h / cell)) + 1, int(np.ceil(w / cell)) + 1))
        g = cv2.GaussianBlur(g.astype(np.float32), (0, 0), 0.7)
        n = cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
    n -= n.mean()
    n /= n.std() + 1e-12
    return n


def _vessel_map(rng: np.random.Generator, shape: tuple[int, int], f: float) -> NDArray:
    """Dark thin smooth curves with branches, in [0, 1], float32."""
    h, w = shape
    canvas = np.zeros((h, w), np.uint8)
    n_vessels = round(16 * h * w / (1024 * 1280))
    shift = 3
    for _ in range(n_vessels):
        start = rng.uniform([0.0, 0.0], [w, h])
        width = rng.uniform(1.0, 3.5) * f
        strength = int(rng.uniform(110, 255))
        pending = [(start, rng.uniform(0.0, 2.0 * np.pi), rng.uniform(250, 700) * f, width, 2)]
        while pending:
            p0, heading, length, wd, branches = pending.pop()
            n_steps = max(int(length / 3.0), 4)
            turn = np.convolve(rng.normal(0.0, 0.12, n_steps + 20), np.ones(15) / 15, "same")
            theta = heading + np.cumsum(turn[10 : 10 + n_steps])
            pts = p0 + 3.0 * np.cumsum(np.stack([np.cos(theta), np.sin(theta)], -1), axis=0)
            cv2.polylines(
                canvas,
                [np.round(pts * (1 << shift)).astype(np.int32)],
                isClosed=False,
                color=strength,
                thickness=max(round(wd), 1),
                lineType=cv2.LINE_AA,
                shift=shift,
            )
            for _ in range(branches):
                i = int(rng.integers(n_steps // 5, n_steps))
                side = rng.choice([-1.0, 1.0])
                pending.append(
                    (pts[i], theta[i] + side * rng.uniform(0.4, 1.1), 0.4 * length, 0.6 * wd, 0)
                )
    v = canvas.astype(np.float32) / 255.0
    return cv2.GaussianBlur(v, (0, 0), 0.6)


def make_texture(cfg: SceneConfig, rng: np.random.Generator) -> NDArray[np.uint8]:
    """Pink-red tissue: multi-scale noise, pale fatty patches, vessels and fine grain."""
    shape = texture_shape(cfg)
    f = scene_scale(cfg)

    def noise(*cells_weights: tuple[float, float]) -> NDArray:
        total = sum(wt * _smooth_noise(rng, shape, cell * f) for cell, wt in cells_weights)
        return total / np.sqrt(sum(wt * wt for _, wt in cells_weights))

    hue = noise((220, 1.0), (70, 0.5))
    fat_field = noise((110, 1.0), (30, 0.35))
    coarse = noise((160, 1.0), (80, 0.6))
    mid = noise((40, 0.8), (20, 0.6), (10, 0.5))
    fine = noise((5, 0.6), (2, 0.5))
    vessels = _vessel_map(rng, shape, f)

    red = np.array([168.0, 60.0, 62.0], np.float32)
    pink = np.array([220.0, 128.0, 118.0], np.float32)
    fat_colour = np.array([232.0, 196.0, 150.0], np.float32)
    vessel_colour = np.array([100.0, 20.0, 38.0], np.float32)

    def towards(col: NDArray, colour: NDArray, weight: NDArray) -> None:
        """``col += weight * (colour - col)`` in place; weight (H, W)."""
        diff = colour - col
        diff *= weight[..., None]
        col += diff

    col = np.empty((*shape, 3), np.float32)
    col[:] = red
    towards(col, pink, 1.0 / (1.0 + np.exp(-1.4 * hue)))
    towards(col, fat_colour, 0.6 * np.clip((fat_field - 0.9) / 0.8, 0.0, 1.0))
    col *= (1.0 + 0.12 * coarse + 0.12 * mid + 0.10 * fine)[..., None]
    towards(col, vessel_colour, 0.8 * vessels)
    col += 0.5
    return np.clip(col, 0.0, 255.0, out=col).astype(np.uint8)
