"""3D from depth against exact ground truth: lifted landmarks, the 3D tissue frame, the tool's
distance from the surface, point clouds; and the small functions by hand."""

from __future__ import annotations

import numpy as np
import pytest

from tt_viz.geometry.camera import Pinhole
from tt_viz.io.session import load_session
from tt_viz.synthetic import DepthConfig, SceneConfig, make_session, scene_depth, write_session
from tt_viz.tissue.frame3d import region_means_3d, tissue_frames_3d
from tt_viz.tissue.regions import assign_regions
from tt_viz.tissue.surface import (
    contact_frames,
    lift_points,
    lift_tracks,
    point_cloud,
    sample_depth,
    surface_near,
    surface_point,
    tool_distances,
    tool_surface_distance,
    tool_tip_depth,
)

CFG = SceneConfig(n_frames=30)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cos = np.einsum("ti,ti->t", a, b) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


@pytest.fixture(scope="module")
def scene():
    s = make_session(11, config=CFG)
    d = scene_depth(s)
    masks = [s.tool_mask(k) for k in range(s.n_frames)]
    maps = [d.depth(k, masks[k]) for k in range(s.n_frames)]
    return s, d, masks, maps


def _lift_all(s, d, masks, maps):
    return np.stack(
        [
            lift_points(d.camera, maps[k], s.tracks.xy[k], tool_mask=masks[k])
            for k in range(len(maps))
        ]
    )


def test_lifted_landmarks_within_one_percent_of_the_true_depth(scene):
    s, d, masks, maps = scene
    lifted = _lift_all(s, d, masks, maps)
    truth = d.landmarks_3d()
    tissue = s.annotation.indices("tissue")
    vis = s.tracks.visible[:, tissue]
    z, zt = lifted[:, tissue, 2][vis], truth[:, tissue, 2][vis]
    assert np.isfinite(z).all()
    rel = np.abs(z - zt) / zt
    assert rel.max() < 0.01
    assert np.median(rel) < 1e-3
    # x and y follow from the depth: the whole point is as close.
    err = np.linalg.norm(lifted[:, tissue][vis] - truth[:, tissue][vis], axis=-1)
    assert (err / zt).max() < 0.011


def test_landmarks_lifted_from_the_written_files_too(scene, tmp_path):
    s, d, _, _ = scene
    folder = write_session(s, tmp_path / "s", depth=d)
    session = load_session(folder, depth_scale=0.01)
    tissue = s.annotation.indices("tissue")
    cam = session.camera.intrinsics
    for k, (depth, mask) in enumerate(zip(session.iter_depth(), session.iter_masks(), strict=True)):
        p = lift_points(cam, depth, s.tracks.xy[k, tissue], tool_mask=mask)
        vis = s.tracks.visible[k, tissue]
        zt = d.landmarks_3d()[k, tissue, 2]
        assert (np.abs(p[vis, 2] - zt[vis]) / zt[vis]).max() < 0.01


def test_3d_tissue_frame_normal_within_two_degrees(scene):
    s, d, masks, maps = scene
    regions = assign_regions(s.annotation)
    idx = regions.landmark_index
    lifted = _lift_all(s, d, masks, maps)[:, idx]
    means = region_means_3d(lifted, regions.labels, regions.n_regions, s.tracks.visible[:, idx])
    frames = tissue_frames_3d(means)
    assert _angle_deg(frames.normal, d.normal).max() < 2.0
    # Carried by the Kabsch rotation alone (no per-frame PCA normal) it holds too.
    carried = tissue_frames_3d(means, min_planarity=1.0)
    assert np.isnan(carried.pca_normal).all()
    assert _angle_deg(carried.normal, d.normal).max() < 2.0
    # Right-handed orthonormal axes, the normal towards the camera, e1 in the plane.
    np.testing.assert_allclose(np.linalg.det(frames.axes), 1.0, atol=1e-9)
    np.testing.assert_allclose(
        np.einsum("tji,tjk->tik", frames.axes, frames.axes),
        np.tile(np.eye(3), (30, 1, 1)),
        atol=1e-9,
    )
    assert (np.einsum("ti,ti->t", frames.normal, frames.origin) < 0).all()
    assert np.abs(np.einsum("ti,ti->t", frames.axes[:, :, 0], d.normal)).max() < np.sin(
        np.radians(2)
    )


