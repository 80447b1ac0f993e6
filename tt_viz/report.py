"""The run in words, for people and files: number formatting, JSON cleaning, the run summary.

Imports neither rerun nor click: the CLI prints :func:`summary_lines` as text and the recording
stores the same renderer's markdown at ``run/summary``; ``metrics.json`` and ``run/metrics`` are
both written by :func:`metrics_json`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from tt_viz.records import RunResult

MISSING = "–"
"""How :func:`fmt` writes a missing value (None) by default (markdown)."""
TEXT_MISSING = "-"
"""A missing value in the terminal's text."""
MAX_RANGES_SHOWN = 8
"""Frame ranges listed per unreliable region in the run summary (the rest are counted)."""
ISOTROPIC_TITLE = "Layouts too isotropic for a PCA frame"
UNRELIABLE_TITLE = "unreliable regions (too few visible points; last Gaussian carried)"


# -- numbers and JSON ------------------------------------------------------------------------


def fmt(v: object, unit: str = "", *, missing: str = MISSING) -> str:
    """A value for a summary: floats with 2 decimals, others as they print, None as ``missing``."""
    if v is None:
        return missing
    if isinstance(v, float):
        return f"{v:.2f}{unit}"
    return f"{v}{unit}"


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


# -- sections of the run summary ---------------------------------------------------------------


def _block(title: str | None, items: Sequence[str], *, markdown: bool) -> list[str]:
    """A titled list: ``## Title`` and ``- item`` in markdown, indented lines in text."""
    if not items:
        return []
    if markdown:
        head = ["", f"## {title[0].upper()}{title[1:]}", ""] if title else [""]
        return [*head, *(f"- {item}" for item in items)]
    return ["", *([f"  {title}:"] if title else []), *(f"  {item}" for item in items)]


def error_table(metrics: dict[str, object], *, markdown: bool) -> list[str]:
    """Train and test errors (mean over frames): frames, position (px), angle (degrees)."""
    rows = []
    for split in ("train", "test"):
        s = metrics.get(split)
        if isinstance(s, dict):
            rows.append((split, s.get("frames", MISSING), s.get("position_px"), s.get("angle_deg")))
    if markdown:
        lines = ["## Errors (mean over frames)", "", "| split | frames | position | angle |"]
        lines.append("|---|---:|---:|---:|")
        lines += [f"| {a} | {n} | {fmt(p, ' px')} | {fmt(g, '°')} |" for a, n, p, g in rows]
        return lines
    lines = [f"  {'split':<8}{'frames':>8}{'position':>12}{'angle':>10}"]
    for a, n, p, g in rows:
        pos, ang = fmt(p, " px", missing=TEXT_MISSING), fmt(g, "°", missing=TEXT_MISSING)
        lines.append(f"  {a:<8}{n:>8}{pos:>12}{ang:>10}")
    return lines


def headline_lines(metrics: dict[str, object]) -> list[str]:
    """Frames where the tool was not seen, and the test / train position error ratio."""
    train, test = (metrics.get(k) for k in ("train", "test"))
    train = train if isinstance(train, dict) else {}
    test = test if isinstance(test, dict) else {}
    lines = []
    unseen = (train.get("frames_unseen", 0), test.get("frames_unseen", 0))
    if any(unseen):
        lines.append(
            f"tool not seen (left out of EM and the errors): {unseen[0]} train, "
            f"{unseen[1]} test frames"
        )
    ratio = test.get("position_ratio")
    if ratio is not None:
        lines.append(f"test/train position error: {ratio:.2f}x")
    return lines


def online_lines(metrics: dict[str, object]) -> list[str]:
    """One line per online horizon: train and test errors, offline/online on test, fallbacks."""
    online = metrics.get("online")
    if not isinstance(online, dict):
        return []
    lines = []
    for k, h in online["horizons"].items():
        tr, te = h["train"], h["test"]
        ratio = h["offline_over_online"]["test"]
        fallback = tr["frames_fallback"] + te["frames_fallback"]
        lines.append(
            f"online {k:>3} ahead  train {fmt(tr['position_px'], ' px', missing=TEXT_MISSING)} / "
            f"{fmt(tr['angle_deg'], '°', missing=TEXT_MISSING)}  test "
            f"{fmt(te['position_px'], ' px', missing=TEXT_MISSING)} / "
            f"{fmt(te['angle_deg'], '°', missing=TEXT_MISSING)}  offline/online test "
            f"{'-' if ratio is None else f'{ratio:.2f}x'}  ({fallback} frames offline: "
            "too few poses seen)"
        )
    return lines


