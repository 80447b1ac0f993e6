"""Per-point confidence from the trackers and importers into ``Tracks``."""

from __future__ import annotations

import cv2
import numpy as np

from tt_viz.io import read_tracks, write_tracks
from tt_viz.io.importers import import_tracks, tracks_from_cotracker, tracks_from_locotrack
from tt_viz.io.landmarks import Annotation, Landmark
from tt_viz.tracking import TrackResult, track_landmarks

W, H, T = 320, 256, 6


def _annotation() -> Annotation:
    lms = [
        Landmark(id=f"t{i}", role="tissue", xy=(40.0 + 20 * i, 40.0), cluster="r") for i in range(3)
    ]
    # The tool: a horizontal bar entering from the right border, tip at x = 200.
    lms += [
        Landmark(id="tip", role="tool_tip", xy=(200.0, 150.0)),
        Landmark(id="shaft", role="tool_shaft", xy=(260.0, 150.0)),
    ]
    return Annotation(frame=0, landmarks=tuple(lms))


class FixedTracker:
    """Keeps every point where it was queried; visibility and confidence as given."""

    def __init__(self, visible: np.ndarray, confidence: np.ndarray | None) -> None:
        self.visible, self.confidence = visible, confidence

    def track(
        self, frames, n_frames, query_xy, query_frame=0, masks=None, progress=None, *, groups=None
    ):
        if masks is not None:
            for _ in masks():  # a real tracker reads the masks; the pose recorder needs that
                pass
        xy = np.repeat(np.asarray(query_xy, dtype=np.float64)[None], n_frames, axis=0)
        return TrackResult(xy=xy, visible=self.visible, confidence=self.confidence)


def _frames():
    return lambda: (np.zeros((H, W, 3), np.uint8) for _ in range(T))


def _masks(no_tool_frames):
    bar = np.zeros((H, W), np.uint8)
    cv2.rectangle(bar, (200, 140), (W - 1, 160), 1, thickness=-1)
    return lambda: (
        np.zeros((H, W), bool) if k in no_tool_frames else bar.astype(bool) for k in range(T)
    )


def test_track_landmarks_passes_the_tracker_confidence_through():
    ann = _annotation()
    vis = np.ones((T, 5), bool)
    vis[2, 1] = False
    conf = np.linspace(0.0, 1.0, T * 5).reshape(T, 5)
    conf[0, 0] = 1.5  # out of range from a tracker: clipped, never fatal
    tracks = track_landmarks(ann, _frames(), T, None, tracker=FixedTracker(vis, conf))
    expected = np.clip(conf, 0.0, 1.0)
    np.testing.assert_array_equal(tracks.confidence, expected)
    np.testing.assert_array_equal(tracks.visible, vis)
    # A tracker without confidence: none in the tracks either (effective = visible).
    plain = track_landmarks(ann, _frames(), T, None, tracker=FixedTracker(vis, None))
    assert plain.confidence is None
    np.testing.assert_array_equal(plain.effective_confidence, vis.astype(float))


def test_track_landmarks_with_masks_tool_confidence_from_the_mask_poses(tmp_path):
    ann = _annotation()
    vis = np.ones((T, 3), bool)
    vis[4, :] = False
    conf = np.full((T, 3), 0.75)
    conf[4] = 0.125
    tracks = track_landmarks(ann, _frames(), T, _masks({2, 3}), tracker=FixedTracker(vis, conf))
    tissue = ann.indices("tissue")
    tool = np.concatenate([ann.indices("tool_tip"), ann.indices("tool_shaft")])
    np.testing.assert_array_equal(tracks.confidence[:, tissue], conf)
    # 1 where the mask gave a pose, 0 where the tool pose was carried (frames 2, 3).
    expected_tool = np.array([1.0, 1.0, 0.0, 0.0, 1.0, 1.0])[:, None].repeat(2, axis=1)
    np.testing.assert_array_equal(tracks.confidence[:, tool], expected_tool)
    assert not tracks.visible[2:4, tool].any() and tracks.visible[[0, 1, 4, 5]][:, tool].all()
    # And it survives the file.
    write_tracks(tmp_path / "tracks.npz", tracks)
    back = read_tracks(tmp_path / "tracks.npz")
    np.testing.assert_array_equal(back.confidence, tracks.confidence)


