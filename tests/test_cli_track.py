"""`tt-viz track` (tissue only, --crop) and `--tracker torch:CHECKPOINT` on run and track."""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from tt_viz.cli import main
from tt_viz.io.errors import InputError
from tt_viz.io.frames import Crop, CroppedFrames, ImageFolder, VideoFile, read_mask
from tt_viz.io.landmarks import read_landmarks
from tt_viz.io.session import load_session
from tt_viz.io.tracks import read_tracks
from tt_viz.synthetic import REAL_CLIP, SceneConfig, make_session, write_session
from tt_viz.tracking import track_landmarks
from tt_viz.tracking.choice import TrackerSpec, choose_tracker, parse_tracker_spec
from tt_viz.viz.inspect import inspect_recording, read_columns

CLIP = REAL_CLIP  # the real clip, shipped in tt_viz/data
N_FRAMES = 20
V = (0.5, -0.25)  # px per frame: how the test's torch models move every query


def _invoke(args):
    return CliRunner().invoke(main, [str(a) for a in args])


def _one_line_error(res, *words):
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), res.output
    for w in words:
        assert w in lines[0], lines[0]


def _tissue_only(folder: Path) -> Path:
    """Drop the tool landmarks from the session's landmarks.json (and its tracks.npz)."""
    path = folder / "landmarks.json"
    raw = json.loads(path.read_text())
    raw["landmarks"] = [lm for lm in raw["landmarks"] if lm["role"] == "tissue"]
    path.write_text(json.dumps(raw))
    (folder / "tracks.npz").unlink(missing_ok=True)
    return folder


@pytest.fixture(scope="module")
def scene():
    return make_session(4, config=SceneConfig(n_frames=N_FRAMES))


@pytest.fixture(scope="module")
def tissue_dir(scene, tmp_path_factory):
    """The synthetic session without its tool landmarks (masks kept: they mark the occluder)."""
    folder = write_session(scene, tmp_path_factory.mktemp("track") / "tissue_only", layout="plain")
    return _tissue_only(folder)


# ---------------------------------------------------------------------------- crops


def test_crop_forms():
    assert Crop.parse("left", (2560, 1024)) == Crop(0, 0, 1280, 1024)
    assert Crop.parse("right", (2560, 1024)) == Crop(1280, 0, 1280, 1024)
    assert Crop.parse("Right", (101, 50)) == Crop(51, 0, 50, 50)  # the right half ends at 101
    assert Crop.parse(" 10,20,30,40 ", (100, 100)) == Crop(10, 20, 30, 40)
    assert Crop.parse("0,0,100,100", (100, 100)).size == (100, 100)
    for bad in ("middle", "1,2,3", "1,2,3,x", "-1,0,5,5", "0,0,0,5"):
        with pytest.raises(ValueError, match=r"expected|must be"):
            Crop.parse(bad, (100, 100))
    with pytest.raises(ValueError, match=r"reaches \(101, 10\), outside the 100x100 frames"):
        Crop.parse("1,0,100,10", (100, 100))
    image = np.arange(6 * 8 * 3).reshape(6, 8, 3)
    np.testing.assert_array_equal(Crop(2, 1, 3, 4).apply(image), image[1:5, 2:5])
    assert Crop(2, 1, 3, 4).apply(image).flags.c_contiguous


def test_cropped_frames_and_masks(tissue_dir):
    folder = tissue_dir
    full = ImageFolder.open(folder / "images")
    view = CroppedFrames.of(full, "100,50,320,240")
    assert (view.size, view.n_frames, view.numbers) == ((320, 240), full.n_frames, full.numbers)
    for k, (a, b) in enumerate(zip(full, view, strict=True)):
        np.testing.assert_array_equal(b, a[50:290, 100:420], err_msg=f"frame {k}")
    with pytest.raises(InputError, match=r"images: crop '600,0,100,10' reaches \(700, 10\)"):
        CroppedFrames.of(full, "600,0,100,10")
    # A session cropped: the masks alike, the landmarks checked against the cropped size.
    xy = read_landmarks(folder / "landmarks.json", require_tool=False).xy
    w, h = (int(v) + 1 for v in xy.max(axis=0))
    assert w < 640 and h < 512
    s = load_session(folder, crop=f"0,0,{w},{h}", require_tool=False)
    assert s.size == (w, h)
    masks = list(s.iter_masks())
    assert len(masks) == N_FRAMES
    for m, p in zip(masks, s.mask_paths, strict=True):
        np.testing.assert_array_equal(m, read_mask(p, (640, 512))[:h, :w])
    with pytest.raises(InputError, match=f"outside the {w}x{h - 2} image"):
        load_session(folder, crop=f"0,0,{w},{h - 2}", require_tool=False)


