"""Online prediction (tt_viz.learn.online): causality, phase tracking, accuracy against offline, and
the run's outputs (predictions_online.csv, metrics, summary, recording)."""

from __future__ import annotations

import csv
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from sklearn.exceptions import NotFittedError

from tt_viz.cli import main
from tt_viz.io.outputs import ONLINE_PREDICTION_COLUMNS
from tt_viz.learn.estimator import ToolTissueModel
from tt_viz.learn.online import OnlinePredictor
from tt_viz.pipeline import run_pipeline
from tt_viz.records import Settings
from tt_viz.synthetic import (
    make_demonstrations,
    make_regional_demonstrations,
    make_regional_session,
    session_input,
    write_session,
)
from tt_viz.viz import inspect_recording, paths
from tt_viz.viz.inspect import read_columns


def _fit(scenes, held_out):
    run = run_pipeline(
        [session_input(s, held_out=i == held_out) for i, s in enumerate(scenes)],
        ToolTissueModel(n_components=6),
    )
    train = [r.demonstration.subset(~r.test) for r in run.sessions if (~r.test).any()]
    return run, train


@pytest.fixture(scope="module")
def paced():
    """Four regional sessions (paces within +-10 %), the last held out."""
    scenes = make_regional_demonstrations(4, n_frames=80, seed=1)
    run, train = _fit(scenes, 3)
    return scenes, run, train


@pytest.mark.slow
def test_prediction_for_a_frame_ignores_tool_poses_after_frame_minus_horizon(paced):
    _, run, train = paced
    d = run.sessions[3].demonstration
    pred = OnlinePredictor().fit(run.model, train)
    rng = np.random.default_rng(0)
    for k in (1, 5, 10, 20):
        base = pred.predict(d, k)
        for f in (8, 25, 40, 79):
            late = d.frame > f - k
            xy = d.tool_xy.copy()
            angle = d.tool_angle.copy()
            xy[late] += rng.normal(0.0, 40.0, (int(late.sum()), 2))
            angle[late] += rng.normal(0.0, 1.0, int(late.sum()))
            seen = d.tool_visible.copy()
            seen[late] &= rng.random(int(late.sum())) < 0.5
            other = pred.predict(replace(d, tool_xy=xy, tool_angle=angle, tool_visible=seen), k)
            assert other.phase[f] == base.phase[f]
            np.testing.assert_array_equal(other.pose.xy[f], base.pose.xy[f])
            np.testing.assert_array_equal(other.pose.angle[f], base.pose.angle[f])
            np.testing.assert_array_equal(other.pose.xy_covariance[f], base.pose.xy_covariance[f])
            assert other.n_observations[f] == base.n_observations[f]


@pytest.mark.slow
def test_too_few_observations_fall_back_to_the_offline_prediction(paced):
    _, run, train = paced
    d = run.sessions[3].demonstration
    o = OnlinePredictor(min_observations=5).fit(run.model, train).predict(d, 10)
    np.testing.assert_array_equal(o.fallback, o.n_observations < 5)
    assert o.fallback[:14].all() and not o.fallback[14:].any()
    off = run.model.predict(d)
    np.testing.assert_allclose(o.pose.xy[o.fallback], off.xy[o.fallback])
    np.testing.assert_array_equal(o.phase[o.fallback], d.t[o.fallback])


@pytest.mark.slow
def test_estimated_phase_tracks_a_slowed_down_training_demonstration():
    scenes = make_regional_demonstrations(4, n_frames=80, seed=2)
    run, train = _fit(scenes, None)
    pred = OnlinePredictor(n_align=2).fit(run.model, train)
    ref = scenes[0]
    slow = make_regional_session(ref.seed, name="slow", config=ref.config, pace=0.85 * ref.pace)
    res = run_pipeline(
        [session_input(s, held_out=i == 4) for i, s in enumerate([*scenes, slow])],
        ToolTissueModel(n_components=6),
    ).sessions[4]
    idx, phase = pred.observed_phase(res.demonstration)
    # The model phase of the true task phase, read off the training demonstration it repeats.
    expected = np.interp(slow.phase[idx], ref.phase, pred.training_phase_[0])
    inside = (slow.phase[idx] < 0.9) & (idx >= 5)
    err = np.abs(phase - expected)[inside]
    time_err = np.abs(res.demonstration.t[idx] - expected)[inside]
    assert err.mean() < 0.03
    assert err.mean() < 0.5 * time_err.mean()


