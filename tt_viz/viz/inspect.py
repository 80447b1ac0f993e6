"""Reading a recording back headlessly: summary, embedded metrics, per-entity columns, verify.

Uses ``rerun.chunk.RrdReader`` (rerun 0.41 has no ``rerun.dataframe``) and the ``rerun rrd
verify`` command of the binary shipped in the rerun-sdk wheel.
"""

from __future__ import annotations

import json
import re
import subprocess
import warnings
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.compute as pc
from rerun.chunk import RrdReader

from tt_viz.viz import paths
from tt_viz.viz.binary import rerun_binary

__all__ = [
    "RRD_MAGIC",
    "RecordingError",
    "format_summary",
    "inspect_recording",
    "read_columns",
    "read_metrics",
    "recording_kind",
    "validate_recording",
    "verify_recording",
]


RRD_MAGIC = (b"RRF0", b"RRF1", b"RRF2")
"""First four bytes of an .rrd file (RRF2 is what rerun 0.41 writes)."""


class RecordingError(ValueError):
    """A recording file is missing, truncated, not an .rrd file, or fails verification."""


def validate_recording(path: str | Path, *, require_footer: bool = True) -> RrdReader:
    """An RrdReader on a validated file; RecordingError with the reason otherwise.

    A file closed properly ends with a footer (a manifest of its chunks). Without one it was cut
    short, is still being written, or was saved by a viewer's ``--save``: with
    ``require_footer=False`` it is accepted if every message in it reads back whole.
    """
    p = Path(path)
    if not p.exists():
        raise RecordingError(f"{p}: file not found")
    if not p.is_file():
        raise RecordingError(f"{p}: not a file")
    with p.open("rb") as f:
        head = f.read(4)
    if head not in RRD_MAGIC:
        raise RecordingError(f"{p}: not a rerun .rrd file (it does not start with an RRF header)")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            reader = RrdReader(p)
            try:
                reader.store()  # reads the footer's manifest
            except (RuntimeError, ValueError) as err:
                if require_footer or not _no_footer(str(err)):
                    raise
                for _ in reader.stream():  # every message must decode
                    pass
    except (RuntimeError, ValueError, OSError) as err:
        msg = str(err)
        if _no_footer(msg) or "exceeds file size" in msg:
            raise RecordingError(
                f"{p}: truncated or unfinished .rrd file (no complete footer: was the recording "
                "closed?)"
            ) from None
        raise RecordingError(f"{p}: unreadable .rrd file ({msg})") from None
    return reader


def _no_footer(message: str) -> bool:
    return "footer" in message or "manifest" in message


def _archetype(meta: dict[bytes, bytes] | None) -> str | None:
    if not meta or b"rerun:archetype" not in meta:
        return None
    return meta[b"rerun:archetype"].decode().rsplit(".", 1)[-1]


def _index_value(v: Any) -> Any:
    """A time value as a plain number (sequence: int; duration: seconds; timestamp: ISO text)."""
    if hasattr(v, "total_seconds"):
        return v.total_seconds()
    if hasattr(v, "isoformat"):
        return v.isoformat()
    return v


