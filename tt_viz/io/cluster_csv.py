"""The CSV of a LocoTrack click-to-cluster front end, as the session's tracks and regions.

The file has one row per point and frame, header
``frame,cluster,point_id,x,y,translation_x,translation_y,rotation_rad``:

- ``frame``: 0-based frame number; ``cluster``: the cluster's name (``A``, ``B``, ``C``, ...);
  ``point_id``: the point, numbered within its cluster or across all (a point is the pair
  ``(cluster, point_id)``); ``x``, ``y``: its position, pixels, LocoTrack's convention (pixel
  centres at half-integers, as here), on the video the front end ran on (``video_size`` rescales).
- No visibility column: a point's missing row on a frame means it was not tracked there, so it is
  *not visible* there; its position there is interpolated between its tracked frames (held at the
  ends) because ``Tracks`` positions are finite everywhere.
- ``translation_x``, ``translation_y``, ``rotation_rad``: the front end's rigid-motion estimate of
  the point's cluster. ``tracks.npz`` has no place for a per-cluster motion (the regions' motion is
  recomputed from the points), so these columns are optional and ignored.

Matching (:func:`import_cluster_csv`): the file's points are tissue, so they are matched to the
annotation's *tissue* landmarks, one to one, by their position on the annotated frame within
``tolerance`` pixels (a point without a row on that frame by its interpolated position); points
matched to no landmark are dropped (and counted). The tool landmarks are not in the file: their
tracks come from ``tool_tracks`` (a ``tracks.npz`` with them, e.g. ``OUT/tracks/SESSION.npz`` of a
``tt-viz run``).

Clusters become regions: where ``landmarks.json`` gives the tissue landmarks no ``cluster``, the
file's clusters are returned (:attr:`ClusterImport.clusters`, and
:meth:`ClusterImport.annotated` builds the annotation with them, for the caller to write); where it
gives every one a cluster, both groupings must be the same (names may differ), else an error names
a landmark where they part; a mix of labelled and unlabelled tissue landmarks is an error.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from tt_viz.io.errors import InputError
from tt_viz.io.landmarks import Annotation
from tt_viz.io.matching import check_annotated_positions, match_nearest
from tt_viz.io.model_coords import from_model_xy, import_scale
from tt_viz.io.tracks import Tracks

__all__ = ["COLUMNS", "ClusterImport", "ClusterTable", "import_cluster_csv", "read_cluster_csv"]

#: Columns the file must have; the front end's motion columns may follow (and are ignored).
COLUMNS = ("frame", "cluster", "point_id", "x", "y")
MOTION_COLUMNS = ("translation_x", "translation_y", "rotation_rad")


@dataclass(frozen=True)
class ClusterTable:
    """The file's points over the frames.

    Attributes
    ----------
    xy : ndarray, shape (T, N, 2)
        Positions, pixels of the file; interpolated where a point has no row.
    visible : ndarray of bool, shape (T, N)
        Where the point has a row.
    cluster : ndarray of str, shape (N,)
    point_id : ndarray of str, shape (N,)
    """

    xy: NDArray[np.float64]
    visible: NDArray[np.bool_]
    cluster: NDArray[np.str_]
    point_id: NDArray[np.str_]

    def names(self) -> list[str]:
        """``cluster/point_id`` of each point, for messages."""
        return [f"{c}/{p}" for c, p in zip(self.cluster, self.point_id, strict=True)]


def _number(text: str, column: str, line: int, source: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise InputError(f"{source}: line {line}: '{column}' is not a number ({text!r})") from None
    if not math.isfinite(v):
        raise InputError(f"{source}: line {line}: '{column}' is not finite ({text!r})")
    return v


def read_cluster_csv(path: str | Path, n_frames: int | None = None) -> ClusterTable:
    """Read the front end's CSV (see the module docstring).

    Parameters
    ----------
    path : the CSV file.
    n_frames : the session's frame count: the table's length, and no row may lie beyond it
        (default: the last frame in the file + 1).

    Raises
    ------
    InputError
        Naming the file (and the line): missing columns, a frame that is not a non-negative
        integer, non-numeric or non-finite positions, an empty cluster name, a row given twice, no
        rows, frames beyond ``n_frames``.
    """
    path = Path(path)
    source = str(path)
    try:
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            header = [h.strip() for h in reader.fieldnames or []]
            missing = [c for c in COLUMNS if c not in header]
            if missing:
                raise InputError(
                    f"{source}: missing column(s) {missing}; expected a header with "
                    f"{','.join(COLUMNS + MOTION_COLUMNS)}"
                )
            reader.fieldnames = header
            rows = []
            for line, row in enumerate(reader, start=2):
                if None in row or any(row.get(c) is None for c in COLUMNS):
                    raise InputError(f"{source}: line {line} has not as many fields as the header")
                frame = _number(row["frame"], "frame", line, source)
                if frame < 0 or frame != int(frame):
                    raise InputError(
                        f"{source}: line {line}: 'frame' must be a non-negative integer, got "
                        f"{row['frame']!r}"
                    )
                cluster, pid = row["cluster"].strip(), row["point_id"].strip()
                if not cluster or not pid:
                    raise InputError(f"{source}: line {line}: empty 'cluster' or 'point_id'")
                x = _number(row["x"], "x", line, source)
                y = _number(row["y"], "y", line, source)
                rows.append((int(frame), cluster, pid, x, y, line))
    except FileNotFoundError:
        raise InputError(f"{source}: file not found") from None
    except (UnicodeDecodeError, csv.Error) as err:
        raise InputError(f"{source}: not a readable CSV file ({err})") from None
    if not rows:
        raise InputError(f"{source}: no rows")
    last = max(r[0] for r in rows)
    T = last + 1 if n_frames is None else n_frames
    if last >= T:
        raise InputError(f"{source}: rows for frame {last}, but the session has {T} frames")
    keys = sorted({(r[1], r[2]) for r in rows}, key=_natural)
    index = {k: i for i, k in enumerate(keys)}
    xy = np.full((T, len(keys), 2), np.nan)
    seen = np.zeros((T, len(keys)), bool)
    for frame, cluster, pid, x, y, line in rows:
        i = index[(cluster, pid)]
        if seen[frame, i]:
            raise InputError(
                f"{source}: line {line}: point {pid!r} of cluster {cluster!r} has a second row "
                f"for frame {frame}"
            )
        seen[frame, i] = True
        xy[frame, i] = (x, y)
    frames = np.arange(T)
    for i in range(len(keys)):
        k = np.flatnonzero(seen[:, i])
        for d in range(2):
            xy[:, i, d] = np.interp(frames, k, xy[k, i, d])
    return ClusterTable(
        xy=xy,
        visible=seen,
        cluster=np.array([k[0] for k in keys], dtype=str),
        point_id=np.array([k[1] for k in keys], dtype=str),
    )


def _natural(key: tuple[str, str]) -> tuple:
    """Sort ``point_id`` 2 before 10."""
    c, p = key
    return (c, (0, int(p), "") if p.isdigit() else (1, 0, p))


@dataclass(frozen=True)
class ClusterImport:
    """What :func:`import_cluster_csv` brings in.

    Attributes
    ----------
    tracks : Tracks
        Every landmark, in the annotation's order (tool landmarks from ``tool_tracks``).
    clusters : dict of str to str
        The file's cluster of each tissue landmark (by landmark id).
    new_clusters : bool
        True when the annotation had no clusters for them (write :meth:`annotated`), False when
        it had the same grouping.
    dropped : tuple of str
        The file's points matched to no landmark, as ``cluster/point_id``.
    """

    tracks: Tracks
    clusters: dict[str, str]
    new_clusters: bool
    dropped: tuple[str, ...]

    def annotated(self, annotation: Annotation) -> Annotation:
        """``annotation`` with the file's clusters on its tissue landmarks."""
        return replace(
            annotation,
            landmarks=tuple(
                replace(lm, cluster=self.clusters[lm.id]) if lm.id in self.clusters else lm
                for lm in annotation.landmarks
            ),
        )


