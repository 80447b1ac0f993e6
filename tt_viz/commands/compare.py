"""What ``tt-viz compare`` does: two runs' metrics side by side and the gate on their test errors
(plain dicts, no rerun), and with ``--out`` the merged recording (:func:`compare_recordings`,
through :mod:`tt_viz.viz.merge`, the only part that reads and writes recordings).

A metrics dict (``metrics.json``, or the JSON a recording embeds at ``run/metrics``) is flattened
to one row per leaf, keyed by its path (shown dotted: ``test.position_px``,
``sessions.synthetic_04.test_position_px``, ``online.horizons.10.test.position_px``,
``model.n_components``). The *test errors* are the position and angle errors (means and
medians) of the test split: overall, per session and per online horizon. A test error is
*worse by more than PCT* when ``(new - base) / base * 100 > PCT`` (with base 0: when new > 0).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "ERRORS",
    "MISSING",
    "SETTINGS",
    "CompareResult",
    "Comparison",
    "Key",
    "MetricRow",
    "compare_metrics",
    "compare_recordings",
    "dotted",
    "flatten",
    "format_comparison",
    "input_differences",
    "is_number",
    "is_setting",
    "is_test_error",
    "percent_change",
    "shown_rows",
]


Key = tuple[str, ...]
"""A metric's path in the metrics dict, e.g. ``("sessions", "synthetic_04", "test_angle_deg")``."""

ERRORS = ("position_px", "angle_deg", "position_px_median", "angle_deg_median")
"""The error entries the gate reads (px, degrees)."""

SETTINGS = (("model",), ("settings",), ("online", "settings"))
"""Key prefixes of settings: listed only where the two runs differ."""

_ORDER = ("train", "test", "online", "sessions")
"""Top-level sections first in the table, in this order; the others follow by name."""


class _Missing:
    """A key one of the two runs does not have."""

    def __repr__(self) -> str:
        return "MISSING"


MISSING: Any = _Missing()


def flatten(metrics: Mapping[str, Any], prefix: Key = ()) -> dict[Key, Any]:
    """The leaves of a nested metrics dict by their key paths (lists and empty dicts are leaves)."""
    out: dict[Key, Any] = {}
    for k, v in metrics.items():
        key = (*prefix, str(k))
        if isinstance(v, Mapping) and v:
            out.update(flatten(v, key))
        else:
            out[key] = v
    return out


def dotted(key: Key) -> str:
    """A key as text: its parts joined by dots."""
    return ".".join(key)


def is_number(v: Any) -> bool:
    """A real number (booleans and None are not)."""
    return isinstance(v, int | float) and not isinstance(v, bool)


def is_setting(key: Key) -> bool:
    """A model or pipeline setting (or one of the online predictor's)."""
    return any(key[: len(p)] == p for p in SETTINGS)


def is_test_error(key: Key) -> bool:
    """A test error the gate reads: ``test.<e>``, ``sessions.<s>.test_<e>``,
    ``online.horizons.<K>.test.<e>`` with ``<e>`` one of :data:`ERRORS`."""
    match key:
        case ("test", e):
            return e in ERRORS
        case ("sessions", _, e):
            return e.startswith("test_") and e[len("test_") :] in ERRORS
        case ("online", "horizons", _, "test", e):
            return e in ERRORS
    return False


def percent_change(base: float, new: float) -> float:
    """``(new - base) / |base| * 100``; with base 0: 0 if new is 0, else ±inf by new's sign."""
    if base == 0:
        return 0.0 if new == 0 else math.copysign(math.inf, new)
    return (new - base) / abs(base) * 100.0


def _same(a: Any, b: Any) -> bool:
    if is_number(a) and is_number(b):
        return a == b or (math.isnan(a) and math.isnan(b))
    return type(a) is type(b) and a == b


@dataclass(frozen=True)
class MetricRow:
    """One metric of both runs.

    Attributes
    ----------
    key : its path in the metrics dict.
    base, new : the two runs' values (:data:`MISSING` where a run lacks the key).
    """

    key: Key
    base: Any
    new: Any

    @property
    def name(self) -> str:
        return dotted(self.key)

    @property
    def differs(self) -> bool:
        return not _same(self.base, self.new)

    @property
    def numeric(self) -> bool:
        """Both values are numbers."""
        return is_number(self.base) and is_number(self.new)

    @property
    def delta(self) -> float | None:
        """``new - base`` where both are numbers."""
        return self.new - self.base if self.numeric else None

    @property
    def percent(self) -> float | None:
        """:func:`percent_change` where both are numbers."""
        return percent_change(self.base, self.new) if self.numeric else None

    @property
    def gated(self) -> bool:
        """A test error (see :func:`is_test_error`)."""
        return is_test_error(self.key)

    def worse_than(self, pct: float) -> bool:
        """A test error whose change exceeds ``pct`` percent."""
        p = self.percent
        return self.gated and p is not None and p > pct


