"""The foreign scene generator (benchmarks/foreign_scenes.py): its ground truth is consistent with
the frames it renders, and tt-viz reads the folders it writes."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load_generator():
    spec = importlib.util.spec_from_file_location(
        "foreign_scenes", ROOT / "benchmarks" / "foreign_scenes.py"
    )
    mod = importlib.util.module_from_spec(spec)
    sys.modules["foreign_scenes"] = mod
    spec.loader.exec_module(mod)
    return mod


fs = _load_generator()

SHORT = 20  # frames of the small sessions


def bilinear(img: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """img (H, W, C) sampled bilinearly at continuous pixel coordinates xy (..., 2), pixel
    centres at half-integers (in float64, not OpenCV's 1/32 px steps)."""
    p = np.asarray(xy, float) - 0.5
    x0, y0 = np.floor(p[..., 0]).astype(int), np.floor(p[..., 1]).astype(int)
    fx, fy = (p[..., 0] - x0)[..., None], (p[..., 1] - y0)[..., None]
    im = img.astype(float)
    return (
        im[y0, x0] * (1 - fx) * (1 - fy)
        + im[y0, x0 + 1] * fx * (1 - fy)
        + im[y0 + 1, x0] * (1 - fx) * fy
        + im[y0 + 1, x0 + 1] * fx * fy
    )


@pytest.fixture(scope="module")
def scene():
    return fs.make_scene(3, 1, SHORT)


@pytest.fixture(scope="module")
def long_scene():
    return fs.make_scene(0, 2)


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    return fs.write_sessions(
        tmp_path_factory.mktemp("foreign"), n_sessions=2, seed=3, n_frames=SHORT
    )


def test_forward_and_backward_map_are_inverse(scene):
    for k in (0, SHORT // 2, SHORT - 1):
        xy = scene.forward(k, scene.tissue_xy)
        np.testing.assert_allclose(scene.backward(k, xy), scene.tissue_xy, atol=1e-6)
        assert scene.max_bump_gradient(k) < 0.5
        # The bumps are there (not a pure similarity), a few px to ~10 px.
        rigid = scene.similarity(k, scene.tissue_xy)
        shift = np.linalg.norm(xy - rigid, axis=1)
        assert 0.5 < shift.max() < 25.0


def test_rendered_pixels_are_the_texture_at_their_tissue_points(scene):
    tex = scene.texture
    half = tex.shape[0] / 2
    for k in (0, SHORT - 1):
        rgb, mask = scene.render(k, noise=False)
        grid = scene.backward_map(k)
        diffs = []
        for x, y in scene.forward(k, scene.tissue_xy[::3]):
            cols, rows = np.meshgrid(
                np.arange(int(x) - 3, int(x) + 4), np.arange(int(y) - 3, int(y) + 4)
            )
            centres = np.stack([cols + 0.5, rows + 0.5], -1).astype(float)
            u = scene.backward(k, centres)  # exact, not the map's 4 px grid
            np.testing.assert_allclose(grid[rows, cols], u, atol=0.02)
            expected = bilinear(tex, u + half)
            keep = ~mask[rows, cols]
            diffs.append(np.abs(rgb[rows, cols].astype(float) - expected)[keep])
        diff = np.concatenate(diffs)
        # OpenCV interpolates at 1/32 px: a grey level or two where the texture is steep
        assert diff.mean() < 0.6 and diff.max() <= 4.0, (k, diff.mean(), diff.max())


def test_landmark_sees_its_own_tissue_point(scene):
    """The frame sampled at a landmark's image position is the texture at its tissue point, much
    closer than at a tissue point 6 px away (the texture has structure there)."""
    tex = scene.texture
    half = tex.shape[0] / 2
    for k in (0, SHORT - 1):
        rgb, mask = scene.render(k, noise=False)
        xy = scene.forward(k, scene.tissue_xy)
        vis = ~mask[xy[:, 1].astype(int), xy[:, 0].astype(int)]
        seen = bilinear(rgb, xy[vis])
        right = np.abs(seen - bilinear(tex, scene.tissue_xy[vis] + half)).mean()
        wrong = np.abs(seen - bilinear(tex, scene.tissue_xy[vis] + half + [6.0, 0.0])).mean()
        assert right < 2.0
        assert wrong > 4 * right


def test_rendering_is_deterministic_and_noisy(scene):
    again = fs.make_scene(3, 1, SHORT)
    a, ma = scene.render(5)
    b, mb = again.render(5)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ma, mb)
    clean, _ = scene.render(5, noise=False)
    d = a.astype(float) - clean
    assert 1.0 < d.std() < 8.0  # sensor noise and flicker, mild
    other = fs.make_scene(3, 2, SHORT)  # another session: another draw of everything
    assert not np.allclose(other.rotation, scene.rotation)
    assert not np.allclose(other.bump_amplitudes, scene.bump_amplitudes)
    assert not np.allclose(other.tissue_xy, scene.tissue_xy)


def test_paces_within_six_percent():
    paces = []
    for seed in range(4):
        for index in range(5):
            s = fs.make_scene(seed, index, SHORT)
            t = np.linspace(0, 1, SHORT)
            np.testing.assert_allclose(s.phase, t * (1 + s.pace))
            paces.append(s.pace)
    paces = np.array(paces)
    assert np.abs(paces).max() <= 0.06
    assert paces.std() > 0.015  # they do differ
    assert (paces > 0).any() and (paces < 0).any()


def test_similarity_within_its_ranges(long_scene):
    s = long_scene
    assert np.degrees(np.abs(s.rotation)).max() <= 15.0
    assert s.scale.min() >= 0.9 and s.scale.max() <= 1.1
    drift = np.linalg.norm(s.translation - s.translation[0], axis=1).max()
    assert 5.0 < drift < 150.0


def test_tool_mask_covers_the_tip_and_shaft(scene):
    for k in range(0, SHORT, 4):
        tip, angle = scene.tool_pose(k)
        d = np.array([np.cos(angle), np.sin(angle)])
        mask = scene.tool_mask(k)

        def at(p, mask=mask):
            return bool(mask[int(p[1]), int(p[0])])

        assert at(tip - 2.0 * d)
        for p in scene.tool_points(k)[1:]:
            assert at(p)
        assert not at(tip + 4.0 * d)  # nothing beyond the tip
        # tool pose in the image = the similarity applied to the tool's tissue pose
        np.testing.assert_allclose(tip, scene.similarity(k, scene.tool_tip_tissue[k]))
        assert abs(fs.wrap(angle - scene.tool_angle_tissue[k] - scene.rotation[k])) < 1e-9


def test_points_under_the_tool_are_hidden(long_scene):
    s = long_scene
    masks = [s.tool_mask(k) for k in range(s.n_frames)]
    xy, visible = s.tracks(masks)
    n = len(s.tissue_xy)
    hidden_somewhere = 0
    for k, mask in enumerate(masks):
        p = xy[k, :n]
        under = mask[p[:, 1].astype(int), p[:, 0].astype(int)]
        assert not (visible[k, :n] & under).any()
        # hidden only near the tool: within the margin
        far = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 5)
        hid = ~visible[k, :n]
        assert (far[p[hid, 1].astype(int), p[hid, 0].astype(int)] <= fs.HIDE_MARGIN + 1.5).all()
        hidden_somewhere += int(hid.sum())
        # the positions of hidden points are still the true ones
        np.testing.assert_allclose(p, s.forward(k, s.tissue_xy))
    assert hidden_somewhere > 0  # the tool does pass over tissue points
    assert visible[:, n:].all()  # tool landmarks are always seen
    inside = (xy >= 0) & (xy <= [fs.WIDTH, fs.HEIGHT])
    assert inside.all()