def _check_clusters(annotation: Annotation, clusters: dict[str, str], source: str) -> bool:
    """True when the annotation has no clusters for these landmarks (the file's are new)."""
    given = {lm.id: lm.cluster for lm in annotation.landmarks if lm.id in clusters}
    labelled = [lid for lid, c in given.items() if c is not None]
    if not labelled:
        sizes: dict[str, int] = {}
        for c in clusters.values():
            sizes[c] = sizes.get(c, 0) + 1
        small = sorted(c for c, n in sizes.items() if n < 2)
        if small:
            raise InputError(
                f"{source}: cluster(s) {small} keep fewer than 2 points matched to landmarks; "
                "each region needs at least 2"
            )
        return True
    if len(labelled) != len(given):
        bare = [lid for lid, c in given.items() if c is None]
        raise InputError(
            f"{source}: landmarks.json gives a cluster to {len(labelled)} of the {len(given)} "
            f"tissue landmarks (none to {bare[:3]}); give every one a cluster, or none to take "
            "the file's"
        )
    ours: dict[str, str] = {}  # the file's cluster -> landmarks.json's
    theirs: dict[str, str] = {}  # landmarks.json's cluster -> the file's
    for lid, c in clusters.items():
        mine = str(given[lid])
        a, b = ours.setdefault(c, mine), theirs.setdefault(mine, c)
        if a != mine:
            raise InputError(
                f"{source}: the file's cluster {c!r} holds landmarks of landmarks.json's regions "
                f"{a!r} and {mine!r} (e.g. {lid!r}); the two groupings must agree"
            )
        if b != c:
            raise InputError(
                f"{source}: landmarks.json's region {mine!r} is split over the file's clusters "
                f"{b!r} and {c!r} (e.g. {lid!r}); the two groupings must agree"
            )
    return False


