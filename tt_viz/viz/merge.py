"""Two recordings merged into one for ``tt-viz compare`` (:mod:`tt_viz.commands.compare` compares
their metrics), and their embedded metrics read.

rerun's viewer shows one recording at a time, so the merged recording holds both runs' entity
trees under ``base/`` and ``new/`` (every chunk re-sent with the prefix, static data such as the
video assets included, on the same ``frame`` and ``t`` timelines), plus::

    diff/<s>/<kind>/<series>     new - base of the per-frame error plots/<s>/error/<kind>/<series>
                                 (frames both runs scored; kind position_px or angle_deg)
    run/comparison               the metric table (text)

and its own blueprint: per session, the two runs' frame views side by side above their error
plots and the error difference.
"""

from __future__ import annotations

import re
import uuid
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from tt_viz.io.atomic import atomic_destination
from tt_viz.viz import paths
from tt_viz.viz.blueprint import SessionLayout, frame_view, opening_order, time_panel
from tt_viz.viz.columns import FRAME, TIME
from tt_viz.viz.inspect import RecordingError, read_columns, read_metrics, validate_recording
from tt_viz.viz.style import ERROR_COLORS

__all__ = [
    "COMPARISON",
    "DIFF",
    "ERROR_KINDS",
    "SCALARS",
    "SIDES",
    "compare_blueprint",
    "diff_plot",
    "merge_recordings",
    "metrics_of",
    "session_layouts",
    "session_view",
    "side",
]


SIDES = ("base", "new")
"""The two runs' entity-path prefixes in the merged recording."""
DIFF = "diff"
COMPARISON = "run/comparison"
SCALARS = "Scalars:scalars"

_PART = r"((?:\\.|[^/\\])+)"
_ERROR_SERIES = re.compile(rf"^/{paths.PLOTS}/{_PART}/error/{_PART}/{_PART}$")
"""``/plots/<s>/error/<kind>/<series>`` with the session part still escaped."""


def side(prefix: str, entity: str) -> str:
    """An entity path of one run inside the merged recording: ``<prefix>/<entity>``."""
    return f"{prefix}/{entity.lstrip('/')}"


def diff_plot(name: str, kind: str, series: str) -> str:
    """``diff/<s>/<kind>/<series>``: the new run's error minus the base run's."""
    return f"{DIFF}/{paths.part(name)}/{kind}/{series}"


def metrics_of(path: str | Path) -> dict[str, Any]:
    """A recording's embedded metrics.

    Raises
    ------
    RecordingError
        For an unreadable file, or one without metrics (its run did not finish).
    """
    try:
        metrics = read_metrics(path)
    except ValueError as err:  # RecordingError, or run/metrics that is not JSON
        if isinstance(err, RecordingError):
            raise
        raise RecordingError(f"{path}: run/metrics is not valid JSON ({err})") from None
    if metrics is None:
        raise RecordingError(f"{path}: no metrics in the recording (did its run finish?)")
    return metrics


def session_layouts(*metrics: dict[str, Any]) -> list[SessionLayout]:
    """The sessions of either run (the base's first) with their split, as the metrics give
    it: held out (every frame a test frame), or the last ``test_frames`` frames tested."""
    layouts: dict[str, SessionLayout] = {}
    for m in metrics:
        for name, s in (m.get("sessions") or {}).items():
            if name in layouts or not isinstance(s, dict):
                continue
            frames, tested = int(s.get("frames") or 0), int(s.get("test_frames") or 0)
            test = (frames - tested, frames - 1) if frames and tested else None
            layouts[name] = SessionLayout(
                name,
                held_out=bool(s.get("held_out")),
                test_range=test,
                n_frames=frames or None,
            )
    return list(layouts.values())


