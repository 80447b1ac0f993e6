"""The regional scene family: exact ground truth, and the assumptions of the model it breaks.

Ground truth is checked against what an observer could measure (rendered pixels, LK flow, tool
masks, similarities fitted to the tracks), not against the generator's own formulas.
"""

from __future__ import annotations

import csv
import itertools
import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from tool_outline import tool_outline

from tt_viz.cli import main
from tt_viz.geometry.se2 import apply_transform, invert, wrap_angle
from tt_viz.io.session import load_session
from tt_viz.learn.estimator import ToolTissueModel
from tt_viz.pipeline import run_pipeline, tissue_stage, tool_stage
from tt_viz.records import Settings
from tt_viz.synthetic import (
    RegionalConfig,
    RegionalSession,
    SceneConfig,
    SyntheticSession,
    make_demonstrations,
    make_regional_demonstrations,
    make_regional_session,
    session_input,
    write_regional_session,
    write_session,
)
from tt_viz.tissue.frames import relative_pose

SHORT = RegionalConfig(n_frames=30)
CLEAN = RegionalConfig(n_frames=30, noise_sigma=0.0, flicker=0.0, vignette=0.0)


@pytest.fixture(scope="module")
def session() -> RegionalSession:
    return make_regional_session(7, config=SHORT)


@pytest.fixture(scope="module")
def clean() -> RegionalSession:
    return make_regional_session(7, config=CLEAN)


@pytest.fixture(scope="module")
def demos() -> list[RegionalSession]:
    return make_regional_demonstrations(4, n_frames=60, seed=0)


def _region(s: RegionalSession, r: int) -> np.ndarray:
    clusters = np.array([c or "" for c in s.annotation.clusters])
    return np.flatnonzero(clusters == f"region_{r}")


def _tissue(s: RegionalSession) -> np.ndarray:
    return s.annotation.indices("tissue")


