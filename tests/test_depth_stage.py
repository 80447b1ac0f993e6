"""The 3D stage against the synthetic scene's exact 3D truth: lifted landmarks, region means, the
3D frame, the tip's distance and contact, clouds, the predicted contact point; one frame in
memory; sessions without depth unchanged."""

from __future__ import annotations

import dataclasses
import weakref

import numpy as np
import pytest

from tt_viz.learn.estimator import ToolTissueModel
from tt_viz.metrics import contact_summary
from tt_viz.pipeline import prepare_session, run_pipeline, session_geometry
from tt_viz.records import Observer, Settings
from tt_viz.report import contact_lines
from tt_viz.synthetic import SceneConfig, make_demonstrations, scene_depth, session_input
from tt_viz.tissue.lift import (
    CLOUD_POINTS,
    CLOUD_STRIDE,
    GeometrySettings,
    contact_error,
    region_covariances,
)
from tt_viz.tissue.regions import Regions

CFG = SceneConfig(width=320, height=256, n_frames=30)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cos = np.einsum("ti,ti->t", a, b) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


class _Map(np.ndarray):
    """An array that can be weakly referenced (plain ndarrays cannot)."""


def one_at_a_time(maps, alive: list):
    """Yield ``maps`` and fail as soon as an earlier one than the last is still referenced when
    the next is asked for (the consumer's loop variable holds the last until it gets the next)."""
    for m in maps:
        refs = [r for r in alive if r() is not None]
        assert len(refs) <= 1, f"{len(refs)} earlier maps still in memory"
        a = np.asarray(m).view(_Map)
        alive.append(weakref.ref(a))
        yield a
        del a


def _with_depth(scene, held_out=False, guard: list | None = None):
    d = scene_depth(scene)
    s = session_input(scene, held_out=held_out)
    if guard is None:
        return dataclasses.replace(s, iter_depth=d.iter_depth, camera=d.camera), d

    def wrap(it):
        alive: list = []  # one stream's maps
        guard.append(alive)
        return lambda: one_at_a_time(it(), alive)

    return (
        dataclasses.replace(
            s,
            iter_depth=wrap(d.iter_depth),
            iter_masks=wrap(s.iter_masks),
            iter_frames=wrap(s.iter_frames),
            camera=d.camera,
        ),
        d,
    )


@pytest.fixture(scope="module")
def scenes():
    return make_demonstrations(2, n_frames=CFG.n_frames, seed=5, config=CFG)


@pytest.fixture(scope="module")
def lifted(scenes):
    guard: list = []
    s, d = _with_depth(scenes[0], guard=guard)
    p = prepare_session(s, Settings())
    g = session_geometry(s, p, GeometrySettings())
    return scenes[0], d, p, g, guard


def test_landmarks_lifted_within_one_percent_of_the_true_depth(lifted):
    scene, d, _p, g, _ = lifted
    truth = d.landmarks_3d()
    tissue = scene.annotation.indices("tissue")
    vis = scene.tracks.visible[:, tissue]
    z, zt = g.landmarks[:, tissue, 2], truth[:, tissue, 2]
    assert np.isfinite(z[vis]).all() and np.isnan(z[~vis]).all()  # hidden landmarks: NaN
    assert (np.abs(z[vis] - zt[vis]) / zt[vis]).max() < 0.01
    assert g.landmarks.shape == (CFG.n_frames, scene.tracks.xy.shape[1], 3)


def test_tool_landmarks_from_the_tools_own_depth(lifted):
    scene, d, _p, g, _ = lifted
    tip, shaft = scene.annotation.indices("tool_tip"), scene.annotation.indices("tool_shaft")
    assert g.tool.shape == (CFG.n_frames, 1 + shaft.size, 3)
    np.testing.assert_array_equal(g.tool, g.landmarks[:, np.concatenate([tip, shaft])])
    seen = scene.tracks.visible[:, tip[0]]
    err = np.linalg.norm(g.tool[seen, 0] - d.tip_3d()[seen], axis=-1)
    assert err.max() < 0.5
    # The shaft rises towards the camera away from the tip: nearer than the tissue under it.
    under = d.landmarks_3d()[:, shaft, 2]
    vis = scene.tracks.visible[:, shaft]
    assert (g.tool[:, 1:, 2][vis] < under[vis] - 1.0).all()


