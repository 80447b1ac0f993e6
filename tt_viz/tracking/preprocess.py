"""Image preparation for the LK tracker: each RGB frame as the tracker sees it.

Grey levels with their local contrast normalised (a difference from the Gaussian local mean,
divided by the local standard deviation): slow illumination changes, vignetting and haze cancel
out. Specular highlights (bright, unsaturated pixels) are found so that every patch comparison
can leave them out.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from tt_viz.tracking._affine import frame_stack
from tt_viz.tracking.lk_settings import LKSettings

__all__ = [
    "TrackerFrame",
    "glare_mask",
    "grow_mask",
    "local_mean",
    "normalise_contrast",
    "plain_gray",
    "prepare_frame",
    "tissue_mean",
    "union",
]


@dataclass(frozen=True)
class TrackerFrame:
    """One frame as the tracker sees it: normalised grey (uint8, for LK), its float stack (grey
    and derivatives, for patch matches), the tool mask and the highlights (None where absent),
    and the plain grey levels (for the plain-LK groups)."""

    gray: NDArray[np.uint8]
    stack: NDArray[np.float32]
    mask: NDArray[np.bool_] | None
    glare: NDArray[np.bool_] | None
    plain: NDArray[np.uint8]


def prepare_frame(
    rgb: NDArray[np.uint8],
    mask: NDArray[np.bool_] | None,
    ref_mean: float | None,
    settings: LKSettings,
) -> TrackerFrame:
    """The tracker's view of one RGB (H, W, 3) (or grey (H, W)) uint8 frame.

    Parameters
    ----------
    rgb : the frame.
    mask : the tool mask (H, W) bool, or None; an empty one counts as None.
    ref_mean : the query frame's mean plain grey level over the tissue (used only with
        ``settings.normalise_sigma == 0``, to scale the plain grey levels to it), or None.
    settings : the tracker's settings (normalisation and highlight thresholds).
    """
    if mask is not None and not cv2.countNonZero(mask.view(np.uint8)):
        mask = None  # an empty mask hides nothing, and costs a dilation per frame
    plain = plain_gray(rgb)
    glare = glare_mask(rgb, settings.glare_value, settings.glare_saturation)
    gray = plain
    if settings.normalise_sigma > 0:
        gray = normalise_contrast(plain, settings.normalise_sigma, settings.normalise_floor)
    elif ref_mean is not None:
        m = tissue_mean(plain, mask)
        if m > 1.0:
            gray = cv2.convertScaleAbs(plain, alpha=ref_mean / m)
    return TrackerFrame(gray=gray, stack=frame_stack(gray), mask=mask, glare=glare, plain=plain)


def normalise_contrast(
    gray: NDArray[np.uint8], sigma: float, floor: float = 10.0
) -> NDArray[np.uint8]:
    """Local contrast normalisation of a grey image, (H, W) uint8 -> (H, W) uint8.

    ``z = (I - G * I) / sqrt(G * (I - G * I)^2 + floor^2)`` with ``G`` a smoothing of about
    ``sigma`` pixels (see :func:`local_mean`), stored as ``128 + 32 z`` (clipped to 0..255): a
    local gain and offset (illumination, vignetting, haze) cancel out, texture stays. ``floor``
    (grey levels) keeps flat areas (a metal shaft, a saturated highlight) from being amplified
    into noise.
    """
    g = gray.astype(np.float32)
    d = g - local_mean(g, sigma)
    sd = local_mean(d * d, sigma)
    sd += floor * floor
    np.sqrt(sd, out=sd)
    d *= 32.0
    d /= sd
    d += 128.0
    np.clip(d, 0.0, 255.0, out=d)
    return d.astype(np.uint8)


def local_mean(img: NDArray[np.float32], sigma: float) -> NDArray[np.float32]:
    """Gaussian-weighted local mean of ``img`` (H, W) at about ``sigma`` pixels, computed on an
    image pyramid (each ``pyrDown`` halves the size with a 5-tap Gaussian) and brought back to
    full size bilinearly: a few times faster than a full-size Gaussian of that width, and
    unbiased (a linear ramp comes back as itself away from the borders)."""
    h, w = img.shape[:2]
    small, f = img, 1
    while sigma / f >= 4.0 and min(small.shape[:2]) >= 64:
        small = cv2.pyrDown(small)
        f *= 2
    # Each pyrDown level contributes a Gaussian of about 1 px at its own scale.
    rest = np.sqrt(max((sigma / f) ** 2 - (1.0 if f > 1 else 0.0), 0.25))
    small = cv2.GaussianBlur(small, (0, 0), rest)
    if f == 1:
        return small
    # pyrDown's sample j sits on input pixel f * j (not at the centre of a block, as
    # cv2.resize assumes): map full-size pixel x to x / f.
    to_small = np.array([[1.0 / f, 0.0, 0.0], [0.0, 1.0 / f, 0.0]])
    return cv2.warpAffine(
        small, to_small, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )  # fmt: skip


def glare_mask(
    rgb: NDArray[np.uint8], value: int = 235, saturation: int = 60, grow: int = 2
) -> NDArray[np.bool_] | None:
    """Specular highlights of an RGB frame (H, W, 3): pixels at least ``value`` bright (the HSV
    value, the largest channel, 0–255) and at most ``saturation`` saturated (HSV saturation,
    0–255), grown by ``grow`` pixels; None where there are none. A grey frame: pixels at least
    ``value`` bright."""
    if rgb.ndim == 2:
        m = cv2.inRange(rgb, value, 255)
    else:
        hsv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)
        m = cv2.inRange(hsv, (0, 0, value), (255, saturation, 255))
    if not cv2.countNonZero(m):
        return None
    return grow_mask(m > 0, grow)


def grow_mask(mask: NDArray[np.bool_] | None, px: int) -> NDArray[np.bool_] | None:
    """The mask dilated by ``px`` pixels (None stays None)."""
    if mask is None or px <= 0:
        return mask
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    return cv2.dilate(mask.astype(np.uint8), k) > 0


def union(a: NDArray[np.bool_] | None, b: NDArray[np.bool_] | None) -> NDArray[np.bool_] | None:
    """The union of two masks, either of which may be None (None where both are)."""
    if a is None:
        return b
    if b is None:
        return a
    return a | b


def plain_gray(rgb: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """Plain grey levels (H, W) uint8 of an RGB (H, W, 3) or grey frame."""
    if rgb.ndim == 2:
        return np.ascontiguousarray(rgb, dtype=np.uint8)
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)


def tissue_mean(gray: NDArray[np.uint8], mask: NDArray[np.bool_] | None) -> float:
    """Mean grey level off the tool ``mask`` (of the whole image without one, or where the mask
    covers everything)."""
    if mask is None:
        return float(cv2.mean(gray)[0])
    keep = (~mask).astype(np.uint8)
    if not keep.any():
        return float(cv2.mean(gray)[0])
    return float(cv2.mean(gray, mask=keep)[0])
