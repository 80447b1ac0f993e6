"""A second family of synthetic scenes, built to break the assumptions of tt-viz's own model.

:mod:`tt_viz.synthetic.session` makes scenes the way the model sees the world: the tissue moves by
one similarity (plus a few pixels of smooth waves), the tool is defined in the tissue's global
frame, and every demonstration runs the task at the same pace. Here, with the same image size,
texture, tool, masks, annotation and exact ground truth, four things differ:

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
:mod:`tt_viz.synthetic.session`. Frame ``k`` maps a tissue point ``u`` to the image by::

    p = G(k) q,   q = W_k^-1(v),   v = F_k(u) = u + sum_r h_r(u) [(S_r(k) - I)(u - c_r) + t_r(k)]

- ``F_k`` is the region-local motion: ``c_r`` the region's rest centre, ``t_r(k)`` its shift,
  ``S_r(k) = (1 + b_r(k)) R(phi_r(k))`` its bulge and rotation, ``h_r`` a weight that is 1 on the
  region's *core* (a disc around ``c_r`` holding all its landmarks) and falls smoothly to 0 before
  the next region's core. On a core, ``F_k`` is exactly the similarity
  ``L_r(k): u -> c_r + t_r + S_r (u - c_r)``.
- ``W_k`` is the plane-wave field of :mod:`tt_viz.synthetic.deformation` in its backward form
  (``SceneConfig.deform_px``; 0 by default here, so the cores move exactly by similarities).
- ``G(k) = Z(k) M(k)``: ``M`` the global tissue similarity (as in the own family) and ``Z`` the
  camera zoom about the image centre.

The working region's frame is ``A_w(k) = G(k) L_w(k)`` (``region_transform[:, w]``); the tool tip
is ``A_w(k) (c_w + x(phase_k))`` with ``x`` the task path relative to ``c_w`` (rest tissue units,
``tool_xy_region``), and its angle is ``angle(phase_k) + rotation of A_w(k)`` (the angle of
docs/formats.md: the vector from the shaft landmarks' centroid to the tip, ``atan2(dy, dx)``).

Rendering samples the texture at ``B_k(p) = F_k^-1(W_k(G(k)^-1 p))``: the similarity and wave part
exactly per pixel, the inverse of ``F_k`` by Newton iterations on a coarse grid, interpolated
by cubic splines (within a few thousandths of a pixel of the exact map).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import CubicSpline

from tt_viz.geometry.se2 import apply_transform, invert, wrap_angle
from tt_viz.synthetic.appearance import make_glints
from tt_viz.synthetic.curves import random_stream
from tt_viz.synthetic.deformation import Deformation, make_deformation, render_map, undeform
from tt_viz.synthetic.landmarks import ground_truth, pick_landmarks
from tt_viz.synthetic.regional_motion import (
    LocalMotion,
    make_local_motion,
    make_zoom,
    zoom_transforms,
)
from tt_viz.synthetic.regional_scene import (
    DEFORM,
    DEFORMING_CONFIG,
    FLICKER,
    GLINTS,
    LOCAL,
    MOTION,
    PACES,
    REGIONAL_VARIATION,
    SESSION,
    TASK,
    TEXTURE,
    ZOOM,
    RegionalConfig,
    RegionalTask,
    make_regional_task,
)
from tt_viz.synthetic.scene import (
    Variation,
    inside,
    make_motion,
    region_envelope,
    rotation_of,
    scene_scale,
    texture_centre,
    texture_covers_image,
)
from tt_viz.synthetic.session import SyntheticSession, frozen_array
from tt_viz.synthetic.texture import make_texture
from tt_viz.synthetic.tool import tool_layers, tool_points
from tt_viz.synthetic.writer import write_session

Array = NDArray[np.float64]

__all__ = [
    "RegionalSession",
    "make_deforming_demonstrations",
    "make_regional_demonstrations",
    "make_regional_session",
    "write_regional_session",
]

_GRID_STEP = 6  # px between the nodes where F_k^-1 is solved exactly when rendering


def _zoomed_tool(
    cfg: RegionalConfig, tip: Array, angle: float, scale: float, *, colour: bool = True
) -> tuple[NDArray[np.uint8], NDArray[np.uint8] | None]:
    """The tool's coverage alpha (H, W) and colour (H, W, 3) drawn at ``scale`` (the zoom)."""
    length = float(np.ceil((np.hypot(cfg.width, cfg.height) + 40.0) / (1.0 - cfg.zoom)))
    return tool_layers(cfg.tool_width, length, cfg.size, tip, angle, scale=scale, colour=colour)


