"""A run in words and files: the summaries of ``tt-viz run`` (:func:`summary_lines`) and ``tt-viz
track`` (:func:`tissue_summary_lines`) for people, the end of a command's summary (where the
outputs are, the one command that opens the recording), and a run's files
(:func:`write_run_outputs`).

Imports neither rerun nor click: the CLI prints :func:`summary_lines` as text and the recording
stores the same renderer's markdown at ``run/summary``; ``metrics.json`` and ``run/metrics`` are
both written by :func:`tt_viz.io.outputs.metrics_json`.
"""

from __future__ import annotations

import os
import shlex
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from tt_viz.io.outputs import (
    CONTACT_COLUMNS,
    ONLINE_PREDICTION_COLUMNS,
    contact_rows,
    online_prediction_rows,
    prediction_rows,
    write_metrics,
    write_predictions,
)
from tt_viz.io.tracks import write_tracks
from tt_viz.tissue.lift import contact_error

if TYPE_CHECKING:
    from tt_viz.records import RunResult

__all__ = [
    "ISOTROPIC_TITLE",
    "MAX_RANGES_SHOWN",
    "MISSING",
    "TEXT_MISSING",
    "TISSUE_SUMMARY_FILE",
    "UNRELIABLE_TITLE",
    "command_to_paste",
    "compact_ranges",
    "contact_lines",
    "error_table",
    "extrapolation_lines",
    "fmt",
    "headline_lines",
    "isotropic_lines",
    "online_lines",
    "outputs_tail",
    "session_table",
    "settings_lists",
    "summary_lines",
    "summary_markdown",
    "summary_text",
    "tissue_summary_lines",
    "tissue_summary_text",
    "unreliable_lines",
    "write_run_outputs",
]

MISSING = "–"
"""How :func:`fmt` writes a missing value (None) by default (markdown)."""
TEXT_MISSING = "-"
"""A missing value in the terminal's text."""
TISSUE_SUMMARY_FILE = "tissue.json"
"""``tt-viz track``'s tissue summary, its name in the output folder."""
MAX_RANGES_SHOWN = 8
"""Frame ranges listed per unreliable region in the run summary (the rest are counted)."""
ISOTROPIC_TITLE = "Layouts too isotropic for a PCA frame"
UNRELIABLE_TITLE = "unreliable regions (too few visible points; last Gaussian carried)"


# -- numbers ---------------------------------------------------------------------------------


def fmt(v: object, unit: str = "", *, missing: str = MISSING) -> str:
    """A value for a summary: floats with 2 decimals, others as they print, None as ``missing``."""
    if v is None:
        return missing
    if isinstance(v, float):
        return f"{v:.2f}{unit}"
    return f"{v}{unit}"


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


# -- the summary of tt-viz track --------------------------------------------------------------


def tissue_summary_lines(name: str, s: dict[str, Any], *, markdown: bool) -> list[str]:
    """What ``tt-viz track`` did on session ``name``, from its tissue summary ``s``
    (``tissue.json``), for the terminal (``markdown=False``) and ``run/summary``: frames, points,
    regions, how much was seen, how the frame moved, unreliable regions and layouts too isotropic
    for a PCA frame."""
    block = s["sessions"][name]
    tr, fc, mo = block["tracking"], block["frame_conditioning"], block["reference_frame"]
    tracker = s["tracker"]
    w, h = block["image_size"]
    crop = block["crop"]
    where = f" (cut from the source frames at x={crop[0]}, y={crop[1]})" if crop else ""
    regions = ", ".join(f"{n} ({k} points)" for n, k in block["regions"].items())
    items = [
        f"session {name}: {block['frames']} frames of {w}x{h}{where}",
        f"{block['landmarks']['tissue']} tissue landmarks (annotated on frame "
        f"{block['landmarks']['annotated_frame']}) in {len(block['regions'])} regions: {regions}",
        f"tracked by {tracker['name']}: tissue visible in {tr['tissue_visible']:.0%} of "
        f"point-frames, mean confidence {tr['tissue_confidence']:.2f}",
        f"reference frame: moved {mo['moved_px']:.1f} px (path {mo['path_px']:.1f} px), "
        f"turned {mo['turned_deg']:.2f}°; conditioning median {fc['median']:.2f} "
        f"(threshold {fc['threshold']})",
    ]
    if block["landmarks"]["tool"]:
        items.append(
            f"{block['landmarks']['tool']} tool landmarks tracked (visible "
            f"{tr['tool_visible']:.0%}); no model is fitted by track"
        )
    if markdown:
        lines = ["# Tissue-only run", "", *(f"- {item}" for item in items)]
    else:
        lines = [f"  {item}" for item in items]
    lines += unreliable_lines(s, markdown=markdown)
    lines += isotropic_lines(s, markdown=markdown)
    if markdown:
        lines += settings_lists(s)
        lines += ["", "Machine-readable: `run/tissue` (JSON)."]
    return lines


