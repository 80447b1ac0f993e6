"""Real tissue texture under known motion: tracking sequences with exact ground truth.

A real endoscopic frame (the *base*) is warped by a known smooth non-rigid motion and then made
harder, one effect at a time: global and local illumination change, specular highlights that move
with the light rather than with the tissue, blur and haze, a composited tool with its exact mask,
sensor noise. Every sequence knows where each tracked point is in every frame, so a point tracker
can be scored on real texture, which the procedural texture of :mod:`tt_viz.synthetic.texture`
is not.

Coordinates
-----------
Pixels with x right, y down, origin at the top-left pixel's corner (DESIGN.md), for the base frame
and the rendered frames alike. Frame ``k`` is rendered through its *backward map*
(image point ``p`` -> base point ``u``)::

    u = B_k(p) = q + d_k(q),   q = G_k^-1 p,

where ``G_k`` is a similarity (base -> image: translation, rotation and zoom about the image
centre) and ``d_k`` is a sum of Gaussian radial basis functions centred on a jittered grid of base
points, with displacements that vary smoothly in time. ``d_k`` is scaled so that its gradient
stays well below 1, so ``B_k`` is one-to-one. ``cv2.remap`` samples the base at
``B_k(pixel centre) - 0.5`` (its indices count from pixel centres); a point's ground truth in frame
``k`` is ``B_k^-1`` of its base position, found by Newton iterations with the analytic Jacobian.

Rendering order (what light does, then what the camera does): tissue albedo (the remapped base)
x illumination (global gain and bias, a moving soft light and vignette), + specular highlights,
then the tool composited in front (lit by the same light), haze (a whitish veil between the camera
and the scene), blur (defocus, then motion blur along the image motion), sensor noise, rounding to
8 bits. The tool mask is the tool's exact coverage (alpha >= 1/2) before blur.

Each effect draws from its own random stream, so switching one knob leaves the others unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from tt_viz.synthetic.appearance import noise_table
from tt_viz.synthetic.curves import frame_curves, random_stream
from tt_viz.synthetic.real_appearance import (
    Appearance,
    add_highlights,
    haze,
    illumination,
    make_appearance,
    motion_kernel,
)
from tt_viz.synthetic.real_config import NOISE, SECOND_TOOL, TOOL, WarpConfig
from tt_viz.synthetic.real_warp import TissueWarp, affine_points, make_warp
from tt_viz.synthetic.tool import tool_layers

Array = NDArray[np.float64]

__all__ = ["BODY_POINTS", "TOOL_LANDMARKS", "Instrument", "WarpedSequence", "make_sequence"]


@dataclass(frozen=True, eq=False)
class Instrument:
    """An instrument's rigid motion in the image, and where points fixed on it are.

    Attributes
    ----------
    tip : shape (T, 2), the tip in the image, px.
    angle : shape (T,), the direction from the shaft to the tip, ``atan2(dy, dx)``, radians.
    width : the shaft's diameter, px.

    The instrument's own frame has ``a`` along the axis (tip at 0, the shaft at ``a < 0``) and
    ``b`` across it (:mod:`tt_viz.synthetic.tool`): a point at ``(a, b)`` is at
    ``tip + R(angle) (a, b)`` in the image.
    """

    tip: Array
    angle: Array
    width: float

    @property
    def n_frames(self) -> int:
        return int(self.tip.shape[0])

    def points(self, offsets: ArrayLike) -> Array:
        """Image positions (T, M, 2) of points fixed on the instrument at ``offsets`` (M, 2),
        ``(a, b)`` in its own frame, px."""
        o = np.asarray(offsets, np.float64).reshape(-1, 2)
        c, s = np.cos(self.angle)[:, None], np.sin(self.angle)[:, None]
        x = self.tip[:, None, 0] + c * o[:, 0] - s * o[:, 1]
        y = self.tip[:, None, 1] + s * o[:, 0] + c * o[:, 1]
        return np.stack([x, y], axis=-1)

    def alpha(self, k: int, size: tuple[int, int]) -> NDArray[np.uint8]:
        """Its coverage (H, W) uint8 in frame ``k`` (the mask is ``alpha >= 128``)."""
        return tool_layers(self.width, _length(size), size, self.tip[k], float(self.angle[k]),
                           colour=False)[0]  # fmt: skip


#: Where a user places the tool landmarks on an instrument 44 px wide (scaled with the width),
#: ``(a, b)`` in its frame: the tip, and two points on the shaft axis 60 and 120 px behind it
#: (as the synthetic sessions' ``tool_tip`` and ``tool_shaft`` landmarks).
TOOL_LANDMARKS = ((0.0, 0.0), (-60.0, 0.0), (-120.0, 0.0))
#: Points on an instrument's body a user might label as tissue (wrong role), for a 44 px wide
#: instrument: on a jaw, the clevis pin, the plain shaft (an edge across, little along) and a
#: dark ring.
BODY_POINTS = ((-20.0, 5.0), (-45.0, 0.0), (-90.0, 10.0), (-111.0, 0.0))


def _length(size: tuple[int, int]) -> float:
    """The sprite's length behind the tip: long enough to leave any image of ``size``."""
    return float(np.hypot(*size) + 40.0)


