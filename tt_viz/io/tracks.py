"""``tracks.npz``: point tracks made here or elsewhere (xy, visible, ids and, optionally,
confidence and own_motion arrays)."""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from tt_viz.io.atomic import atomic_destination
from tt_viz.io.errors import InputError, npz_error

__all__ = [
    "ToolPose",
    "Tracks",
    "check_confidence",
    "read_tracks",
    "write_tracks",
]


@dataclass(frozen=True)
class ToolPose:
    """The tool's SE(2) pose per frame as tracking measured it (e.g. from the tool masks).

    Attributes
    ----------
    tip : ndarray, shape (T, 2)
        Tool tip, pixels; NaN where not seen.
    angle : ndarray, shape (T,)
        Direction from the shaft to the tip, radians; NaN where not seen.
    seen : ndarray of bool, shape (T,)
        Frames where the pose was measured; nothing is filled in the others.
    confidence : ndarray, shape (T,)
        Confidence in [0, 1], 0 where not seen.
    """

    tip: NDArray[np.float64]
    angle: NDArray[np.float64]
    seen: NDArray[np.bool_]
    confidence: NDArray[np.float64]

    @property
    def n_frames(self) -> int:
        return int(self.seen.shape[0])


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
    confidence : ndarray, shape (T, N), optional
        The tracker's score in [0, 1] per point and frame, or None when the source gave none
        (then 1 where visible and 0 where hidden: see :attr:`effective_confidence`).
    tool_pose : ToolPose, optional
        The tool pose where the tracker measured it directly (from the masks), handed to the
        model as it is instead of being rebuilt from the tool landmarks; not stored in
        ``tracks.npz`` (None there: the pose then comes from the tool landmarks).
    own_motion : ndarray of bool, shape (T, N), optional
        Where the tracker followed a point on its own evidence: its motion disagreed with its
        region's for long enough (a tissue label on an instrument, tissue moving unlike its
        region), so it was not pulled to its region; None when the source says nothing.
    """

    xy: NDArray[np.float64]
    visible: NDArray[np.bool_]
    ids: NDArray[np.str_]
    confidence: NDArray[np.float64] | None = None
    tool_pose: ToolPose | None = None
    own_motion: NDArray[np.bool_] | None = None

    @property
    def n_frames(self) -> int:
        return int(self.xy.shape[0])

    @property
    def effective_confidence(self) -> NDArray[np.float64]:
        """The confidence, shape (T, N): the stored one, or 1 where visible and 0 where not."""
        if self.confidence is None:
            return self.visible.astype(np.float64)
        return np.asarray(self.confidence, dtype=np.float64)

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
                f"(first: frame {t}, landmark {str(ids[n])!r})"
            )
        if len(set(ids.tolist())) != len(ids):
            raise InputError(f"{source}: 'ids' has duplicates")
        if self.confidence is not None:
            check_confidence(self.confidence, xy.shape[:2], source)
        if self.own_motion is not None:
            own = np.asarray(self.own_motion)
            if own.shape != xy.shape[:2]:
                raise InputError(
                    f"{source}: 'own_motion' must have shape {xy.shape[:2]} to match 'xy', got "
                    f"{own.shape}"
                )
            if own.dtype != np.bool_:
                raise InputError(f"{source}: 'own_motion' must be boolean, got dtype {own.dtype}")
        if self.tool_pose is not None and self.tool_pose.n_frames != xy.shape[0]:
            raise InputError(
                f"{source}: the tool pose has {self.tool_pose.n_frames} frames, the tracks "
                f"{xy.shape[0]}"
            )
        return self

    def select(self, ids: NDArray[np.str_] | list[str], source: str = "tracks") -> Tracks:
        """Reorder to ``ids``; raise if any is missing."""
        index = {lid: i for i, lid in enumerate(self.ids.tolist())}
        missing = [lid for lid in ids if lid not in index]
        if missing:
            raise InputError(
                f"{source}: no track for landmark id(s) {', '.join(map(str, missing[:5]))} of "
                "landmarks.json"
            )
        order = np.array([index[lid] for lid in ids], dtype=np.intp)
        conf = None if self.confidence is None else self.confidence[:, order]
        own = None if self.own_motion is None else self.own_motion[:, order]
        return Tracks(
            xy=self.xy[:, order],
            visible=self.visible[:, order],
            ids=self.ids[order],
            confidence=conf,
            tool_pose=self.tool_pose,
            own_motion=own,
        )


def check_confidence(
    confidence: NDArray[np.generic], shape: tuple[int, ...], source: str = "tracks"
) -> None:
    """Check a confidence array: numeric, shape ``shape`` (T, N), finite, within [0, 1].

    Raises
    ------
    InputError
        Naming ``source`` and the problem.
    """
    c = np.asarray(confidence)
    if c.dtype == object or not (np.issubdtype(c.dtype, np.number) or c.dtype == np.bool_):
        raise InputError(f"{source}: 'confidence' must be numeric, got dtype {c.dtype}")
    if c.shape != tuple(shape):
        raise InputError(
            f"{source}: 'confidence' must have shape {tuple(shape)} to match 'xy', got {c.shape}"
        )
    c = c.astype(np.float64)
    if not np.isfinite(c).all():
        raise InputError(
            f"{source}: 'confidence' has {int((~np.isfinite(c)).sum())} non-finite value(s)"
        )
    if c.size and (c.min() < 0.0 or c.max() > 1.0):
        raise InputError(
            f"{source}: 'confidence' must lie in [0, 1], got values in "
            f"[{c.min():.3g}, {c.max():.3g}]"
        )


def read_tracks(path: str | Path) -> Tracks:
    """Read and validate ``tracks.npz``."""
    path = Path(path)
    source = str(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in ("xy", "visible", "ids") if k not in data]
            if missing:
                raise InputError(
                    f"{source}: not a tracks file: it lacks the array(s) {', '.join(missing)} "
                    "(a tracks.npz holds xy, visible and ids)"
                )
            xy = np.asarray(data["xy"])
            visible = np.asarray(data["visible"])
            ids = np.asarray(data["ids"])
            confidence = np.asarray(data["confidence"]) if "confidence" in data else None
            own = np.asarray(data["own_motion"]) if "own_motion" in data else None
    except FileNotFoundError:
        raise InputError(f"{source}: file not found") from None
    except (zipfile.BadZipFile, ValueError, OSError) as err:
        if isinstance(err, InputError):
            raise
        raise npz_error(source, err, "a tracks file") from None
    if not np.issubdtype(xy.dtype, np.number):
        raise InputError(f"{source}: 'xy' must be numeric, got dtype {xy.dtype}")
    if visible.dtype != np.bool_:
        if not np.issubdtype(visible.dtype, np.number) or not np.isin(visible, (0, 1)).all():
            raise InputError(f"{source}: 'visible' must be boolean (or 0/1)")
    if not (np.issubdtype(ids.dtype, np.str_) or ids.dtype == object):
        raise InputError(f"{source}: 'ids' must be strings, got dtype {ids.dtype}")
    if confidence is not None:
        if not (np.issubdtype(confidence.dtype, np.number) or confidence.dtype == np.bool_):
            raise InputError(
                f"{source}: 'confidence' must be numeric, got dtype {confidence.dtype}"
            )
        confidence = confidence.astype(np.float64)  # shape and range: checked by validate
    if own is not None:
        if own.dtype != np.bool_:
            if not np.issubdtype(own.dtype, np.number) or not np.isin(own, (0, 1)).all():
                raise InputError(f"{source}: 'own_motion' must be boolean (or 0/1)")
            own = own.astype(bool)
    tracks = Tracks(
        xy=xy.astype(np.float64),
        visible=visible.astype(bool),
        ids=ids.astype(str),
        confidence=confidence,
        own_motion=own,
    )
    return tracks.validate(source)


def write_tracks(path: str | Path, tracks: Tracks) -> None:
    """Write ``tracks.npz`` atomically (temporary file, then rename); ``confidence`` and
    ``own_motion`` only when the tracks have them."""
    tracks.validate(str(path))
    arrays = {
        "xy": np.asarray(tracks.xy, dtype=np.float64),
        "visible": np.asarray(tracks.visible, dtype=bool),
        "ids": np.asarray(tracks.ids, dtype=str),
    }
    if tracks.confidence is not None:
        arrays["confidence"] = np.asarray(tracks.confidence, dtype=np.float64)
    if tracks.own_motion is not None:
        arrays["own_motion"] = np.asarray(tracks.own_motion, dtype=bool)
    with atomic_destination(path, suffix=".npz") as tmp:
        np.savez_compressed(tmp, **arrays)
