"""What the model is fitted and scored on: the tool's visibility, the one owner of frame-relative
coordinates, ``scale`` with two regions, and that fitting never sees held-out data."""

from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import pytest

from tt_viz.io.landmarks import Annotation, Landmark
from tt_viz.io.tracks import Tracks
from tt_viz.learn.estimator import Demonstration, ToolTissueModel
from tt_viz.learn.task_frames import tissue_scale
from tt_viz.pipeline import run_pipeline
from tt_viz.records import RunResult, SessionInput, Settings
from tt_viz.synthetic import SceneConfig, make_demonstrations, make_session
from tt_viz.tissue.frames import tissue_frames
from tt_viz.tracking import MaskPoses, fuse_tool_landmarks

N_FRAMES, N_TEST = 40, 10


@pytest.fixture(scope="module")
def scenes():
    return make_demonstrations(3, n_frames=N_FRAMES, seed=2)


def _inputs(scenes, *, held_out_last: bool, tracks=None) -> list[SessionInput]:
    last = len(scenes) - 1
    return [
        SessionInput(
            name=s.name,
            annotation=s.annotation,
            tracks=s.tracks if tracks is None else tracks[i],
            image_size=s.size,
            held_out=held_out_last and i == last,
        )
        for i, s in enumerate(scenes)
    ]


def _model(**kw) -> ToolTissueModel:
    return ToolTissueModel(n_components=4, task_frames=("tissue", "image"), **kw)


def _run(inputs, settings: Settings | None = None, **kw) -> RunResult:
    settings = settings if settings is not None else Settings()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # convergence, regions never valid in a split
        return run_pipeline(inputs, _model(**kw), settings)


def _tool_index(annotation: Annotation) -> np.ndarray:
    return np.flatnonzero(annotation.roles != "tissue")


# ------------------------------------------------------------------ bugs


def _line_demo(T: int = 30) -> Demonstration:
    """Two regions (their means on a line: the second spread is 0) and a tool moving past."""
    k = np.arange(T)
    t = k / (T - 1)
    means = np.stack(
        [np.column_stack([100 + 5 * t, 200 + 0 * t]), np.column_stack([300 + 5 * t, 200 + 0 * t])],
        axis=1,
    )
    frames = tissue_frames(means)
    assert np.all(frames.spread[:, 1] == 0.0)  # the geometric mean of the spreads is 0
    tool_xy = np.column_stack([150 + 100 * t, 100 + 50 * np.sin(3 * t)])
    return Demonstration("line", k, t, tool_xy, 0.3 * t, frames)


@pytest.mark.slow
def test_scale_with_two_regions_is_invertible():
    # Bug: --scale used the geometric mean of the two spreads, 0 for two regions: A singular.
    demo = _line_demo()
    model = ToolTissueModel(n_components=3, scale=True).fit([demo])
    pred = model.predict(demo)
    assert np.isfinite(pred.xy).all()
    s = tissue_scale(demo.tissue_frames)
    np.testing.assert_allclose(s, np.sqrt(np.mean(demo.tissue_frames.spread**2, axis=1)) / 100.0)
    # The local samples are the image positions seen from a frame scaled by s.
    z = model.local_samples(demo)[:, 0]
    back = np.einsum("tij,tj->ti", demo.tissue_frames.axes, z[:, 1:3]) * s[:, None]
    np.testing.assert_allclose(back + demo.tissue_frames.origin, demo.tool_xy, atol=1e-9)
    # Through the pipeline: sessions of two regions with --scale.
    scenes = [
        make_session(i, name=f"two_{i}", config=SceneConfig(n_frames=20, n_regions=2))
        for i in range(2)
    ]
    run = _run(_inputs(scenes, held_out_last=True), scale=True)
    assert all(np.isfinite(r.prediction.xy).all() for r in run.sessions)
    assert all(
        (r.tissue_frames.spread[:, 1] < 1e-6 * r.tissue_frames.spread[:, 0]).all()
        for r in run.sessions
    )
    # All region means at one point: refused with a clear message.
    flat = tissue_frames(np.full((4, 2, 2), 50.0))
    with pytest.raises(ValueError, match="no spread at frame 0"):
        tissue_scale(flat)


# ------------------------------------------------------------------ tool visibility


