"""LK point tracker and ``track_landmarks`` against synthetic ground truth (and a real clip)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tt_viz.io.frames import VideoFile
from tt_viz.io.landmarks import Annotation
from tt_viz.synthetic import REAL_CLIP, SceneConfig, make_session
from tt_viz.tracking import LKSettings, LKTracker, PointTracker, TrackResult, track_landmarks
from tt_viz.tracking.base import ProgressReporter, check_queries, reversed_before
from tt_viz.tracking.neighbours import neighbour_displacement

N_FRAMES = 48


class Clip:
    """A synthetic session rendered once: frames and masks in memory."""

    def __init__(self, seed: int, n_frames: int = N_FRAMES) -> None:
        self.s = make_session(seed, config=SceneConfig(n_frames=n_frames))
        rendered = [self.s.render(k) for k in range(n_frames)]
        self.frames = [f for f, _ in rendered]
        self.masks = [m for _, m in rendered]
        self.T = n_frames
        self.tissue = self.s.annotation.indices("tissue")
        self.gt = self.s.tracks.xy[:, self.tissue]
        self.gt_visible = self.s.tracks.visible[:, self.tissue]

    def frame_source(self):
        return lambda: iter(self.frames)

    def mask_source(self):
        return lambda: iter(self.masks)

    def track(self, tracker=None, *, masks=True, query_frame=0, **kw) -> TrackResult:
        tracker = tracker or LKTracker()
        q = self.gt[query_frame]
        return tracker.track(
            self.frame_source(),
            self.T,
            q,
            query_frame,
            self.mask_source() if masks else None,
            **kw,
        )


@pytest.fixture(scope="module")
def clips():
    return [Clip(0), Clip(3)]


@pytest.fixture(scope="module")
def masked(clips):
    return [c.track() for c in clips]


def _epe(res: TrackResult, clip: Clip) -> np.ndarray:
    return np.linalg.norm(res.xy - clip.gt, axis=-1)


def test_lk_tracker_honours_the_point_tracker_signature(clips):
    """Called through the whole :class:`PointTracker` signature (masks, progress, groups), the
    LK tracker returns a TrackResult of the right shapes and dtypes, and plausible values."""
    clip = clips[0]
    T, N = 6, clip.tissue.size
    tracker: PointTracker = LKTracker()
    seen: list[int] = []
    res = tracker.track(
        lambda: iter(clip.frames[:T]),
        T,
        clip.gt[0],
        0,
        lambda: iter(clip.masks[:T]),
        seen.append,
        groups=np.zeros(N, np.intp),
    )
    assert isinstance(res, TrackResult)
    assert res.xy.shape == (T, N, 2) and res.xy.dtype == np.float64
    assert res.visible.shape == (T, N) and res.visible.dtype == np.bool_
    assert res.confidence is not None and res.confidence.dtype == np.float64
    assert res.confidence.shape == (T, N)
    assert ((res.confidence >= 0) & (res.confidence <= 1)).all()
    assert (res.confidence[~res.visible] == 0).all()
    assert np.isfinite(res.xy).all() and seen[-1] == T
    err = np.linalg.norm(res.xy - clip.gt[:T], axis=-1)
    assert err[clip.gt_visible[:T]].max() <= 0.4  # measured 0.14 px


def test_tissue_error_with_masks(clips, masked):
    for clip, res in zip(clips, masked, strict=True):
        assert res.xy.shape == (clip.T, clip.tissue.size, 2)
        assert res.visible.shape == (clip.T, clip.tissue.size)
        assert np.isfinite(res.xy).all()
        err = _epe(res, clip)
        # Bounds about 3x the measured errors (median 0.046 / 0.052 px, p95 0.12 / 0.11 px).
        assert np.median(err[clip.gt_visible]) <= 0.16
        assert np.percentile(err[clip.gt_visible], 95) <= 0.4
        # Hidden points carry an estimate, and a good one (they move with their neighbours):
        # measured 0.24 / 0.18 px.
        assert np.median(err[~clip.gt_visible]) <= 0.75
        # The query frame is reproduced exactly.
        np.testing.assert_allclose(res.xy[0], clip.gt[0])


def test_occluded_points_are_marked_hidden(clips, masked):
    for clip, res in zip(clips, masked, strict=True):
        hidden = ~clip.gt_visible
        assert hidden.sum() > 20, "the clip should have the tool hide some tissue points"
        # Every hidden pair is caught here (1.000 pooled over 2 x 156 frames in the benchmark).
        assert (~res.visible[hidden]).mean() >= 0.98
        # And few visible points are called hidden (only right at the tool's edge): measured
        # 0.002 / 0.004, so three times as many fail.
        assert (~res.visible[clip.gt_visible]).mean() <= 0.01


def test_tracking_resumes_after_occlusion(clips, masked):
    checked = 0
    for clip, res in zip(clips, masked, strict=True):
        err = _epe(res, clip)
        for i in range(clip.tissue.size):
            hidden = np.flatnonzero(~clip.gt_visible[:, i])
            if hidden.size == 0 or hidden.max() + 6 >= clip.T:
                continue
            after = np.arange(hidden.max() + 3, clip.T)
            after = after[clip.gt_visible[after, i]]
            if after.size < 3:
                continue
            checked += 1
            # Measured: every point visible again, median errors 0.025-0.085 px.
            assert res.visible[after, i].mean() >= 0.95, f"point {i} not re-found"
            assert np.median(err[after, i]) <= 0.25, f"point {i} off after reappearing"
    assert checked >= 4


def test_without_masks_tissue_still_accurate(clips):
    clip = clips[0]
    res = clip.track(masks=False)
    err = _epe(res, clip)
    assert np.median(err[clip.gt_visible]) <= 0.15  # measured 0.046 px
    # The forward-backward, coherence and appearance checks catch most occlusions: measured
    # 0.95 (a miss rate of 0.05; three times that fails).
    assert (~res.visible[~clip.gt_visible]).mean() >= 0.88


@pytest.mark.slow
def test_query_frame_after_zero_tracks_backward(clips):
    clip = clips[1]
    q = clip.T // 2
    res = clip.track(query_frame=q)
    err = _epe(res, clip)
    np.testing.assert_allclose(res.xy[q], clip.gt[q])
    # Measured 0.050 and 0.048 px.
    assert np.median(err[:q][clip.gt_visible[:q]]) <= 0.15
    assert np.median(err[q:][clip.gt_visible[q:]]) <= 0.15
    # A tiny memory budget forces chunked backward reading: same answer.
    small = clip.track(LKTracker(settings=LKSettings(memory_mb=2.0)), query_frame=q)
    np.testing.assert_allclose(small.xy, res.xy)
    np.testing.assert_array_equal(small.visible, res.visible)


@pytest.mark.slow
def test_progress_callable_and_tqdm_like(clips):
    clip = clips[0]
    seen: list[int] = []

    class Bar:
        n = 0

        def update(self, k):
            self.n += k

    clip.track(progress=seen.append, query_frame=5)
    assert seen[-1] == clip.T and seen == sorted(seen)
    bar = Bar()
    clip.track(progress=bar, query_frame=5)
    assert bar.n == clip.T


def test_points_leaving_the_image_are_not_visible(clips):
    clip = clips[0]
    # The scene slides right by 8 px a frame: a point near the right edge leaves the image.
    q = np.array([[628.0, 250.0], [300.0, 250.0]])
    frames = [np.roll(clip.frames[0], 8 * k, axis=1) for k in range(20)]
    res = LKTracker().track(lambda: iter(frames), 20, q, 0)
    assert res.visible[0].all()
    assert not res.visible[5:, 0].any()
    assert np.isfinite(res.xy).all()
    # Whole-pixel shifts: measured within 1.2e-4 px.
    np.testing.assert_allclose(res.xy[:, 1, 0], 300.0 + 8.0 * np.arange(20), atol=4e-4)


@pytest.mark.slow
def test_track_landmarks_with_masks(clips):
    clip = clips[0]
    s = clip.s
    tracks = track_landmarks(s.annotation, clip.frame_source(), clip.T, clip.mask_source())
    np.testing.assert_array_equal(tracks.ids, s.annotation.ids)
    assert tracks.xy.shape == (clip.T, len(s.annotation.landmarks), 2)
    tip = s.annotation.indices("tool_tip")[0]
    shaft = s.annotation.indices("tool_shaft")
    tip_err = np.linalg.norm(tracks.xy[:, tip] - s.tracks.xy[:, tip], axis=1)
    assert np.median(tip_err) <= 0.65  # measured 0.21 px
    shaft_err = np.linalg.norm(tracks.xy[:, shaft] - s.tracks.xy[:, shaft], axis=-1)
    assert np.median(shaft_err) <= 0.6  # measured 0.20 px
    assert tracks.visible[:, tip].all()
    tissue_err = np.linalg.norm(tracks.xy[:, clip.tissue] - clip.gt, axis=-1)
    assert np.median(tissue_err[clip.gt_visible]) <= 0.15  # measured 0.046 px


@pytest.mark.slow
def test_track_landmarks_annotated_later_without_masks(clips):
    clip = clips[1]
    s = clip.s
    q = 10
    lms = tuple(
        dataclasses.replace(lm, xy=tuple(s.tracks.xy[q, i]))
        for i, lm in enumerate(s.annotation.landmarks)
    )
    ann = Annotation(frame=q, landmarks=lms)
    tracks = track_landmarks(ann, clip.frame_source(), clip.T, None)
    np.testing.assert_allclose(tracks.xy[q], s.tracks.xy[q])
    err = np.linalg.norm(tracks.xy - s.tracks.xy, axis=-1)
    assert np.median(err[:, clip.tissue][clip.gt_visible]) <= 0.15  # measured 0.049 px
    # The shaft has texture (rings): LK follows it without masks (measured 0.56 px).
    shaft = s.annotation.indices("tool_shaft")
    assert np.median(err[:, shaft]) <= 1.7


def test_frame_source_too_short_is_an_error(clips):
    clip = clips[0]
    with pytest.raises(ValueError, match="frames"):
        LKTracker().track(lambda: iter(clip.frames[:5]), 10, clip.gt[0], 0)


@pytest.mark.parametrize(
    ("q", "frame", "match"),
    [
        (np.zeros((3, 3)), 0, "shape"),
        (np.full((2, 2), np.nan), 0, "non-finite"),
        (np.zeros((2, 2)), 7, "outside"),
    ],
)
def test_bad_queries(q, frame, match):
    with pytest.raises(ValueError, match=match):
        check_queries(q, frame, 5)


def test_track_result_checks_shapes():
    with pytest.raises(ValueError, match="visible"):
        TrackResult(xy=np.zeros((3, 2, 2)), visible=np.zeros((3, 3), bool))


def test_reversed_before_reads_in_bounded_chunks():
    reads: list[int] = []

    def source():
        for k in range(20):
            reads.append(k)
            yield k

    out = list(reversed_before(source, 11, 4))
    assert [k for k, _ in out] == list(range(10, -1, -1))
    assert [v for _, v in out] == list(range(10, -1, -1))
    assert max(reads) == 10  # never reads past what it needs


def test_progress_reporter_counts():
    got: list[int] = []
    rep = ProgressReporter(got.append)
    rep.advance()
    rep.advance(3)
    assert got == [1, 4]
    ProgressReporter(None).advance(5)  # no-op


@settings(max_examples=30, deadline=None)
@given(
    angle=st.floats(-0.5, 0.5),
    scale=st.floats(0.8, 1.2),
    shift=st.tuples(st.floats(-5, 5), st.floats(-5, 5)),
    seed=st.integers(0, 1000),
)
def test_neighbour_displacement_is_exact_for_affine_motion(angle, scale, shift, seed):
    rng = np.random.default_rng(seed)
    src = rng.uniform(0, 400, (12, 2))
    dst = rng.uniform(0, 400, (5, 2))
    c, s = np.cos(angle), np.sin(angle)
    A = scale * np.array([[c, -s], [s, c]])

    def move(p):
        return p @ A.T + np.array(shift)

    disp = neighbour_displacement(src, move(src) - src, dst, k=6, ridge=0.1)
    np.testing.assert_allclose(disp, move(dst) - dst, atol=1e-6)


def test_neighbour_displacement_edge_cases():
    dst = np.array([[1.0, 2.0]])
    np.testing.assert_array_equal(
        neighbour_displacement(np.zeros((0, 2)), np.zeros((0, 2)), dst), 0
    )
    one = neighbour_displacement(np.array([[0.0, 0.0]]), np.array([[2.0, -1.0]]), dst)
    np.testing.assert_allclose(one, [[2.0, -1.0]])
    # Leave-one-out: a source does not predict itself.
    src = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]])
    disp = np.array([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [9.0, 0.0]])
    loo = neighbour_displacement(src, disp, src, exclude=np.arange(4))
    assert abs(loo[3, 0] - 1.0) < 1e-6  # the outlier is predicted from the others


@pytest.mark.slow
def test_forward_backward_round_trip_on_real_clip():
    video = VideoFile.open(REAL_CLIP)  # shipped in tt_viz/data
    frames = [f[:, : f.shape[1] // 2].copy() for f in video]  # left eye
    T = len(frames)
    h, w = frames[0].shape[:2]
    gx, gy = np.meshgrid(np.linspace(80, w - 80, 10), np.linspace(80, h - 80, 8))
    grid = np.stack([gx.ravel(), gy.ravel()], axis=-1)
    fw = LKTracker().track(lambda: iter(frames), T, grid, 0)
    bw = LKTracker().track(lambda: iter(frames), T, fw.xy[-1], T - 1)
    # Measured: 0.975 of the points seen throughout, round-trip median 0.091 px, 0.923 of them
    # within 1 px (bounds that three times the misses, or the median, fail).
    seen = fw.visible.all(axis=0) & bw.visible.all(axis=0)
    assert seen.mean() >= 0.95
    rt = np.linalg.norm(bw.xy[0] - grid, axis=1)[seen]
    assert np.median(rt) <= 0.3
    assert (rt <= 1.0).mean() >= 0.85
    # The tissue did move (the round trip is not trivial).
    assert np.median(np.linalg.norm(fw.xy[-1] - grid, axis=1)[seen]) >= 5.0
