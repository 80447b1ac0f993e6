"""The tissue reference frame where the region layout passes through (near) isotropy (issue 8).

The frame's orientation must follow the layout's true rotation: no frame-to-frame step more than
a few degrees beyond the true step, and the total rotation within a few degrees of the true one,
whatever the spreads do; where the layout moves rigidly it must be exactly the paper's PCA frame.
"""

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tt_viz.geometry import rotation_matrix, wrap_angle
from tt_viz.io.landmarks import Annotation, Landmark
from tt_viz.io.tracks import Tracks
from tt_viz.pipeline import tissue_stage
from tt_viz.records import Settings
from tt_viz.report import isotropic_lines
from tt_viz.tissue.frames import CONDITIONING_THRESHOLD, frame_conditioning_summary, tissue_frames

DEG = np.pi / 180.0


def _whitened(rng, k):
    """K >= 3 centred points (K, 2) with unit spread along x and y and none across."""
    p = rng.normal(size=(k, 2))
    p -= p.mean(axis=0)
    w, v = np.linalg.eigh(p.T @ p / k)
    return p @ v @ np.diag(w**-0.5) @ v.T


def _means(base, sx, sy, theta, noise=0.0, rng=None):
    """``base`` (K, 2) stretched by (sx, sy) (T,), turned by theta (T,), moved, noisy: (T, K, 2).

    For a whitened ``base`` the stretch has no rotation part, so ``theta`` is the layout's whole
    rotation."""
    T = theta.shape[0]
    scaled = base[None] * np.stack([sx, sy], axis=-1)[:, None, :]
    out = np.einsum("tij,tkj->tki", rotation_matrix(theta), scaled)
    out += np.stack([np.linspace(300, 340, T), np.linspace(250, 220, T)], axis=-1)[:, None]
    if noise:
        out += rng.normal(scale=noise, size=out.shape)
    return out


def _extra_steps_deg(angle, theta):
    """|frame step - true step| per frame, degrees, shape (T-1,)."""
    return np.degrees(np.abs(wrap_angle(np.diff(angle) - np.diff(theta))))


def _total_error_deg(angle, theta):
    """Unwrapped total rotation of the frame minus the true total rotation, degrees."""
    got = np.unwrap(angle)
    return float(np.degrees((got[-1] - got[0]) - (theta[-1] - theta[0])))


def _crossing(T):
    s = np.linspace(0.0, 1.0, T)
    return 100.0 - 20.0 * s, 80.0 + 20.0 * s


@settings(max_examples=150, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    k=st.integers(2, 6),
    offset=st.floats(-np.pi, np.pi),
    rate_deg=st.floats(-3.0, 3.0),
    wobble_deg=st.floats(0.0, 20.0),
    noise=st.floats(0.1, 1.0),
    crossing=st.booleans(),
)
def test_frame_follows_the_true_rotation(seed, k, offset, rate_deg, wobble_deg, noise, crossing):
    """Random layouts of 2-6 regions, a random constant offset plus a smooth rotation (up to
    about 4°/frame), spreads that cross (100:80 -> 80:100) or a rigid layout, 0.1-1 px noise."""
    rng = np.random.default_rng(seed)
    T = 90
    i = np.arange(T)
    theta = offset + rate_deg * DEG * i + wobble_deg * DEG * np.sin(2 * np.pi * i / T)
    if k == 2:  # two points: the stretch runs along their line, so it turns nothing
        base = np.array([[-1.0, 0.0], [1.0, 0.0]])
    elif crossing:
        base = _whitened(rng, k)
    else:
        base = rng.normal(size=(k, 2))
        base -= base.mean(axis=0)
        base /= np.sqrt((base**2).sum(axis=1).mean())  # rms radius 1
    sx, sy = _crossing(T) if crossing else (np.full(T, 100.0), np.full(T, 100.0))
    f = tissue_frames(_means(base, sx, sy, theta, noise, rng))
    assert np.isfinite(f.axes).all()
    np.testing.assert_allclose(np.linalg.det(f.axes), 1.0)
    assert _extra_steps_deg(f.angle, theta).max() < 3.0
    assert abs(_total_error_deg(f.angle, theta)) < 3.0


