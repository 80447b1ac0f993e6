"""Point-tracking labels: the STIR challenge's start/end points and TAP-Vid's tracks.

STIR
----
STIRMetrics' ``write2dgtjson.py`` writes two JSON files, ``gt_positions_start_<n>_<suffix>.json``
and ``gt_positions_end_<n>_<suffix>.json``, each one object mapping a sequence (the clip's left
folder, e.g. ``"/workspace/data/11/left/seq26"``) to a list of ``[x, y]`` points in pixels of the
full-resolution frames: the centres of the segmented infrared tattoos on the clip's first frame
(start) and its last frame (end). The two lists are segmented separately, so they need not have
the same length or order: STIR scores each tracked end point against the *nearest* end label.
There is no visibility (every label point is seen). :func:`read_stir_labels` takes both files
(or the start file alone when the end file sits beside it with ``start`` replaced by ``end`` in
its name) and gives ``Labels`` on frames ``0`` and ``n_frames - 1`` with ``paired=False``.

TAP-Vid
-------
Per video, ``points`` (N, T, 2) float, ``(x, y)`` normalised to [0, 1] of the frame's width and
height, and ``occluded`` (N, T) bool, optionally ``video`` (T, H, W, 3) uint8 (or, as in
TAP-Vid-Kinetics, a list of T encoded JPEG frames). :func:`read_tapvid_labels` reads them from an
``.npz`` (those keys) or from a pickle as TAP-Vid ships it: one video's dict, a dict of videos by
name (TAP-Vid-DAVIS) or a list of videos (TAP-Vid-Kinetics / RGB-Stacking, named ``"0"``,
``"1"``, ...). Pixels are ``x * W``, ``y * H`` (the image's edges are 0 and 1), with ``(W, H)``
from ``size=`` or from the video. Pickles are read with an unpickler that only rebuilds numpy
arrays and plain containers; any other object in the file is refused.
"""

from __future__ import annotations

import json
import pickle
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tt_viz.io.errors import InputError, npz_error

__all__ = ["Labels", "read_stir_labels", "read_tapvid_labels"]


@dataclass(frozen=True)
class Labels:
    """Labelled point positions on some frames of a sequence.

    Attributes
    ----------
    frames : ndarray of int, shape (F,)
        The labelled frames, increasing.
    xy : ndarray, shape (F, N, 2)
        Positions in pixels; NaN where ``visible`` is False and no position is known.
    visible : ndarray of bool, shape (F, N)
        Whether each label point is seen (``paired``) or present (not ``paired``).
    size : (W, H) or None
        Frame size in pixels when the labels give it.
    paired : bool
        True when column ``n`` is the same physical point on every frame (TAP-Vid); False when
        each frame's points are an unordered set, padded with NaN / not visible (STIR).
    sequence : str or None
        The sequence or video the labels were read for.
    """

    frames: NDArray[np.intp]
    xy: NDArray[np.float64]
    visible: NDArray[np.bool_]
    size: tuple[int, int] | None = None
    paired: bool = True
    sequence: str | None = None

    @property
    def n_points(self) -> int:
        return int(self.xy.shape[1])


def _pick(names: Sequence[str], sequence: str | None, source: str) -> str:
    """One name from ``names``: exact, else the unique name ending in ``/sequence``."""
    if sequence is None:
        if len(names) == 1:
            return names[0]
        shown = ", ".join(repr(str(s)) for s in list(names)[:3])
        raise InputError(
            f"{source}: holds {len(names)} sequences; pick one with --sequence NAME (e.g. {shown})"
        )
    if sequence in names:
        return sequence
    tail = "/" + sequence.strip("/")
    hits = [s for s in names if s.rstrip("/").endswith(tail)]
    if len(hits) == 1:
        return hits[0]
    if hits:
        raise InputError(
            f"{source}: sequence {sequence!r} is ambiguous ({len(hits)} match, e.g. "
            f"{str(hits[0])!r})"
        )
    shown = ", ".join(repr(str(s)) for s in list(names)[:3])
    raise InputError(f"{source}: no sequence {sequence!r} (it holds {len(names)}: {shown}, ...)")