def test_tip_distance_within_half_a_millimetre_and_contact(lifted):
    _scene, d, _p, g, _ = lifted
    assert np.isfinite(g.distance).all()
    assert np.abs(g.distance - d.tip_height).max() < 0.5
    assert np.linalg.norm(g.tip - d.tip_3d(), axis=-1).max() < 0.5
    truth = d.tip_height
    assert (truth == 0).any() and (truth > 4).any()  # the scene touches and hovers
    clear = np.abs(truth - g.contact_threshold) > 0.5
    np.testing.assert_array_equal(g.contact[clear], (truth < g.contact_threshold)[clear])


def test_region_means_and_3d_frame_against_the_truth(lifted):
    scene, d, p, g, _ = lifted
    regions = p.regions
    idx = regions.landmark_index
    truth = d.landmarks_3d()[:, idx]
    vis = scene.tracks.visible[:, idx]
    for j in range(regions.n_regions):
        sel = regions.labels == j
        w = vis[:, sel].astype(float)
        mean = np.einsum("tm,tmi->ti", w, truth[:, sel]) / w.sum(axis=1)[:, None]
        assert np.linalg.norm(g.region_means[:, j] - mean, axis=-1).max() < 0.01 * 80
    assert g.region_covariances.shape == (CFG.n_frames, regions.n_regions, 3, 3)
    assert _angle_deg(g.frame.normal, d.normal).max() < 2.0


def test_clouds_every_fifth_frame_at_the_budget_on_the_true_surface(lifted):
    scene, d, _p, g, _ = lifted
    assert (CLOUD_POINTS, CLOUD_STRIDE) == (1_000, 10)
    frames = np.unique(g.cloud_frames)
    np.testing.assert_array_equal(frames, np.arange(0, CFG.n_frames, CLOUD_STRIDE))
    assert (np.diff(g.cloud_frames) >= 0).all()
    for k in frames:
        rows = g.cloud(k)
        pts = g.cloud_positions[rows].astype(np.float64)
        assert 0.7 * CLOUD_POINTS < pts.shape[0] <= CLOUD_POINTS
        assert np.abs(pts @ d.normal[k] - d.offset[k]).max() < 0.02  # on the plane, not the tool
        px = d.camera.project(pts)
        assert not scene.tool_mask(k)[px[:, 1].astype(int), px[:, 0].astype(int)].any()
    assert g.cloud_colors.dtype == np.uint8 and g.cloud_colors.std() > 5  # the frame's colours


def test_the_stage_holds_one_frame_at_a_time(lifted):
    *_, guard = lifted
    # Every depth map, mask and frame went through the guard, which never saw two alive.
    assert [len(alive) for alive in guard] == [CFG.n_frames] * 3
    assert all(r() is None for alive in guard for r in alive)  # and the stage kept none


def test_other_cloud_settings_and_a_bad_threshold(lifted, scenes):
    scene, _d, p, _, _ = lifted
    s, _ = _with_depth(scene)
    g = session_geometry(s, p, GeometrySettings(cloud_points=200, cloud_stride=7))
    np.testing.assert_array_equal(np.unique(g.cloud_frames), [0, 7, 14, 21, 28])
    assert np.bincount(g.cloud_frames).max() <= 200
    for bad in ({"contact_threshold": 0.0}, {"cloud_points": 0}, {"cloud_stride": 0}):
        with pytest.raises(ValueError):
            GeometrySettings(**bad)


def test_fewer_than_three_regions_warn_and_give_no_geometry(lifted):
    scene, _d, p, _, _ = lifted
    two = Regions(
        names=("a", "b"),
        landmark_index=p.regions.landmark_index,
        labels=(p.regions.labels % 2).astype(np.intp),
        expert=np.ones(2, bool),
    )
    s, _ = _with_depth(scene)
    with pytest.warns(UserWarning, match="no 3D view"):
        assert session_geometry(s, dataclasses.replace(p, regions=two)) is None
    assert session_geometry(session_input(scene), p) is None  # no depth: nothing


def test_region_covariances_by_hand():
    pts = np.full((2, 4, 3), np.nan)
    pts[0, :3] = [[0, 0, 0], [2, 0, 0], [1, 3, 0]]
    pts[1, 0] = [1, 1, 1]  # one point: no covariance
    cov = region_covariances(pts, np.array([0, 0, 0, 1]), 2)
    np.testing.assert_allclose(cov[0, 0], np.cov(pts[0, :3].T))
    assert np.isnan(cov[0, 1]).all() and np.isnan(cov[1]).all()


