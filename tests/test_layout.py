"""The regions' layout (generalised Procrustes) and each frame's alignment to it, and the frame
that one layout shared by sessions gives them: one tissue direction across sessions (issue 21).
"""

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tt_viz.geometry import rotation_matrix, wrap_angle
from tt_viz.learn.estimator import ToolTissueModel
from tt_viz.pipeline import prepare_session, run_pipeline
from tt_viz.records import Settings
from tt_viz.synthetic import make_deforming_demonstrations, session_input
from tt_viz.tissue.frames import tissue_frames
from tt_viz.tissue.layout import (
    DegenerateLayoutError,
    align_to_layout,
    fit_layout,
    mapped_layout,
    region_weights,
)


def _similar(shape, angle, scale, shift):
    """``shape`` (K, 2) moved by a similarity per frame: (T, K, 2)."""
    R = rotation_matrix(angle) * scale[:, None, None]
    return np.einsum("tij,kj->tki", R, shape) + shift[:, None, :]


def _kabsch_angle(a, b):
    """Rotation (radians) of the least-squares similarity from points ``a`` (K, 2) to ``b``,
    by SVD (an independent computation)."""
    a = a - a.mean(axis=0)
    b = b - b.mean(axis=0)
    u, _, vt = np.linalg.svd(b.T @ a)
    R = u @ vt
    return np.arctan2(R[1, 0], R[0, 0])


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), k=st.integers(2, 7), n_sessions=st.integers(1, 3))
def test_similar_frames_give_their_shape_and_exact_rotations(seed, k, n_sessions):
    rng = np.random.default_rng(seed)
    shape = rng.normal(scale=80.0, size=(k, 2))
    sessions, angles = [], []
    for _ in range(n_sessions):
        T = int(rng.integers(3, 30))
        angle = rng.uniform(-np.pi, np.pi) + np.cumsum(rng.normal(scale=0.1, size=T))
        scale = rng.uniform(0.6, 1.6, T)
        sessions.append(_similar(shape, angle, scale, rng.uniform(100, 500, (T, 2))))
        angles.append(angle)
    layout = fit_layout(sessions)
    # The layout is the shape up to a similarity: every frame fits it exactly.
    assert layout.residual_px < 1e-6 * np.abs(shape).max()
    assert layout.n_frames == sum(len(s) for s in sessions) and layout.n_sessions == n_sessions
    np.testing.assert_allclose(layout.points.mean(axis=0), 0.0, atol=1e-9 * np.abs(shape).max())
    for means, angle in zip(sessions, angles, strict=True):
        a = align_to_layout(means, layout)
        assert a.fitted.all()
        np.testing.assert_allclose(a.residual_px, 0.0, atol=1e-6 * np.abs(shape).max())
        np.testing.assert_allclose(a.coherence, 1.0, atol=1e-9)
        # rotations: the true ones up to one constant (the layout's arbitrary gauge)
        d = wrap_angle(a.rotation - angle)
        np.testing.assert_allclose(wrap_angle(d - d[0]), 0.0, atol=1e-9)
        np.testing.assert_allclose(mapped_layout(layout, a), means, atol=1e-6 * 500)


def test_layout_is_the_procrustes_mean_and_independent_of_frame_order():
    rng = np.random.default_rng(1)
    shape = np.array([[-100.0, -40.0], [90.0, -50.0], [110.0, 60.0], [-80.0, 45.0]])
    T = 40
    noise = rng.normal(scale=3.0, size=(T, 4, 2))
    shift = np.full((T, 2), 300.0)
    means = _similar(shape, rng.uniform(-3, 3, T), rng.uniform(0.8, 1.2, T), shift) + noise
    layout = fit_layout([means])
    shuffled = fit_layout([means[rng.permutation(T)]])
    split = fit_layout([means[:15], means[15:]])
    for other in (shuffled, split):
        np.testing.assert_allclose(
            wrap_angle(other.angle - layout.angle - _kabsch_angle(layout.points, other.points)),
            0.0,
            atol=1e-7,
        )
        np.testing.assert_allclose(other.residual_px, layout.residual_px, rtol=1e-6)
    # The GPA mean is far closer to the noise-free shape than a single noisy frame is (the
    # noise averages over 40 frames: about sqrt(40) = 6x).
    centred = shape - shape.mean(0)

    def shape_error(points):
        p = (points - points.mean(0)) @ rotation_matrix(_kabsch_angle(points, shape)).T
        p *= np.sqrt((centred**2).sum() / (p**2).sum())
        return np.sqrt(np.mean(np.sum((p - centred) ** 2, axis=1)))

    assert shape_error(layout.points) < 0.3 * np.median([shape_error(m) for m in means])
    # Its first axis: the principal direction of its points, towards the later regions.
    d = layout.points
    evecs = np.linalg.eigh(d.T @ d)[1][:, 1]
    e1 = layout.axes[:, 0]
    np.testing.assert_allclose(abs(e1 @ evecs), 1.0, atol=1e-9)
    assert np.sum((np.arange(4) - 1.5) * (d @ e1)) > 0