def merge_recordings(
    base: str | Path,
    new: str | Path,
    out: str | Path,
    *,
    session_names: Sequence[str | SessionLayout],
    summary: str = "",
) -> tuple[str, ...]:
    """Write one recording holding both runs under ``base/`` and ``new/``, the error differences
    (in the runs' colours: train green, test orange-red) and ``summary`` (text at
    ``run/comparison``), with the side-by-side blueprint (:func:`compare_blueprint`; sessions
    given as names, or with their splits to open on the held-out one).

    Returns
    -------
    The entity paths of the error differences written (``diff/<s>/<kind>/<series>``).

    Raises
    ------
    RecordingError
        For a missing or unreadable input.
    """
    readers = {s: validate_recording(p) for s, p in zip(SIDES, (base, new), strict=True)}
    stores = {}
    for s, reader in readers.items():
        recs = reader.recordings()
        if not recs:
            raise RecordingError(f"{reader.path}: the file holds no recording")
        stores[s] = recs[0]
    out = Path(out)
    if any(out.resolve() == Path(p).resolve() for p in (base, new)):
        raise RecordingError(f"{out}: the merged recording would overwrite an input")
    blueprint = compare_blueprint(session_names)
    rec = rr.RecordingStream(
        application_id=stores["base"].application_id, recording_id=str(uuid.uuid4())
    )
    entities: dict[str, set[str]] = {}
    with atomic_destination(out) as tmp:
        rec.save(tmp, default_blueprint=blueprint)
        try:
            rr.send_recording_name(f"compare {Path(base).name} vs {Path(new).name}", recording=rec)
            for s, reader in readers.items():
                entities[s] = _resend(reader, stores[s], s, rec)
            diffs = _send_differences(base, new, entities, rec)
            doc = rr.TextDocument(f"```\n{summary}\n```", media_type=rr.MediaType.MARKDOWN)
            rr.log(COMPARISON, doc, static=True, recording=rec)
            rec.flush()
        except (RuntimeError, OSError) as err:
            raise RecordingError(
                f"{out}: the merged recording could not be written ({err})"
            ) from None
        finally:
            rec.disconnect()
    return diffs


def _resend(reader: Any, store: Any, prefix: str, rec: rr.RecordingStream) -> set[str]:
    """Send every chunk of the recording under ``/<prefix>``, one at a time; return the entity
    paths seen.

    Reserved entities (``/__properties``: the source's recording properties) stay behind.
    """
    seen: set[str] = set()

    def prefixed() -> Iterator[Any]:
        for chunk in reader.stream(store=store):
            ep = chunk.entity_path
            if not ep.startswith("/__"):
                seen.add(ep)
                yield chunk.with_entity_path(f"/{prefix}{ep}")

    try:
        rr.send_chunks(prefixed(), recording=rec)
    except (RuntimeError, ValueError, OSError) as err:
        raise RecordingError(f"{reader.path}: unreadable .rrd file ({err})") from None
    return seen