def test_tool_stays_inside_the_image_in_every_session():
    for seed in range(3):
        for index in range(5):
            s = fs.make_scene(seed, index)
            pts = np.array([s.tool_points(k) for k in range(s.n_frames)])
            assert (pts >= 4).all() and (pts[..., 0] <= fs.WIDTH - 4).all()
            assert (pts[..., 1] <= fs.HEIGHT - 4).all()
            tissue = np.array([s.forward(k, s.tissue_xy) for k in (0, s.n_frames - 1)])
            assert (tissue >= 4).all() and (tissue[..., 0] <= fs.WIDTH - 4).all()


@pytest.mark.slow
def test_session_files_are_consistent(folders):
    for folder in folders:
        ann = json.loads((folder / "landmarks.json").read_text())
        assert ann["version"] == 1 and ann["frame"] == 0
        lms = ann["landmarks"]
        with np.load(folder / "tracks.npz") as t:
            xy, visible, ids = t["xy"], t["visible"], t["ids"]
        assert xy.shape == (SHORT, 27, 2) and visible.shape == (SHORT, 27)
        assert [lm["id"] for lm in lms] == ids.tolist()
        np.testing.assert_allclose([lm["xy"] for lm in lms], xy[0], atol=1e-3)
        roles = [lm["role"] for lm in lms]
        assert roles.count("tool_tip") == 1 and roles.count("tool_shaft") == 2
        clusters = {lm.get("cluster") for lm in lms if lm["role"] == "tissue"}
        assert clusters == {f"region_{r}" for r in range(4)}
        with np.load(folder / "truth.npz") as truth:
            tip = truth["tool_tip_image"]
            assert truth["rotation"].shape == (SHORT,)
            assert abs(float(truth["pace"])) <= 0.06
        np.testing.assert_allclose(xy[:, ids.tolist().index("tool_tip")], tip, atol=1e-9)
        images = sorted((folder / "images").glob("*.png"))
        masks = sorted((folder / "masks").glob("*.png"))
        assert len(images) == len(masks) == SHORT
        first = cv2.imread(str(images[0]))
        assert first.shape == (fs.HEIGHT, fs.WIDTH, 3)
        m = cv2.imread(str(masks[-1]), cv2.IMREAD_GRAYSCALE)
        assert set(np.unique(m).tolist()) == {0, 255}
        tip_px = tip[-1]
        d = tip_px - xy[-1, ids.tolist().index("tool_shaft_0")]
        behind = tip_px - 2.0 * d / np.linalg.norm(d)
        assert m[int(behind[1]), int(behind[0])] == 255


@pytest.mark.slow
def test_tt_viz_loads_the_sessions(folders):
    from tt_viz.io.session import load_session

    for folder in folders:
        s = load_session(folder)
        assert s.n_frames == SHORT and s.size == (fs.WIDTH, fs.HEIGHT)
        assert s.mask_paths is not None and len(s.mask_paths) == SHORT
        tracks = s.read_tracks()
        assert tracks.ids.tolist() == list(s.annotation.ids)
        first = next(iter(s.iter_frames()))
        rgb = cv2.cvtColor(cv2.imread(str(folder / "images" / "000000.png")), cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(first, rgb)


@pytest.mark.slow
def test_tt_viz_run_accepts_the_sessions(folders, tmp_path):
    exe = Path(sys.executable).parent / "tt-viz"
    cmd = [str(exe)] if exe.is_file() else [sys.executable, "-m", "tt_viz"]
    out = tmp_path / "run"
    proc = subprocess.run(
        [*cmd, "run", str(folders[0]), "--test", str(folders[1]), "--use-tracks", "--no-select",
         "--components", "3", "--out", str(out), "-q"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["test"]["frames_scored"] == SHORT
    assert 0 < metrics["test"]["position_px"] < 100