def _fit_similarity(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Least-squares similarity (Umeyama) mapping src (..., N, 2) onto dst (..., N, 2)."""
    ms, md = src.mean(axis=-2, keepdims=True), dst.mean(axis=-2, keepdims=True)
    a, b = src - ms, dst - md
    # Complex form: dst ~ z * src with z = s e^{i phi}.
    za, zb = a[..., 0] + 1j * a[..., 1], b[..., 0] + 1j * b[..., 1]
    z = (np.conj(za) * zb).sum(-1) / (np.abs(za) ** 2).sum(-1)
    T = np.zeros((*z.shape, 3, 3))
    T[..., 0, 0] = T[..., 1, 1] = z.real
    T[..., 1, 0], T[..., 0, 1] = z.imag, -z.imag
    T[..., 2, 2] = 1.0
    T[..., :2, 2] = md[..., 0, :] - np.einsum("...ij,...j->...i", T[..., :2, :2], ms[..., 0, :])
    return T


def _rotation(T: np.ndarray) -> np.ndarray:
    return np.arctan2(T[..., 1, 0], T[..., 0, 0])


def _sample(img: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear samples of a grey image at points (..., 2) in pixel-corner coordinates."""
    m = (np.asarray(xy, np.float32) - 0.5).reshape(1, -1, 2)
    out = cv2.remap(img.astype(np.float32), m, None, cv2.INTER_LINEAR, cv2.BORDER_REFLECT_101)
    return out.reshape(xy.shape[:-1])


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


def _at_phase(s: RegionalSession, values: np.ndarray, phases: np.ndarray) -> np.ndarray:
    """``values`` (T, ...) of a session interpolated at task phases (before the task holds)."""
    end = int(np.argmax(s.phase)) + 1  # first frame at the largest phase
    flat = values.reshape(values.shape[0], -1)[:end]
    out = [np.interp(phases, s.phase[:end], flat[:, j]) for j in range(flat.shape[1])]
    return np.stack(out, -1).reshape(len(phases), *values.shape[1:])


# ---------------------------------------------------------------------- shape and determinism
def test_same_outward_shape_as_the_own_family(session: RegionalSession) -> None:
    assert isinstance(session, SyntheticSession)
    cfg, ann, tracks = session.config, session.annotation, session.tracks
    assert session.size == (640, 512) and session.n_frames == 30
    # The own family's session of the same length: the same outward shape, field by field.
    own = make_demonstrations(1, n_frames=30, seed=7)[0]
    assert session.size == own.size and session.n_frames == own.n_frames
    assert [lm.id for lm in ann.landmarks if lm.role != "tissue"] == [
        lm.id for lm in own.annotation.landmarks if lm.role != "tissue"
    ]
    assert (tracks.xy.shape[0], tracks.xy.shape[2]) == (own.tracks.xy.shape[0], 2)
    assert tracks.xy.dtype == own.tracks.xy.dtype
    assert tracks.visible.dtype == own.tracks.visible.dtype
    assert session.tool_xy.shape == own.tool_xy.shape == (30, 2)
    np.testing.assert_array_equal(tracks.ids, ann.ids)
    np.testing.assert_array_equal(tracks.xy[0], ann.xy)
    assert tracks.visible[0].all()
    assert len(ann.indices("tissue")) == cfg.n_regions * cfg.points_per_region
    assert [lm.id for lm in ann.landmarks if lm.role != "tissue"] == [
        "tool_tip",
        "tool_shaft_0",
        "tool_shaft_1",
    ]
    w, h = session.size
    assert (tracks.xy >= 0).all() and (tracks.xy[..., 0] < w).all()
    assert (tracks.xy[..., 1] < h).all()
    inp = session_input(session)
    assert inp.n_frames == 30 and inp.image_size == (640, 512)
    frames = inp.iter_frames()
    masks = inp.iter_masks()
    assert next(frames).shape == (512, 640, 3) and next(masks).shape == (512, 640)
    assert session.phase.shape == (30,) and session.stroke_time is not None


@pytest.mark.slow
def test_deterministic_from_seed(session: RegionalSession) -> None:
    again = make_regional_session(7, config=SHORT)
    assert again.annotation == session.annotation
    np.testing.assert_array_equal(again.tracks.xy, session.tracks.xy)
    np.testing.assert_array_equal(again.tracks.visible, session.tracks.visible)
    np.testing.assert_array_equal(again.phase, session.phase)
    np.testing.assert_array_equal(again.zoom, session.zoom)
    for a, b in zip(again.render(5), session.render(5), strict=True):
        np.testing.assert_array_equal(a, b)
    other = make_regional_session(8, config=SHORT)
    assert np.abs(other.tracks.xy - session.tracks.xy).max() > 1.0
    a = make_regional_demonstrations(2, n_frames=10, seed=4)
    b = make_regional_demonstrations(2, n_frames=10, seed=4)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.tracks.xy, y.tracks.xy)
        assert x.pace == y.pace


# ---------------------------------------------------------------------- (a) tissue ground truth
@pytest.mark.slow
def test_patches_follow_the_tracked_points(clean: RegionalSession) -> None:
    """The frame-k patch around each tissue point is the frame-0 patch carried by the similarity
    fitted to its region's tracks (NCC near 1; a 2 px offset makes it much worse)."""
    g0 = cv2.cvtColor(clean.render(0)[0], cv2.COLOR_RGB2GRAY)
    o = np.stack(np.meshgrid(np.arange(-6.0, 7.0), np.arange(-6.0, 7.0)), -1).reshape(-1, 2)
    for k in (12, 29):
        img, mask = clean.render(k)
        grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        far = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 5)
        good, shifted = [], []
        for r in range(clean.config.n_regions):
            idx = _region(clean, r)
            back = invert(_fit_similarity(clean.tracks.xy[0, idx], clean.tracks.xy[k, idx]))
            for x in clean.tracks.xy[k, idx]:
                if far[int(x[1]), int(x[0])] < 12.0:
                    continue
                patch = _sample(grey, x + o)
                good.append(_ncc(patch, _sample(g0, apply_transform(back, x + o))))
                shifted.append(_ncc(patch, _sample(g0, apply_transform(back, x + o + [2.0, 0]))))
        assert len(good) >= 20
        assert np.median(good) > 0.98 and min(good) > 0.9
        assert np.median(shifted) < np.median(good) - 0.1


