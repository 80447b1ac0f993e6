import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tt_viz.geometry import apply_transform, rotation_matrix, transform_from_pose, wrap_angle
from tt_viz.io.landmarks import Annotation, Landmark
from tt_viz.tissue.frames import absolute_pose, relative_pose, tissue_frames
from tt_viz.tissue.regions import assign_regions, frame_ranges, region_gaussians


def _annotation(points, clusters):
    lms = [
        Landmark(id=f"p{i}", role="tissue", xy=tuple(p), cluster=c)
        for i, (p, c) in enumerate(zip(points, clusters, strict=True))
    ]
    lms += [
        Landmark(id="tool_tip", role="tool_tip", xy=(10.0, 10.0)),
        Landmark(id="tool_shaft_0", role="tool_shaft", xy=(0.0, 0.0)),
    ]
    return Annotation(frame=0, landmarks=tuple(lms))


def _layout(rng, n_regions=4, per=6):
    centres = np.array([[-150.0, -20.0], [-50.0, 10.0], [50.0, -10.0], [150.0, 20.0]])[:n_regions]
    pts = np.concatenate([c + rng.normal(scale=8.0, size=(per, 2)) for c in centres])
    labels = np.repeat(np.arange(n_regions), per)
    return pts, labels


def test_assign_regions_expert_and_kmeans():
    rng = np.random.default_rng(0)
    pts, labels = _layout(rng)
    clusters = [f"region_{k}" for k in labels]
    reg = assign_regions(_annotation(pts + 300, clusters))
    assert reg.names == ("region_0", "region_1", "region_2", "region_3")
    np.testing.assert_array_equal(reg.labels, labels)
    assert reg.expert.all()
    # Without labels, KMeans with k=4 finds the same blobs, numbered left to right.
    auto = assign_regions(_annotation(pts + 300, [None] * len(pts)), n_clusters=4)
    assert auto.names == ("auto_0", "auto_1", "auto_2", "auto_3")
    np.testing.assert_array_equal(auto.labels, labels)
    assert not auto.expert.any()
    with pytest.raises(ValueError, match="n_clusters"):
        assign_regions(_annotation(pts, [None] * len(pts)))
    with pytest.raises(ValueError, match="fewer than 2"):
        assign_regions(_annotation(pts[:3], ["a", "a", "b"]))


def test_region_gaussians_visible_only_and_carry():
    rng = np.random.default_rng(1)
    T, per = 5, 6
    pts, labels = _layout(rng, n_regions=2, per=per)
    xy = np.repeat(pts[None], T, axis=0) + rng.normal(size=(T, len(pts), 2))
    vis = np.ones((T, len(pts)), dtype=bool)
    vis[1, 0] = False  # region 0 loses one point at frame 1: still valid (5 >= 3)
    vis[2, :per] = False  # region 0 hidden at frame 2: carried from frame 1
    vis[0, per : per + 5] = False  # region 1 starts with 1 visible: taken from frame 1
    g = region_gaussians(xy, vis, labels, 2, min_points=3)
    sel = vis[1, :per]
    np.testing.assert_allclose(g.means[1, 0], xy[1, :per][sel].mean(0))
    np.testing.assert_allclose(g.covariances[1, 0], np.cov(xy[1, :per][sel].T))
    assert not g.valid[2, 0] and g.valid[1, 0]
    np.testing.assert_array_equal(g.means[2, 0], g.means[1, 0])
    assert not g.valid[0, 1]
    np.testing.assert_array_equal(g.means[0, 1], g.means[1, 1])
    assert g.n_visible[2, 0] == 0 and g.n_visible[0, 1] == 1
    assert np.isfinite(g.means).all() and np.isfinite(g.covariances).all()
    # A region never seen: the Gaussian of its points' estimates, flagged, with a warning.
    vis[:, :per] = False
    with pytest.warns(UserWarning, match=r"region\(s\) \[0\] never have 3 visible"):
        g = region_gaussians(xy, vis, labels, 2)
    np.testing.assert_allclose(g.means[:, 0], xy[:, :per].mean(axis=1))
    np.testing.assert_allclose(g.covariances[3, 0], np.cov(xy[3, :per].T))
    assert not g.valid[:, 0].any() and g.never_valid.tolist() == [True, False]
    assert (g.frames_since_valid[:, 0] == -1).all()
    with pytest.warns(UserWarning, match=r"\['left'\]"):
        region_gaussians(xy, vis, labels, 2, names=("left", "right"))


def _two_regions(T=14):
    """Region 0: 4 points, region 1: 2 points; positions change from frame to frame."""
    rng = np.random.default_rng(5)
    labels = np.array([0, 0, 0, 0, 1, 1])
    base = np.array([[0, 0], [10, 0], [0, 10], [10, 12], [50, 50], [60, 52]], dtype=float)
    xy = base[None] + rng.normal(scale=2.0, size=(T, 6, 2))
    return xy, np.ones((T, 6), dtype=bool), labels