def import_cluster_csv(
    path: str | Path,
    annotation: Annotation,
    *,
    tolerance: float = 3.0,
    video_size: tuple[float, float] | None = None,
    frame_size: tuple[int, int] | None = None,
    n_frames: int | None = None,
    tool_tracks: Tracks | None = None,
) -> ClusterImport:
    """The front end's CSV as tracks of ``annotation`` and its clusters as regions.

    See the module docstring for the file, the matching and the clusters.

    Parameters
    ----------
    path : the CSV file.
    annotation : the session's landmarks.
    tolerance : largest distance (pixels, after rescaling) between a tissue landmark and the
        file's point matched to it on the annotated frame.
    video_size, frame_size : ``(width, height)`` of the video the front end ran on and of the
        session's frames, to rescale (both, or neither).
    n_frames : the session's frame count.
    tool_tracks : tracks holding (at least) the annotation's non-tissue landmarks, by id, on as
        many frames.

    Raises
    ------
    InputError
        Naming the file and the problem: see :func:`read_cluster_csv`, and fewer points than
        tissue landmarks, a landmark with no point within ``tolerance``, clusters that disagree
        with the annotation's, tool landmarks without ``tool_tracks``.
    """
    source = str(path)
    scale = import_scale(video_size, frame_size, source)
    table = read_cluster_csv(path, n_frames)
    xy = from_model_xy(table.xy, "locotrack", scale)
    T, n = table.visible.shape
    if annotation.frame >= T:
        raise InputError(
            f"{source}: rows up to frame {T - 1}, but the landmarks are annotated on frame "
            f"{annotation.frame}"
        )
    tissue = annotation.indices("tissue")
    ids = annotation.ids
    if n < tissue.size:
        raise InputError(
            f"{source}: {n} points for {tissue.size} tissue landmarks; every tissue landmark "
            "needs one"
        )
    order, dist = match_nearest(annotation.xy[tissue], xy[annotation.frame])
    gap = dist[np.arange(tissue.size), order]
    if (gap > tolerance).any():
        i = int(np.argmax(gap > tolerance))
        j = int(np.argmin(dist[i]))
        raise InputError(
            f"{source}: tissue landmark {str(ids[tissue[i]])!r} has no point of the file within "
            f"{tolerance:g} px on frame {annotation.frame} (nearest {table.names()[j]!r}, "
            f"{dist[i, j]:.1f} px); check the video size"
        )
    clusters = {str(ids[k]): str(table.cluster[order[i]]) for i, k in enumerate(tissue)}
    new = _check_clusters(annotation, clusters, source)

    out_xy = np.zeros((T, ids.size, 2))
    out_vis = np.zeros((T, ids.size), bool)
    out_xy[:, tissue] = xy[:, order]
    out_vis[:, tissue] = table.visible[:, order]
    confidence = None
    others = np.setdiff1d(np.arange(ids.size), tissue)
    if others.size:
        if tool_tracks is None:
            raise InputError(
                f"{source}: the file tracks tissue only; the landmarks "
                f"{[str(i) for i in ids[others]]} need tracks too: give a tracks.npz with them "
                "(tool_tracks; e.g. OUT/tracks/SESSION.npz written by tt-viz run)"
            )
        tool = tool_tracks.select(ids[others], "tool tracks")
        if tool.n_frames != T:
            raise InputError(f"tool tracks have {tool.n_frames} frames, {source} {T}")
        out_xy[:, others] = tool.xy
        out_vis[:, others] = tool.visible
        if tool.confidence is not None:
            confidence = out_vis.astype(np.float64)
            confidence[:, others] = tool.confidence
    tracks = Tracks(xy=out_xy, visible=out_vis, ids=ids, confidence=confidence).validate(source)
    check_annotated_positions(
        tracks, annotation, tolerance, source, hint="check the tool tracks (of this session?)"
    )
    kept = set(order.tolist())
    dropped = tuple(name for i, name in enumerate(table.names()) if i not in kept)
    return ClusterImport(tracks=tracks, clusters=clusters, new_clusters=new, dropped=dropped)
