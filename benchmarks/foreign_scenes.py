"""Foreign scenes: surgical-like sessions from a generator that shares none of tt-viz's code.

Run by hand: ``python benchmarks/foreign_scenes.py --out DIR [--sessions 5] [--seed 0]
[--frames 156]`` writes ``DIR/s0`` ... (EndoNeRF-style session folders that ``tt-viz run``
reads). ``benchmarks/bench_foreign.py`` uses it; ``tests/test_foreign_scenes.py`` checks it.

Written from a description of the scenes (issue 21), with numpy, scipy and OpenCV only, and
deliberately without reading ``tt_viz.synthetic``, so that it does not share its assumptions:

- **Tissue coordinates** ``u`` (px, origin at the image centre at rest). The tissue is a
  procedural texture (multi-scale smoothed noise, blobs, vessel-like lines, colour) larger than
  any view of it. Frame ``k`` shows the tissue through the forward map ``x = S_k(u + B_k(u))``:
  ``B_k`` a sum of 8 Gaussian-RBF displacement bumps in tissue coordinates (radius 40-100 px,
  a few px to ~10 px: a small static part per session, a pulsation in whole cycles over the
  session, per-frame jitter; centres drifting and jittering; present at frame 0 too; gradient
  below 0.5, so the map is invertible), ``S_k(v) = s_k R(theta_k) v + c_k`` a similarity
  (rotation within +-15 deg, scale 0.9-1.1, translation drifting by tens of px; smooth in
  time). Frames are rendered by backward mapping: ``v = S_k^-1(x)``, then ``u = v - B_k(u)``
  by fixed-point iterations (on a 4 px grid, interpolated bilinearly), sampled with
  ``cv2.remap``; mild sensor noise and brightness flicker on top.
- **Landmarks**: 4 expert regions of 6 tissue points each, region centres at the corners of a
  ~220 x 130 px quadrilateral (tilted, jittered per session), each region's points centred on
  its centre: only moderately anisotropic, so the per-frame PCA of the region means turns with
  the bumps by a few degrees (more in a single frame than on a session's average, since the
  bumps pulsate). Their image positions are the forward map of their tissue coordinates.
- **Tool**: defined in tissue coordinates, without the bumps: a tip stroke (a cubic spline of
  the phase, plus a slow per-session deviation of ~5 px) and a shaft angle relative to the
  tissue (a spline, plus ~2 deg); its image pose is ``S_k`` applied to it (tip through
  ``S_k``, angle + ``theta_k``). The session's phase is ``t (1 + d)`` for normalised time
  ``t``, ``d`` uniform in +-6 % (the task is defined on phase [0, 1.06]). Rendered as an
  opaque metallic shaft (40 px wide) entering from the image border with a tapered jaw at the
  tip; ``masks/`` hold 255 on it. Tool landmarks: ``tool_tip`` and ``tool_shaft_0`` /
  ``tool_shaft_1`` on the shaft axis, 60 and 120 px behind the tip. Tissue points the tool
  covers (within 2 px) are not visible; their xy is still the true position.

A session folder holds ``images/000000.png``..., ``masks/000000.png``..., ``landmarks.json``
(frame 0), ``tracks.npz`` (ground truth: xy, visible, ids in landmarks.json order) and
``truth.npz`` (per frame: ``rotation`` rad, ``scale``, ``translation`` (the image position of
the tissue origin), ``phase``; ``pace`` d; the tool's pose in tissue coordinates
``tool_tip_tissue`` / ``tool_angle_tissue`` and in the image ``tool_tip_image`` /
``tool_angle_image``; ``tissue_xy`` the tissue coordinates of the tissue landmarks; the bumps).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np
from scipy.interpolate import CubicSpline

Array = np.ndarray

WIDTH, HEIGHT = 640, 512
N_FRAMES = 156
TEXTURE_SIDE = 1400  # tissue texture (px); its centre is the tissue origin
MAX_PACE = 0.06
N_BUMPS = 8
N_REGIONS, POINTS_PER_REGION = 4, 6
SHAFT_WIDTH, JAW_LENGTH, TIP_WIDTH = 40.0, 36.0, 12.0
SHAFT_POINTS = (60.0, 120.0)  # tool_shaft_0, tool_shaft_1: px behind the tip on the axis
HIDE_MARGIN = 2  # px: a tissue point this close to the tool is hidden
GRID_STEP = 4  # px: the backward map is solved on this grid, then interpolated
NOISE_STD = 2.0  # sensor noise, grey levels
FIXED_POINT_ITERATIONS = 12

# The task in tissue coordinates, on phase [0, 1.06]: tip control points (px) and the shaft
# angle (deg, the direction from the shaft to the tip) relative to the tissue.
TASK_PHASE = np.linspace(0.0, 1.0 + MAX_PACE, 7)
TASK_TIP = np.array(
    [[-40.0, -110.0], [-15.0, -72.0], [-38.0, -25.0], [0.0, 5.0], [38.0, -12.0], [55.0, 10.0],
     [62.0, 22.0]]
)  # fmt: skip
TASK_ANGLE_DEG = np.array([-92.0, -88.0, -100.0, -94.0, -108.0, -102.0, -106.0])
# Region centres (tissue px) at rest: corners of a ~220 x 130 px quadrilateral, listed so that
# the later regions lie along +x (region_0 top-left, region_1 bottom-left, region_2 top-right,
# region_3 bottom-right); tilted by LAYOUT_TILT_DEG.
LAYOUT = np.array([[-112.0, -60.0], [-102.0, 68.0], [106.0, -70.0], [118.0, 62.0]])
LAYOUT_TILT_DEG = 8.0
LAYOUT_SHIFT = np.array([-5.0, 10.0])
LAYOUT_JITTER = 1.5  # px per corner and session
TIP_JITTER, ANGLE_JITTER_DEG = 5.0, 2.0  # per-session deviation from the task (std)


def rotation(theta: Array | float) -> Array:
    """Rotation matrices (..., 2, 2) for angles (...) in radians."""
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def wrap(a: Array | float) -> Array:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def smooth(
    rng: np.random.Generator,
    t: Array,
    shape: tuple[int, ...] = (),
    modes: int = 4,
    cycles: float = 0.5,
) -> Array:
    """A smooth random function of normalised time ``t`` (T,), shape (T, *shape), about unit
    standard deviation: random sinusoids of ``cycles`` x 1 ... modes cycles per session,
    amplitude 1/m (``cycles`` 1: whole cycles, so its mean over the session is about 0). The
    draws do not depend on T, so a shorter session samples the same motion."""
    m = np.arange(1, modes + 1, dtype=float)
    amp = rng.standard_normal((modes, *shape)) / m.reshape(-1, *([1] * len(shape)))
    phase = rng.uniform(0, 2 * np.pi, (modes, *shape))
    norm = np.sqrt(2.0 / np.sum(1.0 / m**2))
    ones = [1] * len(shape)
    arg = 2 * np.pi * cycles * m.reshape(1, -1, *ones) * t.reshape(-1, 1, *ones)
    return norm * np.sum(amp[None] * np.sin(arg + phase[None]), axis=1)


def make_texture(rng: np.random.Generator, side: int = TEXTURE_SIDE) -> Array:
    """RGB uint8 (side, side, 3): pink tissue with multi-scale structure, blobs and vessels."""
    field = np.zeros((side, side), np.float32)
    for sigma, weight in ((1.0, 0.35), (2.5, 0.45), (6.0, 0.55), (16.0, 0.6), (45.0, 0.7)):
        n = cv2.GaussianBlur(rng.standard_normal((side, side)).astype(np.float32), (0, 0), sigma)
        field += weight * n / n.std()
    field /= field.std()
    red = 178 + 26 * field
    green = 86 + 20 * field
    blue = 82 + 16 * field
    img = np.stack([red, green, blue], -1).astype(np.float32)
    # Blobs: fat (yellowish) and darker patches, soft-edged.
    blobs = np.zeros((side, side, 3), np.float32)
    for _ in range(side * side // 9000):
        centre = (int(rng.uniform(0, side)), int(rng.uniform(0, side)))
        axes = (int(rng.uniform(4, 26)), int(rng.uniform(4, 26)))
        tone = rng.choice(
            [[40.0, 50.0, 10.0], [-45.0, -30.0, -20.0], [25.0, -10.0, 5.0]]
        ) * rng.uniform(0.5, 1.0)
        cv2.ellipse(blobs, centre, axes, rng.uniform(0, 180), 0, 360, tone.tolist(), -1)
    img += cv2.GaussianBlur(blobs, (0, 0), 2.5)
    # Vessels: smooth random walks, dark red / purple, a few px wide.
    vessels = np.zeros((side, side), np.float32)
    for _ in range(side * side // 20000):
        p = rng.uniform(0, side, 2)
        heading = rng.uniform(0, 2 * np.pi)
        pts = [p.copy()]
        for _ in range(int(rng.uniform(20, 70))):
            heading += rng.normal(0, 0.25)
            p = p + 8.0 * np.array([np.cos(heading), np.sin(heading)])
            pts.append(p.copy())
        poly = np.round(np.array(pts) * 16).astype(np.int32)  # 4 fractional bits
        cv2.polylines(
            vessels, [poly], False, float(rng.uniform(0.5, 1.0)), int(rng.integers(1, 5)),
            cv2.LINE_AA, 4
        )  # fmt: skip
    vessels = cv2.GaussianBlur(vessels, (0, 0), 1.0)[..., None]
    img = img * (1 - 0.55 * vessels) + vessels * np.array([60.0, 10.0, 35.0], np.float32) * 0.55
    return np.clip(img, 0, 255).astype(np.uint8)


@dataclass
class Scene:
    """One session's scene: everything needed to render any of its frames."""

    name: str
    seed: int
    index: int
    n_frames: int
    rotation: Array  # (T,) rad, similarity
    scale: Array  # (T,)
    translation: Array  # (T, 2) image position of the tissue origin
    bump_centres: Array  # (T, J, 2) tissue px
    bump_amplitudes: Array  # (T, J, 2) px
    bump_radii: Array  # (J,) px
    tissue_xy: Array  # (N, 2) tissue landmarks, tissue px
    clusters: list[str]  # (N,) region names
    pace: float
    phase: Array  # (T,)
    tool_tip_tissue: Array  # (T, 2)
    tool_angle_tissue: Array  # (T,) rad
    flicker: Array  # (T,) brightness factor

    @property
    def size(self) -> tuple[int, int]:
        return WIDTH, HEIGHT

    @cached_property
    def texture(self) -> Array:
        """The tissue texture (S, S, 3) uint8 RGB; tissue point u is at texture pixel
        coordinates u + S / 2 (pixel centres at half-integers). Made on first use."""
        return make_texture(np.random.default_rng([self.seed, self.index, 1]))

    # --- geometry -------------------------------------------------------------------------
    def bumps(self, k: int, u: Array) -> Array:
        """B_k(u): the bumps' displacement (..., 2) at tissue points u (..., 2)."""
        d = u[..., None, :] - self.bump_centres[k]  # (..., J, 2)
        w = np.exp(-0.5 * np.sum(d * d, -1) / self.bump_radii**2)  # (..., J)
        return np.einsum("...j,jd->...d", w, self.bump_amplitudes[k])

    def similarity(self, k: int, v: Array) -> Array:
        """S_k(v) for tissue-plane points v (..., 2)."""
        return self.scale[k] * v @ rotation(self.rotation[k]).T + self.translation[k]

    def similarity_inverse(self, k: int, x: Array) -> Array:
        return (x - self.translation[k]) @ rotation(self.rotation[k]) / self.scale[k]

    def forward(self, k: int, u: Array) -> Array:
        """Image positions (..., 2) of tissue points u (..., 2) at frame k."""
        u = np.asarray(u, float)
        return self.similarity(k, u + self.bumps(k, u))

    def backward(self, k: int, x: Array, iterations: int = FIXED_POINT_ITERATIONS) -> Array:
        """Tissue points (..., 2) seen at image positions x (..., 2) at frame k."""
        v = self.similarity_inverse(k, np.asarray(x, float))
        u = v.copy()
        for _ in range(iterations):
            u = v - self.bumps(k, u)
        return u

    def backward_map(self, k: int) -> Array:
        """Tissue coordinates (H, W, 2) float32 of every pixel centre of frame k: solved at the
        centres of GRID_STEP x GRID_STEP blocks (two blocks beyond the image on every side),
        interpolated bilinearly by a GRID_STEP-fold resize: exact for the similarity, within
        ~0.02 px for the bumps (OpenCV's bicubic does not reproduce linear functions)."""
        g, pad = GRID_STEP, 2
        gx = g * (np.arange(WIDTH // g + 2 * pad) - pad) + g / 2
        gy = g * (np.arange(HEIGHT // g + 2 * pad) - pad) + g / 2
        coarse = self.backward(k, np.stack(np.meshgrid(gx, gy), -1)).astype(np.float32)
        fine = cv2.resize(
            coarse, (coarse.shape[1] * g, coarse.shape[0] * g), interpolation=cv2.INTER_LINEAR
        )
        return fine[pad * g : pad * g + HEIGHT, pad * g : pad * g + WIDTH]

    def max_bump_gradient(self, k: int) -> float:
        """The largest spectral norm of dB_k/du over the region the camera sees at frame k."""
        g = np.stack(np.meshgrid(np.arange(0, WIDTH, 8.0), np.arange(0, HEIGHT, 8.0)), -1)
        u = self.backward(k, g)
        ex, ey = np.array([0.5, 0.0]), np.array([0.0, 0.5])
        jx = self.bumps(k, u + ex) - self.bumps(k, u - ex)  # central differences over 1 px
        jy = self.bumps(k, u + ey) - self.bumps(k, u - ey)
        jac = np.stack([jx, jy], -1)  # (..., 2 out, 2 in)
        return float(np.linalg.norm(jac.reshape(-1, 2, 2), ord=2, axis=(1, 2)).max())

    # --- tool -----------------------------------------------------------------------------
    def tool_pose(self, k: int) -> tuple[Array, float]:
        """The tool's image pose at frame k: tip (2,) and angle (rad, shaft to tip)."""
        tip = self.similarity(k, self.tool_tip_tissue[k])
        return tip, float(wrap(self.tool_angle_tissue[k] + self.rotation[k]))

    def tool_points(self, k: int) -> Array:
        """tool_tip, tool_shaft_0, tool_shaft_1 in the image (3, 2)."""
        tip, angle = self.tool_pose(k)
        d = np.array([np.cos(angle), np.sin(angle)])
        return np.stack([tip] + [tip - s * d for s in SHAFT_POINTS])

    def _tool_coordinates(self, k: int) -> tuple[Array, Array, Array]:
        """Per pixel (H, W): distance behind the tip along the axis, signed distance across it,
        and the tool's half-width there (tapering over the jaw)."""
        tip, angle = self.tool_pose(k)
        d = np.array([np.cos(angle), np.sin(angle)])
        px = (np.arange(WIDTH) + 0.5)[None, :] - tip[0]
        py = (np.arange(HEIGHT) + 0.5)[:, None] - tip[1]
        back = -(px * d[0] + py * d[1])
        side = -px * d[1] + py * d[0]
        taper = TIP_WIDTH + (SHAFT_WIDTH - 4.0 - TIP_WIDTH) * np.clip(back / JAW_LENGTH, 0, 1)
        half = np.where(back < JAW_LENGTH, 0.5 * taper, 0.5 * SHAFT_WIDTH)
        return back, side, half

    def tool_mask(self, k: int) -> Array:
        """The tool's mask (H, W) bool at frame k."""
        back, side, half = self._tool_coordinates(k)
        return (back >= 0) & (np.abs(side) <= half)

    def tool_layers(self, k: int) -> tuple[Array, Array]:
        """The tool's mask (H, W) bool and its shaded colour (H, W, 3) float32: a metal
        cylinder (a bright body, a specular stripe), the jaw darker with a slit on its axis."""
        back, side, half = self._tool_coordinates(k)
        mask = (back >= 0) & (np.abs(side) <= half)
        across = side / np.maximum(half, 1e-6)
        body = 0.35 + 0.5 * np.sqrt(1 - np.clip(np.abs(across), 0, 1) ** 2)
        spec = 0.55 * np.exp(-((across + 0.35) ** 2) / 0.02)
        grey = np.where(back < JAW_LENGTH, 0.75 * body, body)
        grey = np.where((back < 0.8 * JAW_LENGTH) & (np.abs(side) < 1.2), 0.12, grey)
        base = np.array([168.0, 172.0, 182.0], np.float32)
        colour = grey[..., None] * base + (spec * 230.0)[..., None]
        return mask, np.clip(colour, 0, 255).astype(np.float32)

    # --- rendering and ground truth -------------------------------------------------------
    def render(self, k: int, noise: bool = True) -> tuple[Array, Array]:
        """Frame k: RGB (H, W, 3) uint8 and the tool mask (H, W) bool. ``noise`` False leaves
        out the sensor noise and the flicker (the tissue is then exactly the warped texture)."""
        u = self.backward_map(k)
        half = self.texture.shape[0] / 2.0
        img = cv2.remap(
            self.texture, u[..., 0] + half - 0.5, u[..., 1] + half - 0.5, cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REFLECT_101
        ).astype(np.float32)  # fmt: skip
        mask, colour = self.tool_layers(k)
        img[mask] = colour[mask]
        if noise:
            rng = np.random.default_rng([self.seed, self.index, k, 99])
            img = img * self.flicker[k] + rng.normal(0.0, NOISE_STD, img.shape)
        return np.clip(np.round(img), 0, 255).astype(np.uint8), mask

    def tracks(self, masks: list[Array] | None = None) -> tuple[Array, Array]:
        """Ground-truth xy (T, N, 2) and visible (T, N) of every landmark (tissue ones first,
        then tool_tip, tool_shaft_0, tool_shaft_1); tissue points within HIDE_MARGIN px of the
        tool are hidden. ``masks`` (one per frame) saves recomputing them."""
        T, n = self.n_frames, len(self.tissue_xy)
        xy = np.zeros((T, n + 3, 2))
        visible = np.ones((T, n + 3), bool)
        kernel = np.ones((2 * HIDE_MARGIN + 1, 2 * HIDE_MARGIN + 1), np.uint8)
        for k in range(T):
            xy[k, :n] = self.forward(k, self.tissue_xy)
            xy[k, n:] = self.tool_points(k)
            mask = masks[k] if masks is not None else self.tool_mask(k)
            grown = cv2.dilate(mask.astype(np.uint8), kernel) > 0
            col = np.clip(np.floor(xy[k, :n, 0]).astype(int), 0, WIDTH - 1)
            row = np.clip(np.floor(xy[k, :n, 1]).astype(int), 0, HEIGHT - 1)
            visible[k, :n] = ~grown[row, col]
        return xy, visible

    @property
    def ids(self) -> list[str]:
        counts: dict[str, int] = {}
        out = []
        for c in self.clusters:
            out.append(f"{c}_p{counts.get(c, 0)}")
            counts[c] = counts.get(c, 0) + 1
        return [*out, "tool_tip", "tool_shaft_0", "tool_shaft_1"]

    @property
    def roles(self) -> list[str]:
        return ["tissue"] * len(self.tissue_xy) + ["tool_tip", "tool_shaft", "tool_shaft"]


def make_scene(seed: int, index: int, n_frames: int = N_FRAMES, name: str | None = None) -> Scene:
    """Session ``index`` of the family drawn with ``seed`` (deterministic)."""
    rng = np.random.default_rng([seed, index])
    t = np.linspace(0.0, 1.0, n_frames)

    # Similarity: rotation within +-15 deg, scale 0.9-1.1, translation drifting tens of px.
    deg = np.pi / 180
    rot = 15 * deg * np.tanh((rng.uniform(-6, 6) + 7.0 * smooth(rng, t)) / 15.0)
    scale = 1.0 + 0.1 * np.tanh(rng.uniform(-0.4, 0.4) + 0.6 * smooth(rng, t))
    centre = np.array([WIDTH / 2, HEIGHT / 2])
    trans = centre + rng.uniform(-12, 12, 2) + 16.0 * smooth(rng, t, (2,))
    trans += np.outer(t - 0.5, rng.uniform(-20, 20, 2))  # a drift across the session

    # Bumps: per-session centres, radii and amplitudes; smooth motion plus per-frame jitter.
    J = N_BUMPS
    radii = rng.uniform(40, 100, J)
    centres0 = np.column_stack([rng.uniform(-190, 190, J), rng.uniform(-130, 130, J)])
    top = np.minimum(10.0, 0.15 * radii)  # keeps each bump's gradient below ~0.1
    # Amplitudes (px, 2D): a small static part, a pulsating part of whole cycles (its mean over
    # the session about 0: the bumps change the layout frame to frame more than on average),
    # per-frame jitter.
    static = rng.normal(0, 0.12, (J, 2)) * top[:, None]
    pulse = rng.uniform(0.25, 0.45, J)[None, :, None] * top[None, :, None]
    amps = static[None] + pulse * smooth(rng, t, (J, 2), cycles=1.0)
    amps += rng.normal(0, 0.08, (n_frames, J, 2)) * top[None, :, None]
    centres = centres0[None] + 8.0 * smooth(rng, t, (J, 2), cycles=1.0)
    centres += rng.normal(0, 1.5, (n_frames, J, 2))

    # Landmarks: 4 regions of 6 points, centres on a tilted quadrilateral, jittered.
    layout = LAYOUT + rng.normal(0, LAYOUT_JITTER, LAYOUT.shape)
    layout = layout @ rotation(LAYOUT_TILT_DEG * deg).T + LAYOUT_SHIFT
    tissue_xy, clusters = [], []
    for r, c in enumerate(layout):
        pts: list[Array] = []
        while len(pts) < POINTS_PER_REGION:
            rad, ang = 26.0 * np.sqrt(rng.uniform()), rng.uniform(0, 2 * np.pi)
            p = c + rad * np.array([np.cos(ang), np.sin(ang)])
            if all(np.linalg.norm(p - q) >= 9.0 for q in pts):
                pts.append(p)
        # The region's points are centred on its centre, so that the region means keep the
        # layout's shape (the sample's own scatter would turn the layout by degrees).
        tissue_xy += list(np.array(pts) - np.mean(pts, axis=0) + c)
        clusters += [f"region_{r}"] * POINTS_PER_REGION

    # Tool: the task on phase; the pace.
    pace = float(rng.uniform(-MAX_PACE, MAX_PACE))
    phase = t * (1.0 + pace)
    # The session's own way of doing it: a slow deviation from the task (as a function of the
    # phase, half a cycle to 1.5 cycles over the task), so that the motion's local shape is
    # the task's and sessions differ mostly by where they run.
    span = phase / (1.0 + MAX_PACE)
    tip = CubicSpline(TASK_PHASE, TASK_TIP, axis=0)(phase)
    tip += TIP_JITTER * smooth(rng, span, (2,), modes=3)
    ang = CubicSpline(TASK_PHASE, TASK_ANGLE_DEG * deg)(phase)
    ang += ANGLE_JITTER_DEG * deg * smooth(rng, span, modes=3)

    flicker = 1.0 + 0.03 * smooth(rng, t) + rng.normal(0, 0.008, n_frames)
    return Scene(
        name=name or f"s{index}",
        seed=seed,
        index=index,
        n_frames=n_frames,
        rotation=rot,
        scale=scale,
        translation=trans,
        bump_centres=centres,
        bump_amplitudes=amps,
        bump_radii=radii,
        tissue_xy=np.array(tissue_xy),
        clusters=clusters,
        pace=pace,
        phase=phase,
        tool_tip_tissue=tip,
        tool_angle_tissue=wrap(ang),
        flicker=flicker,
    )


def check_scene(scene: Scene, xy: Array, margin: float = 4.0) -> None:
    """Raise ValueError where the scene breaks its own rules (tool or landmark outside the
    image, a bump map not clearly invertible)."""
    lo, hi = margin, np.array([WIDTH - margin, HEIGHT - margin])
    if not ((xy >= lo) & (xy <= hi)).all():
        k, i = np.argwhere(~((xy >= lo) & (xy <= hi)).all(-1))[0]
        raise ValueError(f"{scene.name}: landmark {scene.ids[i]} leaves the image at frame {k}")
    for k in (0, scene.n_frames // 2, scene.n_frames - 1):
        g = scene.max_bump_gradient(k)
        if g >= 0.5:
            raise ValueError(f"{scene.name}: bump gradient {g:.2f} at frame {k}")


def write_session(scene: Scene, folder: str | Path) -> Path:
    """Render the scene into an EndoNeRF-style session folder; returns the folder."""
    folder = Path(folder)
    (folder / "images").mkdir(parents=True, exist_ok=True)
    (folder / "masks").mkdir(parents=True, exist_ok=True)
    masks = []
    for k in range(scene.n_frames):
        rgb, mask = scene.render(k)
        cv2.imwrite(str(folder / "images" / f"{k:06d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(folder / "masks" / f"{k:06d}.png"), mask.astype(np.uint8) * 255)
        masks.append(mask)
    xy, visible = scene.tracks(masks)
    check_scene(scene, xy)
    ids = scene.ids
    landmarks = []
    for i, (lid, role) in enumerate(zip(ids, scene.roles, strict=True)):
        item: dict[str, object] = {"id": lid, "role": role}
        if role == "tissue":
            item["cluster"] = scene.clusters[i]
        item["xy"] = [round(float(xy[0, i, 0]), 4), round(float(xy[0, i, 1]), 4)]
        landmarks.append(item)
    (folder / "landmarks.json").write_text(
        json.dumps({"version": 1, "frame": 0, "landmarks": landmarks}, indent=1) + "\n"
    )
    np.savez_compressed(folder / "tracks.npz", xy=xy, visible=visible, ids=np.array(ids))
    tips = np.array([scene.tool_pose(k)[0] for k in range(scene.n_frames)])
    angles = np.array([scene.tool_pose(k)[1] for k in range(scene.n_frames)])
    np.savez_compressed(
        folder / "truth.npz",
        rotation=scene.rotation,
        scale=scene.scale,
        translation=scene.translation,
        phase=scene.phase,
        pace=scene.pace,
        tool_tip_tissue=scene.tool_tip_tissue,
        tool_angle_tissue=scene.tool_angle_tissue,
        tool_tip_image=tips,
        tool_angle_image=angles,
        tissue_xy=scene.tissue_xy,
        clusters=np.array(scene.clusters),
        bump_centres=scene.bump_centres,
        bump_amplitudes=scene.bump_amplitudes,
        bump_radii=scene.bump_radii,
        flicker=scene.flicker,
        seed=scene.seed,
        index=scene.index,
    )
    return folder


def write_sessions(
    out: str | Path, n_sessions: int = 5, seed: int = 0, n_frames: int = N_FRAMES
) -> list[Path]:
    """Sessions ``out/s0`` ... ``out/s{n-1}``; returns their folders."""
    return [
        write_session(make_scene(seed, i, n_frames), Path(out) / f"s{i}") for i in range(n_sessions)
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, help="folder for the sessions (s0, s1, ...)")
    ap.add_argument("--sessions", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=N_FRAMES)
    args = ap.parse_args()
    for folder in write_sessions(args.out, args.sessions, args.seed, args.frames):
        print(folder)


if __name__ == "__main__":
    main()
