"""Synthetic surgical scenes with exact ground truth.

A scene is a canonical tissue texture (bigger than the image) that moves and deforms over time,
with a rigid instrument drawn over it. Everything a stage of the pipeline estimates is known
exactly: where every landmark is in every frame, whether the tool hides it, the tool pose in image
pixels and in tissue coordinates.

Coordinates
-----------
- *Tissue* (canonical) coordinates are the texture's pixel coordinates: x right, y down, origin at
  the top-left pixel's corner, like image coordinates (docs/formats.md).
- Frame ``k`` maps tissue to image by a similarity ``G(k)`` (``tissue_transform``) combined with a
  small smooth deformation. The rendering map runs backwards, image pixel -> tissue point::

      u = B_k(p) = q + d_k(q),   q = G(k)^-1 p,

  where ``d_k`` is a sum of a few plane waves (a few pixels, small gradient, so ``B_k`` is
  invertible). Landmark image positions are ``B_k^-1`` of their tissue positions, found by Newton
  iterations to about 1e-12 px.
- The tool pose is set in tissue coordinates (a cutting stroke across the regions) and mapped to
  the image by ``G(k)`` alone: tip ``G(k) u_tip``, angle ``tissue angle + rotation of G(k)``. The
  tool is rigid: tissue scale does not scale it. Its angle follows docs/formats.md: the angle of the
  vector from the shaft landmarks' centroid to the tip, ``atan2(dy, dx)`` in pixels.

Several demonstrations of one task (``make_demonstrations``) share the task in tissue coordinates
(up to a few pixels and a small time warp) and differ in tissue motion, so the tool path in image
coordinates differs by tens of pixels between them.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from tt_viz.geometry.se2 import apply_transform, invert, wrap_angle
from tt_viz.io.landmarks import Annotation
from tt_viz.io.tracks import Tracks
from tt_viz.synthetic.appearance import Glints, add_glints, make_glints, sensor_noise, vignette
from tt_viz.synthetic.curves import random_stream
from tt_viz.synthetic.deformation import Deformation, make_deformation, render_map, undeform
from tt_viz.synthetic.landmarks import ground_truth, pick_landmarks
from tt_viz.synthetic.scene import (
    DEFORM,
    FLICKER,
    GLINTS,
    MOTION,
    SESSION,
    TASK,
    TEXTURE,
    SceneConfig,
    Variation,
    make_motion,
    make_task,
    motion_ok,
    rotation_of,
)
from tt_viz.synthetic.texture import make_texture
from tt_viz.synthetic.tool import tool_layers, tool_points

Array = NDArray[np.float64]

__all__ = ["SyntheticSession", "make_demonstrations", "make_session"]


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
    tool_angle : shape (T,), true tool angle in (-pi, pi], radians (docs/formats.md convention).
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
    _deformation: Deformation = field(repr=False)
    _gain: Array = field(repr=False)
    _glints: Glints | None = field(repr=False)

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
        q = undeform(self._deformation, uv, self._deformation.amp[k])
        return _map_points(self.tissue_transform[k], q)

    def render_map(self, k: int) -> NDArray[np.float32]:
        """``cv2.remap`` map (H, W, 2) of frame k: texture pixel index (x, y) per image pixel.

        Equal to ``image_to_tissue(k, pixel centres) - 0.5`` (pixel indices count from pixel
        centres) up to float32 rounding.
        """
        k = self._frame(k)
        return render_map(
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
        return self._tool_layers(k, colour=False)[0] >= 128

    def _tool_layers(
        self, k: int, *, colour: bool = True
    ) -> tuple[NDArray[np.uint8], NDArray[np.uint8] | None]:
        """The tool of frame k: coverage alpha (H, W) uint8 and colour (H, W, 3) uint8 (None
        unless ``colour``)."""
        return _rigid_tool(self.config, self.tool_xy[k], self.tool_angle[k], colour=colour)

    def render(self, k: int) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
        """Frame k: RGB image (H, W, 3) uint8 and tool mask (H, W) bool (True = tool)."""
        k = self._frame(k)
        cfg = self.config
        tissue = self.render_tissue(k)
        if self._glints is not None:
            add_glints(tissue, self._glints, self.tissue_transform[k], k, self.n_frames)
        alpha, tool = self._tool_layers(k)
        a = alpha.astype(np.float32)
        a *= np.float32(1.0 / 255.0)
        image = cv2.blendLinear(tissue, tool, 1.0 - a, a)
        shaded = cv2.multiply(
            image,
            vignette(cfg.width, cfg.height, cfg.vignette),
            scale=float(self._gain[k]),
            dtype=cv2.CV_32F,
        )
        if cfg.noise_sigma > 0.0:
            out = cv2.add(shaded, sensor_noise(self.seed, k, cfg), dtype=cv2.CV_8U)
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


def _rigid_tool(
    cfg: SceneConfig, tip: Array, angle: float, *, colour: bool = True
) -> tuple[NDArray[np.uint8], NDArray[np.uint8] | None]:
    """The tool at ``tip`` (2,) and ``angle`` in the image, unscaled (:func:`tool_layers`)."""
    length = float(np.hypot(cfg.width, cfg.height) + 40.0)
    return tool_layers(cfg.tool_width, length, cfg.size, tip, angle, colour=colour)


def frozen_array(a: ArrayLike) -> Array:
    """A read-only contiguous float64 copy (or view) of ``a``."""
    a = np.ascontiguousarray(a, dtype=np.float64)
    a.setflags(write=False)
    return a


def _map_points(T: Array, xy: ArrayLike) -> Array:
    """Points of any shape (..., 2) mapped by one transform (3, 3)."""
    xy = np.asarray(xy, dtype=np.float64)
    return apply_transform(T, xy.reshape(-1, 2)).reshape(xy.shape)


def make_session(
    seed: int,
    *,
    name: str | None = None,
    config: SceneConfig = SceneConfig(),  # noqa: B008 (frozen)
    variation: Variation = Variation(),  # noqa: B008 (frozen)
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
    task = make_task(cfg, variation, random_stream(seed, TASK))

    motion_rng = random_stream(seed, MOTION)
    for _ in range(200):
        G = make_motion(cfg, variation, motion_rng)
        if motion_ok(cfg, G, task):
            break
    else:
        raise RuntimeError(
            "make_session: no tissue motion keeps the landmarks inside the image; "
            "reduce Variation's translation/rotation/scale or raise SceneConfig.texture_scale"
        )
    deformation = make_deformation(cfg, random_stream(seed, DEFORM))
    texture_rng = random_stream(seed, TEXTURE)
    texture = make_texture(cfg, texture_rng)
    texture.setflags(write=False)

    tool_xy = apply_transform(G, task.tip[:, None])[:, 0]
    tool_angle = wrap_angle(task.angle + rotation_of(G))
    tool_pts = tool_points(cfg.shaft_landmarks_px, tool_xy, tool_angle)

    def mask(k: int) -> NDArray[np.bool_]:
        return _rigid_tool(cfg, tool_xy[k], tool_angle[k], colour=False)[0] >= 128

    mask0 = mask(0)
    tissue_uv = pick_landmarks(
        cfg,
        task.region_centres,
        task.blob_radius,
        texture,
        lambda uv: apply_transform(G[0], undeform(deformation, uv, deformation.amp[0])),
        mask0,
        texture_rng,
    )
    q = undeform(deformation, tissue_uv[None], deformation.amp[:, None, :])
    tissue_xy = apply_transform(G, q)  # (T, M, 2)

    annotation, tracks = ground_truth(
        cfg,
        tissue_xy,
        tool_pts,
        lambda k: mask0 if k == 0 else mask(k),
        f"synthetic session {seed}",
    )

    flicker_rng = random_stream(seed, FLICKER)
    gain = 1.0 + cfg.flicker * flicker_rng.uniform(-1.0, 1.0, T)
    glints = make_glints(cfg, random_stream(seed, GLINTS), task.region_centres)

    return SyntheticSession(
        name=name if name is not None else f"synthetic_{seed}",
        config=cfg,
        seed=seed,
        annotation=annotation,
        tracks=tracks,
        tool_xy=frozen_array(tool_xy),
        tool_angle=frozen_array(tool_angle),
        tissue_transform=frozen_array(G),
        tool_xy_tissue=frozen_array(task.tip),
        tool_angle_tissue=frozen_array(task.angle),
        tissue_xy_tissue=frozen_array(tissue_uv),
        region_centres_tissue=frozen_array(task.region_centres),
        stroke_time=frozen_array(task.stroke_time),
        _texture=texture,
        _deformation=deformation,
        _gain=frozen_array(gain),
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
        s = int(np.random.SeedSequence([seed, SESSION, i]).generate_state(1)[0])
        sessions.append(make_session(s, name=f"synthetic_{i:02d}", config=cfg, variation=var))
    return sessions
