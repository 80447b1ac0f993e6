"""`tt-viz compare`: two runs' metrics side by side, the gate on test errors, the merged recording.

The metric table and the gate are checked on plain dicts; the command end to end on small
recordings (3 synthetic sessions x 16 frames): two made from the same seed (identical), one with
fewer components (different error series), and one whose embedded metrics were made worse.
"""

from __future__ import annotations

import copy
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from click.testing import CliRunner
from rerun.chunk import RrdReader

from tt_viz.cli import main
from tt_viz.commands.compare import (
    MISSING,
    compare_metrics,
    compare_recordings,
    flatten,
    format_comparison,
    input_differences,
    is_test_error,
    percent_change,
    shown_rows,
)
from tt_viz.learn.estimator import ToolTissueModel
from tt_viz.pipeline import run_pipeline
from tt_viz.synthetic import make_demonstrations, session_input
from tt_viz.viz import inspect_recording, open_recording, paths, read_metrics, verify_recording
from tt_viz.viz.inspect import read_columns
from tt_viz.viz.merge import COMPARISON, SIDES, compare_blueprint, diff_plot

N_SESSIONS, N_FRAMES = 3, 16


def _metrics() -> dict:
    """A small metrics dict shaped like a run's (overall, per session, per horizon, model)."""
    split = {"position_px": 10.0, "angle_deg": 2.0, "position_px_median": 9.0, "frames": 16}
    return {
        "train": {**split, "position_px": 5.0},
        "test": dict(split),
        "sessions": {
            "s.0": {"train_position_px": 5.0, "test_position_px": None, "held_out": False},
            "s.1": {"train_position_px": None, "test_position_px": 10.0, "test_angle_deg": 2.0},
        },
        "online": {
            "settings": {"anchor": True},
            "horizons": {"10": {"train": dict(split), "test": dict(split)}},
        },
        "model": {"n_components": 5, "frames": ["tissue"], "converged": True},
    }


# --- the table and the gate (no recordings) -----------------------------------------------------


def test_flatten_keys_by_path():
    flat = flatten(_metrics())
    assert flat[("test", "position_px")] == 10.0
    assert flat[("sessions", "s.1", "test_position_px")] == 10.0
    assert flat[("online", "horizons", "10", "test", "angle_deg")] == 2.0
    assert flat[("model", "frames")] == ["tissue"]  # lists are leaves
    assert flatten({"a": {}}) == {("a",): {}}


def test_test_errors_are_the_gated_entries():
    gated = [
        ("test", "position_px"),
        ("test", "angle_deg"),
        ("test", "position_px_median"),
        ("test", "angle_deg_median"),
        ("sessions", "s", "test_position_px"),
        ("sessions", "s", "test_angle_deg"),
        ("online", "horizons", "5", "test", "position_px"),
    ]
    not_gated = [
        ("train", "position_px"),
        ("test", "frames"),
        ("test", "position_ratio"),
        ("sessions", "s", "train_position_px"),
        ("sessions", "s", "test_frames"),
        ("online", "horizons", "5", "train", "position_px"),
        ("model", "n_components"),
    ]
    assert all(is_test_error(k) for k in gated)
    assert not any(is_test_error(k) for k in not_gated)


def test_percent_change():
    assert percent_change(10.0, 11.0) == pytest.approx(10.0)
    assert percent_change(10.0, 9.0) == pytest.approx(-10.0)
    assert percent_change(0.0, 0.0) == 0.0
    assert percent_change(0.0, 1.0) == math.inf
    assert percent_change(-2.0, -1.0) == pytest.approx(50.0)


def test_identical_metrics_have_zero_differences():
    m = _metrics()
    c = compare_metrics(m, copy.deepcopy(m), fail_if_worse=0.0)
    assert c.identical and c.differences == () and c.worse == ()
    assert c.exit_code == 0
    text = format_comparison(c)
    assert "identical" in text
    assert "WORSE" not in text and "*" not in text
    # no table of unchanged rows (--all lists them)
    assert "  metric  " not in text and "test.position_px" not in text
    assert f"({len(list(shown_rows(c, every=True)))} unchanged metrics not shown: --all" in text
    assert "test.position_px" in format_comparison(c, every=True)


