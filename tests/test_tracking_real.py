"""The LK tracker on real tissue texture under known motion, its image preprocessing, and the
OpenCV candidates it is measured against (``benchmarks/bench_tracking.py``)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import cv2
import numpy as np
import pytest

from tt_viz.synthetic import (
    TOOL_LANDMARKS,
    bundled_frame,
    instrument_suite,
    real_texture_suite,
)
from tt_viz.tracking import LKTracker, PointTracker, baselines
from tt_viz.tracking.baselines import (
    ContribMissingError,
    CSRTTracker,
    DenseFlowTracker,
    PlainLKTracker,
    RLOFTracker,
    missing_contrib,
)
from tt_viz.tracking.metrics import score_tracks
from tt_viz.tracking.preprocess import glare_mask, local_mean, normalise_contrast

N_FRAMES = 30


@pytest.fixture(scope="module")
def suite():
    """The real-texture sequences on the frame shipped in the package (so the figures do not
    depend on whether ../shared is there)."""
    seqs = real_texture_suite([bundled_frame()], n_frames=N_FRAMES, seed=0)
    return {s.name: s for s in seqs}


def _track(tracker, s, masks: bool = False):
    m = (lambda: iter(s.masks)) if masks else None
    return tracker.track(lambda: iter(s.frames), s.n_frames, s.query_xy, 0, m)


def _scores(res, s):
    return score_tracks(res.xy, res.visible, s.points, s.visible, exclude_frame=0)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "bound"),
    # About 3x the median errors measured here (0.033, 0.047, 0.032, 0.15, 0.11, 0.050 px):
    # a tenfold regression fails.
    [
        ("motion", 0.1),
        ("illumination", 0.15),
        ("highlights", 0.1),
        ("blur_haze", 0.45),
        ("all", 0.35),
        ("deformation", 0.15),
    ],
)
def test_at_least_as_good_as_plain_lk(suite, name, bound):
    s = suite[name]
    ours = _scores(_track(LKTracker(), s, masks=True), s)
    plain = _scores(_track(PlainLKTracker(), s), s)
    assert ours.delta_avg >= plain.delta_avg
    assert ours.median_px <= plain.median_px
    assert ours.median_px < bound


@pytest.mark.slow
@pytest.mark.parametrize("name", ["illumination", "highlights", "blur_haze", "deformation"])
def test_appearance_change_is_not_occlusion(suite, name):
    """Nothing occludes a point in these sequences: illumination, highlights, blur and haze must
    not make the tracker call points hidden."""
    s = suite[name]
    assert s.visible.all()
    res = _track(LKTracker(), s)
    # Measured 1.000, 0.997, 1.000, 0.994: three times the largest miss rate fails.
    assert _scores(res, s).visible_recall >= 0.985
    assert (res.confidence[res.visible] > 0).all()


@pytest.mark.slow
def test_tool_occlusion_is_caught_with_masks(suite):
    s = suite["tool"]
    assert (~s.visible).any()
    res = _track(LKTracker(), s, masks=True)
    sc = _scores(res, s)
    assert sc.occlusion_recall >= 0.97  # measured 1.000
    assert sc.visible_recall >= 0.98  # measured 0.993: three times the misses fail
    assert sc.median_px < 0.13  # 3x the measured 0.043 px
    assert (res.confidence[~res.visible] == 0).all()
    assert ((res.confidence >= 0) & (res.confidence <= 1)).all()


@pytest.fixture(scope="module")
def instruments():
    """The instrument sequences on the bundled frame (``sweep``: 1.5x the frames)."""
    return {s.name: s for s in instrument_suite([bundled_frame()], n_frames=N_FRAMES, seed=0)}


def _with_tool_landmarks(s):
    """The tissue points and the tool's tip and shaft landmarks (a group of their own)."""
    lm, lv = s.on_instrument(0, TOOL_LANDMARKS)
    q = np.concatenate([s.query_xy, lm[0]])
    groups = np.r_[np.zeros(len(s.query_xy), np.intp), np.ones(len(lm[0]), np.intp)]
    return q, groups, lm, lv