def extrapolation_lines(metrics: dict[str, object]) -> list[str]:
    """How many test frames lie outside the training times (their predictions extrapolate)."""
    ext = metrics.get("extrapolation") or {}
    assert isinstance(ext, dict)
    n_ext = (ext.get("frames") or {}).get("test", 0)
    if not n_ext:
        return []
    lo, hi = ext["training_time_range"]
    return [
        f"{n_ext} test frames lie outside the training times t in [{lo:.3f}, {hi:.3f}]: "
        f"their predictions are extrapolations ({ext['rule']} rule)"
    ]


def contact_lines(metrics: dict[str, object]) -> list[str]:
    """One line per session with depth (metrics ``sessions/<s>/contact``): the tip's distance
    from the tissue, the contact frames, the predicted contact point's error per split."""
    lines = []
    sessions = metrics.get("sessions", {})
    for name, s in sessions.items() if isinstance(sessions, dict) else ():
        c = s.get("contact")
        if not isinstance(c, dict):
            continue
        unit, d = c["unit"], c["distance"]
        span = (
            f"{d['min']:.2f} to {d['max']:.2f} {unit} (median {d['median']:.2f})"
            if d["median"] is not None
            else "unknown"
        )
        ranges = compact_ranges(c["contact_ranges"])
        err = c["predicted_contact_error"]
        where = ", ".join(
            f"{err[split]['mean']:.2f} {unit} ({split})"
            for split in ("train", "test")
            if err[split]["frames"]
        )
        lines.append(
            f"{name} in 3D: tip {span} from the tissue; contact (< {c['threshold']:g} {unit}) "
            f"in {c['contact_frames']} of {s['frames']} frames{f' ({ranges})' if ranges else ''}; "
            f"predicted contact point off by {where or 'unknown'}"
        )
    return lines


def compact_ranges(ranges: Sequence[Sequence[int]]) -> str:
    """``[[5, 9], [12, 12]]`` as ``5-9, 12``; more than :data:`MAX_RANGES_SHOWN` are counted."""
    parts = [f"{a}" if a == b else f"{a}-{b}" for a, b in ranges[:MAX_RANGES_SHOWN]]
    if len(ranges) > MAX_RANGES_SHOWN:
        parts.append(f"+{len(ranges) - MAX_RANGES_SHOWN} more")
    return ", ".join(parts)


def unreliable_lines(metrics: dict[str, object], *, markdown: bool = False) -> list[str]:
    """One item per (session, region) whose Gaussian was carried somewhere: where, how long."""
    items: list[str] = []
    sessions = metrics.get("sessions", {})
    assert isinstance(sessions, dict)
    for name, s in sessions.items():
        tr = s.get("tracking", {})
        never = set(tr.get("regions_never_valid", []))
        need = tr.get("region_min_visible", {})
        for region, ranges in tr.get("region_carried_ranges", {}).items():
            if not ranges:
                continue
            n = tr["region_frames_carried"][region]
            if region in never:
                what = (
                    f"never {need.get(region, '?')} visible points: all {n} frames "
                    "(Gaussian of its points' estimates)"
                )
            else:
                word = "frame" if n == 1 else "frames"
                what = f"{word} {compact_ranges(ranges)} ({n} of {s['frames']} carried)"
            items.append(f"{name} / {region}: {what}")
    return _block(UNRELIABLE_TITLE, items, markdown=markdown)


