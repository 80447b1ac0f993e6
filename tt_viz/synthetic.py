"""Synthetic surgical scenes with exact ground truth.

A scene is a canonical tissue texture (bigger than the image) that moves and deforms over time,
with a rigid instrument drawn over it. Everything a stage of the pipeline estimates is known
exactly: where every landmark is in every frame, whether the tool hides it, the tool pose in image
pixels and in tissue coordinates.

Coordinates
-----------
- *Tissue* (canonical) coordinates are the texture's pixel coordinates: x right, y down, origin at
  the top-left pixel's corner, like image coordinates (DESIGN.md).
- Frame ``k`` maps tissue to image by a similarity ``G(k)`` (``tissue_transform``) combined with a
  small smooth deformation. The rendering map runs backwards, image pixel -> tissue point::

      u = B_k(p) = q + d_k(q),   q = G(k)^-1 p,

  where ``d_k`` is a sum of a few plane waves (a few pixels, small gradient, so ``B_k`` is
  invertible). Landmark image positions are ``B_k^-1`` of their tissue positions, found by Newton
  iterations to about 1e-12 px.
- The tool pose is set in tissue coordinates (a cutting stroke across the regions) and mapped to
  the image by ``G(k)`` alone: tip ``G(k) u_tip``, angle ``tissue angle + rotation of G(k)``. The
  tool is rigid: tissue scale does not scale it. Its angle follows DESIGN.md: the angle of the
  vector from the shaft landmarks' centroid to the tip, ``atan2(dy, dx)`` in pixels.

Several demonstrations of one task (``make_demonstrations``) share the task in tissue coordinates
(up to a few pixels and a small time warp) and differ in tissue motion, so the tool path in image
coordinates differs by tens of pixels between them.
"""

from __future__ import annotations

import functools
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import CubicSpline
from scipy.special import ndtri

from tt_viz.geometry.se2 import (
    apply_transform,
    invert,
    rotation_matrix,
    transform_from_pose,
    wrap_angle,
)
from tt_viz.io.landmarks import Annotation, Landmark, write_landmarks
from tt_viz.io.tracks import Tracks, write_tracks

Array = NDArray[np.float64]

__all__ = [
    "SceneConfig",
    "SyntheticSession",
    "Variation",
    "make_demonstrations",
    "make_session",
    "write_session",
]

# Independent random streams, so that changing one knob (say the noise) leaves the rest alone.
_TASK, _MOTION, _DEFORM, _TEXTURE, _FLICKER, _GLINTS, _NOISE, _SESSION = range(1, 9)

# Tool geometry for a 44 px wide shaft (scaled with SceneConfig.tool_width), distances from the
# tip along the shaft axis (negative = towards the shaft).
_JAW_END = 3.0  # the rounded jaw tips reach this far past the tip landmark
_JAW_BASE = -38.0
_CLEVIS_BASE = -52.0
_RINGS = ((-72.0, -66.0), (-114.0, -108.0), (-132.0, -126.0))
_N_MODES = 5  # plane waves in the deformation field
_MIN_WAVELENGTH = 250.0  # px at 640x512


@dataclass(frozen=True)
class SceneConfig:
    """What every session of a set shares: image size, clip length, landmark counts, realism.

    Attributes
    ----------
    width, height : image size in pixels (EndoNeRF: 640 x 512).
    n_frames : frames per session (EndoNeRF ``cutting_tissues_twice``: 156).
    n_regions : expert regions of tissue landmarks (``region_0`` ...).
    points_per_region : tissue landmarks per region.
    noise_sigma : standard deviation of the sensor noise, grey levels (0 = none).
    flicker : brightness gain varies per frame uniformly in ``1 +- flicker``.
    specular : strength of view-dependent highlights that slide over the tissue (0 = none, 1 =
        saturated glints).
    vignette : brightness fall-off towards the corners (0 = none; 0.15 = 15 % darker corners).
    deform_px : largest local tissue deformation, pixels (sum of the wave amplitudes).
    texture_scale : canonical texture size relative to the image (borders never show).
    tool_width : shaft diameter in pixels.
    shaft_landmarks_px : distances from the tip of the ``tool_shaft_<i>`` landmarks on the axis.
    """

    width: int = 640
    height: int = 512
    n_frames: int = 156
    n_regions: int = 4
    points_per_region: int = 8
    noise_sigma: float = 2.0
    flicker: float = 0.05
    specular: float = 0.0
    vignette: float = 0.15
    deform_px: float = 4.0
    texture_scale: float = 2.0
    tool_width: float = 44.0
    shaft_landmarks_px: tuple[float, ...] = (60.0, 120.0)

    def __post_init__(self) -> None:
        g = self.tool_width / 44.0
        shaft = self.shaft_landmarks_px
        checks = [
            (self.width >= 320 and self.height >= 256, "width >= 320 and height >= 256"),
            (self.n_frames >= 2, "n_frames >= 2"),
            (2 <= self.n_regions <= 8, "2 <= n_regions <= 8"),
            (2 <= self.points_per_region <= 24, "2 <= points_per_region <= 24"),
            (self.noise_sigma >= 0.0, "noise_sigma >= 0"),
            (0.0 <= self.flicker < 0.5, "0 <= flicker < 0.5"),
            (0.0 <= self.specular <= 1.0, "0 <= specular <= 1"),
            (0.0 <= self.vignette < 1.0, "0 <= vignette < 1"),
            (0.0 <= self.deform_px <= 15.0, "0 <= deform_px <= 15 (keeps the map invertible)"),
            (self.texture_scale >= 1.5, "texture_scale >= 1.5"),
            (16.0 <= self.tool_width <= 96.0, "16 <= tool_width <= 96"),
            (
                len(shaft) >= 1
                and len(set(shaft)) == len(shaft)
                and all(d >= -_CLEVIS_BASE * g for d in shaft),
                f"shaft_landmarks_px: distinct distances >= {-_CLEVIS_BASE * g:g} (on the shaft)",
            ),
        ]
        for ok, what in checks:
            if not ok:
                raise ValueError(f"SceneConfig: expected {what}; got {self!r}")

    @property
    def size(self) -> tuple[int, int]:
        """Image size ``(width, height)``."""
        return self.width, self.height