@pytest.mark.slow
@pytest.mark.parametrize("name", ["tool", "two_tools"])
def test_tool_landmarks_without_masks_move_as_one_rigid_body(suite, instruments, name):
    """Tip and shaft landmarks tracked without masks, as their own small group beside the
    tissue, are one rigid instrument: tracked by its appearance between them, they are followed
    to a fraction of a pixel at 33 px a frame (peaks 48), where plain LK (the tracker's answer
    before: its windows hold more tissue than metal) loses them."""
    s = suite.get(name) or instruments[name]
    q, groups, lm, lv = _with_tool_landmarks(s)
    res = LKTracker().track(lambda: iter(s.frames), s.n_frames, q, 0, None, groups=groups)
    plain = PlainLKTracker().track(lambda: iter(s.frames), s.n_frames, lm[0])
    n = len(s.query_xy)
    ours = score_tracks(res.xy[:, n:], res.visible[:, n:], lm, lv, exclude_frame=0)
    base = score_tracks(plain.xy, plain.visible, lm, lv, exclude_frame=0)
    assert np.median(np.linalg.norm(np.diff(lm[:, 0], axis=0), axis=-1)) > 30.0
    assert base.median_px > 50.0  # measured 101 and 81 px
    assert ours.median_px < 0.3  # measured 0.03 and 0.09 px
    assert ours.delta_avg >= 0.99 and ours.visible_recall >= 0.95  # measured 1.000, 1.000
    assert ours.average_jaccard > base.average_jaccard + 0.5
    assert ((res.confidence >= 0) & (res.confidence <= 1)).all()
    assert (res.confidence[:, n:][res.visible[:, n:]] > 0.5).all()
    # The tissue beside it is tracked as without the tool points.
    alone = LKTracker().track(lambda: iter(s.frames), s.n_frames, s.query_xy)
    np.testing.assert_array_equal(res.xy[:, :n], alone.xy)


@pytest.mark.slow
def test_synthetic_scenes_no_worse_than_before():
    from tt_viz.synthetic import SceneConfig, make_session

    s = make_session(0, config=SceneConfig(n_frames=40))
    rendered = [s.render(k) for k in range(s.n_frames)]
    tissue = s.annotation.indices("tissue")
    gt, gv = s.tracks.xy[:, tissue], s.tracks.visible[:, tissue]
    res = LKTracker().track(
        lambda: (f for f, _ in rendered),
        s.n_frames,
        gt[0],
        0,
        lambda: (m for _, m in rendered),
    )
    sc = score_tracks(res.xy, res.visible, gt, gv, exclude_frame=0)
    assert sc.median_px <= 0.1  # measured 0.051 px
    assert sc.occlusion_recall >= 0.97  # measured 1.000
    assert sc.visible_recall >= 0.993  # measured 0.9975: three times the misses fail


# --- preprocessing ----------------------------------------------------------------------------


def test_glare_mask_finds_bright_unsaturated_spots_only():
    img = np.full((64, 96, 3), (150, 60, 50), np.uint8)  # reddish tissue
    cv2.circle(img, (20, 30), 5, (255, 255, 255), -1)  # a highlight
    cv2.circle(img, (70, 30), 5, (255, 40, 40), -1)  # bright but saturated red: not glare
    m = glare_mask(img, grow=0)
    assert m is not None and m[30, 20] and not m[30, 70]
    assert m.sum() == (np.all(img == 255, axis=-1)).sum()
    assert glare_mask(np.full((8, 8, 3), 100, np.uint8)) is None
    grey = np.zeros((8, 8), np.uint8)
    grey[2, 3] = 250
    assert glare_mask(grey, grow=0)[2, 3]