def test_tool_to_surface_distance_within_half_a_millimetre(scene):
    s, d, masks, maps = scene
    dist = np.array(
        [tool_surface_distance(d.camera, maps[k], s.tool_xy[k], masks[k])[0] for k in range(30)]
    )
    truth = d.tip_height
    assert np.isfinite(dist).all()
    assert np.abs(dist - truth).max() < 0.5
    assert (truth == 0).any() and (truth > 4).any()  # the scene touches and hovers
    tips = np.stack(
        [tool_surface_distance(d.camera, maps[k], s.tool_xy[k], masks[k])[1] for k in range(30)]
    )
    assert np.linalg.norm(tips - d.tip_3d(), axis=-1).max() < 0.5
    # Contact below 1 mm: the same frames as the truth's, away from the threshold.
    clear = np.abs(truth - 1.0) > 0.5
    np.testing.assert_array_equal(contact_frames(dist, 1.0)[clear], (truth < 1.0)[clear])


def test_point_cloud_budget_tool_and_surface(scene):
    s, d, masks, maps = scene
    rgb, mask = s.render(3)
    cloud = point_cloud(d.camera, maps[3], rgb, mask, budget=5000)
    assert 0.8 * 5000 < cloud.n_points <= 5000
    cols, rows = cloud.pixels.T
    assert not mask[rows, cols].any()
    np.testing.assert_array_equal(cloud.colors, rgb[rows, cols])
    # Every point lies on the true plane (float32 rounding apart).
    off = cloud.positions.astype(np.float64) @ d.normal[3] - d.offset[3]
    assert np.abs(off).max() < 1e-3
    np.testing.assert_allclose(
        cloud.positions[:, 2], d.tissue_depth_at(3, cloud.pixels + 0.5), rtol=1e-6
    )
    full = point_cloud(d.camera, maps[3], tool_mask=masks[3], budget=10**7)
    assert full.n_points == int((np.isfinite(maps[3]) & ~masks[3]).sum())


def test_sample_depth_by_hand():
    depth = np.full((9, 9), 10.0)
    depth[4, 4] = 1000.0  # an outlier: the median ignores it
    depth[0:3, 0:3] = np.nan  # no depth at all there
    exclude = np.zeros((9, 9), bool)
    exclude[:, 7:] = True
    got = sample_depth(
        depth, [[4.5, 4.5], [1.5, 1.5], [8.5, 4.5], [-5.0, 2.0]], radius=1, exclude=exclude
    )
    assert got[0] == 10.0
    assert np.isnan(got[1])  # all invalid
    assert np.isnan(got[2])  # all excluded
    assert np.isnan(got[3])  # outside the image
    assert np.isnan(sample_depth(depth, [np.nan, 1.0]))


def test_tool_tip_depth_is_exact_on_a_linear_tool():
    y, x = np.mgrid[0:40, 0:40] + 0.5
    depth = 50.0 + 0.1 * x - 0.05 * y
    mask = x > 20.0  # the tool lies right of its tip at x = 20
    assert tool_tip_depth(depth, [20.0, 20.0], mask) == pytest.approx(50.0 + 2.0 - 1.0)
    assert np.isnan(tool_tip_depth(depth, [20.0, 20.0], np.zeros_like(mask)))


def test_surface_near_a_plane_and_its_distance_by_hand():
    cam = Pinhole.from_hwf(100, 120, 100.0)
    depth = np.full((100, 120), 50.0)  # a fronto-parallel plane at z = 50
    patch = surface_near(cam, depth, [60.0, 50.0], radius=10)
    np.testing.assert_allclose(patch.normal, [0, 0, -1], atol=1e-12)
    assert patch.distance([0.0, 0.0, 47.0]) == pytest.approx(3.0)
    np.testing.assert_allclose(patch.intersect([0.1, 0.2, 1.0]), [5.0, 10.0, 50.0])
    assert surface_near(cam, np.full((100, 120), np.nan), [60.0, 50.0]) is None


def test_contact_frames_by_hand():
    got = contact_frames([3.0, 0.9, 0.0, -0.2, np.nan, 1.0], 1.0)
    np.testing.assert_array_equal(got, [False, True, True, True, False, False])
    with pytest.raises(ValueError, match="threshold"):
        contact_frames([1.0], 0.0)