def test_fuse_fills_only_within_a_segment_and_the_pose_is_not_filled():
    ann = Annotation(
        frame=0,
        landmarks=(
            Landmark("t0", "tissue", (10.0, 10.0), "r"),
            Landmark("t1", "tissue", (20.0, 10.0), "r"),
            Landmark("tip", "tool_tip", (300.0, 200.0)),
            Landmark("s0", "tool_shaft", (250.0, 200.0)),
        ),
    )
    T = 10
    tip = np.column_stack([300.0 + 5 * np.arange(T), np.full(T, 200.0)])
    ok = np.array([1, 1, 1, 1, 1, 0, 0, 0, 1, 1], bool)
    poses = MaskPoses(np.where(ok[:, None], tip, np.nan), np.where(ok, 0.0, np.nan), ok)
    seg = np.array([0] * 6 + [1] * 4)
    fused = fuse_tool_landmarks(ann, poses, (640, 512), segments=seg)
    np.testing.assert_array_equal(fused.xy[5], fused.xy[4])  # train frame: from train
    np.testing.assert_array_equal(fused.xy[6], fused.xy[8])  # test frames: from test only
    np.testing.assert_array_equal(fused.xy[7], fused.xy[8])
    plain = fuse_tool_landmarks(ann, poses, (640, 512))
    np.testing.assert_array_equal(plain.xy[6], plain.xy[4])  # one segment: nearest, earlier
    # A segment without any pose keeps the annotated landmarks (hidden).
    seg2 = np.array([0] * 5 + [1] * 3 + [2] * 2)
    fused2 = fuse_tool_landmarks(ann, poses, (640, 512), segments=seg2)
    np.testing.assert_array_equal(fused2.xy[5:8], np.broadcast_to(ann.xy[2:], (3, 2, 2)))
    assert not fused2.visible[5:8].any()
    # The pose handed to the model is never filled.
    pose = fused.pose
    np.testing.assert_array_equal(pose.seen, ok)
    assert np.isnan(pose.tip[~ok]).all() and np.isnan(pose.angle[~ok]).all()
    np.testing.assert_array_equal(pose.tip[ok], fused.xy[ok, 0])
    np.testing.assert_array_equal(pose.confidence, ok.astype(float))


def _unseen(scenes, session: int, frames: slice) -> list[Tracks]:
    """Every session's exact tracks, the tool of ``session`` hidden in ``frames``."""
    out = []
    for i, s in enumerate(scenes):
        tr = s.tracks
        if i == session:
            vis = tr.visible.copy()
            vis[frames, _tool_index(s.annotation)] = False
            tr = replace(tr, visible=vis)
        out.append(tr)
    return out


