"""The instrument: its sprite (a rigid grasper drawn in its own frame), its placement in an image
and its landmarks (the tip and points on the shaft axis).

The tool frame has ``a`` along the axis (tip at 0, shaft at ``a < 0``) and ``b`` across it; the
tool's angle is that of the vector from the shaft to the tip, ``atan2(dy, dx)`` (docs/formats.md).
"""

from __future__ import annotations

import functools

import cv2
import numpy as np
from numpy.typing import NDArray

from tt_viz.geometry.se2 import rotation_matrix

__all__ = [
    "CLEVIS_BASE",
    "JAW_END",
    "tool_layers",
    "tool_points",
    "tool_sprite",
]


Array = NDArray[np.float64]

# Tool geometry for a 44 px wide shaft (scaled with the tool width), distances from the tip along
# the shaft axis (negative = towards the shaft).
JAW_END = 3.0  # the rounded jaw tips reach this far past the tip landmark
_JAW_BASE = -38.0
CLEVIS_BASE = -52.0  # where the shaft ends: shaft landmarks lie behind it
_RINGS = ((-72.0, -66.0), (-114.0, -108.0), (-132.0, -126.0))


@functools.lru_cache(maxsize=8)
def tool_sprite(
    tool_width: float, length: float
) -> tuple[NDArray[np.uint8], NDArray[np.uint8], tuple[float, float]]:
    """The instrument in its own frame (a along the axis, tip at 0, shaft at a < 0; b across).

    Returns the colour (h, w, 3) uint8 (defined past the outline too, so that interpolation at the
    edges keeps the edge colour), the coverage alpha (h, w) uint8 and the frame's ``(a, b)`` at the
    sprite's top-left corner. Rendered with 4x4 supersampling for smooth edges.
    """
    g = tool_width / 44.0
    half = tool_width / 2.0
    a0, a1 = -length, JAW_END * g + 3.0
    b0, b1 = -half - 3.0, half + 3.0
    ss = 4
    na, nb = int(np.ceil(a1 - a0)), int(np.ceil(b1 - b0))
    a = a0 + (np.arange(na * ss) + 0.5) / ss
    b = b0 + (np.arange(nb * ss) + 0.5) / ss
    A, B = np.meshgrid(a, b)  # (nb*ss, na*ss)

    # Zones along the axis: shaft, clevis (the wrist with its pin), jaws.
    in_shaft = A < CLEVIS_BASE * g
    in_clevis = (A >= CLEVIS_BASE * g) & (A < _JAW_BASE * g)
    in_jaws = A >= _JAW_BASE * g
    jaw_r = 4.0 * g
    cap_a = JAW_END * g - jaw_r
    frac = np.clip((cap_a - A) / (cap_a - _JAW_BASE * g), 0.0, 1.0)
    jaw_half = jaw_r + 12.0 * g * frac**0.8
    clevis_half = 19.0 * g
    local_half = np.where(in_shaft, half, np.where(in_clevis, clevis_half, jaw_half))
    cap = (A - cap_a) ** 2 + B**2 <= jaw_r**2
    inside = ((np.abs(B) <= local_half) & (A <= cap_a)) | (in_jaws & cap)

    # Metal: cylindrical shading with a specular streak; dark rings on the shaft.
    nb_ = np.clip(B / local_half, -1.0, 1.0)
    diffuse = np.sqrt(1.0 - nb_**2)
    spec = np.exp(-(((nb_ + 0.35) / 0.18) ** 2))
    base = np.where(
        in_shaft[..., None],
        np.array([165.0, 168.0, 172.0]),
        np.where(
            in_clevis[..., None], np.array([118.0, 120.0, 126.0]), np.array([142.0, 142.0, 148.0])
        ),
    )
    shine = np.where(in_shaft, 110.0, 70.0)
    ring = np.zeros_like(A, dtype=bool)
    for lo, hi in _RINGS:
        ring |= in_shaft & (A >= lo * g) & (A <= hi * g)
    base = np.where(ring[..., None], np.array([38.0, 38.0, 42.0]), base)
    shine = np.where(ring, 30.0, shine)
    # The jaws: serrated grip faces and a dark slit between the two jaws; a pin in the clevis.
    teeth = in_jaws & (np.abs(B) < 0.6 * jaw_half) & (np.sin(2.0 * np.pi * A / (3.5 * g)) > 0.0)
    base = np.where(teeth[..., None], base * 0.75, base)
    pin_a = 0.5 * (CLEVIS_BASE + _JAW_BASE) * g
    pin = in_clevis & ((A - pin_a) ** 2 + B**2 <= (4.5 * g) ** 2)
    base = np.where(pin[..., None], np.array([205.0, 205.0, 210.0]), base)
    colour = base * (0.3 + 0.7 * diffuse)[..., None] + (shine * spec)[..., None]
    slit = in_jaws & (np.abs(B) < 1.3 * g) & (A > (_JAW_BASE + 2.0) * g) & (A < -6.0 * g)
    colour = np.where(slit[..., None], np.array([22.0, 22.0, 26.0]), colour)

    def down(x: NDArray) -> NDArray:
        return x.reshape(nb, ss, na, ss, *x.shape[2:]).mean(axis=(1, 3))

    colour8 = np.clip(np.round(down(np.clip(colour, 0.0, 255.0))), 0, 255).astype(np.uint8)
    alpha8 = np.round(down(inside.astype(np.float64)) * 255.0).astype(np.uint8)
    colour8.setflags(write=False)
    alpha8.setflags(write=False)
    return colour8, alpha8, (a0, b0)


def tool_layers(
    tool_width: float,
    length: float,
    size: tuple[int, int],
    tip: Array,
    angle: float,
    *,
    scale: float = 1.0,
    colour: bool = True,
) -> tuple[NDArray[np.uint8], NDArray[np.uint8] | None]:
    """The tool drawn in an image of ``size`` (W, H): coverage alpha (H, W) uint8 and colour
    (H, W, 3) uint8 (None unless ``colour``).

    Parameters
    ----------
    tool_width : shaft diameter, px (before ``scale``).
    length : sprite length behind the tip, px (long enough to leave the image).
    tip : shape (2,), the tip in the image, px.
    angle : the tool's angle, radians.
    scale : image scale of the tool (a camera zoom), 1 = none.
    """
    rgb, alpha, (a0, b0) = tool_sprite(float(tool_width), float(length))
    R = scale * rotation_matrix(angle)
    # sprite index i -> frame (a, b) = i + 0.5 + (a0, b0) -> image point tip + R (a, b);
    # image index = point - 0.5.
    M = np.hstack([R, (R @ np.array([0.5 + a0, 0.5 + b0]) + tip - 0.5)[:, None]])
    a = cv2.warpAffine(alpha, M, size, flags=cv2.INTER_LINEAR, borderValue=0)
    c = cv2.warpAffine(rgb, M, size, flags=cv2.INTER_LINEAR, borderValue=0) if colour else None
    return a, c


def tool_points(
    shaft_px: tuple[float, ...], tip: Array, angle: Array, scale: Array | None = None
) -> Array:
    """Tip and shaft landmarks, shape (T, 1 + S, 2), from tips (T, 2) and angles (T,).

    ``shaft_px`` are the shaft landmarks' distances from the tip, px; ``scale`` (T,) scales them
    per frame (a camera zoom; None = 1).
    """
    d = np.stack([np.cos(angle), np.sin(angle)], -1)
    dist = np.array([0.0, *shaft_px])
    if scale is not None:
        dist = scale[:, None] * dist
    return tip[:, None, :] - dist[..., None] * d[:, None, :]
