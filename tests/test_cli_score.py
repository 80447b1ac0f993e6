"""`tt-viz score-tracks` end to end on tracks and label files written here."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
from click.testing import CliRunner

from tt_viz.cli import main
from tt_viz.io.tracks import Tracks, write_tracks

T, N = 12, 4
W, H = 640, 512
SEQ = "/workspace/data/3/left/seq07"


@pytest.fixture
def truth():
    rng = np.random.default_rng(1)
    xy = rng.uniform([50, 50], [590, 460], (N, 2))[None] + np.cumsum(
        rng.normal(0, 2, (T, N, 2)), axis=0
    )
    occluded = np.zeros((T, N), bool)
    occluded[5:8, 2] = True
    return xy, occluded


def _tracks(path, xy, visible, confidence=False):
    write_tracks(path, Tracks(xy=xy, visible=visible, ids=np.array([f"p{i}" for i in range(N)])))
    if confidence:  # an extra array a tracker may store: ignored
        with np.load(path) as data:
            arrays = dict(data)
        np.savez(path, **arrays, confidence=np.ones(visible.shape))
    return path


def _invoke(args):
    return CliRunner().invoke(main, ["score-tracks", *map(str, args)], catch_exceptions=False)


def _stir(tmp_path, start, end):
    s = tmp_path / "gt_positions_start_all_t.json"
    e = tmp_path / "gt_positions_end_all_t.json"
    s.write_text(json.dumps({SEQ: start.tolist(), "/workspace/data/4/left/seq01": [[1, 1]]}))
    e.write_text(json.dumps({SEQ: end.tolist(), "/workspace/data/4/left/seq01": [[1, 1]]}))
    return s, e


def test_stir_nearest_match_and_json(tmp_path, truth):
    xy, _ = truth
    tracks = _tracks(tmp_path / "t.npz", xy, np.ones((T, N), bool), confidence=True)
    # Start labels in another order and 1 px off; end labels reversed, each 5 px off.
    start = xy[0][[2, 0, 3, 1]] + [1.0, 0.0]
    end = xy[-1][::-1] + np.array([3.0, 4.0])
    s, e = _stir(tmp_path, start, end)
    res = _invoke([tracks, s, e, "--format", "stir", "--sequence", "seq07", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["n_points"] == N and out["n_frames"] == 1 and out["n_pairs"] == N
    assert out["median_px"] == pytest.approx(5.0)
    assert out["within"]["4"] == 0.0 and out["within"]["8"] == 1.0
    assert out["delta_avg"] == pytest.approx(0.8)
    assert out["occlusion_recall"] is None
    # The table, with only the start file given (the end file is found beside it).
    res = _invoke([tracks, s, "--format", "stir", "--sequence", "seq07"])
    assert res.exit_code == 0, res.output
    lines = res.stdout.splitlines()
    assert SEQ in lines[0] and "match by nearest" in lines[0]
    table = {line[:22].strip(): line[22:].strip() for line in lines[1:]}
    assert table["points"] == "4"
    assert table["median error"] == "5.00 px"
    assert table["delta_avg"] == "0.800"
    assert table["occlusion recall"] == "-"


def test_stir_unmatched_point_exit_2_one_line(tmp_path, truth):
    xy, _ = truth
    tracks = _tracks(tmp_path / "t.npz", xy, np.ones((T, N), bool))
    start = xy[0].copy()
    start[1] += [10.0, 0.0]
    s, e = _stir(tmp_path, start, xy[-1])
    res = _invoke([tracks, s, e, "--format", "stir", "--sequence", "seq07"])
    assert res.exit_code == 2
    assert res.stdout == ""
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1
    assert lines[0].startswith(f"Error: {s}: 1 label point(s) have no track point within 3 px")
    res = _invoke([tracks, s, e, "--format", "stir", "--sequence", "seq07", "--tolerance", "11"])
    assert res.exit_code == 0, res.output


def _tapvid(tmp_path, xy, occluded, name="labels.pkl"):
    video = {
        "video": np.zeros((T, H, W, 3), np.uint8),
        "points": (xy / [W, H]).transpose(1, 0, 2).astype(np.float32),
        "occluded": occluded.T.copy(),
    }
    path = tmp_path / name
    if name.endswith(".npz"):
        np.savez(path, points=video["points"], occluded=video["occluded"])
    else:
        with path.open("wb") as fh:
            pickle.dump({"clip": video, "other": video}, fh)
    return path


def test_tapvid_order_with_recalls(tmp_path, truth):
    xy, occluded = truth
    pred_visible = ~occluded
    pred_visible[5, 2] = True  # one occluded pair the tracker calls visible
    pred_visible[9, 0] = False  # one visible pair it calls hidden
    tracks = _tracks(tmp_path / "t.npz", xy + np.array([0.0, 2.0]), pred_visible)
    labels = _tapvid(tmp_path, xy, occluded)
    res = _invoke([tracks, labels, "--format", "tapvid", "--sequence", "clip", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    n_vis = int((~occluded[1:]).sum())  # frame 0 is every point's query frame: left out
    assert out["n_pairs"] == n_vis and out["n_frames"] == T - 1
    assert out["median_px"] == pytest.approx(2.0, abs=1e-3)
    assert out["delta_avg"] == pytest.approx(1.0)
    assert out["visible_recall"] == pytest.approx((n_vis - 1) / n_vis)
    assert out["occlusion_recall"] == pytest.approx(2 / 3)
    # TAP-Vid Jaccard at thresholds 4..64 with 2 px errors: TP = n_vis - 1, FP = 1.
    assert out["average_jaccard"] == pytest.approx((n_vis - 1) / (n_vis + 1))
    # npz labels with --size, nothing excluded.
    npz = _tapvid(tmp_path, xy, occluded, name="labels.npz")
    res = _invoke(
        [tracks, npz, "--format", "tapvid", "--size", f"{W}x{H}", "--query-frame", "none", "--json"]
    )
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["n_pairs"] == int((~occluded).sum())


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ([], "holds 2 sequences; pick one with --sequence NAME"),
        (["--sequence", "nope"], "no sequence 'nope'"),
        (["--sequence", "clip", "--match", "nearest", "--tolerance", "1"], "within 1 px"),
    ],
)
def test_tapvid_bad_input_exit_2_one_line(tmp_path, truth, extra, message):
    xy, occluded = truth
    tracks = _tracks(tmp_path / "t.npz", xy + np.array([0.0, 2.0]), ~occluded)
    labels = _tapvid(tmp_path, xy, occluded)
    res = _invoke([tracks, labels, "--format", "tapvid", *extra])
    assert res.exit_code == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"Error: {labels}: ")
    assert message in lines[0]


def test_bad_tracks_and_frame_counts_exit_2(tmp_path, truth):
    xy, occluded = truth
    labels = _tapvid(tmp_path, xy, occluded)
    missing = tmp_path / "missing.npz"
    res = _invoke([missing, labels, "--format", "tapvid", "--sequence", "clip"])
    assert res.exit_code == 2 and res.stderr.strip() == f"Error: {missing}: file not found"
    short = _tracks(tmp_path / "short.npz", xy[:6], ~occluded[:6])
    res = _invoke([short, labels, "--format", "tapvid", "--sequence", "clip"])
    assert res.exit_code == 2
    assert "labels reach frame 11" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    fewer = Tracks(xy=xy[:, :3], visible=~occluded[:, :3], ids=np.array(["a", "b", "c"]))
    write_tracks(tmp_path / "fewer.npz", fewer)
    res = _invoke([tmp_path / "fewer.npz", labels, "--format", "tapvid", "--sequence", "clip"])
    assert res.exit_code == 2 and "equal counts" in res.stderr


def test_usage_errors(tmp_path, truth):
    xy, occluded = truth
    tracks = _tracks(tmp_path / "t.npz", xy, ~occluded)
    labels = _tapvid(tmp_path, xy, occluded)
    for args in (
        ["--format", "tapvid", "--size", "640by512"],
        ["--format", "stir", "--size", "640x512"],
        ["--format", "tapvid", "--query-frame", "last"],
        ["--format", "bogus"],
    ):
        res = _invoke([tracks, labels, *args])
        assert res.exit_code == 2, args
    res = _invoke([tracks, labels, labels, "--format", "tapvid"])
    assert res.exit_code == 2 and "takes one LABELS file" in res.stderr
