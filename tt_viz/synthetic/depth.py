"""Depth and a camera for the own family's scenes, with exact 3D ground truth.

The 2D scene (:mod:`~tt_viz.synthetic.session`) is left as it is; under it lies a tissue
*surface* in camera space (OpenCV axes, millimetres): a plane that breathes (moves along the
optical axis) and tilts a little over the clip, seen by a still camera with EndoNeRF's focal
length (569.5 px at 640 x 512, scaled with the image). The tool tip hovers at a known height
above the plane along its normal, touching it (height 0) through the middle of the stroke; the
shaft rises towards the camera away from the tip. A depth map is the plane's depth, the tool's
depth on the tool's pixels, and a sprinkling of invalid pixels (as stereo leaves).

Exact ground truth: each tissue landmark's 3D point (its exact pixel on the exact plane), the
plane's normal per frame, and the tip's 3D point and height above the surface.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tt_viz.geometry.camera import Pinhole
from tt_viz.synthetic.curves import random_stream, smooth_curve
from tt_viz.synthetic.scene import scene_scale
from tt_viz.synthetic.session import SyntheticSession

Array = NDArray[np.float64]

ENDONERF_FOCAL = 569.46820041
"""EndoNeRF's focal length at 640 x 512, pixels (its point-cloud script's ``hwf``)."""

DEPTH_STREAM = 9  # the random stream of the depth scene (the 2D scene uses 1..8)

__all__ = ["ENDONERF_FOCAL", "DepthConfig", "SceneDepth", "scene_depth"]


@dataclass(frozen=True)
class DepthConfig:
    """The 3D scene's settings (millimetres, degrees, pixels).

    Attributes
    ----------
    distance_mm : the plane's depth on the optical axis.
    breathing_mm : amplitude of its periodic motion along the axis.
    tilt_deg : the plane's mean tilt about the camera's x and y axes.
    tilt_drift_deg : largest change of each tilt over the clip.
    hover_mm : the tip's height above the surface at the stroke's ends (0 in its middle).
    contact_span : the middle share of the stroke time where the tip touches (height 0).
    shaft_rise : how much nearer the camera the shaft gets per pixel from the tip, mm / px.
    invalid_fraction : share of pixels with no depth (stored 0), drawn at random per frame.
    """

    distance_mm: float = 80.0
    breathing_mm: float = 1.5
    tilt_deg: tuple[float, float] = (25.0, -10.0)
    tilt_drift_deg: float = 4.0
    hover_mm: float = 8.0
    contact_span: float = 0.3
    shaft_rise: float = 0.04
    invalid_fraction: float = 0.01

    def __post_init__(self) -> None:
        checks = [
            (self.distance_mm > 10.0 * max(self.breathing_mm, 0.1), "distance_mm > 10 breathing"),
            (
                max(abs(self.tilt_deg[0]), abs(self.tilt_deg[1])) + self.tilt_drift_deg < 50.0,
                "tilts within 50°",
            ),
            (self.hover_mm >= 0.0 and self.shaft_rise >= 0.0, "non-negative hover and rise"),
            (0.0 <= self.contact_span < 1.0, "0 <= contact_span < 1"),
            (0.0 <= self.invalid_fraction < 0.5, "0 <= invalid_fraction < 0.5"),
        ]
        for ok, what in checks:
            if not ok:
                raise ValueError(f"DepthConfig: expected {what}; got {self!r}")


def _rotation_xy(ax: Array, ay: Array) -> Array:
    """Rotations (T, 3, 3) about x by ``ax`` then about y by ``ay`` (radians)."""
    cx, sx, cy, sy = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay)
    one, zero = np.ones_like(ax), np.zeros_like(ax)
    rx = np.stack([one, zero, zero, zero, cx, -sx, zero, sx, cx], -1).reshape(-1, 3, 3)
    ry = np.stack([cy, zero, sy, zero, one, zero, -sy, zero, cy], -1).reshape(-1, 3, 3)
    return ry @ rx


@dataclass(frozen=True, eq=False)
class SceneDepth:
    """The 3D scene of one synthetic session (see the module docstring).

    Attributes
    ----------
    session : the 2D session it lies under.
    camera : the still camera's intrinsics (camera space = world: the pose is the identity).
    normal : shape (T, 3), the plane's unit normal per frame, towards the camera.
    offset : shape (T,), ``normal . X`` of the plane's points (the plane is ``n . X = offset``).
    tip_height : shape (T,), the tip's height above the plane along the normal, mm.
    config : the settings.
    """

    session: SyntheticSession
    camera: Pinhole
    normal: Array
    offset: Array
    tip_height: Array
    config: DepthConfig

    @property
    def n_frames(self) -> int:
        return self.session.n_frames

    def tissue_depth_at(self, k: int, xy: ArrayLike) -> Array:
        """Exact depth (z) of the plane at pixel coordinates ``xy`` (..., 2) in frame k."""
        rays = self.camera.rays(xy)
        return self.offset[k] / (rays @ self.normal[k])

    def tissue_points(self, k: int, xy: ArrayLike) -> Array:
        """Exact camera-space points (..., 3) of the plane seen at ``xy`` (..., 2) in frame k."""
        return self.camera.back_project(xy, self.tissue_depth_at(k, xy))

    def landmarks_3d(self) -> Array:
        """Exact 3D points (T, N, 3) of every landmark's *tissue* position (tool landmarks
        included: the plane point under their pixel)."""
        xy = self.session.tracks.xy
        return np.stack([self.tissue_points(k, xy[k]) for k in range(self.n_frames)])

    def tip_3d(self) -> Array:
        """Exact tool tip (T, 3) in camera space: on its pixel's ray, ``tip_height`` above."""
        rays = self.camera.rays(self.session.tool_xy)  # (T, 3)
        z = (self.offset + self.tip_height) / np.einsum("ti,ti->t", rays, self.normal)
        return rays * z[:, None]

    def depth(self, k: int, tool_mask: NDArray[np.bool_] | None = None) -> NDArray[np.float32]:
        """Frame k's depth map (H, W) float32, mm, NaN where invalid: the plane, the tool on
        its pixels (``tool_mask``, default the session's), random invalid pixels."""
        cam = self.camera
        centres = cam.pixel_centres()
        z = self.tissue_depth_at(k, centres)
        mask = self.session.tool_mask(k) if tool_mask is None else tool_mask
        tip = self.session.tool_xy[k]
        a = self.session.tool_angle[k]
        back = -np.array([np.cos(a), np.sin(a)])
        along = (centres - tip) @ back  # px from the tip towards the shaft
        z_tip = float(self.tip_3d()[k, 2])
        z_tool = z_tip - self.config.shaft_rise * along
        z = np.where(mask, np.minimum(z_tool, z), z)
        f = self.config.invalid_fraction
        if f > 0:
            rng = random_stream(self.session.seed, DEPTH_STREAM, 1, k)
            z = np.where(rng.uniform(size=z.shape) < f, np.nan, z)
        return z.astype(np.float32)

    def iter_depth(self) -> Iterator[NDArray[np.float32]]:
        """Every frame's depth map (H, W) in order, one at a time."""
        for k in range(self.n_frames):
            yield self.depth(k)

    def bounds(self) -> tuple[Array, Array]:
        """Per-frame (near, far) depth bounds (T,), mm: the plane's depth range over the image
        corners, the tip's depth included."""
        cam = self.camera
        corners = np.array(
            [[0.0, 0.0], [cam.width, 0.0], [0.0, cam.height], [cam.width, cam.height]]
        )
        zc = np.stack([self.tissue_depth_at(k, corners) for k in range(self.n_frames)])
        tip = self.tip_3d()[:, 2]
        return np.minimum(zc.min(axis=1), tip), zc.max(axis=1)


