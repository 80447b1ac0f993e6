"""Small stand-ins the tests share: a frame source that counts its reads, and demonstrations of
a tool that moves in one region's frame."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np

from tt_viz.learn.estimator import Demonstration
from tt_viz.tissue.frames import tissue_frames


def numbered_frame(k: int) -> np.ndarray:
    """Frame ``k`` as (8, 8, 3) uint8, every pixel ``k``."""
    return np.full((8, 8, 3), k, np.uint8)


class Source:
    """A frame source (each call a fresh iterator over ``n`` frames, ``frame(k)`` each); counts
    the frames read; frame ``bad_at`` raises ValueError."""

    def __init__(
        self,
        n: int = 40,
        bad_at: int | None = None,
        frame: Callable[[int], np.ndarray] = numbered_frame,
    ) -> None:
        self.n, self.bad_at, self.read, self.frame = n, bad_at, 0, frame

    def __call__(self) -> Iterator[np.ndarray]:
        for k in range(self.n):
            if k == self.bad_at:
                raise ValueError(f"frame {k}: unreadable")
            self.read += 1
            yield self.frame(k)


def region_demo(
    rng: np.random.Generator, name: str, T: int = 60, noise_px: float = 0.0
) -> Demonstration:
    """Two regions; region 1 drifts on its own; the tool is fixed relative to region 1 (in the
    tissue frame's axes), moving linearly in time there, with Gaussian noise of ``noise_px``."""
    k = np.arange(T)
    t = k / (T - 1)
    drift = rng.uniform(-40, 40, 2) * np.sin(np.pi * t * rng.uniform(0.5, 2.0))[:, None]
    r0 = np.array([150.0, 200.0]) + rng.uniform(-20, 20, 2) + 0 * t[:, None]
    r1 = np.array([350.0, 220.0]) + rng.uniform(-20, 20, 2) + drift
    means = np.stack([r0, r1], axis=1)
    frames = tissue_frames(means)
    offset = np.column_stack([-30 + 60 * t, 20 - 10 * t])
    tool = r1 + np.einsum("tij,tj->ti", frames.axes, offset)
    if noise_px:
        tool = tool + rng.normal(0, noise_px, (T, 2))
    return Demonstration(name, k, t, tool, frames.angle + 0.4, frames, region_means=means)
