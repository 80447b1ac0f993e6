"""Real-texture sequences: the ground truth must be right, checked by means the generator does
not use (pixel shifts, blob centroids, patch correlation, Lucas-Kanade)."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from tt_viz.synthetic import (
    BODY_POINTS,
    BUNDLED_FRAME,
    SHARED_CLIP,
    TOOL_LANDMARKS,
    WarpConfig,
    WarpedSequence,
    bundled_frame,
    instrument_configs,
    instrument_suite,
    load_real_frames,
    make_sequence,
    real_texture_suite,
    suite_configs,
)

T = 16
MOTION = WarpConfig(n_frames=T)
STILL = WarpConfig(
    n_frames=3, translation_px=0.0, rotation_deg=0.0, zoom_pct=0.0, base_zoom=1.0, deform_px=0.0
)


@pytest.fixture(scope="module")
def base() -> np.ndarray:
    return bundled_frame()


@pytest.fixture(scope="module")
def motion(base) -> WarpedSequence:
    return make_sequence(base, MOTION, seed=3, name="motion")


@pytest.fixture(scope="module")
def suite(base) -> dict[str, WarpedSequence]:
    return {s.name: s for s in real_texture_suite([base], n_frames=T, seed=1)}


def _pixel_centres(h: int, w: int, n: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    i, j = rng.integers(0, h, n), rng.integers(0, w, n)
    return i, j, np.stack([j + 0.5, i + 0.5], -1)


# ---------------------------------------------------------------------- data
def test_bundled_frame_loads():
    frame = bundled_frame()
    assert frame.shape == (512, 640, 3) and frame.dtype == np.uint8
    assert 40 < frame.mean() < 220
    assert BUNDLED_FRAME.stat().st_size < 120_000
    assert (BUNDLED_FRAME.parent / "README.md").is_file()
    frame[0, 0] = 0  # a copy: the cached frame stays intact
    assert np.array_equal(bundled_frame()[1:], frame[1:])


def test_shipped_clip_left_eye():
    # The clip ships in tt_viz/data (SHARED_CLIP is its former name), with its attribution.
    assert SHARED_CLIP.is_file() and SHARED_CLIP.parent == BUNDLED_FRAME.parent
    assert "Apache License" in (SHARED_CLIP.parent / "README.md").read_text(encoding="utf-8")
    frames = load_real_frames()
    assert frames.shape == (10, 512, 640, 3) and frames.dtype == np.uint8
    # The bundled frame is the clip's frame 0 (left eye), JPEG-compressed.
    diff = np.abs(frames[0].astype(int) - bundled_frame().astype(int))
    assert diff.mean() < 3.0


def test_load_real_frames_missing(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        load_real_frames(tmp_path / "nope.mp4")


# ---------------------------------------------------------------------- the warp
def test_newton_inversion_round_trip(motion):
    w = motion.warp
    back = w.backward(None, motion.points)  # (T, N, 2)
    assert np.abs(back - motion.base_xy).max() < 1e-6
    # And the other way round, for image points anywhere in the frame.
    rng = np.random.default_rng(0)
    p = rng.uniform([0, 0], [640, 512], (200, 2))
    for k in (0, T // 2, T - 1):
        assert np.abs(w.forward(k, w.backward(k, p)) - p).max() < 1e-6


def test_jacobian_matches_finite_differences(motion):
    w = motion.warp
    p = np.random.default_rng(1).uniform([50, 50], [590, 460], (20, 2))
    h = 1e-4
    for k in (1, T - 2):
        J = w.jacobian(k, p)
        for i, e in enumerate(np.eye(2)):
            fd = (w.backward(k, p + h * e) - w.backward(k, p - h * e)) / (2 * h)
            assert np.abs(J[:, :, i] - fd).max() < 1e-6


def test_remap_grid_is_backward_map_at_pixel_centres(motion):
    w = motion.warp
    i, j, centres = _pixel_centres(512, 640, 500, np.random.default_rng(2))
    for k in (0, T - 1):
        grid = w.remap_grid(k)
        assert np.abs(grid[i, j] - (w.backward(k, centres) - 0.5)).max() < 1e-3


def test_map_is_one_to_one(motion):
    w = motion.warp
    gx, gy = np.meshgrid(np.linspace(0, 640, 41), np.linspace(0, 512, 33))
    p = np.stack([gx.ravel(), gy.ravel()], -1)
    det = np.linalg.det(w.jacobian(None, np.broadcast_to(p, (T, *p.shape))))
    scale = 1.0 / np.linalg.det(w.similarity[:, :2, :2])
    assert (det > 0.4 * scale[:, None]).all()


def test_integer_translation_shifts_the_base(base):
    dx, dy = 7, -4
    seq = make_sequence(base, dataclasses.replace(STILL, offset_px=(dx, dy)), seed=0)
    m = 12
    for frame in seq.frames:
        assert np.array_equal(frame[m:-m, m:-m], base[m - dy : 512 - m - dy, m - dx : 640 - m - dx])
    assert np.allclose(seq.points, seq.base_xy + np.array([dx, dy]), atol=1e-9)
    assert np.array_equal(seq.query_xy, seq.points[0])


def test_blob_centres_follow_the_ground_truth():
    """Smooth blobs on a dark base: each rendered blob's centroid lands on its ground truth.

    Independent of the half-pixel convention inside the generator: a blob drawn centred on the
    corner-convention point c must reappear centred on the forward map of c.
    """
    h, w = 512, 640
    gx, gy = np.meshgrid(np.linspace(110, 530, 6), np.linspace(100, 410, 4))
    centres = np.stack([gx.ravel(), gy.ravel()], -1) + np.random.default_rng(4).uniform(-5, 5, 2)
    x, y = np.arange(w) + 0.5, np.arange(h) + 0.5
    img = np.zeros((h, w), np.float64)
    for cx, cy in centres:
        img += 200.0 * np.outer(
            np.exp(-0.5 * ((y - cy) / 3.0) ** 2), np.exp(-0.5 * ((x - cx) / 3.0) ** 2)
        )
    base = np.repeat(np.round(img + 20.0).astype(np.uint8)[..., None], 3, axis=2)
    cfg = dataclasses.replace(MOTION, rotation_deg=8.0, zoom_pct=10.0, deform_px=12.0)
    seq = make_sequence(base, cfg, n_points=4, seed=5)
    truth = seq.warp.forward(None, centres)
    r = 10
    errors = []
    for k in range(T):
        grey = seq.frames[k, ..., 0].astype(np.float64) - 20.0
        for cx, cy in truth[k]:
            i0, j0 = int(cy) - r, int(cx) - r
            patch = np.clip(grey[i0 : i0 + 2 * r + 1, j0 : j0 + 2 * r + 1], 0.0, None)
            yy, xx = np.mgrid[i0 : i0 + 2 * r + 1, j0 : j0 + 2 * r + 1] + 0.5
            errors.append(
                np.hypot(
                    (patch * xx).sum() / patch.sum() - cx, (patch * yy).sum() / patch.sum() - cy
                )
            )
    assert np.max(errors) < 0.1
    assert np.median(errors) < 0.03


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


def test_patches_match_the_base(base):
    """A small patch at each point's ground truth looks like the base patch at its base point.

    No base zoom here (the warp then differs from a translation only by a few percent of zoom,
    a few degrees and the deformation), and the same patch 2 px off the truth matches worse.
    """
    seq = make_sequence(base, dataclasses.replace(MOTION, base_zoom=1.0), seed=3)
    ref = cv2.cvtColor(base, cv2.COLOR_RGB2GRAY).astype(np.float32)
    scores, off = [], []
    for k in range(0, T, 3):
        grey = cv2.cvtColor(seq.frames[k], cv2.COLOR_RGB2GRAY).astype(np.float32)
        for p, u in zip(seq.points[k] - 0.5, seq.base_xy - 0.5, strict=True):  # pixel indices
            b = cv2.getRectSubPix(ref, (11, 11), (float(u[0]), float(u[1])))
            a = cv2.getRectSubPix(grey, (11, 11), (float(p[0]), float(p[1])))
            scores.append(_ncc(a, b))
            a = cv2.getRectSubPix(grey, (11, 11), (float(p[0] + 2.0), float(p[1])))
            off.append(_ncc(a, b))
    assert np.median(scores) > 0.95
    assert np.percentile(scores, 10) > 0.9
    assert (np.array(scores) > np.array(off)).mean() > 0.95


def test_lucas_kanade_agrees_to_subpixel(motion):
    """LK from frame 0, started 1-2 px off the truth, converges onto the ground truth."""
    grey = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in motion.frames]
    rng = np.random.default_rng(6)
    p0 = (motion.points[0] - 0.5).astype(np.float32)  # OpenCV counts from pixel centres
    errors = []
    for k in range(1, T):
        guess = (motion.points[k] - 0.5 + rng.uniform(-1.5, 1.5, motion.points[k].shape)).astype(
            np.float32
        )
        p1, status, _ = cv2.calcOpticalFlowPyrLK(
            grey[0],
            grey[k],
            p0.copy(),
            guess,
            winSize=(21, 21),
            maxLevel=1,
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-3),
        )
        ok = status.ravel() == 1
        errors.append(np.linalg.norm(p1[ok] + 0.5 - motion.points[k][ok], axis=-1))
    errors = np.concatenate(errors)
    assert np.median(errors) < 0.2
    assert errors.size > 0.9 * (T - 1) * motion.points.shape[1]


# ---------------------------------------------------------------------- points and visibility
def test_points_are_textured_inside_and_off_the_base_highlights(motion):
    pts = motion.points
    assert pts.shape == (T, 30, 2) and motion.visible.shape == (T, 30)
    assert motion.visible.all() and not motion.masks.any()
    assert (pts >= 12).all() and (pts[..., 0] <= 628).all() and (pts[..., 1] <= 500).all()
    hsv = cv2.cvtColor(motion.base, cv2.COLOR_RGB2HSV)
    ij = np.floor(motion.base_xy).astype(int)
    v, s = hsv[ij[:, 1], ij[:, 0], 2], hsv[ij[:, 1], ij[:, 0], 1]
    assert not ((v >= 230) & (s <= 70)).any()
    gaps = np.linalg.norm(motion.base_xy[:, None] - motion.base_xy[None], axis=-1)
    assert gaps[~np.eye(30, dtype=bool)].min() > 20.0  # spread out


@pytest.mark.slow
def test_tool_mask_and_occlusion(suite, base):
    seq = suite["tool"]
    assert seq.masks.any(axis=(1, 2)).all()  # the tool is in every frame
    assert seq.visible[0].all()  # every query point is visible
    hidden = ~seq.visible
    assert hidden.any(axis=0).sum() >= 2  # some points are occluded for a while
    # Visibility is exactly "not under the mask" (every point stays inside the image).
    ij = np.floor(seq.points).astype(int)
    under = seq.masks[np.arange(T)[:, None], ij[..., 1], ij[..., 0]]
    assert np.array_equal(hidden, under)
    # The tool's pixels differ from the same scene without the tool; far from it nothing does.
    plain = make_sequence(seq.base, dataclasses.replace(seq.config, tool=False), seed=seq.seed)
    for k in (0, T // 2):
        diff = np.abs(seq.frames[k].astype(int) - plain.frames[k].astype(int)).max(axis=-1)
        assert diff[seq.masks[k]].mean() > 30
        near = cv2.dilate(seq.masks[k].astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
        assert (diff[~near] == 0).all()


def test_tool_pose_is_where_the_tool_is_drawn(suite):
    """The tool tip and angle agree with the exact mask: it ends about 3 px past the tip, and its
    44 px shaft is centred on the line through the tip at the tool angle."""
    seq = suite["tool"]
    h, w = seq.masks.shape[1:]
    d = np.stack([np.cos(seq.tool_angle), np.sin(seq.tool_angle)], -1)
    n = np.stack([-d[:, 1], d[:, 0]], -1)
    t = np.arange(-10.0, 10.0, 0.25)
    b = np.arange(-40.0, 40.0, 0.25)
    for k in range(0, T, 3):
        mask, tip = seq.masks[k], seq.tool_xy[k]
        along = np.floor(tip + t[:, None] * d[k]).astype(int)
        assert 1.5 <= t[mask[along[:, 1], along[:, 0]]].max() <= 4.0
        checked = 0
        for a in np.arange(60.0, 131.0, 10.0):
            p = tip - a * d[k] + b[:, None] * n[k]
            if not ((p >= 0).all() and (p[:, 0] < w).all() and (p[:, 1] < h).all()):
                continue
            px = np.floor(p).astype(int)
            inside = b[mask[px[:, 1], px[:, 0]]]
            assert abs(0.5 * (inside.min() + inside.max())) < 0.75, (k, a)
            assert abs(inside.max() - inside.min() - 44.0) < 1.5, (k, a)
            checked += 1
        assert checked >= 3


@pytest.mark.slow
@pytest.mark.parametrize("name", ["motion", "illumination", "highlights", "blur_haze"])
def test_only_the_tool_hides_points(suite, name):
    seq = suite[name]
    assert seq.visible.all()
    assert not seq.masks.any()
    assert np.isnan(seq.tool_xy).all()


@pytest.mark.slow
def test_illumination_changes_globally_and_locally(base):
    cfg = suite_configs(60)["illumination"]
    lit = make_sequence(base, cfg, seed=1)
    dark = dataclasses.replace(cfg, gain_pct=0.0, bias=0.0, light=0.0, vignette=0.0)
    ref = make_sequence(base, dark, seed=1)
    assert np.array_equal(ref.points, lit.points) and lit.visible.all()
    # Globally: the mean brightness relative to the unlit render changes over the clip.
    ratio = lit.frames.mean(axis=(1, 2, 3)) / ref.frames.mean(axis=(1, 2, 3))
    assert ratio.max() - ratio.min() > 0.15
    # Locally: the ratio image of one frame varies across the image, and its bright part moves.
    r = (lit.frames.mean(-1) + 1.0) / (ref.frames.mean(-1) + 1.0)  # (T, H, W)
    assert (np.percentile(r, 90, axis=(1, 2)) - np.percentile(r, 10, axis=(1, 2))).min() > 0.1
    brightest = [np.unravel_index(np.argmax(cv2.blur(f, (61, 61))), f.shape) for f in r[::20]]
    assert len(set(brightest)) == len(brightest)


@pytest.mark.slow
def test_highlights_are_saturated_and_move_with_the_light(suite):
    seq = suite["highlights"]
    plain = make_sequence(seq.base, dataclasses.replace(seq.config, highlights=0), seed=seq.seed)
    assert np.array_equal(plain.points, seq.points)
    K = seq.highlight_xy.shape[1]
    assert K == 10
    saturated = 0
    for k in range(T):
        bright = seq.frames[k].min(axis=-1) >= 250  # white: saturated and low saturation
        new = bright & ~(plain.frames[k].min(axis=-1) >= 250)
        ij = np.argwhere(new)
        if ij.size:
            # Every new saturated pixel lies near a highlight centre.
            d = np.linalg.norm((ij[:, None, ::-1] + 0.5) - seq.highlight_xy[k][None], axis=-1)
            assert d.min(axis=1).max() < 12.0
        saturated += new.sum()
    assert saturated > 50
    # Highlights do not ride on the tissue: the tissue point under each one in frame 0 goes
    # elsewhere.
    w = seq.warp
    u0 = w.backward(0, seq.highlight_xy[0])
    carried = w.forward(None, u0)
    apart = np.linalg.norm(carried - seq.highlight_xy, axis=-1).max(axis=0)
    assert (apart > 5.0).mean() > 0.7


@pytest.mark.slow
def test_blur_and_haze_soften_the_frames(suite):
    seq = suite["blur_haze"]
    ref = make_sequence(
        seq.base,
        dataclasses.replace(seq.config, blur_sigma=0.0, motion_blur=0.0, haze=0.0),
        seed=seq.seed,
    )

    def sharp(f):
        return cv2.Laplacian(cv2.cvtColor(f, cv2.COLOR_RGB2GRAY), cv2.CV_64F).var()

    ratio = np.array([sharp(a) / sharp(b) for a, b in zip(seq.frames, ref.frames, strict=True)])
    assert ratio.max() <= 1.0 and ratio.min() < 0.5
    contrast = seq.frames.std(axis=(1, 2, 3)) / ref.frames.std(axis=(1, 2, 3))
    assert contrast.max() < 1.0


# ---------------------------------------------------------------------- the suite
@pytest.mark.slow
def test_suite_sequences(suite):
    assert list(suite) == [
        "motion",
        "illumination",
        "highlights",
        "blur_haze",
        "tool",
        "all",
        "deformation",
    ]
    assert suite["deformation"].visible.all()
    for seq in suite.values():
        assert seq.frames.shape == (T, 512, 640, 3) and seq.frames.dtype == np.uint8
        assert seq.masks.shape == (T, 512, 640) and seq.masks.dtype == bool
        assert seq.points.shape == (T, 30, 2)
        assert np.array_equal(seq.query_xy, seq.points[0])
        assert seq.config == suite_configs(T)[seq.name]
    assert (~suite["all"].visible).any()


@pytest.mark.slow
def test_suite_subset_is_the_same_as_in_the_whole_suite(suite, base):
    (tool,) = real_texture_suite([base], n_frames=T, seed=1, names=["tool"])
    assert np.array_equal(tool.frames, suite["tool"].frames)
    with pytest.raises(ValueError, match="Unknown"):
        real_texture_suite([base], names=["nope"])


@pytest.mark.slow
def test_suite_motion_is_endoscopic():
    speed = {}
    for name in ("motion", "all"):
        seq = make_sequence(bundled_frame(), suite_configs(60)[name], seed=0)
        speed[name] = np.linalg.norm(np.diff(seq.points, axis=0), axis=-1)
    assert 1.0 < np.median(speed["motion"]) < 5.0 and speed["motion"].max() < 10.0
    assert np.median(speed["all"]) > np.median(speed["motion"]) and speed["all"].max() < 15.0


def test_deterministic_per_seed(base):
    cfg = dataclasses.replace(suite_configs(6)["all"])
    a, b = make_sequence(base, cfg, seed=2), make_sequence(base, cfg, seed=2)
    c = make_sequence(base, cfg, seed=3)
    assert np.array_equal(a.frames, b.frames) and np.array_equal(a.points, b.points)
    assert not np.array_equal(a.frames, c.frames)


# ---------------------------------------------------------------------- instruments
@pytest.fixture(scope="module")
def instruments(base) -> dict[str, WarpedSequence]:
    return {s.name: s for s in instrument_suite([base], n_frames=T, seed=1)}


def test_points_on_an_instrument_are_on_its_mask(instruments):
    """Points fixed on an instrument (its tool landmarks and body points) lie on the tool's
    mask in every frame where they are inside the image, and move with it rigidly."""
    seq = instruments["two_tools"]
    assert len(seq.instruments) == 2
    offsets = TOOL_LANDMARKS + BODY_POINTS
    for i, inst in enumerate(seq.instruments):
        pts, vis = seq.on_instrument(i, offsets)
        assert pts.shape == (T, len(offsets), 2) and vis.shape == (T, len(offsets))
        ij = np.clip(np.floor(pts).astype(int), 0, [639, 511])
        # The tip sits at the jaws' end (within 3 px of the outline); the others well inside.
        own = np.stack([inst.alpha(k, seq.size) for k in range(T)]) >= 128
        on = own[np.arange(T)[:, None], ij[..., 1], ij[..., 0]]
        assert on[:, 1:][vis[:, 1:]].all()
        assert seq.masks[np.arange(T)[:, None], ij[..., 1], ij[..., 0]][vis].all()
        # Rigid: the distances between the points do not change.
        d = np.linalg.norm(pts[:, :, None] - pts[:, None], axis=-1)
        np.testing.assert_allclose(d, np.broadcast_to(d[0], d.shape), atol=1e-9)
    # The tool's own track is instrument 0's tip; the second instrument is narrower.
    np.testing.assert_allclose(seq.on_instrument(0, [(0.0, 0.0)])[0][:, 0], seq.tool_xy)
    assert seq.instruments[1].width < seq.instruments[0].width
    # Where the first instrument crosses in front of the second, the second's points are hidden.
    pts, vis = seq.on_instrument(1, offsets)
    ij = np.clip(np.floor(pts).astype(int), 0, [639, 511])
    front = np.stack([seq.instruments[0].alpha(k, seq.size) for k in range(T)]) >= 128
    inside = (pts >= 0).all(-1) & (pts[..., 0] < 640) & (pts[..., 1] < 512)
    np.testing.assert_array_equal(
        vis, inside & ~front[np.arange(T)[:, None], ij[..., 1], ij[..., 0]]
    )


def test_instrument_sequences(instruments, suite):
    assert list(instruments) == ["fast_tool", "two_tools", "sweep"]
    for seq in instruments.values():
        assert seq.config == instrument_configs(T)[seq.name]
    # fast_tool's instrument moves about twice as fast as the suite's tool.
    speed = {
        name: np.median(np.linalg.norm(np.diff(seq.tool_xy, axis=0), axis=-1))
        for name, seq in (("tool", suite["tool"]), ("fast", instruments["fast_tool"]))
    }
    assert speed["fast"] > 1.6 * speed["tool"]
    # sweep: the instrument is out of view at the start and for the last third of the frames,
    # and covers tissue points in between, which come out from under it again.
    sweep = instruments["sweep"]
    assert sweep.n_frames == (3 * T) // 2
    shown = sweep.masks.any(axis=(1, 2))
    assert not shown[0] and shown[sweep.n_frames // 3] and not shown[-sweep.n_frames // 4 :].any()
    hidden = ~sweep.visible
    assert hidden.any(axis=0).sum() >= 2 and sweep.visible[-1].all()
    assert np.isfinite(sweep.tool_xy).all()
    # The instruments' configs keep the suite's sequences as they were (no second tool there).
    assert all(len(s.instruments) == (1 if s.config.tool else 0) for s in suite.values())


def test_bad_input(base):
    with pytest.raises(ValueError, match="tool_path"):
        WarpConfig(tool_path="zigzag")
    with pytest.raises(ValueError, match="tool_speed"):
        WarpConfig(tool_speed=0.0)
    with pytest.raises(ValueError, match="Unknown"):
        instrument_suite([base], names=["nope"])
    with pytest.raises(ValueError, match="haze"):
        WarpConfig(haze=1.0)
    with pytest.raises(ValueError, match="uint8"):
        make_sequence(base.astype(np.float32), MOTION)
    with pytest.raises(ValueError, match="seed"):
        make_sequence(base, MOTION, seed=-1)
    with pytest.raises(RuntimeError, match="textured points"):
        make_sequence(base, MOTION, n_points=5000)