def test_region_hidden_for_a_stretch_carries_the_last_gaussian_with_growing_covariance():
    xy, vis, labels = _two_regions()
    vis[5:10, :4] = False  # region 0 hidden for frames 5-9
    rate = 2.5
    g = region_gaussians(xy, vis, labels, 2, min_points=3, process_noise_px2=rate)
    mean4, cov4 = xy[4, :4].mean(axis=0), np.cov(xy[4, :4].T)
    np.testing.assert_allclose(g.means[4, 0], mean4)
    for k in range(5, 10):
        np.testing.assert_array_equal(g.means[k, 0], g.means[4, 0])  # frame 4's mean, exactly
        np.testing.assert_allclose(g.covariances[k, 0], cov4 + rate * (k - 4) * np.eye(2))
        assert not g.valid[k, 0] and g.frames_since_valid[k, 0] == k - 4
    np.testing.assert_allclose(g.covariances[10, 0], np.cov(xy[10, :4].T))  # seen again
    assert g.valid[10:, 0].all() and (g.frames_since_valid[10:, 0] == 0).all()
    assert g.valid[:, 1].all() and (g.frames_since_valid[:, 1] == 0).all()
    np.testing.assert_array_equal(g.n_visible[5:10, 0], 0)
    # Hidden at the start: the first valid Gaussian, grown with the distance to it.
    vis[:3, :4] = False
    g = region_gaussians(xy, vis, labels, 2, process_noise_px2=rate)
    np.testing.assert_array_equal(g.frames_since_valid[:4, 0], [3, 2, 1, 0])
    np.testing.assert_allclose(g.covariances[0, 0], np.cov(xy[3, :4].T) + 3 * rate * np.eye(2))
    np.testing.assert_array_equal(g.means[0, 0], g.means[3, 0])


def test_two_point_region_is_valid_with_both_points_visible():
    xy, vis, labels = _two_regions()
    vis[3, 4] = False  # region 1 (2 landmarks) loses one point at frame 3
    g = region_gaussians(xy, vis, labels, 2, min_points=3)
    np.testing.assert_array_equal(g.min_visible, [3, 2])
    assert g.valid[:, 1].sum() == len(xy) - 1 and not g.valid[3, 1]
    np.testing.assert_allclose(g.means[2, 1], xy[2, 4:].mean(axis=0))
    np.testing.assert_allclose(g.covariances[2, 1], np.cov(xy[2, 4:].T))
    np.testing.assert_allclose(g.covariances[3, 1], np.cov(xy[2, 4:].T) + 1.0 * np.eye(2))
    # min_points is never below 2, whatever the region size.
    with pytest.raises(ValueError, match="at least 2"):
        region_gaussians(xy, vis, labels, 2, min_points=1)
    with pytest.raises(ValueError, match="process_noise_px2"):
        region_gaussians(xy, vis, labels, 2, process_noise_px2=-1.0)


def test_nan_coordinates_of_a_hidden_point_stay_out_of_its_region():
    # Bug: 0 * NaN is NaN, so one hidden point without coordinates made its region's mean NaN
    # while the region was still marked valid.
    xy, vis, labels = _two_regions()
    vis[3, 1] = False
    xy[3, 1] = np.nan
    g = region_gaussians(xy, vis, labels, 2, min_points=3)
    assert g.valid[3, 0] and np.isfinite(g.means).all() and np.isfinite(g.covariances).all()
    seen = xy[3, [0, 2, 3]]
    np.testing.assert_allclose(g.means[3, 0], seen.mean(axis=0))
    np.testing.assert_allclose(g.covariances[3, 0], np.cov(seen.T))
    # A point marked visible with a NaN coordinate is not used either.
    xy[4, 2, 0] = np.nan
    g = region_gaussians(xy, vis, labels, 2, min_points=3)
    assert g.n_visible[4, 0] == 3 and np.isfinite(g.means).all()
    np.testing.assert_allclose(g.means[4, 0], xy[4, [0, 1, 3]].mean(axis=0))


def test_frame_ranges_are_inclusive_runs():
    flags = np.array([1, 1, 0, 0, 1, 0, 1], dtype=bool)
    assert frame_ranges(flags).tolist() == [[0, 1], [4, 4], [6, 6]]
    assert frame_ranges(np.zeros(4, bool)).shape == (0, 2)
    assert frame_ranges(np.ones(4, bool)).tolist() == [[0, 3]]