def test_normalise_contrast_cancels_a_local_gain_and_offset():
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur(rng.normal(0, 1, (256, 256)).astype(np.float32), (0, 0), 2.0)
    base = 128 + 40 * tex / tex.std()
    yy, xx = np.mgrid[0:256, 0:256]
    gain = 0.6 + 0.5 * xx / 255.0  # illumination varying across the image
    lit = gain * base + 15.0 * yy / 255.0
    a = normalise_contrast(np.clip(base, 0, 255).astype(np.uint8), 24.0, 2.0).astype(float)
    b = normalise_contrast(np.clip(lit, 0, 255).astype(np.uint8), 24.0, 2.0).astype(float)
    inner = (slice(40, -40), slice(40, -40))
    # Measured: median difference 0, correlation 0.9998 (three times its shortfall fails).
    assert np.median(np.abs(a - b)[inner]) <= 0.5
    assert np.corrcoef(a[inner].ravel(), b[inner].ravel())[0, 1] > 0.9995


def test_local_mean_of_constants_and_ramps():
    c = np.full((128, 160), 7.5, np.float32)
    np.testing.assert_allclose(local_mean(c, 24.0), 7.5, rtol=1e-5)
    ramp = np.tile(np.arange(160, dtype=np.float32), (128, 1))
    m = local_mean(ramp, 8.0)
    # Measured within 1.5e-5 (one float32 step at these values).
    np.testing.assert_allclose(m[40:-40, 40:-40], ramp[40:-40, 40:-40], atol=5e-5)


# --- the candidates ---------------------------------------------------------------------------


def _shifted(n_frames: int = 6, step=(2, 1)):
    """A real frame moved by whole pixels each frame; points and their true positions."""
    base = bundled_frame()
    frames = [np.roll(base, (k * step[1], k * step[0]), axis=(0, 1)) for k in range(n_frames)]
    q = np.array([[200.5, 180.5], [320.25, 260.75], [420.0, 300.0]])
    truth = q[None] + np.arange(n_frames)[:, None, None] * np.array(step, float)
    return frames, q, truth


@pytest.mark.parametrize(
    ("tracker", "tol"),
    # Measured largest errors: 0.008, 0.33, 0.049, 0.049, 1.5 px.
    [
        (PlainLKTracker(), 0.025),
        (DenseFlowTracker("dis-medium"), 0.5),
        (DenseFlowTracker("farneback"), 0.15),
        # RLOF and CSRT: OpenCV's contrib build only (the `baselines` extra).
        pytest.param(
            RLOFTracker(),
            0.15,
            marks=pytest.mark.skipif(
                RLOFTracker.unavailable() is not None, reason=str(RLOFTracker.unavailable())
            ),
        ),
        pytest.param(
            CSRTTracker(),
            2.0,  # whole-pixel boxes
            marks=pytest.mark.skipif(
                CSRTTracker.unavailable() is not None, reason=str(CSRTTracker.unavailable())
            ),
        ),
    ],
    ids=["plain-lk", "dis", "farneback", "rlof", "csrt"],
)
def test_candidates_follow_a_translation(tracker, tol):
    frames, q, truth = _shifted()
    # The whole PointTracker signature: masks and groups are accepted (and ignored).
    tracker_: PointTracker = tracker
    res = tracker_.track(
        lambda: iter(frames), len(frames), q, 0, None, None, groups=np.zeros(len(q), np.intp)
    )
    assert res.xy.shape == truth.shape and res.xy.dtype == np.float64
    assert res.visible.shape == truth.shape[:2] and res.visible.dtype == np.bool_
    assert np.abs(res.xy - truth).max() < tol
    assert res.visible.all()