def test_weights_leave_a_carried_region_out_of_the_layout_and_the_alignment():
    shape = np.array([[-100.0, 0.0], [0.0, 50.0], [100.0, 0.0], [0.0, -60.0]])
    T = 30
    angle = np.linspace(0.0, 1.0, T)
    means = _similar(shape, angle, np.ones(T), np.full((T, 2), 250.0))
    valid = np.ones((T, 4), bool)
    valid[5:20, 2] = False
    means[5:20, 2] = means[4, 2]  # carried: stale
    layout = fit_layout([means], [valid])
    assert layout.residual_px < 1e-9
    a = align_to_layout(means, layout, valid)
    d = wrap_angle(a.rotation - angle)
    np.testing.assert_allclose(wrap_angle(d - d[0]), 0.0, atol=1e-9)
    unweighted = align_to_layout(means, layout)
    assert np.abs(wrap_angle(unweighted.rotation - a.rotation)).max() > 0.01
    # Fewer than two weighted regions in a frame: all finite means count there.
    w = region_weights(means, np.eye(4, dtype=bool)[[0] * T])
    np.testing.assert_array_equal(w, np.ones((T, 4)))
    with pytest.raises(ValueError, match="weights of shape"):
        region_weights(means, np.ones((T, 3)))


def test_degenerate_and_bad_input():
    with pytest.raises(DegenerateLayoutError):
        fit_layout([np.full((5, 3, 2), 7.0)])
    with pytest.raises(ValueError, match="at least two regions"):
        fit_layout([np.zeros((5, 1, 2))])
    with pytest.raises(ValueError, match="one K"):
        fit_layout([np.zeros((5, 3, 2)), np.zeros((5, 4, 2))])
    layout = fit_layout([np.array([[[0.0, 0.0], [1.0, 0.0], [0.0, 2.0]]])])
    with pytest.raises(ValueError, match=r"shape \(T, 3, 2\)"):
        align_to_layout(np.zeros((4, 2, 2)), layout)
    # Frames without two finite means carry the nearest fitted frame's similarity.
    means = np.array([[[0.0, 0.0], [1.0, 0.0], [0.0, 2.0]]] * 4)
    means[2, 1:] = np.nan
    a = align_to_layout(means, layout)
    assert not a.fitted[2] and np.isnan(a.residual_px[2])
    assert a.rotation[2] == a.rotation[1] and np.isfinite(a.rotation).all()


# --- one tissue direction across sessions ----------------------------------------------------


def _offsets_deg(frames_angle, session):
    """Per-session circular mean of (frame angle - the scene's true tissue rotation), deg."""
    G = np.asarray(session.tissue_transform)
    diff = wrap_angle(frames_angle - np.arctan2(G[:, 1, 0], G[:, 0, 0]))
    return np.degrees(np.angle(np.mean(np.exp(1j * diff))))


def _one_reference_frame_deg(means, session):
    """The offset of the frame tt-viz had before layouts: frame 0's PCA axes (the first frame
    is well conditioned here), carried by the Kabsch rotation from frame 0."""
    d = means - means.mean(axis=1, keepdims=True)
    evec = np.linalg.eigh(d[0].T @ d[0])[1][:, 1]
    if np.sum((np.arange(means.shape[1]) - 1.5) * (d[0] @ evec)) < 0:
        evec = -evec
    z = d[..., 0] + 1j * d[..., 1]
    angle = np.arctan2(evec[1], evec[0]) + np.angle(np.sum(np.conj(z[0]) * z, axis=1))
    return _offsets_deg(angle, session)