def isotropic_lines(metrics: dict[str, object], *, markdown: bool = False) -> list[str]:
    """One item per session whose region layout is too isotropic for principal axes (metrics
    ``sessions/<s>/frame_conditioning``); none when there are none. The markdown also says
    where the orientation comes from."""
    items = []
    sessions = metrics.get("sessions", {})
    for name, s in sessions.items() if isinstance(sessions, dict) else ():
        fc = s.get("frame_conditioning") or {}
        if not fc.get("too_isotropic"):
            continue
        layout = fc.get("layout_conditioning")
        if layout is not None:
            what = f"region layout too isotropic for principal axes (conditioning {layout:.2f}"
            where = "its axes are a convention"
        else:
            what = (
                f"region too isotropic for a PCA frame in {fc['fraction_below']:.0%} of frames "
                f"(conditioning median {fc['median']:.2f}"
            )
            where = f"orientation from frame {fc['reference_frame']}'s PCA axes"
        if markdown:
            items.append(f"{name}: {what} < {fc['threshold']}); {where}")
        else:
            items.append(f"{name}: {what} < {fc['threshold']})")
    return _block(ISOTROPIC_TITLE if markdown else None, items, markdown=markdown)


def session_table(metrics: dict[str, object]) -> list[str]:
    """Markdown: one row per session, its frames, split and errors."""
    lines = ["", "## Sessions", ""]
    lines += [
        "| session | frames | held out | test frames | train position | test position "
        "| train angle | test angle |",
        "|---|---:|---|---:|---:|---:|---:|---:|",
    ]
    sessions = metrics.get("sessions", {})
    for name, s in sessions.items() if isinstance(sessions, dict) else ():
        lines.append(
            f"| {name} | {s.get('frames')} | {'yes' if s.get('held_out') else 'no'} | "
            f"{s.get('test_frames')} | {fmt(s.get('train_position_px'), ' px')} | "
            f"{fmt(s.get('test_position_px'), ' px')} | {fmt(s.get('train_angle_deg'), '°')} "
            f"| {fmt(s.get('test_angle_deg'), '°')} |"
        )
    return lines


def settings_lists(metrics: dict[str, object]) -> list[str]:
    """Markdown: the model's parameters and the run's settings, one item each."""
    lines = []
    for section in ("model", "settings"):
        block = metrics.get(section)
        if isinstance(block, dict):
            lines += ["", f"## {section.capitalize()}", ""]
            lines += [f"- `{k}`: {fmt(v)}" for k, v in block.items()]
    return lines


def _paragraphs(items: Sequence[str], *, markdown: bool) -> list[str]:
    """Lines of their own: a paragraph each in markdown, indented lines in text."""
    if markdown:
        return [line for item in items for line in ("", item)]
    return [f"  {item}" for item in items]


def summary_lines(result: RunResult, *, markdown: bool) -> list[str]:
    """The run summary, one renderer for the terminal (``markdown=False``) and ``run/summary``.

    Both hold the errors, the unseen frames and the test / train ratio, the online horizons, the
    extrapolated test frames, a line per session with depth (contact in 3D), the model
    selection's table, the unreliable regions and the layouts
    too isotropic for a PCA frame; the markdown, a document of its own, adds a title, the
    per-session table and the model's parameters and settings.
    """
    m = result.metrics
    lines = ["# Run summary", ""] if markdown else []
    lines += error_table(m, markdown=markdown)
    lines += _paragraphs(headline_lines(m), markdown=markdown)
    lines += _block("online prediction" if markdown else None, online_lines(m), markdown=markdown)
    lines += _paragraphs(extrapolation_lines(m), markdown=markdown)
    lines += _block("contact in 3D" if markdown else None, contact_lines(m), markdown=markdown)
    if result.selection is not None:
        table = result.selection.table_lines()
        if markdown:
            lines += ["", "## Model selection", "", "```", *table, "```"]
        else:
            lines += ["", *(f"  {line}" for line in table)]
    if markdown:
        lines += session_table(m)
    lines += unreliable_lines(m, markdown=markdown)
    lines += isotropic_lines(m, markdown=markdown)
    if markdown:
        lines += settings_lists(m)
        lines += ["", "Machine-readable: `run/metrics` (JSON)."]
    return lines


def summary_markdown(result: RunResult) -> str:
    """The run summary as the markdown document stored at ``run/summary``."""
    return "\n".join(summary_lines(result, markdown=True)) + "\n"