@dataclass(frozen=True)
class Variation:
    """How much one demonstration differs from another (ranges of the seeded random draws).

    Attributes
    ----------
    translation_px : largest offset of the tissue centre from its nominal image position.
    drift_px : largest translation change over the clip.
    breathing_px : amplitude of a periodic (breathing-like) translation.
    rotation_deg : largest initial rotation of the tissue.
    rotation_drift_deg : largest rotation change over the clip.
    scale_range : range of the tissue scale.
    task_jitter_px : per-session perturbation of the stroke and region centres (tissue coords).
    angle_jitter_deg : per-session perturbation of the relative tool angle.
    time_warp : largest shift of the stroke's normalised time (monotone warp), e.g. 0.02 = 2 %.
    """

    translation_px: float = 40.0
    drift_px: float = 25.0
    breathing_px: float = 3.0
    rotation_deg: float = 15.0
    rotation_drift_deg: float = 20.0
    scale_range: tuple[float, float] = (0.9, 1.1)
    task_jitter_px: float = 3.0
    angle_jitter_deg: float = 2.0
    time_warp: float = 0.02

    def __post_init__(self) -> None:
        lo, hi = self.scale_range
        checks = [
            (
                min(self.translation_px, self.drift_px, self.breathing_px) >= 0.0,
                "non-negative translations",
            ),
            (
                min(self.rotation_deg, self.rotation_drift_deg) >= 0.0,
                "non-negative rotations",
            ),
            (0.5 <= lo <= hi <= 2.0, "0.5 <= scale_range[0] <= scale_range[1] <= 2"),
            (
                min(self.task_jitter_px, self.angle_jitter_deg) >= 0.0,
                "non-negative task jitter",
            ),
            (0.0 <= self.time_warp <= 0.1, "0 <= time_warp <= 0.1 (keeps the warp monotone)"),
        ]
        for ok, what in checks:
            if not ok:
                raise ValueError(f"Variation: expected {what}, got {self}")


@dataclass(frozen=True)
class _Deformation:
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


@dataclass(frozen=True)
class _Glints:
    """View-dependent highlights: image position ``G(k) base + drift * (t - 1/2)``."""

    base: Array  # (n, 2) tissue coords
    drift: Array  # (n, 2) px over the clip
    sigma: Array  # (n, 2) px
    angle: Array  # (n,)
    strength: Array  # (T, n) grey levels


@dataclass(frozen=True, eq=False)
class SyntheticSession:
    """One synthetic demonstration: exact ground truth, frames rendered on demand.

    Attributes
    ----------
    name : session name, e.g. ``"synthetic_00"``.
    config : the scene settings.
    seed : the seed everything was drawn from.
    annotation : landmarks on frame 0 (tissue in ``region_<r>`` clusters, ``tool_tip``,
        ``tool_shaft_<i>``).
    tracks : exact positions (T, N, 2) of every landmark, ids in the annotation's order; hidden
        points keep their true position. A tissue point is not visible where the tool mask covers
        its pixel; tool points are always visible (they stay inside the image).
    tool_xy : shape (T, 2), true tool tip, pixels.
    tool_angle : shape (T,), true tool angle in (-pi, pi], radians (DESIGN.md convention).
    tissue_transform : shape (T, 3, 3), tissue -> image similarity ``G(k)``.
    tool_xy_tissue : shape (T, 2), tool tip in tissue coordinates (the task).
    tool_angle_tissue : shape (T,), tool angle relative to the tissue, radians.
    tissue_xy_tissue : shape (M, 2), tissue landmarks in tissue coordinates (fixed).
    region_centres_tissue : shape (R, 2), the regions' nominal centres in tissue coordinates.
    stroke_time : shape (T,), the stroke's warped normalised time at each frame.
    """

    name: str
    config: SceneConfig
    seed: int
    annotation: Annotation
    tracks: Tracks
    tool_xy: Array
    tool_angle: Array
    tissue_transform: Array
    tool_xy_tissue: Array
    tool_angle_tissue: Array
    tissue_xy_tissue: Array
    region_centres_tissue: Array
    stroke_time: Array
    _texture: NDArray[np.uint8] = field(repr=False)
    _deformation: _Deformation = field(repr=False)
    _gain: Array = field(repr=False)
    _glints: _Glints | None = field(repr=False)

    # ------------------------------------------------------------------ geometry
    @property
    def n_frames(self) -> int:
        return int(self.tissue_transform.shape[0])

    @property
    def size(self) -> tuple[int, int]:
        """Image size ``(width, height)``."""
        return self.config.size

    @property
    def texture(self) -> NDArray[np.uint8]:
        """The canonical tissue texture, RGB (Ht, Wt, 3), read-only; pixel = tissue coords."""
        return self._texture

    def _frame(self, k: int) -> int:
        if not 0 <= k < self.n_frames:
            raise IndexError(f"frame {k} out of range for {self.n_frames} frames")
        return int(k)

    def image_to_tissue(self, k: int, xy: ArrayLike) -> Array:
        """The rendering map ``B_k``: image points (..., 2) -> tissue points (..., 2) in frame k."""
        k = self._frame(k)
        q = _map_points(invert(self.tissue_transform[k]), xy)
        return q + self._deformation.displacement(q, self._deformation.amp[k])

    def tissue_to_image(self, k: int, uv: ArrayLike) -> Array:
        """Exact inverse of :meth:`image_to_tissue`: tissue points (..., 2) -> image points."""
        k = self._frame(k)
        uv = np.asarray(uv, dtype=np.float64)
        q = _undeform(self._deformation, uv, self._deformation.amp[k])
        return _map_points(self.tissue_transform[k], q)

    def render_map(self, k: int) -> NDArray[np.float32]:
        """``cv2.remap`` map (H, W, 2) of frame k: texture pixel index (x, y) per image pixel.

        Equal to ``image_to_tissue(k, pixel centres) - 0.5`` (pixel indices count from pixel
        centres) up to float32 rounding.
        """
        k = self._frame(k)
        return _render_map(
            self.tissue_transform[k], self._deformation, self._deformation.amp[k], self.size
        )

    # ------------------------------------------------------------------ images
    def render_tissue(self, k: int) -> NDArray[np.uint8]:
        """Frame k's tissue alone, RGB (H, W, 3): no tool, noise, flicker, vignette or glints."""
        # Fixed-point maps (about twice as fast) sample on a 1/32 px grid: at most 1/64 px off,
        # below what a tracker resolves (LK errors measured the same as with float maps).
        xy, frac = cv2.convertMaps(self.render_map(k), None, cv2.CV_16SC2)
        return cv2.remap(
            self._texture,
            xy,
            frac,
            interpolation=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REFLECT_101,
        )

    def tool_mask(self, k: int) -> NDArray[np.bool_]:
        """Tool pixels of frame k, (H, W) bool (cheaper than :meth:`render`)."""
        k = self._frame(k)
        return _tool_alpha(self.config, self.tool_xy[k], self.tool_angle[k]) >= 128

    def render(self, k: int) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
        """Frame k: RGB image (H, W, 3) uint8 and tool mask (H, W) bool (True = tool)."""
        k = self._frame(k)
        cfg = self.config
        tissue = self.render_tissue(k)
        if self._glints is not None:
            _add_glints(tissue, self._glints, self.tissue_transform[k], k, self.n_frames)
        alpha = _tool_alpha(cfg, self.tool_xy[k], self.tool_angle[k])
        tool = _tool_rgb(cfg, self.tool_xy[k], self.tool_angle[k])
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
            out = cv2.convertScaleAbs(shaded)  # rounds and saturates (values are >= 0)
        return out, alpha >= 128

    def iter_frames(self) -> Iterator[tuple[NDArray[np.uint8], NDArray[np.bool_]]]:
        """``(rgb, mask)`` of every frame in order, rendered one at a time."""
        for k in range(self.n_frames):
            yield self.render(k)

    def iter_masks(self) -> Iterator[NDArray[np.bool_]]:
        """Tool masks of every frame in order (no image rendering)."""
        for k in range(self.n_frames):
            yield self.tool_mask(k)


