"""Point tracks made elsewhere (LocoTrack, TAPIR / BootsTAPIR, CoTracker) as :class:`Tracks`.

Converters
----------
:func:`tracks_from_locotrack`, :func:`tracks_from_tapir` and :func:`tracks_from_cotracker` take
the arrays those models return, in their own layouts, and give ``Tracks`` (``xy`` (T, N, 2),
``visible`` (T, N), and ``confidence`` (T, N) where the source gives a probability: LocoTrack /
TAPIR's ``(1 - sigmoid(occ)) * (1 - sigmoid(dist))`` from logits, CoTracker's visibility
probability; boolean visibility gives none):

=========== ====================== ========================================= ==============
format      tracks                 visibility                                queries
=========== ====================== ========================================= ==============
locotrack   (N, T, 2) or           ``occlusion`` logits (N, T), optional     (N, 3) as
            (1, N, T, 2), (x, y)   ``expected_dist`` logits (N, T): visible   ``(t, y, x)``
                                   where ``(1 - sigmoid(occ)) *
                                   (1 - sigmoid(dist)) > 0.5``; or boolean
                                   ``occluded`` (True = hidden)
tapir       as locotrack           as locotrack (the TAPIR colab's            ``(t, y, x)``
                                   ``visibles`` (N, T) bool also accepted)
cotracker   (T, N, 2) or           ``visibility`` (T, N) or (1, T, N): bool,  ``(t, x, y)``
            (1, T, N, 2), (x, y)   or a probability (visible above 0.5)
=========== ====================== ========================================= ==============

Coordinates (x right, y down, pixels) are converted from each model's pixel convention by
:func:`tt_viz.io.model_coords.from_model_xy`, the function the torch adapter uses: LocoTrack and
TAPIR put pixel centres at half-integers, as this project does (unchanged); CoTracker puts them at
integers (its bilinear sampling and its own resizing, ``align_corners=True``), so CoTracker's
tracks and queries gain half a pixel. Query CoTracker at ``landmark - 0.5`` (what the adapter
does) to track the annotated points exactly.

Files
-----
:func:`import_tracks` reads an ``.npz`` (or an ``.npy`` holding only the tracks array: then every
point is visible) with these keys (the first name found is used):

- locotrack / tapir: ``tracks`` | ``pred_tracks``; ``occlusion`` | ``occlusions`` | ``occluded``
  (logits, or bool); ``expected_dist`` (optional); or instead of occlusion ``visibles`` |
  ``visible`` | ``visibility`` (bool, (N, T)); ``queries`` | ``query_points`` (optional,
  ``(t, y, x)``).
- cotracker: ``tracks`` | ``pred_tracks``; ``visibility`` | ``pred_visibility`` | ``visibles`` |
  ``visible`` (optional: all visible without it); ``queries`` (optional, ``(t, x, y)``).
- any format: ``ids`` (N,) str (optional: then points are matched to landmarks by id);
  ``video_size`` (2,) ``[width, height]`` of the frames the model saw (optional, see below).

Points are matched to the annotation's landmarks (``match=``):

- ``"ids"``: by the file's ``ids``;
- ``"queries"``: each landmark to the nearest imported point on the annotated frame, within
  ``tolerance`` pixels, one to one (extra imported points are dropped); a point's position there is
  its query when the query is on the annotated frame, else its track;
- ``"order"``: the i-th point is the i-th landmark (counts must agree);
- ``"auto"`` (default): ids if the file has them, else queries if it has them, else order.

(``cluster-csv`` files are matched by position, see :mod:`tt_viz.io.cluster_csv`.)

Whatever the matching, the imported positions on the annotated frame must then lie within
``tolerance`` pixels of the annotated ones (every point, seen there or not), else the file is
refused with how many points disagree and by how much: a file of another video, of another query
set or in another convention (say CoTracker output with every point at (0, 0)) is not matched
quietly by order.

Resized coordinates: models are often run on a resized video (LocoTrack's demo: 256 x 256). Give
``video_size=(w, h)`` of that video (or store it in the file) and ``frame_size=(W, H)`` of the
session's frames; coordinates (tracks and queries) are scaled by ``(W / w, H / h)`` (pixel-corner
convention: the image's edges map onto each other).

``format="cluster-csv"``: the CSV of a LocoTrack click-to-cluster front end, read by
:mod:`tt_viz.io.cluster_csv` (see there; its clusters and the tool landmarks need more than
``Tracks``: :func:`tt_viz.io.cluster_csv.import_cluster_csv` returns them).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tt_viz.io.cluster_csv import import_cluster_csv
from tt_viz.io.errors import InputError
from tt_viz.io.landmarks import Annotation
from tt_viz.io.matching import check_annotated_positions, match_nearest
from tt_viz.io.model_coords import from_model_xy, import_scale
from tt_viz.io.tracks import Tracks

__all__ = [
    "FORMATS",
    "import_tracks",
    "tracks_from_cotracker",
    "tracks_from_locotrack",
    "tracks_from_tapir",
]

FORMATS = ("locotrack", "tapir", "cotracker", "cluster-csv")
MATCH = ("auto", "ids", "queries", "order")

_KEYS = {
    "tracks": ("tracks", "pred_tracks"),
    "occlusion": ("occlusion", "occlusions", "occluded"),
    "expected_dist": ("expected_dist",),
    "visibles": ("visibles", "visible", "visibility", "pred_visibility"),
    "queries": ("queries", "query_points"),
}


def _float_array(a: ArrayLike, name: str, source: str) -> NDArray[np.float64]:
    arr = np.asarray(a)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
        raise InputError(f"{source}: '{name}' must be numeric, got dtype {arr.dtype}")
    return arr.astype(np.float64)


def _squeeze_batch(arr: NDArray, ndim: int, name: str, layout: str, source: str) -> NDArray:
    if arr.ndim == ndim + 1:
        if arr.shape[0] != 1:
            raise InputError(
                f"{source}: '{name}' has a batch of {arr.shape[0]}; expected {layout} or a batch "
                "of 1"
            )
        arr = arr[0]
    if arr.ndim != ndim:
        raise InputError(f"{source}: '{name}' must have shape {layout}, got {arr.shape}")
    return arr


def _check_finite(arr: NDArray, name: str, source: str) -> None:
    bad = ~np.isfinite(arr)
    if bad.any():
        raise InputError(f"{source}: '{name}' has {int(bad.sum())} non-finite value(s) (NaN/inf)")


def _ids(ids: Sequence[str] | NDArray | None, n: int, source: str) -> NDArray[np.str_]:
    if ids is None:
        return np.array([f"point_{i}" for i in range(n)], dtype=str)
    out = np.asarray(ids).astype(str).reshape(-1)
    if out.shape[0] != n:
        raise InputError(f"{source}: {out.shape[0]} ids given for {n} tracked points")
    return out


def _sigmoid(x: NDArray) -> NDArray[np.float64]:
    return 0.5 * (1.0 + np.tanh(0.5 * np.asarray(x, dtype=np.float64)))


def tracks_from_locotrack(
    tracks: ArrayLike,
    occlusion: ArrayLike,
    expected_dist: ArrayLike | None = None,
    ids: Sequence[str] | NDArray | None = None,
    *,
    scale: ArrayLike | None = None,
    threshold: float = 0.5,
    source: str = "locotrack output",
) -> Tracks:
    """``Tracks`` from LocoTrack's outputs.

    Parameters
    ----------
    tracks : array, shape (N, T, 2) or (1, N, T, 2)
        Positions ``(x, y)`` in pixels, pixel centres at half-integers (as here).
    occlusion : array, shape (N, T) or (1, N, T)
        Occlusion logits, or booleans (True = occluded).
    expected_dist : array, shape (N, T) or (1, N, T), optional
        Expected-distance logits (uncertainty); with it a point is visible where
        ``(1 - sigmoid(occlusion)) * (1 - sigmoid(expected_dist)) > threshold``.
    ids : N landmark ids (default ``point_<i>``).
    scale : ``(sx, sy)`` multiplying the coordinates (e.g. frame size / model input size).
    threshold : visibility threshold.
    source : names the data in error messages (the file, say).

    Returns
    -------
    Tracks
        With ``confidence`` the visibility probability ``p`` (T, N) when ``occlusion`` holds logits
        or ``expected_dist`` is given; None for boolean occlusion alone.

    Raises
    ------
    InputError
        On wrong shapes, non-finite values or an id count that does not match.
    """
    xy = _squeeze_batch(_float_array(tracks, "tracks", source), 3, "tracks", "(N, T, 2)", source)
    if xy.shape[-1] != 2:
        raise InputError(f"{source}: 'tracks' must have shape (N, T, 2), got {xy.shape}")
    n, t = xy.shape[:2]
    occ_raw = np.asarray(occlusion)
    occ = _squeeze_batch(occ_raw, 2, "occlusion", "(N, T)", source)
    if occ.shape != (n, t):
        raise InputError(f"{source}: 'occlusion' must have shape {(n, t)}, got {occ.shape}")
    has_probability = occ.dtype != np.bool_ or expected_dist is not None
    if occ.dtype == np.bool_:
        p = (~occ).astype(np.float64)
    else:
        occ_f = _float_array(occ, "occlusion", source)
        _check_finite(occ_f, "occlusion", source)
        p = 1.0 - _sigmoid(occ_f)
    if expected_dist is not None:
        d = _squeeze_batch(
            _float_array(expected_dist, "expected_dist", source),
            2,
            "expected_dist",
            "(N, T)",
            source,
        )
        if d.shape != (n, t):
            raise InputError(f"{source}: 'expected_dist' must have shape {(n, t)}, got {d.shape}")
        _check_finite(d, "expected_dist", source)
        p = p * (1.0 - _sigmoid(d))
    _check_finite(xy, "tracks", source)
    visible = p > threshold
    return Tracks(
        xy=from_model_xy(xy.transpose(1, 0, 2), "locotrack", scale),
        visible=visible.T.copy(),
        ids=_ids(ids, n, source),
        confidence=np.clip(p.T, 0.0, 1.0) if has_probability else None,
    ).validate(source)


def tracks_from_tapir(
    tracks: ArrayLike,
    occluded: ArrayLike,
    expected_dist: ArrayLike | None = None,
    ids: Sequence[str] | NDArray | None = None,
    *,
    scale: ArrayLike | None = None,
    threshold: float = 0.5,
    source: str = "tapir output",
) -> Tracks:
    """``Tracks`` from TAPIR / BootsTAPIR outputs (same layout as LocoTrack's).

    Parameters
    ----------
    tracks : array, shape (N, T, 2) or (1, N, T, 2), ``(x, y)`` pixels.
    occluded : array, shape (N, T) or (1, N, T): occlusion logits, or booleans (True = occluded).
    expected_dist : array, shape (N, T), optional, expected-distance logits.
    ids, scale, threshold, source : as :func:`tracks_from_locotrack`.
    """
    return tracks_from_locotrack(
        tracks, occluded, expected_dist, ids, scale=scale, threshold=threshold, source=source
    )


def tracks_from_cotracker(
    tracks: ArrayLike,
    visibility: ArrayLike | None = None,
    ids: Sequence[str] | NDArray | None = None,
    *,
    scale: ArrayLike | None = None,
    threshold: float = 0.5,
    source: str = "cotracker output",
) -> Tracks:
    """``Tracks`` from CoTracker's outputs.

    Parameters
    ----------
    tracks : array, shape (T, N, 2) or (1, T, N, 2)
        Positions ``(x, y)`` in pixels (``pred_tracks``), pixel centres at integers (CoTracker's
        convention): half a pixel is added, then ``scale`` applied
        (:func:`tt_viz.io.model_coords.from_model_xy`).
    visibility : array, shape (T, N) or (1, T, N), optional
        Booleans, or probabilities (visible above ``threshold``; kept, clipped to [0, 1], as the
        tracks' ``confidence``); all visible if None.
    ids, scale, source : as :func:`tracks_from_locotrack`.
    """
    xy = _squeeze_batch(_float_array(tracks, "tracks", source), 3, "tracks", "(T, N, 2)", source)
    if xy.shape[-1] != 2:
        raise InputError(f"{source}: 'tracks' must have shape (T, N, 2), got {xy.shape}")
    t, n = xy.shape[:2]
    confidence = None
    if visibility is None:
        visible = np.ones((t, n), bool)
    else:
        v = _squeeze_batch(np.asarray(visibility), 2, "visibility", "(T, N)", source)
        if v.shape != (t, n):
            raise InputError(f"{source}: 'visibility' must have shape {(t, n)}, got {v.shape}")
        if v.dtype == np.bool_:
            visible = v.copy()
        else:
            vf = _float_array(v, "visibility", source)
            _check_finite(vf, "visibility", source)
            visible = vf > threshold
            confidence = np.clip(vf, 0.0, 1.0)
    _check_finite(xy, "tracks", source)
    return Tracks(
        xy=from_model_xy(xy, "cotracker", scale),
        visible=visible,
        ids=_ids(ids, n, source),
        confidence=confidence,
    ).validate(source)


def _get(data: dict[str, NDArray], role: str) -> NDArray | None:
    for key in _KEYS[role]:
        if key in data:
            return data[key]
    return None


ACCEPTED = {
    "locotrack": "tracks (N, T, 2) and occlusion (N, T); optional expected_dist (N, T), "
    "queries (N, 3)",
    "cotracker": "tracks (T, N, 2); optional visibility (T, N), queries (N, 3)",
}
"""An imported file's arrays per format (tapir as locotrack), for the errors."""


def _refused(source: str, format: str, problem: str) -> InputError:
    """A file :func:`import_tracks` cannot read: the problem, then what it reads instead."""
    arrays = ACCEPTED["cotracker" if format == "cotracker" else "locotrack"]
    return InputError(
        f"{source}: not {format} output tt-viz can read ({problem}); it reads an .npz of "
        f"numeric arrays ({arrays}; ids (N,) as strings) or an .npy of the tracks alone"
    )


def _read(path: Path, format: str = "locotrack") -> dict[str, NDArray]:
    source = str(path)
    if not path.is_file():
        raise InputError(f"{source}: file not found")
    try:
        if path.suffix.lower() == ".npy":
            return {"tracks": np.load(path, allow_pickle=False)}
        with np.load(path, allow_pickle=False) as data:
            if not hasattr(data, "files"):
                return {"tracks": np.asarray(data)}
            out = {}
            for k in data.files:
                try:
                    out[k] = np.asarray(data[k])
                except ValueError as err:
                    if "Object arrays" not in str(err):
                        raise
                    kind = "strings" if k == "ids" else "numbers"
                    raise _refused(
                        source, format, f"its array {k!r} holds Python objects, not {kind}"
                    ) from None
            return out
    except InputError:
        raise
    except (ValueError, OSError, EOFError) as err:
        message = str(err)
        if "Object arrays" in message:
            problem = "it holds Python objects, not numbers"
        elif "allow_pickle" in message or "pickled" in message:
            problem = "neither a zip archive of arrays nor an .npy array"
        else:
            problem = f"not a readable .npz/.npy file: {message}"
        raise _refused(source, format, problem) from None


def import_tracks(
    path: str | Path,
    format: str,
    annotation: Annotation,
    *,
    match: str = "auto",
    tolerance: float = 3.0,
    video_size: tuple[float, float] | None = None,
    frame_size: tuple[int, int] | None = None,
    n_frames: int | None = None,
    threshold: float = 0.5,
    tool_tracks: Tracks | None = None,
) -> Tracks:
    """Read LocoTrack / TAPIR / CoTracker output (or a cluster CSV) from ``path`` as ``Tracks``
    of ``annotation``.

    See the module docstring for the keys per format and the matching rules.

    Parameters
    ----------
    path : an ``.npz`` (or ``.npy`` with only the tracks).
    format : ``"locotrack"``, ``"tapir"``, ``"cotracker"`` or ``"cluster-csv"`` (which matches by
        position and ignores ``match`` and ``threshold``: see :mod:`tt_viz.io.cluster_csv`;
        :func:`tt_viz.io.cluster_csv.import_cluster_csv` also gives its clusters).
    annotation : the session's landmarks; the result has its ids, in its order.
    match : ``"auto"``, ``"ids"``, ``"queries"`` or ``"order"``.
    tolerance : largest distance (pixels, after rescaling) between a landmark and the imported
        point matched to it on the annotated frame, in matching by queries and in the check that
        follows every matching.
    video_size : ``(width, height)`` of the video the model saw (overrides a ``video_size`` key).
    frame_size : ``(width, height)`` of the session's frames; needed with ``video_size``.
    n_frames : the session's frame count, checked when given.
    threshold : visibility threshold on probabilities.
    tool_tracks : cluster-csv only: tracks of the non-tissue landmarks.

    Raises
    ------
    InputError
        Naming the file and the problem: unknown format, missing or wrong-shaped arrays, NaN,
        frame or point counts that do not match, landmarks without a matching point.
    """
    path = Path(path)
    source = str(path)
    if format not in FORMATS:
        raise InputError(f"{source}: unknown format {format!r}; expected one of {list(FORMATS)}")
    if format == "cluster-csv":
        return import_cluster_csv(
            path,
            annotation,
            tolerance=tolerance,
            video_size=video_size,
            frame_size=frame_size,
            n_frames=n_frames,
            tool_tracks=tool_tracks,
        ).tracks
    if match not in MATCH:
        raise InputError(f"{source}: unknown match {match!r}; expected one of {list(MATCH)}")
    data = _read(path, format)
    tr = _get(data, "tracks")
    if tr is None:
        raise InputError(
            f"{source}: no tracks array (expected a key among {list(_KEYS['tracks'])}); "
            f"found {sorted(data)}"
        )

    # Rescaling from the model's video size to the frames.
    if video_size is None and "video_size" in data:
        vs = np.asarray(data["video_size"], dtype=np.float64).reshape(-1)
        if vs.shape != (2,):
            raise InputError(f"{source}: 'video_size' must be [width, height], got {vs.tolist()}")
        video_size = (float(vs[0]), float(vs[1]))
    scale = import_scale(video_size, frame_size, source)

    queries = _get(data, "queries")
    if format == "cotracker":
        tracks = tracks_from_cotracker(
            tr, _get(data, "visibles"), scale=scale, threshold=threshold, source=source
        )
    else:
        occ = _get(data, "occlusion")
        if occ is None and path.suffix.lower() == ".npy":
            occ = np.zeros(np.shape(tr)[:-1], bool)  # tracks alone: every point visible
        if occ is None:
            vis = _get(data, "visibles")
            if vis is None:
                raise InputError(
                    f"{source}: no occlusion array (expected a key among "
                    f"{list(_KEYS['occlusion'])} or {list(_KEYS['visibles'])}); "
                    f"found {sorted(data)}"
                )
            vis = np.asarray(vis)
            if not (
                vis.dtype == np.bool_
                or (np.issubdtype(vis.dtype, np.number) and np.isin(vis, (0, 1)).all())
            ):
                raise InputError(f"{source}: the visibility array must be boolean (or 0/1)")
            occ = ~vis.astype(bool)
        convert = tracks_from_tapir if format == "tapir" else tracks_from_locotrack
        tracks = convert(
            tr,
            occ,
            _get(data, "expected_dist"),
            scale=scale,
            threshold=threshold,
            source=source,
        )

    T = tracks.n_frames
    if n_frames is not None and T != n_frames:
        raise InputError(f"{source}: tracks have {T} frames, the session has {n_frames}")
    if annotation.frame >= T:
        raise InputError(
            f"{source}: tracks have {T} frames, but the landmarks are annotated on frame "
            f"{annotation.frame}"
        )

    file_ids = data.get("ids")
    if match == "auto":
        match = "ids" if file_ids is not None else "queries" if queries is not None else "order"
    convention = "cotracker" if format == "cotracker" else "locotrack"
    q_layout = "(t, x, y)" if format == "cotracker" else "(t, y, x)"
    matched = _match(
        tracks, annotation, match, file_ids, queries, convention, scale, tolerance, source, q_layout
    )
    check_annotated_positions(
        matched,
        annotation,
        tolerance,
        source,
        hint=f"matched by {match}: check the format ({format}: queries {q_layout}), the video size "
        "and the point order (or store 'queries' or 'ids' in the file)",
    )
    return matched


def _match(
    tracks: Tracks,
    annotation: Annotation,
    match: str,
    file_ids: NDArray | None,
    queries: NDArray | None,
    convention: str,
    scale: NDArray[np.float64] | None,
    tolerance: float,
    source: str,
    q_layout: str,
) -> Tracks:
    """``tracks`` matched to the landmarks (by ids, order or queries), in their order."""
    n = tracks.xy.shape[1]
    ann_ids = annotation.ids
    if match == "ids":
        if file_ids is None:
            raise InputError(f"{source}: match by ids, but the file has no 'ids' array")
        fid = np.asarray(file_ids).astype(str).reshape(-1)
        if fid.shape[0] != n:
            raise InputError(f"{source}: 'ids' has {fid.shape[0]} entries for {n} tracked points")
        named = replace(tracks, ids=fid).validate(source)
        return named.select(ann_ids, source)
    if match == "order":
        if n != ann_ids.size:
            raise InputError(
                f"{source}: {n} tracked points but {ann_ids.size} landmarks; match by order "
                "needs equal counts (or store 'queries' or 'ids' in the file)"
            )
        return replace(tracks, ids=ann_ids).validate(source)

    # match == "queries"
    if queries is None:
        raise InputError(f"{source}: match by queries, but the file has no 'queries' array")
    qa = _squeeze_batch(_float_array(queries, "queries", source), 2, "queries", "(N, 3)", source)
    if qa.shape != (n, 3):
        raise InputError(f"{source}: 'queries' must have shape ({n}, 3), got {qa.shape}")
    _check_finite(qa, "queries", source)
    q_t = qa[:, 0]
    q_xy = from_model_xy(qa[:, [1, 2] if convention == "cotracker" else [2, 1]], convention, scale)
    on_frame = np.abs(q_t - annotation.frame) < 0.5
    cand = np.where(on_frame[:, None], q_xy, tracks.xy[annotation.frame])
    if n < ann_ids.size:
        raise InputError(
            f"{source}: {n} tracked points for {ann_ids.size} landmarks; every landmark needs one"
        )
    order, dist = match_nearest(annotation.xy, cand)
    far = dist[np.arange(ann_ids.size), order] > tolerance
    if far.any():
        i = int(np.flatnonzero(far)[0])
        lid = str(ann_ids[i])
        raise InputError(
            f"{source}: landmark {lid!r} has no imported point within {tolerance:g} px on "
            f"frame {annotation.frame} (nearest {dist[i].min():.1f} px); check the query "
            f"convention ({q_layout} for this format) and video_size"
        )
    return replace(tracks.select(tracks.ids[order], source), ids=ann_ids).validate(source)
