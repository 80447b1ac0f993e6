"""A second family of synthetic scenes, built to break the assumptions of tt-viz's own model.

:mod:`tt_viz.synthetic` makes scenes the way the model sees the world: the tissue moves by one
similarity (plus a few pixels of smooth waves), the tool is defined in the tissue's global frame,
and every demonstration runs the task at the same pace. Here, with the same image size, texture,
tool, masks, annotation and exact ground truth, four things differ:

- **Local deformation.** Each expert region moves by its own smooth similarity (a translation of
  5-20 px, a rotation of a few degrees and a bulge of a few per cent, varying in time) on top of
  the global motion, so the region means move relative to each other and the PCA frame of the
  region means does not move rigidly with any one region.
- **The tool is defined relative to the region it works on** (``working_region``): the task is a
  path in that region's local frame (its centre and its local rotation and scale), not in the
  global tissue frame.
- **Paces.** Each demonstration runs the task at its own pace (drawn in ``1 +- pace_spread``, 10 %
  by default) plus a small smooth time warp: at one normalised time different demonstrations are
  at different points of the task; a fast one finishes early and holds, a slow one is cut off.
- **A zoom.** The camera zooms about the image centre by up to ``zoom`` (15 %) over the session,
  differently in each demonstration; the tool's image scales with it.

Coordinates
-----------
*Tissue* (canonical) coordinates are the texture's pixel coordinates, as in
:mod:`tt_viz.synthetic`. Frame ``k`` maps a tissue point ``u`` to the image by::

    p = G(k) q,   q = W_k^-1(v),   v = F_k(u) = u + sum_r h_r(u) [(S_r(k) - I)(u - c_r) + t_r(k)]

- ``F_k`` is the region-local motion: ``c_r`` the region's rest centre, ``t_r(k)`` its shift,
  ``S_r(k) = (1 + b_r(k)) R(phi_r(k))`` its bulge and rotation, ``h_r`` a weight that is 1 on the
  region's *core* (a disc around ``c_r`` holding all its landmarks) and falls smoothly to 0 before
  the next region's core. On a core, ``F_k`` is exactly the similarity
  ``L_r(k): u -> c_r + t_r + S_r (u - c_r)``.
- ``W_k`` is the plane-wave field of :mod:`tt_viz.synthetic` in its backward form
  (``SceneConfig.deform_px``; 0 by default here, so the cores move exactly by similarities).
- ``G(k) = Z(k) M(k)``: ``M`` the global tissue similarity (as in the own family) and ``Z`` the
  camera zoom about the image centre.

The working region's frame is ``A_w(k) = G(k) L_w(k)`` (``region_transform[:, w]``); the tool tip
is ``A_w(k) (c_w + x(phase_k))`` with ``x`` the task path relative to ``c_w`` (rest tissue units,
``tool_xy_region``), and its angle is ``angle(phase_k) + rotation of A_w(k)`` (DESIGN.md's angle:
the vector from the shaft landmarks' centroid to the tip, ``atan2(dy, dx)``).

Rendering samples the texture at ``B_k(p) = F_k^-1(W_k(G(k)^-1 p))``: the similarity and wave part
exactly per pixel, the inverse of ``F_k`` by Newton iterations on a coarse grid, interpolated
by cubic splines (within a few thousandths of a pixel of the exact map).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import CubicSpline

from tt_viz.geometry.se2 import apply_transform, invert, rotation_matrix, wrap_angle
from tt_viz.synthetic import (
    SceneConfig,
    SyntheticSession,
    Variation,
    _add_glints,
    _balanced_subset,
    _Deformation,
    _ground_truth,
    _inside,
    _make_deformation,
    _make_glints,
    _make_motion,
    _make_texture,
    _noise,
    _render_map,
    _rng,
    _scene_scale,
    _smooth_curve,
    _texture_centre,
    _texture_shape,
    _tool_sprite,
    _undeform,
    _vignette,
    write_session,
)

Array = NDArray[np.float64]

__all__ = [
    "REGIONAL_VARIATION",
    "RegionalConfig",
    "RegionalSession",
    "make_regional_demonstrations",
    "make_regional_session",
    "write_regional_session",
]

# Random streams of their own (distinct from the own family's 1..8).
_TASK, _LOCAL, _MOTION, _ZOOM, _DEFORM, _TEXTURE, _FLICKER, _GLINTS, _SESSION, _PACES = range(
    101, 111
)
_GRID_STEP = 6  # px between the nodes where F_k^-1 is solved exactly when rendering
_MAX_LOCAL_GRADIENT = 0.6  # largest |d (F_k - id) / d u| (spectral norm): keeps F_k one-to-one
_SPAN = 420.0  # px at 640x512 between the outer region centres (the own family: 330)


@dataclass(frozen=True)
class RegionalConfig(SceneConfig):
    """:class:`~tt_viz.synthetic.SceneConfig` plus the knobs that break the model's assumptions.

    Attributes
    ----------
    (all of :class:`~tt_viz.synthetic.SceneConfig`; ``deform_px`` defaults to 0 here: the plane
    waves are added on top of the region-local motion only when asked for)
    working_region : index of the expert region the tool works on (its task frame).
    local_shift_px : range ``(lo, hi)`` of each region's largest local translation, pixels of
        tissue at 640x512 (each region draws its own in the range).
    local_rotation_deg : largest local rotation of a region, degrees.
    local_bulge : largest local scale change of a region (0.05 = +-5 %).
    pace_spread : task paces are drawn in ``1 +- pace_spread``.
    zoom : largest camera zoom change over a session (0.15 = +-15 %).
    """

    deform_px: float = 0.0
    working_region: int = 1
    local_shift_px: tuple[float, float] = (5.0, 20.0)
    local_rotation_deg: float = 5.0
    local_bulge: float = 0.05
    pace_spread: float = 0.10
    zoom: float = 0.15

    def __post_init__(self) -> None:
        super().__post_init__()
        lo, hi = self.local_shift_px
        checks = [
            (0 <= self.working_region < self.n_regions, "0 <= working_region < n_regions"),
            (0.0 <= lo <= hi <= 30.0, "0 <= local_shift_px[0] <= local_shift_px[1] <= 30"),
            (0.0 <= self.local_rotation_deg <= 15.0, "0 <= local_rotation_deg <= 15"),
            (0.0 <= self.local_bulge <= 0.15, "0 <= local_bulge <= 0.15"),
            (0.0 <= self.pace_spread <= 0.3, "0 <= pace_spread <= 0.3"),
            (0.0 <= self.zoom <= 0.3, "0 <= zoom <= 0.3"),
        ]
        for ok, what in checks:
            if not ok:
                raise ValueError(f"RegionalConfig: expected {what}; got {self!r}")


#: Global tissue motion of the regional family: the own family's, with a narrower tissue scale
#: range (the camera zoom adds its own scale change on top).
REGIONAL_VARIATION = Variation(scale_range=(0.95, 1.05))


# ---------------------------------------------------------------------- local motion
def _smootherstep(x: Array) -> tuple[Array, Array]:
    """``P(x) = 6x^5 - 15x^4 + 10x^3`` on x clipped to [0, 1], and its derivative."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (x * (6.0 * x - 15.0) + 10.0), 30.0 * x * x * (x - 1.0) ** 2