# ---------------------------------------------------------------------------- STIR


def _read_json_object(path: Path) -> dict[str, Any]:
    source = str(path)
    if not path.is_file():
        raise InputError(f"{source}: file not found")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise InputError(f"{source}: not valid JSON ({err})") from None
    if not isinstance(data, dict) or not data:
        raise InputError(f"{source}: expected a JSON object {{sequence: [[x, y], ...]}}")
    return data


def _stir_points(value: Any, name: str, source: str) -> NDArray[np.float64]:
    try:
        pts = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{source}: sequence {name!r} is not a list of [x, y] points") from None
    if pts.ndim != 2 or pts.shape[1] != 2:
        if pts.size == 0:
            raise InputError(f"{source}: sequence {name!r} has no points")
        raise InputError(
            f"{source}: sequence {name!r} must be a list of [x, y] points, got shape {pts.shape}"
        )
    if pts.shape[0] == 0:
        raise InputError(f"{source}: sequence {name!r} has no points")
    if not np.isfinite(pts).all():
        raise InputError(f"{source}: sequence {name!r} has non-finite coordinates")
    return pts


def _end_beside(start: Path) -> Path:
    name = start.name
    i = name.rfind("start")
    if i < 0:
        raise InputError(
            f"{start}: give the end-points file too (STIR labels are a start and an end file)"
        )
    return start.with_name(name[:i] + "end" + name[i + len("start") :])


def read_stir_labels(
    paths: Sequence[str | Path] | str | Path,
    *,
    n_frames: int,
    sequence: str | None = None,
) -> Labels:
    """Read STIR's start and end point labels for one sequence.

    Parameters
    ----------
    paths : ``(start, end)`` JSON files, or the start file alone (the end file is then its
        sibling with ``start`` replaced by ``end`` in the name, as STIRMetrics names them). Two
        files are told apart by ``start`` / ``end`` in their names when both names say, else
        taken in the order given.
    n_frames : the tracked sequence's frame count T: the end points label frame T - 1.
    sequence : which sequence: its full key, or a unique ending of it (``"11/left/seq26"``,
        ``"seq26"``); optional when the files hold one.

    Returns
    -------
    Labels
        ``frames`` ``[0, T - 1]``; ``xy`` (2, M, 2) with M the larger of the two point counts
        (the shorter row padded with NaN, not visible); ``paired=False``; ``size`` None.

    Raises
    ------
    InputError
        Naming the file: missing, not JSON, not ``{sequence: [[x, y], ...]}``, no such sequence,
        an empty or non-finite point list, or a sequence missing from the end file.
    """
    if isinstance(paths, (str, Path)):
        paths = [paths]
    files = [Path(p) for p in paths]
    if len(files) == 1:
        files.append(_end_beside(files[0]))
    if len(files) != 2:
        raise InputError(
            f"{files[0]}: STIR labels are a start and an end file; got {len(files)} files"
        )
    start, end = files
    if "start" in end.name and "end" in start.name and "start" not in start.name:
        start, end = end, start
    if n_frames < 2:
        raise InputError(f"{start}: STIR labels need tracks of at least 2 frames, got {n_frames}")
    start_data = _read_json_object(start)
    end_data = _read_json_object(end)
    name = _pick(list(start_data), sequence, str(start))
    if name not in end_data:
        raise InputError(f"{end}: no sequence {name!r} (it is in {start})")
    p0 = _stir_points(start_data[name], name, str(start))
    p1 = _stir_points(end_data[name], name, str(end))
    m = max(len(p0), len(p1))
    xy = np.full((2, m, 2), np.nan)
    visible = np.zeros((2, m), bool)
    xy[0, : len(p0)], visible[0, : len(p0)] = p0, True
    xy[1, : len(p1)], visible[1, : len(p1)] = p1, True
    return Labels(
        frames=np.array([0, n_frames - 1], dtype=np.intp),
        xy=xy,
        visible=visible,
        size=None,
        paired=False,
        sequence=name,
    )