@pytest.mark.slow
def test_online_beats_offline_on_sessions_of_different_paces(paced):
    _, run, train = paced
    r = run.sessions[3]
    d = r.demonstration
    o = OnlinePredictor().fit(run.model, train).predict(d, 10)
    online = np.linalg.norm(o.pose.xy - d.tool_xy, axis=1)[~o.fallback].mean()
    offline = np.linalg.norm(r.prediction.xy - d.tool_xy, axis=1)[~o.fallback].mean()
    assert online < 0.8 * offline


@pytest.mark.slow
def test_the_last_observations_offset_beats_a_long_mean_offset(paced):
    _, run, train = paced
    d = run.sessions[3].demonstration
    errors = []
    for w in (1, 40):
        o = OnlinePredictor(offset_window=w).fit(run.model, train).predict(d, 10)
        errors.append(np.linalg.norm(o.pose.xy - d.tool_xy, axis=1)[~o.fallback].mean())
    assert errors[0] < 0.9 * errors[1]


@pytest.mark.slow
def test_pipeline_reports_online_errors_per_horizon(paced):
    scenes, _, _ = paced
    run = run_pipeline(
        [session_input(s, held_out=i == 3) for i, s in enumerate(scenes)],
        ToolTissueModel(n_components=6),
        Settings(horizons=(10, 5)),
    )
    online = run.metrics["online"]
    assert list(online["horizons"]) == ["5", "10"]
    h = online["horizons"]["10"]
    # The tool is seen from frame 0: frames 0..K + min_observations - 2 have too few poses.
    fallback = 10 + OnlinePredictor().min_observations - 1
    assert h["test"]["frames"] == 80 and h["test"]["frames_fallback"] == fallback == 11
    ratio = run.metrics["test"]["position_px"] / h["test"]["position_px"]
    assert h["offline_over_online"]["test"] == pytest.approx(ratio)
    assert online["settings"]["method"] == "dtw"
    with pytest.raises(ValueError, match="horizons"):
        run_pipeline(
            [session_input(s) for s in scenes[:2]],
            ToolTissueModel(n_components=3),
            Settings(test_frames=10, horizons=(0,)),
        )


@pytest.mark.slow
def test_bad_parameters_are_refused(paced):
    _, run, _ = paced
    with pytest.raises(ValueError, match="method"):
        OnlinePredictor("psychic").fit(run.model)
    with pytest.raises(ValueError, match="offset_window"):
        OnlinePredictor(offset_window=0).fit(run.model)
    with pytest.raises(NotFittedError, match="not fitted"):
        OnlinePredictor().predict(run.sessions[0].demonstration, 5)
    with pytest.raises(ValueError, match="horizon"):
        OnlinePredictor().fit(run.model).predict(run.sessions[0].demonstration, 0)


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("online")
    scenes = make_demonstrations(3, n_frames=30, seed=4)
    dirs = [write_session(s, root / s.name, layout="plain", image_format="jpg") for s in scenes]
    out = root / "out"
    args = ["run", str(dirs[0]), str(dirs[1]), "--test", str(dirs[2]), "--use-tracks"]
    args += ["--components", "4", "--horizon", "5", "--horizon", "10", "--out", str(out)]
    res = CliRunner().invoke(main, args, catch_exceptions=False)
    return res, out


@pytest.mark.slow
def test_cli_writes_predictions_online_csv(cli_run):
    res, out = cli_run
    assert res.exit_code == 0, res.output
    with (out / "predictions_online.csv").open() as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == ONLINE_PREDICTION_COLUMNS
    assert rows[0] == "session,frame,t,split,horizon,x,y,theta_deg,x_std,y_std".split(",")
    body = rows[1:]
    assert len(body) == 3 * 30 * 2
    assert sorted({r[4] for r in body}) == ["10", "5"]
    assert {r[3] for r in body if r[0] == "synthetic_02"} == {"test"}
    assert all(np.isfinite(float(v)) for r in body for v in r[5:])


