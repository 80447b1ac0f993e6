"""Synthetic scenes: the ground truth must be exact and must agree with the rendered frames."""

from __future__ import annotations

import dataclasses
import itertools

import cv2
import numpy as np
import pytest
from tool_outline import tool_outline

from tt_viz.geometry.se2 import apply_transform, invert, wrap_angle
from tt_viz.io.session import load_session
from tt_viz.synthetic import (
    SceneConfig,
    SyntheticSession,
    Variation,
    make_demonstrations,
    make_session,
    write_session,
)

SHORT = SceneConfig(n_frames=20)
CLEAN = SceneConfig(n_frames=20, noise_sigma=0.0, flicker=0.0, vignette=0.0)
EX, EY = np.array([1.0, 0.0]), np.array([0.0, 1.0])


@pytest.fixture(scope="module")
def session() -> SyntheticSession:
    return make_session(7, config=SHORT)


@pytest.fixture(scope="module")
def clean() -> SyntheticSession:
    return make_session(7, config=CLEAN)


@pytest.fixture(scope="module")
def demos() -> list[SyntheticSession]:
    return make_demonstrations(4, n_frames=40, seed=0)


def _tissue(s: SyntheticSession) -> np.ndarray:
    return s.annotation.indices("tissue")


def _rotation(G: np.ndarray) -> np.ndarray:
    return np.arctan2(G[..., 1, 0], G[..., 0, 0])