def test_issue_45_degree_crossing_layout_no_longer_ends_90_off():
    # Four regions on the layout's axes, the whole layout turned by 45°, spreads 100:80 ->
    # 80:100 over 41 frames (the middle one exactly isotropic). The old eigenvector matching
    # ended with its first axis 90° off; the frame must not move at all. Its layout (the
    # session's Procrustes mean) is isotropic here, so which of the layout's two axes is the
    # first is a convention: one of them, the same in every frame.
    T = 41
    base = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]]) * np.sqrt(2.0)
    theta = np.full(T, np.pi / 4)
    f = tissue_frames(_means(base, *_crossing(T), theta))
    np.testing.assert_allclose(np.ptp(np.unwrap(f.angle)), 0.0, atol=1e-9)
    np.testing.assert_allclose(_wrap_quarter_deg(f.angle[0] - np.pi / 4), 0.0, atol=1e-7)
    assert f.reference is None and f.layout is not None and f.layout.conditioning < 1e-6
    # The first axis stays on one tissue direction, principal at one end and minor at the
    # other; conditioning reports the isotropic middle frame.
    assert (f.spread[0, 0] > f.spread[0, 1]) != (f.spread[-1, 0] > f.spread[-1, 1])
    assert f.conditioning[T // 2] < 1e-9
    np.testing.assert_allclose(f.conditioning[[0, -1]], (1 - 0.8**2) / (1 + 0.8**2))
    # A stretch is no similarity motion: the coherence drops a little, least at the ends.
    assert (f.coherence < 1.0).all() and f.coherence.min() > 0.97
    assert f.coherence.argmax() == T // 2


def _wrap_quarter_deg(angle):
    """Angles wrapped to [-45°, 45°), in degrees: equal up to a multiple of 90°."""
    return np.degrees(np.mod(angle + np.pi / 4, np.pi / 2) - np.pi / 4)


@pytest.mark.parametrize("ratio", [1.0, 0.99, 0.95])
def test_near_isotropic_layout_jitter_is_bounded(ratio):
    worst = 0.0
    for seed in range(20):
        rng = np.random.default_rng(seed)
        T = 100
        theta = np.full(T, rng.uniform(-np.pi, np.pi))
        base = _whitened(rng, int(rng.integers(3, 7)))
        means = _means(base, np.full(T, 100.0), np.full(T, 100.0 * ratio), theta, 0.5, rng)
        f = tissue_frames(means)
        worst = max(worst, _extra_steps_deg(f.angle, theta).max())
        assert (f.conditioning < CONDITIONING_THRESHOLD).all()
    assert worst < 1.5  # the old matching jumped by up to 45° per frame here


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    k=st.integers(2, 6),
    offset=st.floats(-np.pi, np.pi),
    turn=st.floats(-2 * np.pi, 2 * np.pi),
)
def test_rigid_anisotropic_layout_gives_the_papers_pca_axes_exactly(seed, k, offset, turn):
    rng = np.random.default_rng(seed)
    base = rng.normal(scale=60.0, size=(k, 2))
    base -= base.mean(axis=0)
    w0 = np.linalg.eigvalsh(base.T @ base)
    if (w0[1] - w0[0]) / (w0[1] + w0[0]) < 0.05:
        base[:, 0] *= 2.0  # keep the principal axis defined (the paper's frame needs it)
    T = 50
    theta = offset + np.linspace(0.0, turn, T)
    means = _means(base, np.ones(T), np.ones(T), theta)
    f = tissue_frames(means)
    d = means - means.mean(axis=1, keepdims=True)
    evals, evecs = np.linalg.eigh(np.einsum("tki,tkj->tij", d, d) / k)
    major = evecs[..., 1]
    # e1 is the principal direction (up to its sign), e2 the minor one, spreads the eigenvalues.
    np.testing.assert_allclose(np.abs(np.sum(f.axes[:, :, 0] * major, -1)), 1.0, atol=1e-9)
    np.testing.assert_allclose(f.spread**2, evals[:, ::-1], rtol=1e-9, atol=1e-9 * evals.max())
    # The sign: at frame 0 e1 points towards the later regions; then it turns with the tissue.
    assert np.sum((np.arange(k) - (k - 1) / 2) * (d[0] @ f.axes[0, :, 0])) > 0
    np.testing.assert_allclose(wrap_angle(f.angle - f.angle[0] - (theta - theta[0])), 0, atol=1e-9)
    assert f.reference is None and f.layout.n_frames == T
    np.testing.assert_allclose(f.coherence, 1.0, atol=1e-9)
    np.testing.assert_allclose(f.residual, 0.0, atol=1e-9 * np.abs(base).max())
    if f.conditioning[0] >= CONDITIONING_THRESHOLD:
        np.testing.assert_allclose(f.pca_offset, 0.0, atol=1e-9)


