"""Tool pose from masks, and the tool landmarks placed from it."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tt_viz.geometry import wrap_angle
from tt_viz.io.landmarks import Annotation, Landmark
from tt_viz.synthetic import SceneConfig, make_session
from tt_viz.tracking import fuse_tool_landmarks, tool_pose_from_mask, tool_poses_from_masks
from tt_viz.tracking.tool import MaskPoses, tool_pose

W, H = 640, 512


def _bar(tip, angle, width=30.0, length=900.0, size=(W, H)):
    """A straight tool: a thick segment from ``tip`` back along ``angle`` (into the border)."""
    mask = np.zeros((size[1], size[0]), np.uint8)
    d = np.array([np.cos(angle), np.sin(angle)])
    tail = np.asarray(tip) - length * d
    # Draw as a filled polygon (exact geometry, pixel centres at +0.5).
    n = np.array([-d[1], d[0]]) * width / 2
    poly = np.array([tip + n, tip - n, tail - n, tail + n]) - 0.5
    cv2.fillPoly(mask, [np.round(poly * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
    return mask.astype(bool)


@pytest.mark.parametrize("angle_deg", [0.0, 30.0, 90.0, 150.0, -120.0, 180.0])
def test_straight_tool_pose(angle_deg):
    a = np.deg2rad(angle_deg)
    tip = np.array([320.0, 256.0])
    got_tip, got_angle, ok = tool_pose_from_mask(_bar(tip, a))
    assert ok
    assert abs(wrap_angle(got_angle - a)) < np.deg2rad(0.35)  # measured at most 0.11 deg
    assert np.linalg.norm(got_tip - tip) < 1.5


def test_direction_points_away_from_the_border():
    # Same bar, entering from the right: the angle flips by pi.
    tip = np.array([200.0, 300.0])
    _, a_left, _ = tool_pose_from_mask(_bar(tip, 0.0))
    _, a_right, _ = tool_pose_from_mask(_bar(tip, np.pi))
    assert abs(wrap_angle(a_left)) < 0.01
    assert abs(wrap_angle(a_right - np.pi)) < 0.01


def test_no_tool_and_non_tools():
    tip, angle, ok = tool_pose_from_mask(np.zeros((H, W), bool))
    assert not ok and np.isnan(tip).all() and np.isnan(angle)
    blob = np.zeros((H, W), bool)
    cv2.circle(blob.view(np.uint8), (300, 200), 40, 1, -1)
    assert not tool_pose_from_mask(blob)[2]  # round, touches no border
    specks = np.zeros((H, W), bool)
    specks[100:105, 100:105] = True
    assert not tool_pose_from_mask(specks)[2]  # too small
    with pytest.raises(ValueError, match="shape"):
        tool_pose_from_mask(np.zeros((4, 4, 3), bool))


def test_tip_out_of_view_is_not_ok():
    # The tool crosses the whole image: its far end is on the border too.
    mask = _bar(np.array([W + 50.0, 256.0]), 0.0)
    assert not tool_pose_from_mask(mask)[2]


def test_floating_tool_needs_a_hint():
    mask = _bar(np.array([400.0, 250.0]), 0.0, length=200.0)  # does not reach the border
    _, angle, ok = tool_pose_from_mask(mask)
    assert not ok
    _, angle, ok = tool_pose_from_mask(mask, hint_angle=0.1)
    assert ok and abs(wrap_angle(angle)) < 0.01
    _, angle, ok = tool_pose_from_mask(mask, hint_angle=np.pi - 0.1)
    assert ok and abs(wrap_angle(angle - np.pi)) < 0.01


def test_largest_border_component_is_the_tool():
    mask = _bar(np.array([300.0, 200.0]), 0.0)
    mask[400:480, 400:520] = True  # a bigger blob, away from the border
    tip, angle, ok = tool_pose_from_mask(mask)
    assert ok and abs(wrap_angle(angle)) < 0.01
    assert np.linalg.norm(tip - [300.0, 200.0]) < 1.5


@pytest.fixture(scope="module")
def session():
    return make_session(4, config=SceneConfig(n_frames=60))


@pytest.fixture(scope="module")
def poses(session):
    return tool_poses_from_masks(session.iter_masks(), session.n_frames)


def test_synthetic_tool_pose_from_masks(session, poses):
    assert poses.ok.all()
    raw = np.linalg.norm(poses.tip - session.tool_xy, axis=1)
    # The extreme mask point is the jaws' end, 3 px past the tip landmark.
    assert np.median(raw) <= 3.5  # measured 3.12 px
    u = np.stack([np.cos(session.tool_angle), np.sin(session.tool_angle)], axis=-1)
    along = ((poses.tip - session.tool_xy) * u).sum(axis=1)
    assert 2.75 <= np.median(along) <= 3.5  # measured 3.12 px: 3x its 0.12 px off 3 px
    angle_err = np.degrees(np.abs(wrap_angle(poses.angle - session.tool_angle)))
    # Measured median 0.0069 deg, largest 0.064 deg.
    assert np.median(angle_err) <= 0.02 and angle_err.max() <= 0.2


def test_fused_tool_landmarks_match_ground_truth(session, poses):
    fused = fuse_tool_landmarks(session.annotation, poses, session.size)
    ann = session.annotation
    np.testing.assert_array_equal(
        fused.index, np.concatenate([ann.indices("tool_tip"), ann.indices("tool_shaft")])
    )
    gt = session.tracks.xy[:, fused.index]
    err = np.linalg.norm(fused.xy - gt, axis=-1)
    # The annotated offset from the jaws' end is kept: the tip lands on the tip landmark.
    assert np.median(err[:, 0]) <= 0.65  # target 3 px; measured 0.21 px
    assert np.median(err[:, 1:]) <= 0.6  # measured 0.20 px
    assert fused.visible.all() and fused.from_mask.all()
    # The shaft landmarks lie on the axis: the docs/formats.md angle equals the mask angle.
    d = fused.xy[:, 0] - fused.xy[:, 1:].mean(axis=1)
    np.testing.assert_allclose(
        wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - poses.angle), 0.0, atol=1e-9
    )
    assert np.isnan(fused.disagreement).all() and not fused.flagged.any()


def test_fusion_check_against_tracked_landmarks(session, poses):
    fused0 = fuse_tool_landmarks(session.annotation, poses, session.size)
    tracked = fused0.xy.copy()
    tracked[20:25, 0, 0] += 30.0  # a tracker that slipped for a few frames
    fused = fuse_tool_landmarks(session.annotation, poses, session.size, tracked_xy=tracked)
    assert fused.flagged[20:25].all()
    assert not fused.flagged[:20].any() and not fused.flagged[25:].any()
    np.testing.assert_allclose(fused.disagreement[20:25], 30.0, atol=1e-6)
    with pytest.raises(ValueError, match="tracked_xy"):
        fuse_tool_landmarks(session.annotation, poses, session.size, tracked_xy=tracked[:, :1])


def _simple_annotation():
    return Annotation(
        frame=0,
        landmarks=(
            Landmark("t0", "tissue", (10.0, 10.0), "r"),
            Landmark("t1", "tissue", (20.0, 10.0), "r"),
            Landmark("tip", "tool_tip", (300.0, 200.0)),
            Landmark("s0", "tool_shaft", (250.0, 200.0)),
            Landmark("s1", "tool_shaft", (200.0, 200.0)),
        ),
    )


def test_frames_without_a_pose_are_filled():
    ann = _simple_annotation()
    T = 6
    tip = np.tile([300.0, 200.0], (T, 1)) + np.arange(T)[:, None] * [5.0, 0.0]
    angle = np.zeros(T)
    ok = np.array([True, True, False, False, True, False])
    poses = MaskPoses(
        tip=np.where(ok[:, None], tip, np.nan), angle=np.where(ok, angle, np.nan), ok=ok
    )
    fused = fuse_tool_landmarks(ann, poses, (W, H))
    assert np.isfinite(fused.xy).all()
    np.testing.assert_array_equal(fused.visible[:, 0], ok)
    np.testing.assert_allclose(fused.xy[2, 0], fused.xy[1, 0])  # nearest earlier on ties
    np.testing.assert_allclose(fused.xy[3, 0], fused.xy[4, 0])
    np.testing.assert_allclose(fused.xy[5, 0], fused.xy[4, 0])
    # Shaft landmarks at their annotated distances behind the tip.
    np.testing.assert_allclose(fused.xy[0, 1:], [[250.0, 200.0], [200.0, 200.0]])
    # With tracked landmarks, those fill the frames without a mask pose.
    tracked = np.broadcast_to(ann.xy[2:][None], (T, 3, 2)).copy() + 7.0
    fused = fuse_tool_landmarks(ann, poses, (W, H), tracked_xy=tracked)
    np.testing.assert_allclose(fused.xy[2], tracked[2])
    assert fused.visible[2].all()


def test_no_pose_anywhere_keeps_the_annotation():
    ann = _simple_annotation()
    poses = MaskPoses(tip=np.full((3, 2), np.nan), angle=np.full(3, np.nan), ok=np.zeros(3, bool))
    fused = fuse_tool_landmarks(ann, poses, (W, H))
    np.testing.assert_allclose(fused.xy[1], ann.xy[2:])
    assert not fused.visible.any()


def test_mask_stream_length_is_checked():
    masks = [np.zeros((8, 8), bool)] * 3
    with pytest.raises(ValueError, match="masks"):
        tool_poses_from_masks(iter(masks), 5)
    assert tool_poses_from_masks(iter(masks), 2).n_frames == 2


def test_tool_pose_from_landmarks_convention():
    tip = np.array([[10.0, 10.0], [0.0, 5.0]])
    shaft = np.array([[[0.0, 0.0], [-10.0, -10.0]], [[0.0, 10.0], [0.0, 20.0]]])
    pose = tool_pose(tip, shaft)
    np.testing.assert_allclose(pose.tip, tip)
    np.testing.assert_allclose(pose.angle, [np.pi / 4, -np.pi / 2])
    assert pose.seen.all() and (pose.confidence == 1.0).all()


def test_tool_pose_from_the_visible_landmarks_only():
    tip = np.array([[10.0, 10.0], [0.0, 5.0], [3.0, 3.0]])
    shaft = np.array(
        [[[0.0, 0.0], [99.0, -99.0]], [[0.0, 10.0], [0.0, 20.0]], [[0.0, 0.0], [1.0, 1.0]]]
    )
    pose = tool_pose(
        tip,
        shaft,
        tip_visible=[True, True, False],
        shaft_visible=[[True, False], [False, False], [True, True]],
        tip_confidence=[0.9, 1.0, 1.0],
        shaft_confidence=[[0.5, 0.1], [1.0, 1.0], [1.0, 1.0]],
    )
    assert pose.seen.tolist() == [True, False, False]  # no shaft point / no tip
    np.testing.assert_allclose(pose.angle[0], np.pi / 4)  # the hidden shaft point left out
    assert pose.confidence.tolist() == [0.5, 0.0, 0.0]
    assert np.isnan(pose.tip[1:]).all() and np.isnan(pose.angle[1:]).all()