def inspect_recording(path: str | Path) -> dict[str, Any]:
    """Headless summary of a recording.

    Returns
    -------
    dict with ``path``, ``kind`` (:func:`recording_kind`), ``size_bytes``, ``application_id``,
    ``recording_id``, ``blueprints`` (blueprint stores in the file), ``views`` (kind and origin
    of each view of the blueprint), ``chunks``, ``entities`` (path -> ``rows`` (temporal),
    ``static_rows``, ``archetypes``, ``components``, ``timelines`` (name -> [min, max])),
    ``timelines`` (name -> ``{"min", "max", "rows"}``) and ``metrics`` (the run's metrics from
    ``run/metrics``, or None).

    Raises
    ------
    RecordingError
        For a missing, truncated or non-rrd file, or one without a recording.
    """
    p = Path(path)
    reader = validate_recording(p)
    recordings = reader.recordings()
    if not recordings:
        raise RecordingError(f"{p}: the file holds no recording (only blueprints?)")
    store = recordings[0]
    entities: dict[str, dict[str, Any]] = defaultdict(
        lambda: {
            "rows": 0,
            "static_rows": 0,
            "archetypes": set(),
            "components": set(),
            "timelines": {},
        }
    )
    timelines: dict[str, dict[str, Any]] = {}
    n_chunks = 0
    metrics_text: str | None = None
    try:
        for chunk in reader.stream(store=store):
            n_chunks += 1
            e = entities[chunk.entity_path]
            rb = chunk.to_record_batch()
            if chunk.is_static:
                e["static_rows"] += chunk.num_rows
            else:
                e["rows"] += chunk.num_rows
            for f in rb.schema:
                meta = f.metadata or {}
                kind = meta.get(b"rerun:kind")
                if kind == b"data":
                    e["components"].add(f.name)
                    arch = _archetype(meta)
                    if arch:
                        e["archetypes"].add(arch)
                elif kind == b"index" and chunk.num_rows:
                    col = rb.column(f.name)
                    n_valid = len(col) - col.null_count
                    if not n_valid:
                        continue
                    mm = pc.min_max(col)
                    lo, hi = _index_value(mm["min"].as_py()), _index_value(mm["max"].as_py())
                    rng = e["timelines"].setdefault(f.name, [lo, hi])
                    rng[0], rng[1] = min(rng[0], lo), max(rng[1], hi)
                    t = timelines.setdefault(f.name, {"min": lo, "max": hi, "rows": 0})
                    t["min"], t["max"] = min(t["min"], lo), max(t["max"], hi)
                    t["rows"] += n_valid
            if chunk.entity_path == "/" + paths.METRICS and "TextDocument:text" in rb.schema.names:
                rows = rb.column("TextDocument:text").to_pylist()
                if rows and rows[-1]:
                    metrics_text = rows[-1][0]
    except (RuntimeError, ValueError, OSError) as err:
        raise RecordingError(f"{p}: unreadable .rrd file ({err})") from None
    metrics = None
    if metrics_text is not None:
        try:
            metrics = json.loads(metrics_text)
        except json.JSONDecodeError as err:
            raise RecordingError(f"{p}: run/metrics is not valid JSON ({err})") from None
    out_entities = {
        ep: {
            "rows": v["rows"],
            "static_rows": v["static_rows"],
            "archetypes": sorted(v["archetypes"]),
            "components": sorted(v["components"]),
            "timelines": v["timelines"],
        }
        for ep, v in sorted(entities.items())
    }
    return {
        "path": str(p),
        "kind": recording_kind(out_entities, metrics),
        "size_bytes": p.stat().st_size,
        "application_id": store.application_id,
        "recording_id": store.recording_id,
        "blueprints": len(reader.blueprints()),
        "views": _blueprint_views(reader),
        "chunks": n_chunks,
        "entities": out_entities,
        "timelines": dict(sorted(timelines.items())),
        "metrics": metrics,
    }


def recording_kind(entities: dict[str, Any], metrics: dict[str, Any] | None) -> str:
    """What a recording holds: ``"run"`` (a finished run: its metrics are in it), ``"tissue"``
    (no tool and no model anywhere: tracks, regions and reference frames only, e.g. from
    ``examples/real_clip.py``) or ``"unfinished"`` (a run's tool or model without its metrics:
    the run stopped before the end)."""
    if metrics:
        return "run"
    modelled = any(
        ep.startswith(f"/{paths.MODEL}/") or "/tool/" in ep or ep.endswith("/tool")
        for ep in entities
    )
    return "unfinished" if modelled else "tissue"


def _blueprint_views(reader: RrdReader) -> list[dict[str, str]]:
    """The views of the file's (last) blueprint: ``{"kind": "2D", "origin": "sessions/..."}``."""
    stores = reader.blueprints()
    if not stores:
        return []
    views = []
    for chunk in reader.stream(store=stores[-1]):
        rb = chunk.to_record_batch()
        names = rb.schema.names
        if (
            "ViewBlueprint:class_identifier" not in names
            or "ViewBlueprint:space_origin" not in names
        ):
            continue
        for kind, origin in zip(
            rb.column("ViewBlueprint:class_identifier").to_pylist(),
            rb.column("ViewBlueprint:space_origin").to_pylist(),
            strict=True,
        ):
            if kind and origin:
                views.append({"kind": kind[0], "origin": origin[0]})
    return sorted(views, key=lambda v: (v["origin"], v["kind"]))