@pytest.mark.parametrize(
    ("path", "name"),
    [
        (("test", "position_px"), "test.position_px"),
        (("test", "angle_deg"), "test.angle_deg"),
        (("sessions", "s.1", "test_position_px"), "sessions.s.1.test_position_px"),
        (
            ("online", "horizons", "10", "test", "position_px"),
            "online.horizons.10.test.position_px",
        ),
    ],
)
def test_a_worse_test_error_fails_the_gate_with_its_name(path, name):
    base, new = _metrics(), _metrics()
    d = new
    for p in path[:-1]:
        d = d[p]
    d[path[-1]] *= 1.10  # 10 % worse
    fail = compare_metrics(base, new, fail_if_worse=5.0)
    assert [r.name for r in fail.worse] == [name]
    assert fail.exit_code == 1
    text = format_comparison(fail)
    assert f"WORSE by more than 5%: {name} +10%" in text
    assert compare_metrics(base, new, fail_if_worse=15.0).exit_code == 0
    assert compare_metrics(base, new).exit_code == 0  # no gate without a threshold


def test_better_and_training_errors_never_fail():
    base, new = _metrics(), _metrics()
    new["test"]["position_px"] = 5.0  # better
    new["train"]["position_px"] = 50.0  # worse, but training
    new["sessions"]["s.0"]["train_position_px"] = 50.0
    c = compare_metrics(base, new, fail_if_worse=0.0)
    assert c.exit_code == 0 and len(c.differences) == 3


def test_base_zero_is_worse_when_new_is_positive():
    base, new = _metrics(), _metrics()
    base["test"]["angle_deg"], new["test"]["angle_deg"] = 0.0, 0.1
    c = compare_metrics(base, new, fail_if_worse=1000.0)
    assert [r.name for r in c.worse] == ["test.angle_deg"]


def test_missing_and_none_are_listed_not_gated():
    base, new = _metrics(), _metrics()
    new["test"]["angle_deg"] = None
    del new["sessions"]["s.1"]
    c = compare_metrics(base, new, fail_if_worse=0.0)
    assert c.exit_code == 0
    rows = {r.name: r for r in c.differences}
    assert rows["test.angle_deg"].new is None
    assert rows["sessions.s.1.test_position_px"].new is MISSING
    assert "(absent)" in format_comparison(c)


def test_the_table_lists_the_rows_that_differ_only():
    base, new = _metrics(), _metrics()
    new["test"]["position_px"] = 11.0
    new["model"]["n_components"] = 3
    text = format_comparison(compare_metrics(base, new))
    table = [ln.split()[0] for ln in text.splitlines() if ln.endswith("*")]
    assert table == ["test.position_px", "model.n_components"]
    assert "train.position_px" not in text and "online.horizons" not in text
    assert "unchanged metrics not shown: --all lists every one" in text
    assert "inputs differ" not in text


def test_the_runs_inputs_differ_by_seed_or_sessions():
    base, new = _metrics(), _metrics()
    base["settings"] = {"seed": 0, "sessions": ["s.0", "s.1"]}
    new["settings"] = {"seed": 0, "sessions": ["s.0", "s.1"]}
    assert input_differences(compare_metrics(base, new)) == []
    new["settings"]["seed"] = 1
    c = compare_metrics(base, new)
    assert input_differences(c) == ["seed 0 vs 1"]
    assert "the runs' inputs differ (seed 0 vs 1): their metrics are of other data" in (
        format_comparison(c)
    )
    new["settings"] = {"seed": 0, "sessions": ["s.0", "s.2"]}
    assert input_differences(compare_metrics(base, new)) == [
        "sessions only in base: s.1",
        "sessions only in new: s.2",
    ]
    new["settings"]["sessions"] = ["s.1", "s.0"]
    assert input_differences(compare_metrics(base, new)) == ["the same sessions in another order"]
    # runs recorded before the settings named their inputs: the sessions block's names
    old, other = _metrics(), _metrics()
    other["sessions"]["s.2"] = other["sessions"].pop("s.1")
    assert input_differences(compare_metrics(old, other)) == [
        "sessions only in base: s.1",
        "sessions only in new: s.2",
    ]