def _make_tool(cfg: WarpConfig, size: tuple[int, int], seed: int) -> Instrument:
    """The instrument: entering from a lower corner (its trocar below the image), sweeping
    across (``tool_path`` ``"sweep"``), or crossing one part of the tissue and leaving
    (``"pass"``)."""
    width, height = size
    T = cfg.n_frames
    rng = random_stream(seed, TOOL)
    side = rng.choice([-1.0, 1.0])  # +1: from the lower right
    port = np.array([width / 2.0 + side * (0.5 * width + 90.0), height + 70.0])
    start = np.array([width / 2.0 + side * 0.3 * width, 0.75 * height]) + rng.uniform(-15, 15, 2)
    end = np.array([width / 2.0 - side * 0.28 * width, 0.32 * height]) + rng.uniform(-20, 20, 2)
    t = np.arange(T) / max(T - 1, 1)
    if cfg.tool_path == "pass":
        # In along the trocar's line to a point near the middle, a while there, out again.
        end = np.array([width / 2.0 - side * 0.05 * width, 0.4 * height]) + rng.uniform(-20, 20, 2)
        f = (height + 40.0 - end[1]) / (port[1] - end[1])
        start = end + f * (port - end)  # the tip below the image: the tool out of view
        s = _smoothstep((t - 0.05) / 0.2) * (1.0 - _smoothstep((t - 0.45) / 0.17))
    else:
        s = 0.5 - 0.5 * np.cos(2.0 * np.pi * cfg.tool_speed * t)  # in and out again
    tip = start + s[:, None] * (end - start)
    tip += 8.0 * frame_curves(rng, T, 2, cfg.pace * cfg.tool_speed)
    d = tip - port
    wobble = np.deg2rad(4.0) * frame_curves(rng, T, 1, cfg.pace * cfg.tool_speed)[:, 0]
    return Instrument(tip=tip, angle=np.arctan2(d[:, 1], d[:, 0]) + wobble, width=cfg.tool_width)


def _make_second_tool(cfg: WarpConfig, size: tuple[int, int], seed: int) -> Instrument:
    """A second instrument with a motion of its own: entering from above (its trocar above the
    image), its tip sweeping over the upper half at a pace of its own."""
    width, height = size
    T = cfg.n_frames
    rng = random_stream(seed, SECOND_TOOL)
    side = rng.choice([-1.0, 1.0])
    port = np.array([width / 2.0 + side * (0.35 * width), -80.0])
    start = np.array([width / 2.0 + side * 0.1 * width, 0.3 * height]) + rng.uniform(-15, 15, 2)
    end = np.array([width / 2.0 - side * 0.25 * width, 0.45 * height]) + rng.uniform(-15, 15, 2)
    t = np.arange(T) / max(T - 1, 1)
    cycles = cfg.tool_speed * rng.uniform(0.7, 0.9)
    s = 0.5 - 0.5 * np.cos(2.0 * np.pi * cycles * t)
    tip = start + s[:, None] * (end - start) + 8.0 * frame_curves(rng, T, 2, cfg.pace)
    d = tip - port
    wobble = np.deg2rad(6.0) * frame_curves(rng, T, 1, cfg.pace)[:, 0]
    width2 = float(np.clip(0.8 * cfg.tool_width, 16.0, 96.0))
    return Instrument(tip=tip, angle=np.arctan2(d[:, 1], d[:, 0]) + wobble, width=width2)


def _smoothstep(x: Array) -> Array:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


