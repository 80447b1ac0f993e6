"""Point trackers' pixel coordinates <-> this project's, one conversion for every path.

This project puts the origin at the top-left pixel's *corner* (the centre of pixel column ``i`` is
at ``x = i + 0.5``). The trackers differ:

=========== ================================ ==========================================
convention  centre of pixel column ``i``     read from
=========== ================================ ==========================================
locotrack   ``i + 0.5`` (as here)            LocoTrack / TAPIR (``tapir`` is the same)
cotracker   ``i``                            CoTracker: bilinear sampling of pixel
                                             ``floor(x)``, its own resizing with
                                             ``align_corners=True``, scaling coordinates
                                             by ``(W - 1) / (w - 1)``
=========== ================================ ==========================================

A model run on a video resized from the frames' ``(W, H)`` to ``(w, h)`` (by an ordinary resize:
OpenCV, PIL, ffmpeg, ``align_corners=False``, which map the image's edges onto each other) gives
coordinates that scale by ``(W / w, H / h)`` in the corner convention, so::

    ours = (model + (0.5 - centre)) * (W / w, H / h)

Both the torch adapter (:class:`tt_viz.tracking.learned.TorchPointTracker`) and the file importer
(:func:`tt_viz.io.importers.import_tracks`) convert with :func:`from_model_xy` /
:func:`to_model_xy`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tt_viz.io.errors import InputError

__all__ = ["PIXEL_CENTRE", "from_model_xy", "import_scale", "model_scale", "to_model_xy"]

#: Where each convention puts the centre of pixel column 0 (and row 0), pixels.
PIXEL_CENTRE = {"locotrack": 0.5, "tapir": 0.5, "cotracker": 0.0}


def model_scale(
    frame_size: tuple[float, float], model_size: tuple[float, float]
) -> NDArray[np.float64]:
    """``(W / w, H / h)``: frame pixels per model pixel, shape (2,).

    Parameters
    ----------
    frame_size : ``(W, H)`` of the session's frames.
    model_size : ``(w, h)`` of the video the model saw.

    Raises
    ------
    ValueError
        If a size is not positive and finite.
    """
    f = np.asarray(frame_size, dtype=np.float64).reshape(2)
    m = np.asarray(model_size, dtype=np.float64).reshape(2)
    if not (np.isfinite(f).all() and np.isfinite(m).all() and (f > 0).all() and (m > 0).all()):
        raise ValueError(f"Expected positive sizes, got frame {frame_size} and model {model_size}")
    return f / m


def import_scale(
    video_size: tuple[float, float] | None, frame_size: tuple[int, int] | None, source: str
) -> NDArray[np.float64] | None:
    """:func:`model_scale` for a file made on a ``video_size`` video; None without one.

    Raises
    ------
    InputError
        Naming ``source``: a video size without the frames' size, or one that is not positive.
    """
    if video_size is None:
        return None
    if frame_size is None:
        raise InputError(f"{source}: video_size given but not the frames' size (frame_size)")
    if not min(video_size) > 0:
        raise InputError(f"{source}: video_size must be positive, got {video_size}")
    return model_scale(frame_size, video_size)


def _shift_and_scale(convention: str, scale: ArrayLike | None) -> tuple[float, NDArray]:
    if convention not in PIXEL_CENTRE:
        raise ValueError(f"Expected convention in {sorted(PIXEL_CENTRE)}, got {convention!r}")
    s = np.ones(2) if scale is None else np.asarray(scale, dtype=np.float64)
    s = np.broadcast_to(s, (2,))
    if not (np.isfinite(s).all() and (s > 0).all()):
        raise ValueError(f"Expected a positive scale (sx, sy), got {scale}")
    return 0.5 - PIXEL_CENTRE[convention], s


def from_model_xy(
    xy: ArrayLike, convention: str, scale: ArrayLike | None = None
) -> NDArray[np.float64]:
    """A model's ``(x, y)`` (..., 2) -> this project's pixel coordinates on the frames.

    Parameters
    ----------
    xy : positions in the model's convention and resolution, shape (..., 2).
    convention : ``"locotrack"``, ``"tapir"`` or ``"cotracker"``.
    scale : ``(W / w, H / h)`` (:func:`model_scale`); None for a model run at the frames' size.
    """
    shift, s = _shift_and_scale(convention, scale)
    return (np.asarray(xy, dtype=np.float64) + shift) * s


def to_model_xy(
    xy: ArrayLike, convention: str, scale: ArrayLike | None = None
) -> NDArray[np.float64]:
    """This project's pixel coordinates (..., 2) -> the model's ``(x, y)``; inverse of
    :func:`from_model_xy`."""
    shift, s = _shift_and_scale(convention, scale)
    return np.asarray(xy, dtype=np.float64) / s - shift