def test_contrib_trackers_say_why_they_cannot_run_on_the_plain_build(monkeypatch):
    # The plain build: no cv2.optflow, no CSRT (top level or legacy).
    monkeypatch.setattr(baselines, "cv2", type("PlainCV2", (), {"legacy": object()})())
    missing = missing_contrib()
    assert set(missing) == {"RLOF", "CSRT"}
    for name, tracker in (("RLOF", RLOFTracker()), ("CSRT", CSRTTracker())):
        why = type(tracker).unavailable()
        assert why == missing[name] and "contrib" in why and "baselines" in why
        frames, q, _ = _shifted(2)
        with pytest.raises(ContribMissingError, match=rf"^{name} .*contrib build"):
            tracker.track(lambda f=frames: iter(f), 2, q)


def test_contrib_trackers_are_found_where_the_build_has_them(monkeypatch):
    def rlof(*_args):
        raise AssertionError("not called")

    legacy = type("Legacy", (), {"TrackerCSRT_create": staticmethod(lambda: "legacy csrt")})()
    optflow = type("Optflow", (), {"calcOpticalFlowSparseRLOF": staticmethod(rlof)})()
    monkeypatch.setattr(baselines, "cv2", type("ContribCV2", (), {"optflow": optflow})())
    assert RLOFTracker.unavailable() is None and "RLOF" not in missing_contrib()
    assert CSRTTracker.unavailable() is not None  # no CSRT at all in this stub
    monkeypatch.setattr(baselines.cv2, "legacy", legacy, raising=False)
    assert CSRTTracker.unavailable() is None and missing_contrib() == {}
    assert baselines._csrt_factory()() == "legacy csrt"


def test_the_tracking_benchmark_skips_the_contrib_trackers_and_says_why(monkeypatch):
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_tracking.py"
    spec = importlib.util.spec_from_file_location("bench_tracking", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    monkeypatch.setattr(baselines, "cv2", type("PlainCV2", (), {})())
    assert {"RLOF", "CSRT"}.isdisjoint(bench.candidates(False))
    assert bench.candidates(False).keys() == bench.candidates(True).keys()
    assert bench.skipped(False) == [RLOFTracker.unavailable(), CSRTTracker.unavailable()]
    assert all("contrib build" in why for why in bench.skipped(False))
    assert bench.skipped(True) == ["RLOF: left out by --fast", "CSRT: left out by --fast"]


def test_candidates_track_backward_from_a_later_query_frame():
    frames, _, truth = _shifted()
    res = PlainLKTracker().track(lambda: iter(frames), len(frames), truth[3], 3)
    assert np.abs(res.xy - truth).max() < 0.015  # measured 0.004 px


def test_plain_lk_is_opencv_lk_without_checks():
    frames, q, _ = _shifted(3)
    res = PlainLKTracker(window=15, levels=2).track(lambda: iter(frames), 3, q)
    g = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames]
    p = (q - 0.5).astype(np.float32).reshape(-1, 1, 2)
    for k in (1, 2):
        p, _, _ = cv2.calcOpticalFlowPyrLK(g[k - 1], g[k], p, None, winSize=(15, 15), maxLevel=2)
        np.testing.assert_allclose(res.xy[k], p.reshape(-1, 2) + 0.5, atol=1e-4)


def test_dense_flow_rejects_unknown_methods():
    with pytest.raises(ValueError, match="unknown dense flow"):
        DenseFlowTracker("nope")  # type: ignore[arg-type]


def test_tracks_do_not_depend_on_opencvs_thread_count(suite):
    """A batch's workers run OpenCV on cores // workers threads, `run` on every core: the
    tracks must be the same bits either way (on real texture with deformation)."""
    s = suite["all"]
    before = cv2.getNumThreads()
    try:
        runs = []
        for n in (1, 2):
            cv2.setNumThreads(n)
            runs.append(_track(LKTracker(), s))
    finally:
        cv2.setNumThreads(before)
    np.testing.assert_array_equal(runs[0].xy, runs[1].xy)
    np.testing.assert_array_equal(runs[0].visible, runs[1].visible)
    assert np.isfinite(runs[0].xy).any()