def test_landmarks_without_a_tool(tissue_dir):
    path = tissue_dir / "landmarks.json"
    with pytest.raises(InputError, match="tool_tip"):
        read_landmarks(path)
    ann = read_landmarks(path, require_tool=False)
    assert set(ann.roles.tolist()) == {"tissue"}
    # A tool half-annotated is still an error.
    raw = json.loads(path.read_text())
    raw["landmarks"].append({"id": "tip", "role": "tool_tip", "xy": [10, 10]})
    half = tissue_dir.parent / "half.json"
    half.write_text(json.dumps(raw))
    with pytest.raises(InputError, match="tool_shaft"):
        read_landmarks(half, require_tool=False)


# ---------------------------------------------------------------------------- tracker specs


def test_tracker_specs():
    assert parse_tracker_spec("lk") == TrackerSpec()
    assert parse_tracker_spec("torch:m.pt") == TrackerSpec("torch", Path("m.pt"), "locotrack")
    assert parse_tracker_spec("torch:m.pt:cotracker") == TrackerSpec(
        "torch", Path("m.pt"), "cotracker"
    )
    assert parse_tracker_spec("torch:C:/w/m.pt2:locotrack").checkpoint == Path("C:/w/m.pt2")
    assert parse_tracker_spec("torch:run:3/m.pt").checkpoint == Path("run:3/m.pt")
    assert parse_tracker_spec("torch:m.pt:cotracker").describe() == "torch:m.pt:cotracker"
    for bad in ("", "LK", "lucas-kanade", "torch", "torch:", "torch::cotracker", "tapir:m.pt"):
        with pytest.raises(ValueError, match="torch:"):
            parse_tracker_spec(bad)
    assert choose_tracker("lk").tracker is None


def test_tracker_errors_are_one_line(tissue_dir, tmp_path, monkeypatch):
    base = ["track", tissue_dir, "--clusters", "2", "--out", tmp_path / "out", "-q"]
    res = _invoke([*base, "--tracker", "torch:"])
    _one_line_error(res, "needs a checkpoint")
    res = _invoke([*base, "--tracker", "torch:" + str(tmp_path / "missing.pt")])
    _one_line_error(res, "missing.pt: checkpoint not found", "nothing is downloaded")
    res = _invoke(["run", tissue_dir, "--test-frames", "5", "--tracker", "torch:missing.pt"])
    _one_line_error(res, "missing.pt: checkpoint not found")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a model")
    res = _invoke([*base, "--tracker", f"torch:{junk}", "--device", "gpu"])
    _one_line_error(res, "device 'gpu'")
    res = _invoke([*base, "--tracker", f"torch:{junk}", "--model-size", "big"])
    _one_line_error(res, "model size")
    res = _invoke([*base, "--tracker", f"torch:{junk}", "--window", "8", "--overlap", "8"])
    _one_line_error(res, "overlap < window")
    assert not (tmp_path / "out").exists()
    # torch missing: simulated by making its import fail.
    monkeypatch.setitem(sys.modules, "torch", None)
    res = _invoke([*base, "--tracker", f"torch:{junk}:cotracker"])
    _one_line_error(res, "junk.pt: the learned tracker needs PyTorch, which is not installed")
    monkeypatch.undo()
    pytest.importorskip("torch")
    res = _invoke([*base, "--tracker", f"torch:{junk}"])
    _one_line_error(res, "junk.pt: not a TorchScript file nor a .pt2 torch.export program")
    import torch

    if not torch.cuda.is_available():
        res = _invoke([*base, "--tracker", f"torch:{junk}", "--device", "cuda"])
        _one_line_error(res, "CUDA is not available")
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------------------- track


