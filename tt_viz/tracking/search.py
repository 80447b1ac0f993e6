"""An exhaustive search for patches around an estimate: how the LK tracker looks for a lost point
again (re-acquisition), further than a Gauss–Newton match reaches.

Each point's template (its samples every ``patch_step`` pixels over the window, from
:func:`~tt_viz.tracking._affine.make_templates`) is correlated (``cv2.matchTemplate``,
normalised, its zero-weight samples masked out) with the frame sampled on the same grid around
the point's estimate, over a disc of its own radius. The best few places, apart from one
another, are returned; the caller verifies them with the affine match before taking one.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from tt_viz.tracking._affine import Templates
from tt_viz.tracking.base import Array

__all__ = ["SearchResult", "search_templates"]


@dataclass(frozen=True)
class SearchResult:
    """For M points, the K best places, each at least three grid steps from the better ones:
    places (M, K, 2) px and their correlations (M, K), best first; NaN / -1 where there are
    fewer (the disc was blocked, outside the image, or has fewer peaks)."""

    xy: Array
    score: Array


def search_templates(
    gray: NDArray[np.float32],
    templates: Templates,
    idx: NDArray[np.intp],
    centres: Array,
    radius: Array,
    step: float,
    blocked: Callable[[Array, int], NDArray[np.bool_]] | None = None,
    peaks: int = 3,
    floor: float = -1.0,
) -> SearchResult:
    """Search templates ``idx`` over discs of ``radius`` (M,) px around ``centres`` (M, 2).

    Parameters
    ----------
    gray : the frame's (normalised) grey levels, (H, W) float32, as the templates were sampled.
    templates : the templates; their offsets must be a square grid of spacing ``step``.
    idx : shape (M,), which templates.
    centres : shape (M, 2), where to search around, px.
    radius : shape (M,), how far, px.
    step : the templates' sample spacing, px (the search grid's).
    blocked : ``blocked(places (P, 2), j)`` -> (P,) bool: places where point ``idx[j]`` cannot
        be (under the tool, for a tissue point), or None.
    peaks : places returned per point.
    floor : places that correlate no better than this are not returned.
    """
    offsets = templates.offsets
    side = round(float(np.sqrt(offsets.shape[0])))
    if side * side != offsets.shape[0]:
        raise ValueError("search_templates needs square templates")
    h = side // 2
    m = idx.size
    out_xy = np.full((m, peaks, 2), np.nan)
    score = np.full((m, peaks), -1.0)
    height, width = gray.shape
    for j in range(m):
        r = max(int(np.ceil(radius[j] / step)), 1)
        g = np.arange(-(r + h), r + h + 1, dtype=np.float64) * step
        gx, gy = np.meshgrid(centres[j, 0] + g, centres[j, 1] + g)
        window = cv2.remap(
            gray, (gx - 0.5).astype(np.float32), (gy - 0.5).astype(np.float32),
            interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE,
        )  # fmt: skip
        tmpl = templates.values[idx[j]].reshape(side, side).astype(np.float32)
        mask = (templates.weights[idx[j]] > 0).reshape(side, side).astype(np.float32)
        if mask.sum() < 0.5 * mask.size:
            continue
        s = cv2.matchTemplate(window, tmpl, cv2.TM_CCOEFF_NORMED, mask=mask)
        s = np.nan_to_num(s, nan=-1.0, posinf=-1.0, neginf=-1.0)  # (2r+1, 2r+1)
        u = np.arange(-r, r + 1, dtype=np.float64)
        ux, uy = np.meshgrid(u, u)
        places = np.stack([centres[j, 0] + step * ux, centres[j, 1] + step * uy], -1).reshape(-1, 2)
        ok = (ux**2 + uy**2).ravel() <= (radius[j] / step) ** 2 + 1e-9
        ok &= (places[:, 0] >= 0) & (places[:, 0] < width)
        ok &= (places[:, 1] >= 0) & (places[:, 1] < height)
        if blocked is not None:
            ok &= ~blocked(places, j)
        flat = np.where(ok, s.ravel(), -1.0)
        for k in range(peaks):
            best = int(np.argmax(flat))
            if flat[best] <= max(floor, -1.0):
                break
            out_xy[j, k] = places[best]
            score[j, k] = flat[best]
            near = (np.abs(ux.ravel() - ux.ravel()[best]) < 2.5) & (
                np.abs(uy.ravel() - uy.ravel()[best]) < 2.5
            )
            flat = np.where(near, -1.0, flat)
    return SearchResult(xy=out_xy, score=score)