# ---------------------------------------------------------------------- points
def _specular_mask(base: NDArray[np.uint8]) -> NDArray[np.bool_]:
    """The base frame's own highlights (bright, low-saturation pixels), dilated by 6 px."""
    hsv = cv2.cvtColor(base, cv2.COLOR_RGB2HSV)
    spec = ((hsv[..., 2] >= 230) & (hsv[..., 1] <= 70)).astype(np.uint8)
    return cv2.dilate(spec, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (13, 13))) > 0


def _pick_points(
    base: NDArray[np.uint8],
    warp: TissueWarp,
    first_mask: NDArray[np.bool_],
    n_points: int,
    *,
    base_margin: float = 24.0,
    image_margin: float = 12.0,
) -> Array:
    """``n_points`` well-textured base points (N, 2), spread out, that stay inside the image.

    Candidates: Shi-Tomasi corners of the base (``goodFeaturesToTrack``, 8 px apart) at least
    ``base_margin`` px inside the base frame and off its own specular highlights; kept if their
    ground truth stays ``image_margin`` px inside the image in every frame and off the tool (with
    a 6 px margin) in frame 0. Among the best-scored ``4 n_points`` of those, farthest-point
    sampling from the best one spreads them out.
    """
    h, w = base.shape[:2]
    grey = cv2.cvtColor(base, cv2.COLOR_RGB2GRAY)
    allowed = np.zeros((h, w), np.uint8)
    m = int(np.ceil(base_margin))
    allowed[m : h - m, m : w - m] = 255
    allowed[_specular_mask(base)] = 0
    corners = cv2.goodFeaturesToTrack(
        grey, maxCorners=4000, qualityLevel=0.005, minDistance=8, mask=allowed, blockSize=7
    )
    if corners is None:
        raise RuntimeError("make_sequence: the base frame has no textured points")
    cand = corners.reshape(-1, 2).astype(np.float64) + 0.5  # pixel centres, corner convention
    near_tool = cv2.dilate(first_mask.astype(np.uint8), np.ones((13, 13), np.uint8)) > 0
    lo, hi = image_margin, np.array([warp.size[0], warp.size[1]]) - image_margin
    pool = np.empty((0, 2))
    # goodFeaturesToTrack sorts by score, best first: try the best few hundred before the rest.
    for chunk in (cand[: 20 * n_points], cand[20 * n_points :]):
        if len(pool) >= 4 * n_points or not len(chunk):
            break
        traj = warp.forward(None, chunk)  # (T, C, 2)
        inside = ((traj >= lo) & (traj <= hi)).all(axis=(0, 2))
        px = np.clip(np.floor(traj[0]).astype(int), 0, [w - 1, h - 1])
        keep = inside & ~near_tool[px[:, 1], px[:, 0]]
        pool = np.concatenate([pool, chunk[keep]])[: 4 * n_points]
    if len(pool) < n_points:
        raise RuntimeError(
            f"make_sequence: only {len(pool)} textured points stay inside the image over the "
            f"motion, {n_points} asked for (less motion or fewer points)"
        )
    chosen = [0]
    dist = np.linalg.norm(pool - pool[0], axis=-1)
    for _ in range(n_points - 1):
        j = int(np.argmax(dist))
        chosen.append(j)
        dist = np.minimum(dist, np.linalg.norm(pool - pool[j], axis=-1))
    return pool[chosen]