def test_deforming_layout_turns_with_its_rotation_part_and_reports_the_pca_offset():
    # A sheared layout: its principal axis turns by a few degrees, its best-fit rotation by
    # less. The frame takes the rotation from the session's layout into each frame; pca_offset
    # tells how far that is from the frame's own PCA axis, residual how far it is from a
    # similarity of the layout.
    T = 30
    base = np.array([[-100.0, 0.0], [-30.0, 10.0], [30.0, -10.0], [100.0, 0.0]])
    A = np.tile(np.eye(2), (T, 1, 1))
    A[:, 1, 0] = np.linspace(0.0, 0.1, T)
    means = np.einsum("tij,kj->tki", A, base) + 200.0
    f = tissue_frames(means)
    d = means - means.mean(axis=1, keepdims=True)
    major = np.linalg.eigh(np.einsum("tki,tkj->tij", d, d))[1][..., 1]
    pca = np.arctan2(major[:, 1], major[:, 0])
    np.testing.assert_allclose(f.pca_offset, wrap_angle(2 * (pca - f.angle)) / 2, atol=1e-12)
    assert np.degrees(np.abs(f.pca_offset)).max() < 1.0
    # Each frame's rotation is the 2D Kabsch rotation of the layout onto it (an SVD here).
    layout = f.layout.points
    for t in (0, T // 2, T - 1):
        u, _, vt = np.linalg.svd(d[t].T @ layout)
        R = u @ vt
        np.testing.assert_allclose(
            wrap_angle(f.angle[t] - f.layout.angle - np.arctan2(R[1, 0], R[0, 0])), 0, atol=1e-9
        )
    # The frame turns by less than the principal axis does, in the same sense.
    turned, pca_turned = wrap_angle(f.angle[-1] - f.angle[0]), wrap_angle(pca[-1] - pca[0])
    assert 0 < turned < pca_turned
    assert (f.residual > 0).all() and f.residual.max() < 10.0


def test_region_weights_keep_a_carried_region_from_turning_the_frame():
    rng = np.random.default_rng(3)
    T = 40
    base = rng.normal(scale=60.0, size=(4, 2))
    theta = np.linspace(0.0, 0.6, T)
    means = _means(base, np.ones(T), np.ones(T), theta)
    valid = np.ones((T, 4), dtype=bool)
    valid[10:25, 1] = False
    means[10:25, 1] = means[9, 1]  # carried: the last valid mean, stale
    weighted = tissue_frames(means, weights=valid)
    np.testing.assert_allclose(
        wrap_angle(weighted.angle - weighted.angle[0] - theta), 0.0, atol=1e-9
    )
    unweighted = tissue_frames(means)
    assert np.abs(wrap_angle(unweighted.angle - unweighted.angle[0] - theta)).max() > 0.01
    # The origin and the spreads are still of all the regions' means (carried ones included).
    np.testing.assert_allclose(weighted.origin, means.mean(axis=1))


def test_non_finite_means_never_give_nan_axes():
    rng = np.random.default_rng(4)
    T = 20
    base = rng.normal(scale=50.0, size=(3, 2))
    theta = np.linspace(0.0, 0.5, T)
    means = _means(base, np.ones(T), np.ones(T), theta)
    means[5, 0] = np.nan  # one region lost
    means[8] = np.nan  # every region lost
    means[9, :2] = np.inf  # only one left: no rotation can be estimated
    f = tissue_frames(means)
    for a in (f.origin, f.angle, f.axes, f.spread, f.conditioning):
        assert np.isfinite(a).all()
    np.testing.assert_array_equal(f.origin[8], f.origin[7])
    np.testing.assert_allclose(f.origin[5], means[5, 1:].mean(axis=0))
    # Where the rotation could be estimated it is exact; where not, the last one is carried.
    ok = np.setdiff1d(np.arange(T), [8, 9])
    np.testing.assert_allclose(wrap_angle(f.angle - f.angle[0] - theta)[ok], 0.0, atol=1e-9)
    np.testing.assert_allclose(f.angle[[8, 9]], f.angle[7])
    assert np.isnan(f.coherence[[8, 9]]).all()
    with pytest.raises(ValueError, match="no finite"):
        tissue_frames(np.full((3, 2, 2), np.nan))


def test_orientation_comes_from_the_session_layout_not_its_first_frame():
    # Isotropic at the start, anisotropic later: the session's layout (its Procrustes mean) is
    # anisotropic along the stretched axis, and its axes define the frame from frame 0 on.
    T = 30
    base = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]])
    sx = np.linspace(80.0, 120.0, T)
    theta = np.full(T, 0.3)
    f = tissue_frames(_means(base, sx, np.full(T, 80.0), theta))
    assert f.conditioning[0] < CONDITIONING_THRESHOLD
    assert f.reference is None and f.layout.conditioning >= CONDITIONING_THRESHOLD
    np.testing.assert_allclose(wrap_angle(f.angle - 0.3), 0.0, atol=1e-9)
    # The layout fitted on the later frames alone gives the same axes.
    late = tissue_frames(_means(base, sx, np.full(T, 80.0), theta), layout_frames=sx > 100)
    np.testing.assert_allclose(late.angle, f.angle, atol=1e-9)