def test_frames_where_the_tool_is_not_seen_stay_out_of_em_and_the_errors(scenes):
    hidden = slice(8, 20)  # 12 frames of the first session, all training frames
    hidden_test = slice(35, 38)  # 3 test frames of the second session
    tracks = _unseen(scenes, 0, hidden)
    tracks[1] = _unseen(scenes, 1, hidden_test)[1]
    settings = Settings(test_frames=N_TEST)
    run = _run(_inputs(scenes, held_out_last=True, tracks=tracks), settings)
    model = run.model
    r0, r1 = run.sessions[0], run.sessions[1]
    assert not r0.demonstration.tool_visible[hidden].any()
    assert r0.demonstration.tool_visible.sum() == N_FRAMES - 12
    # EM saw none of those frames.
    assert not np.isin(np.arange(N_FRAMES)[hidden], model.training_frames_[0]).any()
    n_train = 2 * (N_FRAMES - N_TEST)
    assert model.n_training_frames_ == n_train - 12 and model.n_unseen_frames_ == 12
    assert run.metrics["model"]["training_frames_unseen"] == 12
    # And not even their values: moving the hidden tool landmarks changes nothing.
    moved = [t for t in tracks]
    xy = moved[0].xy.copy()
    xy[hidden, _tool_index(scenes[0].annotation)] += 40.0
    moved[0] = replace(moved[0], xy=xy)
    again = _run(_inputs(scenes, held_out_last=True, tracks=moved), settings).model
    np.testing.assert_array_equal(again.tpgmm_.means_, model.tpgmm_.means_)
    np.testing.assert_array_equal(again.tpgmm_.covariances_, model.tpgmm_.covariances_)
    # Every frame is predicted; errors only where the tool was seen.
    for r in run.sessions:
        assert r.prediction.xy.shape == (N_FRAMES, 2) and np.isfinite(r.prediction.xy).all()
    assert not r0.errors.scored[hidden].any() and np.isnan(r0.errors.position_px[hidden]).all()
    assert r0.errors.scored[: hidden.start].all()
    seen = r0.errors.scored & ~r0.test
    s0 = run.metrics["sessions"][r0.name]
    assert s0["train_position_px"] == pytest.approx(r0.errors.position_px[seen].mean())
    assert s0["train_frames_scored"] == N_FRAMES - N_TEST - 12 and s0["train_frames_unseen"] == 12
    assert s0["test_frames_unseen"] == 0
    s1 = run.metrics["sessions"][r1.name]
    assert s1["test_frames_unseen"] == 3 and s1["test_frames_scored"] == N_TEST - 3
    m = run.metrics
    assert m["train"]["frames"] == n_train and m["train"]["frames_unseen"] == 12
    assert m["train"]["frames_scored"] == n_train - 12
    assert m["test"]["frames"] == 2 * N_TEST + N_FRAMES and m["test"]["frames_unseen"] == 3
    pooled = np.concatenate([r.errors.position_px[r.test & r.errors.scored] for r in run.sessions])
    assert m["test"]["position_px"] == pytest.approx(pooled.mean())
    assert s0["tracking"]["tool_unseen_ranges"] == [[8, 19]]


def test_tool_seen_from_the_landmarks_needs_the_tip_and_a_shaft_landmark(scenes):
    s = scenes[0]
    tool = _tool_index(s.annotation)  # tip, shaft, shaft
    vis = s.tracks.visible.copy()
    vis[3, tool[0]] = False  # tip hidden
    vis[4, tool[1:]] = False  # both shaft landmarks hidden
    vis[5, tool[1]] = False  # one shaft landmark hidden: still seen, angle from the other
    xy = s.tracks.xy.copy()
    xy[5, tool[1]] += 30.0  # the hidden one's estimate is off the axis
    run = _run(
        _inputs(
            scenes,
            held_out_last=True,
            tracks=[replace(s.tracks, visible=vis, xy=xy)] + [sc.tracks for sc in scenes[1:]],
        )
    )
    d = run.sessions[0].demonstration
    assert not d.tool_visible[3] and not d.tool_visible[4] and d.tool_visible[5]
    assert d.tool_visible.sum() == N_FRAMES - 2
    direction = xy[5, tool[0]] - xy[5, tool[2]]
    assert d.tool_angle[5] == pytest.approx(np.arctan2(direction[1], direction[0]))


# ------------------------------------------------------------------ one owner, --scale


