"""Seeded random streams and smooth random functions of time, shared by the scene families."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "bump",
    "frame_curves",
    "random_stream",
    "smooth_curve",
    "smootherstep",
    "unit_curve",
]


Array = NDArray[np.float64]


def random_stream(seed: int, *stream: int) -> np.random.Generator:
    """The random generator of ``seed``'s stream ``stream`` (independent of every other stream)."""
    return np.random.default_rng(np.random.SeedSequence([seed, *stream]))


def smooth_curve(rng: np.random.Generator, t: Array, n_harmonics: int = 3) -> Array:
    """A random smooth function of t in [0, 1] (low harmonics dominate).

    Its range over [0, 1] is centred on 0 and spans ``[-a, a]`` with ``a`` drawn in [0.5, 1], so a
    knob scaling it sets how much the quantity changes over the clip (whatever the frame count).
    """
    weights = 1.0 / np.arange(1, n_harmonics + 1)
    coef = rng.uniform(-1.0, 1.0, n_harmonics) * weights
    phase = rng.uniform(0.0, 2.0 * np.pi, n_harmonics)
    j = np.arange(1, n_harmonics + 1)
    fine = np.sin(np.pi * np.outer(np.linspace(0.0, 1.0, 257), j) + phase) @ coef
    lo, hi = fine.min(), fine.max()
    a = rng.uniform(0.5, 1.0)
    values = np.sin(np.pi * np.outer(t, j) + phase) @ coef
    return a * (2.0 * values - (hi + lo)) / max(hi - lo, 1e-12)


def unit_curve(rng: np.random.Generator, t: Array) -> Array:
    """A smooth random curve of t with largest absolute value exactly 1."""
    c = smooth_curve(rng, t)
    return c / max(np.abs(c).max(), 1e-12)


def smootherstep(x: Array) -> tuple[Array, Array]:
    """``P(x) = 6x^5 - 15x^4 + 10x^3`` on x clipped to [0, 1], and its derivative."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (x * (6.0 * x - 15.0) + 10.0), 30.0 * x * x * (x - 1.0) ** 2


_FRAMES_PER_CYCLE = 60.0  # time unit of the motion frequencies (pace 1: about one cycle a clip)


def frame_curves(rng: np.random.Generator, n_frames: int, n: int, pace: float) -> Array:
    """``n`` smooth random functions of the frame index, shape (T, n), peak ``|value|`` 1.

    Three sinusoids each (the first about ``pace`` cycles per 60 frames, higher ones weaker);
    with ``pace`` 0 they are constants.
    """
    k = np.arange(n_frames, dtype=np.float64)
    mult = np.array([1.0, 1.9, 3.3])[:, None]
    freq = pace * rng.uniform(0.5, 1.2, (3, n)) * mult / _FRAMES_PER_CYCLE
    amp = rng.uniform(0.6, 1.0, (3, n)) / np.array([1.0, 3.0, 8.0])[:, None]
    phase = rng.uniform(0.0, 2.0 * np.pi, (3, n))
    f = np.einsum("hn,thn->tn", amp, np.sin(2.0 * np.pi * freq * k[:, None, None] + phase))
    return f / np.maximum(np.abs(f).max(axis=0), 1e-12)


def bump(rng: np.random.Generator, n_frames: int, n: int, pace: float) -> Array:
    """Smooth functions in [0, 1] (T, n), 0 about half of the time: how strong an effect is."""
    return np.clip(frame_curves(rng, n_frames, n, pace), 0.0, None)