def _task_frame(cfg: RegionalConfig, G: Array, A: Array, centres: Array) -> tuple[Array, Array]:
    """The task's frame (T, 3, 3), tissue -> image, and its rest centre (2,) in tissue
    coordinates: the working region's ``A_w`` and centre, or with ``task_frame="tissue"`` the
    global ``G`` and the texture's centre."""
    if cfg.task_frame == "tissue":
        return G, texture_centre(cfg)
    return A[:, cfg.working_region], centres[cfg.working_region]


def _motion_ok(
    cfg: RegionalConfig,
    G: Array,
    A_w: Array,
    c_w: Array,
    A: Array,
    task: RegionalTask,
    zoom: Array,
) -> bool:
    """Tool and region landmarks (with a margin) inside the image; the image inside the texture."""
    f = scene_scale(cfg)
    margin = 20.0 * f
    tip = apply_transform(A_w, (c_w + task.tip_local)[:, None])[:, 0]
    angle = wrap_angle(task.angle_local + rotation_of(A_w))
    tool = tool_points(cfg.shaft_landmarks_px, tip, angle, zoom)
    if not inside(tool, cfg, margin).all():
        return False
    envelope = region_envelope(task.region_centres, task.blob_radius + cfg.deform_px + 2.0)
    if not inside(apply_transform(A, envelope), cfg, margin).all():
        return False
    return texture_covers_image(cfg, G, (cfg.local_shift_px[1] * 1.5 + 4.0) * f + cfg.deform_px)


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
    working_region : index of the region the tool works on; -1 with ``task_frame="tissue"``
        (then ``tool_xy_region`` / ``tool_angle_region`` are relative to the tissue's global
        frame about the texture's centre).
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
    _local: LocalMotion = field(repr=False)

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
        q = undeform(self._deformation, v, self._deformation.amp[k])
        return apply_transform(self.tissue_transform[k], q).reshape(uv.shape)

    def render_map(self, k: int) -> NDArray[np.float32]:
        """``cv2.remap`` map (H, W, 2) of frame k: texture pixel index (x, y) per image pixel.

        ``image_to_tissue(k, pixel centres) - 0.5`` within a few thousandths of a pixel: the
        global part per pixel, the inverse of the local field on a coarse grid, cubic splines
        between.
        """
        k = self._frame(k)
        G, amp = self.tissue_transform[k], self._deformation.amp[k]
        out = render_map(G, self._deformation, amp, self.size)  # W_k(G^-1 p) - 0.5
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

    def _tool_layers(
        self, k: int, *, colour: bool = True
    ) -> tuple[NDArray[np.uint8], NDArray[np.uint8] | None]:
        """The tool of frame k drawn at the camera zoom (its image scales with it)."""
        cfg = self.config
        assert isinstance(cfg, RegionalConfig)
        return _zoomed_tool(
            cfg, self.tool_xy[k], self.tool_angle[k], float(self.zoom[k]), colour=colour
        )


def make_regional_session(
    seed: int,
    *,
    name: str | None = None,
    config: RegionalConfig = RegionalConfig(),  # noqa: B008 (frozen)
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
    f = scene_scale(cfg)
    task = make_regional_task(cfg, variation, random_stream(seed, TASK), pace)

    centres = task.region_centres
    gaps = np.linalg.norm(centres[:, None] - centres[None], axis=-1) + np.diag(np.full(R, np.inf))
    r_in = task.blob_radius + 4.0 * f
    r_out = float(gaps.min()) - r_in - 1.0 * f
    local = make_local_motion(cfg, centres, r_in, r_out, random_stream(seed, LOCAL))
    L = local.similarities()  # (T, R, 3, 3)

    motion_rng, zoom_rng = random_stream(seed, MOTION), random_stream(seed, ZOOM)
    for _ in range(200):
        zoom = make_zoom(cfg, zoom_rng)
        G = zoom_transforms(cfg, zoom) @ make_motion(cfg, variation, motion_rng)
        A = G[:, None] @ L
        if _motion_ok(cfg, G, *_task_frame(cfg, G, A, task.region_centres), A, task, zoom):
            break
    else:
        raise RuntimeError(
            "make_regional_session: no tissue motion keeps the landmarks inside the image; "
            "reduce the variation or the zoom, or raise RegionalConfig.texture_scale"
        )
    deformation: Deformation = make_deformation(cfg, random_stream(seed, DEFORM))
    texture = make_texture(cfg, random_stream(seed, TEXTURE))
    texture.setflags(write=False)
    texture_rng = random_stream(seed, TEXTURE, 1)

    A_w, c_w = _task_frame(cfg, G, A, centres)
    tool_xy = apply_transform(A_w, (c_w + task.tip_local)[:, None])[:, 0]
    tool_angle = wrap_angle(task.angle_local + rotation_of(A_w))
    tool_pts = tool_points(cfg.shaft_landmarks_px, tool_xy, tool_angle, zoom)

    def to_image(uv: Array, k: int) -> Array:
        v = local.forward(uv, k)
        return apply_transform(G[k], undeform(deformation, v, deformation.amp[k]))

    mask0 = _zoomed_tool(cfg, tool_xy[0], tool_angle[0], 1.0, colour=False)[0] >= 128
    tissue_uv = pick_landmarks(
        cfg,
        task.region_centres,
        task.blob_radius,
        texture,
        functools.partial(to_image, k=0),
        mask0,
        texture_rng,
    )
    v = local.forward(np.broadcast_to(tissue_uv, (T, *tissue_uv.shape)))
    q = undeform(deformation, v, deformation.amp[:, None, :])
    tissue_xy = apply_transform(G, q)  # (T, M, 2)

    annotation, tracks = ground_truth(
        cfg,
        tissue_xy,
        tool_pts,
        lambda k: (
            mask0
            if k == 0
            else _zoomed_tool(cfg, tool_xy[k], tool_angle[k], float(zoom[k]), colour=False)[0]
            >= 128
        ),
        f"regional synthetic session {seed}",
    )

    gain = 1.0 + cfg.flicker * random_stream(seed, FLICKER).uniform(-1.0, 1.0, T)
    glints = make_glints(cfg, random_stream(seed, GLINTS), centres)
    rot_g = rotation_of(G)

    return RegionalSession(
        name=name if name is not None else f"regional_{seed}",
        config=cfg,
        seed=seed,
        annotation=annotation,
        tracks=tracks,
        tool_xy=frozen_array(tool_xy),
        tool_angle=frozen_array(tool_angle),
        tissue_transform=frozen_array(G),
        tool_xy_tissue=frozen_array(apply_transform(invert(G), tool_xy[:, None])[:, 0]),
        tool_angle_tissue=frozen_array(wrap_angle(tool_angle - rot_g)),
        tissue_xy_tissue=frozen_array(tissue_uv),
        region_centres_tissue=frozen_array(centres),
        stroke_time=frozen_array(task.phase),
        _texture=texture,
        _deformation=deformation,
        _gain=frozen_array(gain),
        _glints=glints,
        phase=frozen_array(task.phase),
        pace=float(task.pace),
        zoom=frozen_array(zoom),
        working_region=-1 if cfg.task_frame == "tissue" else w,
        region_transform=frozen_array(A),
        tool_xy_region=frozen_array(task.tip_local),
        tool_angle_region=frozen_array(task.angle_local),
        local_shift=frozen_array(local.shift),
        local_rotation=frozen_array(local.rotation),
        local_scale=frozen_array(1.0 + local.bulge),
        _local=local,
    )


def make_regional_demonstrations(
    n_sessions: int = 5,
    *,
    n_frames: int | None = None,
    seed: int = 0,
    config: RegionalConfig | None = None,
    variation: Variation | None = None,
    prefix: str = "regional",
) -> list[RegionalSession]:
    """Several demonstrations of one task, named ``<prefix>_00``, ``<prefix>_01``, ...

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
    rng = random_stream(seed, PACES)
    slot = rng.permutation(n_sessions) + rng.uniform(0.0, 1.0, n_sessions)
    paces = 1.0 + cfg.pace_spread * (2.0 * slot / n_sessions - 1.0)
    sessions = []
    for i in range(n_sessions):
        s = int(np.random.SeedSequence([seed, SESSION, i]).generate_state(1)[0])
        sessions.append(
            make_regional_session(
                s, name=f"{prefix}_{i:02d}", config=cfg, variation=var, pace=float(paces[i])
            )
        )
    return sessions


def make_deforming_demonstrations(
    n_sessions: int = 5, *, n_frames: int | None = None, seed: int = 0
) -> list[RegionalSession]:
    """Demonstrations of the *deforming* family (:data:`DEFORMING_CONFIG`), named
    ``deforming_00``, ...: regions on a 2D layout whose local motion differs from frame to frame
    and between sessions (from frame 0 on), so that any one frame's principal axes are several
    degrees off the tissue's; the tool defined in the tissue's global frame; paces within +-6 %.
    """
    return make_regional_demonstrations(
        n_sessions, n_frames=n_frames, seed=seed, config=DEFORMING_CONFIG, prefix="deforming"
    )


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
