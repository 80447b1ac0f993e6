"""A measurement on a rendered tool mask, shared by the generator tests: where the tool really is,
independent of how the generator computed its pose."""

from __future__ import annotations

import numpy as np


def tool_outline(
    mask: np.ndarray, tip: np.ndarray, angle: float, scale: float = 1.0
) -> tuple[float, np.ndarray, np.ndarray]:
    """Measured on a tool mask: how far it reaches past ``tip`` along the axis at ``angle``, and
    the centre offsets and widths (px) of its cross-sections 60-130 px (times ``scale``) behind
    the tip (those inside the image)."""
    d = np.array([np.cos(angle), np.sin(angle)])
    n = np.array([-d[1], d[0]])
    h, w = mask.shape

    def on(p: np.ndarray) -> np.ndarray:
        px = np.floor(p).astype(int)
        ok = (px >= 0).all(-1) & (px[:, 0] < w) & (px[:, 1] < h)
        return np.where(ok, mask[np.clip(px[:, 1], 0, h - 1), np.clip(px[:, 0], 0, w - 1)], False)

    t = np.arange(-10.0, 10.0, 0.25)
    far = float(t[on(tip + t[:, None] * d)].max())
    offsets, widths = [], []
    b = np.arange(-40.0, 40.0, 0.25) * scale
    for a in np.arange(60.0, 131.0, 10.0) * scale:
        p = tip - a * d + b[:, None] * n
        if not ((p >= 0).all() and (p[:, 0] < w).all() and (p[:, 1] < h).all()):
            continue
        inside = b[on(p)]
        offsets.append(0.5 * (inside.min() + inside.max()))
        widths.append(inside.max() - inside.min())
    return far, np.array(offsets), np.array(widths)