def test_track_errors_are_one_line(tissue_dir, tmp_path):
    out = tmp_path / "out"
    unlabelled = tmp_path / "unlabelled"  # the same frames, the clusters left out
    unlabelled.mkdir()
    (unlabelled / "images").symlink_to(tissue_dir / "images")
    raw = json.loads((tissue_dir / "landmarks.json").read_text())
    for lm in raw["landmarks"]:
        lm.pop("cluster")
    (unlabelled / "landmarks.json").write_text(json.dumps(raw))
    res = _invoke(["track", unlabelled, "--out", out])
    _one_line_error(
        res, f"{len(raw['landmarks'])} tissue landmarks have no 'cluster'", "--clusters"
    )
    res = _invoke(["track", tissue_dir, "--clusters", "2", "--crop", "0,0,641,10", "--out", out])
    _one_line_error(res, "crop '0,0,641,10' reaches (641, 10), outside the 640x512 frames")
    res = _invoke(["track", tissue_dir, "--clusters", "2", "--crop", "top", "--out", out])
    _one_line_error(res, "expected left, right or x,y,w,h")
    res = _invoke(["track", tissue_dir, "--clusters", "2", "--crop", "0,0,640,100", "--out", out])
    _one_line_error(res, "outside the 640x100 image")  # landmarks.json is in the crop's pixels
    res = _invoke(["track", tmp_path / "nowhere", "--clusters", "2", "--out", out])
    _one_line_error(res, "session folder not found")
    assert not out.exists()


@pytest.mark.slow
def test_track_a_session_without_its_tool(scene, tissue_dir, tmp_path):
    out, save = tmp_path / "out", tmp_path / "copy.rrd"
    res = _invoke(["track", tissue_dir, "--out", out, "--save", save])
    assert res.exit_code == 0, res.output
    ann = read_landmarks(tissue_dir / "landmarks.json", require_tool=False)
    tissue = scene.annotation.indices("tissue")
    n_regions = len({lm.cluster for lm in ann.landmarks})
    for said in (
        f"session tissue_only: {N_FRAMES} frames of 640x512",
        f"{len(tissue)} tissue landmarks (annotated on frame 0) in {n_regions} regions",
        "tracked by lk",
        str(out / "tracks" / "tissue_only.npz"),
        str(out / "tissue.json"),
        str(out / "recording.rrd"),
    ):
        assert said in res.output, said
    quiet = _invoke(["track", tissue_dir, "--out", tmp_path / "quiet", "-q"])
    assert quiet.exit_code == 0 and quiet.stderr == ""  # -q: no status, no progress
    assert "tracked by lk" in quiet.stdout  # the summary, on stdout, as run's
    assert str(tmp_path / "quiet" / "recording.rrd") in quiet.stdout
    # The tracks: the tissue landmarks, close to the scene's exact tracks where it shows them.
    tracks = read_tracks(out / "tracks" / "tissue_only.npz")
    np.testing.assert_array_equal(tracks.ids, ann.ids)
    truth, seen = scene.tracks.xy[:, tissue], scene.tracks.visible[:, tissue]
    err = np.linalg.norm(tracks.xy - truth, axis=-1)
    assert np.median(err[seen & tracks.visible]) < 0.5
    # The masks mark the tool that hides tissue: those points are not seen (this scene's tool
    # hides 13 (frame, point) pairs of 8 points, so the check always runs).
    hidden = ~seen
    assert hidden.sum() >= 10 and hidden.any(axis=0).sum() >= 5
    assert (~tracks.visible[hidden]).mean() > 0.8
    # The summary against what the annotation says.
    summary = json.loads((out / "tissue.json").read_text())
    assert summary["tissue_only"] is True and summary["tracker"] == {"name": "lk"}
    block = summary["sessions"]["tissue_only"]
    assert block["frames"] == N_FRAMES and block["image_size"] == [640, 512]
    assert block["crop"] is None
    assert block["landmarks"] == {"tissue": len(tissue), "tool": 0, "annotated_frame": 0}
    clusters = [lm.cluster for lm in ann.landmarks]
    assert block["regions"] == {c: clusters.count(c) for c in sorted(set(clusters))}
    assert block["tracking"]["tissue_visible"] == pytest.approx(tracks.visible.mean())
    assert "tool_seen" not in block["tracking"]
    assert set(block["frame_conditioning"]) >= {"median", "threshold", "too_isotropic"}
    # The recording: tracks, regions, Gaussians, both reference frames, the tissue summary;
    # no metrics, no model, no tool.
    info = inspect_recording(out / "recording.rrd")
    ents = info["entities"]
    s = "/sessions/tissue_only"
    for ep in (
        f"{s}/video",
        f"{s}/video/landmarks",
        f"{s}/video/reference_frame",
        f"{s}/tissue_frame",
        f"{s}/region_means",
        "/run/tissue",
        "/run/summary",
        *(f"{s}/video/regions/{r}" for r in block["regions"]),
    ):
        assert ep in ents, ep
    assert ents[f"{s}/tissue_frame"]["rows"] == N_FRAMES
    assert not any(ep.startswith(("/model", "/run/metrics")) or "/tool" in ep for ep in ents)
    assert info["metrics"] is None
    doc = read_columns(out / "recording.rrd", "run/tissue", static=True)["TextDocument:text"]
    assert json.loads(doc[-1][0]) == summary
    # The tissue frame's origin on the annotated frame: the mean of the clusters' means of the
    # annotated points (all visible there, at their annotated positions).
    xy = ann.xy
    means = [xy[[c == r for c in clusters]].mean(axis=0) for r in sorted(set(clusters))]
    cols = read_columns(out / "recording.rrd", "sessions/tissue_only/tissue_frame")
    first = np.asarray(cols["Transform3D:translation"][0]).reshape(-1)
    np.testing.assert_allclose(first[:2], np.mean(means, axis=0), atol=1e-6)
    assert save.read_bytes() == (out / "recording.rrd").read_bytes()