@pytest.mark.slow
def test_cli_metrics_and_summary_have_the_online_errors(cli_run):
    res, out = cli_run
    metrics = json.loads((out / "metrics.json").read_text())
    for k in ("5", "10"):
        h = metrics["online"]["horizons"][k]
        for split in ("train", "test"):
            assert set(h[split]) >= {"position_px", "angle_deg", "frames_fallback"}
        assert set(h["offline_over_online"]) == {"train", "test"}
    lines = [
        ln for ln in res.output.splitlines() if ln.strip().startswith("online ") and "ahead" in ln
    ]
    assert len(lines) == 2 and "offline/online test" in lines[0]


@pytest.mark.slow
def test_cli_refuses_a_horizon_below_one(cli_run, tmp_path):
    _, out = cli_run
    res = CliRunner().invoke(main, ["run", str(out), "--horizon", "0", "--test-frames", "5"])
    assert res.exit_code == 2


@pytest.mark.slow
def test_recording_has_the_online_prediction(cli_run):
    _, out = cli_run
    rrd = Path(out / "recording.rrd")
    entities = inspect_recording(rrd)["entities"]
    s = "synthetic_02"
    for k in (5, 10):
        tool = paths.tool_online(s, k)
        assert entities["/" + tool]["rows"] == 30
        assert entities["/" + tool + "/covariance"]["rows"] == 30
        for q in paths.QUANTITIES:
            assert "/" + paths.plot(s, q, paths.online_series(k)) in entities
        assert "/" + paths.phase_plot(s, paths.online_series(k)) in entities
    cols = read_columns(rrd, paths.tool_online(s, 10))
    csv_rows = [
        r for r in csv.reader((out / "predictions_online.csv").open()) if r[0] == s and r[4] == "10"
    ]
    xy = np.array([p[0] for p in cols["Points2D:positions"]])
    expected = np.array([[float(r[5]), float(r[6])] for r in csv_rows])
    np.testing.assert_allclose(xy, expected, atol=2e-3)


@pytest.mark.slow
def test_benchmark_online_rows_on_a_small_case():
    from benchmark_modules import load_benchmark

    bench = load_benchmark("bench_accuracy")  # its sibling accuracy_tables by name
    scenes = make_regional_demonstrations(3, n_frames=50, seed=5)
    tracks = {s.name: s.tracks for s in scenes}
    rows = bench.online_rows(scenes, tracks, 4, horizons=(5,), select=False)
    assert [r["session"] for r in rows] == [s.name for s in scenes]
    for r in rows:
        assert set(r) == {"session", "offline", "online_5", "nearest_5", "naive_5"}
        assert all(np.isfinite(r[k]) for k in ("offline", "online_5", "nearest_5", "naive_5"))


@pytest.mark.slow
def test_online_predictions_read_nothing_of_the_session_after_the_frame_predicted(paced):
    # Through the pipeline, with the frames aligned to the training sessions' shared layout:
    # the held-out session's landmarks (tissue and tool) changed after frame f leave every
    # online prediction up to frame f as it was (the frame at g reads frame g's regions only,
    # the poses read frames <= g - K).
    scenes = paced[0]
    inputs = [session_input(s, held_out=i == 3) for i, s in enumerate(scenes)]
    base = run_pipeline(inputs, ToolTissueModel(n_components=6), Settings(horizons=(10,)))
    assert base.sessions[3].tissue_frames.layout.n_sessions == 3
    f = 45
    tracks = inputs[3].tracks
    xy = tracks.xy.copy()
    xy[f + 1 :] += np.random.default_rng(1).normal(0.0, 6.0, xy[f + 1 :].shape)
    moved = replace(inputs[3], tracks=replace(tracks, xy=xy))
    again = run_pipeline(
        [*inputs[:3], moved], ToolTissueModel(n_components=6), Settings(horizons=(10,))
    )
    a, b = base.sessions[3].online[10][0], again.sessions[3].online[10][0]
    np.testing.assert_array_equal(a.pose.xy[: f + 1], b.pose.xy[: f + 1])
    np.testing.assert_array_equal(a.pose.angle[: f + 1], b.pose.angle[: f + 1])
    assert np.abs(a.pose.xy[f + 11 :] - b.pose.xy[f + 11 :]).max() > 0.5
