"""``tracks.npz``: point tracks made here or elsewhere (xy, visible and ids arrays)."""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from tt_viz.io.atomic import atomic_destination
from tt_viz.io.errors import InputError


@dataclass(frozen=True)
class Tracks:
    """Tracked landmark positions.

    Attributes
    ----------
    xy : ndarray, shape (T, N, 2)
        Positions in pixels; finite everywhere (hidden points carry an estimate).
    visible : ndarray of bool, shape (T, N)
        Whether each point is seen in each frame.
    ids : ndarray of str, shape (N,)
        Landmark ids, matching ``landmarks.json``.
    """

    xy: NDArray[np.float64]
    visible: NDArray[np.bool_]
    ids: NDArray[np.str_]

    @property
    def n_frames(self) -> int:
        return int(self.xy.shape[0])

    def validate(self, source: str = "tracks") -> Tracks:
        """Check shapes and values; return self."""
        xy, vis, ids = self.xy, self.visible, self.ids
        if xy.ndim != 3 or xy.shape[-1] != 2:
            raise InputError(f"{source}: 'xy' must have shape (T, N, 2), got {xy.shape}")
        if vis.shape != xy.shape[:2]:
            raise InputError(
                f"{source}: 'visible' must have shape {xy.shape[:2]} to match 'xy', got {vis.shape}"
            )
        if ids.shape != (xy.shape[1],):
            raise InputError(f"{source}: 'ids' must have shape ({xy.shape[1]},), got {ids.shape}")
        if xy.shape[0] < 1 or xy.shape[1] < 1:
            raise InputError(f"{source}: tracks are empty (shape {xy.shape})")
        bad = ~np.isfinite(xy).all(axis=-1)
        if bad.any():
            t, n = np.argwhere(bad)[0]
            raise InputError(
                f"{source}: 'xy' has {int(bad.sum())} non-finite positions "
                f"(first: frame {t}, landmark {ids[n]!r})"
            )
        if len(set(ids.tolist())) != len(ids):
            raise InputError(f"{source}: 'ids' has duplicates")
        return self

    def select(self, ids: NDArray[np.str_] | list[str], source: str = "tracks") -> Tracks:
        """Reorder to ``ids``; raise if any is missing."""
        index = {lid: i for i, lid in enumerate(self.ids.tolist())}
        missing = [lid for lid in ids if lid not in index]
        if missing:
            raise InputError(
                f"{source}: no track for landmark id(s) {missing[:5]} of landmarks.json"
            )
        order = np.array([index[lid] for lid in ids], dtype=np.intp)
        return Tracks(xy=self.xy[:, order], visible=self.visible[:, order], ids=self.ids[order])


def read_tracks(path: str | Path) -> Tracks:
    """Read and validate ``tracks.npz``."""
    path = Path(path)
    source = str(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in ("xy", "visible", "ids") if k not in data]
            if missing:
                raise InputError(f"{source}: missing array(s) {missing}")
            xy = np.asarray(data["xy"])
            visible = np.asarray(data["visible"])
            ids = np.asarray(data["ids"])
    except FileNotFoundError:
        raise InputError(f"{source}: file not found") from None
    except (zipfile.BadZipFile, ValueError, OSError) as err:
        if isinstance(err, InputError):
            raise
        raise InputError(f"{source}: not a readable .npz file ({err})") from None
    if not np.issubdtype(xy.dtype, np.number):
        raise InputError(f"{source}: 'xy' must be numeric, got dtype {xy.dtype}")
    if visible.dtype != np.bool_:
        if not np.issubdtype(visible.dtype, np.number) or not np.isin(visible, (0, 1)).all():
            raise InputError(f"{source}: 'visible' must be boolean (or 0/1)")
    if not (np.issubdtype(ids.dtype, np.str_) or ids.dtype == object):
        raise InputError(f"{source}: 'ids' must be strings, got dtype {ids.dtype}")
    tracks = Tracks(
        xy=xy.astype(np.float64),
        visible=visible.astype(bool),
        ids=ids.astype(str),
    )
    return tracks.validate(source)


def write_tracks(path: str | Path, tracks: Tracks) -> None:
    """Write ``tracks.npz`` atomically (temporary file, then rename)."""
    tracks.validate(str(path))
    with atomic_destination(path, suffix=".npz") as tmp:
        np.savez_compressed(
            tmp,
            xy=np.asarray(tracks.xy, dtype=np.float64),
            visible=np.asarray(tracks.visible, dtype=bool),
            ids=np.asarray(tracks.ids, dtype=str),
        )