# ---------------------------------------------------------------------------- TAP-Vid


def _numpy_global(module: str, name: str) -> Any:
    import importlib

    # numpy 2 moved numpy.core to numpy._core; pickles written by numpy 1 name the old module.
    for mod in (module.replace("numpy.core.", "numpy._core.", 1), module):
        try:
            return getattr(importlib.import_module(mod), name)
        except (ImportError, AttributeError):
            continue
    raise pickle.UnpicklingError(f"cannot find {module}.{name}")


_ALLOWED = {
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("_codecs", "encode"),
    ("builtins", "dict"),
    ("builtins", "list"),
    ("builtins", "tuple"),
    ("builtins", "bytes"),
    ("builtins", "bytearray"),
    ("collections", "OrderedDict"),
}
_NUMPY_CORE = {
    ("multiarray", "_reconstruct"),
    ("multiarray", "scalar"),
    ("numeric", "_frombuffer"),
}


class _ArrayUnpickler(pickle.Unpickler):
    """Rebuilds numpy arrays, numpy scalars and plain containers; refuses any other global."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _ALLOWED:
            return super().find_class(module, name)
        for core in ("numpy.core.", "numpy._core."):
            if module.startswith(core) and (module[len(core) :], name) in _NUMPY_CORE:
                return _numpy_global(module, name)
        raise pickle.UnpicklingError(f"refused to load {module}.{name}")


def _unpickle(path: Path) -> Any:
    source = str(path)
    try:
        with path.open("rb") as fh:
            return _ArrayUnpickler(fh, encoding="latin1").load()
    except pickle.UnpicklingError as err:
        raise InputError(
            f"{source}: not a TAP-Vid pickle of arrays ({err}); only numpy arrays and plain "
            "containers are loaded"
        ) from None
    except (EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError) as err:
        raise InputError(f"{source}: not a readable pickle ({type(err).__name__}: {err})") from None


def _read_npz(path: Path) -> dict[str, Any]:
    source = str(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            if not hasattr(data, "files"):
                raise InputError(f"{source}: expected an .npz with 'points' and 'occluded'")
            return {k: np.asarray(data[k]) for k in data.files}
    except InputError:
        raise
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as err:
        raise npz_error(source, err, "a TAP-Vid labels file") from None


def _video_size(video: Any, n_frames: int, source: str) -> tuple[int, int]:
    if isinstance(video, np.ndarray) and video.dtype != object:
        if video.ndim != 4 or video.shape[-1] not in (1, 3, 4):
            raise InputError(f"{source}: 'video' must have shape (T, H, W, 3), got {video.shape}")
        if video.shape[0] != n_frames:
            raise InputError(
                f"{source}: 'video' has {video.shape[0]} frames, 'points' has {n_frames}"
            )
        return int(video.shape[2]), int(video.shape[1])
    frames = list(video) if isinstance(video, (list, tuple, np.ndarray)) else []
    if frames and isinstance(frames[0], (bytes, bytearray, np.bytes_)):
        import cv2

        img = cv2.imdecode(np.frombuffer(bytes(frames[0]), np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError(f"{source}: the first frame of 'video' is not a decodable image")
        return int(img.shape[1]), int(img.shape[0])
    raise InputError(f"{source}: 'video' is neither a (T, H, W, 3) array nor encoded frames")


def read_tapvid_labels(
    path: str | Path,
    *,
    size: tuple[int, int] | None = None,
    sequence: str | None = None,
) -> Labels:
    """Read one video's TAP-Vid labels in pixels.

    Parameters
    ----------
    path : ``.npz`` (``points``, ``occluded``, optional ``video``) or a TAP-Vid pickle (any
        other name; see the module docstring).
    size : ``(W, H)`` of the frames the tracks are in (default: the file's video size).
    sequence : the video's name (or index, for a list) when the file holds several.

    Returns
    -------
    Labels
        ``frames`` ``0 .. T-1``; ``xy`` (T, N, 2) pixels; ``visible`` = not occluded, (T, N);
        ``paired=True``; ``size`` ``(W, H)``.

    Raises
    ------
    InputError
        Naming the file: unreadable, a refused pickle, no or several videos without
        ``sequence``, missing or wrong-shaped ``points`` / ``occluded``, non-finite points,
        coordinates that are not normalised, no frame size.
    """
    path = Path(path)
    source = str(path)
    if not path.is_file():
        raise InputError(f"{source}: file not found")
    with path.open("rb") as fh:
        is_zip = fh.read(4) == b"PK\x03\x04"
    data: Any = _read_npz(path) if is_zip or path.suffix.lower() == ".npz" else _unpickle(path)

    name = sequence
    if isinstance(data, (list, tuple)):
        names = [str(i) for i in range(len(data))]
        if not names:
            raise InputError(f"{source}: holds no videos")
        name = _pick(names, sequence, source)
        data = data[int(name)]
    elif isinstance(data, dict) and "points" not in data:
        names = [str(k) for k in data]
        if not names:
            raise InputError(f"{source}: holds no videos")
        name = _pick(names, sequence, source)
        data = {str(k): v for k, v in data.items()}[name]
    if not isinstance(data, dict):
        raise InputError(f"{source}: expected a dict with 'points' and 'occluded'")
    missing = [k for k in ("points", "occluded") if k not in data]
    if missing:
        raise InputError(
            f"{source}: missing {missing} (found {sorted(str(k) for k in data)[:6]})"
            + (f" in video {name!r}" if name is not None else "")
        )
    points = np.asarray(data["points"])
    occluded = np.asarray(data["occluded"])
    if points.dtype == object or not np.issubdtype(points.dtype, np.number):
        raise InputError(f"{source}: 'points' must be numeric, got dtype {points.dtype}")
    if points.ndim != 3 or points.shape[-1] != 2 or min(points.shape[:2]) < 1:
        raise InputError(f"{source}: 'points' must have shape (N, T, 2), got {points.shape}")
    n, t_count = points.shape[:2]
    if occluded.shape != (n, t_count):
        raise InputError(
            f"{source}: 'occluded' must have shape {(n, t_count)} to match 'points', got "
            f"{occluded.shape}"
        )
    if occluded.dtype != np.bool_ and not (
        np.issubdtype(occluded.dtype, np.number) and np.isin(occluded, (0, 1)).all()
    ):
        raise InputError(f"{source}: 'occluded' must be boolean (or 0/1)")
    visible = ~occluded.astype(bool).T  # (T, N)
    xy = points.astype(np.float64).transpose(1, 0, 2)  # (T, N, 2)
    seen = xy[visible]
    if not np.isfinite(seen).all():
        raise InputError(f"{source}: 'points' has non-finite coordinates on visible frames")
    if seen.size and (seen.min() < -0.05 or seen.max() > 1.05):
        raise InputError(
            f"{source}: 'points' must be normalised to [0, 1] (TAP-Vid's convention), got "
            f"values in [{seen.min():.3g}, {seen.max():.3g}]"
        )
    if size is None:
        if "video" not in data:
            raise InputError(
                f"{source}: points are normalised to [0, 1] and the file has no 'video'; give "
                "the frame size (--size WxH)"
            )
        size = _video_size(data["video"], t_count, source)
    w, h = size
    if not (w > 0 and h > 0):
        raise InputError(f"{source}: frame size must be positive, got {size}")
    return Labels(
        frames=np.arange(t_count, dtype=np.intp),
        xy=xy * np.array([w, h], dtype=np.float64),
        visible=visible,
        size=(int(w), int(h)),
        paired=True,
        sequence=name,
    )
