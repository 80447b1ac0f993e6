"""What a real-texture sequence does to its base frame (:class:`WarpConfig`), and the random
streams of its effects (one each, so that switching one knob leaves the others unchanged)."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["WarpConfig"]

# Independent random streams per effect.
MOTION, DEFORM, LIGHT, HIGHLIGHTS, BLUR, HAZE, TOOL, NOISE, SECOND_TOOL = range(1, 10)

#: The tool's paths (``WarpConfig.tool_path``).
TOOL_PATHS = ("sweep", "pass")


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
    tool_path : how the instrument moves: ``"sweep"`` (it enters from a lower corner, sweeps
        across the tissue and back, ``tool_speed`` times over the sequence) or ``"pass"`` (it
        enters from below, crosses one part of the tissue, stays there a while and leaves the
        image again: the part it covered comes out from under it for the last third of the
        sequence).
    tool_speed : how fast the instrument sweeps: in-and-out cycles over the sequence (1: one,
        peaks about 20 px a frame over 60 frames; 2: twice as fast).
    second_tool : composite a second instrument with a motion of its own (entering from above,
        behind the first one where they cross); the mask covers both.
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
    tool_path: str = "sweep"
    tool_speed: float = 1.0
    second_tool: bool = False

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
            (self.tool_path in TOOL_PATHS, f"tool_path in {TOOL_PATHS}"),
            (0.0 < self.tool_speed <= 4.0, "0 < tool_speed <= 4"),
        ]
        for ok, what in checks:
            if not ok:
                raise ValueError(f"WarpConfig: expected {what}; got {self!r}")
