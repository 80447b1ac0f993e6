"""``tt-viz run`` end to end on synthetic sessions written with depth: contact.csv and
metrics.json against the scene's exact 3D truth, the same sessions without depth unchanged, bad
options as one-line errors."""

from __future__ import annotations

import csv
import json
import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from tt_viz.cli import main
from tt_viz.synthetic import SceneConfig, make_demonstrations, scene_depth, write_session

pytestmark = pytest.mark.slow  # the whole pipeline through the command line

CFG = SceneConfig(width=320, height=256, n_frames=40)
ARGS = ["--use-tracks", "--no-select", "--components", "3", "-q"]


def _run(args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("depth_cli")
    scenes = make_demonstrations(2, n_frames=CFG.n_frames, seed=7, config=CFG)
    truth = {s.name: scene_depth(s) for s in scenes}
    with_depth, without = [], []
    for s, layout in zip(scenes, ("endonerf", "plain"), strict=True):
        folder = write_session(s, root / "depth" / s.name, layout=layout, depth=truth[s.name])
        with_depth.append(folder)
        plain = root / "plain" / s.name
        shutil.copytree(folder, plain)
        shutil.rmtree(plain / "depth")
        (plain / "poses_bounds.npy").unlink()
        without.append(plain)
    out_d, out_n = root / "out_depth", root / "out_plain"
    scale = ["--depth-scale", "0.01"]
    res_d = _run(["run", with_depth[0], "--test", with_depth[1], *scale, *ARGS, "--out", out_d])
    assert res_d.exit_code == 0, res_d.output
    res_n = _run(["run", without[0], "--test", without[1], *ARGS, "--out", out_n])
    assert res_n.exit_code == 0, res_n.output
    return truth, (out_d, res_d.output), (out_n, res_n.output)


def _contact_rows(out):
    with (out / "contact.csv").open() as f:
        return list(csv.DictReader(f))


def _floats(rows, *keys):
    return np.array([[float(r[k]) if r[k] else np.nan for k in keys] for r in rows])


def test_contact_csv_against_the_exact_3d_truth(runs):
    truth, (out, _), _ = runs
    rows = _contact_rows(out)
    assert list(rows[0]) == [
        "session", "frame", "t", "split", "distance", "contact", "tip_x", "tip_y", "tip_z",
        "predicted_x", "predicted_y", "predicted_z", "predicted_error",
    ]  # fmt: skip
    assert len(rows) == 2 * CFG.n_frames
    for name, d in truth.items():
        mine = [r for r in rows if r["session"] == name]
        assert [int(r["frame"]) for r in mine] == list(range(CFG.n_frames))
        dist = _floats(mine, "distance")[:, 0]
        assert np.isfinite(dist).all()
        assert np.abs(dist - d.tip_height).max() < 0.5
        tip = _floats(mine, "tip_x", "tip_y", "tip_z")
        assert np.linalg.norm(tip - d.tip_3d(), axis=-1).max() < 0.5
        contact = np.array([int(r["contact"]) for r in mine], bool)
        clear = np.abs(d.tip_height - 1.0) > 0.5
        np.testing.assert_array_equal(contact[clear], (d.tip_height < 1.0)[clear])
        # The predicted contact points lie on the true surface.
        pred = _floats(mine, "predicted_x", "predicted_y", "predicted_z")
        ok = np.isfinite(pred).all(axis=-1)
        assert ok.mean() > 0.9
        off = np.einsum("ti,ti->t", pred[ok], d.normal[ok]) - d.offset[ok]
        assert np.abs(off).max() < 0.05


def test_contact_metrics_and_summary_lines(runs):
    truth, (out, output), _ = runs
    metrics = json.loads((out / "metrics.json").read_text())
    rows = _contact_rows(out)
    for name, d in truth.items():
        c = metrics["sessions"][name]["contact"]
        assert c["unit"] == "mm" and c["threshold"] == 1.0
        assert c["frames_measured"] == CFG.n_frames
        assert abs(c["distance"]["min"] - d.tip_height.min()) < 0.5
        assert abs(c["distance"]["max"] - d.tip_height.max()) < 0.5
        near = int((np.abs(d.tip_height - 1.0) <= 0.5).sum())
        assert abs(c["contact_frames"] - int((d.tip_height < 1.0).sum())) <= near
        ranges = c["contact_ranges"]
        assert sum(b - a + 1 for a, b in ranges) == c["contact_frames"] > 0
        assert c["landmarks_lifted"] > 0.99
        mine = [r for r in rows if r["session"] == name]
        err = _floats(mine, "predicted_error")[:, 0]
        split = np.array([r["split"] for r in mine])
        for part in ("train", "test"):
            e = err[(split == part) & np.isfinite(err)]
            got = c["predicted_contact_error"][part]
            assert got["frames"] == e.size
            if e.size:
                assert got["mean"] == pytest.approx(e.mean(), abs=1e-3)
        assert sum(line.startswith(f"  {name} in 3D: tip ") for line in output.splitlines()) == 1
    assert metrics["sessions"][list(truth)[1]]["contact"]["predicted_contact_error"]["test"][
        "frames"
    ] == pytest.approx(CFG.n_frames, abs=4)
    assert f"contact      {out / 'contact.csv'}" in output


def test_the_same_sessions_without_depth_give_the_same_outputs_without_contact(runs):
    _, (out_d, _), (out_n, output) = runs
    assert (
        not (out_n / "contact.csv").exists() and "in 3D" not in output and "contact" not in output
    )
    assert (out_n / "predictions.csv").read_bytes() == (out_d / "predictions.csv").read_bytes()
    for name in ("synthetic_00", "synthetic_01"):
        npz = f"tracks/{name}.npz"
        assert (out_n / npz).read_bytes() == (out_d / npz).read_bytes()
    with_depth = json.loads((out_d / "metrics.json").read_text())
    plain = json.loads((out_n / "metrics.json").read_text())
    assert "contact" not in json.dumps(plain)
    for s in with_depth["sessions"].values():
        del s["contact"]
    assert with_depth == plain
    # compare reads both recordings' metrics: every gated error identical.
    res = _run(["compare", out_n / "recording.rrd", out_d / "recording.rrd", "--fail-if-worse", 0])
    assert res.exit_code == 0, res.output


@pytest.mark.parametrize(
    ("option", "value"),
    [
        ("--depth-scale", "0"),
        ("--depth-scale", "-1"),
        ("--depth-scale", "abc"),
        ("--depth-scale", "nan"),
        ("--depth-scale", "inf"),
        ("--contact-threshold", "0"),
        ("--contact-threshold", "x"),
    ],
)
def test_bad_depth_options_are_one_line_errors(runs, tmp_path, option, value):
    out = tmp_path / "out"
    res = CliRunner().invoke(
        main, ["run", str(tmp_path), "--test-frames", "4", option, value, "--out", str(out)]
    )
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.strip().splitlines() if ln.strip()]
    assert lines == [f"Error: {option} must be a number > 0, got {value!r}"]
    assert not out.exists()


def test_demo_depth_choice(tmp_path):
    base = ["demo", "--sessions", "2", "--n-frames", "12", "--gt-tracks", "--components", "2"]
    res = _run([*base, "--depth", "all", "--contact-threshold", "2.5", "--out", tmp_path / "a"])
    assert res.exit_code == 0, res.output
    metrics = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert [s["contact"]["threshold"] for s in metrics["sessions"].values()] == [2.5, 2.5]
    assert len(_contact_rows(tmp_path / "a")) == 24
    res = _run([*base, "--out", tmp_path / "h"])  # the default: the held-out session only
    metrics = json.loads((tmp_path / "h" / "metrics.json").read_text())
    assert ["contact" in s for s in metrics["sessions"].values()] == [False, True]
    res = _run([*base, "--depth", "none", "--out", tmp_path / "n"])
    assert res.exit_code == 0 and not (tmp_path / "n" / "contact.csv").exists()
    assert "contact" not in (tmp_path / "n" / "metrics.json").read_text()