def test_landmarks_lie_in_their_regions_on_texture(session: RegionalSession) -> None:
    """Each region's landmarks lie within its blob (24 px) around its rest centre, their mean on
    the centre, and on textured spots (Shi-Tomasi score above most of the texture's)."""
    P = session.config.points_per_region
    u = session.tissue_xy_tissue.reshape(-1, P, 2)
    centres = session.region_centres_tissue
    assert np.linalg.norm(u - centres[:, None], axis=-1).max() <= 24.0
    assert np.linalg.norm(u.mean(axis=1) - centres, axis=-1).max() < 1.0
    grey = cv2.cvtColor(session.texture, cv2.COLOR_RGB2GRAY).astype(np.float32)
    score = cv2.cornerMinEigenVal(grey, blockSize=7, ksize=3)
    ix = session.tissue_xy_tissue.astype(int)
    assert (score < np.median(score[ix[:, 1], ix[:, 0]])).mean() > 0.45


@pytest.mark.slow
def test_lk_from_frame_zero_lands_on_the_ground_truth(clean: RegionalSession) -> None:
    idx = _tissue(clean)
    grey = [cv2.cvtColor(clean.render(k)[0], cv2.COLOR_RGB2GRAY) for k in range(0, 13)]
    p0 = clean.tracks.xy[0, idx].astype(np.float32)[:, None] - 0.5
    # One step from frame 0, and the points chained through 12 frames.
    p1, st, _ = cv2.calcOpticalFlowPyrLK(grey[0], grey[1], p0, None, winSize=(21, 21), maxLevel=3)
    ok = clean.tracks.visible[1, idx] & st[:, 0].astype(bool)
    assert ok.sum() >= 0.8 * len(idx)
    err = np.linalg.norm(p1[:, 0] + 0.5 - clean.tracks.xy[1, idx], axis=-1)[ok]
    assert np.median(err) < 0.1
    p = p0
    for k in range(1, 13):
        p, st, _ = cv2.calcOpticalFlowPyrLK(
            grey[k - 1], grey[k], p, None, winSize=(21, 21), maxLevel=3
        )
    seen = clean.tracks.visible[:13, idx].all(axis=0)
    err = np.linalg.norm(p[:, 0] + 0.5 - clean.tracks.xy[12, idx], axis=-1)[seen]
    assert seen.sum() >= 0.7 * len(idx)
    assert np.median(err) < 0.5  # about 9 px of motion a frame at 30 frames


def test_landmarks_invert_the_render_map(session: RegionalSession) -> None:
    idx = _tissue(session)
    for k in (0, 13, 29):
        back = session.image_to_tissue(k, session.tracks.xy[k, idx])
        assert np.abs(back - session.tissue_xy_tissue).max() < 1e-6
    rng = np.random.default_rng(1)
    w, h = session.size
    cols, rows = rng.integers(0, w, 2000), rng.integers(0, h, 2000)
    centres = np.stack([cols + 0.5, rows + 0.5], -1)
    for k in (0, 17, 29):
        there = session.image_to_tissue(k, centres)
        assert np.abs(session.tissue_to_image(k, there) - centres).max() < 1e-6
        dense = session.render_map(k)[rows, cols].astype(np.float64) + 0.5
        np.testing.assert_allclose(dense, there, atol=0.01)