@pytest.mark.slow
def test_track_the_real_stereo_clip_left_eye(tmp_path):
    """The real clip: no tool, no masks, no landmarks.json of its own; landmarks laid on the
    left eye's first frame, in the left eye's pixels."""
    w, h = 1280, 1024
    gx, gy = np.meshgrid(np.linspace(0.2 * w, 0.8 * w, 6), np.linspace(0.25 * h, 0.75 * h, 4))
    points = np.column_stack([gx.ravel(), gy.ravel()])
    folder = tmp_path / "surgt"
    folder.mkdir()
    lms = [{"id": f"p{i}", "role": "tissue", "xy": list(p)} for i, p in enumerate(points)]
    (folder / "landmarks.json").write_text(json.dumps({"version": 1, "landmarks": lms}))
    out = tmp_path / "out"
    res = _invoke(
        ["track", folder, "--video", CLIP, "--crop", "left", "--clusters", "3", "--out", out]
    )
    assert res.exit_code == 0, res.output
    assert "session surgt: 10 frames of 1280x1024 (cut from the source frames at x=0" in res.output
    block = json.loads((out / "tissue.json").read_text())["sessions"]["surgt"]
    assert block["crop"] == [0, 0, 1280, 1024] and block["frames"] == 10
    assert sum(block["regions"].values()) == len(points) and len(block["regions"]) == 3
    tracks = read_tracks(out / "tracks" / "surgt.npz")
    np.testing.assert_allclose(tracks.xy[0], points, atol=1e-9)
    # The same tracker on the left halves cut by hand gives the same tracks.
    video = VideoFile.open(CLIP)
    ann = read_landmarks(folder / "landmarks.json", require_tool=False)
    by_hand = track_landmarks(ann, lambda: (f[:, :w].copy() for f in video), video.n_frames)
    np.testing.assert_allclose(tracks.xy, by_hand.xy, atol=1e-9)
    np.testing.assert_array_equal(tracks.visible, by_hand.visible)
    assert tracks.visible.mean() > 0.9
    assert (tracks.xy[..., 0] < w).all()
    info = inspect_recording(out / "recording.rrd")
    assert "/run/tissue" in info["entities"] and info["metrics"] is None


# ---------------------------------------------------------------------------- torch trackers


def _torch_models(tmp_path: Path) -> dict[str, Path]:
    """TorchScript files of two models that move every query by ``V`` px per frame: one called
    as LocoTrack, one as CoTracker."""
    torch = pytest.importorskip("torch")
    from typing import Optional

    class Loco(torch.nn.Module):
        def forward(self, video: torch.Tensor, queries: torch.Tensor) -> dict[str, torch.Tensor]:
            b, t = video.shape[0], video.shape[1]
            n = queries.shape[1]
            dt = torch.arange(t, dtype=torch.float32)[None, None, :] - queries[..., 0:1]
            x = queries[..., 2:3] + 0.5 * dt
            y = queries[..., 1:2] - 0.25 * dt
            return {
                "tracks": torch.stack([x, y], dim=-1),
                "occlusion": torch.full((b, n, t), -10.0),
            }

    class Co(torch.nn.Module):
        def forward(
            self,
            video: torch.Tensor,
            queries: Optional[torch.Tensor] = None,  # noqa: UP045
        ) -> tuple[torch.Tensor, torch.Tensor]:
            assert queries is not None
            b, t = video.shape[0], video.shape[1]
            n = queries.shape[1]
            dt = torch.arange(t, dtype=torch.float32)[None, :, None] - queries[:, None, :, 0]
            x = queries[:, None, :, 1] + 0.5 * dt
            y = queries[:, None, :, 2] - 0.25 * dt
            return torch.stack([x, y], dim=-1), torch.ones(b, t, n)

    paths = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # TorchScript is deprecated
        for name, model in (("locotrack", Loco()), ("cotracker", Co())):
            paths[name] = tmp_path / f"{name}.ts"
            torch.jit.save(torch.jit.script(model), str(paths[name]))
    return paths


