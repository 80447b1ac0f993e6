"""Image realism shared by the scene families: vignetting, sensor noise and specular glints.

The glints of the procedural families are view-dependent highlights that slide over the tissue;
:func:`elliptic_blob` draws one (the real-texture family's highlights use it too).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.special import ndtri

from tt_viz.geometry.se2 import apply_transform
from tt_viz.synthetic.curves import random_stream
from tt_viz.synthetic.scene import NOISE, SceneConfig, scene_scale

__all__ = [
    "Glints",
    "add_glints",
    "elliptic_blob",
    "make_glints",
    "noise_table",
    "sensor_noise",
    "vignette",
]


Array = NDArray[np.float64]


@dataclass(frozen=True)
class Glints:
    """View-dependent highlights: image position ``G(k) base + drift * (t - 1/2)``."""

    base: Array  # (n, 2) tissue coords
    drift: Array  # (n, 2) px over the clip
    sigma: Array  # (n, 2) px
    angle: Array  # (n,)
    strength: Array  # (T, n) grey levels


@functools.lru_cache(maxsize=8)
def vignette(width: int, height: int, strength: float) -> NDArray[np.float32]:
    """Brightness gain (H, W, 3) float32, 1 at the centre falling to ``1 - strength`` at the
    corners (quadratic in the distance); read-only."""
    y, x = np.mgrid[0:height, 0:width] + 0.5
    r2 = ((x - width / 2.0) ** 2 + (y - height / 2.0) ** 2) / (
        (width / 2.0) ** 2 + (height / 2.0) ** 2
    )
    v = np.repeat((1.0 - strength * r2).astype(np.float32)[..., None], 3, axis=2)
    v.setflags(write=False)
    return v


@functools.lru_cache(maxsize=4)
def noise_table(sigma: float) -> NDArray[np.float32]:
    """Gaussian quantiles of the 256 byte values: a uniform random byte -> Gaussian noise."""
    return (sigma * ndtri((np.arange(256) + 0.5) / 256.0)).astype(np.float32)


def sensor_noise(seed: int, k: int, cfg: SceneConfig) -> NDArray[np.float32]:
    """Sensor noise of frame k (H, W, 3): independent per pixel and channel, sigma grey levels."""
    raw = random_stream(seed, NOISE, k).integers(0, 256, (cfg.height, cfg.width, 3), dtype=np.uint8)
    return cv2.LUT(raw, noise_table(float(cfg.noise_sigma)))


def make_glints(cfg: SceneConfig, rng: np.random.Generator, region_centres: Array) -> Glints | None:
    """Eight glints around the regions (R, 2), pulsing in time; None when ``cfg.specular`` is 0."""
    if cfg.specular == 0.0:
        return None
    f = scene_scale(cfg)
    n = 8
    lo, hi = region_centres.min(axis=0) - 60.0 * f, region_centres.max(axis=0) + 60.0 * f
    t = np.linspace(0.0, 1.0, cfg.n_frames)
    freq = rng.uniform(0.5, 2.0, n)
    phase = rng.uniform(0.0, 2.0 * np.pi, n)
    pulse = np.clip(0.4 + 0.8 * np.sin(2.0 * np.pi * np.outer(t, freq) + phase), 0.0, 1.0)
    return Glints(
        base=rng.uniform(lo, hi, (n, 2)),
        drift=rng.uniform(-20.0, 20.0, (n, 2)) * f,
        sigma=np.stack([rng.uniform(2.0, 6.0, n), rng.uniform(1.2, 2.5, n)], -1) * f,
        angle=rng.uniform(0.0, np.pi, n),
        strength=255.0 * cfg.specular * pulse,
    )


def elliptic_blob(
    size: tuple[int, int],
    centre: Array,
    sigma: Array,
    angle: float,
    strength: float,
    reach: float = 3.0,
) -> tuple[slice, slice, Array] | None:
    """An elliptical Gaussian highlight ``strength * exp(-(u/sx)^2/2 - (v/sy)^2/2)`` (u, v along
    and across ``angle``, radians) centred at ``centre`` (x, y) px, cut ``reach`` sigmas out and
    clipped to an image of ``size`` (W, H): the rows and columns it covers and the blob there,
    or None where nothing of it is inside (or ``strength <= 0``)."""
    w, h = size
    cx, cy = float(centre[0]), float(centre[1])
    sx, sy = float(sigma[0]), float(sigma[1])
    r = int(np.ceil(reach * max(sx, sy)))
    x0, x1 = max(int(cx) - r, 0), min(int(cx) + r + 1, w)
    y0, y1 = max(int(cy) - r, 0), min(int(cy) + r + 1, h)
    if x0 >= x1 or y0 >= y1 or strength <= 0.0:
        return None
    yy, xx = np.mgrid[y0:y1, x0:x1] + 0.5
    dx, dy = xx - cx, yy - cy
    u = np.cos(angle) * dx + np.sin(angle) * dy
    v = -np.sin(angle) * dx + np.cos(angle) * dy
    return slice(y0, y1), slice(x0, x1), strength * np.exp(-0.5 * ((u / sx) ** 2 + (v / sy) ** 2))


def add_glints(img: NDArray[np.uint8], gl: Glints, G: Array, k: int, n_frames: int) -> None:
    """Add saturated elliptical highlights to the tissue image in place (tool drawn over them)."""
    h, w = img.shape[:2]
    t = k / max(n_frames - 1, 1)
    centres = apply_transform(G, gl.base) + gl.drift * (t - 0.5)
    for c, sigma, ang, strength in zip(centres, gl.sigma, gl.angle, gl.strength[k], strict=True):
        cut = elliptic_blob((w, h), c, sigma, ang, strength, reach=3.0)
        if cut is None:
            continue
        rows, cols, blob = cut
        patch = img[rows, cols].astype(np.float64) + blob[..., None]
        img[rows, cols] = np.clip(np.round(patch), 0, 255).astype(np.uint8)