def test_one_region_carries_its_orientation_through_isotropy():
    T = 60
    s = np.linspace(0.0, 1.0, T)
    big, small = 100.0 - 20.0 * s, 80.0 + 20.0 * s  # covariance spreads cross
    R = rotation_matrix(np.pi / 4)
    cov = np.einsum(
        "ij,tjk,lk->til",
        R,
        np.stack([np.diag([a**2, b**2]) for a, b in zip(big, small, strict=True)]),
        R,
    )
    rng = np.random.default_rng(0)
    noise = rng.normal(scale=5.0, size=(T, 2, 2))
    cov = cov + (noise + noise.transpose(0, 2, 1)) / 2
    f = tissue_frames(np.full((T, 1, 2), 100.0), cov[:, None])
    # Well-conditioned frames follow the covariance's axes; the others carry; nothing turns 90°.
    assert np.degrees(np.abs(wrap_angle(f.angle - np.pi / 4))).max() < 1.0
    assert (f.conditioning < CONDITIONING_THRESHOLD).any()
    assert np.isnan(f.coherence).all()
    # A rigidly rotating anisotropic covariance: its principal axis exactly.
    theta = np.linspace(0.0, 2.5, T)
    Rt = rotation_matrix(theta)
    cov = np.einsum("tij,jk,tlk->til", Rt, np.diag([400.0, 100.0]), Rt)
    f = tissue_frames(np.zeros((T, 1, 2)), cov[:, None])
    np.testing.assert_allclose(wrap_angle(f.angle - theta), 0.0, atol=1e-9)
    np.testing.assert_allclose(f.spread, np.tile([20.0, 10.0], (T, 1)), atol=1e-9)


def test_two_regions_frame_is_the_line_through_them():
    T = 25
    theta = np.linspace(-3.0, 3.0, T)  # more than a full half-turn
    base = np.array([[-40.0, 0.0], [40.0, 0.0]])
    means = _means(base, np.ones(T), np.ones(T), theta, 0.0)
    f = tissue_frames(means)
    line = means[:, 1] - means[:, 0]
    np.testing.assert_allclose(
        f.axes[:, :, 0], line / np.linalg.norm(line, axis=1)[:, None], atol=1e-12
    )
    np.testing.assert_allclose(f.conditioning, 1.0)