def test_region_means_3d_by_hand():
    pts = np.array([[[0, 0, 10], [2, 0, 10], [5, 5, 5], [np.nan, 0, 0]]], dtype=float)
    means = region_means_3d(pts, [0, 0, 1, 2], 3, [[True, True, True, True]])
    np.testing.assert_array_equal(means[0, 0], [1, 0, 10])
    np.testing.assert_array_equal(means[0, 1], [5, 5, 5])
    assert np.isnan(means[0, 2]).all()


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def test_3d_frame_turns_with_the_layout_and_keeps_its_axis_where_the_spreads_cross():
    base = np.array([[-30.0, -4, 0], [-10, 4, 0], [10, 4, 0], [30, -4, 0]])  # e1 = x, e2 = y
    centre = np.array([0.0, 0.0, 80.0])
    T = 12
    means = np.empty((T, 4, 3))
    rots = []
    for t in range(T):
        r = _rot([0.3, 1.0, 0.2], 0.04 * t) @ _rot([1.0, 0, 0], np.pi)  # normal -z: to the camera
        rots.append(r)
        stretch = np.diag([1.0 - 0.06 * t, 1.0 + 0.5 * t, 1.0])  # x shrinks, y grows: they cross
        means[t] = base @ stretch @ r.T + centre
    frames = tissue_frames_3d(means)
    assert frames.reference == 0
    np.testing.assert_allclose(frames.axes[0][:, 0], rots[0] @ [1, 0, 0], atol=1e-9)
    np.testing.assert_allclose(frames.axes[0][:, 2], [0, 0, -1], atol=1e-9)
    for t in range(T):  # the layout's rotation, whatever its shape
        np.testing.assert_allclose(frames.axes[t], rots[t] @ rots[0].T @ frames.axes[0], atol=1e-9)
    assert frames.conditioning[T // 2] < 0.2  # near-isotropic in between
    # At the end e1 is the tissue's same direction, now its minor axis (PCA would turn by 90°).
    assert frames.spread[-1, 0] < frames.spread[-1, 1]


def test_3d_frame_carries_its_rotation_where_it_cannot_be_estimated():
    good = np.array([[-30.0, -4, 80], [-10, 4, 80], [10, -4, 80], [30, 4, 80]])
    collinear = np.array([[-30.0, 0, 80], [-10, 0, 80], [10, 0, 80], [30, 0, 80]])
    means = np.stack([good, good, collinear, good])
    means[3, 1:] = np.nan  # one region left: nothing to fit
    frames = tissue_frames_3d(means)
    for t in (1, 2, 3):
        np.testing.assert_allclose(frames.axes[t], frames.axes[0], atol=1e-9)
    with pytest.raises(ValueError, match="at least 3 regions"):
        tissue_frames_3d(means[:, :2])


def test_per_session_helpers_match_the_per_frame_functions(scene):
    s, d, masks, maps = scene
    lifted = lift_tracks(d.camera, iter(maps), iter(masks), s.tracks.xy)
    np.testing.assert_array_equal(lifted, _lift_all(s, d, masks, maps))
    tips = s.tool_xy.copy()
    tips[4] = np.nan  # a frame whose tip is unknown
    dist, points = tool_distances(d.camera, iter(maps), iter(masks), tips)
    assert np.isnan(dist[4]) and np.isnan(points[4]).all()
    ok = np.arange(30) != 4
    assert np.abs(dist[ok] - d.tip_height[ok]).max() < 0.5


def test_surface_point_under_the_tool_is_on_the_true_plane(scene):
    s, d, masks, maps = scene
    for k in (0, 15, 29):
        p = surface_point(d.camera, maps[k], s.tool_xy[k], masks[k])  # under the tip: tool pixels
        assert abs(p @ d.normal[k] - d.offset[k]) < 1e-2
        np.testing.assert_allclose(d.camera.project(p), s.tool_xy[k], atol=1e-6)


def test_synthetic_depth_scene_is_deterministic_and_checked(scene):
    s, d, masks, maps = scene
    again = scene_depth(s)
    np.testing.assert_array_equal(again.depth(7), maps[7])
    np.testing.assert_array_equal(again.normal, d.normal)
    invalid = np.isnan(maps[7]).mean()
    assert 0.005 < invalid < 0.015  # the configured 1 %
    tool = masks[7] & np.isfinite(maps[7])
    plane = d.tissue_depth_at(7, d.camera.pixel_centres())
    assert (maps[7][tool] <= plane[tool] + 1e-4).all()  # the tool is never behind the tissue
    assert (
        d.tip_3d()[:, 2] < np.array([d.tissue_depth_at(k, s.tool_xy[k]) for k in range(30)]) + 1e-9
    ).all()
    with pytest.raises(ValueError, match="DepthConfig"):
        DepthConfig(contact_span=1.0)