def test_relative_poses_are_the_model_local_samples_with_scale(scenes):
    run = _run(_inputs(scenes, held_out_last=True), scale=True)
    model = run.model
    m = model.task_frames_.index("tissue")
    for r, z_fit in zip(run.sessions[:2], model.training_samples_, strict=True):
        d = r.demonstration
        z = model.local_samples(d)
        # relative_pose with the model's scale: EM's local samples, to rounding
        np.testing.assert_allclose(r.relative_xy, z[:, m, 1:3], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(r.relative_angle, np.arctan2(z[:, m, 4], z[:, m, 3]), atol=1e-12)
        np.testing.assert_array_equal(z_fit, z[~r.test])
        # The tissue frame's scale, applied to the local pose, gives the image pose back.
        np.testing.assert_allclose(r.tissue_scale, tissue_scale(r.tissue_frames))
        back = (
            np.einsum("tij,tj->ti", r.tissue_frames.axes, r.relative_xy) * r.tissue_scale[:, None]
        )
        np.testing.assert_allclose(back + r.tissue_frames.origin, d.tool_xy, atol=1e-9)
        pred = np.einsum("tij,tj->ti", r.tissue_frames.axes, r.predicted_relative_xy)
        np.testing.assert_allclose(
            pred * r.tissue_scale[:, None] + r.tissue_frames.origin, r.prediction.xy, atol=1e-9
        )


def test_the_recorded_tissue_frame_matches_the_model_under_scale(scenes, tmp_path):
    from scipy.spatial.transform import Rotation

    from tt_viz.viz import open_recording, paths
    from tt_viz.viz.inspect import read_columns

    inputs = _inputs(scenes, held_out_last=True)
    path = tmp_path / "scale.rrd"
    observer = open_recording(
        save=path, sessions=[s.name for s in inputs], task_frames=("tissue", "image")
    )
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            run = run_pipeline(inputs, _model(scale=True), observer=observer)
    finally:
        observer.close()
    tol = {"rtol": 0.0, "atol": 2e-3}  # float32 in the recording
    for r in run.sessions:
        frame = read_columns(path, paths.tissue_frame(r.name))
        scale = np.stack([np.asarray(v, dtype=float) for v in frame["Transform3D:scale"]])[:, 0]
        np.testing.assert_allclose(scale, np.repeat(r.tissue_scale[:, None], 3, 1), rtol=1e-6)
        tool = read_columns(path, paths.tool_3d(r.name, "observed"))
        local = np.stack([np.asarray(v, dtype=float) for v in tool["Transform3D:translation"]])
        np.testing.assert_allclose(local[:, 0, :2], r.relative_xy, **tol)
        rot = np.stack([np.asarray(v, dtype=float) for v in frame["Transform3D:quaternion"]])
        R = Rotation.from_quat(rot[:, 0]).as_matrix()[:, :2, :2]
        origin = np.stack([np.asarray(v, dtype=float) for v in frame["Transform3D:translation"]])
        image = np.einsum("tij,tj->ti", R, local[:, 0, :2]) * scale[:, :1] + origin[:, 0, :2]
        np.testing.assert_allclose(image, r.demonstration.tool_xy, atol=2e-2)


# ------------------------------------------------------------------ no leakage


def _perturbed(scenes, test_masks, seed=0) -> list[Tracks]:
    """Each session's tracks with every landmark moved and its visibility scrambled in the
    frames of ``test_masks[i]`` (T,) bool."""
    rng = np.random.default_rng(seed)
    out = []
    for s, test in zip(scenes, test_masks, strict=True):
        tr = s.tracks
        xy, vis = tr.xy.copy(), tr.visible.copy()
        n = int(test.sum())
        xy[test] += rng.normal(scale=25.0, size=(n, *xy.shape[1:]))
        vis[test] = rng.random((n, vis.shape[1])) < 0.6
        out.append(replace(tr, xy=xy, visible=vis))
    return out


def _fitted(run: RunResult) -> list[np.ndarray]:
    tp = run.model.tpgmm_
    return [tp.weights_, tp.means_, tp.covariances_, *run.model.training_samples_]


def _assert_identical(a: RunResult, b: RunResult) -> None:
    for x, y in zip(_fitted(a), _fitted(b), strict=True):
        np.testing.assert_array_equal(x, y)  # to the last bit
    for ra, rb in zip(a.sessions, b.sessions, strict=True):
        train = ~ra.test
        np.testing.assert_array_equal(
            ra.tissue_frames.origin[train], rb.tissue_frames.origin[train]
        )
        np.testing.assert_array_equal(ra.tissue_frames.axes[train], rb.tissue_frames.axes[train])


@pytest.mark.parametrize("protocol", ["test-frames", "test", "both"])
def test_fitting_never_sees_held_out_data(scenes, protocol):
    held_out = protocol in ("test", "both")
    settings = Settings(test_frames=N_TEST if protocol in ("test-frames", "both") else None)
    # A region hidden through all the training frames of session 0 and seen in its test frames
    # (with --test-frames): its Gaussian must not be carried back from a test frame.
    base = []
    for i, s in enumerate(scenes):
        tr = s.tracks
        if i == 0 and settings.test_frames:
            vis = tr.visible.copy()
            region0 = np.flatnonzero(
                np.array([lm.cluster == "region_0" for lm in s.annotation.landmarks])
            )
            vis[: N_FRAMES - N_TEST, region0] = False
            tr = replace(tr, visible=vis)
        base.append(tr)
    base_scenes = [_Scene(s, t) for s, t in zip(scenes, base, strict=True)]
    tests = []
    for i in range(len(scenes)):
        test = np.zeros(N_FRAMES, bool)
        if held_out and i == len(scenes) - 1:
            test[:] = True
        elif settings.test_frames:
            test[-N_TEST:] = True
        tests.append(test)
    ref = _run(_inputs(scenes, held_out_last=held_out, tracks=base), settings)
    for r, test in zip(ref.sessions, tests, strict=True):
        np.testing.assert_array_equal(r.test, test)
    moved = _perturbed(base_scenes, tests)
    run = _run(_inputs(scenes, held_out_last=held_out, tracks=moved), settings)
    _assert_identical(ref, run)
    # The check can fail: moving a training frame does move the model.
    control = _perturbed(base_scenes, [~t for t in tests])
    other = _run(_inputs(scenes, held_out_last=held_out, tracks=control), settings)
    assert not np.array_equal(other.model.tpgmm_.means_, ref.model.tpgmm_.means_)


class _Scene:
    """A scene's name and annotation with other tracks (what :func:`_perturbed` reads)."""

    def __init__(self, scene, tracks: Tracks) -> None:
        self.name, self.annotation, self.tracks = scene.name, scene.annotation, tracks


def test_the_estimator_is_a_scikit_learn_estimator():
    from sklearn.base import clone

    from tt_viz.model._validation import InvalidParameterError

    model = ToolTissueModel(6, task_frames=("tissue", "region:0"), scale=True, reg_covar=1e-4)
    copy = clone(model)
    assert copy.get_params() == model.get_params()
    assert copy.get_params()["task_frames"] == ("tissue", "region:0") and copy.n_components == 6
    fitted = _model().fit([_line_demo()])
    assert not hasattr(clone(fitted), "tpgmm_")  # clone copies the settings, not the fit
    assert copy.set_params(n_components=3) is copy and copy.n_components == 3
    with pytest.raises(ValueError, match="Invalid parameter 'components'"):
        copy.set_params(components=3)
    for bad, message in (
        ({"n_components": 0}, "'n_components' parameter of ToolTissueModel"),
        ({"extrapolation": "linear"}, "'extrapolation' parameter of ToolTissueModel"),
        ({"init": "random"}, "'init' parameter of ToolTissueModel"),
        ({"reg_covar": -1.0}, "'reg_covar' parameter of ToolTissueModel"),
        ({"scale": "yes"}, "'scale' parameter of ToolTissueModel"),
    ):
        with pytest.raises(InvalidParameterError, match=message):
            ToolTissueModel(**bad).fit([_line_demo()])
    with pytest.raises(ValueError, match="task frames must be distinct names"):
        ToolTissueModel(task_frames=("tissue", "tissue")).fit([_line_demo()])


def test_relative_poses_are_in_the_frame_of_the_model_selection_chose(scenes):
    # Bug: the relative poses and the tissue scale were computed with the model's settings
    # before selection chose its own (scale=True here), so they disagreed with the fitted model.
    from tt_viz.learn.selection import ModelSelection

    selection = ModelSelection(
        n_components=(4,), reg_covar=(1e-3,), task_frame_sets=[(("tissue",), True)]
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run = run_pipeline(
            _inputs(scenes, held_out_last=True),
            ToolTissueModel(scale=False),
            Settings(),
            selection=selection,
        )
    assert run.model.scale is True
    for r in run.sessions:
        xy, angle = run.model.tissue_pose(r.demonstration)
        np.testing.assert_array_equal(r.relative_xy, xy)
        np.testing.assert_array_equal(r.relative_angle, angle)
        np.testing.assert_array_equal(r.tissue_scale, tissue_scale(r.tissue_frames))
        assert not np.allclose(r.tissue_scale, 1.0)


def test_a_session_has_one_frame_count(scenes):
    s = scenes[0]
    inp = SessionInput(s.name, s.annotation, s.tracks, s.size)
    assert inp.n_frames == s.tracks.n_frames  # taken from the tracks
    message = f"the tracks have {N_FRAMES} frames, the session has {N_FRAMES - 1}"
    with pytest.raises(ValueError, match=message):
        SessionInput(s.name, s.annotation, s.tracks, s.size, n_frames=N_FRAMES - 1)
