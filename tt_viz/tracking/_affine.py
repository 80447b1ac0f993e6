"""Affine template matching of many small patches at once (Lucas–Kanade with an affine warp).

Each point's template is a square patch of the query frame around its query position. In a later
frame the patch is found by Gauss–Newton on an affine warp plus a gain and bias per patch
(forward-additive Lucas–Kanade), so tissue that has rotated, scaled or sheared since the query
frame, and uneven lighting (vignetting, flicker), do not bias the position. Pixels under the tool
mask, in the query frame or the current one, are left out of the fit, so a point right next to the
tool is still matched on the tissue around it.

All points are solved together: patches are sampled with one ``cv2.remap`` call per image and
iteration, and the 8x8 normal equations are solved as one batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from tt_viz.tracking.base import Array

__all__ = [
    "AffineMatch",
    "Templates",
    "frame_stack",
    "make_templates",
    "match_affine",
    "patch_scores",
]


def _sample(img: NDArray[np.float32], xy: NDArray[np.float32]) -> NDArray[np.float32]:
    """Bilinear samples of ``img`` at points ``xy`` (M, K, 2) in pixel-corner coordinates."""
    m = xy - np.float32(0.5)
    return cv2.remap(
        img, m[..., 0], m[..., 1], interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )


def _float_mask(mask: NDArray | None) -> NDArray[np.float32] | None:
    """A mask as float32 (1 = left out) for sampling; one that is already float32 is used as
    it is (the tracker converts each frame's mask once)."""
    if mask is None or mask.dtype == np.float32:
        return mask
    return mask.astype(np.float32)


def _inside(xy: Array, size: tuple[int, int]) -> NDArray[np.bool_]:
    w, h = size
    return (
        (xy[..., 0] >= 0.5)
        & (xy[..., 0] <= w - 0.5)
        & (xy[..., 1] >= 0.5)
        & (xy[..., 1] <= h - 0.5)
    )


@dataclass(frozen=True)
class Templates:
    """Patches of the query frame, one per point.

    Attributes
    ----------
    offsets : shape (K, 2), pixel offsets of the patch samples from the point.
    values : shape (N, K), grey levels of the query frame at ``query + offsets``.
    weights : shape (N, K), Gaussian window times validity (0 under the query frame's tool mask or
        outside the image).
    window_sum : total weight of the full (unmasked) window.
    """

    offsets: Array
    values: NDArray[np.float32]
    weights: Array
    window_sum: float


def make_templates(
    gray: NDArray[np.uint8],
    xy: Array,
    half: int,
    mask: NDArray[np.bool_] | None = None,
    step: int = 1,
) -> Templates:
    """Cut the templates around points ``xy`` (N, 2): samples every ``step`` pixels over a square
    of half side ``half`` (pixels), Gaussian-weighted, zero weight under ``mask``."""
    g = np.arange(-half, half + 1, step, dtype=np.float64)
    ox, oy = np.meshgrid(g, g)
    offsets = np.stack([ox.ravel(), oy.ravel()], axis=-1)  # (K, 2)
    pts = xy[:, None, :] + offsets[None]
    img = gray if gray.dtype == np.float32 else gray.astype(np.float32)
    values = _sample(img, pts.astype(np.float32))
    sigma = max(half, 1) * 0.75
    window = np.exp(-0.5 * (offsets**2).sum(axis=1) / sigma**2)
    w = window[None, :] * _inside(pts, _size(gray))
    if mask is not None:
        w = w * (_sample(_float_mask(mask), pts.astype(np.float32)) < 0.5)
    return Templates(offsets=offsets, values=values, weights=w, window_sum=float(window.sum()))


def _size(img: NDArray) -> tuple[int, int]:
    return int(img.shape[1]), int(img.shape[0])


@dataclass(frozen=True)
class AffineMatch:
    """Result of :func:`match_affine` for M points.

    Attributes
    ----------
    xy : shape (M, 2), matched positions.
    linear : shape (M, 2, 2), the affine warp's linear part (query patch -> current frame).
    ncc : shape (M,), weighted normalised cross-correlation of the matched patch.
    support : shape (M,), fraction of the full window's weight used (the rest was under the tool
        in the query frame or the current one, or outside the image).
    converged : shape (M,), the last position update was below the tolerance.
    texture : shape (M,), smaller eigenvalue of the patch's mean structure tensor, (grey
        levels / pixel)^2: low where the patch is flat or an edge (the position is not pinned).
    isotropy : shape (M,), smaller over larger eigenvalue (0 = an edge, 1 = a corner-like patch).
    """

    xy: Array
    linear: Array
    ncc: Array
    support: Array
    converged: NDArray[np.bool_]
    texture: Array
    isotropy: Array


def match_affine(
    stack: NDArray[np.float32],
    templates: Templates,
    idx: NDArray[np.intp],
    xy0: Array,
    linear0: Array,
    mask: NDArray[np.bool_] | None = None,
    *,
    iterations: int = 10,
    tol: float = 0.02,
) -> AffineMatch:
    """Find templates ``idx`` in ``gray`` from positions ``xy0`` (M, 2) and warps ``linear0``.

    Parameters
    ----------
    stack : the current frame from :func:`frame_stack`: grey level and its x and y derivatives,
        (H, W, 3) float32.
    templates : from :func:`make_templates`.
    idx : shape (M,), which templates.
    xy0 : shape (M, 2), initial positions.
    linear0 : shape (M, 2, 2), initial linear parts of the warp.
    mask : the current frame's tool mask; its pixels are left out.
    iterations : most Gauss–Newton steps.
    tol : convergence tolerance on the position update, pixels.
    """
    u = templates.offsets.astype(np.float32)  # (K, 2)
    half = float(np.abs(u).max()) or 1.0
    un = u / np.float32(half)
    size = _size(stack)
    mask_f = _float_mask(mask)
    xy0 = np.asarray(xy0, dtype=np.float64)
    linear0 = np.asarray(linear0, dtype=np.float64)
    m = idx.shape[0]
    xy = xy0.copy()
    lin = linear0.copy()
    gain = np.ones(m)
    bias = np.zeros(m)
    converged = np.zeros(m, bool)
    tv_all = templates.values[idx]  # (M, K) float32
    w0_all = templates.weights[idx].astype(np.float32)

    def weights(pts: NDArray[np.float32], w0: NDArray[np.float32]) -> NDArray[np.float32]:
        w = w0 * _inside(pts, size)
        if mask_f is not None:
            w = w * (_sample(mask_f, pts) < 0.5)
        return w

    ux, uy = u[:, 0].astype(np.float64), u[:, 1].astype(np.float64)

    def points(rows: NDArray[np.intp]) -> NDArray[np.float32]:
        a = lin[rows]
        out = np.empty((rows.size, ux.size, 2), dtype=np.float32)
        out[..., 0] = xy[rows, 0:1] + a[:, 0, 0:1] * ux + a[:, 0, 1:2] * uy
        out[..., 1] = xy[rows, 1:2] + a[:, 1, 0:1] * ux + a[:, 1, 1:2] * uy
        return out

    # The weights (mask, image border) are fixed at the start: the patch moves by a fraction of a
    # pixel while it converges.
    w_all = weights(points(np.arange(m)), w0_all)
    jac = np.empty((m, u.shape[0], 8), dtype=np.float32)
    jac[..., 7] = 1.0
    act = np.arange(m)
    for it in range(iterations):
        if act.size == 0:
            break
        tv, w = tv_all[act], w_all[act]
        samples = _sample(stack, points(act))  # (A, K, 3)
        iv = samples[..., 0]
        if it == 0:
            sw = np.maximum(w.sum(axis=1), 1e-9)
            mi = (w * iv).sum(axis=1) / sw
            mt = (w * tv).sum(axis=1) / sw
            si = np.sqrt(np.maximum((w * (iv - mi[:, None]) ** 2).sum(axis=1) / sw, 1e-6))
            st = np.sqrt(np.maximum((w * (tv - mt[:, None]) ** 2).sum(axis=1) / sw, 1e-6))
            gain = np.clip(st / si, 0.5, 2.0).astype(np.float64)
            bias = (mt - gain * mi).astype(np.float64)
        g = gain[act].astype(np.float32)[:, None]
        ix = samples[..., 1] * g
        iy = samples[..., 2] * g
        r = g * iv + bias[act].astype(np.float32)[:, None] - tv  # (A, K)
        j = jac[: act.size]
        j[..., 0] = ix
        j[..., 1] = iy
        j[..., 2] = ix * un[:, 0]
        j[..., 3] = ix * un[:, 1]
        j[..., 4] = iy * un[:, 0]
        j[..., 5] = iy * un[:, 1]
        j[..., 6] = iv
        jwt = np.transpose(j * w[..., None], (0, 2, 1))  # (A, 8, K)
        hess = (jwt @ j).astype(np.float64)
        rhs = -(jwt @ r[..., None])[..., 0].astype(np.float64)
        hess += np.eye(8) * (1e-6 * np.trace(hess, axis1=1, axis2=2)[:, None, None] + 1e-9)
        step = np.linalg.solve(hess, rhs[..., None])[..., 0]  # (A, 8)
        xy[act] += step[:, :2]
        lin[act] += step[:, 2:6].reshape(-1, 2, 2) / half
        gain[act] = np.clip(gain[act] + step[:, 6], 0.25, 4.0)
        bias[act] += step[:, 7]
        done = np.linalg.norm(step[:, :2], axis=1) < tol
        bad = ~np.isfinite(step).all(axis=1)
        converged[act[done & ~bad]] = True
        xy[act[bad]] = xy0[act[bad]]
        lin[act[bad]] = linear0[act[bad]]
        act = act[~done & ~bad]

    scores = patch_scores(stack, templates, idx, xy, lin, mask)
    return AffineMatch(xy=xy, linear=lin, converged=converged, **scores)


def patch_scores(
    stack: NDArray[np.float32],
    templates: Templates,
    idx: NDArray[np.intp],
    xy: Array,
    linear: Array,
    mask: NDArray[np.bool_] | None = None,
) -> dict[str, Array]:
    """How well templates ``idx`` fit the current frame at ``xy`` (M, 2) under warps ``linear``
    (M, 2, 2), without moving them: ``ncc``, ``support``, ``texture`` and ``isotropy`` as in
    :class:`AffineMatch` (each shape (M,)). Pixels under ``mask`` are left out."""
    u = templates.offsets.astype(np.float64)
    xy = np.asarray(xy, dtype=np.float64)
    linear = np.asarray(linear, dtype=np.float64)
    pts = (xy[:, None, :] + np.einsum("mij,kj->mki", linear, u)).astype(np.float32)
    w = templates.weights[idx] * _inside(pts, _size(stack))
    if mask is not None:
        w = w * (_sample(_float_mask(mask), pts) < 0.5)
    samples = _sample(stack, pts).astype(np.float64)
    iv, fx, fy = samples[..., 0], samples[..., 1], samples[..., 2]
    tv = templates.values[idx].astype(np.float64)
    sw = np.maximum(w.sum(axis=1), 1e-9)
    di = iv - (w * iv).sum(axis=1, keepdims=True) / sw[:, None]
    dt = tv - (w * tv).sum(axis=1, keepdims=True) / sw[:, None]
    num = (w * di * dt).sum(axis=1)
    den = np.sqrt((w * di**2).sum(axis=1) * (w * dt**2).sum(axis=1)) + 1e-9
    # Structure tensor of the matched patch: how well it pins the position in each direction.
    sxx = (w * fx * fx).sum(axis=1) / sw
    syy = (w * fy * fy).sum(axis=1) / sw
    sxy = (w * fx * fy).sum(axis=1) / sw
    half_tr = 0.5 * (sxx + syy)
    root = np.sqrt(np.maximum(0.25 * (sxx - syy) ** 2 + sxy**2, 0.0))
    return {
        "ncc": num / den,
        "support": w.sum(axis=1) / templates.window_sum,
        "texture": half_tr - root,
        "isotropy": (half_tr - root) / np.maximum(half_tr + root, 1e-12),
    }


def frame_stack(gray: NDArray) -> NDArray[np.float32]:
    """Grey level and its Sobel x and y derivatives (grey levels per pixel), (H, W, 3) float32:
    one remap samples all three."""
    g = gray if gray.dtype == np.float32 else gray.astype(np.float32)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    return cv2.merge([g, gx, gy])
