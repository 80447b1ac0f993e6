"""Depth maps and poses_bounds.npy: the conventions, the session hook and the bad-input errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from tt_viz.geometry.camera import Pinhole, llff_to_opencv, opencv_to_llff
from tt_viz.io.depth import read_depth, read_poses_bounds, write_poses_bounds
from tt_viz.io.errors import InputError
from tt_viz.io.session import load_session
from tt_viz.synthetic import SceneConfig, make_session, scene_depth, write_session

CFG = SceneConfig(n_frames=4, width=320, height=256)


def test_llff_axes_to_opencv_by_hand():
    # LLFF columns [down, right, back]. A camera whose down is world -z, right world +x and back
    # world -y looks along world +y: OpenCV [right, down, forward] = [+x, -z, +y].
    down, right, back = [0, 0, -1], [1, 0, 0], [0, -1, 0]
    llff = np.array([down, right, back], dtype=float).T
    cv = llff_to_opencv(llff)
    np.testing.assert_array_equal(cv[:, 0], [1, 0, 0])
    np.testing.assert_array_equal(cv[:, 1], [0, 0, -1])
    np.testing.assert_array_equal(cv[:, 2], [0, 1, 0])
    assert np.linalg.det(cv) == pytest.approx(1.0)
    np.testing.assert_array_equal(opencv_to_llff(cv), llff)


def test_poses_bounds_row_by_hand(tmp_path: Path):
    # One row: rotation columns [down, right, back] = identity, centre (1, 2, 3), hwf, bounds.
    m = np.zeros((3, 5))
    m[:, :3] = np.eye(3)
    m[:, 3] = [1.0, 2.0, 3.0]
    m[:, 4] = [256.0, 320.0, 284.7]
    row = np.concatenate([m.ravel(), [40.0, 120.0]])
    np.save(tmp_path / "p.npy", np.stack([row, row]))
    cam = read_poses_bounds(tmp_path / "p.npy", 2, (320, 256))
    k = cam.intrinsics
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (284.7, 284.7, 160.0, 128.0, 320, 256)
    # OpenCV right = LLFF's second column (y), down = first (x), forward = -back (-z).
    np.testing.assert_array_equal(cam.rotation[0], [[0, 1, 0], [1, 0, 0], [0, 0, -1]])
    np.testing.assert_array_equal(cam.translation[1], [1, 2, 3])
    np.testing.assert_array_equal(cam.near, [40, 40])
    np.testing.assert_array_equal(cam.far, [120, 120])
    # A point 10 ahead of the camera (camera z = 10) is at world centre + 10 * (-back) = z - 10.
    np.testing.assert_allclose(cam.to_world(0, [0.0, 0.0, 10.0]), [1.0, 2.0, -7.0])
    write_poses_bounds(tmp_path / "q.npy", cam.camera_to_world, k, (cam.near, cam.far))
    np.testing.assert_allclose(np.load(tmp_path / "q.npy"), np.load(tmp_path / "p.npy"))


def test_pinhole_back_projection_by_hand():
    cam = Pinhole.from_hwf(256, 320, 200.0)
    # The pixel centre at (210.5, 128.5) sees x = (210.5 - 160) / 200 * z.
    np.testing.assert_allclose(cam.back_project([210.5, 128.5], 40.0), [10.1, 0.1, 40.0])
    np.testing.assert_allclose(cam.project([[10.1, 0.1, 40.0]]), [[210.5, 128.5]])
    crop = cam.cropped(160, 0, 160, 256)
    np.testing.assert_allclose(crop.back_project([50.5, 128.5], 40.0), [10.1, 0.1, 40.0])


def test_depth_png_convention(tmp_path: Path):
    raw = np.array([[0, 1, 2], [1000, 65535, 7]], dtype=np.uint16)
    cv2.imwrite(str(tmp_path / "d.png"), raw)
    d = read_depth(tmp_path / "d.png", (3, 2))
    assert np.isnan(d[0, 0]) and d[1, 0] == 1000.0 and d[1, 1] == 65535.0
    d = read_depth(tmp_path / "d.png", (3, 2), depth_scale=0.01)
    np.testing.assert_allclose(d[1], [10.0, 655.35, 0.07], rtol=1e-6)
    cv2.imwrite(str(tmp_path / "e.png"), np.array([[0, 200]], np.uint8))
    assert read_depth(tmp_path / "e.png", (2, 1))[0, 1] == 200.0


@pytest.fixture(scope="module")
def written(tmp_path_factory) -> tuple[Path, Path, object]:
    s = make_session(5, config=CFG)
    depth = scene_depth(s)
    base = tmp_path_factory.mktemp("depth")
    endo = write_session(s, base / "endonerf", depth=depth)
    plain = write_session(s, base / "plain", layout="plain", depth=depth)
    return endo, plain, depth


def test_sessions_read_both_names(written):
    endo, plain, depth = written
    assert (endo / "depth" / "frame-000000.depth.png").is_file()
    assert (plain / "depth" / "000000.png").is_file()
    for folder in (endo, plain):
        s = load_session(folder, depth_scale=0.01)
        assert s.has_depth
        assert s.camera.intrinsics == depth.camera
        np.testing.assert_array_equal(s.camera.camera_to_world, np.tile(np.eye(4), (4, 1, 1)))
        maps = list(s.iter_depth())
        assert len(maps) == 4
        truth = depth.depth(2, depth.session.tool_mask(2))
        same = np.isfinite(truth)
        np.testing.assert_array_equal(np.isfinite(maps[2]), same)
        assert np.abs(maps[2][same] - truth[same]).max() <= 0.005 + 1e-4  # half a stored step


def test_cropped_session_crops_depth_and_camera(written, tmp_path: Path):
    folder = tmp_path / "s"
    shutil.copytree(written[0], folder)
    doc = json.loads((folder / "landmarks.json").read_text())
    for lm in doc["landmarks"]:  # landmarks.json is in the cropped image's pixels
        lm["xy"] = [lm["xy"][0] - 4, lm["xy"][1] - 2]
    (folder / "landmarks.json").write_text(json.dumps(doc))
    s = load_session(folder, crop="4,2,310,250", depth_scale=0.01)
    assert s.read_depth(1).shape == (250, 310)
    full = load_session(written[0], depth_scale=0.01).read_depth(1)
    np.testing.assert_array_equal(s.read_depth(1), full[2:252, 4:314])
    k = s.camera.intrinsics
    assert (k.cx, k.cy, k.width, k.height) == (160.0 - 4, 128.0 - 2, 310, 250)
    # The same pixel of the scene back-projects to the same point in both.
    full_k = written[2].camera
    np.testing.assert_allclose(
        k.back_project([50.5, 60.5], 70.0), full_k.back_project([54.5, 62.5], 70.0)
    )


def test_session_without_depth_is_unchanged(tmp_path: Path):
    s = make_session(5, config=CFG)
    a = write_session(s, tmp_path / "a")
    b = write_session(s, tmp_path / "b", depth=scene_depth(s))
    for name in ("images", "masks"):
        for pa in sorted((a / name).iterdir()):
            assert pa.read_bytes() == (b / name / pa.name).read_bytes()
    assert (a / "landmarks.json").read_bytes() == (b / "landmarks.json").read_bytes()
    assert (a / "tracks.npz").read_bytes() == (b / "tracks.npz").read_bytes()
    ga, gb = np.load(a / "ground_truth.npz"), np.load(b / "ground_truth.npz")
    assert set(ga.files) < set(gb.files)
    for key in ga.files:
        np.testing.assert_array_equal(ga[key], gb[key])
    assert not (a / "depth").exists() and not (a / "poses_bounds.npy").exists()
    session = load_session(a)
    assert session.depth_paths is None and session.camera is None and not session.has_depth
    with pytest.raises(InputError, match="no depth/ folder"):
        session.read_depth(0)
    # Rewriting the depth session without depth leaves no depth behind.
    write_session(s, tmp_path / "b")
    assert not (tmp_path / "b" / "depth").exists()
    assert not (tmp_path / "b" / "poses_bounds.npy").exists()


def _copy(written, tmp_path: Path) -> Path:
    folder = tmp_path / "s"
    shutil.copytree(written[0], folder)
    return folder


def test_depth_of_the_wrong_size_is_an_error(written, tmp_path: Path):
    folder = _copy(written, tmp_path)
    cv2.imwrite(str(folder / "depth" / "frame-000000.depth.png"), np.ones((10, 10), np.uint16))
    with pytest.raises(InputError, match=r"depth map is 10x10, frames are 320x256"):
        load_session(folder)
    folder2 = tmp_path / "s2"
    shutil.copytree(written[0], folder2)
    cv2.imwrite(str(folder2 / "depth" / "frame-000003.depth.png"), np.ones((10, 10), np.uint16))
    s = load_session(folder2)  # only the first map is checked when opening
    with pytest.raises(InputError, match=r"frame-000003\.depth\.png: depth map is 10x10"):
        list(s.iter_depth())


def test_unreadable_or_missing_depth_is_an_error(written, tmp_path: Path):
    folder = _copy(written, tmp_path)
    path = folder / "depth" / "frame-000000.depth.png"
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(InputError, match="truncated depth map"):
        load_session(folder)
    path.unlink()
    with pytest.raises(InputError, match=r"no depth map for frame\(s\) \[0\]"):
        load_session(folder)


def test_colour_depth_is_an_error(written, tmp_path: Path):
    folder = _copy(written, tmp_path)
    colour = np.zeros((256, 320, 3), np.uint8)
    colour[..., 1] = 9
    cv2.imwrite(str(folder / "depth" / "frame-000000.depth.png"), colour)
    with pytest.raises(InputError, match="channels that differ"):
        load_session(folder)


@pytest.mark.parametrize(
    ("array", "message"),
    [
        (np.zeros((3, 17)), "3 rows, the session has 4 frames"),
        (np.zeros((4, 15)), r"expected shape \(frames, 17\)"),
        (np.full((4, 17), np.nan), "finite"),
    ],
)
def test_bad_poses_bounds_is_an_error(written, tmp_path: Path, array, message):
    folder = _copy(written, tmp_path)
    np.save(folder / "poses_bounds.npy", array)
    with pytest.raises(InputError, match=message):
        load_session(folder)


def test_poses_bounds_of_another_size_or_not_rotations(written, tmp_path: Path):
    folder = _copy(written, tmp_path)
    good = np.load(folder / "poses_bounds.npy")
    bad = good.copy()
    bad[:, 9] = 999.0  # W of the [H, W, focal] column (row 1, column 4)
    np.save(folder / "poses_bounds.npy", bad)
    with pytest.raises(InputError, match=r"\[H, W\] is 256x999"):
        load_session(folder)
    bad = good.copy()
    bad[:, 0] = 2.0
    np.save(folder / "poses_bounds.npy", bad)
    with pytest.raises(InputError, match="not rotations"):
        load_session(folder)
    (folder / "poses_bounds.npy").write_bytes(b"not numpy")
    with pytest.raises(InputError, match=r"not a readable \.npy"):
        load_session(folder)


def test_bad_depth_scale_is_an_error(written):
    with pytest.raises(InputError, match="depth scale must be > 0"):
        load_session(written[0], depth_scale=0.0)
