"""Stability of the tissue reference frame where the region layout passes through isotropy.

Run by hand: ``python benchmarks/bench_frame_stability.py``. Prints, for the scenarios of issue 8
(section 1), how many random seeds end with the frame's first axis 90° or 180° off the true
rotation, and the largest frame-to-frame step beyond the true one; it asserts nothing
(``tests/test_frame_stability.py`` holds the assertions).

Scenarios (K regions whose means have equal spreads along two perpendicular directions, scaled
by ``sx(t)``, ``sy(t)`` px, turned by the true angle ``theta(t)``, moved, plus Gaussian noise):

- ``crossing_45``: four regions on the axes, spreads 100:80 -> 80:100, a constant 45° rotation,
  no noise;
- ``crossing_rotating``: random layouts of 4 regions, spreads 100:80 -> 80:100 while the layout
  turns by up to 2°/frame, noise 0.1-1 px (40 seeds);
- ``near_isotropic``: random layouts, spreads 100:99, a constant random rotation, noise 0.5 px.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from tt_viz.geometry import rotation_matrix, wrap_angle
from tt_viz.tissue.frames import TissueFrames, tissue_frames

Array = np.ndarray


def whitened_layout(rng: np.random.Generator, k: int) -> Array:
    """K points (K, 2), centred, with unit standard deviation along x and y and none across."""
    p = rng.normal(size=(k, 2))
    p -= p.mean(axis=0)
    cov = p.T @ p / k
    w, v = np.linalg.eigh(cov)
    return p @ v @ np.diag(w**-0.5) @ v.T


def layout_means(
    base: Array, sx: Array, sy: Array, theta: Array, rng: np.random.Generator, noise: float
) -> Array:
    """Region means (T, K, 2): ``base`` scaled by (sx, sy), turned by theta, moved, noisy."""
    T = theta.shape[0]
    scaled = base[None] * np.stack([sx, sy], axis=-1)[:, None, :]
    turned = np.einsum("tij,tkj->tki", rotation_matrix(theta), scaled)
    shift = np.stack([np.linspace(300, 340, T), np.linspace(250, 230, T)], axis=-1)
    return turned + shift[:, None] + rng.normal(scale=noise, size=turned.shape)


def errors(f: TissueFrames, theta: Array) -> tuple[float, float]:
    """End error of the total rotation and largest step beyond the true one, degrees."""
    got = np.unwrap(f.angle)
    end = np.degrees(wrap_angle((got[-1] - got[0]) - (theta[-1] - theta[0])))
    step = np.degrees(np.abs(wrap_angle(np.diff(got) - np.diff(theta))))
    return float(end), float(step.max())


def spreads(T: int) -> tuple[Array, Array]:
    """Spreads (T,) along the layout's two directions: 100:80 -> 80:100 px."""
    s = np.linspace(0.0, 1.0, T)
    return 100.0 - 20.0 * s, 80.0 + 20.0 * s


def run(frames_fn: Callable[[Array], TissueFrames], label: str) -> None:
    # Four regions on the axes, a constant 45° rotation, no noise; 41 frames, so that the
    # middle one is exactly isotropic.
    T = 41
    sx, sy = spreads(T)
    base = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]]) * np.sqrt(2.0)
    theta = np.full(T, np.pi / 4)
    end, step = errors(
        frames_fn(layout_means(base, sx, sy, theta, np.random.default_rng(0), 0)), theta
    )
    print(f"{label} crossing_45: end {end:+.1f}°, largest extra step {step:.1f}°")
    # Random layouts that rotate while the spreads cross, with noise.
    T = 101
    sx, sy = spreads(T)
    for noise in (0.1, 0.3, 1.0):
        off, worst_end, worst_step = 0, 0.0, 0.0
        for seed in range(40):
            rng = np.random.default_rng(seed)
            base = whitened_layout(rng, 4)
            rate = np.radians(rng.uniform(-2.0, 2.0))
            theta = rng.uniform(-np.pi, np.pi) + rate * np.arange(T)
            end, step = errors(frames_fn(layout_means(base, sx, sy, theta, rng, noise)), theta)
            off += abs(end) > 45.0
            worst_end, worst_step = max(worst_end, abs(end)), max(worst_step, step)
        print(
            f"{label} crossing_rotating, noise {noise} px: {off}/40 seeds end 90° or 180° off; "
            f"largest end error {worst_end:.1f}°, largest extra step {worst_step:.1f}°"
        )
    # Near-isotropic layouts: jitter.
    worst = 0.0
    for seed in range(40):
        rng = np.random.default_rng(100 + seed)
        base = whitened_layout(rng, int(rng.integers(3, 7)))
        theta = np.full(T, rng.uniform(-np.pi, np.pi))
        means = layout_means(base, np.full(T, 100.0), np.full(T, 99.0), theta, rng, 0.5)
        worst = max(worst, errors(frames_fn(means), theta)[1])
    print(f"{label} near_isotropic: largest step {worst:.1f}° (the true step is 0)")


if __name__ == "__main__":
    run(tissue_frames, "tt-viz")