# ---------------------------------------------------------------------- sequences
@dataclass(frozen=True, eq=False)
class WarpedSequence:
    """A rendered sequence of a real base frame under known motion, with exact ground truth.

    Attributes
    ----------
    name : the sequence's name, e.g. ``"motion"``.
    config : the settings it was made with.
    seed : the seed every random draw came from.
    frames : shape (T, H, W, 3) uint8, RGB.
    masks : shape (T, H, W) bool, the tool's pixels (all False without a tool).
    points : shape (T, N, 2), exact positions of the tracked points, px (corner convention).
    visible : shape (T, N) bool, inside the image and not under the tool mask.
    query_xy : shape (N, 2), ``points[0]``: where a tracker starts.
    base : shape (H, W, 3) uint8, the base frame.
    base_xy : shape (N, 2), the points on the base frame, px.
    warp : the motion (backward maps and their inverse).
    tool_xy : shape (T, 2), the tool tip in the image, px (NaN without a tool).
    tool_angle : shape (T,), the tool's angle (shaft -> tip, ``atan2(dy, dx)``), radians (NaN
        without a tool).
    highlight_xy : shape (T, K, 2), centres of the specular highlights, px.
    instruments : the instruments drawn (none, the tool, or the tool and a second one), the first
        in front; :meth:`on_instrument` gives the exact tracks of points fixed on one.
    """

    name: str
    config: WarpConfig
    seed: int
    frames: NDArray[np.uint8] = field(repr=False)
    masks: NDArray[np.bool_] = field(repr=False)
    points: Array = field(repr=False)
    visible: NDArray[np.bool_] = field(repr=False)
    query_xy: Array = field(repr=False)
    base: NDArray[np.uint8] = field(repr=False)
    base_xy: Array = field(repr=False)
    warp: TissueWarp = field(repr=False)
    tool_xy: Array = field(repr=False)
    tool_angle: Array = field(repr=False)
    highlight_xy: Array = field(repr=False)
    instruments: tuple[Instrument, ...] = field(default=(), repr=False)

    @property
    def n_frames(self) -> int:
        return int(self.frames.shape[0])

    def on_instrument(
        self, which: int, offsets: ArrayLike, *, scaled: bool = True
    ) -> tuple[Array, NDArray[np.bool_]]:
        """Exact tracks of points fixed on instrument ``which`` (0: the tool, 1: the second one).

        Parameters
        ----------
        which : the instrument's index in :attr:`instruments`.
        offsets : shape (M, 2), the points ``(a, b)`` in the instrument's frame, px, for an
            instrument 44 px wide (e.g. :data:`TOOL_LANDMARKS`, :data:`BODY_POINTS`).
        scaled : scale ``offsets`` with the instrument's width (``width / 44``).

        Returns
        -------
        points : shape (T, M, 2), px.
        visible : shape (T, M), inside the image and not behind an instrument drawn in front
            of this one (at the point's pixel, as the tissue points' visibility).
        """
        inst = self.instruments[which]
        o = np.asarray(offsets, np.float64).reshape(-1, 2)
        if scaled:
            o = o * (inst.width / 44.0)
        pts = inst.points(o)
        width, height = self.size
        px = np.floor(pts).astype(np.intp)
        inside = (px[..., 0] >= 0) & (px[..., 0] < width) & (px[..., 1] >= 0)
        inside &= px[..., 1] < height
        pxc = np.clip(px, 0, [width - 1, height - 1])
        visible = inside.copy()
        for front in self.instruments[:which]:
            for k in range(self.n_frames):
                a = front.alpha(k, self.size)
                visible[k] &= a[pxc[k, :, 1], pxc[k, :, 0]] < 128
        return pts, visible

    @property
    def size(self) -> tuple[int, int]:
        """Image size ``(width, height)``."""
        return int(self.frames.shape[2]), int(self.frames.shape[1])


def _render(
    base: NDArray[np.uint8],
    cfg: WarpConfig,
    warp: TissueWarp,
    app: Appearance,
    tools: tuple[Instrument, ...],
    k: int,
    seed: int,
) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
    """Frame k: RGB (H, W, 3) uint8 and tool mask (H, W) bool."""
    size = warp.size
    width, height = size
    mx, my = warp.remap_xy(k)
    tissue = cv2.remap(
        base, mx, my, interpolation=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT_101
    )
    mask = np.zeros((height, width), bool)
    lit = cfg.gain_pct > 0 or cfg.bias > 0 or cfg.light > 0 or cfg.vignette > 0
    effects = lit or cfg.highlights or bool(tools) or cfg.haze > 0
    effects = effects or cfg.blur_sigma > 0 or cfg.motion_blur > 0 or cfg.noise_sigma > 0
    if not effects:
        return tissue, mask
    img = tissue.astype(np.float32)
    light = illumination(cfg, app, k, size) if lit else None
    if light is not None:
        img *= light[..., None]
        img += np.float32(app.bias[k])
    if cfg.highlights:
        add_highlights(img, app, k)
        np.minimum(img, 255.0, out=img)
    for tool in reversed(tools):  # the first instrument last: in front
        alpha, rgb = tool_layers(tool.width, _length(size), size, tool.tip[k], float(tool.angle[k]))
        mask |= alpha >= 128
        a = alpha.astype(np.float32) * np.float32(1.0 / 255.0)
        t = rgb.astype(np.float32)
        if light is not None:
            t *= light[..., None]
            t += np.float32(app.bias[k])
        img += a[..., None] * (t - img)
    if cfg.haze > 0:
        veil = haze(app, k, size)[..., None]
        img += veil * (np.array([236.0, 232.0, 230.0], np.float32) - img)
    if app.blur[k] > 0.3:
        img = cv2.GaussianBlur(img, (0, 0), float(app.blur[k]), borderType=cv2.BORDER_REFLECT)
    if cfg.motion_blur > 0:
        c = np.array([[width / 2.0, height / 2.0]])
        prev, nxt = max(k - 1, 0), min(k + 1, cfg.n_frames - 1)
        if nxt > prev:
            v = (affine_points(warp.similarity[nxt], c) - affine_points(warp.similarity[prev], c))[
                0
            ]
            kernel = motion_kernel(cfg.motion_blur * v / (nxt - prev))
            if kernel is not None:
                img = cv2.filter2D(img, -1, kernel, borderType=cv2.BORDER_REFLECT)
    if cfg.noise_sigma > 0:
        raw = random_stream(seed, NOISE + 16 * (k + 1)).integers(0, 256, img.shape, dtype=np.uint8)
        img += cv2.LUT(raw, noise_table(float(cfg.noise_sigma)))
    np.clip(img, 0.0, 255.0, out=img)
    return np.rint(img).astype(np.uint8), mask


