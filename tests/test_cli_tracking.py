"""End-to-end: `tt-viz run` tracking from landmarks.json, video input, `tt-viz import-tracks`."""

from __future__ import annotations

import json

import av
import numpy as np
import pytest
from click.testing import CliRunner

from tt_viz.cli import main
from tt_viz.io import read_tracks
from tt_viz.synthetic import make_demonstrations, write_session

N_FRAMES = 30


pytestmark = pytest.mark.slow  # the whole pipeline through the command line, tracking included


@pytest.fixture(scope="module")
def scenes():
    return make_demonstrations(3, n_frames=N_FRAMES, seed=7)


@pytest.fixture(scope="module")
def dirs(scenes, tmp_path_factory):
    root = tmp_path_factory.mktemp("tracked")
    # No tracks.npz: the run has to track the landmarks itself.
    return [write_session(s, root / s.name, layout="endonerf", tracks=False) for s in scenes]


def _tissue_error(tracks, scene):
    tissue = scene.annotation.indices("tissue")
    err = np.linalg.norm(tracks.xy[:, tissue] - scene.tracks.xy[:, tissue], axis=-1)
    return err[scene.tracks.visible[:, tissue]]


def test_run_tracks_landmarks_from_the_annotation(scenes, dirs, tmp_path):
    out = tmp_path / "out"
    res = CliRunner().invoke(
        main,
        [
            "run",
            str(dirs[0]),
            str(dirs[1]),
            "--test",
            str(dirs[2]),
            "--out",
            str(out),
            "--components",
            "4",
        ],
    )
    assert res.exit_code == 0, res.output
    for scene in scenes:
        tracks = read_tracks(out / "tracks" / f"{scene.name}.npz")
        np.testing.assert_array_equal(tracks.ids, scene.annotation.ids)
        err = _tissue_error(tracks, scene)
        # Measured medians 0.042-0.049 px, p95 0.099-0.107 px.
        assert np.median(err) < 0.15 and np.percentile(err, 95) < 0.35
        # Tissue points under the tool are found hidden (the masks are used).
        tissue = scene.annotation.indices("tissue")
        hidden = ~scene.tracks.visible[:, tissue]
        if hidden.any():
            assert (~tracks.visible[:, tissue][hidden]).mean() > 0.97  # measured 1.000
        tip = scene.annotation.indices("tool_tip")[0]
        # Measured 0.11-0.21 px.
        assert np.median(np.linalg.norm(tracks.xy[:, tip] - scene.tool_xy, axis=-1)) < 0.65
    # metrics.json measures predictions.csv against the tracked tool landmarks in tracks/.
    metrics = json.loads((out / "metrics.json").read_text())
    rows = [ln.split(",") for ln in (out / "predictions.csv").read_text().splitlines()[1:]]
    test = scenes[2]
    tr = read_tracks(out / "tracks" / f"{test.name}.npz")
    tip = test.annotation.indices("tool_tip")[0]
    pred = np.array([[float(r[4]), float(r[5])] for r in rows if r[0] == test.name])
    err = np.linalg.norm(pred - tr.xy[:, tip], axis=-1).mean()
    assert metrics["test"]["position_px"] == pytest.approx(err, abs=1e-3)


def _write_video(scene, path):
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=25)
        stream.width, stream.height = scene.size
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": "12"}
        for rgb, _ in scene.iter_frames():
            for packet in stream.encode(av.VideoFrame.from_ndarray(rgb, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def test_run_on_a_video_file(scenes, dirs, tmp_path):
    import shutil

    scene = scenes[0]
    folder = tmp_path / "video_session"
    folder.mkdir()
    shutil.copy(dirs[0] / "landmarks.json", folder / "landmarks.json")
    shutil.copytree(dirs[0] / "masks", folder / "masks")
    _write_video(scene, folder / "clip.mp4")
    out = tmp_path / "out"
    # The session folder holds a video instead of images/: it is found without --video.
    res = CliRunner().invoke(
        main,
        ["run", str(folder), "--test-frames", "5", "--out", str(out), "-q", "--components", "3"],
    )
    assert res.exit_code == 0, res.output
    tracks = read_tracks(out / "tracks" / "video_session.npz")
    assert tracks.n_frames == N_FRAMES
    # Through H.264 compression: measured 0.049 px.
    assert np.median(_tissue_error(tracks, scene)) < 0.15
    # --video with several sessions is a usage error.
    res = CliRunner().invoke(
        main,
        [
            "run",
            str(folder),
            str(dirs[1]),
            "--test-frames",
            "5",
            "--video",
            str(folder / "clip.mp4"),
        ],
    )
    assert res.exit_code == 2 and "single session" in res.output


def _locotrack_npz(scene, path, size=(256, 256)):
    (w, h) = scene.size
    scale = np.array([size[0] / w, size[1] / h])
    xy = scene.tracks.xy * scale
    order = np.arange(xy.shape[1])[::-1]
    xy, vis = xy[:, order], scene.tracks.visible[:, order]
    q = scene.annotation.frame
    np.savez(
        path,
        tracks=xy.transpose(1, 0, 2)[None],
        occlusion=np.where(vis, -5.0, 5.0).T[None],
        expected_dist=np.full((1, *vis.T.shape), -5.0),
        queries=np.column_stack([np.full(len(order), q), xy[q, :, ::-1]]),
    )


def test_import_tracks_then_run_with_them(scenes, dirs, tmp_path):
    scene = scenes[1]
    npz = tmp_path / "locotrack.npz"
    _locotrack_npz(scene, npz)
    res = CliRunner().invoke(
        main,
        [
            "import-tracks",
            str(npz),
            "--format",
            "locotrack",
            "--session",
            str(dirs[1]),
            "--video-size",
            "256x256",
            "--out",
            str(tmp_path / "tracks.npz"),
        ],
    )
    assert res.exit_code == 0, res.output
    assert "wrote" in res.output
    tracks = read_tracks(tmp_path / "tracks.npz")
    np.testing.assert_array_equal(tracks.ids, scene.annotation.ids)  # matched by query points
    np.testing.assert_allclose(tracks.xy, scene.tracks.xy, atol=1e-9)
    np.testing.assert_array_equal(tracks.visible, scene.tracks.visible)
    # Bad input: a clear one-line error with exit code 2.
    np.savez(tmp_path / "bad.npz", tracks=np.zeros((3, 4)))
    res = CliRunner().invoke(
        main,
        [
            "import-tracks",
            str(tmp_path / "bad.npz"),
            "--format",
            "locotrack",
            "--session",
            str(dirs[1]),
        ],
    )
    assert res.exit_code == 2 and "bad.npz" in res.output
    res = CliRunner().invoke(
        main,
        [
            "import-tracks",
            str(npz),
            "--format",
            "locotrack",
            "--session",
            str(dirs[1]),
            "--video-size",
            "big",
        ],
    )
    assert res.exit_code == 2 and "WxH" in res.output
