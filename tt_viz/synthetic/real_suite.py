"""The real-texture suite: named sequences that each stress one thing, and one with everything."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from tt_viz.synthetic.real_config import WarpConfig
from tt_viz.synthetic.real_frames import default_bases
from tt_viz.synthetic.real_texture import WarpedSequence, make_sequence

__all__ = ["instrument_configs", "instrument_suite", "real_texture_suite", "suite_configs"]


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
        :func:`default_bases`: the bundled frame, plus the shipped clip's frames 1-9).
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


def instrument_configs(n_frames: int = 60) -> dict[str, WarpConfig]:
    """The instrument sequences' settings by name (see :func:`instrument_suite`)."""
    motion = WarpConfig(n_frames=n_frames)
    return {
        "fast_tool": replace(motion, tool=True, tool_speed=2.0),
        "two_tools": replace(motion, tool=True, second_tool=True, light=0.3),
        "sweep": replace(
            motion,
            n_frames=(3 * n_frames) // 2,
            tool=True,
            tool_path="pass",
            tool_width=80.0,
            deform_px=25.0,
            deform_grid=(5, 4),
        ),
    }


def instrument_suite(
    bases: list[NDArray[np.uint8]] | None = None,
    *,
    n_frames: int = 60,
    seed: int = 0,
    names: list[str] | None = None,
    n_points: int | None = None,
) -> list[WarpedSequence]:
    """Sequences where instruments carry points of their own, on real texture.

    ==========  ============================================================================
    name        what it adds to the motion
    ==========  ============================================================================
    fast_tool   an instrument sweeping across twice as fast as ``tool``'s (peaks about 40 px
                a frame), for its tip and shaft tracked without masks
    two_tools   that instrument at ``tool``'s pace and a second one entering from above with a
                motion of its own: points on either labelled tissue (wrong role)
    sweep       a wide instrument (80 px) entering from below, crossing the middle of the
                tissue, staying there a while and leaving the image for the last third of the
                sequence (1.5x ``n_frames`` frames), over 25 px of local deformation on a
                fine grid (the covered part moves unlike the rest): the points it covered must
                be found again once it has passed; 60 points, so that it covers a dozen
    ==========  ============================================================================

    Each sequence's :attr:`~tt_viz.synthetic.real_texture.WarpedSequence.instruments` give the
    exact tracks of points on the instruments
    (:meth:`~tt_viz.synthetic.real_texture.WarpedSequence.on_instrument`, with
    :data:`~tt_viz.synthetic.real_texture.TOOL_LANDMARKS` and
    :data:`~tt_viz.synthetic.real_texture.BODY_POINTS`).

    Parameters
    ----------
    bases : real frames (H, W, 3) uint8; sequence i uses ``bases[i % len(bases)]`` (default
        :func:`default_bases`).
    n_frames : frames per sequence (``sweep``: 1.5 times as many).
    seed : sequence i's seed is ``seed + 100 + i`` (apart from :func:`real_texture_suite`'s).
    names : make only these (in this order), each the same as in the whole set.
    n_points : tissue points per sequence (default 30; ``sweep`` 60).
    """
    bases = default_bases() if bases is None else list(bases)
    if not bases:
        raise ValueError("Expected at least one base frame")
    configs = instrument_configs(n_frames)
    unknown = sorted(set(names or ()) - set(configs))
    if unknown:
        raise ValueError(f"Unknown sequence names {unknown}; expected some of {list(configs)}")
    return [
        make_sequence(
            bases[i % len(bases)],
            cfg,
            n_points=n_points or (60 if name == "sweep" else 30),
            seed=seed + 100 + i,
            name=name,
        )
        for i, (name, cfg) in enumerate(configs.items())
        if names is None or name in names
    ]