def read_metrics(path: str | Path) -> dict[str, Any] | None:
    """The run's metrics embedded at ``run/metrics``, or None if the run did not finish."""
    reader = validate_recording(path)
    for chunk in reader.stream().filter(content="/" + paths.METRICS):
        rows = chunk.to_record_batch().column("TextDocument:text").to_pylist()
        if rows and rows[-1]:
            return json.loads(rows[-1][0])
    return None


def read_columns(path: str | Path, entity: str, *, static: bool = False) -> dict[str, list[Any]]:
    """One entity's rows as Python lists per column (components and timelines).

    Temporal rows are sorted by the ``frame`` timeline. Each component value is the row's list of
    instances (e.g. a row of ``Points2D:positions`` is ``[[x, y], ...]``).

    Raises
    ------
    RecordingError
        For an unreadable file, or when the entity has no such rows.
    """
    reader = validate_recording(path)
    ep = entity if entity.startswith("/") else "/" + entity
    cols: dict[str, list[Any]] = defaultdict(list)
    for chunk in reader.stream().filter(content=ep, is_static=static):
        if chunk.entity_path != ep:
            continue
        rb = chunk.to_record_batch()
        n = rb.num_rows
        names = [f.name for f in rb.schema if (f.metadata or {}).get(b"rerun:kind") != b"control"]
        for name in set(cols) | set(names):
            if name in names:
                cols[name].extend(rb.column(name).to_pylist())
            else:
                cols[name].extend([None] * n)
    if not cols:
        raise RecordingError(f"{path}: no {'static' if static else 'temporal'} rows at {ep}")
    if not static and "frame" in cols:
        order = np.argsort(np.asarray(cols["frame"]), kind="stable")
        return {k: [v[i] for i in order] for k, v in cols.items()}
    return dict(cols)


def verify_recording(path: str | Path, *, timeout: float = 300.0) -> str:
    """Run ``rerun rrd verify`` on the file; return its report.

    Raises
    ------
    RecordingError
        If the file is missing or verification fails (with rerun's report).
    """
    p = Path(path)
    if not p.is_file():
        raise RecordingError(f"{p}: file not found")
    proc = subprocess.run(
        [str(rerun_binary()), "rrd", "verify", str(p)],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )
    report = (proc.stdout + proc.stderr).strip()
    if proc.returncode != 0:
        tail = "\n".join(report.splitlines()[-5:])
        raise RecordingError(f"{p}: rerun rrd verify failed (exit {proc.returncode}):\n{tail}")
    return report


def _fmt_range(rng: list[Any]) -> str:
    return f"{rng[0]}..{rng[1]}"


def _session_names(entities: dict[str, Any]) -> list[str]:
    """The sessions a recording has entities of (``/sessions/<s>/...``), in path order."""
    names: dict[str, None] = {}
    prefix = f"/{paths.SESSIONS}/"
    for ep in entities:
        if ep.startswith(prefix):
            m = re.match(r"((?:\\.|[^/\\])+)", ep[len(prefix) :])
            if m:
                names[re.sub(r"\\(.)", r"\1", m[1])] = None
    return list(names)


def _plural(n: int, what: str) -> str:
    return f"{n} {what}{'' if n == 1 else 's'}"


def _what_it_is(s: dict[str, Any]) -> str:
    """One phrase: what the recording holds (a finished run of which sessions, ...)."""
    m = s.get("metrics") or {}
    sessions = m.get("sessions") if isinstance(m.get("sessions"), dict) else None
    names = list(sessions) if sessions else _session_names(s["entities"])
    of = f" of {_plural(len(names), 'session')}" if names else ""
    if s.get("kind") == "run":
        held = [n for n, v in (sessions or {}).items() if isinstance(v, dict) and v.get("held_out")]
        settings = m.get("settings") if isinstance(m.get("settings"), dict) else {}
        split = []
        if held:
            split.append(f"{', '.join(held)} held out")
        if settings.get("test_frames"):
            split.append(f"the last {settings['test_frames']} frames of each tested")
        return f"a finished run{of}" + (f" ({'; '.join(split)})" if split else "")
    if s.get("kind") == "unfinished":
        return f"an unfinished run{of} (a tool or model but no metrics: it stopped before the end)"
    return f"a tissue-only recording{of} (no tool, no model)"


