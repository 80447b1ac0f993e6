"""What ``tt-viz score-tracks`` does once its options are read: tracks.npz against STIR or TAP-Vid
labels, the points matched, the scores of :func:`tt_viz.tracking.metrics.score_tracks`, and
their table."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tt_viz.io.errors import InputError

__all__ = [
    "LabelScores",
    "score_against_labels",
    "score_table",
]


@dataclass(frozen=True)
class LabelScores:
    """The scores (``TrackingScores.as_dict()``), the matching used and what was scored."""

    scores: dict
    method: str
    what: str


def score_against_labels(
    tracks_file: Path,
    label_files: Sequence[Path],
    fmt: str,
    *,
    frame_size: tuple[int, int] | None = None,
    sequence: str | None = None,
    match: str | None = None,
    tolerance: float = 3.0,
    query: str | int = "first",
) -> LabelScores:
    """Score ``tracks_file`` against ``label_files`` (``fmt`` ``"stir"``: start/end files in
    pixels; ``"tapvid"``: one npz/pkl, normalised unless ``frame_size`` (W, H) says otherwise).

    Points are matched by ``match`` (default: nearest for STIR, order for TAP-Vid) within
    ``tolerance`` px; ``query`` leaves out of the scores each point's first labelled frame
    (``"first"``), nothing (``"none"``) or one frame number.

    Raises
    ------
    InputError
        For unreadable files, labels beyond the tracks' frames, or points that do not match.
    """
    from tt_viz.io.labels import read_stir_labels, read_tapvid_labels
    from tt_viz.io.tracks import read_tracks
    from tt_viz.tracking.metrics import match_points, score_tracks

    source = str(label_files[0])
    tracks = read_tracks(tracks_file)
    if fmt == "stir":
        labels = read_stir_labels(label_files, n_frames=tracks.n_frames, sequence=sequence)
    else:
        labels = read_tapvid_labels(label_files[0], size=frame_size, sequence=sequence)
    if labels.frames.max() >= tracks.n_frames:
        raise InputError(
            f"{source}: labels reach frame {int(labels.frames.max())}, the tracks in "
            f"{tracks_file} have {tracks.n_frames} frames"
        )
    # The label points to match: all (paired), or those on the first label frame (STIR).
    ref = np.arange(labels.n_points) if labels.paired else np.flatnonzero(labels.visible[0])
    method = match or ("nearest" if fmt == "stir" else "order")
    try:
        order = match_points(
            tracks.xy,
            labels.xy[:, ref],
            labels.visible[:, ref],
            frames=labels.frames,
            method=method,
            tolerance=tolerance,
        )
    except ValueError as err:
        raise InputError(f"{source}: {err} (tracks: {tracks_file})") from None
    if query == "first":
        exclude = labels.frames[labels.visible[:, ref].argmax(axis=0)]
    elif query == "none":
        exclude = None
    else:
        exclude = int(query)
    scores = score_tracks(
        tracks.xy[:, order],
        tracks.visible[:, order],
        labels.xy if not labels.paired else labels.xy[:, ref],
        labels.visible if not labels.paired else labels.visible[:, ref],
        frames=labels.frames,
        exclude_frame=exclude,
        nearest=not labels.paired,
    ).as_dict()
    what = f"sequence {labels.sequence!r}" if labels.sequence is not None else source
    return LabelScores(scores, method, what)


def score_table(scores: dict, header: str) -> str:
    """The scores as a two-column text table under ``header``."""

    def num(v: object, fmt: str) -> str:
        return "-" if v is None else format(v, fmt)

    rows = [
        ("points", str(scores["n_points"])),
        ("label frames", str(scores["n_frames"])),
        ("visible pairs", str(scores["n_pairs"])),
        ("median error", num(scores["median_px"], ".2f") + " px"),
        ("p95 error", num(scores["p95_px"], ".2f") + " px"),
        ("mean error", num(scores["mean_px"], ".2f") + " px"),
    ]
    rows += [(f"within {d} px", num(v, ".3f")) for d, v in scores["within"].items()]
    rows += [
        ("delta_avg", num(scores["delta_avg"], ".3f")),
        ("average Jaccard", num(scores["average_jaccard"], ".3f")),
        ("visible recall", num(scores["visible_recall"], ".3f")),
        ("occlusion recall", num(scores["occlusion_recall"], ".3f")),
        ("occlusion accuracy", num(scores["occlusion_accuracy"], ".3f")),
    ]
    return "\n".join([header, *(f"  {k:<20}{v:>12}" for k, v in rows)])
