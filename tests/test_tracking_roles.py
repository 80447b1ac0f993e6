"""Any point in any role, and points found again once the tool has passed: the LK tracker on the
real-texture instrument sequences (``tt_viz.synthetic.instrument_suite``: a real frame warped
by a known motion, instruments with their own rigid motion, exact ground truth), against plain
LK; and the parts that do it (the exhaustive search, a rigid group)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tt_viz.synthetic import BODY_POINTS, TOOL_LANDMARKS, bundled_frame, instrument_suite
from tt_viz.synthetic.tool import tool_layers
from tt_viz.tracking import LKSettings, LKTracker, TrackResult
from tt_viz.tracking._affine import make_templates
from tt_viz.tracking.baselines import PlainLKTracker
from tt_viz.tracking.metrics import score_tracks
from tt_viz.tracking.rigid import RigidGroup, pyramid
from tt_viz.tracking.search import search_templates

N_FRAMES = 30


@pytest.fixture(scope="module")
def seqs():
    """The instrument sequences on the frame shipped in the package (``sweep``: 45 frames)."""
    return {s.name: s for s in instrument_suite([bundled_frame()], n_frames=N_FRAMES, seed=0)}


def _wrong_role(s):
    """The tissue points, then the body points of both instruments (labelled tissue too)."""
    on = [s.on_instrument(i, BODY_POINTS) for i in range(len(s.instruments))]
    pts = np.concatenate([s.points] + [p for p, _ in on], axis=1)
    vis = np.concatenate([s.visible] + [v for _, v in on], axis=1)
    return pts, vis


def _track(tracker, s, q, masks=False):
    m = (lambda: iter(s.masks)) if masks else None
    return tracker.track(lambda: iter(s.frames), s.n_frames, q, 0, m)


def _scores(res, pts, vis, sl):
    return score_tracks(res.xy[:, sl], res.visible[:, sl], pts[:, sl], vis[:, sl], exclude_frame=0)


@pytest.mark.slow
def test_tissue_labels_on_instruments_with_masks(seqs):
    """Points labelled tissue on two moving instruments (33 px a frame), with masks: each
    piece of the mask with two or more of them is one rigid instrument, tracked by its
    appearance; they are followed (and flagged as followed on their own evidence), not carried
    with the tissue. Before, a point on the mask at the query frame was hidden for good and
    carried with the tissue: 128 px off (plain LK: 61 px). The tissue points are tracked as
    without them."""
    s = seqs["two_tools"]
    pts, vis = _wrong_role(s)
    n = len(s.query_xy)
    res = _track(LKTracker(), s, pts[0], masks=True)
    plain = _track(PlainLKTracker(), s, pts[0])
    ours, base = _scores(res, pts, vis, slice(n, None)), _scores(plain, pts, vis, slice(n, None))
    assert ours.median_px < 0.5  # measured 0.07 px
    assert ours.delta_avg > base.delta_avg + 0.5  # measured 0.931 vs 0.294
    assert ours.average_jaccard > base.average_jaccard + 0.5  # measured 0.906 vs 0.215
    assert ours.visible_recall > 0.8  # measured 0.910
    assert res.own_motion is not None
    assert res.own_motion[:, n:].all() and not res.own_motion[:, :n].any()
    alone = _track(LKTracker(), s, s.query_xy, masks=True)
    np.testing.assert_array_equal(res.xy[:, :n], alone.xy)
    np.testing.assert_array_equal(res.visible[:, :n], alone.visible)


@pytest.mark.slow
def test_tissue_labels_on_instruments_without_masks():
    """Without masks, points labelled tissue on the instruments (16 px a frame, peaks 24) are
    followed on their own evidence once their own flow and appearance keep disagreeing with the
    tissue around them; those that then move as one body are tracked as one instrument. Plain
    LK's median, delta_avg and average Jaccard are beaten (before: 99 px, 0.244, 0.178), and
    the tissue points stay as good as tracked alone."""
    (s,) = instrument_suite([bundled_frame()], n_frames=60, seed=0, names=["two_tools"])
    pts, vis = _wrong_role(s)
    n = len(s.query_xy)
    res = _track(LKTracker(), s, pts[0])
    plain = _track(PlainLKTracker(), s, pts[0])
    ours, base = _scores(res, pts, vis, slice(n, None)), _scores(plain, pts, vis, slice(n, None))
    assert ours.median_px < 0.7 * base.median_px  # measured 3.15 vs 6.90 px
    assert ours.delta_avg > base.delta_avg  # measured 0.578 vs 0.550
    assert ours.average_jaccard > base.average_jaccard + 0.05  # measured 0.472 vs 0.388
    assert res.own_motion is not None and res.own_motion[1:, n:].mean() > 0.3  # measured 0.47
    assert res.own_motion[1:, :n].mean() < 0.05  # measured 0.019
    tissue = _scores(res, pts, vis, slice(0, n))
    alone = _track(LKTracker(), s, s.query_xy)
    alone_sc = score_tracks(alone.xy, alone.visible, s.points, s.visible, exclude_frame=0)
    assert tissue.delta_avg >= alone_sc.delta_avg - 0.002  # measured 1.000 and 1.000
    assert tissue.median_px <= alone_sc.median_px + 0.005  # measured 0.041 and 0.041
    assert ((res.confidence >= 0) & (res.confidence <= 1)).all()
    assert (res.confidence[~res.visible] == 0).all()


def _reacquired_after(visible, truth):
    """Frames from each uncovering until the tracker marks the point visible (inf: never)."""
    waits = []
    for i in range(truth.shape[1]):
        g, v = truth[:, i], visible[:, i]
        for t in np.flatnonzero(g[1:] & ~g[:-1]) + 1:
            end = t + int(np.argmin(g[t:])) if not g[t:].all() else len(g)
            seen = np.flatnonzero(v[t:end])
            waits.append(float(seen[0]) if seen.size else np.inf)
    return np.array(waits)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 10])
def test_points_are_found_again_once_the_tool_has_passed(seqs, seed):
    """A wide instrument crosses the tissue, stays over one part of it while that part deforms
    (25 px), and leaves: every point it covered is hidden while covered and looked for again
    at once when it comes out (an exhaustive search of its templates around the neighbours'
    estimate, verified by the affine match), and is back within a few frames. Before: visible
    recall after uncovering 0.770 / 0.804, some points never found again."""
    s = seqs["sweep"] if seed == 0 else instrument_suite([bundled_frame()], n_frames=60, seed=seed,
                                                         names=["sweep"])[0]  # fmt: skip
    res = _track(LKTracker(), s, s.query_xy, masks=True)
    sc = score_tracks(res.xy, res.visible, s.points, s.visible, exclude_frame=0)
    g = s.visible
    assert (~g).any(axis=0).sum() >= 8
    after = g & (np.cumsum(~g, axis=0) > 0)  # seen again after the tool passed
    assert res.visible[after].mean() >= 0.95  # measured 1.000 / 0.986
    assert sc.occlusion_recall >= 0.9  # measured 0.990 / 1.000
    wait = _reacquired_after(res.visible, g)
    assert np.median(wait) <= 1 and (wait <= 3).mean() >= 0.9  # measured 0 / 0, 100 % / 100 %
    err = np.linalg.norm(res.xy - s.points, axis=-1)
    assert np.median(err[after & res.visible]) < 0.15  # measured 0.05 px


@pytest.mark.slow
def test_tracks_do_not_depend_on_opencvs_thread_count(seqs):
    """The same bits with 1 and 2 OpenCV threads on the new paths too: rigid groups (tool
    landmarks without masks, tissue labels on the mask), points followed on their own evidence,
    the exhaustive search after the tool has passed."""
    s = seqs["two_tools"]
    pts, _ = _wrong_role(s)
    lm, _ = s.on_instrument(0, TOOL_LANDMARKS)
    q = np.concatenate([pts[0], lm[0]])
    groups = np.r_[np.zeros(len(pts[0]), np.intp), np.ones(len(lm[0]), np.intp)]
    cases = [
        (s, q, groups, None),
        (s, pts[0], None, lambda: iter(s.masks)),
        (seqs["sweep"], seqs["sweep"].query_xy, None, lambda: iter(seqs["sweep"].masks)),
    ]
    before = cv2.getNumThreads()
    try:
        for seq, query, grp, masks in cases:
            runs = []
            for n in (1, 2):
                cv2.setNumThreads(n)
                runs.append(
                    LKTracker().track(
                        lambda seq=seq: iter(seq.frames),
                        seq.n_frames,
                        query,
                        0,
                        masks,
                        groups=grp,
                    )
                )
            np.testing.assert_array_equal(runs[0].xy, runs[1].xy)
            np.testing.assert_array_equal(runs[0].visible, runs[1].visible)
            np.testing.assert_array_equal(runs[0].own_motion, runs[1].own_motion)
    finally:
        cv2.setNumThreads(before)


@pytest.mark.slow
def test_track_landmarks_passes_the_flag_to_the_tracks_and_the_recording(seqs, tmp_path):
    """What ``tt-viz run`` does with masks: tissue landmarks by the tracker, the tool's from the
    masks; a tissue label on an instrument is flagged in ``Tracks.own_motion`` (False for the
    tool landmarks placed from the masks), kept by tracks.npz, and drawn larger."""
    from tt_viz.io import read_tracks, write_tracks
    from tt_viz.io.landmarks import Annotation, Landmark
    from tt_viz.tracking import track_landmarks
    from tt_viz.viz import log_tissue, paths
    from tt_viz.viz.style import LANDMARK_RADIUS

    s = seqs["two_tools"]
    pts, _ = _wrong_role(s)
    lm, _ = s.on_instrument(0, TOOL_LANDMARKS)
    marks = [Landmark(f"t{i}", "tissue", tuple(p)) for i, p in enumerate(pts[0])]
    marks += [Landmark("tip", "tool_tip", tuple(lm[0, 0]))]
    marks += [Landmark(f"shaft{i}", "tool_shaft", tuple(p)) for i, p in enumerate(lm[0, 1:])]
    ann = Annotation(frame=0, landmarks=tuple(marks))
    tracks = track_landmarks(ann, lambda: iter(s.frames), s.n_frames, lambda: iter(s.masks))
    n = len(s.query_xy)
    assert tracks.own_motion is not None
    assert tracks.own_motion[:, n : len(pts[0])].all()
    assert not tracks.own_motion[:, :n].any() and not tracks.own_motion[:, len(pts[0]) :].any()
    write_tracks(tmp_path / "t.npz", tracks)
    np.testing.assert_array_equal(read_tracks(tmp_path / "t.npz").own_motion, tracks.own_motion)

    class Out:
        def __init__(self) -> None:
            self.sent: list = []

        def static(self, *args):
            pass

        def send(self, cols):
            self.sent.append(cols)

    out = Out()
    log_tissue.log_landmarks(out, "s", tracks, np.zeros(len(marks), np.uint16))
    dots = next(c for c in out.sent if c.entity == paths.landmarks("s"))
    radii = np.asarray(dots.parts[0][1]["radii"]).reshape(tracks.visible.shape)
    big = log_tissue.OWN_MOTION_SCALE * LANDMARK_RADIUS
    expected = np.where(tracks.own_motion, big, LANDMARK_RADIUS)
    np.testing.assert_array_equal(radii, np.where(tracks.visible, expected, 0.0))


# --- the parts ----------------------------------------------------------------------------------


def test_search_finds_a_patch_moved_further_than_a_match_reaches():
    """The exhaustive search finds a point moved 17 px from its estimate, to a grid step, and
    leaves out blocked places and ones below the floor."""
    img = cv2.cvtColor(bundled_frame(), cv2.COLOR_RGB2GRAY).astype(np.float32)
    q = np.array([[300.3, 240.6], [200.0, 300.0]])
    t = make_templates(img, q, 10, step=2)
    moved = np.roll(img, (-5, 16), axis=(0, 1))  # content moves +16 px in x, -5 px in y
    truth = q + np.array([16.0, -5.0])
    res = search_templates(moved, t, np.arange(2), q, np.array([24.0, 24.0]), 2.0)
    assert res.xy.shape == (2, 3, 2) and res.score.shape == (2, 3)
    np.testing.assert_allclose(res.xy[:, 0], truth, atol=1.5)
    assert (res.score[:, 0] > 0.8).all() and (res.score[:, 0] > res.score[:, 1]).all()
    # Too small a disc does not reach it; a blocked place is not returned.
    near = search_templates(moved, t, np.arange(2), q, np.array([6.0, 6.0]), 2.0)
    assert (np.linalg.norm(near.xy[:, 0] - truth, axis=1) > 5).all()
    blocked = search_templates(
        moved, t, np.arange(2), q, np.array([24.0, 24.0]), 2.0,
        lambda places, j: np.linalg.norm(places - truth[j], axis=1) < 4.0,
    )  # fmt: skip
    assert (np.linalg.norm(blocked.xy[:, 0] - truth, axis=1) >= 4.0).all()
    floored = search_templates(moved, t, np.arange(2), q, np.array([24.0, 24.0]), 2.0, floor=0.99)
    assert (floored.score == -1.0).all() and np.isnan(floored.xy).all()


def test_rigid_group_recovers_an_instruments_similarity():
    """An instrument drawn over real tissue, moved by a known rotation, translation and scale
    (a 40 px step and 6 degrees): its tip and shaft points are found to a tenth of a pixel
    (the tissue behind does not move, so a point-by-point LK would stay with it)."""
    base = bundled_frame()
    size = (base.shape[1], base.shape[0])

    def draw(tip, angle, scale=1.0):
        a, rgb = tool_layers(44.0, 900.0, size, np.asarray(tip), angle, scale=scale)
        w = a.astype(np.float32)[..., None] / 255.0
        img = (base * (1 - w) + rgb * w).astype(np.uint8)
        return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)

    def points(tip, angle, scale=1.0):
        d = np.array([np.cos(angle), np.sin(angle)])
        return np.asarray(tip) - scale * np.array([0.0, 60.0, 120.0])[:, None] * d

    tip0, ang0 = (300.0, 200.0), np.deg2rad(-140.0)
    tip1, ang1, sc1 = (268.0, 176.0), np.deg2rad(-134.0), 1.03
    group = RigidGroup(pyramid(draw(tip0, ang0), 3), points(tip0, ang0))
    pose = group.step(pyramid(draw(tip1, ang1, sc1), 3))
    assert pose.found and pose.ncc > 0.9
    np.testing.assert_allclose(pose.xy, points(tip1, ang1, sc1), atol=0.1)
    # Where the instrument is gone, the group is not found and keeps its last pose.
    gone = group.step(pyramid(cv2.cvtColor(base, cv2.COLOR_RGB2GRAY), 3))
    assert not gone.found
    np.testing.assert_allclose(gone.xy, pose.xy)
    with pytest.raises(ValueError, match="at least 2 points"):
        RigidGroup(pyramid(draw(tip0, ang0), 3), points(tip0, ang0)[:1])


def test_settings_and_result_checks():
    with pytest.raises(ValueError, match="own_after"):
        LKSettings(own_confidence=0.0)
    with pytest.raises(ValueError, match="search_px"):
        LKSettings(search_max=-1.0)
    with pytest.raises(ValueError, match="group_half"):
        LKSettings(group_half=0.0)
    xy = np.zeros((3, 2, 2))
    with pytest.raises(ValueError, match="own_motion"):
        TrackResult(xy=xy, visible=np.ones((3, 2), bool), own_motion=np.ones((3, 1), bool))