def test_table_lists_every_number_and_only_differing_settings():
    base, new = _metrics(), _metrics()
    new["model"]["n_components"] = 3
    text = format_comparison(compare_metrics(base, new), every=True)
    assert "1 of" in text
    for name in ("train.position_px", "test.position_px", "online.horizons.10.test.angle_deg"):
        assert name in text
    assert "model.n_components" in text
    assert "model.converged" not in text and "online.settings.anchor" not in text
    lines = text.splitlines()
    order = [
        next(i for i, ln in enumerate(lines) if f" {n} " in ln)
        for n in (
            "train.position_px",
            "test.position_px",
            "online.horizons.10.test.position_px",
            "sessions.s.0.train_position_px",
            "model.n_components",
        )
    ]
    assert order == sorted(order)


def test_negative_threshold_is_refused():
    with pytest.raises(ValueError, match="percentage"):
        compare_metrics({}, {}, fail_if_worse=-1.0)


def test_blueprint_needs_a_session():
    with pytest.raises(ValueError):
        compare_blueprint([])


# --- end to end on recordings -------------------------------------------------------------------


@dataclass(frozen=True)
class Runs:
    base: Path  # seed 0, 5 components
    same: Path  # made again from the same seeds
    other: Path  # 3 components: other error series
    worse: Path  # base with its embedded test errors made 10 % worse


def _record(path: Path, n_components: int) -> None:
    scenes = make_demonstrations(N_SESSIONS, n_frames=N_FRAMES, seed=0)
    last = len(scenes) - 1
    sessions = [session_input(s, held_out=i == last) for i, s in enumerate(scenes)]
    obs = open_recording(save=path, sessions=[s.name for s in sessions])
    run_pipeline(sessions, ToolTissueModel(n_components=n_components), observer=obs)
    obs.close()


def _with_metrics(src: Path, dest: Path, metrics: dict) -> None:
    """A copy of ``src`` whose embedded metrics are ``metrics``."""
    reader = RrdReader(src)
    store = reader.recordings()[0]
    rec = rr.RecordingStream(application_id=store.application_id, recording_id="worse")
    rec.save(dest)
    keep = [
        c
        for c in reader.stream(store=store)
        if c.entity_path not in ("/" + paths.METRICS, "/__properties")
    ]
    rr.send_chunks(keep, recording=rec)
    rr.log(paths.METRICS, rr.TextDocument(json.dumps(metrics)), static=True, recording=rec)
    rec.flush()
    rec.disconnect()


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Runs:
    d = tmp_path_factory.mktemp("compare")
    r = Runs(d / "base.rrd", d / "same.rrd", d / "other.rrd", d / "worse.rrd")
    _record(r.base, 5)
    _record(r.same, 5)
    _record(r.other, 3)
    m = read_metrics(r.base)
    m["test"]["position_px"] *= 1.10
    _with_metrics(r.base, r.worse, m)
    return r


def _cli(*args) -> tuple[int, str]:
    res = CliRunner().invoke(main, ["compare", *map(str, args)])
    return res.exit_code, res.output


@pytest.mark.slow
def test_runs_from_the_same_seeds_are_identical(runs):
    code, out = _cli(runs.base, runs.same, "--fail-if-worse", "0")
    assert code == 0, out
    assert "identical: no metric differs" in out
    assert "WORSE" not in out
    assert len(out.splitlines()) < 10 and "test.position_px" not in out, out  # no rows of zeros
    code, every = _cli(runs.base, runs.same, "--all")
    assert code == 0 and "test.position_px" in every and len(every.splitlines()) > 50
    result = compare_recordings(runs.base, runs.same, fail_if_worse=0.0)
    assert result.comparison.differences == () and result.exit_code == 0
    settings = read_metrics(runs.base)["settings"]
    assert settings["sessions"] == [f"synthetic_{i:02d}" for i in range(N_SESSIONS)]
    assert "seed" in settings