def _fit_similarity(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Least-squares similarity (3, 3) mapping points src (N, 2) onto dst (N, 2)."""
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - ms, dst - md
    za, zb = a[:, 0] + 1j * a[:, 1], b[:, 0] + 1j * b[:, 1]
    z = (np.conj(za) * zb).sum() / (np.abs(za) ** 2).sum()
    T = np.eye(3)
    T[0, 0] = T[1, 1] = z.real
    T[1, 0], T[0, 1] = z.imag, -z.imag
    T[:2, 2] = md - T[:2, :2] @ ms
    return T


def _sample(img: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear samples of a grey image at points (..., 2) given in pixel-corner coordinates."""
    m = (np.asarray(xy, np.float32) - 0.5).reshape(1, -1, 2)
    out = cv2.remap(img.astype(np.float32), m, None, cv2.INTER_LINEAR, cv2.BORDER_REFLECT_101)
    return out.reshape(xy.shape[:-1])


@pytest.mark.slow
def test_deterministic_from_seed(session: SyntheticSession) -> None:
    again = make_session(7, config=SHORT)
    assert again.annotation == session.annotation
    np.testing.assert_array_equal(again.tracks.xy, session.tracks.xy)
    np.testing.assert_array_equal(again.tracks.visible, session.tracks.visible)
    np.testing.assert_array_equal(again.tissue_transform, session.tissue_transform)
    for a, b in zip(again.render(5), session.render(5), strict=True):
        np.testing.assert_array_equal(a, b)
    other = make_session(8, config=SHORT)
    assert np.abs(other.tracks.xy - session.tracks.xy).max() > 1.0
    assert not np.array_equal(other.render(5)[0], session.render(5)[0])


def test_realism_knobs_leave_geometry_alone(session: SyntheticSession, clean) -> None:
    np.testing.assert_array_equal(clean.tracks.xy, session.tracks.xy)
    np.testing.assert_array_equal(clean.tracks.visible, session.tracks.visible)
    shiny = make_session(7, config=dataclasses.replace(SHORT, specular=1.0))
    np.testing.assert_array_equal(shiny.tracks.xy, session.tracks.xy)
    img, mask = shiny.render(3)
    np.testing.assert_array_equal(mask, session.render(3)[1])
    assert (img.min(axis=-1) >= 250).sum() > (session.render(3)[0].min(axis=-1) >= 250).sum()
    # Noise and flicker: the noisy frame differs from the clean one by a few grey levels.
    diff = session.render(3)[0].astype(float) - clean.render(3)[0].astype(float)
    assert 1.0 < np.abs(diff).mean() < 25.0


def test_annotation_is_frame_zero_of_tracks(session: SyntheticSession) -> None:
    ann, tracks, cfg = session.annotation, session.tracks, session.config
    np.testing.assert_array_equal(tracks.ids, ann.ids)
    np.testing.assert_array_equal(tracks.xy[0], ann.xy)
    assert tracks.xy.shape == (cfg.n_frames, len(ann.landmarks), 2)
    assert tracks.visible[0].all(), "every landmark is visible on the annotated frame"
    ann.validate(image_size=cfg.size)
    tissue = [lm for lm in ann.landmarks if lm.role == "tissue"]
    assert len(tissue) == cfg.n_regions * cfg.points_per_region
    for lm in tissue:
        r, i = lm.id.split("_")[1:]
        assert lm.cluster == f"region_{r}" and 0 <= int(i) < cfg.points_per_region
    assert {lm.cluster for lm in tissue} == {f"region_{r}" for r in range(cfg.n_regions)}
    assert [lm.id for lm in ann.landmarks if lm.role != "tissue"] == [
        "tool_tip",
        "tool_shaft_0",
        "tool_shaft_1",
    ]


def test_landmark_positions_invert_the_render_map(session: SyntheticSession) -> None:
    idx = _tissue(session)
    for k in range(session.n_frames):
        back = session.image_to_tissue(k, session.tracks.xy[k, idx])
        assert np.abs(back - session.tissue_xy_tissue).max() < 1e-6
    rng = np.random.default_rng(0)
    pixels = rng.uniform([0, 0], session.size, (200, 2))
    for k in (0, 11, 19):
        there = session.image_to_tissue(k, pixels)
        assert np.abs(session.tissue_to_image(k, there) - pixels).max() < 1e-6


def test_dense_render_map_equals_the_backward_map(session: SyntheticSession) -> None:
    rng = np.random.default_rng(1)
    w, h = session.size
    cols, rows = rng.integers(0, w, 300), rng.integers(0, h, 300)
    centres = np.stack([cols + 0.5, rows + 0.5], -1)
    for k in (0, 9, 19):
        dense = session.render_map(k)[rows, cols].astype(np.float64) + 0.5
        np.testing.assert_allclose(dense, session.image_to_tissue(k, centres), atol=2e-3)


def test_deformation_is_a_few_smooth_pixels(session: SyntheticSession) -> None:
    rng = np.random.default_rng(2)
    p = rng.uniform([0, 0], session.size, (500, 2))
    sizes = []
    for k in range(session.n_frames):
        rigid = apply_transform(invert(session.tissue_transform[k]), p)
        d = session.image_to_tissue(k, p) - rigid
        sizes.append(np.linalg.norm(d, axis=-1).max())
        step = session.image_to_tissue(k, p + EX) - session.image_to_tissue(k, p)
        step_rigid = apply_transform(invert(session.tissue_transform[k]), p + EX) - rigid
        assert np.abs(step - step_rigid).max() < 0.15  # small gradient: the map stays invertible
    assert 0.5 < max(sizes) <= session.config.deform_px + 1e-9


def test_landmarks_move_with_the_rendered_tissue(clean: SyntheticSession) -> None:
    """Patches of the rendered frame around a tracked point show the texture around that point.

    The texture patch is laid out with the local linearisation of the forward map alone, so this
    checks the rendering against the landmark positions, not the render map against itself.
    """
    tex = cv2.cvtColor(clean.texture, cv2.COLOR_RGB2GRAY)
    idx = _tissue(clean)
    o = np.stack(np.meshgrid(np.arange(-5.0, 6.0), np.arange(-5.0, 6.0)), -1).reshape(-1, 2)
    for k in (0, 10, 19):
        img, mask = clean.render(k)
        grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        far = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 5)
        good, shifted = [], []
        for u, x in zip(clean.tissue_xy_tissue, clean.tracks.xy[k, idx], strict=True):
            if far[int(x[1]), int(x[0])] < 12.0:
                continue
            h = 1e-4
            J = np.stack(
                [
                    clean.tissue_to_image(k, u + h * e) - clean.tissue_to_image(k, u - h * e)
                    for e in (EX, EY)
                ],
                -1,
            ) / (2 * h)
            uv = u + o @ np.linalg.inv(J).T
            rendered = _sample(grey, x + o)
            good.append(np.abs(rendered - _sample(tex, uv)).mean())
            shifted.append(np.abs(rendered - _sample(tex, uv + 2.0 * EX)).mean())
        assert len(good) >= 20
        assert np.median(good) < 1.5
        assert np.median(shifted) > 3.0 * np.median(good)