def _map_points(T: Array, xy: ArrayLike) -> Array:
    """Points of any shape (..., 2) mapped by one transform (3, 3)."""
    xy = np.asarray(xy, dtype=np.float64)
    return apply_transform(T, xy.reshape(-1, 2)).reshape(xy.shape)


# ---------------------------------------------------------------------- random helpers
def _rng(seed: int, *stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, *stream]))


def _smooth_curve(rng: np.random.Generator, t: Array, n_harmonics: int = 3) -> Array:
    """A random smooth function of t in [0, 1] (low harmonics dominate).

    Its range over [0, 1] is centred on 0 and spans ``[-a, a]`` with ``a`` drawn in [0.5, 1], so a
    knob scaling it sets how much the quantity changes over the clip (whatever the frame count).
    """
    weights = 1.0 / np.arange(1, n_harmonics + 1)
    coef = rng.uniform(-1.0, 1.0, n_harmonics) * weights
    phase = rng.uniform(0.0, 2.0 * np.pi, n_harmonics)
    j = np.arange(1, n_harmonics + 1)
    fine = np.sin(np.pi * np.outer(np.linspace(0.0, 1.0, 257), j) + phase) @ coef
    lo, hi = fine.min(), fine.max()
    a = rng.uniform(0.5, 1.0)
    values = np.sin(np.pi * np.outer(t, j) + phase) @ coef
    return a * (2.0 * values - (hi + lo)) / max(hi - lo, 1e-12)


# ---------------------------------------------------------------------- the task
def _scene_scale(cfg: SceneConfig) -> float:
    return min(cfg.width / 640.0, cfg.height / 512.0)


def _texture_shape(cfg: SceneConfig) -> tuple[int, int]:
    return round(cfg.texture_scale * cfg.height), round(cfg.texture_scale * cfg.width)


def _texture_centre(cfg: SceneConfig) -> Array:
    ht, wt = _texture_shape(cfg)
    return np.array([wt / 2.0, ht / 2.0])


@dataclass(frozen=True)
class _Task:
    region_centres: Array  # (R, 2) tissue coords
    blob_radius: float
    tip: Array  # (T, 2) tissue coords
    angle: Array  # (T,) relative to the tissue
    stroke_time: Array  # (T,)


def _make_task(cfg: SceneConfig, var: Variation, rng: np.random.Generator) -> _Task:
    """Regions along a line (clear first PCA axis) and a cutting stroke between them."""
    f = _scene_scale(cfg)
    c = _texture_centre(cfg)
    n = cfg.n_regions
    span = 330.0 * f
    xs = np.linspace(-span / 2.0, span / 2.0, n)
    ys = np.where(np.arange(n) % 2 == 0, -28.0, 28.0) * f
    jitter = var.task_jitter_px
    centres = c + np.stack([xs, ys], axis=-1) + rng.uniform(-jitter, jitter, (n, 2))
    blob_radius = min(30.0 * f, 0.3 * span / (n - 1))

    # The stroke: tip waypoints (tissue coords relative to the centre) at stroke times.
    knots_t = np.array([0.0, 0.15, 0.4, 0.6, 0.85, 1.0])
    knots_xy = np.array(
        [[-170.0, 45.0], [-140.0, 5.0], [-50.0, -8.0], [30.0, 6.0], [120.0, -4.0], [150.0, 30.0]]
    ) * f + rng.uniform(-jitter, jitter, (knots_t.size, 2))
    path = CubicSpline(knots_t, c + knots_xy, bc_type="clamped", axis=0)

    t = np.linspace(0.0, 1.0, cfg.n_frames)
    tw = var.time_warp
    w1, w2 = rng.uniform(-0.7 * tw, 0.7 * tw), rng.uniform(-0.3 * tw, 0.3 * tw)
    tau = t + w1 * np.sin(np.pi * t) + w2 * np.sin(2.0 * np.pi * t)
    tip = path(tau)

    # The shaft pivots about a port below the tissue (a trocar): the relative angle follows the
    # direction from the port to the tip, plus a small per-session offset and wobble.
    port = c + np.array([60.0, 700.0]) * f
    d = tip - port
    aj = np.deg2rad(var.angle_jitter_deg)
    wobble = 0.5 * aj * np.sin(2.0 * np.pi * tau + rng.uniform(0.0, 2.0 * np.pi))
    angle = wrap_angle(np.arctan2(d[:, 1], d[:, 0]) + rng.uniform(-aj, aj) + wobble)
    return _Task(centres, blob_radius, tip, angle, tau)


