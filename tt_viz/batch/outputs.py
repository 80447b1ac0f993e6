"""A batch's files: per session ``DIR/sessions/NAME/`` (``tracks.npz``, ``predictions.csv``,
``metrics.json``, ``recording.rrd``, with ``--horizon`` ``predictions_online.csv``; the caches
``prepared.pkl`` and ``result.pkl``; and ``key.json``, written last, naming the output key and the
files), and for the whole batch ``DIR/predictions.csv``, ``DIR/metrics.json``, ``DIR/summary.rrd``
and the model cache ``DIR/model.pkl``.

Each session's files are written into a hidden folder and moved into place together (as
``tt-viz run`` does); ``key.json`` is removed first and written after, so a session whose writing
was cut short is never taken for complete. The caches are pickles written by tt-viz for itself:
read only output folders you made.
"""

from __future__ import annotations

import json
import pickle
import shutil
from collections.abc import Callable
from pathlib import Path

from tt_viz.io.atomic import RunFolder, atomic_destination, atomic_write_text

__all__ = [
    "KEY_FILE",
    "TMP_PREFIX",
    "commit_session",
    "has_outputs",
    "is_complete",
    "load_cached",
    "read_key",
    "remove_leftovers",
    "session_dir",
    "sessions_table",
    "store_cached",
]


KEY_FILE = "key.json"
TMP_PREFIX = ".tt-viz-run."


def session_dir(out: Path, name: str) -> Path:
    return out / "sessions" / name


def load_cached(path: Path, key: str) -> object | None:
    """The object pickled at ``path`` when it was stored under ``key``, else None (also for a
    cache that names classes this tt-viz no longer has where it had them: one written before a
    module moved is stale, and is made again)."""
    try:
        with open(path, "rb") as f:
            stored_key, obj = pickle.load(f)
    except (
        OSError,
        EOFError,
        pickle.UnpicklingError,
        ValueError,
        TypeError,
        AttributeError,
        ImportError,
    ):
        return None
    return obj if stored_key == key else None


def store_cached(path: Path, key: str, obj: object) -> None:
    """Pickle ``(key, obj)`` to ``path`` atomically."""
    with atomic_destination(path) as tmp, open(tmp, "wb") as f:
        pickle.dump((key, obj), f, protocol=pickle.HIGHEST_PROTOCOL)


def read_key(folder: Path) -> dict[str, object] | None:
    try:
        return json.loads((folder / KEY_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def has_outputs(folder: Path) -> bool:
    """True when ``folder`` holds a session's outputs or its preparation's cache (whole or
    not), from an earlier batch."""
    return (folder / KEY_FILE).is_file() or (folder / "prepared.pkl").is_file()


def is_complete(folder: Path, key: str) -> bool:
    """True when ``folder`` holds a session's outputs made under output key ``key``."""
    info = read_key(folder)
    if info is None or info.get("output") != key:
        return False
    return all((folder / str(name)).is_file() for name in info.get("files", ()))


def commit_session(
    folder: Path, info: dict[str, object], write: Callable[[Path], None]
) -> list[str]:
    """Write a session's outputs with ``write(tmp_folder)``, move them into ``folder`` together
    and then write ``key.json`` (``info`` plus the files' names); returns those names."""
    (folder / KEY_FILE).unlink(missing_ok=True)
    run = RunFolder(folder)
    try:
        write(run.tmp)
        files = sorted(p.relative_to(run.tmp).as_posix() for p in run.tmp.rglob("*") if p.is_file())
        run.commit()
    except BaseException:
        run.discard()
        raise
    atomic_write_text(folder / KEY_FILE, json.dumps({**info, "files": files}, indent=2) + "\n")
    return files


def remove_leftovers(out: Path) -> int:
    """Remove hidden folders that writers killed mid-way left under ``out``; their count."""
    stale = [p for p in out.glob(f"sessions/*/{TMP_PREFIX}*") if p.is_dir()]
    stale += [p for p in out.glob(f"{TMP_PREFIX}*") if p.is_dir()]
    for p in stale:
        shutil.rmtree(p, ignore_errors=True)
    return len(stale)


def sessions_table(statuses: dict[str, dict[str, object]]) -> str:
    """The markdown table of the batch's sessions: split, status, test errors, the error."""

    def num(v: object) -> str:
        return f"{v:.2f}" if isinstance(v, float) else "–"

    lines = [
        "# Batch sessions",
        "",
        "| session | split | status | test px | test ° | error |",
        "|---|---|---|---|---|---|",
    ]
    for name, s in statuses.items():
        err = str(s.get("error") or "").replace("|", "\\|")
        lines.append(
            f"| {name} | {s['split']} | {s['status']} | {num(s.get('test_position_px'))} | "
            f"{num(s.get('test_angle_deg'))} | {err} |"
        )
    return "\n".join(lines) + "\n"