def test_visibility_is_the_mask_at_the_landmark(session: SyntheticSession) -> None:
    idx = _tissue(session)
    tool = np.setdiff1d(np.arange(len(session.annotation.landmarks)), idx)
    for k, (img, mask) in enumerate(session.iter_frames()):
        assert img.shape == (session.config.height, session.config.width, 3)
        assert img.dtype == np.uint8 and mask.dtype == np.bool_
        np.testing.assert_array_equal(mask, session.tool_mask(k))
        px = np.floor(session.tracks.xy[k, idx]).astype(int)
        np.testing.assert_array_equal(session.tracks.visible[k, idx], ~mask[px[:, 1], px[:, 0]])
        assert session.tracks.visible[k, tool].all()


def test_visibility_matches_the_rendered_pixels(clean: SyntheticSession) -> None:
    """A visible tissue point away from the tool's edge shows the bare tissue in the rendered
    frame; a hidden one well inside the tool shows the tool (far from the tissue's colour)."""
    idx = _tissue(clean)
    hidden_diffs = []
    for k in range(0, clean.n_frames, 3):
        img, mask = clean.render(k)
        tissue = clean.render_tissue(k)
        m8 = mask.astype(np.uint8)
        near = cv2.dilate(m8, np.ones((5, 5), np.uint8)) > 0
        core = cv2.erode(m8, np.ones((5, 5), np.uint8)) > 0
        px = np.floor(clean.tracks.xy[k, idx]).astype(int)
        seen = clean.tracks.visible[k, idx]
        a, b = img[px[:, 1], px[:, 0]], tissue[px[:, 1], px[:, 0]]
        away = seen & ~near[px[:, 1], px[:, 0]]
        assert away.sum() >= 0.8 * len(idx)
        np.testing.assert_array_equal(a[away], b[away])
        deep = ~seen & core[px[:, 1], px[:, 0]]
        hidden_diffs.extend(np.abs(a[deep].astype(int) - b[deep].astype(int)).max(axis=-1))
    assert len(hidden_diffs) >= 3 and min(hidden_diffs) > 40


def test_landmarks_lie_in_their_regions_on_texture(session: SyntheticSession) -> None:
    """Each region's landmarks lie within its blob (30 px) around its centre, their mean on the
    centre, and on textured spots (high Shi-Tomasi score on the texture)."""
    P = session.config.points_per_region
    u = session.tissue_xy_tissue.reshape(-1, P, 2)
    centres = session.region_centres_tissue
    assert np.linalg.norm(u - centres[:, None], axis=-1).max() <= 30.0
    assert np.linalg.norm(u.mean(axis=1) - centres, axis=-1).max() < 1.0
    grey = cv2.cvtColor(session.texture, cv2.COLOR_RGB2GRAY).astype(np.float32)
    score = cv2.cornerMinEigenVal(grey, blockSize=7, ksize=3)
    ix = session.tissue_xy_tissue.astype(int)
    at = score[ix[:, 1], ix[:, 0]]
    assert (score < np.median(at)).mean() > 0.65  # most of the texture is less textured
    # And the tracked points are those tissue points in the image (frame 0).
    back = session.image_to_tissue(0, session.annotation.xy[_tissue(session)])
    assert np.abs(back - session.tissue_xy_tissue).max() < 1e-6


