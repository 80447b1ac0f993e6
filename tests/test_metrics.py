"""Point-tracking metrics and label matching, against hand-computed values."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tt_viz.tracking.metrics import THRESHOLDS_PX, match_points, score_tracks


@pytest.fixture
def tracks():
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 500, (6, 4, 2))
    return xy, np.ones((6, 4), bool)


def test_perfect_tracker_scores_one_and_zero(tracks):
    xy, vis = tracks
    s = score_tracks(xy, vis, xy, vis)
    assert s.n_points == 4 and s.n_frames == 6 and s.n_pairs == 24
    assert s.median_px == 0.0 and s.p95_px == 0.0 and s.mean_px == 0.0
    assert s.delta_avg == 1.0 and s.average_jaccard == 1.0
    assert s.within == {d: 1.0 for d in THRESHOLDS_PX}
    assert s.visible_recall == 1.0 and math.isnan(s.occlusion_recall)


def test_offset_of_5_px_gives_delta_0_8(tracks):
    xy, vis = tracks
    s = score_tracks(xy + np.array([3.0, 4.0]), vis, xy, vis)
    assert s.median_px == pytest.approx(5.0) and s.mean_px == pytest.approx(5.0)
    assert s.within[4.0] == 0.0 and s.within[8.0] == 1.0
    assert s.delta_avg == pytest.approx(0.8)


def test_three_point_hand_computed_errors():
    # One frame, three points; errors 0, 5 and 13 px (3-4-5 and 5-12-13 triangles).
    labels = np.array([[[10.0, 10.0], [20.0, 20.0], [100.0, 50.0]]])
    xy = labels + np.array([[[0.0, 0.0], [3.0, -4.0], [-5.0, 12.0]]])
    vis = np.ones((1, 3), bool)
    s = score_tracks(xy, vis, labels, vis, thresholds=(4, 8, 16))
    assert s.median_px == pytest.approx(5.0)
    assert s.mean_px == pytest.approx(6.0)
    assert s.p95_px == pytest.approx(5 + 0.9 * 8)  # numpy's linear interpolation
    assert s.within == pytest.approx({4.0: 1 / 3, 8.0: 2 / 3, 16.0: 1.0})
    assert s.delta_avg == pytest.approx(2 / 3)


def test_threshold_is_inclusive_as_stir():
    labels = np.zeros((1, 1, 2))
    s = score_tracks(np.array([[[4.0, 0.0]]]), [[True]], labels, [[True]], thresholds=(4,))
    assert s.within[4.0] == 1.0
    # TAP-Vid's Jaccard counts a point as close only strictly below the threshold.
    assert s.average_jaccard == 0.0


def test_visibility_recalls_on_a_hand_made_table():
    # 2 frames x 4 points; labels: L, tracker: P (1 = visible).
    label_vis = np.array([[1, 1, 0, 0], [1, 0, 0, 1]], bool)
    pred_vis = np.array([[1, 0, 0, 1], [1, 0, 1, 1]], bool)
    xy = np.zeros((2, 4, 2))
    s = score_tracks(xy, pred_vis, xy, label_vis)
    # label-visible pairs: (0,0) (0,1) (1,0) (1,3); tracker visible on 3 of them
    assert s.visible_recall == pytest.approx(3 / 4)
    # label-occluded pairs: (0,2) (0,3) (1,1) (1,2); tracker hides (0,2) and (1,1)
    assert s.occlusion_recall == pytest.approx(2 / 4)
    assert s.occlusion_accuracy == pytest.approx(5 / 8)
    assert s.n_pairs == 4
    # Jaccard: all errors 0 -> TP 3 visible+predicted; FP = predicted on occluded: 2.
    assert s.average_jaccard == pytest.approx(3 / (4 + 2))


def test_frames_and_exclude_frame(tracks):
    xy, vis = tracks
    labels = xy[[0, 3, 5]] + [0.0, 10.0]
    labels[0] = xy[0]  # the query frame: exact by construction
    s = score_tracks(xy, vis, labels, np.ones((3, 4), bool), frames=[0, 3, 5], exclude_frame=0)
    assert s.n_frames == 2 and s.n_pairs == 8
    assert s.median_px == pytest.approx(10.0)
    s_all = score_tracks(xy, vis, labels, np.ones((3, 4), bool), frames=[0, 3, 5])
    assert s_all.median_px == pytest.approx(10.0) and s_all.n_pairs == 12
    assert s_all.within[4.0] == pytest.approx(1 / 3)


def test_exclude_frame_per_point(tracks):
    xy, vis = tracks
    labels = xy.copy()
    labels[0, 0] += [30.0, 40.0]  # 50 px off, on point 0's query frame
    labels[2, 1] += [30.0, 40.0]  # 50 px off, on point 1's query frame
    s = score_tracks(xy, vis, labels, vis, exclude_frame=np.array([0, 2, -1, -1]))
    assert s.n_pairs == 22 and s.mean_px == 0.0


def test_nearest_labels_follow_stir():
    # End frame labels in another order, one extra: each track point takes the nearest.
    xy = np.array([[[0.0, 0.0], [100.0, 0.0]], [[10.0, 0.0], [110.0, 0.0]]])
    vis = np.ones((2, 2), bool)
    end = np.array([[[112.0, 0.0], [10.0, 3.0], [300.0, 300.0]]])
    s = score_tracks(xy, vis, end, np.ones((1, 3), bool), frames=[1], nearest=True)
    assert s.n_pairs == 2 and s.n_points == 2
    assert s.median_px == pytest.approx(2.5)
    assert s.within[4.0] == 1.0
    assert math.isnan(s.occlusion_recall)


def test_empty_scores_are_nan_and_json_null(tracks):
    xy, vis = tracks
    hidden = np.zeros_like(vis)  # every point occluded in the labels and for the tracker
    s = score_tracks(xy, hidden, xy, hidden)
    assert math.isnan(s.median_px) and math.isnan(s.delta_avg)
    assert math.isnan(s.visible_recall) and s.occlusion_recall == 1.0
    assert math.isnan(s.average_jaccard)  # no positives at all
    d = json.loads(json.dumps(s.as_dict()))
    assert d["median_px"] is None and d["within"]["4"] is None
    assert d["average_jaccard"] is None and d["occlusion_recall"] == 1.0
    assert score_tracks(xy, vis, xy, hidden).occlusion_recall == 0.0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"xy": np.zeros((3, 2))}, r"'xy' of shape \(T, N, 2\)"),
        ({"visible": np.ones((4, 4), bool)}, r"'visible' of shape \(6, 4\)"),
        ({"label_xy": np.zeros((6, 3, 2))}, "with 4 points"),
        ({"label_visible": np.ones((6, 3), bool)}, "'label_visible' of shape"),
        ({"visible": np.full((6, 4), 2)}, "boolean"),
        ({"frames": [0, 1]}, r"'frames' of shape \(6,\)"),
        ({"label_xy": np.zeros((2, 4, 2)), "label_visible": np.ones((2, 4))}, "frames is None"),
        ({"thresholds": ()}, "positive finite thresholds"),
        ({"thresholds": (4, -1)}, "positive finite thresholds"),
        ({"label_xy": np.full((6, 4, 2), np.nan)}, "finite 'label_xy'"),
    ],
)
def test_bad_shapes_raise_clear_value_errors(tracks, kwargs, match):
    xy, vis = tracks
    args = {"xy": xy, "visible": vis, "label_xy": xy, "label_visible": vis} | kwargs
    rest = {k: args.pop(k) for k in ("frames", "thresholds") if k in args}
    with pytest.raises(ValueError, match=match):
        score_tracks(args["xy"], args["visible"], args["label_xy"], args["label_visible"], **rest)


def test_frames_out_of_range_or_repeated(tracks):
    xy, vis = tracks
    lab, lv = xy[:2], vis[:2]
    with pytest.raises(ValueError, match=r"in \[0, 6\)"):
        score_tracks(xy, vis, lab, lv, frames=[0, 6])
    with pytest.raises(ValueError, match="distinct"):
        score_tracks(xy, vis, lab, lv, frames=[1, 1])


@settings(max_examples=60, deadline=None)
@given(
    errors=st.lists(st.floats(0, 200, allow_nan=False), min_size=1, max_size=30),
    growth=st.floats(1.0, 10.0),
)
def test_delta_avg_in_unit_interval_and_non_increasing_as_errors_grow(errors, growth):
    e = np.asarray(errors)
    labels = np.zeros((1, e.size, 2))
    vis = np.ones((1, e.size), bool)

    def delta(err: np.ndarray) -> float:
        xy = np.stack([err, np.zeros_like(err)], axis=-1)[None]
        return score_tracks(xy, vis, labels, vis).delta_avg

    d0, d1 = delta(e), delta(e * growth)
    assert 0.0 <= d1 <= d0 <= 1.0


def test_match_by_nearest_is_one_to_one_and_on_the_first_visible_frame():
    xy = np.array(
        [
            [[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]],
            [[50.0, 50.0], [60.0, 50.0], [70.0, 50.0]],
        ]
    )
    # Label points: the 3rd track point, the 1st, and one first seen on frame 1 near the 2nd.
    label_xy = np.array(
        [
            [[20.5, 0.0], [0.5, 0.5], [np.nan, np.nan]],
            [[70.0, 50.0], [50.0, 50.0], [61.0, 50.0]],
        ]
    )
    label_vis = np.array([[True, True, False], [True, True, True]])
    order = match_points(xy, label_xy, label_vis, method="nearest", tolerance=1.5)
    np.testing.assert_array_equal(order, [2, 0, 1])
    with pytest.raises(ValueError, match=r"within 0.5 px \(first: point 1 on frame 0"):
        match_points(xy, label_xy, label_vis, method="nearest", tolerance=0.5)


def test_match_errors():
    xy = np.zeros((2, 3, 2))
    xy[:, :, 0] = [0.0, 10.0, 20.0]
    with pytest.raises(ValueError, match="equal counts"):
        match_points(xy, xy[:, :2], np.ones((2, 2), bool), method="order")
    with pytest.raises(ValueError, match="never visible"):
        match_points(xy, xy, np.array([[1, 0, 1], [1, 0, 1]], bool))
    with pytest.raises(ValueError, match="only 3 track points"):
        match_points(xy, np.zeros((2, 4, 2)), np.ones((2, 4), bool))
    np.testing.assert_array_equal(
        match_points(xy, xy, np.ones((2, 3), bool), method="order"), [0, 1, 2]
    )
