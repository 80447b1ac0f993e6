"""End-to-end tests of the command line on synthetic sessions written to disk."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from tt_viz.cli import main
from tt_viz.io import read_tracks
from tt_viz.io.outputs import PREDICTION_COLUMNS
from tt_viz.learn.evaluate import angle_errors_deg, position_errors
from tt_viz.synthetic import SceneConfig, make_demonstrations, make_session, write_session

N_FRAMES = 40


pytestmark = pytest.mark.slow  # the whole pipeline through the command line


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
        tissue = s.annotation.indices("tissue")
        assert m["tracking"]["tissue_visible"] == pytest.approx(s.tracks.visible[:, tissue].mean())
        assert set(m["tracking"]["region_frames_carried"]) == {f"region_{i}" for i in range(4)}
        # The files' tracks are what the session was modelled from: here its tracks.npz.
        tr = read_tracks(out / "tracks" / f"{s.name}.npz")
        np.testing.assert_allclose(tr.xy, s.tracks.xy)
        np.testing.assert_array_equal(tr.ids, s.tracks.ids)
    assert metrics["test"]["frames"] == N_FRAMES and metrics["train"]["frames"] == 3 * N_FRAMES
    assert metrics["model"]["n_components"] == 5
    # The task frames are chosen by model selection (--components fixes K): the table is in
    # the metrics, the chosen row is what the model used.
    sel = metrics["model_selection"]
    assert sel["scheme"] == "leave-one-session-out" and sel["overridden"] == ["n_components"]
    assert metrics["model"]["frames"] == sel["chosen"]["frames"]
    assert {c["n_components"] for c in sel["candidates"]} == {5}
    assert sum(c["chosen"] for c in sel["candidates"] if c["stage"] == 2) == 1
    assert (out / "recording.rrd").stat().st_size > 0
    assert not [p for p in out.iterdir() if p.name.startswith(".")]


@pytest.mark.slow
def test_run_average_is_the_mixture_of_each_member_run_alone(session_dirs, tmp_path):
    train, test = [str(p) for p in session_dirs[:3]], str(session_dirs[3])
    common = ["run", *train, "--test", test, "--use-tracks", "--components", "5", "-q"]
    res = _run([*common, "--out", str(tmp_path / "avg")])  # averaged by default
    assert res.exit_code == 0, res.output
    metrics = json.loads((tmp_path / "avg" / "metrics.json").read_text())
    sel, model = metrics["model_selection"], metrics["model"]
    assert sel["average"] == 0.3 and sel["averaged_with"], sel["averaged_with"]
    assert model["average_frames"] == [[s["frames"], s["scale"]] for s in sel["averaged_with"]]
    assert "averaged with (stage-1 score within 0.3)" in res.stdout
    # The settings --no-select fixes besides the frames are the ones selection chose here.
    assert (model["reg_covar"], model["extrapolation"]) == (1e-3, "velocity"), model
    # Each member run alone, its settings fixed: the averaged run's predictions are their mean.
    members = [(model["frames"], model["scale"]), *model["average_frames"]]
    xy, direction = [], []
    for i, (frames, scale) in enumerate(members):
        fixed = ["--no-select", "--task-frames", ",".join(frames)]
        fixed += ["--scale" if scale else "--no-scale"]
        one = _run([*common, *fixed, "--out", str(tmp_path / f"m{i}")])
        assert one.exit_code == 0, one.output
        _, rows = _read_csv(tmp_path / f"m{i}" / "predictions.csv")
        xy.append([[float(r[4]), float(r[5])] for r in rows])
        direction.append(np.exp(1j * np.radians([float(r[6]) for r in rows])))
    _, rows = _read_csv(tmp_path / "avg" / "predictions.csv")
    got = [[float(r[4]), float(r[5])] for r in rows]
    np.testing.assert_allclose(got, np.mean(xy, 0), atol=2e-3)
    angle = np.degrees(np.angle(np.mean(direction, 0)))
    np.testing.assert_allclose([float(r[6]) for r in rows], angle, atol=2e-3)
    # --no-average: the chosen model alone, as the first member's run.
    alone = _run([*common, "--no-average", "--out", str(tmp_path / "alone")])
    assert alone.exit_code == 0, alone.output
    m = json.loads((tmp_path / "alone" / "metrics.json").read_text())
    assert m["model"]["average_frames"] == [] and m["model_selection"]["average"] is None
    _, rows = _read_csv(tmp_path / "alone" / "predictions.csv")
    np.testing.assert_allclose([[float(r[4]), float(r[5])] for r in rows], xy[0], atol=2e-3)
    for extra, message in (
        (["--no-select", "--average", "0.3"], "--average needs model selection"),
        (["--average", "0.3", "--no-average"], "--average W and --no-average: give one"),
    ):
        bad = _run([*common, *extra, "--out", str(tmp_path / "bad")])
        assert bad.exit_code == 2 and message in bad.output, bad.output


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
            "--task-frames",
            "tissue,image",
            "--scale",
        ]
    )
    assert res.exit_code == 0, res.output
    _, rows = _read_csv(out / "predictions.csv")
    splits = [r[3] for r in rows]
    assert splits == ["train"] * (N_FRAMES - 8) + ["test"] * 8
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["test"]["frames"] == 8 and metrics["settings"]["test_frames"] == 8
    assert metrics["model"]["frames"] == ["tissue", "image"] and metrics["model"]["scale"]
    assert "test/train position error" in res.output
    bad = _run(["run", str(session_dirs[0]), "--test-frames", "8", "--task-frames", "tissue,organ"])
    assert bad.exit_code == 2 and "--task-frames" in bad.output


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
            "--n-frames",
            "30",
            "--components",
            "4",
            "--out",
            str(out),
            "--save",
            str(save),
            "--seed",
            "7",
        ]
    )
    assert res.exit_code == 0, res.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["test"]["frames"] == 30 and metrics["train"]["frames"] == 60
    # what the run was made from, for compare to tell runs of other inputs apart
    assert metrics["settings"]["seed"] == 7
    assert metrics["settings"]["sessions"] == [f"synthetic_{i:02d}" for i in range(3)]
    assert save.stat().st_size > 0 and (out / "recording.rrd").stat().st_size > 0
    assert "tt-viz replay" in res.output


def test_demo_writes_its_sessions_as_folders_on_request(tmp_path):
    """--write-sessions DIR: the demo's sessions as session folders (the held-out one with its
    depth), and on stdout the command that runs them."""
    from tt_viz.io.session import load_session

    folder = tmp_path / "sessions"
    args = ["demo", "--sessions", "2", "--n-frames", "12", "--components", "2", "--gt-tracks"]
    res = CliRunner().invoke(
        main, [*args, "--out", str(tmp_path / "demo"), "--write-sessions", str(folder), "-q"]
    )
    assert res.exit_code == 0, res.output
    names = ["synthetic_00", "synthetic_01"]
    assert sorted(p.name for p in folder.iterdir()) == names
    for name in names:
        s = load_session(folder / name, depth_scale=0.01)
        assert s.n_frames == 12 and (folder / name / "tracks.npz").is_file()
        assert s.has_depth == (name == names[-1])  # the held-out session has the demo's depth
    a, b = (folder / n for n in names)
    assert res.output.splitlines()[-2:] == [
        f"session folders: {a}, {b}",
        f"run them with: tt-viz run {a} --test {b} --depth-scale 0.01",
    ]


# --- bad input: one clear line naming the file and the problem, exit code 2 -------------------


@pytest.fixture
def one_session(tmp_path):
    """A fresh copy of a small session that a test may break."""
    s = make_session(11, name="broken", config=SceneConfig(n_frames=12))
    return write_session(s, tmp_path / "broken", layout="plain", image_format="png")


def _edit_landmarks(folder: Path, edit) -> Path:
    path = folder / "landmarks.json"
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))
    return path


def _expect_input_error(args, *needles):
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, res.output
    for needle in needles:
        assert needle in lines[0], lines[0]
    assert "Traceback" not in res.output


def _run_args(folder, tmp_path, *extra):
    return [
        "run",
        str(folder),
        "--test-frames",
        "3",
        "--use-tracks",
        "--out",
        str(tmp_path / "out"),
        "-q",
        *extra,
    ]


def test_bad_missing_images_folder(one_session, tmp_path):
    import shutil

    shutil.rmtree(one_session / "images")
    _expect_input_error(
        _run_args(one_session, tmp_path), str(one_session / "images"), "folder not found"
    )
    assert not (tmp_path / "out" / "predictions.csv").exists()


def test_bad_empty_images_folder(one_session, tmp_path):
    for p in (one_session / "images").iterdir():
        p.unlink()
    _expect_input_error(_run_args(one_session, tmp_path), "images", "no frames")


def test_bad_frames_of_different_sizes(one_session, tmp_path):
    import cv2

    cv2.imwrite(str(one_session / "images" / "000005.png"), np.zeros((20, 30, 3), np.uint8))
    _expect_input_error(_run_args(one_session, tmp_path), "000005.png", "frame is 30x20")


def test_bad_unreadable_frame(one_session, tmp_path):
    (one_session / "images" / "000004.png").write_bytes(b"\x89PNG broken")
    _expect_input_error(_run_args(one_session, tmp_path), "000004.png", "unreadable image")


def test_bad_no_tool_tip(one_session, tmp_path):
    path = _edit_landmarks(
        one_session,
        lambda d: d.update(landmarks=[lm for lm in d["landmarks"] if lm["role"] != "tool_tip"]),
    )
    _expect_input_error(_run_args(one_session, tmp_path), str(path), "exactly one 'tool_tip'")


def test_bad_landmark_outside_image(one_session, tmp_path):
    def edit(d):
        d["landmarks"][0]["xy"] = [900.0, 10.0]

    path = _edit_landmarks(one_session, edit)
    _expect_input_error(_run_args(one_session, tmp_path), str(path), "outside the 640x512 image")


def test_bad_cluster_with_one_point(one_session, tmp_path):
    def edit(d):
        d["landmarks"][0]["cluster"] = "lonely"

    path = _edit_landmarks(one_session, edit)
    _expect_input_error(_run_args(one_session, tmp_path), str(path), "'lonely' has 1 landmark")


def _rewrite_tracks(folder: Path, **changes):
    path = folder / "tracks.npz"
    with np.load(path) as data:
        arrays = {k: data[k] for k in data}
    arrays.update(changes)
    np.savez(path, **arrays)
    return path


def test_bad_nan_tracks(one_session, tmp_path):
    with np.load(one_session / "tracks.npz") as d:
        xy = d["xy"].copy()
    xy[3, 2] = np.nan
    path = _rewrite_tracks(one_session, xy=xy)
    _expect_input_error(_run_args(one_session, tmp_path), str(path), "non-finite", "first: frame 3")


def test_bad_wrong_shaped_tracks(one_session, tmp_path):
    with np.load(one_session / "tracks.npz") as d:
        xy = d["xy"][..., 0]
    path = _rewrite_tracks(one_session, xy=xy)
    _expect_input_error(_run_args(one_session, tmp_path), str(path), "shape (T, N, 2)")


def test_bad_track_ids_do_not_match(one_session, tmp_path):
    with np.load(one_session / "tracks.npz") as d:
        ids = d["ids"].copy()
    ids[0] = "someone_else"
    path = _rewrite_tracks(one_session, ids=ids)
    _expect_input_error(_run_args(one_session, tmp_path), str(path), "no track for landmark id")


def test_bad_tracks_with_other_frame_count(one_session, tmp_path):
    with np.load(one_session / "tracks.npz") as d:
        xy, vis = d["xy"][:-2], d["visible"][:-2]
    path = _rewrite_tracks(one_session, xy=xy, visible=vis)
    _expect_input_error(_run_args(one_session, tmp_path), str(path), "tracks have 10 frames")


def test_bad_fewer_frames_than_test_frames(one_session, tmp_path):
    args = [
        "run",
        str(one_session),
        "--test-frames",
        "12",
        "--use-tracks",
        "--out",
        str(tmp_path / "out"),
    ]
    _expect_input_error(args, str(one_session), "--test-frames 12", "12")


def test_bad_missing_session_folder(tmp_path):
    _expect_input_error(_run_args(tmp_path / "nowhere", tmp_path), "session folder not found")
    # the missing folder is what is said first, before what the command line lacks
    nope = tmp_path / "bad" / "nope"
    _expect_input_error(["run", str(nope)], f"Error: {nope}: session folder not found")
    _expect_input_error(
        ["run", str(tmp_path), "--test", "nope"],
        "nope: --test names no SESSION given and is no session folder",
    )


def test_test_names_one_of_the_sessions_given(session_dirs, tmp_path, monkeypatch):
    """--test NAME (or its path) of one of the SESSIONs given holds it out, as in tt-viz batch:
    the same run as naming it with --test alone."""
    monkeypatch.chdir(tmp_path)  # where no folder has a session's name
    fast = ["--use-tracks", "--no-select", "--components", "3", "-q"]
    paths = [str(p) for p in session_dirs[:3]]
    name = session_dirs[2].name
    outs = []
    for i, (given, test) in enumerate([(paths[:2], paths[2]), (paths, name), (paths, paths[2])]):
        out = tmp_path / f"out{i}"
        res = CliRunner().invoke(main, ["run", *given, "--test", test, "--out", str(out), *fast])
        assert res.exit_code == 0, res.output
        outs.append(out)
    first = (outs[0] / "predictions.csv").read_bytes()
    assert all((o / "predictions.csv").read_bytes() == first for o in outs[1:])
    held = json.loads((outs[1] / "metrics.json").read_text())["sessions"]
    assert [n for n, v in held.items() if v["held_out"]] == [name]


def test_the_old_frames_option_is_gone():
    # 0.1.0 carries no deprecated aliases: run/batch --frames (now --task-frames) and demo
    # --frames (now --n-frames) are unknown options, refused before anything runs.
    for args in (
        ["run", "session", "--frames", "tissue"],
        ["batch", "session", "--frames", "tissue"],
        ["demo", "--frames", "12"],
    ):
        res = _run(args)
        assert res.exit_code == 2, (args, res.output)
        assert "No such option" in res.output and "'--frames'" in res.output
    assert "--frames " not in _run(["demo", "--help"]).output


def test_nan_track_names_the_landmark_without_a_numpy_repr(one_session, tmp_path):
    with np.load(one_session / "tracks.npz") as d:
        xy, ids = d["xy"].copy(), d["ids"]
    xy[3, 2] = np.nan
    _rewrite_tracks(one_session, xy=xy)
    res = CliRunner().invoke(main, _run_args(one_session, tmp_path))
    assert res.exit_code == 2
    assert f"landmark '{ids[2]}')" in res.stderr and "np.str_" not in res.stderr


def test_tracks_file_of_python_objects_is_not_a_tracks_file(one_session, tmp_path):
    path = _rewrite_tracks(one_session, xy=np.array([[{"x": 1.0}]], dtype=object))
    _expect_input_error(
        _run_args(one_session, tmp_path), f"{path}: not a tracks file", "Python objects"
    )
    res = CliRunner().invoke(main, _run_args(one_session, tmp_path))
    assert "allow_pickle" not in res.output and not (tmp_path / "out").exists()


# --- errors the model and its selection raise: exit 2, one line, in the command line's terms ----


def test_fewer_training_frames_than_components(one_session, tmp_path):
    # 12 frames, 5 held out: 7 training frames for the 8 components of --no-select's default.
    args = _run_args(one_session, tmp_path, "--no-select")
    args[args.index("--test-frames") + 1] = "5"
    _expect_input_error(
        args, "7 training frames with the tool seen are fewer than --components 8", "smaller"
    )
    assert not (tmp_path / "out").exists()
    _expect_input_error([*args, "--components", "9"], "fewer than --components 9")


def test_training_frames_at_one_time_name_the_session(one_session, tmp_path):
    args = _run_args(one_session, tmp_path, "--no-select", "--components", "1")
    args[args.index("--test-frames") + 1] = "11"  # one training frame left
    _expect_input_error(args, "session broken:", "all lie at one time")
    assert not (tmp_path / "out").exists()


# --- sessions with one folder name ----------------------------------------------------------


def test_same_named_session_folders_are_named_by_their_paths(scenes, tmp_path):
    a, b, c = (
        write_session(s, tmp_path / day / "s1", layout="plain", image_format="jpg")
        for s, day in zip(scenes[:3], ("day1", "day2", "day3"), strict=True)
    )
    out = tmp_path / "out"
    args = ["run", str(a), str(b), "--test", str(c), "--use-tracks", "--no-select"]
    res = _run([*args, "--components", "3", "--out", str(out), "-q"])
    assert res.exit_code == 0, res.output
    _, rows = _read_csv(out / "predictions.csv")
    assert sorted({r[0] for r in rows}) == ["day1/s1", "day2/s1", "day3/s1"]
    for day, scene in zip(("day1", "day2", "day3"), scenes[:3], strict=True):
        tr = read_tracks(out / "tracks" / day / "s1.npz")
        np.testing.assert_allclose(tr.xy, scene.tracks.xy)
    metrics = json.loads((out / "metrics.json").read_text())
    assert sorted(metrics["sessions"]) == ["day1/s1", "day2/s1", "day3/s1"]
    _expect_input_error(
        ["run", str(a), str(a.parent / ".." / "day1" / "s1"), "--test-frames", "3"],
        "session folder given twice",
    )


# --- a failed run leaves its output folder as it was -----------------------------------------


def _tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def _truncate_frame(session: Path, name: str = "000005.png") -> Path:
    path = session / "images" / name
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return path


def _run_module(args: list[str], cwd: Path):
    """``python -m tt_viz ARGS`` as a user runs it: stdout and stderr as the terminal gets them
    (the image and video decoders' own C-level messages included)."""
    import os
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(root)}
    return subprocess.run(
        [sys.executable, "-m", "tt_viz", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.mark.parametrize("name", ["000005.png", "000005.jpg"])
def test_truncated_frame_one_line_and_nothing_left(tmp_path, name):
    s = make_session(11, name="cut", config=SceneConfig(n_frames=12))
    fmt = name.rsplit(".", 1)[1]
    session = write_session(s, tmp_path / "cut", layout="plain", image_format=fmt)
    path = _truncate_frame(session, name)
    args = ["run", "cut", "--test-frames", "3", "--no-select", "--components", "2"]
    # A new output folder: not there afterwards.
    proc = _run_module([*args, "--out", "new", "-q"], cwd=tmp_path)
    assert proc.returncode == 2
    assert proc.stderr.splitlines() == [
        f"Error: {path.relative_to(tmp_path)}: truncated image (the file ends before the image "
        "does)"
    ]
    assert proc.stdout == ""
    assert not (tmp_path / "new").exists()
    # A folder with an earlier run's outputs (and a file of the user's): left exactly as it was.
    earlier = tmp_path / "earlier"
    (earlier / "tracks").mkdir(parents=True)
    (earlier / "predictions.csv").write_text("session,frame\nold,0\n")
    (earlier / "tracks" / "old.npz").write_bytes(b"old tracks")
    (earlier / "notes.txt").write_text("mine")
    before = _tree(earlier)
    proc = _run_module([*args, "--out", "earlier", "-q"], cwd=tmp_path)
    assert proc.returncode == 2 and len(proc.stderr.splitlines()) == 1, proc.stderr
    assert _tree(earlier) == before
    assert sorted(p.name for p in earlier.iterdir()) == ["notes.txt", "predictions.csv", "tracks"]


# --- the summary on stdout, progress on stderr, one command to paste ------------------------


def test_summary_on_stdout_with_the_command_that_opens_the_recording(session_dirs, tmp_path):
    import shlex

    out = tmp_path / "my runs" / "it's here"
    args = ["run", str(session_dirs[0]), "--test-frames", "8", "--use-tracks", "--no-select"]
    args += ["--components", "4", "--out", str(out)]
    res = CliRunner().invoke(main, [*args, "-q"])
    assert res.exit_code == 0, res.output
    assert res.stderr == ""  # -q: no progress, no status
    lines = res.stdout.splitlines()
    assert lines[0] == "tt-viz: done" and "test/train position error" in res.stdout
    assert f"  recording    {out / 'recording.rrd'}" in lines
    opens = [ln for ln in lines if "open it with" in ln]
    assert len(opens) == 1 and lines[-1] == opens[0]
    command = shlex.split(opens[0].split(":", 1)[1])
    assert command == ["tt-viz", "replay", str(out / "recording.rrd")]
    loud = CliRunner().invoke(main, args)
    assert loud.exit_code == 0 and loud.stdout == res.stdout
    assert "tt-viz: done" not in loud.stderr


def _stage_lines(stderr: str) -> list[str]:
    """Each stage's last state on stderr: a bar's final redraw, a status line."""
    last: dict[str, str] = {}
    for part in stderr.replace("\r", "\n").splitlines():
        if part.strip():
            last[part.split(":")[0].strip()] = part.strip()
    return list(last.values())


def test_one_progress_line_per_stage(session_dirs, tmp_path):
    """Every stage says it started on stderr, and each bar ends full: model selection counts
    its fits, EM its iterations (converging early, it ends at the count it took, not at 0 %
    of max_iter)."""
    args = ["run", *map(str, session_dirs[:2]), "--test", str(session_dirs[2]), "--use-tracks"]
    res = CliRunner().invoke(main, [*args, "--out", str(tmp_path / "out")])
    assert res.exit_code == 0, res.output
    stages = _stage_lines(res.stderr)
    assert [s.split(":")[0].split(" (")[0] for s in stages] == [
        "choosing the model",
        "fitting TP-GMM",
        "predicting 3 sessions",
        "writing the recording and the outputs",
    ], stages
    for bar in stages[:2]:
        done, total = bar.split("| ")[1].split()[0].split("/")
        assert "100%" in bar and done == total and int(done) > 0, bar
    # a session with depth: its 3D stage has a line (the demo's held-out session)
    demo = ["demo", "--sessions", "2", "--n-frames", "12", "--components", "2", "--gt-tracks"]
    res = CliRunner().invoke(main, [*demo, "--out", str(tmp_path / "demo")])
    assert res.exit_code == 0, res.output
    assert "lifting synthetic_01 to 3D (its depth maps and camera)" in _stage_lines(res.stderr)


def test_the_command_to_paste_is_how_tt_viz_was_started(tmp_path, monkeypatch):
    from tt_viz.report import command_to_paste as command_name

    script = tmp_path / "venv" / "bin" / "tt-viz"
    script.parent.mkdir(parents=True)
    script.write_text("#!/bin/sh\n")
    script.chmod(0o755)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("PATH", "/nonexistent")
    assert command_name("venv/bin/tt-viz") == "venv/bin/tt-viz"  # as typed
    assert command_name(str(tmp_path / "my venv" / "tt-viz")) == shlex_quote(
        str(tmp_path / "my venv" / "tt-viz")
    )
    monkeypatch.setenv("PATH", str(script.parent))
    assert command_name(str(script)) == "tt-viz"  # on PATH under that name
    assert command_name("/somewhere/tt_viz/__main__.py").endswith(" -m tt_viz")
    assert command_name("-c") == "tt-viz"


def shlex_quote(s: str) -> str:
    import shlex

    return shlex.quote(s)


def test_python_m_tt_viz_runs_the_command_line(tmp_path):
    proc = _run_module(["--help"], cwd=tmp_path)
    assert proc.returncode == 0 and "Usage: tt-viz" in proc.stdout


def test_unwritable_out_or_save_is_one_line_and_leaves_nothing(session_dirs, tmp_path):
    blocker = tmp_path / "a file"
    blocker.write_text("not a folder")
    args = ["run", str(session_dirs[0]), "--test-frames", "8", "--use-tracks", "--no-select"]
    args += ["--components", "4", "-q"]
    _expect_input_error([*args, "--out", str(blocker / "out")], str(blocker), "cannot write")
    out = tmp_path / "out"
    _expect_input_error(
        [*args, "--out", str(out), "--save", str(blocker / "run.rrd")], "cannot write"
    )
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a file"]


def test_a_run_whose_selection_cannot_score_fits_the_papers_model_and_exits_0(
    one_session, tmp_path
):
    # 12 frames, the last 3 held out: 9 training frames are too few for the selection's time
    # folds. The run warns in one line, fits the paper's model, writes everything, exits 0.
    import subprocess
    import sys

    out = tmp_path / "out"
    args = _run_args(one_session, tmp_path)
    res = subprocess.run(
        [sys.executable, "-m", "tt_viz", *args], capture_output=True, text=True, timeout=300
    )
    assert res.returncode == 0, res.stderr
    warned = [ln for ln in res.stderr.splitlines() if "model selection failed" in ln]
    assert len(warned) == 1 and warned[0].startswith("warning: ")
    assert "paper's model instead: tissue, 2 components" in warned[0]
    assert "Traceback" not in res.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert "needs 10 training frames" in metrics["model_selection"]["failed"]
    assert metrics["model"]["frames"] == ["tissue"] and metrics["model"]["n_components"] == 2
    assert metrics["test"]["position_px"] is not None
    for name in ("predictions.csv", "recording.rrd", "tracks/broken.npz"):
        assert (out / name).stat().st_size > 0