def test_track_landmarks_hands_the_mask_pose_over_unfilled_and_fills_within_segments():
    ann = _annotation()
    vis = np.ones((T, 3), bool)
    tracker = FixedTracker(vis, None)
    segments = np.array([0, 0, 0, 1, 1, 1])
    tracks = track_landmarks(ann, _frames(), T, _masks({2, 3}), tracker=tracker, segments=segments)
    pose = tracks.tool_pose
    np.testing.assert_array_equal(pose.seen, [True, True, False, False, True, True])
    assert np.isnan(pose.tip[2:4]).all() and np.isnan(pose.angle[2:4]).all()
    np.testing.assert_allclose(pose.tip[0], [200.0, 150.0], atol=1.0)
    np.testing.assert_allclose(pose.angle[pose.seen], np.pi, atol=1e-6)  # shaft -> tip: left
    # The drawn tool landmarks of frame 2 come from frame 1 (its split), frame 3's from frame 4.
    tool = np.concatenate([ann.indices("tool_tip"), ann.indices("tool_shaft")])
    np.testing.assert_array_equal(tracks.xy[2, tool], tracks.xy[1, tool])
    np.testing.assert_array_equal(tracks.xy[3, tool], tracks.xy[4, tool])
    # Without masks there is no measured pose: the model takes it from the landmarks.
    assert (
        track_landmarks(
            ann, _frames(), T, None, tracker=FixedTracker(np.ones((T, 5), bool), None)
        ).tool_pose
        is None
    )


def test_importers_keep_probabilities_as_confidence(tmp_path):
    n, t = 5, 3
    xy = np.zeros((n, t, 2))
    occ = np.array([-2.0, -1.0, 0.0, 3.0, 40.0])[:, None].repeat(t, axis=1)
    dist = np.full((n, t), -1.0)
    p = (1 - 1 / (1 + np.exp(-occ))) * (1 - 1 / (1 + np.exp(-dist)))
    out = tracks_from_locotrack(xy, occ, dist)
    np.testing.assert_allclose(out.confidence, p.T, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(out.visible, p.T > 0.5)
    assert tracks_from_locotrack(xy, occ > 0).confidence is None  # booleans: no probability
    vis = np.array([[0.9, 0.2, 0.5], [1.0, 0.0, 0.7]])  # CoTracker (T, N)
    co = tracks_from_cotracker(np.zeros((2, 3, 2)), vis)
    np.testing.assert_array_equal(co.confidence, vis)
    np.testing.assert_array_equal(co.visible, vis > 0.5)
    assert tracks_from_cotracker(np.zeros((2, 3, 2)), vis > 0.5).confidence is None
    assert tracks_from_cotracker(np.zeros((2, 3, 2))).confidence is None

    # Through the file importer, matched by queries (the points come in reversed).
    ann = _annotation()
    track = np.repeat(ann.xy[::-1][:, None], t, axis=1)  # (N, T, 2)
    queries = np.column_stack([np.zeros(n), ann.xy[::-1, 1], ann.xy[::-1, 0]])  # (t, y, x)
    np.savez(tmp_path / "lt.npz", tracks=track, occlusion=occ, expected_dist=dist, queries=queries)
    imported = import_tracks(tmp_path / "lt.npz", "locotrack", ann)
    np.testing.assert_array_equal(imported.ids, ann.ids)
    np.testing.assert_allclose(imported.confidence, p[::-1].T, rtol=1e-12, atol=1e-15)