# ---------------------------------------------------------------------- tissue motion
def _make_motion(cfg: SceneConfig, var: Variation, rng: np.random.Generator) -> Array:
    """Tissue -> image similarities ``G(k)``, shape (T, 3, 3), smooth in time."""
    f = _scene_scale(cfg)
    t = np.linspace(0.0, 1.0, cfg.n_frames)
    anchor = np.array([cfg.width / 2.0, 0.44 * cfg.height])
    radius = var.translation_px * np.sqrt(rng.uniform()) * f
    direction = rng.uniform(0.0, 2.0 * np.pi)
    offset = radius * np.array([np.cos(direction), np.sin(direction)])
    drift = np.stack([_smooth_curve(rng, t), _smooth_curve(rng, t)], axis=-1) * var.drift_px * f
    b_dir = rng.uniform(0.0, 2.0 * np.pi)
    b_phase = rng.uniform(0.0, 2.0 * np.pi)
    cycles = rng.uniform(1.5, 3.0)
    breathing = (
        var.breathing_px * f * np.sin(2.0 * np.pi * cycles * t + b_phase)[:, None]
    ) * np.array([np.cos(b_dir), np.sin(b_dir)])
    translation = anchor + offset + drift + breathing

    rotation = np.deg2rad(
        rng.uniform(-var.rotation_deg, var.rotation_deg)
        + 0.5 * var.rotation_drift_deg * _smooth_curve(rng, t)
    )
    lo, hi = var.scale_range
    s0 = rng.uniform(lo + 0.25 * (hi - lo), hi - 0.25 * (hi - lo))
    scale = np.clip(s0 + 0.25 * (hi - lo) * _smooth_curve(rng, t), lo, hi)

    # G = translate(translation) * rotate * scale * translate(-centre)
    c = _texture_centre(cfg)
    origin = translation - scale[:, None] * (rotation_matrix(rotation) @ c)
    return transform_from_pose(origin, rotation, scale)


def _make_deformation(cfg: SceneConfig, rng: np.random.Generator) -> _Deformation:
    f = _scene_scale(cfg)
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
    return _Deformation(omega=omega, e=e, phase=phase, amp=amp)


def _undeform(deformation: _Deformation, u: Array, amp: Array) -> Array:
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


def _render_map(
    G: Array, deformation: _Deformation, amp: Array, size: tuple[int, int]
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


# ---------------------------------------------------------------------- texture
def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], cell: float) -> NDArray:
    """Zero-mean, unit-variance noise with features about ``cell`` px wide, float32."""
    h, w = shape
    if cell <= 3.0:
        n = rng.standard_normal((h, w), dtype=np.float32)
        n = cv2.GaussianBlur(n, (0, 0), 0.4 * cell)
    else:
        # A coarse random grid, smoothed and stretched over the image (cells need not be square).
        g = rng.standard_normal((int(np.ceil(h / cell)) + 1, int(np.ceil(w / cell)) + 1))
        g = cv2.GaussianBlur(g.astype(np.float32), (0, 0), 0.7)
        n = cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
    n -= n.mean()
    n /= n.std() + 1e-12
    return n


