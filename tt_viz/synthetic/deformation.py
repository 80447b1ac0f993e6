"""The own family's smooth tissue deformation: a sum of a few plane waves in tissue coordinates.

The rendering map of frame k runs image pixel -> tissue point::

    u = B_k(p) = q + d_k(q),   q = G(k)^-1 p,

where ``d_k`` is a sum of a few plane waves (a few pixels, small gradient, so ``B_k`` is
invertible; :func:`undeform` inverts it by Newton iterations to about 1e-12 px).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tt_viz.geometry.se2 import invert
from tt_viz.synthetic.scene import SceneConfig, scene_scale

__all__ = [
    "Deformation",
    "make_deformation",
    "render_map",
    "undeform",
]


Array = NDArray[np.float64]

_N_MODES = 5  # plane waves in the deformation field
_MIN_WAVELENGTH = 250.0  # px at 640x512


@dataclass(frozen=True)
class Deformation:
    """``d_k(q) = sum_m amp[k, m] * e[m] * sin(omega[m] . q + phase[m])`` in tissue coordinates."""

    omega: Array  # (M, 2) wave vectors, rad / px
    e: Array  # (M, 2) unit displacement directions
    phase: Array  # (M,)
    amp: Array  # (T, M) amplitudes per frame, px

    def displacement(self, q: Array, amp: Array) -> Array:
        """``d(q)`` for points ``q`` (..., 2) with amplitudes ``amp`` (..., M) broadcast to them."""
        s = np.sin(q @ self.omega.T + self.phase)
        return (amp * s) @ self.e

    def jacobian(self, q: Array, amp: Array) -> Array:
        """``d d / d q``, shape (..., 2, 2)."""
        c = amp * np.cos(q @ self.omega.T + self.phase)
        return np.einsum("...m,mi,mj->...ij", c, self.e, self.omega)


def make_deformation(cfg: SceneConfig, rng: np.random.Generator) -> Deformation:
    """Five plane waves of random wavelength (250-600 px at 640 x 512), direction and phase whose
    amplitudes oscillate over the clip; their peaks sum to ``cfg.deform_px``."""
    f = scene_scale(cfg)
    m = _N_MODES
    wavelength = rng.uniform(_MIN_WAVELENGTH, 600.0, m) * f
    wdir = rng.uniform(0.0, 2.0 * np.pi, m)
    omega = (2.0 * np.pi / wavelength)[:, None] * np.stack([np.cos(wdir), np.sin(wdir)], -1)
    edir = rng.uniform(0.0, 2.0 * np.pi, m)
    e = np.stack([np.cos(edir), np.sin(edir)], -1)
    phase = rng.uniform(0.0, 2.0 * np.pi, m)
    weights = rng.uniform(0.5, 1.0, m)
    peak = cfg.deform_px * weights / weights.sum()
    t = np.linspace(0.0, 1.0, cfg.n_frames)
    freq = rng.uniform(0.4, 1.5, m)
    tphase = rng.uniform(0.0, 2.0 * np.pi, m)
    amp = peak * np.sin(2.0 * np.pi * np.outer(t, freq) + tphase)
    return Deformation(omega=omega, e=e, phase=phase, amp=amp)


def undeform(deformation: Deformation, u: Array, amp: Array) -> Array:
    """Solve ``q + d(q) = u`` for q by Newton iterations (the map is a small perturbation)."""
    q = u - deformation.displacement(u, amp)
    for _ in range(30):
        r = q + deformation.displacement(q, amp) - u
        if np.max(np.abs(r), initial=0.0) < 1e-11:
            break
        J = deformation.jacobian(q, amp)
        a, b = 1.0 + J[..., 0, 0], J[..., 0, 1]
        c, d = J[..., 1, 0], 1.0 + J[..., 1, 1]
        det = a * d - b * c
        q = (
            q
            - np.stack([d * r[..., 0] - b * r[..., 1], a * r[..., 1] - c * r[..., 0]], -1)
            / (det[..., None])
        )
    r = q + deformation.displacement(q, amp) - u
    if np.max(np.abs(r), initial=0.0) > 1e-9:
        raise RuntimeError(f"deformation inversion did not converge (residual {np.abs(r).max()})")
    return q


def render_map(
    G: Array, deformation: Deformation, amp: Array, size: tuple[int, int]
) -> NDArray[np.float32]:
    """Dense ``B_k(pixel centre) - 0.5``, shape (H, W, 2).

    The similarity part is an outer sum (float64, rounded once to float32). Each plane wave of the
    deformation is separable in x and y (``sin(a x + b y + c) = sin(a x + c) cos(b y) + ...``), so
    the deformation is one small product of (H, 2M) and (2M, 2W) factors, done by ``einsum`` rather
    than BLAS: a threaded BLAS call this small can stall for tens of ms on a busy machine.
    """
    w, h = size
    Ginv = invert(G)
    A, c = Ginv[:2, :2], Ginv[:2, 2]
    x = np.arange(w) + 0.5
    y = np.arange(h) + 0.5
    out = np.empty((h, w, 2), np.float32)
    for i in range(2):
        np.add.outer(A[i, 1] * y + (c[i] - 0.5), A[i, 0] * x, out=out[..., i])
    if not np.any(amp):
        return out
    ax = deformation.omega @ A  # (M, 2): the wave's phase is ax[m] . p + gamma[m]
    gamma = deformation.omega @ c + deformation.phase
    m = ax.shape[0]
    U = np.empty((h, 2 * m), np.float32)
    U[:, 0::2] = np.cos(np.outer(y, ax[:, 1]))
    U[:, 1::2] = np.sin(np.outer(y, ax[:, 1]))
    phase_x = np.outer(ax[:, 0], x) + gamma[:, None]  # (M, W)
    weight = amp[:, None] * deformation.e  # (M, 2)
    V = np.empty((2 * m, w, 2), np.float32)
    V[0::2] = np.sin(phase_x)[..., None] * weight[:, None, :]
    V[1::2] = np.cos(phase_x)[..., None] * weight[:, None, :]
    out += np.einsum("hk,kn->hn", U, V.reshape(2 * m, -1), optimize=False).reshape(h, w, 2)
    return out