def _moved(xy0: np.ndarray, n_frames: int, speed: float = 1.0) -> np.ndarray:
    """``xy0`` (N, 2) moved by ``speed`` times ``V`` px per frame from frame 0: (T, N, 2)."""
    dt = np.arange(n_frames)[:, None, None]
    return xy0[None] + dt * speed * np.array(V)[None, None]


@pytest.mark.slow
def test_track_with_a_torch_checkpoint(tissue_dir, tmp_path):
    models = _torch_models(tmp_path)
    out = tmp_path / "out"
    res = _invoke(
        [
            "track",
            tissue_dir,
            "--tracker",
            f"torch:{models['locotrack']}",
            "--window",
            "8",
            "--overlap",
            "3",
            "--model-size",
            "320x256",
            "--out",
            out,
        ]
    )
    assert res.exit_code == 0, res.output
    assert f"tracked by torch:{models['locotrack']}:locotrack" in res.output
    ann = read_landmarks(tissue_dir / "landmarks.json", require_tool=False)
    tracks = read_tracks(out / "tracks" / "tissue_only.npz")
    # The model moves V px per frame at half the frame size: twice that here.
    np.testing.assert_allclose(tracks.xy, _moved(ann.xy, N_FRAMES, speed=2.0), atol=1e-4)
    assert tracks.visible.all()
    tracker = json.loads((out / "tissue.json").read_text())["tracker"]
    assert tracker["window"] == 8 and tracker["overlap"] == 3 and tracker["device"] == "cpu"
    assert tracker["model_size"] == [320, 256]


@pytest.mark.slow
def test_run_with_a_torch_checkpoint(scene, tmp_path):
    models = _torch_models(tmp_path)
    folder = write_session(scene, tmp_path / "with_tool", layout="plain", tracks=False)
    out = tmp_path / "out"
    res = _invoke(
        [
            "run",
            folder,
            "--test-frames",
            "5",
            "--no-select",
            "--components",
            "2",
            "--tracker",
            f"torch:{models['cotracker']}:cotracker",
            "--window",
            "0",
            "--model-size",
            "frame",
            "--out",
            out,
            "-q",
        ]
    )
    assert res.exit_code == 0, res.output
    tracks = read_tracks(out / "tracks" / "with_tool.npz")
    tissue = scene.annotation.indices("tissue")
    # CoTracker's pixel centres sit at integers: the half pixel goes out and back exactly.
    np.testing.assert_allclose(
        tracks.xy[:, tissue], _moved(scene.annotation.xy[tissue], N_FRAMES), atol=1e-4
    )
    assert json.loads((out / "metrics.json").read_text())["test"]["frames"] == 5
    # The tool landmarks came from the masks, not from the model.
    tip = scene.annotation.indices("tool_tip")[0]
    assert not np.allclose(tracks.xy[:, tip], _moved(scene.annotation.xy[[tip]], N_FRAMES)[:, 0])

    # run and demo say when a tracker is of no use: tracks read from tracks.npz, exact tracks.
    spec = f"torch:{models['cotracker']}:cotracker"
    res = _invoke(["run", folder, "--use-tracks", "--test-frames", "5", "--tracker", spec])
    assert res.exit_code == 2 and "--use-tracks reads tracks.npz" in res.output
    res = _invoke(["demo", "--gt-tracks", "--tracker", spec, "--out", tmp_path / "demo"])
    assert res.exit_code == 2 and "--gt-tracks uses exact tracks" in res.output
    assert not (tmp_path / "demo").exists()