def tissue_summary_text(
    name: str, s: dict[str, Any], out: Path, extra_rrd: Path | None, command: str = "tt-viz"
) -> str:
    """``tt-viz track``'s terminal summary (:func:`tissue_summary_lines`), then where the outputs
    are and the command that opens the recording (:func:`outputs_tail`)."""
    files = [("tracks", out / "tracks" / (name + ".npz")), ("summary", out / TISSUE_SUMMARY_FILE)]
    lines = ["", "tt-viz track: done", "", *tissue_summary_lines(name, s, markdown=False)]
    lines += outputs_tail(files, out / "recording.rrd", extra_rrd, command)
    return "\n".join(lines)


# -- the end of a command's summary, and a run's files ------------------------------


def summary_text(
    result: RunResult, out: Path, extra_rrd: Path | None, command: str = "tt-viz"
) -> str:
    """The run summary for the terminal, then where the outputs are and the one command (with
    ``command``, the way tt-viz was started, and shell-quoted paths) that opens the recording."""
    online = isinstance(result.metrics.get("online"), dict)
    contact = any(r.geometry is not None for r in result.sessions)
    files = [
        ("predictions", out / "predictions.csv"),
        *([("online", out / "predictions_online.csv")] if online else []),
        *([("contact", out / "contact.csv")] if contact else []),
        ("metrics", out / "metrics.json"),
        ("tracks", f"{out / 'tracks'}/"),
    ]
    lines = ["tt-viz: done", "", *summary_lines(result, markdown=False)]
    lines += outputs_tail(files, out / "recording.rrd", extra_rrd, command)
    return "\n".join(lines)


def outputs_tail(
    files: Sequence[tuple[str, Path | str]], rrd: Path, extra_rrd: Path | None, command: str
) -> list[str]:
    """The end of a summary: ``files`` as ``(label, path)`` rows, the recording (and its copy
    ``extra_rrd``), then the one command that opens it (``command``: how tt-viz was started;
    paths shell-quoted)."""
    lines = ["", *(f"  {label:<12} {path}" for label, path in files), f"  {'recording':<12} {rrd}"]
    if extra_rrd is not None:
        lines.append(f"  {'':<12} {extra_rrd}")
    return [*lines, "", f"open it with: {command} replay {shlex.quote(str(rrd))}"]


def _shown(path: str) -> str:
    """``path`` relative to the working folder when it lies inside it, shell-quoted."""
    p = Path(path)
    try:
        p = p.relative_to(Path.cwd())
    except ValueError:
        pass
    return shlex.quote(str(p))


def command_to_paste(argv0: str) -> str:
    """The command that starts tt-viz the way ``argv0`` (a process's ``sys.argv[0]``) did:
    ``tt-viz`` when that name on PATH is this program, the script's path as it was typed
    otherwise (``.venv/bin/tt-viz``), ``PYTHON -m tt_viz`` when run as a module; shell-quoted."""
    arg = argv0
    prog = Path(arg)
    if prog.parent.name == "tt_viz" and prog.name in ("__main__.py", "cli.py"):
        return f"{_shown(sys.executable)} -m tt_viz"
    if prog.name in ("tt-viz", "tt-viz.exe"):
        found = shutil.which("tt-viz")
        if found is not None and prog.exists() and os.path.samefile(found, prog):
            return "tt-viz"
        return shlex.quote(arg)
    return "tt-viz"


def write_run_outputs(folder: Path, result: RunResult, *, tracks: bool = True) -> None:
    """``predictions.csv``, ``predictions_online.csv`` (with horizons), ``contact.csv`` (with
    sessions with depth), ``metrics.json`` and (with ``tracks``) ``tracks/<session>.npz`` of a
    run, into ``folder``."""
    rows = []
    for r in result.sessions:
        d, p = r.demonstration, r.prediction
        rows.extend(prediction_rows(r.name, d.frame, d.t, r.test, p.xy, p.angle, p.xy_std))
        if tracks:
            write_tracks(folder / "tracks" / f"{r.name}.npz", r.tracks)
    write_predictions(folder / "predictions.csv", rows)
    online = [
        row
        for r in result.sessions
        for k, (o, _) in r.online.items()
        for row in online_prediction_rows(
            r.name,
            r.demonstration.frame,
            r.demonstration.t,
            r.test,
            k,
            o.pose.xy,
            o.pose.angle,
            o.pose.xy_std,
        )
    ]
    if any(r.online for r in result.sessions):
        write_predictions(folder / "predictions_online.csv", online, ONLINE_PREDICTION_COLUMNS)
    contact = [
        row
        for r in result.sessions
        if (g := r.geometry) is not None
        for row in contact_rows(
            r.name,
            r.demonstration.frame,
            r.demonstration.t,
            r.test,
            g.distance,
            g.contact,
            g.tip,
            g.predicted_tip if g.predicted_tip is not None else np.full((g.n_frames, 3), np.nan),
            contact_error(g),
        )
    ]
    if any(r.geometry is not None for r in result.sessions):
        write_predictions(folder / "contact.csv", contact, CONTACT_COLUMNS)
    write_metrics(folder / "metrics.json", result.metrics)
