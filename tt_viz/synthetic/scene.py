"""The own family's scene: its settings, the task (regions and a cutting stroke in tissue
coordinates) and the tissue's global motion (tissue -> image similarities ``G(k)``).

*Tissue* (canonical) coordinates are the texture's pixel coordinates: x right, y down, origin at
the top-left pixel's corner, like image coordinates (docs/formats.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import CubicSpline

from tt_viz.geometry.se2 import (
    apply_transform,
    invert,
    rotation_matrix,
    transform_from_pose,
    wrap_angle,
)
from tt_viz.synthetic.curves import smooth_curve
from tt_viz.synthetic.tool import CLEVIS_BASE, tool_points

__all__ = [
    "SceneConfig",
    "Task",
    "Variation",
    "inside",
    "make_motion",
    "make_task",
    "motion_ok",
    "region_envelope",
    "rotation_of",
    "scene_scale",
    "texture_centre",
    "texture_covers_image",
    "texture_shape",
]


Array = NDArray[np.float64]

# Independent random streams, so that changing one knob (say the noise) leaves the rest alone.
TASK, MOTION, DEFORM, TEXTURE, FLICKER, GLINTS, NOISE, SESSION = range(1, 9)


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
                and all(d >= -CLEVIS_BASE * g for d in shaft),
                f"shaft_landmarks_px: distinct distances >= {-CLEVIS_BASE * g:g} (on the shaft)",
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


def scene_scale(cfg: SceneConfig) -> float:
    """Image size relative to 640 x 512 (lengths of the scene scale with it)."""
    return min(cfg.width / 640.0, cfg.height / 512.0)


def texture_shape(cfg: SceneConfig) -> tuple[int, int]:
    """The canonical texture's ``(height, width)``, pixels."""
    return round(cfg.texture_scale * cfg.height), round(cfg.texture_scale * cfg.width)


def texture_centre(cfg: SceneConfig) -> Array:
    """The canonical texture's centre ``(x, y)``, tissue coordinates."""
    ht, wt = texture_shape(cfg)
    return np.array([wt / 2.0, ht / 2.0])


def inside(xy: Array, cfg: SceneConfig, margin: float) -> NDArray[np.bool_]:
    """Which points (..., 2) lie in the image, at least ``margin`` px from its border."""
    return (
        (xy[..., 0] >= margin)
        & (xy[..., 0] <= cfg.width - margin)
        & (xy[..., 1] >= margin)
        & (xy[..., 1] <= cfg.height - margin)
    )


def rotation_of(T: Array) -> Array:
    """Rotation angles (...,) of similarities (..., 3, 3), radians."""
    return np.arctan2(T[..., 1, 0], T[..., 0, 0])


def region_envelope(centres: Array, radius: float) -> Array:
    """16 points (R, 16, 2) on a circle of ``radius`` around each region centre (R, 2)."""
    ring = np.linspace(0.0, 2.0 * np.pi, 16, endpoint=False)
    return centres[:, None, :] + radius * np.stack([np.cos(ring), np.sin(ring)], -1)


def texture_covers_image(cfg: SceneConfig, G: Array, pad: float) -> bool:
    """Whether every frame's image corners map (by ``G(k)^-1``, (T, 3, 3)) at least ``pad`` px
    inside the texture (its borders never show)."""
    corners = np.array([[0.0, 0.0], [cfg.width, 0.0], [0.0, cfg.height], [cfg.width, cfg.height]])
    tex = apply_transform(invert(G), corners[None])
    ht, wt = texture_shape(cfg)
    return bool(
        (tex[..., 0] >= pad).all()
        and (tex[..., 0] <= wt - pad).all()
        and (tex[..., 1] >= pad).all()
        and (tex[..., 1] <= ht - pad).all()
    )


@dataclass(frozen=True)
class Task:
    region_centres: Array  # (R, 2) tissue coords
    blob_radius: float
    tip: Array  # (T, 2) tissue coords
    angle: Array  # (T,) relative to the tissue
    stroke_time: Array  # (T,)


def make_task(cfg: SceneConfig, var: Variation, rng: np.random.Generator) -> Task:
    """Regions along a line (clear first PCA axis) and a cutting stroke between them."""
    f = scene_scale(cfg)
    c = texture_centre(cfg)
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
    return Task(centres, blob_radius, tip, angle, tau)


def make_motion(cfg: SceneConfig, var: Variation, rng: np.random.Generator) -> Array:
    """Tissue -> image similarities ``G(k)``, shape (T, 3, 3), smooth in time."""
    f = scene_scale(cfg)
    t = np.linspace(0.0, 1.0, cfg.n_frames)
    anchor = np.array([cfg.width / 2.0, 0.44 * cfg.height])
    radius = var.translation_px * np.sqrt(rng.uniform()) * f
    direction = rng.uniform(0.0, 2.0 * np.pi)
    offset = radius * np.array([np.cos(direction), np.sin(direction)])
    drift = np.stack([smooth_curve(rng, t), smooth_curve(rng, t)], axis=-1) * var.drift_px * f
    b_dir = rng.uniform(0.0, 2.0 * np.pi)
    b_phase = rng.uniform(0.0, 2.0 * np.pi)
    cycles = rng.uniform(1.5, 3.0)
    breathing = (
        var.breathing_px * f * np.sin(2.0 * np.pi * cycles * t + b_phase)[:, None]
    ) * np.array([np.cos(b_dir), np.sin(b_dir)])
    translation = anchor + offset + drift + breathing

    rotation = np.deg2rad(
        rng.uniform(-var.rotation_deg, var.rotation_deg)
        + 0.5 * var.rotation_drift_deg * smooth_curve(rng, t)
    )
    lo, hi = var.scale_range
    s0 = rng.uniform(lo + 0.25 * (hi - lo), hi - 0.25 * (hi - lo))
    scale = np.clip(s0 + 0.25 * (hi - lo) * smooth_curve(rng, t), lo, hi)

    # G = translate(translation) * rotate * scale * translate(-centre)
    c = texture_centre(cfg)
    origin = translation - scale[:, None] * (rotation_matrix(rotation) @ c)
    return transform_from_pose(origin, rotation, scale)


def motion_ok(cfg: SceneConfig, G: Array, task: Task) -> bool:
    """All landmarks (with a margin) inside the image; the image inside the texture."""
    f = scene_scale(cfg)
    margin = 20.0 * f
    tip = apply_transform(G, task.tip[:, None])[:, 0]
    tool = tool_points(cfg.shaft_landmarks_px, tip, wrap_angle(task.angle + rotation_of(G)))
    if not inside(tool, cfg, margin).all():
        return False
    envelope = region_envelope(task.region_centres, task.blob_radius + cfg.deform_px + 2.0)
    if not inside(apply_transform(G, envelope.reshape(1, -1, 2)), cfg, margin).all():
        return False
    return texture_covers_image(cfg, G, cfg.deform_px + 2.0)