def _errors(pos: float | None, ang: float | None) -> str:
    return f"{'-' if pos is None else f'{pos:.2f} px'} / {'-' if ang is None else f'{ang:.2f}°'}"


def format_summary(summary: dict[str, Any], *, entities: bool = False) -> str:
    """The summary of :func:`inspect_recording` as text for people: what the recording is, its
    metrics (per split and per session) and model, then its size, timelines and identity; with
    ``entities``, the entity table (paths, row counts, archetypes, time ranges) after them."""
    s = summary
    m = s.get("metrics")
    lines = [f"{s['path']}: {_what_it_is(s)}"]
    names = _session_names(s["entities"])
    if names and not (m or {}).get("sessions"):  # a run's are listed with their metrics
        lines.append(f"  sessions  {', '.join(names)}")
    model = (m or {}).get("model")
    if isinstance(model, dict) and model.get("n_components") is not None:
        frames = ", ".join(model.get("frames") or []) or "?"
        scale = ", scaled" if model.get("scale") else ""
        lines.append(f"  model     {model['n_components']} components; task frames {frames}{scale}")
    lines += ["", "metrics"]
    if not m and s.get("kind") == "tissue":
        lines.append("  (none: a tissue-only recording, with no tool and no model)")
    elif not m:
        lines.append("  (none: the run did not finish)")
    else:
        for split in ("train", "test"):
            v = m.get(split) or {}
            pos, ang = v.get("position_px"), v.get("angle_deg")
            lines.append(
                f"  {split:<6} frames {v.get('frames', '-'):>5}   position "
                f"{'-' if pos is None else f'{pos:.2f} px':>10}   angle "
                f"{'-' if ang is None else f'{ang:.2f}°':>8}"
            )
        per = m.get("sessions") if isinstance(m.get("sessions"), dict) else {}
        rows = {n: v for n, v in per.items() if isinstance(v, dict)}
        if rows:
            width = max(len(n) for n in rows)
            lines.append("")
        for name, v in rows.items():
            errors = [
                f"{split:<5} {_errors(v.get(f'{split}_position_px'), v.get(f'{split}_angle_deg'))}"
                for split in ("train", "test")
                if v.get(f"{split}_position_px") is not None
            ]
            lines.append(
                f"  {name:<{width}}  {'held out' if v.get('held_out') else 'train':<8}  "
                f"{v.get('frames', '-'):>5} frames   {'   '.join(errors) or '-'}"
            )
    timelines = ", ".join(f"{name} {t['min']}..{t['max']}" for name, t in s["timelines"].items())
    lines += [
        "",
        f"file       {s['size_bytes'] / 1e6:.2f} MB, {s['chunks']} chunks, "
        f"{len(s['entities'])} entities; "
        f"timelines {timelines or 'none'}",
        f"           application {s['application_id']}, recording id {s['recording_id']}, "
        f"{_plural(s['blueprints'], 'blueprint')} ({len(s.get('views', []))} views)",
    ]
    if not entities:
        lines.append("           (--entities lists the entities: rows, archetypes, time ranges)")
        return "\n".join(lines)
    lines += ["", f"entities ({len(s['entities'])})"]
    width = max((len(ep) for ep in s["entities"]), default=10)
    for ep, e in s["entities"].items():
        rows = f"{e['rows']:>5} rows" if e["rows"] else " static   "
        ranges = "  ".join(f"{k} {_fmt_range(v)}" for k, v in e["timelines"].items())
        arch = ", ".join(e["archetypes"]) or ", ".join(e["components"])
        lines.append(f"  {ep:<{width}}  {rows}  {arch}  {ranges}".rstrip())
    return "\n".join(lines)