@pytest.mark.slow
def test_a_worse_run_exits_1_naming_the_metric(runs):
    code, out = _cli(runs.base, runs.worse, "--fail-if-worse", "5")
    assert code == 1, out
    assert "WORSE by more than 5%: test.position_px +10%" in out
    assert "1 of" in out  # nothing else differs
    code, out = _cli(runs.base, runs.worse, "--fail-if-worse", "15")
    assert code == 0, out
    code, out = _cli(runs.worse, runs.base, "--fail-if-worse", "0")  # better: passes
    assert code == 0, out


@pytest.mark.slow
def test_unreadable_input_exits_2_in_one_line(runs, tmp_path):
    truncated = tmp_path / "truncated.rrd"
    truncated.write_bytes(runs.base.read_bytes()[: runs.base.stat().st_size // 2])
    foreign = tmp_path / "foreign.rrd"
    foreign.write_text("not a recording")
    unfinished = tmp_path / "unfinished.rrd"
    open_recording(save=unfinished, sessions=["s"]).close()  # no run/metrics
    for bad, why in [
        (tmp_path / "missing.rrd", "file not found"),
        (truncated, "truncated"),
        (foreign, "not a rerun .rrd file"),
        (unfinished, "no metrics"),
    ]:
        for args in ((runs.base, bad), (bad, runs.base)):
            code, out = _cli(*args)
            assert code == 2, out
            assert len(out.strip().splitlines()) == 1 and why in out, out
            assert "Traceback" not in out


@pytest.mark.slow
def test_merged_recording_holds_both_trees_and_the_differences(runs, tmp_path):
    out = tmp_path / "merged.rrd"
    code, text = _cli(runs.base, runs.other, "--out", out)
    assert code == 0, text
    assert f"merged recording: {out}" in text
    verify_recording(out)
    merged = inspect_recording(out)
    pairs = zip(SIDES, (runs.base, runs.other), strict=True)
    sources = {s: inspect_recording(p)["entities"] for s, p in pairs}
    for s, entities in sources.items():
        for ep, e in entities.items():
            if ep.startswith("/__"):
                continue
            m = merged["entities"][f"/{s}{ep}"]
            assert (m["rows"], m["static_rows"]) == (e["rows"], e["static_rows"]), ep
    names = [f"synthetic_{i:02d}" for i in range(N_SESSIONS)]
    for name in names:  # the video stream (its static codec too) came along for both runs
        for s in SIDES:
            video = merged["entities"][f"/{s}/{paths.video(name)}"]
            assert "VideoStream" in video["archetypes"] and video["static_rows"] >= 1
    # the blueprint: each session's frame views and error plots of both runs, and the difference
    views = {(v["kind"], v["origin"]) for v in merged["views"]}
    for name in names:
        for s in SIDES:
            assert ("2D", f"{s}/{paths.video(name)}") in views
        for kind in ("position_px", "angle_deg"):  # px and degrees never share an axis
            for s in SIDES:
                assert ("TimeSeries", f"{s}/{paths.plots(name)}/error/{kind}") in views
            assert ("TimeSeries", f"diff/{name}/{kind}") in views
    assert ("TextDocument", COMPARISON) in views
    # the differences: new - base per frame, on the frame timeline
    for name, split in [(names[0], "train"), (names[-1], "test")]:
        for kind in ("position_px", "angle_deg"):
            ep = paths.error_plot(name, kind, split)
            b, n = read_columns(runs.base, ep), read_columns(runs.other, ep)
            d = read_columns(out, diff_plot(name, kind, split))
            assert d["frame"] == b["frame"] == n["frame"]
            assert d["t"] == b["t"]
            want = np.asarray(n["Scalars:scalars"]) - np.asarray(b["Scalars:scalars"])
            np.testing.assert_allclose(np.asarray(d["Scalars:scalars"]), want, atol=1e-9)
            assert np.abs(want).max() > 0  # the two runs do differ
    doc = read_columns(out, COMPARISON, static=True)["TextDocument:text"][-1][0]
    assert "test.position_px" in doc and "model.n_components" in doc


def _blueprint_rows(path: Path) -> dict[str, dict[str, list]]:
    """The merged recording's blueprint as stored: per entity, each component's values."""
    reader = RrdReader(path)
    rows: dict[str, dict[str, list]] = {}
    for chunk in reader.stream(store=reader.blueprints()[-1]):
        rb = chunk.to_record_batch()
        got = rows.setdefault(chunk.entity_path, {})
        for name in rb.schema.names:
            if ":" in name:
                got.setdefault(name, []).extend(rb.column(name).to_pylist())
    return rows


@pytest.mark.slow
def test_merged_recording_opens_as_a_runs_does(runs, tmp_path):
    """On the held-out session's tab, first and active, paused on the frame timeline with its
    test frames selected (as the demo's recording opens); the differences drawn in the runs'
    colours, train green and test orange-red."""
    from tt_viz.viz.style import TEST_COLOR, TRAIN_COLOR

    out = tmp_path / "merged.rrd"
    assert _cli(runs.base, runs.other, "--out", out)[0] == 0
    names = [f"synthetic_{i:02d}" for i in range(N_SESSIONS)]
    held = names[-1]
    stored = _blueprint_rows(out)
    panel = stored["/time_panel"]
    assert panel["TimePanelBlueprint:timeline"] == [["frame"]]
    assert panel.get("TimePanelBlueprint:play_state") == [[1]]  # paused
    assert panel["TimePanelBlueprint:time_selection"] == [[{"min": 0, "max": N_FRAMES - 1}]]
    assert panel["TimePanelBlueprint:loop_mode"] == [[2]]  # the selection: opens on frame 0
    titles = [r.get("ContainerBlueprint:display_name") for r in stored.values()]
    assert [[f"{held} (held out)"]] in titles  # the held-out session's tab, under its title
    packed = {c: (c[0] << 24) | (c[1] << 16) | (c[2] << 8) | 255 for c in (TRAIN_COLOR, TEST_COLOR)}
    for name, split, color in [(names[0], "train", TRAIN_COLOR), (held, "test", TEST_COLOR)]:
        for kind in ("position_px", "angle_deg"):
            ep = diff_plot(name, kind, split)
            style = read_columns(out, ep, static=True) if _has_static(out, ep) else {}
            assert style.get("SeriesLines:colors", [None])[-1] == [packed[color]], ep
    # the layout: the held-out session's tab first and active
    from tt_viz.viz.merge import session_layouts

    layouts = session_layouts(read_metrics(runs.base), read_metrics(runs.other))
    assert [(s.name, s.held_out, s.test_range) for s in layouts] == [
        *[(n, False, None) for n in names[:-1]],
        (held, True, (0, N_FRAMES - 1)),
    ]
    tabs = compare_blueprint(layouts).root_container.contents[0]
    assert tabs.active_tab == 0
    assert [t.name for t in tabs.contents] == [f"{held} (held out)", *names[:-1]]


def _has_static(path: Path, entity: str) -> bool:
    try:
        read_columns(path, entity, static=True)
    except ValueError:
        return False
    return True


@pytest.mark.slow
def test_merging_a_run_with_itself(runs, tmp_path):
    out = tmp_path / "self.rrd"
    result = compare_recordings(runs.base, runs.base, out=out, fail_if_worse=0.0)
    assert result.exit_code == 0 and result.comparison.identical
    verify_recording(out)
    assert result.diff_series
    for ep in result.diff_series:
        assert np.all(np.asarray(read_columns(out, ep)["Scalars:scalars"]) == 0)


@pytest.mark.slow
def test_merged_recording_never_overwrites_an_input(runs):
    before = runs.same.read_bytes()
    code, out = _cli(runs.base, runs.same, "--out", runs.same)
    assert code == 2 and "would overwrite an input" in out, out
    assert runs.same.read_bytes() == before