@pytest.mark.slow
def test_local_motion_is_5_to_20_px_and_keeps_the_tissue_unfolded(
    demos: list[RegionalSession],
) -> None:
    for s in demos:
        peak = np.linalg.norm(s.local_shift, axis=-1).max(axis=0)  # per region
        assert (peak >= 5.0 - 1e-9).all() and (peak <= 20.0 * 1.08 + 1e-9).all(), peak
        assert np.rad2deg(np.abs(s.local_rotation)).max() <= 5.0 + 1e-9
        assert np.abs(s.local_scale - 1.0).max() <= 0.05 + 1e-9
    s = demos[0]
    rng = np.random.default_rng(2)
    u = rng.uniform(
        s.region_centres_tissue.min(0) - 120, s.region_centres_tissue.max(0) + 120, (3000, 2)
    )
    h = 1e-3
    for k in range(0, s.n_frames, 7):
        ex, ey = np.array([h, 0.0]), np.array([0.0, h])
        dx = (s.tissue_to_image(k, u + ex) - s.tissue_to_image(k, u - ex)) / (2 * h)
        dy = (s.tissue_to_image(k, u + ey) - s.tissue_to_image(k, u - ey)) / (2 * h)
        det = dx[:, 0] * dy[:, 1] - dx[:, 1] * dy[:, 0]
        scale2 = np.linalg.det(s.tissue_transform[k, :2, :2])
        assert (det / scale2).min() > 0.1  # never folds


# ---------------------------------------------------------------------- (b) the tool
def test_mask_holds_the_tool_landmarks_and_ends_at_the_tip(session: RegionalSession) -> None:
    idx = _tissue(session)
    tool = np.setdiff1d(np.arange(len(session.annotation.landmarks)), idx)
    for k in (0, 17):
        np.testing.assert_array_equal(session.render(k)[1], session.tool_mask(k))
    for k, mask in enumerate(session.iter_masks()):
        px = np.floor(session.tracks.xy[k, tool]).astype(int)
        assert mask[px[:, 1], px[:, 0]].all()
        d = np.array([np.cos(session.tool_angle[k]), np.sin(session.tool_angle[k])])
        z = session.zoom[k]
        inner = np.floor(session.tool_xy[k] - 4.0 * z * d).astype(int)
        outer = np.floor(session.tool_xy[k] + 8.0 * z * d).astype(int)
        assert mask[inner[1], inner[0]] and not mask[outer[1], outer[0]]
        # Visibility of the tissue points is the mask at their pixel.
        px = np.floor(session.tracks.xy[k, idx]).astype(int)
        np.testing.assert_array_equal(session.tracks.visible[k, idx], ~mask[px[:, 1], px[:, 0]])


def test_tool_pose_is_where_the_tool_is_drawn(session: RegionalSession) -> None:
    """The tool pose and the tool landmarks agree with the rendered mask at the frame's zoom: the
    jaws end about 3 zoomed px past the tip, the shaft (44 zoomed px wide) is centred on the line
    through the tip at the tool angle."""
    ids = session.tracks.ids.tolist()
    tip = session.tracks.xy[:, ids.index("tool_tip")]
    shaft = session.tracks.xy[:, [ids.index("tool_shaft_0"), ids.index("tool_shaft_1")]]
    d = tip - shaft.mean(axis=1)
    angle = np.arctan2(d[:, 1], d[:, 0])
    for k in range(0, session.n_frames, 4):
        mask, z = session.render(k)[1], session.zoom[k]
        for p, a in ((session.tool_xy[k], session.tool_angle[k]), (tip[k], angle[k])):
            far, offsets, widths = tool_outline(mask, p, a, z)
            assert 1.5 * z <= far <= 4.0 * z, (k, far)
            assert len(offsets) >= 3 and np.abs(offsets).max() < 0.75, (k, offsets)
            assert np.abs(widths - 44.0 * z).max() < 1.5, (k, widths)
    # The camera zooms: the tool's image (and its shaft landmarks) scale with it.
    dist = np.linalg.norm(shaft - tip[:, None], axis=-1)
    np.testing.assert_allclose(dist, session.zoom[:, None] * [60.0, 120.0], atol=1e-9)
    assert abs(session.tool_mask(0).sum() - session.tool_mask(29).sum()) > 0


