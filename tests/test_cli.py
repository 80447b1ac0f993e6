"""End-to-end tests of the command line on synthetic sessions written to disk."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from tt_viz.cli import main
from tt_viz.evaluate import angle_errors_deg, position_errors
from tt_viz.io import read_tracks
from tt_viz.io.outputs import PREDICTION_COLUMNS
from tt_viz.synthetic import make_demonstrations, write_session

N_FRAMES = 40


@pytest.fixture(scope="module")
def scenes():
    return make_demonstrations(4, n_frames=N_FRAMES, seed=3)


@pytest.fixture(scope="module")
def session_dirs(scenes, tmp_path_factory):
    root = tmp_path_factory.mktemp("sessions")
    layouts = ["endonerf", "plain", "endonerf", "plain"]
    return [
        write_session(s, root / s.name, layout=layout, image_format="jpg")
        for s, layout in zip(scenes, layouts, strict=True)
    ]


def _run(args):
    result = CliRunner().invoke(main, args, catch_exceptions=False)
    return result


def _read_csv(path: Path):
    with path.open() as fh:
        reader = csv.reader(fh)
        header = next(reader)
        return header, list(reader)


def test_run_cross_session_writes_design_outputs(scenes, session_dirs, tmp_path):
    out = tmp_path / "out"
    train, test = session_dirs[:3], session_dirs[3]
    res = _run(
        [
            "run",
            *map(str, train),
            "--test",
            str(test),
            "--use-tracks",
            "--out",
            str(out),
            "--components",
            "5",
            "--quiet",
        ]
    )
    assert res.exit_code == 0, res.output
    header, rows = _read_csv(out / "predictions.csv")
    assert tuple(header) == PREDICTION_COLUMNS
    assert len(rows) == 4 * N_FRAMES
    by_session: dict[str, list[list[str]]] = {}
    for row in rows:
        by_session.setdefault(row[0], []).append(row)
    assert sorted(by_session) == sorted(s.name for s in scenes)
    metrics = json.loads((out / "metrics.json").read_text())
    for s in scenes:
        r = by_session[s.name]
        frames = np.array([int(x[1]) for x in r])
        np.testing.assert_array_equal(frames, np.arange(N_FRAMES))
        np.testing.assert_allclose([float(x[2]) for x in r], frames / (N_FRAMES - 1), atol=1e-6)
        split = {x[3] for x in r}
        assert split == ({"test"} if s.name == scenes[3].name else {"train"})
        xy = np.array([[float(x[4]), float(x[5])] for x in r])
        theta = np.radians([float(x[6]) for x in r])
        std = np.array([[float(x[7]), float(x[8])] for x in r])
        assert (std > 0).all()
        # Errors in metrics.json are those of predictions.csv against the (exact) tool landmarks.
        pos = position_errors(xy, s.tool_xy).mean()
        ang = angle_errors_deg(theta, s.tool_angle).mean()
        m = metrics["sessions"][s.name]
        key = "test" if s.name == scenes[3].name else "train"
        assert m[f"{key}_position_px"] == pytest.approx(pos, abs=1e-3)
        assert m[f"{key}_angle_deg"] == pytest.approx(ang, abs=1e-3)
        # The files' tracks are what the session was modelled from: here its tracks.npz.
        tr = read_tracks(out / "tracks" / f"{s.name}.npz")
        np.testing.assert_allclose(tr.xy, s.tracks.xy)
        np.testing.assert_array_equal(tr.ids, s.tracks.ids)
    assert metrics["test"]["frames"] == N_FRAMES and metrics["train"]["frames"] == 3 * N_FRAMES
    assert metrics["model"]["n_components"] == 5
    assert metrics["model"]["frames"] == ["tissue", "image"]
    assert (out / "recording.rrd").stat().st_size > 0
    assert not [p for p in out.iterdir() if p.name.startswith(".")]


def test_run_paper_protocol_single_session(session_dirs, tmp_path):
    out = tmp_path / "out"
    res = _run(
        [
            "run",
            str(session_dirs[0]),
            "--test-frames",
            "8",
            "--use-tracks",
            "--out",
            str(out),
            "--components",
            "4",
        ]
    )
    assert res.exit_code == 0, res.output
    _, rows = _read_csv(out / "predictions.csv")
    splits = [r[3] for r in rows]
    assert splits == ["train"] * (N_FRAMES - 8) + ["test"] * 8
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["test"]["frames"] == 8 and metrics["settings"]["test_frames"] == 8
    assert "test/train position error" in res.output


def test_run_needs_a_test_split(session_dirs, tmp_path):
    res = _run(["run", str(session_dirs[0]), "--use-tracks", "--out", str(tmp_path)])
    assert res.exit_code == 2
    assert "--test SESSION or --test-frames N" in res.output


def test_demo_runs_end_to_end(tmp_path):
    out = tmp_path / "demo"
    save = tmp_path / "rec" / "demo.rrd"
    res = _run(
        [
            "demo",
            "--sessions",
            "3",
            "--frames",
            "30",
            "--components",
            "4",
            "--out",
            str(out),
            "--save",
            str(save),
        ]
    )
    assert res.exit_code == 0, res.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["test"]["frames"] == 30 and metrics["train"]["frames"] == 60
    assert save.stat().st_size > 0 and (out / "recording.rrd").stat().st_size > 0
    assert "tt-viz replay" in res.output