def test_masks_from_iter_masks(session: SyntheticSession) -> None:
    masks = list(session.iter_masks())
    assert len(masks) == session.n_frames
    np.testing.assert_array_equal(masks[4], session.render(4)[1])


def test_tool_pose_is_where_the_tool_is_drawn(session: SyntheticSession) -> None:
    """The tool pose and the tool landmarks agree with the rendered mask: the jaws end about 3 px
    past the tip, and the shaft (44 px wide) is centred on the line through the tip at the tool
    angle, for the pose and for the landmarks' own tip and shaft direction alike."""
    ids = session.tracks.ids.tolist()
    xy = session.tracks.xy
    tip = xy[:, ids.index("tool_tip")]
    shaft = xy[:, [ids.index("tool_shaft_0"), ids.index("tool_shaft_1")]]
    d = tip - shaft.mean(axis=1)
    angle = np.arctan2(d[:, 1], d[:, 0])
    for k in range(0, session.n_frames, 3):
        mask = session.render(k)[1]
        for p, a in ((session.tool_xy[k], session.tool_angle[k]), (tip[k], angle[k])):
            far, offsets, widths = tool_outline(mask, p, a)
            assert 1.5 <= far <= 4.0, (k, far)
            assert len(offsets) >= 3 and np.abs(offsets).max() < 0.75, (k, offsets)
            assert np.abs(widths - 44.0).max() < 1.5, (k, widths)
    # The tool is rigid: its landmarks keep their distances whatever the tissue scale.
    np.testing.assert_allclose(np.linalg.norm(shaft[:, 0] - tip, axis=-1), 60.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(shaft[:, 1] - tip, axis=-1), 120.0, atol=1e-9)


def test_mask_contains_the_tool_landmarks(session: SyntheticSession) -> None:
    tool = [i for i, lm in enumerate(session.annotation.landmarks) if lm.role != "tissue"]
    for k in range(session.n_frames):
        mask = session.tool_mask(k)
        px = np.floor(session.tracks.xy[k, tool]).astype(int)
        assert mask[px[:, 1], px[:, 0]].all()
        assert 0.02 < mask.mean() < 0.4


def test_the_tool_occludes_tissue_landmarks(demos: list[SyntheticSession]) -> None:
    for s in demos:
        hidden = ~s.tracks.visible[:, _tissue(s)]
        assert not hidden[0].any()
        assert hidden.sum() >= 5, f"{s.name}: the tool never covers a tissue landmark"


def test_tool_pose_in_tissue_coordinates(session: SyntheticSession) -> None:
    """The tool pose in tissue coordinates, carried by the similarity fitted to the tissue
    landmarks' tracks (the tissue as an observer sees it, deformation included), lands on the
    tool pose in the image within the deformation's few pixels."""
    idx = _tissue(session)
    for k in range(session.n_frames):
        F = _fit_similarity(session.tissue_xy_tissue, session.tracks.xy[k, idx])
        there = apply_transform(F, session.tool_xy_tissue[k][None])[0]
        assert np.linalg.norm(there - session.tool_xy[k]) < 3.0, k
        rel = wrap_angle(session.tool_angle[k] - _rotation(F))
        assert np.rad2deg(abs(wrap_angle(rel - session.tool_angle_tissue[k]))) < 1.0, k
    # The relative angle varies smoothly by some tens of degrees over the stroke.
    span = np.rad2deg(np.ptp(np.unwrap(session.tool_angle_tissue)))
    assert 10.0 < span < 40.0
    assert np.rad2deg(np.abs(np.diff(np.unwrap(session.tool_angle_tissue)))).max() < 5.0


