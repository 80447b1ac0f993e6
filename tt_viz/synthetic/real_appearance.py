"""The appearance effects of a real-texture sequence: global and local illumination, specular
highlights that follow the light, haze and motion blur (all in image pixels / grey levels)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from tt_viz.synthetic.appearance import elliptic_blob
from tt_viz.synthetic.curves import bump, frame_curves, random_stream
from tt_viz.synthetic.real_config import BLUR, HAZE, HIGHLIGHTS, LIGHT, WarpConfig

__all__ = [
    "Appearance",
    "add_highlights",
    "haze",
    "illumination",
    "make_appearance",
    "motion_kernel",
]


Array = NDArray[np.float64]


@dataclass(frozen=True)
class Appearance:
    """Per-frame appearance parameters (all in image pixels / grey levels)."""

    gain: Array  # (T,)
    bias: Array  # (T,)
    light_xy: Array  # (T, 2) the light cone's centre in the image
    light: Array  # (T,) strength of the soft light spot
    highlight_xy: Array  # (T, K, 2)
    highlight_sigma: Array  # (K, 2) px
    highlight_angle: Array  # (K,)
    highlight_strength: Array  # (T, K) grey levels at the centre (over 255 saturates)
    blur: Array  # (T,) Gaussian sigma, px
    haze_fields: NDArray[np.float32]  # (3, h, w) coarse unit noise
    haze_weights: Array  # (T, 4): three field weights and the overall opacity


def make_appearance(cfg: WarpConfig, size: tuple[int, int], seed: int) -> Appearance:
    width, height = size
    T = cfg.n_frames
    lrng = random_stream(seed, LIGHT)
    lf = frame_curves(lrng, T, 5, cfg.pace)
    gain = 1.0 + cfg.gain_pct / 100.0 * lf[:, 0]
    bias = cfg.bias * lf[:, 1]
    light_xy = np.array([width / 2.0, height / 2.0]) + lf[:, 2:4] * [0.25 * width, 0.25 * height]
    light = cfg.light * (0.75 + 0.25 * lf[:, 4])

    K = cfg.highlights
    hrng = random_stream(seed, HIGHLIGHTS)
    anchors = hrng.uniform([0.15 * width, 0.15 * height], [0.85 * width, 0.85 * height], (K, 2))
    wobble = frame_curves(hrng, T, 2 * K, cfg.pace).reshape(T, K, 2) * 6.0
    # Highlights are where the light's reflection meets the camera: they follow the light.
    highlight_xy = anchors + 0.8 * (light_xy - light_xy[0])[:, None, :] + wobble
    highlight_sigma = np.stack([hrng.uniform(2.5, 6.0, K), hrng.uniform(1.5, 3.0, K)], -1)
    highlight_angle = hrng.uniform(0.0, np.pi, K)
    pulse = np.clip(0.3 + 0.7 * frame_curves(hrng, T, K, 2.0 * cfg.pace), 0.0, 1.0)
    highlight_strength = 600.0 * pulse

    brng = random_stream(seed, BLUR)
    blur = cfg.blur_sigma * bump(brng, T, 1, cfg.pace)[:, 0]

    zrng = random_stream(seed, HAZE)
    hh, hw = max(height // 48, 2), max(width // 48, 2)
    fields = zrng.standard_normal((3, hh, hw)).astype(np.float32)
    fields = np.stack([cv2.GaussianBlur(f, (0, 0), 1.0) for f in fields])
    fields /= fields.std(axis=(1, 2), keepdims=True) + 1e-6
    hz = frame_curves(zrng, T, 4, cfg.pace)
    haze_weights = np.concatenate([hz[:, :3], (cfg.haze * (0.6 + 0.4 * hz[:, 3]))[:, None]], 1)
    return Appearance(
        gain=gain,
        bias=bias,
        light_xy=light_xy,
        light=light,
        highlight_xy=highlight_xy,
        highlight_sigma=highlight_sigma,
        highlight_angle=highlight_angle,
        highlight_strength=highlight_strength,
        blur=blur,
        haze_fields=fields,
        haze_weights=haze_weights,
    )


def illumination(cfg: WarpConfig, app: Appearance, k: int, size: tuple[int, int]) -> Array:
    """Multiplicative light field of frame k, shape (H, W) float32 (gain included)."""
    width, height = size
    x = np.arange(width, dtype=np.float32) + 0.5 - np.float32(app.light_xy[k, 0])
    y = np.arange(height, dtype=np.float32) + 0.5 - np.float32(app.light_xy[k, 1])
    field = np.full((height, width), np.float32(app.gain[k]), np.float32)
    if app.light[k] > 0.0:
        s = 0.3 * width
        spot = np.outer(np.exp(-0.5 * (y / s) ** 2), np.exp(-0.5 * (x / s) ** 2))
        field *= 1.0 + np.float32(app.light[k]) * (spot - 0.5)
    if cfg.vignette > 0.0:
        r2 = np.add.outer((y / (height / 2.0)) ** 2, (x / (width / 2.0)) ** 2) / 2.0
        field *= np.clip(1.0 - cfg.vignette * r2, 0.05, None)
    return field


def add_highlights(img: NDArray[np.float32], app: Appearance, k: int) -> None:
    """Add white elliptical glints to ``img`` (H, W, 3) float32 in place (saturating cores)."""
    h, w = img.shape[:2]
    for c, sigma, ang, strength in zip(
        app.highlight_xy[k],
        app.highlight_sigma,
        app.highlight_angle,
        app.highlight_strength[k],
        strict=True,
    ):
        cut = elliptic_blob((w, h), c, sigma, ang, strength, reach=3.5)
        if cut is not None:
            rows, cols, blob = cut
            img[rows, cols] += blob.astype(np.float32)[..., None]


def haze(app: Appearance, k: int, size: tuple[int, int]) -> NDArray[np.float32]:
    """Veil opacity of frame k, shape (H, W) float32 in [0, haze)."""
    w = app.haze_weights[k]
    coarse = np.tensordot(w[:3].astype(np.float32), app.haze_fields, axes=1)
    coarse = np.float32(w[3]) / (1.0 + np.exp(-1.5 * coarse - 0.5))
    return cv2.resize(coarse, size, interpolation=cv2.INTER_CUBIC).clip(0.0, 0.999)


def motion_kernel(v: Array) -> NDArray[np.float32] | None:
    """Normalised line kernel along the image motion ``v`` (px over the exposure), or None."""
    length = float(np.hypot(*v))
    if length < 1.0:
        return None
    r = int(np.ceil(length / 2.0)) + 1
    n = 2 * r + 1
    s = np.linspace(-0.5, 0.5, max(8 * int(np.ceil(length)), 16))
    pts = s[:, None] * v + r  # kernel index coords (centre pixel = r)
    i0 = np.floor(pts).astype(int)
    f = pts - i0
    k = np.zeros((n, n), np.float64)
    for ox, oy, wt in (
        (0, 0, (1 - f[:, 0]) * (1 - f[:, 1])),
        (1, 0, f[:, 0] * (1 - f[:, 1])),
        (0, 1, (1 - f[:, 0]) * f[:, 1]),
        (1, 1, f[:, 0] * f[:, 1]),
    ):
        np.add.at(k, (i0[:, 1] + oy, i0[:, 0] + ox), wt)
    return (k / k.sum()).astype(np.float32)
