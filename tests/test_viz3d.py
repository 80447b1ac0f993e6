"""The 3D camera space in the recording, read back against a synthetic scene's exact 3D truth.

Three synthetic sessions (the last held out) go through the pipeline into a recording; the
first and the held-out one get their exact geometry (``tests/scene3d.py``) as the pipeline's
3D stage hands it, the middle one has no depth. Every check compares what the ``.rrd`` holds
with the scene's ground truth (plane, tip height, camera) or the Session3D it was given.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from blueprint_views import views as _views
from scene3d import CONTACT_MM, GeometryObserver, exact_session3d, tool_points
from scipy.spatial.transform import Rotation

from tt_viz.learn.estimator import ToolTissueModel
from tt_viz.pipeline import run_pipeline
from tt_viz.records import RunResult
from tt_viz.synthetic import SyntheticSession, make_demonstrations, session_input
from tt_viz.synthetic.depth import SceneDepth
from tt_viz.tissue.session3d import Session3D
from tt_viz.viz import inspect_recording, make_blueprint, paths
from tt_viz.viz.blueprint import SessionLayout
from tt_viz.viz.inspect import read_columns
from tt_viz.viz.log_space3d import frame_axis_length, tool_strips
from tt_viz.viz.sinks import APPLICATION_ID
from tt_viz.viz.style import CLASS_REGION, CLASS_TOOL_SHAFT, CLASS_TOOL_TIP

N_FRAMES = 24
F32 = {"rtol": 1e-6, "atol": 1e-4}  # float32 storage: ~1e-5 mm at 100 mm


@dataclass(frozen=True)
class Recorded:
    path: Path
    result: RunResult
    scenes: dict[str, SyntheticSession]
    geometry: dict[str, Session3D]
    depth: dict[str, SceneDepth]
    no_depth: str


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Recorded:
    scenes = make_demonstrations(3, n_frames=N_FRAMES, seed=0)
    inputs = [session_input(s, held_out=i == 2) for i, s in enumerate(scenes)]
    built = {s.name: exact_session3d(s, budget=500, stride=4) for s in (scenes[0], scenes[2])}
    geometry = {n: b[0] for n, b in built.items()}
    path = tmp_path_factory.mktemp("rec3d") / "run.rrd"
    rec = rr.RecordingStream(application_id=APPLICATION_ID, recording_id="test-3d")
    rec.save(path)
    obs = GeometryObserver(rec, geometry, sessions=[s.name for s in inputs])
    result = run_pipeline(inputs, ToolTissueModel(n_components=3), observer=obs)
    obs.close()
    return Recorded(
        path,
        result,
        {s.name: s for s in scenes},
        geometry,
        {n: b[1] for n, b in built.items()},
        scenes[1].name,
    )


@pytest.fixture(scope="module")
def summary(recorded) -> dict:
    return inspect_recording(recorded.path)


def _arr(rows) -> np.ndarray:
    return np.asarray(rows, dtype=np.float64)


def _rows(path: Path, entity: str, column: str) -> tuple[list[int], list[np.ndarray]]:
    cols = read_columns(path, entity)
    return cols["frame"], [_arr(v).reshape(len(v), -1) for v in cols[column]]


# --- what exists --------------------------------------------------------------------------------


@pytest.mark.slow
def test_camera_space_only_for_sessions_with_depth(recorded, summary):
    ents = summary["entities"]
    T = N_FRAMES
    for name, g in recorded.geometry.items():
        assert "Pinhole" in ents["/" + paths.video(name)]["archetypes"]
        expect = {
            "surface": ({"Points3D"}, len(np.unique(g.cloud_frames))),
            "landmarks": ({"Points3D"}, T),
            "regions": ({"Ellipsoids3D"}, T),
            "tissue_frame": ({"Arrows3D"}, T),
            "tool": ({"LineStrips3D", "Points3D"}, T),
            "predicted_contact": ({"Points3D"}, T),
        }
        assert set(expect) == set(paths.CAMERA_SPACE_PARTS)
        for part, (archetypes, rows) in expect.items():
            e = ents["/" + paths.camera_space_part(name, part)]
            assert archetypes <= set(e["archetypes"]), part
            assert e["rows"] == rows, part
        for series in paths.CONTACT_SERIES:
            assert "Scalars" in ents["/" + paths.contact_plot(name, series)]["archetypes"]
    plain = recorded.no_depth
    assert not any(e.startswith("/" + paths.camera_space(plain)) for e in ents)
    assert not any(e.startswith("/" + paths.contact_plots(plain)) for e in ents)
    assert "Pinhole" not in ents["/" + paths.video(plain)]["archetypes"]
    assert set(ents["/" + paths.video(plain)]["archetypes"]) == {"VideoStream"}


@pytest.mark.slow
def test_blueprint_has_the_camera_space_view_only_with_depth(recorded, summary):
    views = [(v["kind"], v["origin"]) for v in summary["views"]]
    for name in recorded.scenes:
        has_depth = name in recorded.geometry
        # the reference frame's 3D view, and the camera space's beside it for depth
        assert views.count(("3D", paths.session(name))) == (2 if has_depth else 1)
        assert (("TimeSeries", paths.contact_plots(name)) in views) == has_depth


def test_blueprint_without_depth_is_unchanged_and_with_depth_adds_two_views():
    plain = _views(make_blueprint([SessionLayout("s")]).root_container)
    eye = ((30.0, -40.0, 10.0), (0.0, 0.0, 80.0))
    deep = _views(make_blueprint([SessionLayout("s", space_eye=eye)]).root_container)
    assert not SessionLayout("s").has_depth and SessionLayout("s", space_eye=eye).has_depth
    added = [v for v in deep if v not in plain]
    assert [v for v in deep if v in plain] == plain  # the same views in the same order
    assert added == [
        ("TimeSeries", paths.contact_plots("s"), ("$origin/**",)),
        ("3D", paths.session("s"), ("+ $origin/video", "+ $origin/camera_space/**")),
    ]


# --- values -------------------------------------------------------------------------------------


@pytest.mark.slow
def test_pinhole_is_the_scene_camera(recorded):
    for name, d in recorded.depth.items():
        cols = read_columns(recorded.path, paths.video(name), static=True)
        (k,) = [_arr(v).reshape(3, 3) for v in cols["Pinhole:image_from_camera"] if v]
        cam = d.camera
        # rerun stores the matrix column-major
        expected = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1]])
        np.testing.assert_allclose(k.T, expected, rtol=1e-6)
        (res,) = [_arr(v).ravel().tolist() for v in cols["Pinhole:resolution"] if v]
        assert res == [cam.width, cam.height]


@pytest.mark.slow
def test_surface_clouds_per_frame_lie_on_the_plane(recorded):
    for name, g in recorded.geometry.items():
        d = recorded.depth[name]
        frames, pos = _rows(
            recorded.path, paths.camera_space_part(name, "surface"), "Points3D:positions"
        )
        _, col = _rows(recorded.path, paths.camera_space_part(name, "surface"), "Points3D:colors")
        assert frames == list(range(0, N_FRAMES, 4))
        for k, p, c in zip(frames, pos, col, strict=True):
            rows = g.cloud(k)
            assert 0 < len(p) <= 500
            np.testing.assert_allclose(p.reshape(-1, 3), g.cloud_positions[rows], **F32)
            # each point is on frame k's plane (exact truth): n . X = offset
            np.testing.assert_allclose(p.reshape(-1, 3) @ d.normal[k], d.offset[k], atol=1e-3)
            rgba = c.astype(np.uint32).ravel()  # packed 0xRRGGBBAA
            rgb = np.stack([(rgba >> 24) & 255, (rgba >> 16) & 255, (rgba >> 8) & 255], -1)
            np.testing.assert_array_equal(rgb, g.cloud_colors[rows])


@pytest.mark.slow
def test_landmarks_in_3d_counts_positions_classes(recorded):
    for name in recorded.geometry:
        s, d = recorded.scenes[name], recorded.depth[name]
        entity = paths.camera_space_part(name, "landmarks")
        frames, pos = _rows(recorded.path, entity, "Points3D:positions")
        cls = read_columns(recorded.path, entity)["Points3D:class_ids"]
        assert frames == list(range(N_FRAMES))
        roles = s.annotation.roles
        tissue = roles == "tissue"
        truth = d.landmarks_3d()
        region = {lm.id: lm.cluster for lm in s.annotation.landmarks}
        names = sorted({c for c in region.values() if c})
        for k in frames:
            shown = tissue & s.tracks.visible[k] | ~tissue  # hidden tissue points left out
            assert len(pos[k]) == int(shown.sum())
            got = pos[k].reshape(-1, 3)
            ids = s.annotation.ids[shown]
            want_cls = [
                CLASS_TOOL_TIP
                if roles[i] == "tool_tip"
                else CLASS_TOOL_SHAFT
                if roles[i] == "tool_shaft"
                else CLASS_REGION + names.index(region[ids_i])
                for i, ids_i in zip(np.flatnonzero(shown), ids, strict=True)
            ]
            assert list(cls[k]) == want_cls
            t = tissue[shown]
            np.testing.assert_allclose(got[t], truth[k, shown & tissue], **F32)
            np.testing.assert_allclose(got[t] @ d.normal[k], d.offset[k], atol=1e-3)


@pytest.mark.slow
def test_region_ellipsoids_match_the_covariances(recorded):
    for name, g in recorded.geometry.items():
        entity = paths.camera_space_part(name, "regions")
        cols = read_columns(recorded.path, entity)
        R = g.region_means.shape[1]
        for k in range(N_FRAMES):
            centres = _arr(cols["Ellipsoids3D:centers"][k]).reshape(-1, 3)
            half = _arr(cols["Ellipsoids3D:half_sizes"][k]).reshape(-1, 3)
            quat = _arr(cols["Ellipsoids3D:quaternions"][k]).reshape(-1, 4)
            assert len(centres) == R  # every region has visible points in these scenes
            np.testing.assert_allclose(centres, g.region_means[k], **F32)
            for r in range(R):
                cov = g.region_covariances[k, r]
                np.testing.assert_allclose(
                    np.sort(half[r] ** 2), np.linalg.eigvalsh(cov), rtol=1e-4, atol=1e-6
                )
                rot = Rotation.from_quat(quat[r]).as_matrix()
                np.testing.assert_allclose(
                    rot @ np.diag(half[r] ** 2) @ rot.T, cov, rtol=1e-4, atol=1e-5
                )
            assert list(cols["Ellipsoids3D:class_ids"][k]) == [CLASS_REGION + r for r in range(R)]


@pytest.mark.slow
def test_tissue_frame_axes_and_the_true_normal(recorded):
    for name, g in recorded.geometry.items():
        d = recorded.depth[name]
        cols = read_columns(recorded.path, paths.camera_space_part(name, "tissue_frame"))
        length = frame_axis_length(g)
        for k in range(N_FRAMES):
            o = _arr(cols["Arrows3D:origins"][k]).reshape(3, 3)
            v = _arr(cols["Arrows3D:vectors"][k]).reshape(3, 3)
            np.testing.assert_allclose(o, np.repeat(g.frame.origin[k][None], 3, 0), **F32)
            np.testing.assert_allclose(v / length, g.frame.axes[k].T, atol=1e-5)
            # the region means lie on the plane, so the drawn normal is the plane's
            n = v[2] / np.linalg.norm(v[2])
            assert np.degrees(np.arccos(min(1.0, n @ d.normal[k]))) < 0.5
            np.testing.assert_allclose(v @ v.T, length**2 * np.eye(3), rtol=1e-4, atol=1e-4)


@pytest.mark.slow
def test_tool_strip_ends_at_the_true_tip(recorded):
    for name in recorded.geometry:
        s, d = recorded.scenes[name], recorded.depth[name]
        cols = read_columns(recorded.path, paths.camera_space_part(name, "tool"))
        tip = d.tip_3d()
        tool = tool_points(s, d)
        for k in range(N_FRAMES):
            strip = _arr(cols["LineStrips3D:strips"][k][0]).reshape(-1, 3)
            np.testing.assert_allclose(strip[-1], tip[k], **F32)
            assert len(strip) == tool.shape[1]
            # the farthest shaft point first, every point on the tool
            dist = np.linalg.norm(strip - tip[k], axis=1)
            assert np.all(np.diff(dist) <= 1e-6)
            np.testing.assert_allclose(_arr(cols["Points3D:positions"][k]).ravel(), tip[k], **F32)


def test_tool_strips_skip_frames_without_a_tip():
    tool = np.zeros((3, 3, 3))
    tool[:, 1] = [1.0, 0.0, 0.0]
    tool[:, 2] = [3.0, 0.0, 0.0]
    tool[1, 0] = np.nan  # no tip
    tool[2, 1:] = np.nan  # no shaft
    strips, ok = tool_strips(tool)
    assert ok.tolist() == [True, False, False]
    np.testing.assert_array_equal(strips[0], [[3, 0, 0], [1, 0, 0], [0, 0, 0]])


@pytest.mark.slow
def test_predicted_contact_on_the_true_surface(recorded):
    for name, g in recorded.geometry.items():
        s, d = recorded.scenes[name], recorded.depth[name]
        frames, pos = _rows(
            recorded.path, paths.camera_space_part(name, "predicted_contact"), "Points3D:positions"
        )
        assert frames == list(range(N_FRAMES))
        p = np.concatenate(pos).reshape(-1, 3)
        np.testing.assert_allclose(p, g.predicted_tip, **F32)
        np.testing.assert_allclose(np.einsum("ti,ti->t", p, d.normal), d.offset, atol=1e-3)
        np.testing.assert_allclose(d.camera.project(p), s.tool_xy, atol=1e-3)


@pytest.mark.slow
def test_distance_series_threshold_and_contact_marks(recorded):
    for name in recorded.geometry:
        d = recorded.depth[name]
        dist = read_columns(recorded.path, paths.contact_plot(name, "distance"))
        assert dist["frame"] == list(range(N_FRAMES))
        np.testing.assert_allclose(_arr(dist["Scalars:scalars"]).ravel(), d.tip_height, atol=1e-9)
        thr = read_columns(recorded.path, paths.contact_plot(name, "threshold"))
        assert _arr(thr["Scalars:scalars"]).ravel().tolist() == [CONTACT_MM] * N_FRAMES
        touch = read_columns(recorded.path, paths.contact_plot(name, "contact"))
        expected = np.flatnonzero(d.tip_height < CONTACT_MM)
        assert 0 < len(expected) < N_FRAMES  # hovering at the ends, touching in the middle
        assert touch["frame"] == expected.tolist()
        np.testing.assert_allclose(_arr(touch["Scalars:scalars"]).ravel(), d.tip_height[expected])


def test_a_cloud_that_did_not_change_is_not_sent_again():
    from types import SimpleNamespace

    from tt_viz.viz.log_space3d import changed_clouds

    pos = np.arange(12, dtype=np.float32).reshape(4, 3)
    col = np.full((4, 3), 7, dtype=np.uint8)
    # Frames 0, 5, 10, 15: 5 repeats 0 (a still scene), 10 moves, 15 repeats 10.
    moved = pos + 1.0
    g = SimpleNamespace(
        cloud_frames=np.repeat(np.array([0, 5, 10, 15], dtype=np.int32), 4),
        cloud_positions=np.concatenate([pos, pos, moved, moved]),
        cloud_colors=np.concatenate([col, col, col, col]),
    )
    keep = changed_clouds(g)
    np.testing.assert_array_equal(np.unique(g.cloud_frames[keep]), [0, 10])
    g.cloud_colors = np.concatenate([col, col + 1, col, col])  # a colour change is a change
    np.testing.assert_array_equal(np.unique(g.cloud_frames[changed_clouds(g)]), [0, 5, 10])