def test_tissue_frames_validates_its_arguments():
    means = np.zeros((4, 3, 2)) + np.arange(3)[None, :, None] * [1.0, 0.5]
    with pytest.raises(ValueError, match="min_conditioning"):
        tissue_frames(means, min_conditioning=1.0)
    with pytest.raises(ValueError, match="weights of shape"):
        tissue_frames(means, weights=np.ones((4, 2)))
    with pytest.raises(ValueError, match=">= 0"):
        tissue_frames(means, weights=-np.ones((4, 3)))
    with pytest.raises(ValueError, match="covariances of shape"):
        tissue_frames(means[:, :1], np.zeros((4, 2, 2, 2)))
    f = tissue_frames(means)
    sub = f.subset(np.array([True, False, True, False]))
    assert sub.origin.shape == (2, 2) and sub.conditioning.shape == (2,)
    assert sub.reference == f.reference
    np.testing.assert_allclose(sub.anisotropy, f.anisotropy[[0, 2]])


# --- the pipeline's report ----------------------------------------------------------------------


def _session(centres, T=30, seed=0):
    """An annotation of regions of 3 landmarks around ``centres`` (K, 2) plus a tool, and tracks
    of the landmarks still but for 0.5 px of noise."""
    rng = np.random.default_rng(seed)
    offsets = np.array([[-6.0, -4.0], [6.0, -3.0], [0.0, 7.0]])
    pts = (centres[:, None, :] + offsets[None]).reshape(-1, 2)
    lms = [
        Landmark(id=f"p{i}", role="tissue", xy=tuple(p), cluster=f"region_{i // 3}")
        for i, p in enumerate(pts)
    ]
    lms += [
        Landmark(id="tool_tip", role="tool_tip", xy=(20.0, 20.0)),
        Landmark(id="tool_shaft_0", role="tool_shaft", xy=(5.0, 5.0)),
    ]
    annotation = Annotation(frame=0, landmarks=tuple(lms))
    xy = np.array([lm.xy for lm in lms])[None] + rng.normal(scale=0.5, size=(T, len(lms), 2))
    ids = np.array([lm.id for lm in lms])
    return annotation, Tracks(xy=xy, visible=np.ones((T, len(lms)), dtype=bool), ids=ids)


def test_tissue_stage_warns_when_the_layout_is_too_isotropic_for_a_pca_frame():
    square = np.array([[200.0, 200.0], [300.0, 200.0], [300.0, 300.0], [200.0, 300.0]])
    annotation, tracks = _session(square)
    with pytest.warns(UserWarning, match=r"session 'iso'.*too isotropic for principal axes"):
        _, _, frames = tissue_stage(annotation, tracks, Settings(), session="iso")
    s = frame_conditioning_summary(frames)
    assert s["too_isotropic"] and s["fraction_below"] == 1.0
    assert s["threshold"] == CONDITIONING_THRESHOLD and s["max"] < CONDITIONING_THRESHOLD
    assert s["layout_conditioning"] < CONDITIONING_THRESHOLD and s["layout_sessions"] == 1
    assert s["reference_frame"] is None and 0 < s["residual_median_px"] < 2.0
    assert 0.9 < s["coherence_min"] <= 1.0 and s["pca_offset_max_deg"] is None
    # The CLI and the recording's summary name the session.
    metrics = {"sessions": {"iso": {"frames": 30, "frame_conditioning": s}}}
    assert "iso: region layout too isotropic" in "\n".join(isotropic_lines(metrics))
    assert any(
        "iso: region layout too isotropic" in line and "convention" in line
        for line in isotropic_lines(metrics, markdown=True)
    )
    # A clearly anisotropic layout: no warning, nothing listed.
    line = np.array([[100.0, 200.0], [200.0, 210.0], [300.0, 190.0], [400.0, 200.0]])
    annotation, tracks = _session(line)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _, _, frames = tissue_stage(annotation, tracks, Settings(), session="line")
    s = frame_conditioning_summary(frames)
    assert not s["too_isotropic"] and s["fraction_below"] == 0.0 and s["reference_frame"] is None
    assert s["pca_offset_max_deg"] < 1.0
    metrics = {"sessions": {"line": {"frames": 30, "frame_conditioning": s}}}
    assert isotropic_lines(metrics) == [] and isotropic_lines(metrics, markdown=True) == []