@dataclass(frozen=True)
class Comparison:
    """Every metric of two runs, and the gate's threshold.

    Attributes
    ----------
    rows : one per key of either run, in table order (:func:`compare_metrics`).
    fail_if_worse : the gate's threshold in percent, or None for no gate.
    """

    rows: tuple[MetricRow, ...]
    fail_if_worse: float | None = None

    @property
    def differences(self) -> tuple[MetricRow, ...]:
        return tuple(r for r in self.rows if r.differs)

    @property
    def identical(self) -> bool:
        return not self.differences

    @property
    def worse(self) -> tuple[MetricRow, ...]:
        """The test errors over the threshold (none without a gate)."""
        if self.fail_if_worse is None:
            return ()
        return tuple(r for r in self.rows if r.worse_than(self.fail_if_worse))

    @property
    def exit_code(self) -> int:
        """1 when a test error got worse by more than the threshold, else 0."""
        return 1 if self.worse else 0


def _sort_key(key: Key) -> tuple[int, int, str]:
    top = key[0]
    rank = _ORDER.index(top) if top in _ORDER else len(_ORDER)
    return (int(is_setting(key)), rank, top)


def compare_metrics(
    base: Mapping[str, Any], new: Mapping[str, Any], *, fail_if_worse: float | None = None
) -> Comparison:
    """Both runs' metrics, key by key.

    Rows run train, test, online, sessions, the other sections, then settings; within a section
    in the base run's order, keys only the new run has after them.
    """
    if fail_if_worse is not None and not fail_if_worse >= 0:
        raise ValueError(f"fail_if_worse must be a percentage >= 0, got {fail_if_worse}")
    fb, fn = flatten(base), flatten(new)
    keys = list(fb) + [k for k in fn if k not in fb]
    keys.sort(key=_sort_key)  # stable: keeps the dict order within a section
    rows = tuple(MetricRow(k, fb.get(k, MISSING), fn.get(k, MISSING)) for k in keys)
    return Comparison(rows, fail_if_worse)


# --- the table ---------------------------------------------------------------------------------


def _value(v: Any) -> str:
    if v is MISSING:
        return "(absent)"
    if v is None:
        return "-"
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return f"{v:.6g}"
    text = str(v)
    return text if len(text) <= 24 else text[:21] + "..."


def _signed(v: float | None, unit: str = "") -> str:
    if v is None:
        return ""
    if math.isinf(v):
        return ("+" if v > 0 else "-") + "inf" + unit
    if v == 0:
        return "0" + unit
    return f"{v:+.4g}{unit}"


def shown_rows(comparison: Comparison, every: bool = False) -> Iterator[MetricRow]:
    """The rows of the table: those where the runs differ; with ``every``, also every other
    metric with a number on either side (settings only where they differ)."""
    for r in comparison.rows:
        if r.differs or (
            every and not is_setting(r.key) and (is_number(r.base) or is_number(r.new))
        ):
            yield r


def _names(v: Any) -> list[str] | None:
    return [str(n) for n in v] if isinstance(v, list) else None


def input_differences(comparison: Comparison) -> list[str]:
    """How the two runs' inputs differ, one phrase each (none when they are the same, or not
    known): the seed their sessions were made from and the sessions' names (the ``settings``
    block's ``seed`` and ``sessions``; for runs recorded without them, the names of the
    ``sessions`` block)."""
    rows = {r.key: r for r in comparison.rows}
    out = []
    seed = rows.get(("settings", "seed"))
    if seed is not None and seed.differs and MISSING not in (seed.base, seed.new):
        out.append(f"seed {_value(seed.base)} vs {_value(seed.new)}")
    listed = rows.get(("settings", "sessions"))
    base = _names(listed.base) if listed is not None else None
    new = _names(listed.new) if listed is not None else None
    if base is None or new is None:
        sessions = [r for r in comparison.rows if r.key[0] == "sessions" and len(r.key) > 2]
        base = list(dict.fromkeys(r.key[1] for r in sessions if r.base is not MISSING))
        new = list(dict.fromkeys(r.key[1] for r in sessions if r.new is not MISSING))
    only_base = [n for n in base if n not in new]
    only_new = [n for n in new if n not in base]
    if only_base:
        out.append(f"sessions only in base: {', '.join(only_base)}")
    if only_new:
        out.append(f"sessions only in new: {', '.join(only_new)}")
    if not (only_base or only_new) and base != new:
        out.append("the same sessions in another order")
    return out


