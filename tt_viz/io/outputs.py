"""Run outputs: ``predictions.csv``, ``predictions_online.csv``, ``metrics.json`` (and the JSON
of any metrics: :func:`json_safe`, :func:`metrics_json`), ``tracks/SESSION.npz`` (see
docs/formats.md), and ``contact.csv`` for sessions with depth.

Every file is written under a temporary name and renamed when complete, so an interrupted run
leaves nothing that looks finished.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tt_viz.io.atomic import atomic_write_text

__all__ = [
    "CONTACT_COLUMNS",
    "ONLINE_PREDICTION_COLUMNS",
    "PREDICTION_COLUMNS",
    "contact_rows",
    "json_safe",
    "metrics_json",
    "online_prediction_rows",
    "prediction_rows",
    "write_metrics",
    "write_predictions",
]


PREDICTION_COLUMNS = ("session", "frame", "t", "split", "x", "y", "theta_deg", "x_std", "y_std")
ONLINE_PREDICTION_COLUMNS = (*PREDICTION_COLUMNS[:4], "horizon", *PREDICTION_COLUMNS[4:])
CONTACT_COLUMNS = (
    *PREDICTION_COLUMNS[:4],
    "distance",
    "contact",
    "tip_x",
    "tip_y",
    "tip_z",
    "predicted_x",
    "predicted_y",
    "predicted_z",
    "predicted_error",
)


def json_safe(obj: Any) -> Any:
    """``obj`` as plain JSON values: numpy scalars and arrays to Python, NaN / infinity to None,
    paths to text, tuples to lists, keys to text."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def metrics_json(metrics: dict[str, object], *, sort_keys: bool = True) -> str:
    """The run's metrics as indented JSON text (``run/metrics`` sorted, ``metrics.json`` in the
    pipeline's order)."""
    return json.dumps(json_safe(metrics), indent=2, sort_keys=sort_keys, allow_nan=False)


def _mm(v: float) -> str:
    """A length for ``contact.csv``: 4 decimals, empty where unknown (NaN)."""
    return f"{v:.4f}" if np.isfinite(v) else ""


def prediction_rows(
    session: str,
    frame: NDArray[np.intp],
    t: NDArray[np.float64],
    test: NDArray[np.bool_],
    xy: NDArray[np.float64],
    angle_rad: NDArray[np.float64],
    xy_std: NDArray[np.float64],
) -> Iterable[tuple[object, ...]]:
    """Rows of ``predictions.csv`` for one session (angles in radians in, degrees out)."""
    theta = np.degrees(angle_rad)
    for i in range(len(frame)):
        yield (
            session,
            int(frame[i]),
            f"{t[i]:.6f}",
            "test" if test[i] else "train",
            f"{xy[i, 0]:.4f}",
            f"{xy[i, 1]:.4f}",
            f"{theta[i]:.4f}",
            f"{xy_std[i, 0]:.4f}",
            f"{xy_std[i, 1]:.4f}",
        )


def online_prediction_rows(
    session: str,
    frame: NDArray[np.intp],
    t: NDArray[np.float64],
    test: NDArray[np.bool_],
    horizon: int,
    xy: NDArray[np.float64],
    angle_rad: NDArray[np.float64],
    xy_std: NDArray[np.float64],
) -> Iterable[tuple[object, ...]]:
    """Rows of ``predictions_online.csv`` for one session and horizon (frames ahead): the
    ``predictions.csv`` row with ``horizon`` after ``split``."""
    for row in prediction_rows(session, frame, t, test, xy, angle_rad, xy_std):
        yield (*row[:4], int(horizon), *row[4:])


def contact_rows(
    session: str,
    frame: NDArray[np.intp],
    t: NDArray[np.float64],
    test: NDArray[np.bool_],
    distance: NDArray[np.float64],
    contact: NDArray[np.bool_],
    tip: NDArray[np.float64],
    predicted: NDArray[np.float64],
    error: NDArray[np.float64],
) -> Iterable[tuple[object, ...]]:
    """Rows of ``contact.csv`` for one session with depth: the tip's signed distance (T,) from
    the tissue surface, contact (1 / 0), the tip (T, 3), the predicted contact point (T, 3) and
    its distance (T,) from the observed tip's surface point; camera space, mm, empty where
    unknown."""
    for i in range(len(frame)):
        yield (
            session,
            int(frame[i]),
            f"{t[i]:.6f}",
            "test" if test[i] else "train",
            _mm(distance[i]),
            int(bool(contact[i])),
            *(_mm(v) for v in tip[i]),
            *(_mm(v) for v in predicted[i]),
            _mm(error[i]),
        )


def write_predictions(
    path: str | Path,
    rows: Iterable[tuple[object, ...]],
    columns: tuple[str, ...] = PREDICTION_COLUMNS,
) -> None:
    """Write ``predictions.csv`` (or, with ``columns=ONLINE_PREDICTION_COLUMNS``,
    ``predictions_online.csv``, with ``CONTACT_COLUMNS`` ``contact.csv``) with its header."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    writer.writerows(rows)
    atomic_write_text(path, buf.getvalue())


def write_metrics(path: str | Path, metrics: dict[str, object]) -> None:
    """Write ``metrics.json`` (indented, in the pipeline's key order; NaN / infinity as null)."""
    atomic_write_text(path, metrics_json(metrics, sort_keys=False) + "\n")
