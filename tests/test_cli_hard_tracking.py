"""End-to-end: a run on a clip where every region loses its points for a while completes (exit 0)
and says where each region was unreliable, in metrics.json, the summary and the recording."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from click.testing import CliRunner

from tt_viz.cli import main
from tt_viz.io import read_tracks, write_tracks
from tt_viz.io.landmarks import read_landmarks
from tt_viz.io.tracks import Tracks
from tt_viz.synthetic import SceneConfig, make_session, session_input, write_session
from tt_viz.viz import paths
from tt_viz.viz.inspect import read_columns
from tt_viz.viz.style import CARRIED_COLOR, region_color

N_FRAMES = 30
# Frames (inclusive) where each region's points are all hidden; frames 10-12 hide every tissue
# point at once. "pair" is a region of two landmarks: valid only with both seen (frames 3-4:
# one of them is hidden).
HIDDEN = {
    "region_0": [(5, 12)],
    "region_1": [(8, 14)],
    "region_2": [(10, 16)],
    "region_3": [(10, 13), (20, 22)],
    "region_pair": [(10, 12)],
}
TOOL_HIDDEN = (18, 24)


pytestmark = pytest.mark.slow  # the whole pipeline through the command line on hard tracking


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    scene = make_session(11, name="hard", config=SceneConfig(n_frames=N_FRAMES))
    folder = write_session(scene, tmp_path_factory.mktemp("hard") / "hard", image_format="jpg")
    # Two landmarks of region_0 become a region of their own (landmarks.json allows 2).
    doc = json.loads((folder / "landmarks.json").read_text())
    pair = [lm["id"] for lm in doc["landmarks"] if lm.get("cluster") == "region_0"][:2]
    for lm in doc["landmarks"]:
        if lm["id"] in pair:
            lm["cluster"] = "region_pair"
    (folder / "landmarks.json").write_text(json.dumps(doc))
    ann = read_landmarks(folder / "landmarks.json")
    visible = np.ones((N_FRAMES, len(ann.ids)), dtype=bool)
    clusters = np.array([lm.cluster or "" for lm in ann.landmarks])
    for region, ranges in HIDDEN.items():
        for a, b in ranges:
            visible[a : b + 1, clusters == region] = False
    visible[3:5, ann.ids == pair[0]] = False
    visible[TOOL_HIDDEN[0] : TOOL_HIDDEN[1] + 1, ann.roles != "tissue"] = False
    confidence = np.where(visible, 0.875, 0.125)
    tracks = Tracks(xy=scene.tracks.xy, visible=visible, ids=ann.ids, confidence=confidence)
    write_tracks(folder / "tracks.npz", tracks)
    return folder, tracks


def test_run_with_every_region_lost_for_a_while(session, tmp_path):
    folder, tracks = session
    out = tmp_path / "out"
    res = CliRunner().invoke(
        main,
        [
            *("run", str(folder), "--use-tracks", "--test-frames", "6"),
            *("--components", "3", "--out", str(out)),
        ],
    )
    assert res.exit_code == 0, res.output
    expected = {**HIDDEN, "region_pair": [(3, 4), (10, 12)]}
    # metrics.json: per region the carried frame ranges (inclusive) and their count.
    tr = json.loads((out / "metrics.json").read_text())["sessions"]["hard"]["tracking"]
    assert tr["region_carried_ranges"] == {
        name: [list(r) for r in ranges] for name, ranges in expected.items()
    }
    assert tr["region_frames_carried"] == {
        name: sum(b - a + 1 for a, b in ranges) for name, ranges in expected.items()
    }
    assert tr["region_min_visible"]["region_pair"] == 2 and tr["regions_never_valid"] == []
    ann = read_landmarks(folder / "landmarks.json")
    tissue = ann.roles == "tissue"
    assert tr["tissue_confidence"] == pytest.approx(tracks.confidence[:, tissue].mean())
    assert tr["tool_visible"] == pytest.approx(1 - (TOOL_HIDDEN[1] - TOOL_HIDDEN[0] + 1) / N_FRAMES)
    # The run summary: one line per region with problems, compact ranges.
    assert "unreliable regions" in res.output
    assert "hard / region_3: frames 10-13, 20-22 (7 of 30 carried)" in res.output
    assert "hard / region_pair: frames 3-4, 10-12 (5 of 30 carried)" in res.output
    assert "hard / region_0: frames 5-12 (8 of 30 carried)" in res.output
    # Every frame is predicted, with finite numbers.
    with (out / "predictions.csv").open() as fh:
        rows = list(csv.reader(fh))[1:]
    assert len(rows) == N_FRAMES
    assert np.isfinite(np.array([[float(v) for v in r[4:]] for r in rows])).all()
    # OUT/tracks carries the confidence.
    back = read_tracks(out / "tracks" / "hard.npz")
    np.testing.assert_array_equal(back.confidence, tracks.confidence)
    np.testing.assert_array_equal(back.visible, tracks.visible)
    # The recording: per region a 0/1 reliable series and the visible-point count, per frame,
    # and its ellipses grey where carried.
    rrd = out / "recording.rrd"
    names = sorted(expected)
    assert names == ["region_0", "region_1", "region_2", "region_3", "region_pair"]
    for j, region in enumerate(names):
        carried = np.zeros(N_FRAMES, dtype=bool)
        for a, b in expected[region]:
            carried[a : b + 1] = True
        rows = read_columns(rrd, paths.region_plot("hard", "reliable"))  # a series per region
        assert rows["frame"] == list(range(N_FRAMES))
        np.testing.assert_array_equal(np.asarray(rows["Scalars:scalars"])[:, j], ~carried)
        counts = read_columns(rrd, paths.region_plot("hard", "visible_points"))
        in_region = np.array([lm.cluster == region for lm in ann.landmarks])
        np.testing.assert_array_equal(
            np.asarray(counts["Scalars:scalars"])[:, j], tracks.visible[:, in_region].sum(axis=1)
        )
        ellipses = read_columns(rrd, paths.region("hard", region))
        colors = np.asarray(ellipses["Ellipses2D:colors"], dtype=np.int64)  # (T, 2) packed
        rgb = np.where(carried[:, None], np.array(CARRIED_COLOR), np.array(region_color(j)))
        packed = (rgb[:, 0] << 24) | (rgb[:, 1] << 16) | (rgb[:, 2] << 8) | 255
        np.testing.assert_array_equal(colors, np.repeat(packed[:, None], 2, axis=1))
    # Lost points drawn hollow: as many rings per frame as hidden landmarks.
    lost = read_columns(rrd, paths.lost("hard"))
    assert [len(c) for c in lost["Ellipses2D:centers"]] == (~tracks.visible).sum(axis=1).tolist()


def test_region_never_seen_falls_back_and_is_reported():
    from dataclasses import replace

    from tt_viz.learn.estimator import ToolTissueModel
    from tt_viz.pipeline import run_pipeline
    from tt_viz.report import unreliable_lines

    scene = make_session(4, name="blind", config=SceneConfig(n_frames=20))
    region_1 = scene.annotation.indices("tissue")[
        [lm.cluster == "region_1" for lm in scene.annotation.landmarks if lm.role == "tissue"]
    ]
    visible = scene.tracks.visible.copy()
    visible[:, region_1] = False  # region_1 is never seen
    visible[:, scene.annotation.roles != "tissue"] = False  # nor the tool
    s = replace(session_input(scene), tracks=replace(scene.tracks, visible=visible))
    s = replace(s, iter_frames=None)
    # A session whose tool is never seen gives EM nothing: another session must.
    with pytest.warns(UserWarning, match="never have 3 visible"):
        with pytest.raises(ValueError, match="0 training frames with the tool seen"):
            run_pipeline([s], ToolTissueModel(n_components=2))
    seen = session_input(make_session(5, name="seen", config=SceneConfig(n_frames=20)))
    with pytest.warns(UserWarning, match=r"\['blind/region_1'\] never have 3 visible points"):
        run = run_pipeline([s, replace(seen, iter_frames=None)], ToolTissueModel(n_components=2))
    r = run.sessions[0]
    np.testing.assert_allclose(r.gaussians.means[:, 1], scene.tracks.xy[:, region_1].mean(axis=1))
    assert np.isfinite(r.prediction.xy).all()
    tr = run.metrics["sessions"]["blind"]["tracking"]
    assert tr["regions_never_valid"] == ["region_1"]
    assert tr["region_carried_ranges"]["region_1"] == [[0, 19]]
    assert tr["tool_visible"] == 0.0
    lines = unreliable_lines(run.metrics)
    assert (
        "  blind / region_1: never 3 visible points: all 20 frames (Gaussian of its points' "
        "estimates)" in lines
    )
