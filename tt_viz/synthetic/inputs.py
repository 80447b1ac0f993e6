"""A synthetic scene handed to the pipeline as a :class:`~tt_viz.records.SessionInput`."""

from __future__ import annotations

from tt_viz.records import SessionInput
from tt_viz.synthetic.session import SyntheticSession

__all__ = ["session_input"]


def session_input(
    scene: SyntheticSession, *, held_out: bool = False, exact_tracks: bool = True
) -> SessionInput:
    """A synthetic scene rendered on demand; with ``exact_tracks`` its ground-truth tracks,
    otherwise none (the landmarks are then tracked through the rendered frames)."""
    return SessionInput(
        name=scene.name,
        annotation=scene.annotation,
        tracks=scene.tracks if exact_tracks else None,
        image_size=scene.size,
        held_out=held_out,
        iter_frames=lambda: (rgb for rgb, _ in scene.iter_frames()),
        iter_masks=scene.iter_masks,
        n_frames=scene.n_frames,
    )