def test_sessions_share_the_task_not_the_image_path(demos: list[SyntheticSession]) -> None:
    for a, b in itertools.combinations(demos, 2):
        image = np.linalg.norm(a.tool_xy - b.tool_xy, axis=-1)
        tissue = np.linalg.norm(a.tool_xy_tissue - b.tool_xy_tissue, axis=-1)
        assert image.mean() > 15.0, (a.name, b.name, image.mean())
        assert tissue.mean() < 8.0 and tissue.max() < 16.0, (a.name, b.name, tissue.max())
        assert np.abs(a.region_centres_tissue - b.region_centres_tissue).max() < 7.0
        angle = np.abs(wrap_angle(a.tool_angle_tissue - b.tool_angle_tissue))
        assert np.rad2deg(angle).max() < 6.0
    spread = np.ptp(np.stack([s.tool_xy for s in demos]), axis=0)
    assert np.linalg.norm(spread, axis=-1).max() > 50.0
    assert len({s.name for s in demos}) == len(demos)
    assert len({s.seed for s in demos}) == len(demos)


def test_tissue_motion_ranges(demos: list[SyntheticSession]) -> None:
    for s in demos:
        G = s.tissue_transform
        scale = np.sqrt(np.linalg.det(G[:, :2, :2]))
        assert 0.9 - 1e-12 <= scale.min() and scale.max() <= 1.1 + 1e-12
        rot = np.rad2deg(np.unwrap(_rotation(G)))
        assert np.abs(rot).max() < 30.0
        assert np.abs(np.diff(rot)).max() < 3.0  # smooth in time
        centre = apply_transform(G, s.region_centres_tissue.mean(axis=0)[None, None])[:, 0]
        step = np.linalg.norm(np.diff(centre, axis=0), axis=-1)
        assert step.max() < 8.0  # px per frame at 40 frames


def test_time_warp_is_small_and_monotone(demos: list[SyntheticSession]) -> None:
    for s in demos:
        t = np.linspace(0.0, 1.0, s.n_frames)
        tau = s.stroke_time
        assert tau[0] == 0.0 and abs(tau[-1] - 1.0) < 1e-12
        assert (np.diff(tau) > 0).all()
        assert np.abs(tau - t).max() <= 0.02 + 1e-12
    assert max(np.abs(s.stroke_time - demos[0].stroke_time).max() for s in demos) > 1e-3


def test_regions_are_compact_and_laid_out_along_a_line(session: SyntheticSession) -> None:
    ann = session.annotation
    clusters = np.array([c or "" for c in ann.clusters])
    means = []
    for r in range(session.config.n_regions):
        pts = ann.xy[clusters == f"region_{r}"]
        means.append(pts.mean(axis=0))
        assert np.linalg.norm(pts - pts.mean(axis=0), axis=-1).max() < 40.0
    ev = np.linalg.eigvalsh(np.cov(np.array(means).T))
    assert ev[1] > 10.0 * ev[0], "the PCA of region means must have a clear first axis"


def test_all_tracked_points_inside_the_image(demos: list[SyntheticSession], session) -> None:
    for s in [*demos, session]:
        w, h = s.size
        xy = s.tracks.xy
        assert (xy >= 0.0).all() and (xy[..., 0] < w).all() and (xy[..., 1] < h).all()


def test_texture_is_trackable_by_lk(clean: SyntheticSession) -> None:
    idx = _tissue(clean)
    a = cv2.cvtColor(clean.render(0)[0], cv2.COLOR_RGB2GRAY)
    b = cv2.cvtColor(clean.render(1)[0], cv2.COLOR_RGB2GRAY)
    p0 = clean.tracks.xy[0, idx].astype(np.float32)[:, None]
    p1, status, _ = cv2.calcOpticalFlowPyrLK(a, b, p0 - 0.5, None, winSize=(21, 21), maxLevel=3)
    ok = clean.tracks.visible[1, idx] & status[:, 0].astype(bool)
    err = np.linalg.norm(p1[:, 0] + 0.5 - clean.tracks.xy[1, idx], axis=-1)[ok]
    assert ok.sum() >= 0.8 * len(idx)
    assert np.median(err) < 0.1


