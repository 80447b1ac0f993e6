"""Run outputs: ``predictions.csv``, ``metrics.json``, ``tracks/SESSION.npz`` (see DESIGN.md).

Every file is written under a temporary name and renamed when complete, so an interrupted run
leaves nothing that looks finished.
"""

from __future__ import annotations

import csv
import io
import json
import os
import tempfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

PREDICTION_COLUMNS = ("session", "frame", "t", "split", "x", "y", "theta_deg", "x_std", "y_std")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    try:
        with os.fdopen(fd, "w", newline="") as fh:
            fh.write(text)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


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


def write_predictions(path: str | Path, rows: Iterable[tuple[object, ...]]) -> None:
    """Write ``predictions.csv`` with DESIGN.md's header."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(PREDICTION_COLUMNS)
    writer.writerows(rows)
    atomic_write_text(path, buf.getvalue())


def write_metrics(path: str | Path, metrics: dict[str, object]) -> None:
    """Write ``metrics.json`` (indented, NaN refused)."""
    atomic_write_text(path, json.dumps(metrics, indent=2, allow_nan=False) + "\n")