class _Events(Observer):
    def __init__(self):
        self.events = []

    def tool_ready(self, session, demonstration):
        self.events.append(("tool", session.name))

    def geometry_ready(self, session, geometry):
        self.events.append(("geometry", session.name, geometry.predicted_tip is None))

    def prediction_ready(self, result):
        self.events.append(("prediction", result.name))


@pytest.fixture(scope="module")
def run(scenes):
    with_depth, d = _with_depth(scenes[1], held_out=True)
    sessions = [session_input(scenes[0]), with_depth]
    events = _Events()
    model = ToolTissueModel(n_components=3)
    result = run_pipeline(sessions, model, Settings(), observer=events)
    return result, d, events


def test_pipeline_events_and_only_sessions_with_depth_get_geometry(run):
    result, _, events = run
    first, second = (r.name for r in result.sessions)
    assert events.events == [
        ("tool", first),
        ("tool", second),
        ("geometry", second, True),  # right after its tool stage, before the prediction
        ("prediction", first),
        ("prediction", second),
    ]
    assert result.sessions[0].geometry is None
    assert "contact" not in result.metrics["sessions"][first]


def test_predicted_contact_points_on_the_true_surface(run):
    result, d, _ = run
    r = result.sessions[1]
    g = r.geometry
    for name, points, xy in (
        ("predicted", g.predicted_tip, r.prediction.xy),
        ("observed", g.tip_surface, r.demonstration.tool_xy),
    ):
        ok = np.isfinite(points).all(axis=-1)
        assert ok.mean() > 0.9, name
        off = np.einsum("ti,ti->t", points[ok], d.normal[ok]) - d.offset[ok]
        assert np.abs(off).max() < 0.05, name  # on the plane
        np.testing.assert_allclose(d.camera.project(points[ok]), xy[ok], atol=1e-6)  # on the ray
    # Against the truth: the predicted pixel's point on the true plane.
    ok = np.isfinite(g.predicted_tip).all(axis=-1)
    truth = np.stack([d.tissue_points(k, r.prediction.xy[k]) for k in np.flatnonzero(ok)])
    assert np.linalg.norm(g.predicted_tip[ok] - truth, axis=-1).max() < 0.05
    err = contact_error(g)
    np.testing.assert_allclose(err, np.linalg.norm(g.predicted_tip - g.tip_surface, axis=-1))


def test_contact_metrics_and_summary_line(run):
    result, d, _ = run
    r = result.sessions[1]
    c = result.metrics["sessions"][r.name]["contact"]
    assert c == contact_summary(r)["contact"]
    assert c["unit"] == "mm" and c["threshold"] == 1.0
    assert c["frames_measured"] == int(np.isfinite(r.geometry.distance).sum())
    truth = d.tip_height[r.demonstration.tool_visible]
    assert abs(c["distance"]["max"] - truth.max()) < 0.5
    assert abs(c["distance"]["min"] - truth.min()) < 0.5
    assert c["contact_frames"] == int(r.geometry.contact.sum()) > 0
    assert c["landmarks_lifted"] == 1.0
    err = c["predicted_contact_error"]
    assert err["train"] == {"mean": None, "median": None, "frames": 0}  # held out: all test
    scored = r.errors.scored & np.isfinite(contact_error(r.geometry))
    assert err["test"]["frames"] == int(scored.sum()) > 0
    assert err["test"]["mean"] == pytest.approx(float(contact_error(r.geometry)[scored].mean()))
    # The 3D error is the 2D error on the surface: about a pixel's size there per px.
    px_mm = 80.0 / d.camera.fx
    mean_px = float(r.errors.position_px[r.errors.scored].mean())
    assert 0.3 * mean_px * px_mm < err["test"]["mean"] < 3.0 * mean_px * px_mm
    (line,) = contact_lines(result.metrics)
    assert line.startswith(f"{r.name} in 3D: tip ")
    assert f"contact (< 1 mm) in {c['contact_frames']} of {CFG.n_frames} frames" in line
    assert f"{err['test']['mean']:.2f} mm (test)" in line and "train" not in line
