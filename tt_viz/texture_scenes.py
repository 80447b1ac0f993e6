"""Real tissue texture under known motion: tracking sequences with exact ground truth.

A real endoscopic frame (the *base*) is warped by a known smooth non-rigid motion and then made
harder, one effect at a time: global and local illumination change, specular highlights that move
with the light rather than with the tissue, blur and haze, a composited tool with its exact mask,
sensor noise. Every sequence knows where each tracked point is in every frame, so a point tracker
can be scored on real texture, which the procedural texture of :mod:`tt_viz.synthetic` is not.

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

import functools
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from tt_viz.synthetic import _noise_table, _tool_sprite, elliptic_blob

Array = NDArray[np.float64]

__all__ = [
    "SHARED_CLIP",
    "TissueWarp",
    "WarpConfig",
    "WarpedSequence",
    "bundled_frame",
    "default_bases",
    "load_real_frames",
    "make_sequence",
    "real_texture_suite",
    "suite_configs",
]

BUNDLED_FRAME = Path(__file__).resolve().parent / "data" / "real_tissue_640x512.jpg"
# The shared in-vivo clip, beside the repository (../shared/data/real), when it is there.
SHARED_CLIP = (
    Path(__file__).resolve().parents[2]
    / "shared"
    / "data"
    / "real"
    / "surgt_in_vivo_stereo_10f.mp4"
)

# Independent random streams per effect.
_MOTION, _DEFORM, _LIGHT, _HIGHLIGHTS, _BLUR, _HAZE, _TOOL, _NOISE = range(1, 9)
_FRAMES_PER_CYCLE = 60.0  # time unit of the motion frequencies (pace 1: about one cycle a clip)
_MAX_DEFORM_GRADIENT = 0.3  # largest |d d / d q| (spectral norm) allowed: keeps B_k one-to-one


# ---------------------------------------------------------------------- real frames
def load_real_frames(
    path: str | Path | None = None, *, size: tuple[int, int] = (640, 512)
) -> NDArray[np.uint8]:
    """Frames of a side-by-side stereo clip: the left eye, downscaled.

    Parameters
    ----------
    path : the video (default: ``../shared/data/real/surgt_in_vivo_stereo_10f.mp4``, 2560 x 1024
        side-by-side stereo, 10 frames).
    size : output ``(width, height)`` in pixels; the left half of each frame is resized to it with
        ``INTER_AREA``.

    Returns
    -------
    ndarray of uint8, shape (F, height, width, 3)
        RGB frames.

    Raises
    ------
    FileNotFoundError
        If the file does not exist.
    ValueError
        If it holds no decodable frame.
    """
    path = Path(path) if path is not None else SHARED_CLIP
    if not path.is_file():
        raise FileNotFoundError(f"{path}: video file not found")
    cap = cv2.VideoCapture(str(path))
    frames = []
    try:
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            left = bgr[:, : bgr.shape[1] // 2]
            small = cv2.resize(left, size, interpolation=cv2.INTER_AREA)
            frames.append(cv2.cvtColor(small, cv2.COLOR_BGR2RGB))
    finally:
        cap.release()
    if not frames:
        raise ValueError(f"{path}: no decodable frame")
    return np.stack(frames)


@functools.lru_cache(maxsize=1)
def _bundled() -> NDArray[np.uint8]:
    bgr = cv2.imread(str(BUNDLED_FRAME), cv2.IMREAD_COLOR)
    if bgr is None:
        raise FileNotFoundError(f"{BUNDLED_FRAME}: bundled frame missing from the package")
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    rgb.setflags(write=False)
    return rgb


def bundled_frame() -> NDArray[np.uint8]:
    """The real in-vivo frame shipped in the package (``tt_viz/data``), RGB (512, 640, 3) uint8.

    The left eye of frame 0 of the SurgT sample clip, downscaled to 640 x 512 (see
    ``tt_viz/data/README.md`` for its origin and licence).
    """
    return _bundled().copy()


def default_bases() -> list[NDArray[np.uint8]]:
    """Base frames: the bundled frame, then frames 1-9 of the shared clip where it exists.

    Each is RGB (512, 640, 3) uint8. Without ``../shared/data/real`` only the bundled frame.
    """
    bases = [bundled_frame()]
    if SHARED_CLIP.is_file():
        bases.extend(load_real_frames(SHARED_CLIP)[1:])
    return bases


# ---------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class WarpConfig:
    """What a warped sequence does to its base frame. Every effect is off at 0 (or False).

    The defaults are the motion alone (similarity and deformation), magnitudes typical of
    endoscopy at 640 x 512: a few px a frame, peaks near 10 px a frame with ``pace`` 2.

    Attributes
    ----------
    n_frames : frames in the sequence.
    translation_px : peak translation of the tissue along each axis, px.
    rotation_deg : peak rotation about the image centre, degrees.
    zoom_pct : peak zoom change, percent (scale ``base_zoom * (1 +- zoom_pct / 100)``).
    base_zoom : constant zoom about the image centre (> 1 keeps the base frame's border, which
        ``BORDER_REFLECT_101`` mirrors, mostly out of view); 1 = none.
    offset_px : constant translation ``(dx, dy)`` added to the motion, px.
    deform_px : peak non-rigid displacement (Gaussian RBFs on a grid of ``deform_grid`` control
        points), px.
    deform_grid : control points ``(nx, ny)`` of the deformation.
    pace : speed of every time variation (1 = about one motion cycle per 60 frames; 0 = frozen).
    gain_pct : peak global brightness gain change, percent (gain ``1 +- gain_pct / 100``).
    bias : peak global brightness offset, grey levels.
    light : strength of a soft light spot that wanders over the image (0.5: the spot's centre is
        up to about 50 % brighter than its edges).
    vignette : darkening towards the edges of the moving light cone (0.3: 30 % darker at the
        image corners when the light is centred).
    highlights : number of specular highlights (saturated white glints that move with the light,
        not with the tissue, and come and go).
    blur_sigma : peak Gaussian (defocus) blur, px; varies per frame, sharp half of the time.
    motion_blur : exposure as a fraction of the frame interval: a motion-blur streak of
        ``motion_blur * image speed`` px along the tissue's motion (0 = none).
    haze : peak opacity of a whitish veil (smoke) that varies in space and time, in [0, 1).
    noise_sigma : sensor noise standard deviation, grey levels.
    tool : composite an instrument that sweeps across the tissue (its mask is exact).
    tool_width : the instrument's shaft diameter, px.
    """

    n_frames: int = 60
    translation_px: float = 25.0
    rotation_deg: float = 3.0
    zoom_pct: float = 5.0
    base_zoom: float = 1.1
    offset_px: tuple[float, float] = (0.0, 0.0)
    deform_px: float = 8.0
    deform_grid: tuple[int, int] = (3, 3)
    pace: float = 1.0
    gain_pct: float = 0.0
    bias: float = 0.0
    light: float = 0.0
    vignette: float = 0.0
    highlights: int = 0
    blur_sigma: float = 0.0
    motion_blur: float = 0.0
    haze: float = 0.0
    noise_sigma: float = 0.0
    tool: bool = False
    tool_width: float = 44.0

    def __post_init__(self) -> None:
        gx, gy = self.deform_grid
        checks = [
            (self.n_frames >= 1, "n_frames >= 1"),
            (
                min(self.translation_px, self.rotation_deg, self.zoom_pct, self.deform_px) >= 0.0,
                "non-negative motion amplitudes",
            ),
            (self.zoom_pct < 50.0, "zoom_pct < 50"),
            (0.5 <= self.base_zoom <= 2.0, "0.5 <= base_zoom <= 2"),
            (len(self.offset_px) == 2, "offset_px = (dx, dy)"),
            (self.deform_px <= 30.0, "deform_px <= 30"),
            (gx >= 1 and gy >= 1, "deform_grid of at least (1, 1) points"),
            (self.pace >= 0.0, "pace >= 0"),
            (0.0 <= self.gain_pct < 100.0, "0 <= gain_pct < 100"),
            (self.bias >= 0.0, "bias >= 0"),
            (0.0 <= self.light <= 1.0, "0 <= light <= 1"),
            (0.0 <= self.vignette < 1.0, "0 <= vignette < 1"),
            (self.highlights >= 0, "highlights >= 0"),
            (self.blur_sigma >= 0.0 and self.motion_blur >= 0.0, "non-negative blur"),
            (0.0 <= self.haze < 1.0, "0 <= haze < 1"),
            (self.noise_sigma >= 0.0, "noise_sigma >= 0"),
            (16.0 <= self.tool_width <= 96.0, "16 <= tool_width <= 96"),
        ]
        for ok, what in checks:
            if not ok:
                raise ValueError(f"WarpConfig: expected {what}; got {self!r}")


# ---------------------------------------------------------------------- the warp
@dataclass(frozen=True, eq=False)
class TissueWarp:
    """The known motion of a sequence: backward maps image -> base per frame, and their inverse.

    Attributes
    ----------
    similarity : shape (T, 3, 3), ``G_k``: base point -> image point (homogeneous), before the
        deformation.
    centres : shape (J, 2), the deformation's control points, base pixels.
    sigma : width of each Gaussian basis function, base pixels.
    weights : shape (T, J, 2), each control point's displacement in frame k, base pixels.
    size : image ``(width, height)``.
    """

    similarity: Array
    centres: Array
    sigma: float
    weights: Array
    size: tuple[int, int]

    @property
    def n_frames(self) -> int:
        return int(self.similarity.shape[0])

    def _params(self, k: int | None) -> tuple[Array, Array]:
        Ginv = np.linalg.inv(self.similarity)
        if k is None:
            return Ginv, self.weights
        if not 0 <= k < self.n_frames:
            raise IndexError(f"frame {k} out of range for {self.n_frames} frames")
        return Ginv[k], self.weights[k]

    def backward(self, k: int | None, p: ArrayLike) -> Array:
        """``B_k(p)``: image points -> base points.

        Parameters
        ----------
        k : frame index, or None for every frame at once.
        p : shape (N, 2) image points (or (T, N, 2) when ``k`` is None), px.

        Returns
        -------
        ndarray, same shape as ``p``: base points, px.
        """
        Ginv, w = self._params(k)
        return _backward(Ginv, w, self.centres, self.sigma, np.asarray(p, np.float64))[0]

    def jacobian(self, k: int | None, p: ArrayLike) -> Array:
        """``d B_k / d p`` at image points ``p`` (shapes as :meth:`backward`), shape (..., 2, 2)."""
        Ginv, w = self._params(k)
        return _backward(Ginv, w, self.centres, self.sigma, np.asarray(p, np.float64))[1]

    def forward(self, k: int | None, u: ArrayLike, *, tol: float = 1e-10) -> Array:
        """``B_k^-1(u)``: base points -> image points, by Newton iterations.

        Parameters
        ----------
        k : frame index, or None for every frame (then ``u`` (N, 2) gives (T, N, 2)).
        u : shape (N, 2) base points, px.
        tol : largest residual ``|B_k(p) - u|`` accepted, px.

        Raises
        ------
        RuntimeError
            If the iterations do not reach ``tol`` (they converge quadratically from the
            similarity's inverse in a few steps when the map is one-to-one).
        """
        Ginv, w = self._params(k)
        u = np.asarray(u, np.float64)
        if k is None:
            u = np.broadcast_to(u, (self.n_frames, *u.shape))
        G = np.linalg.inv(Ginv)
        p = _affine(G, u)
        for _ in range(50):
            b, J = _backward(Ginv, w, self.centres, self.sigma, p)
            r = b - u
            if np.max(np.abs(r), initial=0.0) < tol:
                return p
            a, bb, c, d = J[..., 0, 0], J[..., 0, 1], J[..., 1, 0], J[..., 1, 1]
            det = a * d - bb * c
            step = np.stack([d * r[..., 0] - bb * r[..., 1], a * r[..., 1] - c * r[..., 0]], -1)
            p = p - step / det[..., None]
        raise RuntimeError(f"TissueWarp.forward: no convergence (residual {np.abs(r).max():.3g})")

    def remap_grid(self, k: int) -> NDArray[np.float32]:
        """The ``cv2.remap`` map of frame k, shape (H, W, 2) float32: base pixel index (x, y).

        Equal to ``backward(k, pixel centres) - 0.5`` (indices count from pixel centres) up to
        float32 rounding.
        """
        return np.stack(self.remap_xy(k), axis=-1)

    def remap_xy(self, k: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """:meth:`remap_grid` as two (H, W) float32 maps, x and y (cheaper to build).

        The deformation is separable in image x and y: ``G_k`` is a similarity, so each round
        Gaussian of the base is a round Gaussian in the image; the sum over control points is one
        small (H, J) x (J, W) product per coordinate.
        """
        Ginv, w = self._params(k)
        width, height = self.size
        A, c = Ginv[:2, :2], Ginv[:2, 2]
        x = np.arange(width) + 0.5
        y = np.arange(height) + 0.5
        maps = []
        deform = np.any(w)
        if deform:
            G = np.linalg.inv(Ginv)
            g = _affine(G, self.centres)  # (J, 2) control points in the image
            s = self.sigma * np.sqrt(abs(np.linalg.det(G[:2, :2])))  # their width in the image
            ey = np.exp(-0.5 * ((y[:, None] - g[None, :, 1]) / s) ** 2).astype(np.float32)
            ex = np.exp(-0.5 * ((x[None, :] - g[:, None, 0]) / s) ** 2)  # (J, W)
        for i in range(2):
            m = np.add.outer(
                (A[i, 1] * y + (c[i] - 0.5)).astype(np.float32), (A[i, 0] * x).astype(np.float32)
            )
            if deform:
                # einsum, not BLAS: a threaded BLAS call this small can stall on a busy machine.
                m += np.einsum("hj,jw->hw", ey, (ex * w[:, None, i]).astype(np.float32))
            maps.append(m)
        return maps[0], maps[1]


def _affine(T: Array, xy: Array) -> Array:
    """Points (..., N, 2) through transforms (..., 3, 3) that broadcast against them."""
    return np.einsum("...ij,...nj->...ni", T[..., :2, :2], xy) + T[..., None, :2, 2]


def _backward(Ginv: Array, w: Array, centres: Array, sigma: float, p: Array) -> tuple[Array, Array]:
    """``B(p)`` (..., N, 2) and its Jacobian (..., N, 2, 2); Ginv (..., 3, 3), w (..., J, 2)."""
    q = _affine(Ginv, p)
    diff = q[..., :, None, :] - centres  # (..., N, J, 2)
    phi = np.exp(-0.5 * np.sum(diff * diff, axis=-1) / sigma**2)  # (..., N, J)
    u = q + np.einsum("...nj,...jc->...nc", phi, w)
    Jd = np.einsum("...nj,...jc,...nji->...nci", phi, w, diff) * (-1.0 / sigma**2)
    Jd[..., 0, 0] += 1.0
    Jd[..., 1, 1] += 1.0
    J = Jd @ Ginv[..., None, :2, :2]
    return u, J


# ---------------------------------------------------------------------- random curves
def _rng(seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, stream]))


def _curves(rng: np.random.Generator, n_frames: int, n: int, pace: float) -> Array:
    """``n`` smooth random functions of the frame index, shape (T, n), peak ``|value|`` 1.

    Three sinusoids each (the first about ``pace`` cycles per 60 frames, higher ones weaker);
    with ``pace`` 0 they are constants.
    """
    k = np.arange(n_frames, dtype=np.float64)
    mult = np.array([1.0, 1.9, 3.3])[:, None]
    freq = pace * rng.uniform(0.5, 1.2, (3, n)) * mult / _FRAMES_PER_CYCLE
    amp = rng.uniform(0.6, 1.0, (3, n)) / np.array([1.0, 3.0, 8.0])[:, None]
    phase = rng.uniform(0.0, 2.0 * np.pi, (3, n))
    f = np.einsum("hn,thn->tn", amp, np.sin(2.0 * np.pi * freq * k[:, None, None] + phase))
    return f / np.maximum(np.abs(f).max(axis=0), 1e-12)


def _bump(rng: np.random.Generator, n_frames: int, n: int, pace: float) -> Array:
    """Smooth functions in [0, 1] (T, n), 0 about half of the time: how strong an effect is."""
    return np.clip(_curves(rng, n_frames, n, pace), 0.0, None)


# ---------------------------------------------------------------------- motion
def _make_warp(cfg: WarpConfig, size: tuple[int, int], seed: int) -> TissueWarp:
    width, height = size
    T = cfg.n_frames
    rng = _rng(seed, _MOTION)
    f = _curves(rng, T, 4, cfg.pace)
    centre = np.array([width / 2.0, height / 2.0])
    t = cfg.translation_px * f[:, :2] + np.asarray(cfg.offset_px, np.float64)
    theta = np.deg2rad(cfg.rotation_deg) * f[:, 2]
    s = cfg.base_zoom * (1.0 + cfg.zoom_pct / 100.0 * f[:, 3])
    c, sn = s * np.cos(theta), s * np.sin(theta)
    G = np.zeros((T, 3, 3))
    G[:, 0, 0], G[:, 0, 1], G[:, 1, 0], G[:, 1, 1] = c, -sn, sn, c
    G[:, :2, 2] = centre + t - np.einsum("tij,j->ti", G[:, :2, :2], centre)
    G[:, 2, 2] = 1.0

    gx, gy = cfg.deform_grid
    drng = _rng(seed, _DEFORM)
    sx, sy = width / gx, height / gy
    cx, cy = np.meshgrid((np.arange(gx) + 0.5) * sx, (np.arange(gy) + 0.5) * sy)
    centres = np.stack([cx.ravel(), cy.ravel()], -1)
    centres += drng.uniform(-0.15, 0.15, centres.shape) * [sx, sy]
    sigma = 0.5 * min(sx, sy)
    J = len(centres)
    w = _curves(drng, T, 2 * J, cfg.pace).reshape(T, J, 2)
    warp = TissueWarp(G, centres, float(sigma), np.zeros_like(w), size)
    if cfg.deform_px > 0.0:
        # Scale to the requested peak displacement, measured on a grid over the base frame,
        # then cap the gradient so that the map stays one-to-one.
        gxs, gys = np.meshgrid(np.linspace(0, width, 33), np.linspace(0, height, 27))
        grid = np.stack([gxs.ravel(), gys.ravel()], -1)
        diff = grid[:, None, :] - centres
        phi = np.exp(-0.5 * np.sum(diff * diff, -1) / sigma**2)  # (P, J)
        d = np.einsum("pj,tjc->tpc", phi, w)
        w = w * (cfg.deform_px / max(np.linalg.norm(d, axis=-1).max(), 1e-12))
        Jd = np.einsum("pj,tjc,pji->tpci", phi, w, diff) / sigma**2
        grad = np.linalg.norm(Jd, ord=2, axis=(-2, -1)).max()
        if grad > _MAX_DEFORM_GRADIENT:
            w = w * (_MAX_DEFORM_GRADIENT / grad)
        warp = replace(warp, weights=w)
    return warp


# ---------------------------------------------------------------------- appearance
@dataclass(frozen=True)
class _Appearance:
    """Per-frame appearance parameters (all in image pixels / grey levels)."""

    gain: Array  # (T,)
    bias: Array  # (T,)
    light_xy: Array  # (T, 2) the light cone's centre in the image
    light: Array  # (T,) strength of the soft light spot
    highlight_xy: Array  # (T, K, 2)
    highlight_sigma: Array  # (K, 2) px
    highlight_angle: Array  # (K,)
    highlight_strength: Array  # (T, K) grey levels at the centre (over 255 saturates)
    blur: Array  # (T,) Gaussian sigma, px
    haze_fields: NDArray[np.float32]  # (3, h, w) coarse unit noise
    haze_weights: Array  # (T, 4): three field weights and the overall opacity


def _make_appearance(cfg: WarpConfig, size: tuple[int, int], seed: int) -> _Appearance:
    width, height = size
    T = cfg.n_frames
    lrng = _rng(seed, _LIGHT)
    lf = _curves(lrng, T, 5, cfg.pace)
    gain = 1.0 + cfg.gain_pct / 100.0 * lf[:, 0]
    bias = cfg.bias * lf[:, 1]
    light_xy = np.array([width / 2.0, height / 2.0]) + lf[:, 2:4] * [0.25 * width, 0.25 * height]
    light = cfg.light * (0.75 + 0.25 * lf[:, 4])

    K = cfg.highlights
    hrng = _rng(seed, _HIGHLIGHTS)
    anchors = hrng.uniform([0.15 * width, 0.15 * height], [0.85 * width, 0.85 * height], (K, 2))
    wobble = _curves(hrng, T, 2 * K, cfg.pace).reshape(T, K, 2) * 6.0
    # Highlights are where the light's reflection meets the camera: they follow the light.
    highlight_xy = anchors + 0.8 * (light_xy - light_xy[0])[:, None, :] + wobble
    highlight_sigma = np.stack([hrng.uniform(2.5, 6.0, K), hrng.uniform(1.5, 3.0, K)], -1)
    highlight_angle = hrng.uniform(0.0, np.pi, K)
    pulse = np.clip(0.3 + 0.7 * _curves(hrng, T, K, 2.0 * cfg.pace), 0.0, 1.0)
    highlight_strength = 600.0 * pulse

    brng = _rng(seed, _BLUR)
    blur = cfg.blur_sigma * _bump(brng, T, 1, cfg.pace)[:, 0]

    zrng = _rng(seed, _HAZE)
    hh, hw = max(height // 48, 2), max(width // 48, 2)
    fields = zrng.standard_normal((3, hh, hw)).astype(np.float32)
    fields = np.stack([cv2.GaussianBlur(f, (0, 0), 1.0) for f in fields])
    fields /= fields.std(axis=(1, 2), keepdims=True) + 1e-6
    hz = _curves(zrng, T, 4, cfg.pace)
    haze_weights = np.concatenate([hz[:, :3], (cfg.haze * (0.6 + 0.4 * hz[:, 3]))[:, None]], 1)
    return _Appearance(
        gain=gain,
        bias=bias,
        light_xy=light_xy,
        light=light,
        highlight_xy=highlight_xy,
        highlight_sigma=highlight_sigma,
        highlight_angle=highlight_angle,
        highlight_strength=highlight_strength,
        blur=blur,
        haze_fields=fields,
        haze_weights=haze_weights,
    )


def _illumination(cfg: WarpConfig, app: _Appearance, k: int, size: tuple[int, int]) -> Array:
    """Multiplicative light field of frame k, shape (H, W) float32 (gain included)."""
    width, height = size
    x = np.arange(width, dtype=np.float32) + 0.5 - np.float32(app.light_xy[k, 0])
    y = np.arange(height, dtype=np.float32) + 0.5 - np.float32(app.light_xy[k, 1])
    field = np.full((height, width), np.float32(app.gain[k]), np.float32)
    if app.light[k] > 0.0:
        s = 0.3 * width
        spot = np.outer(np.exp(-0.5 * (y / s) ** 2), np.exp(-0.5 * (x / s) ** 2))
        field *= 1.0 + np.float32(app.light[k]) * (spot - 0.5)
    if cfg.vignette > 0.0:
        r2 = np.add.outer((y / (height / 2.0)) ** 2, (x / (width / 2.0)) ** 2) / 2.0
        field *= np.clip(1.0 - cfg.vignette * r2, 0.05, None)
    return field


def _add_highlights(img: NDArray[np.float32], app: _Appearance, k: int) -> None:
    """Add white elliptical glints to ``img`` (H, W, 3) float32 in place (saturating cores)."""
    h, w = img.shape[:2]
    for c, sigma, ang, strength in zip(
        app.highlight_xy[k],
        app.highlight_sigma,
        app.highlight_angle,
        app.highlight_strength[k],
        strict=True,
    ):
        cut = elliptic_blob((w, h), c, sigma, ang, strength, reach=3.5)
        if cut is not None:
            rows, cols, blob = cut
            img[rows, cols] += blob.astype(np.float32)[..., None]


def _haze(app: _Appearance, k: int, size: tuple[int, int]) -> NDArray[np.float32]:
    """Veil opacity of frame k, shape (H, W) float32 in [0, haze)."""
    w = app.haze_weights[k]
    coarse = np.tensordot(w[:3].astype(np.float32), app.haze_fields, axes=1)
    coarse = np.float32(w[3]) / (1.0 + np.exp(-1.5 * coarse - 0.5))
    return cv2.resize(coarse, size, interpolation=cv2.INTER_CUBIC).clip(0.0, 0.999)


def _motion_kernel(v: Array) -> NDArray[np.float32] | None:
    """Normalised line kernel along the image motion ``v`` (px over the exposure), or None."""
    length = float(np.hypot(*v))
    if length < 1.0:
        return None
    r = int(np.ceil(length / 2.0)) + 1
    n = 2 * r + 1
    s = np.linspace(-0.5, 0.5, max(8 * int(np.ceil(length)), 16))
    pts = s[:, None] * v + r  # kernel index coords (centre pixel = r)
    i0 = np.floor(pts).astype(int)
    f = pts - i0
    k = np.zeros((n, n), np.float64)
    for ox, oy, wt in (
        (0, 0, (1 - f[:, 0]) * (1 - f[:, 1])),
        (1, 0, f[:, 0] * (1 - f[:, 1])),
        (0, 1, (1 - f[:, 0]) * f[:, 1]),
        (1, 1, f[:, 0] * f[:, 1]),
    ):
        np.add.at(k, (i0[:, 1] + oy, i0[:, 0] + ox), wt)
    return (k / k.sum()).astype(np.float32)


# ---------------------------------------------------------------------- tool
@dataclass(frozen=True)
class _ToolPath:
    tip: Array  # (T, 2) image px
    angle: Array  # (T,) radians, direction from the shaft to the tip


def _make_tool(cfg: WarpConfig, size: tuple[int, int], seed: int) -> _ToolPath:
    """A tool entering from a lower corner (its trocar below the image), sweeping across."""
    width, height = size
    T = cfg.n_frames
    rng = _rng(seed, _TOOL)
    side = rng.choice([-1.0, 1.0])  # +1: from the lower right
    port = np.array([width / 2.0 + side * (0.5 * width + 90.0), height + 70.0])
    start = np.array([width / 2.0 + side * 0.3 * width, 0.75 * height]) + rng.uniform(-15, 15, 2)
    end = np.array([width / 2.0 - side * 0.28 * width, 0.32 * height]) + rng.uniform(-20, 20, 2)
    t = np.arange(T) / max(T - 1, 1)
    s = 0.5 - 0.5 * np.cos(2.0 * np.pi * t)  # in and out again
    tip = start + s[:, None] * (end - start)
    tip += 8.0 * _curves(rng, T, 2, cfg.pace)
    d = tip - port
    angle = np.arctan2(d[:, 1], d[:, 0]) + np.deg2rad(4.0) * _curves(rng, T, 1, cfg.pace)[:, 0]
    return _ToolPath(tip=tip, angle=angle)


def _tool_layers(
    cfg: WarpConfig, size: tuple[int, int], tip: Array, angle: float
) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """The tool's colour (H, W, 3) and coverage alpha (H, W) uint8 in the image."""
    colour, alpha, (a0, b0) = _tool_sprite(float(cfg.tool_width), float(np.hypot(*size) + 40.0))
    c, s = np.cos(angle), np.sin(angle)
    R = np.array([[c, -s], [s, c]])
    # sprite index i -> tool frame (a, b) = i + 0.5 + (a0, b0) -> image point tip + R (a, b);
    # image index = point - 0.5.
    M = np.hstack([R, (R @ np.array([0.5 + a0, 0.5 + b0]) + tip - 0.5)[:, None]])
    rgb = cv2.warpAffine(colour, M, size, flags=cv2.INTER_LINEAR, borderValue=0)
    a = cv2.warpAffine(alpha, M, size, flags=cv2.INTER_LINEAR, borderValue=0)
    return rgb, a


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

    @property
    def n_frames(self) -> int:
        return int(self.frames.shape[0])

    @property
    def size(self) -> tuple[int, int]:
        """Image size ``(width, height)``."""
        return int(self.frames.shape[2]), int(self.frames.shape[1])


def _render(
    base: NDArray[np.uint8],
    cfg: WarpConfig,
    warp: TissueWarp,
    app: _Appearance,
    tool: _ToolPath | None,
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
    effects = lit or cfg.highlights or tool is not None or cfg.haze > 0
    effects = effects or cfg.blur_sigma > 0 or cfg.motion_blur > 0 or cfg.noise_sigma > 0
    if not effects:
        return tissue, mask
    img = tissue.astype(np.float32)
    light = _illumination(cfg, app, k, size) if lit else None
    if light is not None:
        img *= light[..., None]
        img += np.float32(app.bias[k])
    if cfg.highlights:
        _add_highlights(img, app, k)
        np.minimum(img, 255.0, out=img)
    if tool is not None:
        rgb, alpha = _tool_layers(cfg, size, tool.tip[k], float(tool.angle[k]))
        mask = alpha >= 128
        a = alpha.astype(np.float32) * np.float32(1.0 / 255.0)
        t = rgb.astype(np.float32)
        if light is not None:
            t *= light[..., None]
            t += np.float32(app.bias[k])
        img += a[..., None] * (t - img)
    if cfg.haze > 0:
        veil = _haze(app, k, size)[..., None]
        img += veil * (np.array([236.0, 232.0, 230.0], np.float32) - img)
    if app.blur[k] > 0.3:
        img = cv2.GaussianBlur(img, (0, 0), float(app.blur[k]), borderType=cv2.BORDER_REFLECT)
    if cfg.motion_blur > 0:
        c = np.array([[width / 2.0, height / 2.0]])
        prev, nxt = max(k - 1, 0), min(k + 1, cfg.n_frames - 1)
        if nxt > prev:
            v = (_affine(warp.similarity[nxt], c) - _affine(warp.similarity[prev], c))[0]
            kernel = _motion_kernel(cfg.motion_blur * v / (nxt - prev))
            if kernel is not None:
                img = cv2.filter2D(img, -1, kernel, borderType=cv2.BORDER_REFLECT)
    if cfg.noise_sigma > 0:
        raw = _rng(seed, _NOISE + 16 * (k + 1)).integers(0, 256, img.shape, dtype=np.uint8)
        img += cv2.LUT(raw, _noise_table(float(cfg.noise_sigma)))
    np.clip(img, 0.0, 255.0, out=img)
    return np.rint(img).astype(np.uint8), mask


def make_sequence(
    base: ArrayLike,
    config: WarpConfig = WarpConfig(),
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
    warp = _make_warp(cfg, size, seed)
    app = _make_appearance(cfg, size, seed)
    tool = _make_tool(cfg, size, seed) if cfg.tool else None

    frames = np.empty((T, base.shape[0], base.shape[1], 3), np.uint8)
    masks = np.empty((T, base.shape[0], base.shape[1]), bool)
    for k in range(T):
        frames[k], masks[k] = _render(base, cfg, warp, app, tool, k, seed)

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
    )


# ---------------------------------------------------------------------- the suite
def suite_configs(n_frames: int = 60) -> dict[str, WarpConfig]:
    """The suite's settings by name (see :func:`real_texture_suite`)."""
    motion = WarpConfig(n_frames=n_frames)
    light = {"gain_pct": 25.0, "bias": 10.0, "light": 0.5, "vignette": 0.3}
    return {
        "motion": motion,
        "illumination": replace(motion, **light),
        "highlights": replace(motion, highlights=10, light=0.2),
        "blur_haze": replace(motion, blur_sigma=2.0, motion_blur=0.6, haze=0.45),
        "tool": replace(motion, tool=True),
        "all": replace(
            motion,
            pace=1.6,
            deform_px=12.0,
            **light,
            highlights=10,
            blur_sigma=1.5,
            motion_blur=0.6,
            haze=0.35,
            noise_sigma=2.0,
            tool=True,
        ),
        # Last, so that the sequences above keep their seeds.
        "deformation": replace(
            motion,
            deform_px=25.0,
            deform_grid=(5, 4),
            rotation_deg=6.0,
            zoom_pct=8.0,
            light=0.4,
            noise_sigma=2.0,
        ),
    }


def real_texture_suite(
    bases: list[NDArray[np.uint8]] | None = None,
    *,
    n_frames: int = 60,
    seed: int = 0,
    names: list[str] | None = None,
) -> list[WarpedSequence]:
    """Sequences that each stress one thing, and one with everything, on real texture.

    ============  ==========================================================================
    name          what it adds to the motion (similarity + deformation, a few px a frame)
    ============  ==========================================================================
    motion        nothing: the motion alone
    illumination  global gain (+-25 %) and bias (+-10), a wandering light spot and vignette
    highlights    10 saturated specular glints that follow the light, not the tissue
    blur_haze     defocus (sigma up to 2 px), motion blur along the motion, a whitish veil
    tool          an instrument sweeping across the tissue, hiding points for a while
    all           all of the above, faster (pace 1.6) and more deformation, sensor noise
    deformation   strong local deformation (25 px on a finer grid), more rotation and zoom, a
                  wandering light, sensor noise: patches change shape as real tissue's do
    ============  ==========================================================================

    Only ``tool`` and ``all`` hide points; in the others every point is visible in every frame.

    Parameters
    ----------
    bases : real frames (H, W, 3) uint8; sequence i uses ``bases[i % len(bases)]`` (default
        :func:`default_bases`: the bundled frame, plus the shared clip's frames where present).
    n_frames : frames per sequence.
    seed : sequence i's seed is ``seed + i``.
    names : make only these (in the suite's order), each the same as in the whole suite.
    """
    bases = default_bases() if bases is None else list(bases)
    if not bases:
        raise ValueError("Expected at least one base frame")
    configs = suite_configs(n_frames)
    unknown = sorted(set(names or ()) - set(configs))
    if unknown:
        raise ValueError(f"Unknown sequence names {unknown}; expected some of {list(configs)}")
    return [
        make_sequence(bases[i % len(bases)], cfg, seed=seed + i, name=name)
        for i, (name, cfg) in enumerate(configs.items())
        if names is None or name in names
    ]