def _scalars(path: str | Path, entity: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An error series' frames, normalised times and values, shape (R,) each."""
    cols = read_columns(path, entity)
    times = cols.get(TIME, cols[FRAME])
    rows = [(f, t, v[0]) for f, t, v in zip(cols[FRAME], times, cols[SCALARS], strict=True) if v]
    if not rows:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    f, t, v = zip(*rows, strict=True)
    return np.asarray(f, np.int64), np.asarray(t, np.int64), np.asarray(v, np.float64)


def _series_style(path: str | Path, entity: str) -> rr.SeriesLines | None:
    """The static line style (colour, name, width) of a run's series, or None without one."""
    try:
        cols = read_columns(path, entity, static=True)
    except RecordingError:
        return None
    colors, names, widths = (
        (cols.get(f"SeriesLines:{k}") or [None])[-1] for k in ("colors", "names", "widths")
    )
    if not colors:
        return None
    rgba = [((int(c) >> 24) & 255, (int(c) >> 16) & 255, (int(c) >> 8) & 255) for c in colors]
    return rr.SeriesLines(colors=rgba, names=names or None, widths=widths or None)


def _send_differences(
    base: str | Path, new: str | Path, entities: dict[str, set[str]], rec: rr.RecordingStream
) -> tuple[str, ...]:
    """``diff/<s>/<kind>/<series>`` = new - base at the frames both runs scored."""
    written = []
    for ep in sorted(entities["base"] & entities["new"]):
        m = _ERROR_SERIES.match(ep)
        if m is None:
            continue
        fb, tb, vb = _scalars(base, ep)
        fn, _, vn = _scalars(new, ep)
        common, ib, i_n = np.intersect1d(fb, fn, assume_unique=True, return_indices=True)
        if not len(common):
            continue
        target = f"{DIFF}/{m[1]}/{m[2]}/{m[3]}"
        style = _series_style(base, ep) or (
            rr.SeriesLines(colors=[ERROR_COLORS[m[2], m[3]]], names=[f"{m[2]} {m[3]}"])
            if (m[2], m[3]) in ERROR_COLORS
            else None
        )
        if style is not None:  # the run's colour (train green, test orange-red), not rerun's
            rr.log(target, style, static=True, recording=rec)
        rr.send_columns(
            target,
            indexes=[
                rr.TimeColumn(FRAME, sequence=common),
                rr.TimeColumn(TIME, sequence=tb[ib]),
            ],
            columns=rr.Scalars.columns(scalars=vn[i_n] - vb[ib]),
            recording=rec,
        )
        written.append(target)
    return tuple(written)


ERROR_KINDS = (("position_px", "position error (px)"), ("angle_deg", "angle error (°)"))
"""The per-frame error series compared, each on its own axis."""


def session_view(name: str, title: str | None = None, n_frames: int | None = None) -> rrb.Vertical:
    """One session of both runs: frame views side by side (its trails over ``n_frames``
    frames, :func:`~tt_viz.viz.blueprint.frame_view`), then per error kind (position in px,
    angle in degrees: never on one axis) both runs' plots and their difference; the tab named
    ``title`` (default: the session's name)."""
    frames = rrb.Horizontal(
        *[frame_view(name, n_frames, root=s, title=f"{s}: {name}") for s in SIDES]
    )
    legend = rrb.PlotLegend(rrb.Corner2D.LeftTop)
    rows = [
        rrb.Horizontal(
            *[
                rrb.TimeSeriesView(
                    origin=side(s, f"{paths.plots(name)}/error/{kind}"),
                    name=f"{s}: {label}, train (green) / test (orange-red)",
                    plot_legend=legend,
                )
                for s in SIDES
            ],
            rrb.TimeSeriesView(
                origin=f"{DIFF}/{paths.part(name)}/{kind}",
                name=f"{label}: new - base (below 0: new is better)",
                plot_legend=legend,
            ),
        )
        for kind, label in ERROR_KINDS
    ]
    return rrb.Vertical(frames, *rows, row_shares=[3, 1, 1], name=title or name)


def compare_blueprint(sessions: Sequence[str | SessionLayout]) -> rrb.Blueprint:
    """The merged recording's layout: one tab per session (:func:`session_view`) above the
    metric table, opened as a run's recording opens (:mod:`tt_viz.viz.blueprint`): on the
    held-out session's tab (else the first with test frames), paused on the ``frame``
    timeline with its test frames selected."""
    layouts = [s if isinstance(s, SessionLayout) else SessionLayout(s) for s in sessions]
    if not layouts:
        raise ValueError("compare_blueprint needs at least one session name")
    ordered = opening_order(layouts)
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Tabs(
                *[session_view(s.name, s.title, s.n_frames) for s in ordered],
                active_tab=0,
                name="sessions: base | new",
            ),
            rrb.TextDocumentView(origin=COMPARISON, name="metrics: base vs new"),
            row_shares=[4, 1],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        time_panel(ordered[0]),
        auto_views=False,
    )
