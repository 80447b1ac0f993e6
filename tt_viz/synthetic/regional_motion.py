"""The regional family's motion: each region's own smooth similarity on top of the global motion
(the field ``F_k``), and the camera zoom about the image centre (see
:mod:`tt_viz.synthetic.regional`)."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tt_viz.geometry.se2 import rotation_matrix
from tt_viz.synthetic.curves import smooth_curve, smootherstep, unit_curve
from tt_viz.synthetic.regional_scene import RegionalConfig
from tt_viz.synthetic.scene import scene_scale

__all__ = [
    "LocalMotion",
    "make_local_motion",
    "make_zoom",
    "spectral_norm",
    "zoom_transforms",
]


Array = NDArray[np.float64]

_MAX_LOCAL_GRADIENT = 0.6  # largest |d (F_k - id) / d u| (spectral norm): keeps F_k one-to-one


@dataclass(frozen=True)
class LocalMotion:
    """The region-local field ``F_k(u) = u + sum_r h_r(u) [lin_r(k) (u - c_r) + shift_r(k)]``."""

    centres: Array  # (R, 2) rest centres c_r, tissue coords
    r_in: float  # core radius: h_r = 1 within it
    r_out: float  # support radius: h_r = 0 beyond it
    shift: Array  # (T, R, 2) t_r(k), px of tissue
    rotation: Array  # (T, R) phi_r(k), radians
    bulge: Array  # (T, R) b_r(k)

    @functools.cached_property
    def linear(self) -> Array:
        """``S_r(k) - I``, shape (T, R, 2, 2)."""
        S = (1.0 + self.bulge)[..., None, None] * rotation_matrix(self.rotation)
        return S - np.eye(2)

    def similarities(self) -> Array:
        """The core motions ``L_r(k)`` as (T, R, 3, 3) transforms, tissue -> tissue."""
        S = self.linear + np.eye(2)
        L = np.zeros((*S.shape[:-2], 3, 3))
        L[..., :2, :2] = S
        L[..., :2, 2] = self.centres + self.shift - np.einsum("...ij,...j->...i", S, self.centres)
        L[..., 2, 2] = 1.0
        return L

    def terms(self, u: Array, shift: Array, linear: Array) -> tuple[Array, Array]:
        """Displacement ``F(u) - u`` (..., N, 2) and its Jacobian (..., N, 2, 2).

        ``u`` (..., N, 2); ``shift`` (..., R, 2) and ``linear`` (..., R, 2, 2) with the same
        leading axes (one frame: none).
        """
        diff = u[..., :, None, :] - self.centres  # (..., N, R, 2)
        dist = np.linalg.norm(diff, axis=-1)
        width = self.r_out - self.r_in
        p, dp = smootherstep((dist - self.r_in) / width)
        h = 1.0 - p
        m = np.einsum("...rij,...nrj->...nri", linear, diff) + shift[..., None, :, :]
        disp = np.einsum("...nr,...nri->...ni", h, m)
        unit = diff / np.maximum(dist, 1e-12)[..., None]
        dh = (-dp / width)[..., None] * unit
        jac = np.einsum("...nri,...nrj->...nij", m, dh) + np.einsum(
            "...nr,...rij->...nij", h, linear
        )
        return disp, jac

    def forward(self, u: Array, k: int | None = None) -> Array:
        """``F_k(u)`` for points (N, 2) in frame k, or for points (T, N, 2) in every frame."""
        if k is None:
            return u + self.terms(u, self.shift, self.linear)[0]
        return u + self.terms(u, self.shift[k], self.linear[k])[0]

    def near(self, v: Array, k: int) -> NDArray[np.bool_]:
        """Which points ``v`` (N, 2) may have ``F_k^-1(v) != v`` (all others are left alone)."""
        reach = np.linalg.norm(self.shift[k], axis=-1) + spectral_norm(self.linear[k]) * self.r_out
        dist = np.linalg.norm(v[:, None, :] - self.centres, axis=-1)
        return (dist < self.r_out + reach + 1.0).any(axis=-1)

    def inverse(self, v: Array, k: int) -> Array:
        """``F_k^-1(v)`` for points (N, 2) by Newton iterations (to about 1e-11 px)."""
        shift, linear = self.shift[k], self.linear[k]
        u = np.array(v, dtype=np.float64, copy=True)
        for _ in range(40):
            d, J = self.terms(u, shift, linear)
            r = u + d - v
            if np.max(np.abs(r), initial=0.0) < 1e-11:
                return u
            a, b = 1.0 + J[..., 0, 0], J[..., 0, 1]
            c, e = J[..., 1, 0], 1.0 + J[..., 1, 1]
            det = a * e - b * c
            u -= (
                np.stack([e * r[..., 0] - b * r[..., 1], a * r[..., 1] - c * r[..., 0]], -1)
                / (det[..., None])
            )
        r = u + self.terms(u, shift, linear)[0] - v
        if np.max(np.abs(r), initial=0.0) > 1e-8:
            raise RuntimeError(
                f"local motion inversion did not converge (residual {np.abs(r).max()})"
            )
        return u


def spectral_norm(J: Array) -> Array:
    """Largest singular value of 2x2 matrices (..., 2, 2)."""
    fro2 = (J**2).sum(axis=(-2, -1))
    det = J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]
    return np.sqrt(0.5 * (fro2 + np.sqrt(np.maximum(fro2**2 - 4.0 * det**2, 0.0))))


def make_local_motion(
    cfg: RegionalConfig, centres: Array, r_in: float, r_out: float, rng: np.random.Generator
) -> LocalMotion:
    """Per-region smooth similarities, redrawn until ``F_k - id`` keeps a gradient below 0.6."""
    f = scene_scale(cfg)
    T, R = cfg.n_frames, cfg.n_regions
    t = np.linspace(0.0, 1.0, T)
    lo, hi = cfg.local_shift_px
    step = 6.0 * f
    box_lo, box_hi = centres.min(axis=0) - r_out, centres.max(axis=0) + r_out
    gx = np.arange(box_lo[0], box_hi[0] + step, step)
    gy = np.arange(box_lo[1], box_hi[1] + step, step)
    grid = np.stack(np.meshgrid(gx, gy), -1).reshape(-1, 2)
    for _ in range(100):
        peak = rng.uniform(lo, hi, R) * f
        direction = rng.uniform(0.0, 2.0 * np.pi, R)
        e = np.stack([np.cos(direction), np.sin(direction)], -1)
        e_perp = np.stack([-e[:, 1], e[:, 0]], -1)
        u1 = np.stack([unit_curve(rng, t) for _ in range(R)], -1)  # (T, R)
        u2 = np.stack([unit_curve(rng, t) for _ in range(R)], -1)
        shift = peak[:, None] * (u1[..., None] * e + 0.4 * u2[..., None] * e_perp)
        if cfg.local_jitter_px > 0:  # frame-to-frame local deformation on top
            shift = shift + cfg.local_jitter_px * f * rng.normal(size=shift.shape)
        rotation = np.deg2rad(cfg.local_rotation_deg) * np.stack(
            [smooth_curve(rng, t) for _ in range(R)], -1
        )
        bulge = cfg.local_bulge * np.stack([smooth_curve(rng, t) for _ in range(R)], -1)
        local = LocalMotion(centres, r_in, r_out, shift, rotation, bulge)
        worst = max(
            spectral_norm(local.terms(grid, local.shift[k], local.linear[k])[1]).max()
            for k in range(0, T, max(T // 25, 1))
        )
        if worst <= _MAX_LOCAL_GRADIENT:
            return local
    raise RuntimeError(
        "make_regional_session: no local motion keeps the tissue unfolded; "
        "reduce RegionalConfig.local_shift_px / local_rotation_deg / local_bulge"
    )


def make_zoom(cfg: RegionalConfig, rng: np.random.Generator) -> Array:
    """Zoom factor per frame (T,): 1 at frame 0, a smooth ramp to ``1 + a`` with
    ``|a|`` in ``[0.3, 1] * cfg.zoom``."""
    t = np.linspace(0.0, 1.0, cfg.n_frames)
    a = cfg.zoom * rng.choice([-1.0, 1.0]) * rng.uniform(0.3, 1.0)
    t0, t1 = rng.uniform(0.0, 0.35), rng.uniform(0.65, 1.0)
    return 1.0 + a * smootherstep((t - t0) / (t1 - t0))[0]


def zoom_transforms(cfg: RegionalConfig, zoom: Array) -> Array:
    """``Z(k)``: scale by ``zoom[k]`` about the image centre, (T, 3, 3)."""
    o = np.array([cfg.width / 2.0, cfg.height / 2.0])
    Z = np.zeros((zoom.size, 3, 3))
    Z[:, 0, 0] = Z[:, 1, 1] = zoom
    Z[:, :2, 2] = (1.0 - zoom)[:, None] * o
    Z[:, 2, 2] = 1.0
    return Z