@pytest.mark.slow
def test_the_tool_occludes_tissue_landmarks(demos: list[RegionalSession]) -> None:
    for s in demos:
        hidden = ~s.tracks.visible[:, _tissue(s)]
        assert not hidden[0].any() and hidden.sum() >= 5, s.name


# ---------------------------------------------------------------------- (c) the defining property
@pytest.mark.slow
def test_tool_follows_the_task_in_the_working_region_frame(demos: list[RegionalSession]) -> None:
    """Fitted to the working region's tracks, the region's frame carries the task exactly; at one
    phase the tip in that frame agrees across demonstrations, not in the model's PCA frame."""
    phases = np.linspace(0.05, 0.85, 30)
    local, pca, glob = [], [], []
    for s in demos:
        w = s.working_region
        idx = _region(s, w)
        rest = s.tissue_xy_tissue[idx - _tissue(s)[0]]
        A = _fit_similarity(np.broadcast_to(rest, (s.n_frames, *rest.shape)), s.tracks.xy[:, idx])
        np.testing.assert_allclose(A, s.region_transform[:, w], atol=1e-6)
        tip = apply_transform(invert(A), s.tool_xy[:, None])[:, 0] - s.region_centres_tissue[w]
        np.testing.assert_allclose(tip, s.tool_xy_region, atol=1e-6)
        rel = wrap_angle(s.tool_angle - _rotation(A) - s.tool_angle_region)
        assert np.abs(rel).max() < 1e-9
        local.append(_at_phase(s, tip, phases))
        _, _, frames = tissue_stage(s.annotation, s.tracks, Settings())
        demo = tool_stage(s.name, s.annotation, s.tracks, frames)
        rel_xy, _ = relative_pose(demo.tool_xy, demo.tool_angle, frames)
        pca.append(_at_phase(s, rel_xy, phases))
        glob.append(_at_phase(s, s.tool_xy_tissue, phases))
    spread = {
        name: np.mean(
            [np.linalg.norm(a - b, axis=-1).mean() for a, b in itertools.combinations(v, 2)]
        )
        for name, v in (("local", local), ("pca", pca), ("global", glob))
    }
    assert spread["local"] < 6.0, spread
    assert spread["pca"] > 2.0 * spread["local"], spread
    assert spread["global"] > 2.0 * spread["local"], spread


@pytest.mark.slow
def test_region_means_move_relative_to_each_other(demos: list[RegionalSession]) -> None:
    for s in demos:
        means = np.stack([s.tracks.xy[:, _region(s, r)].mean(axis=1) for r in range(4)], 1)
        scale = np.sqrt(np.linalg.det(s.tissue_transform[:, :2, :2]))
        gaps = np.linalg.norm(np.diff(means, axis=1), axis=-1) / scale[:, None]  # tissue px
        assert np.ptp(gaps, axis=0).max() > 5.0, s.name
        # The working region's centre relative to the centre of the region means, in tissue px.
        offset = (means[:, s.working_region] - means.mean(axis=1)) / scale[:, None]
        assert np.linalg.norm(offset - offset[0], axis=-1).max() > 4.0, s.name