def make_sequence(
    base: ArrayLike,
    config: WarpConfig = WarpConfig(),  # noqa: B008 (frozen)
    *,
    n_points: int = 30,
    seed: int = 0,
    name: str = "warped",
) -> WarpedSequence:
    """Warp a real frame by a known motion, add the configured effects, track points exactly.

    Parameters
    ----------
    base : shape (H, W, 3) uint8, RGB: the real frame (e.g. :func:`bundled_frame`).
    config : the motion and the effects.
    n_points : points to track: textured, spread out, off the base's own highlights, inside the
        image throughout and visible in frame 0.
    seed : non-negative integer; every random draw follows from it.
    name : the sequence's name.

    Returns
    -------
    WarpedSequence
        Frames, masks and ground truth; ``points[k]`` is exact to about 1e-10 px (Newton
        inversion of the backward map).

    Raises
    ------
    ValueError
        For a base that is not (H, W, 3) uint8, a negative seed or ``n_points < 1``.
    RuntimeError
        If fewer than ``n_points`` suitable points exist (too much motion for the frame).
    """
    base = np.ascontiguousarray(base)
    if base.ndim != 3 or base.shape[2] != 3 or base.dtype != np.uint8:
        raise ValueError(f"Expected base of shape (H, W, 3) uint8, got {base.shape} {base.dtype}")
    if not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"Expected a non-negative integer seed, got {seed!r}")
    if n_points < 1:
        raise ValueError(f"Expected n_points >= 1, got {n_points}")
    seed = int(seed)
    cfg = config
    T = cfg.n_frames
    size = (base.shape[1], base.shape[0])
    warp = make_warp(cfg, size, seed)
    app = make_appearance(cfg, size, seed)
    tools: tuple[Instrument, ...] = ()
    if cfg.tool:
        tools = (_make_tool(cfg, size, seed),)
    if cfg.second_tool:
        tools = (*tools, _make_second_tool(cfg, size, seed))
    tool = tools[0] if cfg.tool else None

    frames = np.empty((T, base.shape[0], base.shape[1], 3), np.uint8)
    masks = np.empty((T, base.shape[0], base.shape[1]), bool)
    for k in range(T):
        frames[k], masks[k] = _render(base, cfg, warp, app, tools, k, seed)

    base_xy = _pick_points(base, warp, masks[0], n_points)
    points = warp.forward(None, base_xy)
    px = np.floor(points).astype(int)
    inside = (px[..., 0] >= 0) & (px[..., 0] < size[0]) & (px[..., 1] >= 0) & (px[..., 1] < size[1])
    pxc = np.clip(px, 0, [size[0] - 1, size[1] - 1])
    covered = masks[np.arange(T)[:, None], pxc[..., 1], pxc[..., 0]]
    visible = inside & ~covered

    nan = np.full(T, np.nan)
    frozen = [frames, masks, points, visible, base_xy]
    for a in frozen:
        a.setflags(write=False)
    query = points[0].copy()
    query.setflags(write=False)
    return WarpedSequence(
        name=name,
        config=cfg,
        seed=seed,
        frames=frames,
        masks=masks,
        points=points,
        visible=visible,
        query_xy=query,
        base=base,
        base_xy=base_xy,
        warp=warp,
        tool_xy=tool.tip if tool is not None else np.stack([nan, nan], -1),
        tool_angle=tool.angle if tool is not None else nan,
        highlight_xy=app.highlight_xy,
        instruments=tools,
    )