def scene_depth(session: SyntheticSession, config: DepthConfig | None = None) -> SceneDepth:
    """The 3D scene under ``session``, deterministic from its seed (the 2D scene unchanged)."""
    cfg = config if config is not None else DepthConfig()
    sc = session.config
    f = ENDONERF_FOCAL * scene_scale(sc)
    camera = Pinhole(f, f, sc.width / 2.0, sc.height / 2.0, sc.width, sc.height)
    T = session.n_frames
    rng = random_stream(session.seed, DEPTH_STREAM)
    t = np.linspace(0.0, 1.0, T)
    drift = np.deg2rad(cfg.tilt_drift_deg)
    ax = np.deg2rad(cfg.tilt_deg[0]) + drift * smooth_curve(rng, t)
    ay = np.deg2rad(cfg.tilt_deg[1]) + drift * smooth_curve(rng, t)
    normal = _rotation_xy(ax, ay) @ np.array([0.0, 0.0, -1.0])
    cycles = rng.uniform(1.5, 3.0)
    phase = rng.uniform(0.0, 2.0 * np.pi)
    z0 = cfg.distance_mm + cfg.breathing_mm * np.sin(2.0 * np.pi * cycles * t + phase)
    offset = normal[:, 2] * z0  # the plane passes through (0, 0, z0)
    tau = np.asarray(session.stroke_time, dtype=np.float64)
    half = cfg.contact_span / 2.0
    ramp = np.clip((np.abs(tau - 0.5) - half) / max(0.5 - half, 1e-9), 0.0, 1.0)
    height = cfg.hover_mm * ramp**2
    return SceneDepth(session, camera, normal, offset, height, cfg)