@pytest.fixture(scope="module")
def deforming():
    return make_deforming_demonstrations(5, n_frames=156, seed=0)


@pytest.mark.slow
def test_sessions_that_deform_differently_share_one_orientation_within_1_degree(deforming):
    # Each session's regions jitter frame to frame (from frame 0 on) and drift differently: one
    # frame's axes are degrees off the tissue's. Left out one at a time, each session's frames
    # aligned to the other four's layout keep one offset against the true tissue rotation.
    held_out = []
    for h, s in enumerate(deforming):
        inputs = [replace(session_input(x), held_out=i == h) for i, x in enumerate(deforming)]
        run = run_pipeline(inputs, ToolTissueModel(1), Settings())
        frames = run.sessions[h].tissue_frames
        assert frames.layout is not None and frames.layout.n_sessions == 4
        held_out.append(_offsets_deg(frames.angle, s))
    spread = np.ptp(held_out)
    assert spread < 1.0
    # The frame from one reference frame, on the same tracks, does not keep it.
    before = []
    for s in deforming:
        g = prepare_session(session_input(s), Settings()).gaussians
        before.append(_one_reference_frame_deg(g.means, s))
    assert np.ptp(before) > 2.0 * max(spread, 0.5)


@pytest.mark.slow
def test_training_and_held_out_frames_share_the_layout_and_nothing_depends_on_test_frames(
    deforming,
):
    inputs = [replace(session_input(x), held_out=i == 4) for i, x in enumerate(deforming)]
    run = run_pipeline(inputs, ToolTissueModel(1), Settings())
    layouts = {id(r.tissue_frames.layout) for r in run.sessions}
    assert len(layouts) == 1
    layout = run.sessions[0].tissue_frames.layout
    assert layout.names == run.sessions[0].regions.names
    assert run.metrics["sessions"]["deforming_04"]["frame_conditioning"]["layout_sessions"] == 4
    # The held-out session's tracks do not reach the layout: changing them leaves the training
    # sessions' frames as they were.
    moved = replace(inputs[4].tracks, xy=inputs[4].tracks.xy + 5.0)
    again = run_pipeline(
        [*inputs[:4], replace(inputs[4], tracks=moved)], ToolTissueModel(1), Settings()
    )
    for a, b in zip(run.sessions[:4], again.sessions[:4], strict=True):
        np.testing.assert_array_equal(a.tissue_frames.angle, b.tissue_frames.angle)
    # The frame at t depends on frame t alone: moving the held-out session's later frames
    # leaves its earlier frames' axes alone.
    late = inputs[4].tracks.xy.copy()
    late[100:] += np.random.default_rng(0).normal(scale=4.0, size=late[100:].shape)
    third = run_pipeline(
        [*inputs[:4], replace(inputs[4], tracks=replace(inputs[4].tracks, xy=late))],
        ToolTissueModel(1),
        Settings(),
    )
    a, b = run.sessions[4].tissue_frames, third.sessions[4].tissue_frames
    np.testing.assert_array_equal(a.angle[:100], b.angle[:100])
    assert np.abs(a.angle[100:] - b.angle[100:]).max() > 0


@pytest.mark.slow
def test_regions_that_do_not_correspond_keep_their_own_layouts(deforming):
    s0, s1 = (session_input(x) for x in deforming[:2])
    renamed = replace(
        s1.annotation,
        landmarks=tuple(
            replace(lm, cluster=f"other_{lm.cluster}") if lm.cluster else lm
            for lm in s1.annotation.landmarks
        ),
    )
    run = run_pipeline(
        [s0, replace(s1, annotation=renamed, held_out=True)], ToolTissueModel(1), Settings()
    )
    f0, f1 = (r.tissue_frames for r in run.sessions)
    assert f0.layout.n_sessions == 1 and f1.layout.n_sessions == 1 and f0.layout is not f1.layout
    # The own layout is the session's Procrustes mean: tissue_frames on its Gaussians alone.
    g = run.sessions[1].gaussians
    np.testing.assert_allclose(
        f1.angle, tissue_frames(g.means, g.covariances, weights=g.valid).angle, atol=1e-12
    )