def _vessel_map(rng: np.random.Generator, shape: tuple[int, int], f: float) -> NDArray:
    """Dark thin smooth curves with branches, in [0, 1], float32."""
    h, w = shape
    canvas = np.zeros((h, w), np.uint8)
    n_vessels = round(16 * h * w / (1024 * 1280))
    shift = 3
    for _ in range(n_vessels):
        start = rng.uniform([0.0, 0.0], [w, h])
        width = rng.uniform(1.0, 3.5) * f
        strength = int(rng.uniform(110, 255))
        pending = [(start, rng.uniform(0.0, 2.0 * np.pi), rng.uniform(250, 700) * f, width, 2)]
        while pending:
            p0, heading, length, wd, branches = pending.pop()
            n_steps = max(int(length / 3.0), 4)
            turn = np.convolve(rng.normal(0.0, 0.12, n_steps + 20), np.ones(15) / 15, "same")
            theta = heading + np.cumsum(turn[10 : 10 + n_steps])
            pts = p0 + 3.0 * np.cumsum(np.stack([np.cos(theta), np.sin(theta)], -1), axis=0)
            cv2.polylines(
                canvas,
                [np.round(pts * (1 << shift)).astype(np.int32)],
                isClosed=False,
                color=strength,
                thickness=max(round(wd), 1),
                lineType=cv2.LINE_AA,
                shift=shift,
            )
            for _ in range(branches):
                i = int(rng.integers(n_steps // 5, n_steps))
                side = rng.choice([-1.0, 1.0])
                pending.append(
                    (pts[i], theta[i] + side * rng.uniform(0.4, 1.1), 0.4 * length, 0.6 * wd, 0)
                )
    v = canvas.astype(np.float32) / 255.0
    return cv2.GaussianBlur(v, (0, 0), 0.6)


def _make_texture(cfg: SceneConfig, rng: np.random.Generator) -> NDArray[np.uint8]:
    """Pink-red tissue: multi-scale noise, pale fatty patches, vessels and fine grain."""
    shape = _texture_shape(cfg)
    f = _scene_scale(cfg)

    def noise(*cells_weights: tuple[float, float]) -> NDArray:
        total = sum(wt * _smooth_noise(rng, shape, cell * f) for cell, wt in cells_weights)
        return total / np.sqrt(sum(wt * wt for _, wt in cells_weights))

    hue = noise((220, 1.0), (70, 0.5))
    fat_field = noise((110, 1.0), (30, 0.35))
    coarse = noise((160, 1.0), (80, 0.6))
    mid = noise((40, 0.8), (20, 0.6), (10, 0.5))
    fine = noise((5, 0.6), (2, 0.5))
    vessels = _vessel_map(rng, shape, f)

    red = np.array([168.0, 60.0, 62.0], np.float32)
    pink = np.array([220.0, 128.0, 118.0], np.float32)
    fat_colour = np.array([232.0, 196.0, 150.0], np.float32)
    vessel_colour = np.array([100.0, 20.0, 38.0], np.float32)

    def towards(col: NDArray, colour: NDArray, weight: NDArray) -> None:
        """``col += weight * (colour - col)`` in place; weight (H, W)."""
        diff = colour - col
        diff *= weight[..., None]
        col += diff

    col = np.empty((*shape, 3), np.float32)
    col[:] = red
    towards(col, pink, 1.0 / (1.0 + np.exp(-1.4 * hue)))
    towards(col, fat_colour, 0.6 * np.clip((fat_field - 0.9) / 0.8, 0.0, 1.0))
    col *= (1.0 + 0.12 * coarse + 0.12 * mid + 0.10 * fine)[..., None]
    towards(col, vessel_colour, 0.8 * vessels)
    col += 0.5
    return np.clip(col, 0.0, 255.0, out=col).astype(np.uint8)


# ---------------------------------------------------------------------- tool
@functools.lru_cache(maxsize=8)
def _tool_sprite(
    tool_width: float, length: float
) -> tuple[NDArray[np.uint8], NDArray[np.uint8], tuple[float, float]]:
    """The instrument in its own frame (a along the axis, tip at 0, shaft at a < 0; b across).

    Returns the colour (h, w, 3) uint8 (defined past the outline too, so that interpolation at the
    edges keeps the edge colour), the coverage alpha (h, w) uint8 and the frame's ``(a, b)`` at the
    sprite's top-left corner. Rendered with 4x4 supersampling for smooth edges.
    """
    g = tool_width / 44.0
    half = tool_width / 2.0
    a0, a1 = -length, _JAW_END * g + 3.0
    b0, b1 = -half - 3.0, half + 3.0
    ss = 4
    na, nb = int(np.ceil(a1 - a0)), int(np.ceil(b1 - b0))
    a = a0 + (np.arange(na * ss) + 0.5) / ss
    b = b0 + (np.arange(nb * ss) + 0.5) / ss
    A, B = np.meshgrid(a, b)  # (nb*ss, na*ss)

    # Zones along the axis: shaft, clevis (the wrist with its pin), jaws.
    in_shaft = A < _CLEVIS_BASE * g
    in_clevis = (A >= _CLEVIS_BASE * g) & (A < _JAW_BASE * g)
    in_jaws = A >= _JAW_BASE * g
    jaw_r = 4.0 * g
    cap_a = _JAW_END * g - jaw_r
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
    pin_a = 0.5 * (_CLEVIS_BASE + _JAW_BASE) * g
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


def _tool_affine(cfg: SceneConfig, tip: Array, angle: float) -> tuple[NDArray, tuple]:
    length = float(np.hypot(cfg.width, cfg.height) + 40.0)
    colour, alpha, (a0, b0) = _tool_sprite(float(cfg.tool_width), length)
    c, s = np.cos(angle), np.sin(angle)
    R = np.array([[c, -s], [s, c]])
    # sprite index i -> frame (a, b) = i + 0.5 + (a0, b0) -> image point tip + R (a, b);
    # image index = point - 0.5.
    M = np.hstack([R, (R @ (np.array([0.5 + a0, 0.5 + b0])) + tip - 0.5)[:, None]])
    return M, (colour, alpha)


def _tool_alpha(cfg: SceneConfig, tip: Array, angle: float) -> NDArray[np.uint8]:
    M, (_, alpha) = _tool_affine(cfg, tip, angle)
    return cv2.warpAffine(alpha, M, cfg.size, flags=cv2.INTER_LINEAR, borderValue=0)


def _tool_rgb(cfg: SceneConfig, tip: Array, angle: float) -> NDArray[np.uint8]:
    M, (colour, _) = _tool_affine(cfg, tip, angle)
    return cv2.warpAffine(colour, M, cfg.size, flags=cv2.INTER_LINEAR, borderValue=0)


# ---------------------------------------------------------------------- image realism
@functools.lru_cache(maxsize=8)
def _vignette(width: int, height: int, strength: float) -> NDArray[np.float32]:
    y, x = np.mgrid[0:height, 0:width] + 0.5
    r2 = ((x - width / 2.0) ** 2 + (y - height / 2.0) ** 2) / (
        (width / 2.0) ** 2 + (height / 2.0) ** 2
    )
    v = np.repeat((1.0 - strength * r2).astype(np.float32)[..., None], 3, axis=2)
    v.setflags(write=False)
    return v


@functools.lru_cache(maxsize=4)
def _noise_table(sigma: float) -> NDArray[np.float32]:
    """Gaussian quantiles of the 256 byte values: a uniform random byte -> Gaussian noise."""
    return (sigma * ndtri((np.arange(256) + 0.5) / 256.0)).astype(np.float32)


def _noise(seed: int, k: int, cfg: SceneConfig) -> NDArray[np.float32]:
    """Sensor noise of frame k (H, W, 3): independent per pixel and channel, sigma grey levels."""
    raw = _rng(seed, _NOISE, k).integers(0, 256, (cfg.height, cfg.width, 3), dtype=np.uint8)
    return cv2.LUT(raw, _noise_table(float(cfg.noise_sigma)))


def _make_glints(
    cfg: SceneConfig, rng: np.random.Generator, region_centres: Array
) -> _Glints | None:
    if cfg.specular == 0.0:
        return None
    f = _scene_scale(cfg)
    n = 8
    lo, hi = region_centres.min(axis=0) - 60.0 * f, region_centres.max(axis=0) + 60.0 * f
    t = np.linspace(0.0, 1.0, cfg.n_frames)
    freq = rng.uniform(0.5, 2.0, n)
    phase = rng.uniform(0.0, 2.0 * np.pi, n)
    pulse = np.clip(0.4 + 0.8 * np.sin(2.0 * np.pi * np.outer(t, freq) + phase), 0.0, 1.0)
    return _Glints(
        base=rng.uniform(lo, hi, (n, 2)),
        drift=rng.uniform(-20.0, 20.0, (n, 2)) * f,
        sigma=np.stack([rng.uniform(2.0, 6.0, n), rng.uniform(1.2, 2.5, n)], -1) * f,
        angle=rng.uniform(0.0, np.pi, n),
        strength=255.0 * cfg.specular * pulse,
    )


def elliptic_blob(
    size: tuple[int, int],
    centre: Array,
    sigma: Array,
    angle: float,
    strength: float,
    reach: float = 3.0,
) -> tuple[slice, slice, Array] | None:
    """An elliptical Gaussian highlight ``strength * exp(-(u/sx)^2/2 - (v/sy)^2/2)`` (u, v along
    and across ``angle``, radians) centred at ``centre`` (x, y) px, cut ``reach`` sigmas out and
    clipped to an image of ``size`` (W, H): the rows and columns it covers and the blob there,
    or None where nothing of it is inside (or ``strength <= 0``)."""
    w, h = size
    cx, cy = float(centre[0]), float(centre[1])
    sx, sy = float(sigma[0]), float(sigma[1])
    r = int(np.ceil(reach * max(sx, sy)))
    x0, x1 = max(int(cx) - r, 0), min(int(cx) + r + 1, w)
    y0, y1 = max(int(cy) - r, 0), min(int(cy) + r + 1, h)
    if x0 >= x1 or y0 >= y1 or strength <= 0.0:
        return None
    yy, xx = np.mgrid[y0:y1, x0:x1] + 0.5
    dx, dy = xx - cx, yy - cy
    u = np.cos(angle) * dx + np.sin(angle) * dy
    v = -np.sin(angle) * dx + np.cos(angle) * dy
    return slice(y0, y1), slice(x0, x1), strength * np.exp(-0.5 * ((u / sx) ** 2 + (v / sy) ** 2))


def _add_glints(img: NDArray[np.uint8], gl: _Glints, G: Array, k: int, n_frames: int) -> None:
    """Add saturated elliptical highlights to the tissue image in place (tool drawn over them)."""
    h, w = img.shape[:2]
    t = k / max(n_frames - 1, 1)
    centres = apply_transform(G, gl.base) + gl.drift * (t - 0.5)
    for c, sigma, ang, strength in zip(centres, gl.sigma, gl.angle, gl.strength[k], strict=True):
        cut = elliptic_blob((w, h), c, sigma, ang, strength, reach=3.0)
        if cut is None:
            continue
        rows, cols, blob = cut
        patch = img[rows, cols].astype(np.float64) + blob[..., None]
        img[rows, cols] = np.clip(np.round(patch), 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------- landmarks
def _inside(xy: Array, cfg: SceneConfig, margin: float) -> NDArray[np.bool_]:
    return (
        (xy[..., 0] >= margin)
        & (xy[..., 0] <= cfg.width - margin)
        & (xy[..., 1] >= margin)
        & (xy[..., 1] <= cfg.height - margin)
    )


def _tool_points(cfg: SceneConfig, tip: Array, angle: Array) -> Array:
    """Tip and shaft landmarks, shape (T, 1 + S, 2), from tips (T, 2) and angles (T,)."""
    d = np.stack([np.cos(angle), np.sin(angle)], -1)
    dist = np.array([0.0, *cfg.shaft_landmarks_px])
    return tip[:, None, :] - dist[None, :, None] * d[:, None, :]


def _motion_ok(cfg: SceneConfig, G: Array, task: _Task) -> bool:
    """All landmarks (with a margin) inside the image; the image inside the texture."""
    f = _scene_scale(cfg)
    margin = 20.0 * f
    rot = np.arctan2(G[:, 1, 0], G[:, 0, 0])
    tip = apply_transform(G, task.tip[:, None])[:, 0]
    tool = _tool_points(cfg, tip, wrap_angle(task.angle + rot))
    if not _inside(tool, cfg, margin).all():
        return False
    ring = np.linspace(0.0, 2.0 * np.pi, 16, endpoint=False)
    r = task.blob_radius + cfg.deform_px + 2.0
    envelope = task.region_centres[:, None, :] + r * np.stack([np.cos(ring), np.sin(ring)], -1)
    if not _inside(apply_transform(G, envelope.reshape(1, -1, 2)), cfg, margin).all():
        return False
    corners = np.array([[0.0, 0.0], [cfg.width, 0.0], [0.0, cfg.height], [cfg.width, cfg.height]])
    tex = apply_transform(invert(G), corners[None])
    ht, wt = _texture_shape(cfg)
    pad = cfg.deform_px + 2.0
    return bool(
        (tex[..., 0] >= pad).all()
        and (tex[..., 0] <= wt - pad).all()
        and (tex[..., 1] >= pad).all()
        and (tex[..., 1] <= ht - pad).all()
    )


def _balanced_subset(points: Array, centre: Array, n: int, gap: float) -> Array | None:
    """``n`` of ``points`` (K, 2), pairwise over ``gap`` apart, with their mean near ``centre``.

    Greedy (each new point keeps the running mean closest to the centre), then single swaps that
    bring the mean closer. None if no ``n`` points keep the spacing.
    """
    far = np.linalg.norm(points[:, None] - points[None], axis=-1) > gap
    picked: list[int] = []
    allowed = np.ones(len(points), bool)
    while len(picked) < n:
        ok = np.flatnonzero(allowed)
        if ok.size == 0:
            return None
        target = (len(picked) + 1) * centre - points[picked].sum(axis=0)
        best = ok[np.argmin(np.linalg.norm(points[ok] - target, axis=-1))]
        picked.append(int(best))
        allowed &= far[best]
    for _ in range(4 * n):
        total = points[picked].sum(axis=0)
        error = np.linalg.norm(total / n - centre)
        best_gain, swap = 1e-9, None
        for j, out in enumerate(picked):
            rest = picked[:j] + picked[j + 1 :]
            ok = np.flatnonzero(far[rest].all(axis=0))
            if ok.size == 0:
                continue
            e = np.linalg.norm((total - points[out] + points[ok]) / n - centre, axis=-1)
            k = int(np.argmin(e))
            if error - e[k] > best_gain:
                best_gain, swap = error - e[k], (j, int(ok[k]))
        if swap is None:
            break
        picked[swap[0]] = swap[1]
    return points[picked]


def _pick_landmarks(
    cfg: SceneConfig,
    task: _Task,
    texture: NDArray[np.uint8],
    first_map: tuple[Array, _Deformation, Array],
    tool_mask0: NDArray[np.bool_],
    rng: np.random.Generator,
) -> Array:
    """Tissue landmarks (R * P, 2) in tissue coords, P per region.

    Candidates are textured spots (high Shi-Tomasi score) in the region's blob, away from the tool
    in frame 0 and spread out; among them the points are chosen so that their mean stays on the
    region's nominal centre (within about a pixel), so that the PCA frame of the region means is
    the same tissue frame in every session.
    """
    grey = cv2.cvtColor(texture, cv2.COLOR_RGB2GRAY).astype(np.float32)
    score = cv2.cornerMinEigenVal(grey, blockSize=7, ksize=3)
    G0, deformation, amp0 = first_map
    near_tool = cv2.dilate(tool_mask0.astype(np.uint8), np.ones((13, 13), np.uint8)) > 0
    r = task.blob_radius
    n = cfg.points_per_region
    chosen = []
    for centre in task.region_centres:
        n_cand = 400
        rad = r * np.sqrt(rng.uniform(0.0, 1.0, n_cand))
        ang = rng.uniform(0.0, 2.0 * np.pi, n_cand)
        cand = centre + rad[:, None] * np.stack([np.cos(ang), np.sin(ang)], -1)
        ix = np.clip(cand.astype(int), 0, [score.shape[1] - 1, score.shape[0] - 1])
        s = score[ix[:, 1], ix[:, 0]]
        img = apply_transform(G0, _undeform(deformation, cand, amp0))
        px = np.clip(np.floor(img).astype(int), 0, [cfg.width - 1, cfg.height - 1])
        free = ~near_tool[px[:, 1], px[:, 0]]
        for top, gap in ((0.4, 0.35 * r), (0.7, 0.25 * r), (1.0, 0.1 * r), (1.0, 0.0)):
            pool = np.flatnonzero(free | (gap == 0.0))
            pool = pool[np.argsort(-s[pool], kind="stable")][: max(int(top * pool.size), n)]
            picked = _balanced_subset(cand[pool], centre, n, gap)
            if picked is not None:
                break
        chosen.extend(picked)
    return np.array(chosen)


# ---------------------------------------------------------------------- sessions
def _ground_truth(
    cfg: SceneConfig,
    tissue_xy: Array,
    tool_pts: Array,
    tool_mask: Callable[[int], NDArray[np.bool_]],
    source: str,
) -> tuple[Annotation, Tracks]:
    """The annotation (frame 0) and exact tracks of a scene.

    Parameters
    ----------
    tissue_xy : shape (T, M, 2), tissue landmarks in pixels, ``points_per_region`` per region.
    tool_pts : shape (T, 1 + S, 2), the tool tip and its shaft landmarks in pixels.
    tool_mask : frame index -> the tool mask (H, W) bool; a tissue point under it is hidden.
    source : names the scene in a validation error.
    """
    T, m = tissue_xy.shape[:2]
    visible = np.ones((T, m + tool_pts.shape[1]), bool)
    for k in range(T):
        mask = tool_mask(k)
        px = np.floor(tissue_xy[k]).astype(int)
        inside = _inside(tissue_xy[k], cfg, 0.0) & (px[:, 0] < cfg.width) & (px[:, 1] < cfg.height)
        pxc = np.clip(px, 0, [cfg.width - 1, cfg.height - 1])
        visible[k, :m] = inside & ~mask[pxc[:, 1], pxc[:, 0]]
        visible[k, m:] = _inside(tool_pts[k], cfg, 0.0)
    P = cfg.points_per_region
    ids = [f"tissue_{i // P}_{i % P}" for i in range(m)]
    ids += ["tool_tip"] + [f"tool_shaft_{i}" for i in range(len(cfg.shaft_landmarks_px))]
    roles = ["tissue"] * m + ["tool_tip"] + ["tool_shaft"] * len(cfg.shaft_landmarks_px)
    xy = np.concatenate([tissue_xy, tool_pts], axis=1)
    landmarks = tuple(
        Landmark(
            id=lid,
            role=role,
            xy=(float(p[0]), float(p[1])),
            cluster=f"region_{i // P}" if role == "tissue" else None,
        )
        for i, (lid, role, p) in enumerate(zip(ids, roles, xy[0], strict=True))
    )
    annotation = Annotation(frame=0, landmarks=landmarks)
    annotation.validate(image_size=cfg.size, source=source)
    return annotation, Tracks(xy=xy, visible=visible, ids=np.array(ids, dtype=str)).validate()


def make_session(
    seed: int,
    *,
    name: str | None = None,
    config: SceneConfig = SceneConfig(),
    variation: Variation = Variation(),
) -> SyntheticSession:
    """Make one demonstration, deterministic from ``seed``.

    Parameters
    ----------
    seed : non-negative integer; every random draw follows from it.
    name : session name (default ``synthetic_<seed>``).
    config : scene settings shared by a set of sessions.
    variation : ranges of what differs between sessions (tissue motion, task jitter, time warp).

    Raises
    ------
    ValueError
        For a negative seed.
    RuntimeError
        If no tissue motion keeping every landmark inside the image is found (shrink
        ``variation`` or enlarge ``texture_scale``).
    """
    if not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"Expected a non-negative integer seed, got {seed!r}")
    seed = int(seed)
    cfg = config
    T = cfg.n_frames
    task = _make_task(cfg, variation, _rng(seed, _TASK))

    motion_rng = _rng(seed, _MOTION)
    for _ in range(200):
        G = _make_motion(cfg, variation, motion_rng)
        if _motion_ok(cfg, G, task):
            break
    else:
        raise RuntimeError(
            "make_session: no tissue motion keeps the landmarks inside the image; "
            "reduce Variation's translation/rotation/scale or raise SceneConfig.texture_scale"
        )
    deformation = _make_deformation(cfg, _rng(seed, _DEFORM))
    texture_rng = _rng(seed, _TEXTURE)
    texture = _make_texture(cfg, texture_rng)
    texture.setflags(write=False)

    rotation = np.arctan2(G[:, 1, 0], G[:, 0, 0])
    tool_xy = apply_transform(G, task.tip[:, None])[:, 0]
    tool_angle = wrap_angle(task.angle + rotation)
    tool_pts = _tool_points(cfg, tool_xy, tool_angle)

    mask0 = _tool_alpha(cfg, tool_xy[0], tool_angle[0]) >= 128
    tissue_uv = _pick_landmarks(
        cfg, task, texture, (G[0], deformation, deformation.amp[0]), mask0, texture_rng
    )
    q = _undeform(deformation, tissue_uv[None], deformation.amp[:, None, :])
    tissue_xy = apply_transform(G, q)  # (T, M, 2)

    annotation, tracks = _ground_truth(
        cfg,
        tissue_xy,
        tool_pts,
        lambda k: mask0 if k == 0 else _tool_alpha(cfg, tool_xy[k], tool_angle[k]) >= 128,
        f"synthetic session {seed}",
    )

    flicker_rng = _rng(seed, _FLICKER)
    gain = 1.0 + cfg.flicker * flicker_rng.uniform(-1.0, 1.0, T)
    glints = _make_glints(cfg, _rng(seed, _GLINTS), task.region_centres)

    def frozen(a: Array) -> Array:
        a = np.ascontiguousarray(a, dtype=np.float64)
        a.setflags(write=False)
        return a

    return SyntheticSession(
        name=name if name is not None else f"synthetic_{seed}",
        config=cfg,
        seed=seed,
        annotation=annotation,
        tracks=tracks,
        tool_xy=frozen(tool_xy),
        tool_angle=frozen(tool_angle),
        tissue_transform=frozen(G),
        tool_xy_tissue=frozen(task.tip),
        tool_angle_tissue=frozen(task.angle),
        tissue_xy_tissue=frozen(tissue_uv),
        region_centres_tissue=frozen(task.region_centres),
        stroke_time=frozen(task.stroke_time),
        _texture=texture,
        _deformation=deformation,
        _gain=frozen(gain),
        _glints=glints,
    )


def make_demonstrations(
    n_sessions: int = 5,
    *,
    n_frames: int | None = None,
    seed: int = 0,
    config: SceneConfig | None = None,
    variation: Variation | None = None,
) -> list[SyntheticSession]:
    """Several demonstrations of one task, named ``synthetic_00``, ``synthetic_01``, ...

    Parameters
    ----------
    n_sessions : how many.
    n_frames : frames per session; overrides ``config.n_frames`` when given (default: the
        config's, 156 for the default config).
    seed : the set's seed; session i's seed is drawn from ``(seed, i)``.
    config : scene settings (default ``SceneConfig()``).
    variation : what differs between sessions (default ``Variation()``).
    """
    if n_sessions < 1:
        raise ValueError(f"Expected n_sessions >= 1, got {n_sessions}")
    cfg = config if config is not None else SceneConfig()
    if n_frames is not None and n_frames != cfg.n_frames:
        cfg = replace(cfg, n_frames=n_frames)
    var = variation if variation is not None else Variation()
    sessions = []
    for i in range(n_sessions):
        s = int(np.random.SeedSequence([seed, _SESSION, i]).generate_state(1)[0])
        sessions.append(make_session(s, name=f"synthetic_{i:02d}", config=cfg, variation=var))
    return sessions


# ---------------------------------------------------------------------- writing
_LAYOUTS = {
    "endonerf": ("frame-{k:06d}.color.{ext}", "frame-{k:06d}.mask.png"),
    "plain": ("{k:06d}.{ext}", "{k:06d}.png"),
}
# Noisy frames hardly compress: the fastest zlib settings cost little in size (about 580 kB a
# frame). PNG filter selection needs OpenCV >= 4.11; older versions use their default.
_PNG_PARAMS = [
    cv2.IMWRITE_PNG_COMPRESSION,
    1,
    cv2.IMWRITE_PNG_STRATEGY,
    cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
]
if hasattr(cv2, "IMWRITE_PNG_FILTER"):
    _PNG_PARAMS += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FAST_FILTERS]
_IMAGE_FORMATS = {"png": _PNG_PARAMS, "jpg": [cv2.IMWRITE_JPEG_QUALITY, 95]}


def write_session(
    session: SyntheticSession,
    folder: str | Path,
    *,
    layout: str = "endonerf",
    image_format: str = "png",
    tracks: bool = True,
    overwrite: bool = True,
) -> Path:
    """Write ``session`` as a session folder (DESIGN.md) and return the folder.

    ``folder`` is the session folder itself (created if needed)::

        images/  frame-000000.color.png ... (layout "endonerf") or 000000.png ... ("plain")
        masks/   frame-000000.mask.png ...  or 000000.png ...  (255 = tool, 0 = tissue)
        landmarks.json, tracks.npz (when ``tracks``), ground_truth.npz

    ``ground_truth.npz`` holds ``tool_xy`` (T, 2), ``tool_angle_deg`` (T,), ``tissue_transform``
    (T, 3, 3), ``tool_xy_tissue`` (T, 2), ``tool_angle_tissue_deg`` (T,), ``tissue_xy_tissue``
    (M, 2), ``tissue_ids`` (M,), ``region_centres_tissue`` (R, 2) and ``stroke_time`` (T,).

    With ``overwrite`` (default) image files already in ``images/`` and ``masks/`` are removed
    first (so no stale frames mix in); without it a non-empty folder is an error.
    """
    if layout not in _LAYOUTS:
        raise ValueError(f"Expected layout in {sorted(_LAYOUTS)}, got {layout!r}")
    if image_format not in _IMAGE_FORMATS:
        raise ValueError(f"Expected image_format in {sorted(_IMAGE_FORMATS)}, got {image_format!r}")
    folder = Path(folder)
    if folder.exists() and any(folder.iterdir()):
        if not overwrite:
            raise FileExistsError(f"{folder}: folder is not empty (pass overwrite=True)")
    images, masks = folder / "images", folder / "masks"
    for sub in (images, masks):
        sub.mkdir(parents=True, exist_ok=True)
        for p in sub.iterdir():
            if p.is_file() and p.suffix.lower() in (".png", ".jpg", ".jpeg"):
                p.unlink()
    image_name, mask_name = _LAYOUTS[layout]
    params = _IMAGE_FORMATS[image_format]
    mask_params = _IMAGE_FORMATS["png"]

    def save(path: Path, image: NDArray[np.uint8], p: list[int]) -> None:
        if not cv2.imwrite(str(path), image, p):
            raise OSError(f"{path}: could not write image")

    # Encoding runs in worker threads (OpenCV releases the GIL) while the next frame renders.
    with ThreadPoolExecutor(max_workers=2) as pool:
        pending: deque[Future[None]] = deque()
        for k, (rgb, mask) in enumerate(session.iter_frames()):
            bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
            path = images / image_name.format(k=k, ext=image_format)
            pending.append(pool.submit(save, path, bgr, params))
            m8 = mask.astype(np.uint8) * np.uint8(255)
            pending.append(pool.submit(save, masks / mask_name.format(k=k), m8, mask_params))
            while len(pending) > 8:
                pending.popleft().result()
        for fut in pending:
            fut.result()
    write_landmarks(folder / "landmarks.json", session.annotation)
    if tracks:
        write_tracks(folder / "tracks.npz", session.tracks)
    else:
        (folder / "tracks.npz").unlink(missing_ok=True)
    tissue_ids = session.tracks.ids[session.annotation.indices("tissue")]
    np.savez_compressed(
        folder / "ground_truth.npz",
        tool_xy=session.tool_xy,
        tool_angle_deg=np.rad2deg(session.tool_angle),
        tissue_transform=session.tissue_transform,
        tool_xy_tissue=session.tool_xy_tissue,
        tool_angle_tissue_deg=np.rad2deg(session.tool_angle_tissue),
        tissue_xy_tissue=session.tissue_xy_tissue,
        tissue_ids=tissue_ids,
        region_centres_tissue=session.region_centres_tissue,
        stroke_time=session.stroke_time,
    )
    return folder
