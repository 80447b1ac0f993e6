"""The regional family's settings and task: regions along a line and a stroke defined in the
working region's local frame, run at the demonstration's own pace (see
:mod:`tt_viz.synthetic.regional`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import CubicSpline

from tt_viz.geometry.se2 import wrap_angle
from tt_viz.synthetic.scene import SceneConfig, Variation, scene_scale, texture_centre

__all__ = [
    "DEFORMING_CONFIG",
    "REGIONAL_VARIATION",
    "RegionalConfig",
    "RegionalTask",
    "make_regional_task",
]


Array = NDArray[np.float64]

# Random streams of their own (distinct from the own family's 1..8).
TASK, LOCAL, MOTION, ZOOM, DEFORM, TEXTURE, FLICKER, GLINTS, SESSION, PACES = range(101, 111)
_SPAN = 420.0  # px at 640x512 between the outer region centres (the own family: 330)
_GRID_SPAN, _GRID_HEIGHT = 230.0, 135.0  # px at 640x512: the grid layout's width and height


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
    layout : ``"line"``: region centres along a line, alternately above and below it (a clear
        first PCA axis); ``"grid"``: on two rows of a rectangle about 1.7:1, so that the region
        means' principal axes are sensitive to their local motion (several degrees).
    task_frame : ``"region"``: the task is a path in the working region's frame; ``"tissue"``:
        in the tissue's global frame (its similarity ``G(k)``), as the own family's.
    local_jitter_px : standard deviation of a per-frame random shift of each region on top of
        its smooth local motion, pixels of tissue at 640x512 (0: none): local deformation that
        differs from frame to frame.
    """

    deform_px: float = 0.0
    working_region: int = 1
    local_shift_px: tuple[float, float] = (5.0, 20.0)
    local_rotation_deg: float = 5.0
    local_bulge: float = 0.05
    pace_spread: float = 0.10
    zoom: float = 0.15
    layout: str = "line"
    task_frame: str = "region"
    local_jitter_px: float = 0.0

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
            (self.layout in ("line", "grid"), "layout 'line' or 'grid'"),
            (self.task_frame in ("region", "tissue"), "task_frame 'region' or 'tissue'"),
            (0.0 <= self.local_jitter_px <= 8.0, "0 <= local_jitter_px <= 8"),
        ]
        for ok, what in checks:
            if not ok:
                raise ValueError(f"RegionalConfig: expected {what}; got {self!r}")


#: Global tissue motion of the regional family: the own family's, with a narrower tissue scale
#: range (the camera zoom adds its own scale change on top).
REGIONAL_VARIATION = Variation(scale_range=(0.95, 1.05))

#: The *deforming* family: regions on a 2D layout whose local motion (smooth, per session, and
#: jittering frame to frame, from frame 0 on) turns their principal axes by several degrees, a
#: tool defined in the tissue's global frame, paces within +-6 %, a small zoom.
DEFORMING_CONFIG = RegionalConfig(
    layout="grid",
    task_frame="tissue",
    local_shift_px=(2.0, 8.0),
    local_rotation_deg=3.0,
    local_bulge=0.03,
    local_jitter_px=5.0,
    pace_spread=0.06,
    zoom=0.05,
)


@dataclass(frozen=True)
class RegionalTask:
    region_centres: Array  # (R, 2) rest centres, tissue coords
    blob_radius: float  # landmarks lie within this of their centre
    tip_local: Array  # (T, 2) tip relative to the working centre, rest tissue units
    angle_local: Array  # (T,) tool angle relative to the working region's frame
    phase: Array  # (T,) task progress in [0, 1]
    pace: float


def make_regional_task(
    cfg: RegionalConfig, var: Variation, rng: np.random.Generator, pace: float | None
) -> RegionalTask:
    """Regions along a line (or on a grid); a stroke in the working region's frame (or the
    tissue's), run at ``pace``."""
    f = scene_scale(cfg)
    c = texture_centre(cfg)
    n = cfg.n_regions
    jitter = var.task_jitter_px
    if cfg.layout == "line":
        span = _SPAN * f
        xs = np.linspace(-span / 2.0, span / 2.0, n)
        ys = np.where(np.arange(n) % 2 == 0, -28.0, 28.0) * f
        blob_radius = min(24.0 * f, 0.2 * span / (n - 1))
    else:  # two rows, the first along the top (regions numbered row by row)
        cols = -(-n // 2)
        span = _GRID_SPAN * f
        xs = np.linspace(-span / 2.0, span / 2.0, cols)[np.arange(n) % cols]
        ys = np.where(np.arange(n) < cols, -1.0, 1.0) * _GRID_HEIGHT * f / 2.0
        gap = min(span / max(cols - 1, 1), _GRID_HEIGHT * f)
        blob_radius = min(24.0 * f, 0.2 * gap)
    centres = c + np.stack([xs, ys], axis=-1) + rng.uniform(-jitter, jitter, (n, 2))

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
    return RegionalTask(centres, blob_radius, tip, angle, phase, pace)
