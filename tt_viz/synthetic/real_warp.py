"""The known motion of a real-texture sequence: a similarity and a smooth Gaussian-RBF
deformation, as backward maps image -> base per frame with their Newton inverse."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tt_viz.synthetic.curves import frame_curves, random_stream
from tt_viz.synthetic.real_config import DEFORM, MOTION, WarpConfig

Array = NDArray[np.float64]

__all__ = ["TissueWarp"]

_MAX_DEFORM_GRADIENT = 0.3  # largest |d d / d q| (spectral norm) allowed: keeps B_k one-to-one


@dataclass(frozen=True, eq=False)
class TissueWarp:
    """The known motion of a sequence: backward maps image -> base per frame, and their inverse.

    Attributes
    ----------
    similarity : shape (T, 3, 3), ``G_k``: base point -> image point (homogeneous), before the
        deformation.
    centres : shape (J, 2), the deformation's control points, base pixels.
    sigma : width of each Gaussian basis function, base pixels.
    weights : shape (T, J, 2), each control point's displacement in frame k, base pixels.
    size : image ``(width, height)``.
    """

    similarity: Array
    centres: Array
    sigma: float
    weights: Array
    size: tuple[int, int]

    @property
    def n_frames(self) -> int:
        return int(self.similarity.shape[0])

    def _params(self, k: int | None) -> tuple[Array, Array]:
        Ginv = np.linalg.inv(self.similarity)
        if k is None:
            return Ginv, self.weights
        if not 0 <= k < self.n_frames:
            raise IndexError(f"frame {k} out of range for {self.n_frames} frames")
        return Ginv[k], self.weights[k]

    def backward(self, k: int | None, p: ArrayLike) -> Array:
        """``B_k(p)``: image points -> base points.

        Parameters
        ----------
        k : frame index, or None for every frame at once.
        p : shape (N, 2) image points (or (T, N, 2) when ``k`` is None), px.

        Returns
        -------
        ndarray, same shape as ``p``: base points, px.
        """
        Ginv, w = self._params(k)
        return backward_map(Ginv, w, self.centres, self.sigma, np.asarray(p, np.float64))[0]

    def jacobian(self, k: int | None, p: ArrayLike) -> Array:
        """``d B_k / d p`` at image points ``p`` (shapes as :meth:`backward`), shape (..., 2, 2)."""
        Ginv, w = self._params(k)
        return backward_map(Ginv, w, self.centres, self.sigma, np.asarray(p, np.float64))[1]

    def forward(self, k: int | None, u: ArrayLike, *, tol: float = 1e-10) -> Array:
        """``B_k^-1(u)``: base points -> image points, by Newton iterations.

        Parameters
        ----------
        k : frame index, or None for every frame (then ``u`` (N, 2) gives (T, N, 2)).
        u : shape (N, 2) base points, px.
        tol : largest residual ``|B_k(p) - u|`` accepted, px.

        Raises
        ------
        RuntimeError
            If the iterations do not reach ``tol`` (they converge quadratically from the
            similarity's inverse in a few steps when the map is one-to-one).
        """
        Ginv, w = self._params(k)
        u = np.asarray(u, np.float64)
        if k is None:
            u = np.broadcast_to(u, (self.n_frames, *u.shape))
        G = np.linalg.inv(Ginv)
        p = affine_points(G, u)
        for _ in range(50):
            b, J = backward_map(Ginv, w, self.centres, self.sigma, p)
            r = b - u
            if np.max(np.abs(r), initial=0.0) < tol:
                return p
            a, bb, c, d = J[..., 0, 0], J[..., 0, 1], J[..., 1, 0], J[..., 1, 1]
            det = a * d - bb * c
            step = np.stack([d * r[..., 0] - bb * r[..., 1], a * r[..., 1] - c * r[..., 0]], -1)
            p = p - step / det[..., None]
        raise RuntimeError(f"TissueWarp.forward: no convergence (residual {np.abs(r).max():.3g})")

    def remap_grid(self, k: int) -> NDArray[np.float32]:
        """The ``cv2.remap`` map of frame k, shape (H, W, 2) float32: base pixel index (x, y).

        Equal to ``backward(k, pixel centres) - 0.5`` (indices count from pixel centres) up to
        float32 rounding.
        """
        return np.stack(self.remap_xy(k), axis=-1)

    def remap_xy(self, k: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """:meth:`remap_grid` as two (H, W) float32 maps, x and y (cheaper to build).

        The deformation is separable in image x and y: ``G_k`` is a similarity, so each round
        Gaussian of the base is a round Gaussian in the image; the sum over control points is one
        small (H, J) x (J, W) product per coordinate.
        """
        Ginv, w = self._params(k)
        width, height = self.size
        A, c = Ginv[:2, :2], Ginv[:2, 2]
        x = np.arange(width) + 0.5
        y = np.arange(height) + 0.5
        maps = []
        deform = np.any(w)
        if deform:
            G = np.linalg.inv(Ginv)
            g = affine_points(G, self.centres)  # (J, 2) control points in the image
            s = self.sigma * np.sqrt(abs(np.linalg.det(G[:2, :2])))  # their width in the image
            ey = np.exp(-0.5 * ((y[:, None] - g[None, :, 1]) / s) ** 2).astype(np.float32)
            ex = np.exp(-0.5 * ((x[None, :] - g[:, None, 0]) / s) ** 2)  # (J, W)
        for i in range(2):
            m = np.add.outer(
                (A[i, 1] * y + (c[i] - 0.5)).astype(np.float32), (A[i, 0] * x).astype(np.float32)
            )
            if deform:
                # einsum, not BLAS: a threaded BLAS call this small can stall on a busy machine.
                m += np.einsum("hj,jw->hw", ey, (ex * w[:, None, i]).astype(np.float32))
            maps.append(m)
        return maps[0], maps[1]


def affine_points(T: Array, xy: Array) -> Array:
    """Points (..., N, 2) through transforms (..., 3, 3) that broadcast against them."""
    return np.einsum("...ij,...nj->...ni", T[..., :2, :2], xy) + T[..., None, :2, 2]


def backward_map(
    Ginv: Array, w: Array, centres: Array, sigma: float, p: Array
) -> tuple[Array, Array]:
    """``B(p)`` (..., N, 2) and its Jacobian (..., N, 2, 2); Ginv (..., 3, 3), w (..., J, 2)."""
    q = affine_points(Ginv, p)
    diff = q[..., :, None, :] - centres  # (..., N, J, 2)
    phi = np.exp(-0.5 * np.sum(diff * diff, axis=-1) / sigma**2)  # (..., N, J)
    u = q + np.einsum("...nj,...jc->...nc", phi, w)
    Jd = np.einsum("...nj,...jc,...nji->...nci", phi, w, diff) * (-1.0 / sigma**2)
    Jd[..., 0, 0] += 1.0
    Jd[..., 1, 1] += 1.0
    J = Jd @ Ginv[..., None, :2, :2]
    return u, J


def make_warp(cfg: WarpConfig, size: tuple[int, int], seed: int) -> TissueWarp:
    width, height = size
    T = cfg.n_frames
    rng = random_stream(seed, MOTION)
    f = frame_curves(rng, T, 4, cfg.pace)
    centre = np.array([width / 2.0, height / 2.0])
    t = cfg.translation_px * f[:, :2] + np.asarray(cfg.offset_px, np.float64)
    theta = np.deg2rad(cfg.rotation_deg) * f[:, 2]
    s = cfg.base_zoom * (1.0 + cfg.zoom_pct / 100.0 * f[:, 3])
    c, sn = s * np.cos(theta), s * np.sin(theta)
    G = np.zeros((T, 3, 3))
    G[:, 0, 0], G[:, 0, 1], G[:, 1, 0], G[:, 1, 1] = c, -sn, sn, c
    G[:, :2, 2] = centre + t - np.einsum("tij,j->ti", G[:, :2, :2], centre)
    G[:, 2, 2] = 1.0

    gx, gy = cfg.deform_grid
    drng = random_stream(seed, DEFORM)
    sx, sy = width / gx, height / gy
    cx, cy = np.meshgrid((np.arange(gx) + 0.5) * sx, (np.arange(gy) + 0.5) * sy)
    centres = np.stack([cx.ravel(), cy.ravel()], -1)
    centres += drng.uniform(-0.15, 0.15, centres.shape) * [sx, sy]
    sigma = 0.5 * min(sx, sy)
    J = len(centres)
    w = frame_curves(drng, T, 2 * J, cfg.pace).reshape(T, J, 2)
    warp = TissueWarp(G, centres, float(sigma), np.zeros_like(w), size)
    if cfg.deform_px > 0.0:
        # Scale to the requested peak displacement, measured on a grid over the base frame,
        # then cap the gradient so that the map stays one-to-one.
        gxs, gys = np.meshgrid(np.linspace(0, width, 33), np.linspace(0, height, 27))
        grid = np.stack([gxs.ravel(), gys.ravel()], -1)
        diff = grid[:, None, :] - centres
        phi = np.exp(-0.5 * np.sum(diff * diff, -1) / sigma**2)  # (P, J)
        d = np.einsum("pj,tjc->tpc", phi, w)
        w = w * (cfg.deform_px / max(np.linalg.norm(d, axis=-1).max(), 1e-12))
        Jd = np.einsum("pj,tjc,pji->tpci", phi, w, diff) / sigma**2
        grad = np.linalg.norm(Jd, ord=2, axis=(-2, -1)).max()
        if grad > _MAX_DEFORM_GRADIENT:
            w = w * (_MAX_DEFORM_GRADIENT / grad)
        warp = replace(warp, weights=w)
    return warp