@dataclass(frozen=True)
class _LocalMotion:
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
        p, dp = _smootherstep((dist - self.r_in) / width)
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
        reach = np.linalg.norm(self.shift[k], axis=-1) + _spectral_norm(self.linear[k]) * self.r_out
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


def _spectral_norm(J: Array) -> Array:
    """Largest singular value of 2x2 matrices (..., 2, 2)."""
    fro2 = (J**2).sum(axis=(-2, -1))
    det = J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]
    return np.sqrt(0.5 * (fro2 + np.sqrt(np.maximum(fro2**2 - 4.0 * det**2, 0.0))))


def _unit_curve(rng: np.random.Generator, t: Array) -> Array:
    """A smooth random curve of t with largest absolute value exactly 1."""
    c = _smooth_curve(rng, t)
    return c / max(np.abs(c).max(), 1e-12)


def _make_local_motion(
    cfg: RegionalConfig, centres: Array, r_in: float, r_out: float, rng: np.random.Generator
) -> _LocalMotion:
    """Per-region smooth similarities, redrawn until ``F_k - id`` keeps a gradient below 0.6."""
    f = _scene_scale(cfg)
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
        u1 = np.stack([_unit_curve(rng, t) for _ in range(R)], -1)  # (T, R)
        u2 = np.stack([_unit_curve(rng, t) for _ in range(R)], -1)
        shift = peak[:, None] * (u1[..., None] * e + 0.4 * u2[..., None] * e_perp)
        rotation = np.deg2rad(cfg.local_rotation_deg) * np.stack(
            [_smooth_curve(rng, t) for _ in range(R)], -1
        )
        bulge = cfg.local_bulge * np.stack([_smooth_curve(rng, t) for _ in range(R)], -1)
        local = _LocalMotion(centres, r_in, r_out, shift, rotation, bulge)
        worst = max(
            _spectral_norm(local.terms(grid, local.shift[k], local.linear[k])[1]).max()
            for k in range(0, T, max(T // 25, 1))
        )
        if worst <= _MAX_LOCAL_GRADIENT:
            return local
    raise RuntimeError(
        "make_regional_session: no local motion keeps the tissue unfolded; "
        "reduce RegionalConfig.local_shift_px / local_rotation_deg / local_bulge"
    )


# ---------------------------------------------------------------------- the task
@dataclass(frozen=True)
class _RegionalTask:
    region_centres: Array  # (R, 2) rest centres, tissue coords
    blob_radius: float  # landmarks lie within this of their centre
    tip_local: Array  # (T, 2) tip relative to the working centre, rest tissue units
    angle_local: Array  # (T,) tool angle relative to the working region's frame
    phase: Array  # (T,) task progress in [0, 1]
    pace: float


def _make_task(
    cfg: RegionalConfig, var: Variation, rng: np.random.Generator, pace: float | None
) -> _RegionalTask:
    """Regions along a line; a stroke in the working region's frame, run at ``pace``."""
    f = _scene_scale(cfg)
    c = _texture_centre(cfg)
    n = cfg.n_regions
    span = _SPAN * f
    xs = np.linspace(-span / 2.0, span / 2.0, n)
    ys = np.where(np.arange(n) % 2 == 0, -28.0, 28.0) * f
    jitter = var.task_jitter_px
    centres = c + np.stack([xs, ys], axis=-1) + rng.uniform(-jitter, jitter, (n, 2))
    blob_radius = min(24.0 * f, 0.2 * span / (n - 1))

    drawn = 1.0 + cfg.pace_spread * rng.uniform(-1.0, 1.0)
    pace = drawn if pace is None else float(pace)
    knots_t = np.array([0.0, 0.15, 0.4, 0.6, 0.85, 1.0])
    knots_xy = np.array(
        [[-100.0, 45.0], [-75.0, 8.0], [-25.0, -6.0], [20.0, 6.0], [70.0, -4.0], [95.0, 28.0]]
    ) * f + rng.uniform(-jitter, jitter, (knots_t.size, 2))
    path = CubicSpline(knots_t, knots_xy, bc_type="clamped", axis=0)

    t = np.linspace(0.0, 1.0, cfg.n_frames)
    tw = var.time_warp
    w1, w2 = rng.uniform(-0.7 * tw, 0.7 * tw), rng.uniform(-0.3 * tw, 0.3 * tw)
    tau = t + w1 * np.sin(np.pi * t) + w2 * np.sin(2.0 * np.pi * t)
    phase = np.minimum(pace * tau, 1.0)
    tip = path(phase)
    # The shaft pivots about a port below the working region (in its frame).
    port = np.array([40.0, 700.0]) * f
    d = tip - port
    aj = np.deg2rad(var.angle_jitter_deg)
    wobble = 0.5 * aj * np.sin(2.0 * np.pi * phase + rng.uniform(0.0, 2.0 * np.pi))
    angle = wrap_angle(np.arctan2(d[:, 1], d[:, 0]) + rng.uniform(-aj, aj) + wobble)
    return _RegionalTask(centres, blob_radius, tip, angle, phase, pace)


# ---------------------------------------------------------------------- camera
def _make_zoom(cfg: RegionalConfig, rng: np.random.Generator) -> Array:
    """Zoom factor per frame (T,): 1 at frame 0, a smooth ramp to ``1 + a`` with
    ``|a|`` in ``[0.3, 1] * cfg.zoom``."""
    t = np.linspace(0.0, 1.0, cfg.n_frames)
    a = cfg.zoom * rng.choice([-1.0, 1.0]) * rng.uniform(0.3, 1.0)
    t0, t1 = rng.uniform(0.0, 0.35), rng.uniform(0.65, 1.0)
    return 1.0 + a * _smootherstep((t - t0) / (t1 - t0))[0]


def _zoom_transforms(cfg: RegionalConfig, zoom: Array) -> Array:
    """``Z(k)``: scale by ``zoom[k]`` about the image centre, (T, 3, 3)."""
    o = np.array([cfg.width / 2.0, cfg.height / 2.0])
    Z = np.zeros((zoom.size, 3, 3))
    Z[:, 0, 0] = Z[:, 1, 1] = zoom
    Z[:, :2, 2] = (1.0 - zoom)[:, None] * o
    Z[:, 2, 2] = 1.0
    return Z


def _rotation(T: Array) -> Array:
    return np.arctan2(T[..., 1, 0], T[..., 0, 0])


def _tool_points(cfg: SceneConfig, tip: Array, angle: Array, scale: Array) -> Array:
    """Tip and shaft landmarks (T, 1 + S, 2); the shaft distances scale with the zoom."""
    d = np.stack([np.cos(angle), np.sin(angle)], -1)
    dist = np.array([0.0, *cfg.shaft_landmarks_px])
    return tip[:, None, :] - (scale[:, None] * dist)[..., None] * d[:, None, :]


def _tool_layers(
    cfg: SceneConfig, tip: Array, angle: float, scale: float, *, colour: bool = True
) -> tuple[NDArray[np.uint8], NDArray[np.uint8] | None]:
    """The tool's coverage alpha (H, W) and colour (H, W, 3) drawn at ``scale`` (the zoom)."""
    zoom = cfg.zoom if isinstance(cfg, RegionalConfig) else 0.0
    length = float(np.ceil((np.hypot(cfg.width, cfg.height) + 40.0) / (1.0 - zoom)))
    rgb, alpha, (a0, b0) = _tool_sprite(float(cfg.tool_width), length)
    R = scale * rotation_matrix(angle)
    M = np.hstack([R, (R @ np.array([0.5 + a0, 0.5 + b0]) + tip - 0.5)[:, None]])
    a = cv2.warpAffine(alpha, M, cfg.size, flags=cv2.INTER_LINEAR, borderValue=0)
    c = cv2.warpAffine(rgb, M, cfg.size, flags=cv2.INTER_LINEAR, borderValue=0) if colour else None
    return a, c


def _motion_ok(
    cfg: RegionalConfig, G: Array, A_w: Array, A: Array, task: _RegionalTask, zoom: Array
) -> bool:
    """Tool and region landmarks (with a margin) inside the image; the image inside the texture."""
    f = _scene_scale(cfg)
    margin = 20.0 * f
    w = cfg.working_region
    tip = apply_transform(A_w, (task.region_centres[w] + task.tip_local)[:, None])[:, 0]
    tool = _tool_points(cfg, tip, wrap_angle(task.angle_local + _rotation(A_w)), zoom)
    if not _inside(tool, cfg, margin).all():
        return False
    ring = np.linspace(0.0, 2.0 * np.pi, 16, endpoint=False)
    r = task.blob_radius + cfg.deform_px + 2.0
    envelope = task.region_centres[:, None, :] + r * np.stack([np.cos(ring), np.sin(ring)], -1)
    if not _inside(apply_transform(A, envelope), cfg, margin).all():
        return False
    corners = np.array([[0.0, 0.0], [cfg.width, 0.0], [0.0, cfg.height], [cfg.width, cfg.height]])
    tex = apply_transform(invert(G), corners[None])
    ht, wt = _texture_shape(cfg)
    pad = (cfg.local_shift_px[1] * 1.5 + 4.0) * f + cfg.deform_px
    return bool(
        (tex[..., 0] >= pad).all()
        and (tex[..., 0] <= wt - pad).all()
        and (tex[..., 1] >= pad).all()
        and (tex[..., 1] <= ht - pad).all()
    )


@functools.lru_cache(maxsize=4)
def _grid(
    size: tuple[int, int], step: int
) -> tuple[Array, tuple[int, int], NDArray[np.float32], NDArray[np.float32]]:
    """Coarse nodes (ny * nx, 2) every ``step`` px from beyond one image corner to beyond the
    other, ``(ny, nx)``, and the cubic-spline interpolation matrices ``Wy`` (H, ny) and ``Wx``
    (nx, W) that carry values at the nodes to every pixel centre (``Wy @ values @ Wx``)."""
    w, h = size
    nx, ny = -(-(w - 1) // step) + 3, -(-(h - 1) // step) + 3
    gx = 0.5 + step * (np.arange(nx) - 1.0)
    gy = 0.5 + step * (np.arange(ny) - 1.0)
    nodes = np.stack(np.meshgrid(gx, gy), -1).reshape(-1, 2)
    Wx = CubicSpline(gx, np.eye(nx), axis=0)(np.arange(w) + 0.5).T.astype(np.float32)
    Wy = CubicSpline(gy, np.eye(ny), axis=0)(np.arange(h) + 0.5).astype(np.float32)
    for a in (nodes, Wx, Wy):
        a.setflags(write=False)
    return nodes, (ny, nx), np.ascontiguousarray(Wy), np.ascontiguousarray(Wx)


# ---------------------------------------------------------------------- the session
@dataclass(frozen=True, eq=False)
class RegionalSession(SyntheticSession):
    """One demonstration of the regional family: a :class:`~tt_viz.synthetic.SyntheticSession`
    (same attributes, frames, masks, :func:`~tt_viz.synthetic.write_session`) with its own map.

    Attributes that mean something else here
    ----------------------------------------
    tissue_transform : shape (T, 3, 3), the *global* tissue -> image similarity ``G(k)`` (camera
        zoom included); the landmarks do not follow it exactly (local motion).
    tool_xy_tissue, tool_angle_tissue : the tool in global tissue coordinates (``G(k)^-1``):
        not the task here.
    stroke_time : the task phase (same as ``phase``).

    Attributes of this family
    -------------------------
    phase : shape (T,), the task progress in [0, 1] each frame (non-decreasing; 1 = done).
    pace : the demonstration's pace (``phase = min(1, pace * warped t)``).
    zoom : shape (T,), camera zoom about the image centre relative to frame 0 (``zoom[0] = 1``).
    working_region : index of the region the tool works on.
    region_transform : shape (T, R, 3, 3), each region's frame ``A_r(k) = G(k) L_r(k)``, tissue ->
        image; exact for every point of the region's core (all its landmarks).
    tool_xy_region : shape (T, 2), tool tip in the working region's frame relative to its rest
        centre, tissue px (the task: ``tip = A_w(k) (c_w + tool_xy_region[k])``).
    tool_angle_region : shape (T,), tool angle relative to the working region's frame, radians.
    local_shift : shape (T, R, 2), each region's local translation ``t_r(k)``, tissue px.
    local_rotation : shape (T, R), each region's local rotation ``phi_r(k)``, radians.
    local_scale : shape (T, R), each region's local scale ``1 + b_r(k)``.
    """

    phase: Array
    pace: float
    zoom: Array
    working_region: int
    region_transform: Array
    tool_xy_region: Array
    tool_angle_region: Array
    local_shift: Array
    local_rotation: Array
    local_scale: Array
    _local: _LocalMotion = field(repr=False)

    def image_to_tissue(self, k: int, xy: ArrayLike) -> Array:
        """The rendering map ``B_k``: image points (..., 2) -> tissue points (..., 2) in frame k."""
        k = self._frame(k)
        xy = np.asarray(xy, dtype=np.float64)
        q = apply_transform(invert(self.tissue_transform[k]), xy.reshape(-1, 2))
        v = q + self._deformation.displacement(q, self._deformation.amp[k])
        return self._local.inverse(v, k).reshape(xy.shape)

    def tissue_to_image(self, k: int, uv: ArrayLike) -> Array:
        """Exact inverse of :meth:`image_to_tissue`: tissue points (..., 2) -> image points."""
        k = self._frame(k)
        uv = np.asarray(uv, dtype=np.float64)
        v = self._local.forward(uv.reshape(-1, 2), k)
        q = _undeform(self._deformation, v, self._deformation.amp[k])
        return apply_transform(self.tissue_transform[k], q).reshape(uv.shape)

    def render_map(self, k: int) -> NDArray[np.float32]:
        """``cv2.remap`` map (H, W, 2) of frame k: texture pixel index (x, y) per image pixel.

        ``image_to_tissue(k, pixel centres) - 0.5`` within a few thousandths of a pixel: the
        global part per pixel, the inverse of the local field on a coarse grid, cubic splines
        between.
        """
        k = self._frame(k)
        G, amp = self.tissue_transform[k], self._deformation.amp[k]
        out = _render_map(G, self._deformation, amp, self.size)  # W_k(G^-1 p) - 0.5
        nodes, shape, Wy, Wx = _grid(self.size, _GRID_STEP)
        q = apply_transform(invert(G), nodes)
        v = q + self._deformation.displacement(q, amp)
        e = np.zeros_like(v)
        near = self._local.near(v, k)
        e[near] = self._local.inverse(v[near], k) - v[near]
        e = e.astype(np.float32).reshape(*shape, 2)
        for i in range(2):
            out[..., i] += Wy @ e[..., i] @ Wx
        return out

    def tool_mask(self, k: int) -> NDArray[np.bool_]:
        """Tool pixels of frame k, (H, W) bool (cheaper than :meth:`render`)."""
        k = self._frame(k)
        alpha, _ = _tool_layers(
            self.config, self.tool_xy[k], self.tool_angle[k], float(self.zoom[k]), colour=False
        )
        return alpha >= 128

    def render(self, k: int) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
        """Frame k: RGB image (H, W, 3) uint8 and tool mask (H, W) bool (True = tool)."""
        k = self._frame(k)
        cfg = self.config
        tissue = self.render_tissue(k)
        if self._glints is not None:
            _add_glints(tissue, self._glints, self.tissue_transform[k], k, self.n_frames)
        alpha, tool = _tool_layers(cfg, self.tool_xy[k], self.tool_angle[k], float(self.zoom[k]))
        a = alpha.astype(np.float32)
        a *= np.float32(1.0 / 255.0)
        image = cv2.blendLinear(tissue, tool, 1.0 - a, a)
        shaded = cv2.multiply(
            image,
            _vignette(cfg.width, cfg.height, cfg.vignette),
            scale=float(self._gain[k]),
            dtype=cv2.CV_32F,
        )
        if cfg.noise_sigma > 0.0:
            out = cv2.add(shaded, _noise(self.seed, k, cfg), dtype=cv2.CV_8U)
        else:
            out = cv2.convertScaleAbs(shaded)
        return out, alpha >= 128

    def iter_masks(self) -> Iterator[NDArray[np.bool_]]:
        """Tool masks of every frame in order (no image rendering)."""
        for k in range(self.n_frames):
            yield self.tool_mask(k)


def _pick_landmarks(
    cfg: RegionalConfig,
    task: _RegionalTask,
    texture: NDArray[np.uint8],
    to_image0: Callable[[Array], Array],
    tool_mask0: NDArray[np.bool_],
    rng: np.random.Generator,
) -> Array:
    """Tissue landmarks (R * P, 2): textured spots in each region's blob, away from the tool in
    frame 0, spread out, with their mean on the region's rest centre (as the own family)."""
    grey = cv2.cvtColor(texture, cv2.COLOR_RGB2GRAY).astype(np.float32)
    score = cv2.cornerMinEigenVal(grey, blockSize=7, ksize=3)
    near_tool = cv2.dilate(tool_mask0.astype(np.uint8), np.ones((13, 13), np.uint8)) > 0
    r = task.blob_radius
    n = cfg.points_per_region
    chosen = []
    for centre in task.region_centres:
        rad = r * np.sqrt(rng.uniform(0.0, 1.0, 400))
        ang = rng.uniform(0.0, 2.0 * np.pi, 400)
        cand = centre + rad[:, None] * np.stack([np.cos(ang), np.sin(ang)], -1)
        ix = np.clip(cand.astype(int), 0, [score.shape[1] - 1, score.shape[0] - 1])
        s = score[ix[:, 1], ix[:, 0]]
        px = np.clip(np.floor(to_image0(cand)).astype(int), 0, [cfg.width - 1, cfg.height - 1])
        free = ~near_tool[px[:, 1], px[:, 0]]
        picked = None
        for top, gap in ((0.4, 0.35 * r), (0.7, 0.25 * r), (1.0, 0.1 * r), (1.0, 0.0)):
            pool = np.flatnonzero(free | (gap == 0.0))
            pool = pool[np.argsort(-s[pool], kind="stable")][: max(int(top * pool.size), n)]
            picked = _balanced_subset(cand[pool], centre, n, gap)
            if picked is not None:
                break
        assert picked is not None  # gap 0 always succeeds
        chosen.extend(picked)
    return np.array(chosen)


def make_regional_session(
    seed: int,
    *,
    name: str | None = None,
    config: RegionalConfig = RegionalConfig(),
    variation: Variation = REGIONAL_VARIATION,
    pace: float | None = None,
) -> RegionalSession:
    """Make one demonstration of the regional family, deterministic from ``seed``.

    Parameters
    ----------
    seed : non-negative integer; every random draw follows from it.
    name : session name (default ``regional_<seed>``).
    config : scene settings shared by a set of sessions (image, counts, realism, local motion,
        pace spread, zoom).
    variation : ranges of the global tissue motion and of the task jitter and time warp.
    pace : the task's pace; None draws it in ``1 +- config.pace_spread`` (the other draws do not
        depend on it).

    Raises
    ------
    ValueError
        For a negative seed or a pace outside (0.5, 2).
    RuntimeError
        If no local or global motion keeping the landmarks inside the image (and the tissue
        unfolded) is found.
    """
    if not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"Expected a non-negative integer seed, got {seed!r}")
    if pace is not None and not 0.5 < pace < 2.0:
        raise ValueError(f"Expected a pace in (0.5, 2), got {pace!r}")
    if not isinstance(config, RegionalConfig):
        raise TypeError(f"Expected a RegionalConfig, got {type(config).__name__}")
    seed = int(seed)
    cfg = config
    T, R, w = cfg.n_frames, cfg.n_regions, cfg.working_region
    f = _scene_scale(cfg)
    task = _make_task(cfg, variation, _rng(seed, _TASK), pace)

    centres = task.region_centres
    gaps = np.linalg.norm(centres[:, None] - centres[None], axis=-1) + np.diag(np.full(R, np.inf))
    r_in = task.blob_radius + 4.0 * f
    r_out = float(gaps.min()) - r_in - 1.0 * f
    local = _make_local_motion(cfg, centres, r_in, r_out, _rng(seed, _LOCAL))
    L = local.similarities()  # (T, R, 3, 3)

    motion_rng, zoom_rng = _rng(seed, _MOTION), _rng(seed, _ZOOM)
    for _ in range(200):
        zoom = _make_zoom(cfg, zoom_rng)
        G = _zoom_transforms(cfg, zoom) @ _make_motion(cfg, variation, motion_rng)
        A = G[:, None] @ L
        if _motion_ok(cfg, G, A[:, w], A, task, zoom):
            break
    else:
        raise RuntimeError(
            "make_regional_session: no tissue motion keeps the landmarks inside the image; "
            "reduce the variation or the zoom, or raise RegionalConfig.texture_scale"
        )
    deformation: _Deformation = _make_deformation(cfg, _rng(seed, _DEFORM))
    texture = _make_texture(cfg, _rng(seed, _TEXTURE))
    texture.setflags(write=False)
    texture_rng = _rng(seed, _TEXTURE, 1)

    A_w = A[:, w]
    tool_xy = apply_transform(A_w, (centres[w] + task.tip_local)[:, None])[:, 0]
    tool_angle = wrap_angle(task.angle_local + _rotation(A_w))
    tool_pts = _tool_points(cfg, tool_xy, tool_angle, zoom)

    def to_image(uv: Array, k: int) -> Array:
        v = local.forward(uv, k)
        return apply_transform(G[k], _undeform(deformation, v, deformation.amp[k]))

    mask0 = _tool_layers(cfg, tool_xy[0], tool_angle[0], 1.0, colour=False)[0] >= 128
    tissue_uv = _pick_landmarks(
        cfg, task, texture, functools.partial(to_image, k=0), mask0, texture_rng
    )
    v = local.forward(np.broadcast_to(tissue_uv, (T, *tissue_uv.shape)))
    q = _undeform(deformation, v, deformation.amp[:, None, :])
    tissue_xy = apply_transform(G, q)  # (T, M, 2)

    annotation, tracks = _ground_truth(
        cfg,
        tissue_xy,
        tool_pts,
        lambda k: (
            mask0
            if k == 0
            else _tool_layers(cfg, tool_xy[k], tool_angle[k], float(zoom[k]), colour=False)[0]
            >= 128
        ),
        f"regional synthetic session {seed}",
    )

    gain = 1.0 + cfg.flicker * _rng(seed, _FLICKER).uniform(-1.0, 1.0, T)
    glints = _make_glints(cfg, _rng(seed, _GLINTS), centres)
    rot_g = _rotation(G)

    def frozen(a: ArrayLike) -> Array:
        a = np.ascontiguousarray(a, dtype=np.float64)
        a.setflags(write=False)
        return a

    return RegionalSession(
        name=name if name is not None else f"regional_{seed}",
        config=cfg,
        seed=seed,
        annotation=annotation,
        tracks=tracks,
        tool_xy=frozen(tool_xy),
        tool_angle=frozen(tool_angle),
        tissue_transform=frozen(G),
        tool_xy_tissue=frozen(apply_transform(invert(G), tool_xy[:, None])[:, 0]),
        tool_angle_tissue=frozen(wrap_angle(tool_angle - rot_g)),
        tissue_xy_tissue=frozen(tissue_uv),
        region_centres_tissue=frozen(centres),
        stroke_time=frozen(task.phase),
        _texture=texture,
        _deformation=deformation,
        _gain=frozen(gain),
        _glints=glints,
        phase=frozen(task.phase),
        pace=float(task.pace),
        zoom=frozen(zoom),
        working_region=w,
        region_transform=frozen(A),
        tool_xy_region=frozen(task.tip_local),
        tool_angle_region=frozen(task.angle_local),
        local_shift=frozen(local.shift),
        local_rotation=frozen(local.rotation),
        local_scale=frozen(1.0 + local.bulge),
        _local=local,
    )


def make_regional_demonstrations(
    n_sessions: int = 5,
    *,
    n_frames: int | None = None,
    seed: int = 0,
    config: RegionalConfig | None = None,
    variation: Variation | None = None,
) -> list[RegionalSession]:
    """Several demonstrations of one task, named ``regional_00``, ``regional_01``, ...

    Their paces are stratified over ``1 +- config.pace_spread`` (one in each of ``n_sessions``
    equal slices, in a seeded order), so that a set always spans the range.

    Parameters
    ----------
    n_sessions : how many.
    n_frames : frames per session; overrides ``config.n_frames`` when given.
    seed : the set's seed; session i's seed is drawn from ``(seed, i)``.
    config : scene settings (default ``RegionalConfig()``).
    variation : global motion and task jitter (default ``REGIONAL_VARIATION``).
    """
    if n_sessions < 1:
        raise ValueError(f"Expected n_sessions >= 1, got {n_sessions}")
    cfg = config if config is not None else RegionalConfig()
    if n_frames is not None and n_frames != cfg.n_frames:
        cfg = replace(cfg, n_frames=n_frames)
    var = variation if variation is not None else REGIONAL_VARIATION
    rng = _rng(seed, _PACES)
    slot = rng.permutation(n_sessions) + rng.uniform(0.0, 1.0, n_sessions)
    paces = 1.0 + cfg.pace_spread * (2.0 * slot / n_sessions - 1.0)
    sessions = []
    for i in range(n_sessions):
        s = int(np.random.SeedSequence([seed, _SESSION, i]).generate_state(1)[0])
        sessions.append(
            make_regional_session(
                s, name=f"regional_{i:02d}", config=cfg, variation=var, pace=float(paces[i])
            )
        )
    return sessions


def write_regional_session(session: RegionalSession, folder: str | Path, **kwargs: object) -> Path:
    """:func:`~tt_viz.synthetic.write_session` (same layout and arguments), with this family's
    ground truth added to ``ground_truth.npz``: ``phase`` (T,), ``pace`` (), ``zoom`` (T,),
    ``working_region`` (), ``region_transform`` (T, R, 3, 3), ``tool_xy_region`` (T, 2),
    ``tool_angle_region_deg`` (T,), ``local_shift`` (T, R, 2), ``local_rotation_deg`` (T, R) and
    ``local_scale`` (T, R)."""
    folder = write_session(session, folder, **kwargs)  # type: ignore[arg-type]
    path = folder / "ground_truth.npz"
    with np.load(path) as gt:
        arrays = dict(gt)
    arrays.update(
        phase=session.phase,
        pace=np.float64(session.pace),
        zoom=session.zoom,
        working_region=np.int64(session.working_region),
        region_transform=session.region_transform,
        tool_xy_region=session.tool_xy_region,
        tool_angle_region_deg=np.rad2deg(session.tool_angle_region),
        local_shift=session.local_shift,
        local_rotation_deg=np.rad2deg(session.local_rotation),
        local_scale=session.local_scale,
    )
    np.savez_compressed(path, **arrays)
    return folder