@pytest.mark.slow
@pytest.mark.parametrize(
    ("layout", "image_format", "image_name", "mask_name"),
    [
        ("endonerf", "png", "frame-000000.color.png", "frame-000000.mask.png"),
        ("plain", "jpg", "000000.jpg", "000000.png"),
    ],
)
def test_write_session_reads_back(tmp_path, layout, image_format, image_name, mask_name) -> None:
    s = make_session(11, config=SceneConfig(n_frames=8))
    folder = write_session(s, tmp_path / s.name, layout=layout, image_format=image_format)
    assert folder == tmp_path / s.name
    assert (folder / "images" / image_name).is_file()
    assert (folder / "masks" / mask_name).is_file()
    loaded = load_session(folder)
    assert loaded.n_frames == s.n_frames and loaded.size == s.size
    assert loaded.mask_paths is not None and loaded.annotation == s.annotation
    frames = list(loaded.iter_frames())
    masks = list(loaded.iter_masks())
    for k in (0, 5):
        img, mask = s.render(k)
        np.testing.assert_array_equal(masks[k], mask)
        diff = np.abs(frames[k].astype(int) - img.astype(int))
        if image_format == "png":
            assert diff.max() == 0
        else:
            assert diff.mean() < 3.0
    tracks = loaded.read_tracks()
    np.testing.assert_array_equal(tracks.xy, s.tracks.xy)
    np.testing.assert_array_equal(tracks.visible, s.tracks.visible)
    with np.load(folder / "ground_truth.npz") as gt:
        np.testing.assert_array_equal(gt["tool_xy"], s.tool_xy)
        np.testing.assert_allclose(np.deg2rad(gt["tool_angle_deg"]), s.tool_angle, atol=1e-12)
        np.testing.assert_array_equal(gt["tissue_transform"], s.tissue_transform)
        np.testing.assert_array_equal(gt["tool_xy_tissue"], s.tool_xy_tissue)
        np.testing.assert_allclose(
            np.deg2rad(gt["tool_angle_tissue_deg"]), s.tool_angle_tissue, atol=1e-12
        )
        np.testing.assert_array_equal(gt["tissue_xy_tissue"], s.tissue_xy_tissue)
        assert gt["tissue_ids"].tolist() == s.tracks.ids[_tissue(s)].tolist()


@pytest.mark.slow
def test_write_session_replaces_an_earlier_write(tmp_path) -> None:
    folder = tmp_path / "s"
    write_session(make_session(3, config=SceneConfig(n_frames=6)), folder)
    short = make_session(3, config=SceneConfig(n_frames=4))
    write_session(short, folder, layout="plain", tracks=False)
    loaded = load_session(folder)
    assert loaded.n_frames == 4 and loaded.tracks_path is None
    with pytest.raises(FileExistsError):
        write_session(short, folder, overwrite=False)
    with pytest.raises(ValueError, match="layout"):
        write_session(short, tmp_path / "t", layout="endonerf2")


@pytest.mark.slow
def test_make_demonstrations_settings() -> None:
    demos = make_demonstrations(2, config=SceneConfig(n_frames=5, n_regions=3))
    assert [s.name for s in demos] == ["synthetic_00", "synthetic_01"]
    assert all(s.n_frames == 5 and s.config.n_regions == 3 for s in demos)
    assert make_demonstrations(1, n_frames=6, config=SceneConfig(n_frames=5))[0].n_frames == 6
    fixed = make_session(5, config=SceneConfig(n_frames=5), variation=Variation(time_warp=0.0))
    np.testing.assert_allclose(fixed.stroke_time, np.linspace(0.0, 1.0, 5), atol=1e-15)


def test_bad_settings_are_refused(session: SyntheticSession) -> None:
    with pytest.raises(ValueError, match="n_regions"):
        SceneConfig(n_regions=1)
    with pytest.raises(ValueError, match="flicker"):
        SceneConfig(flicker=0.7)
    with pytest.raises(ValueError, match="time_warp"):
        Variation(time_warp=0.5)
    with pytest.raises(ValueError, match="seed"):
        make_session(-1)
    with pytest.raises(IndexError):
        session.render(session.n_frames)
    with pytest.raises(ValueError):
        session.texture[0, 0, 0] = 1