def format_comparison(
    comparison: Comparison, labels: Sequence[str] = ("base", "new"), *, every: bool = False
) -> str:
    """The comparison as text for people: a verdict line, how the runs' inputs differ (if
    they do), the table of the metrics that differ (``every``: of every metric, see
    :func:`shown_rows`), the gate's verdict.

    Columns: metric, base, new, new - base, percent change; ``WORSE`` marks a test error over
    the threshold, ``*`` any other difference.
    """
    c = comparison
    n_diff = len(c.differences)
    lines = [
        f"compare  base {labels[0]}",
        f"         new  {labels[1]}",
        "identical: no metric differs"
        if c.identical
        else f"{n_diff} of {len(c.rows)} metrics differ",
    ]
    inputs = input_differences(c)
    if inputs:
        lines.append(
            f"the runs' inputs differ ({'; '.join(inputs)}): their metrics are of other data"
        )
    lines.append("")
    rows = list(shown_rows(c, every))
    if rows:
        width = max(len(r.name) for r in rows)
        lines.append(
            f"  {'metric':<{width}}  {'base':>12}  {'new':>12}  {'new - base':>11}  {'%':>8}"
        )
        worse = {r.key for r in c.worse}
        for r in rows:
            mark = "WORSE" if r.key in worse else ("*" if r.differs else "")
            lines.append(
                f"  {r.name:<{width}}  {_value(r.base):>12}  {_value(r.new):>12}  "
                f"{_signed(r.delta):>11}  {_signed(r.percent, '%'):>8}  {mark}".rstrip()
            )
        lines.append("")
    if not every:
        hidden = sum(1 for r in shown_rows(c, every=True) if not r.differs)
        if hidden:
            lines += [f"({hidden} unchanged metrics not shown: --all lists every one)", ""]
    if c.fail_if_worse is None:
        lines.append("no gate (--fail-if-worse not given)")
    elif c.worse:
        names = ", ".join(f"{r.name} {_signed(r.percent, '%')}" for r in c.worse)
        lines.append(f"WORSE by more than {c.fail_if_worse:g}%: {names}")
    else:
        lines.append(f"no test error worse by more than {c.fail_if_worse:g}%")
    return "\n".join(lines)


@dataclass(frozen=True)
class CompareResult:
    """What :func:`compare_recordings` found.

    Attributes
    ----------
    comparison : the metrics key by key, with the gate.
    text : the table for people (:func:`format_comparison`).
    merged : the merged recording written, or None.
    diff_series : entity paths of the error differences in it.
    """

    comparison: Comparison
    text: str
    merged: Path | None = None
    diff_series: tuple[str, ...] = ()

    @property
    def exit_code(self) -> int:
        return self.comparison.exit_code


def compare_recordings(
    base: str | Path,
    new: str | Path,
    *,
    out: str | Path | None = None,
    fail_if_worse: float | None = None,
    every: bool = False,
) -> CompareResult:
    """Compare two recordings' metrics; with ``out``, also write the merged recording.

    Parameters
    ----------
    base, new : the two ``.rrd`` files.
    out : where to write the merged recording (atomically), or None.
    fail_if_worse : the gate's threshold in percent (see the module docstring).
    every : the table lists every metric, not only those that differ.

    Raises
    ------
    tt_viz.viz.inspect.RecordingError
        For a missing or unreadable file, or one without metrics.
    """
    from tt_viz.viz.merge import merge_recordings, metrics_of, session_layouts

    mb, mn = metrics_of(base), metrics_of(new)
    comparison = compare_metrics(mb, mn, fail_if_worse=fail_if_worse)
    text = format_comparison(comparison, (str(base), str(new)), every=every)
    if out is None:
        return CompareResult(comparison, text)
    layouts = session_layouts(mb, mn)
    diffs = merge_recordings(base, new, out, session_names=layouts, summary=text)
    return CompareResult(comparison, text, Path(out), diffs)