def test_reference_frame_recovers_rigid_motion():
    rng = np.random.default_rng(2)
    pts, labels = _layout(rng)
    means0 = np.stack([pts[labels == k].mean(0) for k in range(4)])
    T = 60
    angles = np.linspace(0, np.radians(170), T)  # beyond 90°: sign must follow continuously
    shift = np.stack([np.linspace(300, 350, T), np.linspace(250, 200, T)], -1)
    G = transform_from_pose(shift, angles)
    means = apply_transform(G, np.repeat(means0[None], T, 0))
    f = tissue_frames(means)
    np.testing.assert_allclose(
        f.origin, apply_transform(G, means0.mean(0)[None, None])[:, 0], atol=1e-9
    )
    # The frame turns exactly with the tissue.
    np.testing.assert_allclose(wrap_angle(f.angle - f.angle[0] - angles), 0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(f.axes), 1.0)
    # Frame 0's first axis points from region 0 towards region 3.
    assert (means[0, 3] - means[0, 0]) @ f.axes[0, :, 0] > 0
    # A pose fixed in the tissue has a constant relative pose.
    p_local = np.array([20.0, -35.0])
    xy = apply_transform(G, np.repeat(p_local[None, None], T, 0))[:, 0]
    rel, rel_angle = relative_pose(xy, 0.3 + angles, f)
    np.testing.assert_allclose(rel - rel[0], 0, atol=1e-9)
    np.testing.assert_allclose(wrap_angle(rel_angle - rel_angle[0]), 0, atol=1e-9)
    back, back_angle = absolute_pose(rel, rel_angle, f)
    np.testing.assert_allclose(back, xy, atol=1e-9)
    np.testing.assert_allclose(wrap_angle(back_angle - 0.3 - angles), 0, atol=1e-9)
    # With a scale per frame (a scaled tissue frame's): positions divided by it, and back.
    scale = np.linspace(0.5, 2.0, T)
    scaled, scaled_angle = relative_pose(xy, 0.3 + angles, f, scale)
    np.testing.assert_allclose(scaled * scale[:, None], rel, atol=1e-9)
    np.testing.assert_array_equal(scaled_angle, rel_angle)
    back, _ = absolute_pose(scaled, scaled_angle, f, scale)
    np.testing.assert_allclose(back, xy, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.5, 3.0))
def test_reference_frame_never_flips_under_noise(seed, noise):
    rng = np.random.default_rng(seed)
    pts, labels = _layout(rng)
    means0 = np.stack([pts[labels == k].mean(0) for k in range(4)])
    T = 80
    angles = np.cumsum(rng.normal(scale=0.05, size=T))
    G = transform_from_pose(rng.normal(scale=5, size=(T, 2)).cumsum(0), angles)
    means = apply_transform(G, np.repeat(means0[None], T, 0)) + rng.normal(
        scale=noise, size=(T, 4, 2)
    )
    f = tissue_frames(means)
    step = np.degrees(np.abs(wrap_angle(np.diff(f.angle))))
    assert step.max() < 20.0  # noise moves it a little, never by 90° or 180°
    np.testing.assert_allclose(wrap_angle(f.angle - f.angle[0] - (angles - angles[0])), 0, atol=0.1)


def test_reference_frame_keeps_axis_order_when_spreads_cross():
    # Two regions' worth of anisotropy that swaps: the major axis exchanges with the minor one
    # half way; the frame's first axis must keep following the same physical direction.
    T = 41
    a = np.linspace(60.0, 40.0, T)  # spread along x
    b = np.linspace(40.0, 60.0, T)  # spread along y
    means = (
        np.stack(
            [
                np.stack([-a, np.zeros(T)], -1),
                np.stack([a, np.zeros(T)], -1),
                np.stack([np.zeros(T), -b], -1),
                np.stack([np.zeros(T), b], -1),
            ],
            axis=1,
        )
        + 200.0
    )
    f = tissue_frames(means)
    # The session's layout is isotropic on average (which axis comes first is a convention):
    # the first axis keeps to one of the two physical directions through the crossing.
    e1 = f.axes[:, :, 0]
    along_x = np.abs(e1 @ [1.0, 0.0])
    np.testing.assert_allclose(np.minimum(along_x, np.abs(e1 @ [0.0, 1.0])), 0.0, atol=1e-9)
    np.testing.assert_allclose(along_x, along_x[0], atol=1e-9)


def test_reference_frame_two_regions_and_one_region():
    means = np.array([[[100.0, 100.0], [200.0, 200.0]]])
    f = tissue_frames(means)
    np.testing.assert_allclose(f.axes[0, :, 0], np.array([1, 1]) / np.sqrt(2))
    np.testing.assert_allclose(f.origin[0], [150, 150])
    cov = (rotation_matrix(0.4) @ np.diag([25.0, 4.0]) @ rotation_matrix(0.4).T)[None, None]
    f1 = tissue_frames(np.array([[[10.0, 20.0]]]), cov)
    assert np.isclose(abs(np.cos(f1.angle[0] - 0.4)), 1.0)
    np.testing.assert_allclose(f1.spread[0], [5.0, 2.0])
    with pytest.raises(ValueError, match="covariances"):
        tissue_frames(np.array([[[10.0, 20.0]]]))