# ---------------------------------------------------------------------- (d) paces
@pytest.mark.slow
def test_paces_differ_and_the_phase_is_monotone(demos: list[RegionalSession]) -> None:
    paces = np.array([s.pace for s in demos])
    assert ((paces >= 0.9) & (paces <= 1.1)).all()
    assert np.ptp(paces) >= 0.1  # stratified: four sessions span the range
    for s in demos:
        p, t = s.phase, np.linspace(0.0, 1.0, s.n_frames)
        np.testing.assert_array_equal(p, s.stroke_time)
        assert p[0] == 0.0 and (np.diff(p) >= 0).all() and p.max() <= 1.0
        assert np.abs(p - np.minimum(s.pace * t, 1.0)).max() < 0.03  # the small time warp
        done = p >= 1.0
        if s.pace > 1.0 + 0.03:  # finishes early and holds still in the working frame
            assert done.sum() >= 2
            hold = s.tool_xy_region[done]
            assert np.abs(hold - hold[0]).max() < 1e-9
        elif s.pace < 1.0 - 0.03:  # cut off before the end of the task
            assert not done.any() and p[-1] < 1.0 - 0.02
    # At one normalised time the demonstrations are at different points of the task.
    mid = [s.tool_xy_region[s.n_frames // 2] for s in demos]
    assert max(np.linalg.norm(a - b) for a, b in itertools.combinations(mid, 2)) > 10.0
    # The pace alone changes nothing but the task's timing.
    a = make_regional_session(5, config=RegionalConfig(n_frames=20), pace=0.93)
    b = make_regional_session(5, config=RegionalConfig(n_frames=20), pace=1.07)
    np.testing.assert_array_equal(a.tissue_transform, b.tissue_transform)
    np.testing.assert_array_equal(a.local_shift, b.local_shift)
    assert a.pace == 0.93 and np.abs(a.phase - b.phase).max() > 0.05


# ---------------------------------------------------------------------- (e) the zoom
@pytest.mark.slow
def test_tissue_distances_scale_by_the_zoom(demos: list[RegionalSession]) -> None:
    zooms = []
    for s in demos:
        assert s.zoom[0] == 1.0
        change = np.abs(s.zoom - 1.0).max()
        assert 0.045 - 1e-9 <= change <= 0.15 + 1e-9
        zooms.append(s.zoom[-1])
        scale = np.sqrt(np.linalg.det(s.tissue_transform[:, :2, :2]))
        idx = _tissue(s)
        i, j = np.triu_indices(len(idx), 1)
        d = np.linalg.norm(s.tracks.xy[:, idx][:, i] - s.tracks.xy[:, idx][:, j], axis=-1)
        ratio = d / d[0]
        declared = scale / scale[0]
        # Up to the local deformation (bulges of up to 5 %, shifts of 5-20 px per region).
        assert np.abs(np.median(ratio, axis=1) - declared).max() < 0.1
        # The zoom is most of it: the tissue's own scale drifts by a few per cent only.
        assert np.abs(declared / s.zoom - 1.0).max() <= 0.05 + 1e-9
        # Within one region (a core: an exact similarity) the ratio is exact.
        for r in range(s.config.n_regions):
            ridx = _region(s, r)
            a, b = np.triu_indices(len(ridx), 1)
            dr = np.linalg.norm(s.tracks.xy[:, ridx][:, a] - s.tracks.xy[:, ridx][:, b], axis=-1)
            expect = declared * s.local_scale[:, r] / s.local_scale[0, r]
            np.testing.assert_allclose(dr / dr[0], expect[:, None] * np.ones_like(dr), rtol=1e-9)
            assert np.abs(np.median(dr / dr[0], axis=1) / declared - 1.0).max() < 0.1
    assert np.ptp(zooms) > 0.02


# ---------------------------------------------------------------------- (g, h) the pipeline
@pytest.mark.slow
def test_pipeline_runs_on_regional_sessions() -> None:
    scenes = make_regional_demonstrations(3, n_frames=40, seed=1)
    inputs = [session_input(s, held_out=i == 2) for i, s in enumerate(scenes)]
    run = run_pipeline(inputs, ToolTissueModel(n_components=4))
    m = run.metrics
    # The figures are the predictions' errors against the scenes' own ground truth pose (the
    # tool is seen throughout): recomputed here from the predictions alone.
    pos, ang = {"train": [], "test": []}, {"train": [], "test": []}
    for s, r in zip(scenes, run.sessions, strict=True):
        assert r.name == s.name and r.held_out == (s is scenes[2])
        split = "test" if r.held_out else "train"
        pos[split].append(np.linalg.norm(r.prediction.xy - s.tool_xy, axis=1))
        ang[split].append(np.degrees(np.abs(wrap_angle(r.prediction.angle - s.tool_angle))))
    for split, n in (("train", 80), ("test", 40)):
        assert (m[split]["frames"], m[split]["frames_scored"]) == (n, n)
        assert m[split]["position_px"] == pytest.approx(np.concatenate(pos[split]).mean(), 1e-9)
        assert m[split]["angle_deg"] == pytest.approx(np.concatenate(ang[split]).mean(), 1e-9)
    # And the model has learnt something: on the held-out session it beats the training
    # sessions' mean tool position at each time (in the image) by more than half.
    at_time = np.mean([s.tool_xy for s in scenes[:2]], axis=0)
    baseline = np.linalg.norm(scenes[2].tool_xy - at_time, axis=1).mean()
    assert m["test"]["position_px"] < 0.5 * baseline, (m["test"]["position_px"], baseline)


@pytest.mark.slow
def test_written_sessions_run_through_the_cli(tmp_path) -> None:
    scenes = make_regional_demonstrations(3, n_frames=12, seed=2)
    folders = [write_regional_session(s, tmp_path / s.name) for s in scenes[:2]]
    # The own family's writer takes the session unchanged (here: plain layout, jpg).
    folders.append(write_session(scenes[2], tmp_path / "plain", layout="plain", image_format="jpg"))
    loaded = load_session(folders[0])
    assert loaded.n_frames == 12 and loaded.annotation == scenes[0].annotation
    img, mask = scenes[0].render(7)
    frames, masks = loaded.iter_frames(), loaded.iter_masks()
    for _ in range(7):
        next(frames), next(masks)
    np.testing.assert_array_equal(next(frames), img)
    np.testing.assert_array_equal(next(masks), mask)
    assert load_session(folders[2]).n_frames == 12
    with np.load(folders[0] / "ground_truth.npz") as gt:
        np.testing.assert_array_equal(gt["phase"], scenes[0].phase)
        np.testing.assert_array_equal(gt["zoom"], scenes[0].zoom)
        np.testing.assert_array_equal(gt["tool_xy"], scenes[0].tool_xy)
        assert int(gt["working_region"]) == scenes[0].working_region
        assert gt["region_transform"].shape == (12, 4, 3, 3)
    out = tmp_path / "out"
    args = ["run", *map(str, folders[:2]), "--test", str(folders[2]), "--use-tracks"]
    res = CliRunner().invoke(
        main, [*args, "--components", "3", "--out", str(out), "--quiet"], catch_exceptions=False
    )
    assert res.exit_code == 0, res.output
    # One row per frame of every session, the held-out one's all test; its error in
    # metrics.json is that of its rows against the scene's ground truth tool position.
    with (out / "predictions.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["session"], int(r["frame"])) for r in rows] == [
        (p.name, k) for p in folders for k in range(12)
    ]
    test = [r for r in rows if r["session"] == "plain"]
    assert {r["split"] for r in test} == {"test"} and {r["split"] for r in rows[:24]} == {"train"}
    xy = np.array([[float(r["x"]), float(r["y"])] for r in test])
    metrics = json.loads((out / "metrics.json").read_text())
    error = np.linalg.norm(xy - scenes[2].tool_xy, axis=1).mean()
    assert metrics["test"]["frames_scored"] == 12
    assert metrics["test"]["position_px"] == pytest.approx(error, abs=1e-3)  # 4 decimals a row


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="working_region"):
        RegionalConfig(working_region=4)
    with pytest.raises(ValueError, match="pace_spread"):
        RegionalConfig(pace_spread=0.5)
    with pytest.raises(ValueError, match="n_regions"):
        RegionalConfig(n_regions=1)
    with pytest.raises(ValueError, match="pace"):
        make_regional_session(1, pace=3.0)
    with pytest.raises(ValueError, match="seed"):
        make_regional_session(-1)
    with pytest.raises(TypeError):
        make_regional_session(1, config=SceneConfig())  # type: ignore[arg-type]
