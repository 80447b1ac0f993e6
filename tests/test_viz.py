"""The rerun recording read back: per entity, the archetype, the row count and the values.

One small run (3 synthetic sessions x 24 frames of 640x512, the last held out) is recorded once
per module; every test reads the ``.rrd`` back with ``rerun.chunk.RrdReader`` and compares what
it holds with the stage results the pipeline returned.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import av
import numpy as np
import pytest
from av.video.frame import PictureType
from blueprint_views import views as _views
from scipy.spatial.transform import Rotation

from tt_viz.learn.estimator import ToolTissueModel
from tt_viz.model import gmr
from tt_viz.pipeline import run_pipeline
from tt_viz.records import NullObserver, RunResult, SessionInput
from tt_viz.synthetic import make_demonstrations, session_input
from tt_viz.viz import (
    RecordingError,
    RecordingObserver,
    documents,
    format_summary,
    inspect_recording,
    make_blueprint,
    open_recording,
    paths,
    read_metrics,
    shapes,
    style,
    verify_recording,
)
from tt_viz.viz.blueprint import SessionLayout, opening_order, time_panel
from tt_viz.viz.columns import t_permille
from tt_viz.viz.inspect import read_columns
from tt_viz.viz.log_model import model_space, model_space_covariance
from tt_viz.viz.style import (
    CLASS_REGION,
    CLASS_TOOL_SHAFT,
    CLASS_TOOL_TIP,
    E1_COLOR,
    E2_COLOR,
    HIDDEN,
    LANDMARK_RADIUS,
    OBSERVED_COLOR,
    PREDICTED_COLOR,
    TIME_SCALE_PX,
    TOOL_ARROW_PX,
    TOOL_SHAFT_COLOR,
)

N_SESSIONS, N_FRAMES = 3, 24
F32 = {"rtol": 0.0, "atol": 2e-3}  # positions are stored as float32: ~6e-5 px at 640 px


TASK_FRAMES = ("tissue", "image")  # both task frames, so both model views are checked


# The tests that write a recording or read the module's back are marked slow one by one, so
# that the pure ones (blueprint, legend, drawing helpers) run in `make test-fast`.


def _model() -> ToolTissueModel:
    return ToolTissueModel(n_components=5, task_frames=TASK_FRAMES)


def _inputs(scenes) -> list[SessionInput]:
    last = len(scenes) - 1
    return [session_input(s, held_out=i == last) for i, s in enumerate(scenes)]


@dataclass(frozen=True)
class Recorded:
    path: Path
    result: RunResult
    sessions: list[SessionInput]
    recording_id: str


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Recorded:
    scenes = make_demonstrations(N_SESSIONS, n_frames=N_FRAMES, seed=0)
    sessions = _inputs(scenes)
    path = tmp_path_factory.mktemp("rec") / "run.rrd"
    obs = open_recording(
        save=path,
        sessions=[s.name for s in sessions],
        task_frames=TASK_FRAMES,
        recording_id="test-run",
    )
    result = run_pipeline(sessions, _model(), observer=obs)
    obs.close()
    return Recorded(path, result, sessions, "test-run")


@pytest.fixture(scope="module")
def summary(recorded) -> dict:
    return inspect_recording(recorded.path)


def _arr(rows) -> np.ndarray:
    return np.asarray(rows, dtype=np.float64)


# --- the whole file ----------------------------------------------------------------------------


@pytest.mark.slow
def test_recording_ids_and_blueprint(recorded, summary):
    assert summary["application_id"] == "tt-viz"
    assert summary["recording_id"] == recorded.recording_id
    assert summary["blueprints"] == 1  # sent once, when the run finished (no live viewer)


@pytest.mark.slow
def test_blueprint_lays_out_every_view(recorded, summary):
    views = {(v["kind"], v["origin"]) for v in summary["views"]}
    expected = {(("TextDocument", p)) for p in (paths.SUMMARY, paths.README, paths.LEGEND)}
    for s in recorded.sessions:
        expected |= {("2D", paths.video(s.name)), ("3D", paths.session(s.name))}
        expected.add(("TextDocument", paths.session_note(s.name)))
        expected |= {("TimeSeries", f"{paths.plots(s.name)}/{q}") for q in paths.QUANTITIES}
        expected |= {
            ("TimeSeries", f"{paths.error_plots(s.name)}/{kind}")
            for kind in ("position_px", "angle_deg")
        }
        expected.add(("TimeSeries", paths.region_plots(s.name)))
    expected |= {("3D", paths.model(kind)) for kind in TASK_FRAMES}
    assert views == expected


@pytest.mark.slow
def test_rrd_verify_passes(recorded):
    report = verify_recording(recorded.path)
    assert "without error" in report


@pytest.mark.slow
def test_timelines(summary):
    assert summary["timelines"]["frame"]["min"] == 0
    assert summary["timelines"]["frame"]["max"] == N_FRAMES - 1
    assert summary["timelines"]["t"]["min"] == 0
    assert summary["timelines"]["t"]["max"] == 1000


@pytest.mark.slow
def test_metrics_embedded(recorded, summary):
    expected = json.loads(json.dumps(recorded.result.metrics))
    assert summary["metrics"] == expected
    assert read_metrics(recorded.path) == expected
    assert "sessions/synthetic_00/video" in format_summary(summary, entities=True)


@pytest.mark.slow
def test_inspect_leads_with_what_the_recording_is_and_its_metrics(recorded, summary, tmp_path):
    """What the recording is, its metrics per split and per session, its model, and the file in
    two lines: no entity table (it is behind --entities); a file that is not a recording is a
    user error (exit 2, one line), as for replay and compare."""
    from click.testing import CliRunner

    from tt_viz.cli import main

    text = format_summary(summary)
    lines = text.splitlines()
    names = [s.name for s in recorded.sessions]
    held = names[-1]
    assert lines[0] == f"{recorded.path}: a finished run of 3 sessions ({held} held out)"
    assert lines[1] == "  model     5 components; task frames tissue, image"
    assert lines[3] == "metrics" and lines[4].startswith("  train  frames")
    m = recorded.result.metrics
    assert f"  {held}  held out     {N_FRAMES} frames   test  " in text
    assert f"{m['sessions'][held]['test_position_px']:.2f} px" in text
    assert "/sessions/" not in text and len(lines) < 20, text
    assert lines[-1] == "           (--entities lists the entities: rows, archetypes, time ranges)"
    res = CliRunner().invoke(main, ["inspect", str(recorded.path)])
    assert res.exit_code == 0 and res.output.rstrip("\n") == text
    res = CliRunner().invoke(main, ["inspect", str(recorded.path), "--entities"])
    assert res.exit_code == 0 and f"/sessions/{names[0]}/video " in res.output
    assert len(res.output.splitlines()) > len(summary["entities"])
    foreign = tmp_path / "notes.txt"
    foreign.write_text("not a recording")
    for bad in (foreign, tmp_path / "missing.rrd"):
        res = CliRunner().invoke(main, ["inspect", str(bad)])
        assert res.exit_code == 2, res.output
        assert len(res.output.strip().splitlines()) == 1 and res.output.startswith("Error: ")


@pytest.mark.slow
def test_entities_archetypes_and_row_counts(recorded, summary):
    ents = summary["entities"]
    T = N_FRAMES
    for r in recorded.result.sessions:
        n = r.name
        expect = {
            paths.video(n): ({"VideoStream"}, T),
            paths.landmarks(n): ({"Points2D"}, T),
            paths.trails(n): ({"LineStrips2D"}, T),
            paths.lost(n): ({"Ellipses2D"}, T),
            paths.reference_frame(n): ({"Arrows2D"}, T),
            paths.tool(n, "observed"): ({"Arrows2D", "Points2D"}, T),
            paths.tool(n, "predicted"): ({"Arrows2D", "Points2D"}, T),
            f"{paths.tool(n, 'predicted')}/covariance": ({"Ellipses2D", "Transform3D"}, T),
            f"{paths.tool(n, 'predicted')}/frames": ({"Points2D"}, T),
            f"{paths.tool(n, 'observed')}/path": ({"LineStrips2D"}, 0),
            paths.tissue_frame(n): ({"Transform3D", "TransformAxes3D"}, T),
            paths.tool_3d(n, "observed"): ({"Transform3D", "Arrows3D"}, T),
            paths.tool_3d(n, "predicted"): ({"Transform3D", "Arrows3D"}, T),
            paths.region_means_3d(n): ({"Points3D"}, T),
            paths.session(n): ({"ViewCoordinates"}, 0),
        }
        for region in r.regions.names:
            # The ellipses and the mean: one entity, under a per-frame transform.
            expect[paths.region(n, region)] = ({"Ellipses2D", "Points2D", "Transform3D"}, T)
            assert f"/{paths.region(n, region)}/mean" not in ents
        for series in paths.REGION_SERIES:  # one series per region
            expect[paths.region_plot(n, series)] = ({"Scalars", "SeriesLines"}, T)
        expect[paths.frame_plots(n)] = ({"Scalars", "SeriesLines"}, T)
        for q in paths.QUANTITIES:
            expect[paths.plot(n, q, "observed")] = ({"Scalars", "SeriesLines"}, T)
            expect[paths.gmr_plot(n, q)] = ({"Scalars", "SeriesLines"}, T)
        for kind in ("position_px", "angle_deg"):
            for split, mask in (("train", ~r.test), ("test", r.test)):
                if mask.any():
                    expect[paths.error_plot(n, kind, split)] = (
                        {"Scalars", "SeriesLines"},
                        int(mask.sum()),
                    )
                else:
                    assert "/" + paths.error_plot(n, kind, split) not in ents
        for ep, (archetypes, rows) in expect.items():
            e = ents["/" + ep]
            assert archetypes <= set(e["archetypes"]), ep
            assert e["rows"] == rows, ep
            if rows:
                assert e["timelines"]["frame"][1] <= T - 1, ep
    # One annotation context for the sessions, whose regions are the same: at their parent.
    assert ents["/" + paths.SESSIONS]["archetypes"] == ["AnnotationContext"]
    assert tuple(recorded.result.model.task_frames_) == TASK_FRAMES
    for kind in TASK_FRAMES:
        for child in ("components", "orientation", "data", "gmr"):
            assert ents[f"/{paths.model(kind)}/{child}"]["static_rows"] >= 1
    for doc in (paths.README, paths.SUMMARY, paths.METRICS):
        assert "TextDocument" in ents["/" + doc]["archetypes"]


# --- values per entity -------------------------------------------------------------------------


PSNR_DB = 27.0
"""Decoded H.264 frames (crf 32, keyframes 10 frames apart, yuv420p) against their own frame:
about 31 dB on the demo scenes (29.9 dB the lowest); against any other frame of the session at
most 22.6 dB."""


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float(10 * np.log10(255.0**2 / mse))


@pytest.mark.slow
def test_video_is_an_h264_stream_one_sample_per_frame_keyframes_apart(recorded):
    import rerun as rr

    from tt_viz.viz.video import KEYFRAME_INTERVAL

    assert KEYFRAME_INTERVAL > 1
    for s in recorded.sessions:
        static = read_columns(recorded.path, paths.video(s.name), static=True)
        assert static["VideoStream:codec"] == [[int(rr.VideoCodec.H264.value)]]
        rows = read_columns(recorded.path, paths.video(s.name))
        assert rows["frame"] == list(range(N_FRAMES))
        assert rows["t"] == t_permille(np.arange(N_FRAMES), N_FRAMES).tolist()
        keys = [k % KEYFRAME_INTERVAL == 0 for k in range(N_FRAMES)]
        assert rows["VideoStream:is_keyframe"] == [[key] for key in keys]
        originals = list(s.iter_frames())
        decoder = av.CodecContext.create("h264", "r")
        decoder.thread_count = 1  # no frame threads: each sample decodes to its frame at once
        for k, sample in enumerate(rows["VideoStream:sample"]):
            if keys[k]:  # a keyframe decodes alone, to exactly one frame: frame k
                alone = av.CodecContext.create("h264", "r")
                (frame,) = alone.decode(av.Packet(bytes(sample[0]))) + alone.decode(None)
                assert frame.key_frame and PictureType(frame.pict_type) == PictureType.I
            # in order from the keyframe before it, each sample gives frame k (no B-frames)
            (frame,) = decoder.decode(av.Packet(bytes(sample[0])))
            assert frame.format.name == "yuv420p"
            rgb = frame.to_ndarray(format="rgb24")
            assert rgb.shape == (512, 640, 3)
            psnr = [_psnr(rgb, o) for o in originals]
            assert psnr[k] > PSNR_DB, (s.name, k, psnr[k])
            assert max(psnr[:k] + psnr[k + 1 :]) < PSNR_DB, (s.name, k)


@pytest.mark.slow
def test_landmarks_positions_classes_visibility(recorded):
    for r in recorded.result.sessions:
        rows = read_columns(recorded.path, paths.landmarks(r.name))
        np.testing.assert_allclose(_arr(rows["Points2D:positions"]), r.tracks.xy, **F32)
        cls = np.asarray(rows["Points2D:class_ids"])
        roles = next(s for s in recorded.sessions if s.name == r.name).annotation.roles
        base = np.zeros(len(roles), dtype=int)
        base[roles == "tool_tip"] = CLASS_TOOL_TIP
        base[roles == "tool_shaft"] = CLASS_TOOL_SHAFT
        base[r.regions.landmark_index] = CLASS_REGION + r.regions.labels
        np.testing.assert_array_equal(cls, np.where(r.tracks.visible, base, base + HIDDEN))
        # Coloured by confidence (here the exact tracks: 1 where visible); a hidden one's dot
        # has radius 0 (a transparent dot is drawn black), its ring is drawn instead.
        colors = np.asarray(rows["Points2D:colors"], dtype=np.int64)  # packed RGBA
        conf = r.tracks.effective_confidence
        rgba = shapes.confidence_colors(conf).astype(np.int64)
        packed = (rgba[..., 0] << 24) | (rgba[..., 1] << 16) | (rgba[..., 2] << 8) | rgba[..., 3]
        np.testing.assert_array_equal(colors, packed)
        radii = _arr(rows["Points2D:radii"])
        np.testing.assert_array_equal(radii, np.where(r.tracks.visible, LANDMARK_RADIUS, 0.0))
        # Hidden points as hollow circles at their estimates, frame by frame.
        lost = read_columns(recorded.path, paths.lost(r.name))
        assert len(lost["Ellipses2D:centers"]) == N_FRAMES
        for k in range(N_FRAMES):
            centers = _arr(lost["Ellipses2D:centers"][k]).reshape(-1, 2)
            np.testing.assert_allclose(centers, r.tracks.xy[k][~r.tracks.visible[k]], **F32)
        assert (~r.tracks.visible).any()  # the check above saw some
        static = read_columns(recorded.path, paths.landmarks(r.name), static=True)
        assert static["Points2D:labels"][0] == r.tracks.ids.tolist()
        trails = read_columns(recorded.path, paths.trails(r.name))
        strips = _arr(trails["LineStrips2D:strips"])  # (T, N, L + 1, 2)
        np.testing.assert_allclose(strips[:, :, -1], r.tracks.xy, **F32)
        np.testing.assert_allclose(strips[5, :, -2], r.tracks.xy[4], **F32)


def _ellipse_covariances(rows, n_sigma: int, n_levels: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """The centres (T, 2) and the covariances (T, 2, 2) that rows of an ``Ellipses2D`` at the
    origin under a per-frame ``Transform3D`` draw as level ``n_sigma`` (1σ is level 1):
    ``R diag(h / n)² Rᵀ`` with R the transform's rotation, h that level's half sizes."""
    centres = _arr(rows["Transform3D:translation"])[:, 0]
    R = _rotation_rows(rows)[:, :2, :2]
    half = _arr(rows["Ellipses2D:half_sizes"]).reshape(len(centres), n_levels, 2)[:, n_sigma - 1]
    d = (half / n_sigma) ** 2
    return centres, np.einsum("tij,tj,tkj->tik", R, d, R)


@pytest.mark.slow
def test_region_ellipses_are_the_gaussians_contours(recorded):
    """Each region's ellipses (1σ and 2σ) and its mean: an Ellipses2D and a point at the
    origin of a per-frame transform whose translation is the mean and whose rotation and half
    sizes give back the covariance; the same curves as mean + nσ L circle."""
    for r in recorded.result.sessions:
        for j, region in enumerate(r.regions.names):
            rows = read_columns(recorded.path, paths.region(r.name, region))
            assert rows["frame"] == list(range(N_FRAMES))
            assert np.asarray(rows["Transform3D:translation"]).shape == (N_FRAMES, 1, 3)
            mean, cov = r.gaussians.means[:, j], r.gaussians.covariances[:, j]
            for n_sigma in (1, 2):
                centres, rebuilt = _ellipse_covariances(rows, n_sigma)
                np.testing.assert_allclose(centres[:, :2], mean, **F32)
                np.testing.assert_allclose(rebuilt, cov, rtol=1e-5, atol=1e-3)
            # The 2σ contour it draws is the polyline mean + 2 L circle of earlier recordings.
            R = _rotation_rows(rows)[:, :2, :2]
            half = _arr(rows["Ellipses2D:half_sizes"]).reshape(N_FRAMES, 2, 2)[:, 1]
            contour = shapes.ellipse_polylines(mean, cov, 2.0)  # (T, P, 2)
            local = np.einsum("tji,tpj->tpi", R, contour - mean[:, None, :]) / half[:, None, :]
            np.testing.assert_allclose(np.linalg.norm(local, axis=-1), 1.0, atol=1e-4)
            static = read_columns(recorded.path, paths.region(r.name, region), static=True)
            np.testing.assert_array_equal(_arr(static["Points2D:positions"][0]), [[0.0, 0.0]])
            assert static["Ellipses2D:labels"][0] == [f"{region} 1σ", f"{region} 2σ"]
            # The colour per frame: the region's where valid, grey where carried.
            want = np.where(
                r.gaussians.valid[:, j, None], style.region_color(j), style.CARRIED_COLOR
            )
            got = np.array([_rgb(c[0]) for c in rows["Points2D:colors"]])
            np.testing.assert_array_equal(got, want)
            assert [len(c) for c in rows["Ellipses2D:colors"]] == [2] * N_FRAMES


@pytest.mark.slow
def test_reference_frame_arrows_equal_axes_times_spread(recorded):
    for r in recorded.result.sessions:
        rows = read_columns(recorded.path, paths.reference_frame(r.name))
        vectors = _arr(rows["Arrows2D:vectors"])  # (T, 2, 2): e1 * s1, e2 * s2
        origins = _arr(rows["Arrows2D:origins"])
        f = r.tissue_frames
        np.testing.assert_allclose(vectors[:, 0], f.axes[:, :, 0] * f.spread[:, :1], **F32)
        np.testing.assert_allclose(vectors[:, 1], f.axes[:, :, 1] * f.spread[:, 1:], **F32)
        np.testing.assert_allclose(origins[:, 0], f.origin, **F32)
        np.testing.assert_allclose(origins[:, 1], f.origin, **F32)


@pytest.mark.slow
def test_tool_poses_observed_and_predicted(recorded):
    for r in recorded.result.sessions:
        d, p = r.demonstration, r.prediction
        for which, xy, angle in (
            ("observed", d.tool_xy, d.tool_angle),
            ("predicted", p.xy, p.angle),
        ):
            rows = read_columns(recorded.path, paths.tool(r.name, which))
            np.testing.assert_allclose(_arr(rows["Points2D:positions"])[:, 0], xy, **F32)
            direction = np.column_stack([np.cos(angle), np.sin(angle)])
            vectors = _arr(rows["Arrows2D:vectors"])[:, 0]
            np.testing.assert_allclose(vectors, TOOL_ARROW_PX * direction, **F32)
            # The arrow ends at the tip.
            ends = _arr(rows["Arrows2D:origins"])[:, 0] + vectors
            np.testing.assert_allclose(ends, xy, **F32)
            path = read_columns(recorded.path, f"{paths.tool(r.name, which)}/path", static=True)
            np.testing.assert_allclose(_arr(path["LineStrips2D:strips"][0][0]), xy, **F32)
        cov = read_columns(recorded.path, f"{paths.tool(r.name, 'predicted')}/covariance")
        for n_sigma in (1, 2):
            centres, rebuilt = _ellipse_covariances(cov, n_sigma)
            np.testing.assert_allclose(centres[:, :2], p.xy, **F32)
            np.testing.assert_allclose(rebuilt, p.xy_covariance, rtol=1e-5, atol=1e-3)
        frames = read_columns(recorded.path, f"{paths.tool(r.name, 'predicted')}/frames")
        got = _arr(frames["Points2D:positions"])  # (T, P, 2)
        np.testing.assert_allclose(got, np.swapaxes(p.frame_xy, 0, 1), **F32)


def _rotation_rows(rows) -> np.ndarray:
    """Transform3D:quaternion rows (x, y, z, w) as (T, 3, 3) matrices."""
    return Rotation.from_quat(_arr(rows["Transform3D:quaternion"])[:, 0]).as_matrix()


@pytest.mark.slow
def test_transform_hierarchy_image_tissue_tool(recorded):
    for r in recorded.result.sessions:
        f = r.tissue_frames
        rows = read_columns(recorded.path, paths.tissue_frame(r.name))
        t = _arr(rows["Transform3D:translation"])[:, 0]
        np.testing.assert_allclose(t[:, :2], f.origin, **F32)
        np.testing.assert_array_equal(t[:, 2], 0.0)
        R = _rotation_rows(rows)
        np.testing.assert_allclose(R[:, :2, :2], f.axes, rtol=0, atol=1e-6)
        np.testing.assert_allclose(R[:, 2], np.tile([0.0, 0.0, 1.0], (N_FRAMES, 1)), atol=1e-6)
        tool = read_columns(recorded.path, paths.tool_3d(r.name, "observed"))
        np.testing.assert_allclose(
            _arr(tool["Transform3D:translation"])[:, 0, :2], r.relative_xy, **F32
        )
        Rt = _rotation_rows(tool)
        np.testing.assert_allclose(
            np.arctan2(Rt[:, 1, 0], Rt[:, 0, 0]), r.relative_angle, rtol=0, atol=1e-6
        )
        # Composing the hierarchy gives the observed tool pose in the image back.
        tip = np.einsum("tij,tj->ti", R[:, :2, :2], _arr(tool["Transform3D:translation"])[:, 0, :2])
        np.testing.assert_allclose(tip + t[:, :2], r.demonstration.tool_xy, **F32)


@pytest.mark.slow
def test_model_components_and_training_data(recorded):
    model = recorded.result.model
    tp = model.tpgmm_
    train = [r for r in recorded.result.sessions if (~r.test).any()]
    for m, kind in enumerate(model.task_frames_):
        comp = read_columns(recorded.path, f"{paths.model(kind)}/components", static=True)
        centers = _arr(comp["Ellipsoids3D:centers"][0])
        mu = tp.means_[:, m]
        expected_centers = np.column_stack([mu[:, 1], mu[:, 2], TIME_SCALE_PX * mu[:, 0]])
        np.testing.assert_allclose(centers, expected_centers, **F32)
        half = _arr(comp["Ellipsoids3D:half_sizes"][0])
        quat = _arr(comp["Ellipsoids3D:quaternions"][0])
        R = Rotation.from_quat(quat).as_matrix()
        rebuilt = R @ (half[:, :, None] ** 2 * np.swapaxes(R, 1, 2))
        target = model_space_covariance(tp.covariances_[:, m, :3, :3])
        np.testing.assert_allclose(rebuilt, target, rtol=1e-4, atol=1e-3)
        data = _arr(
            read_columns(recorded.path, f"{paths.model(kind)}/data", static=True)[
                "Points3D:positions"
            ][0]
        )
        expected = []
        for r in train:
            d = r.demonstration.subset(~r.test)
            if kind == "image":
                local = d.tool_xy
            else:
                local = np.einsum(
                    "tji,tj->ti", d.tissue_frames.axes, d.tool_xy - d.tissue_frames.origin
                )
            expected.append(np.column_stack([local, TIME_SCALE_PX * d.t]))
        np.testing.assert_allclose(data, np.concatenate(expected), rtol=0, atol=5e-3)
        assert data.shape[0] == model.n_training_frames_
        curve = _arr(
            read_columns(recorded.path, f"{paths.model(kind)}/gmr", static=True)[
                "LineStrips3D:strips"
            ][0][0]
        )
        t = np.linspace(0.0, 1.0, 101)
        mean, _, _ = gmr(tp.weights_, mu, tp.covariances_[:, m], t, in_idx=(0,), out_idx=(1, 2))
        np.testing.assert_allclose(curve, np.column_stack([mean, TIME_SCALE_PX * t]), **F32)


@pytest.mark.slow
def test_series_equal_gmr_and_observations(recorded):
    for r in recorded.result.sessions:
        d, p = r.demonstration, r.prediction
        std = p.xy_std
        expected = {
            "x": (d.tool_xy[:, 0], p.xy[:, 0], std[:, 0]),
            "y": (d.tool_xy[:, 1], p.xy[:, 1], std[:, 1]),
            "angle": (np.degrees(d.tool_angle), np.degrees(p.angle), np.degrees(p.angle_std)),
        }
        for q, (obs, mean, sd) in expected.items():

            def series(name, q=q, r=r):
                rows = read_columns(recorded.path, paths.plot(r.name, q, name))
                assert rows["frame"] == list(range(N_FRAMES))
                return _arr(rows["Scalars:scalars"])[:, 0]

            np.testing.assert_array_equal(series("observed"), obs)
            rows = read_columns(recorded.path, paths.gmr_plot(r.name, q))
            assert rows["frame"] == list(range(N_FRAMES))
            bands = _arr(rows["Scalars:scalars"])  # (T, 3): mean, +2σ, −2σ
            assert paths.GMR_SERIES == ("gmr_mean", "gmr_upper", "gmr_lower")
            np.testing.assert_array_equal(bands[:, 0], mean)
            np.testing.assert_allclose(bands[:, 1], mean + 2 * sd, rtol=1e-12)
            np.testing.assert_allclose(bands[:, 2], mean - 2 * sd, rtol=1e-12)
            line = read_columns(recorded.path, paths.gmr_plot(r.name, q), static=True)
            assert line["SeriesLines:names"][0] == [
                f"{q} GMR mean",
                f"{q} GMR +2σ",
                f"{q} GMR −2σ",
            ]


@pytest.mark.slow
def test_frame_conditioning_series_and_metrics(recorded):
    for r in recorded.result.sessions:
        f = r.tissue_frames
        rows = read_columns(recorded.path, paths.frame_plots(r.name))
        assert rows["frame"] == list(range(N_FRAMES))
        series = _arr(rows["Scalars:scalars"])  # (T, 3): conditioning, threshold, residual
        np.testing.assert_array_equal(series[:, 0], f.conditioning)
        np.testing.assert_array_equal(series[:, 1], f.min_conditioning)
        np.testing.assert_array_equal(series[:, 2], f.residual)
        line = read_columns(recorded.path, paths.frame_plots(r.name), static=True)
        assert line["SeriesLines:names"][0] == [
            "frame conditioning",
            "frame threshold",
            "layout residual (px)",
        ]
        # The regions' series: one entity per quantity, a series per region in their order.
        g = r.gaussians
        for series, values in (("visible_points", g.n_visible), ("reliable", g.valid)):
            rows = read_columns(recorded.path, paths.region_plot(r.name, series))
            assert rows["frame"] == list(range(N_FRAMES))
            np.testing.assert_array_equal(_arr(rows["Scalars:scalars"]), values.astype(float))
            line = read_columns(recorded.path, paths.region_plot(r.name, series), static=True)
            label = series.replace("_", " ")
            assert line["SeriesLines:names"][0] == [f"{n} {label}" for n in r.regions.names]
            assert [_rgb(c) for c in line["SeriesLines:colors"][0]] == [
                style.region_color(j) for j in range(r.regions.n_regions)
            ]
        fc = recorded.result.metrics["sessions"][r.name]["frame_conditioning"]
        assert fc["threshold"] == f.min_conditioning and fc["reference_frame"] == f.reference
        assert fc["min"] == f.conditioning.min() and not fc["too_isotropic"]


def _rgb(packed: int) -> tuple[int, int, int]:
    """rerun's packed 0xRRGGBBAA colour as (r, g, b)."""
    return ((packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255)


@pytest.mark.slow
def test_errors_train_and_test_marked(recorded):
    colours: dict[str, set] = {"train": set(), "test": set()}
    for r in recorded.result.sessions:
        for kind, values in (
            ("position_px", r.errors.position_px),
            ("angle_deg", r.errors.angle_deg),
        ):
            for split, mask in (("train", ~r.test), ("test", r.test)):
                if not mask.any():
                    continue
                entity = paths.error_plot(r.name, kind, split)
                rows = read_columns(recorded.path, entity)
                assert rows["frame"] == np.flatnonzero(mask).tolist()
                np.testing.assert_array_equal(_arr(rows["Scalars:scalars"])[:, 0], values[mask])
                line = read_columns(recorded.path, entity, static=True)
                assert line["SeriesLines:names"][-1] == [f"{kind} {split}"]
                colours[split] |= {_rgb(c) for c in line["SeriesLines:colors"][-1]}
    # One colour per split, px and degrees alike, the two apart, named so in the legend.
    assert colours == {"train": {style.TRAIN_COLOR}, "test": {style.TEST_COLOR}}
    assert style.TRAIN_COLOR != style.TEST_COLOR
    legend = read_columns(recorded.path, paths.LEGEND, static=True)["TextDocument:text"][-1][0]
    assert "errors green train, orange-red test frames" in legend


@pytest.mark.slow
def test_logging_changes_no_numbers(recorded):
    scenes = make_demonstrations(N_SESSIONS, n_frames=N_FRAMES, seed=0)
    plain = run_pipeline(_inputs(scenes), _model(), observer=NullObserver())
    assert plain.metrics == recorded.result.metrics
    for a, b in zip(plain.sessions, recorded.result.sessions, strict=True):
        np.testing.assert_array_equal(a.prediction.xy, b.prediction.xy)
        np.testing.assert_array_equal(a.prediction.xy_covariance, b.prediction.xy_covariance)
        np.testing.assert_array_equal(a.prediction.angle, b.prediction.angle)
        np.testing.assert_array_equal(a.tissue_frames.axes, b.tissue_frames.axes)
    np.testing.assert_array_equal(plain.model.tpgmm_.means_, recorded.result.model.tpgmm_.means_)


# --- broken files ------------------------------------------------------------------------------


@pytest.mark.slow
def test_inspect_rejects_missing_truncated_and_foreign_files(recorded, tmp_path):
    with pytest.raises(RecordingError, match="not found"):
        inspect_recording(tmp_path / "missing.rrd")
    truncated = tmp_path / "truncated.rrd"
    data = recorded.path.read_bytes()
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(RecordingError, match="truncated"):
        inspect_recording(truncated)
    with pytest.raises(RecordingError):
        verify_recording(truncated)
    foreign = tmp_path / "notes.rrd"
    foreign.write_text("hello, not a recording\n")
    with pytest.raises(RecordingError, match="not a rerun"):
        inspect_recording(foreign)
    empty = tmp_path / "empty.rrd"
    empty.write_bytes(b"")
    with pytest.raises(RecordingError):
        inspect_recording(empty)
    assert issubclass(RecordingError, ValueError)


# --- sinks, several recordings, fallbacks ------------------------------------------------------


def _tiny_session(
    name: str, annotation, n: int = 5, size: tuple[int, int] = (64, 48)
) -> SessionInput:
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8) for _ in range(n)]
    return SessionInput(
        name=name,
        annotation=annotation,
        tracks=None,
        image_size=size,
        iter_frames=lambda: iter(frames),
    )


@pytest.mark.slow
def test_jpeg_fallback_when_h264_fails(recorded, tmp_path, monkeypatch):
    from tt_viz.viz import log_video, video

    def broken(*args, **kwargs):
        raise video.EncodingError("no encoder here")
        yield  # a generator, as h264_samples is: it fails on the first sample

    monkeypatch.setattr(log_video, "h264_samples", broken)
    path = tmp_path / "jpeg.rrd"
    obs = open_recording(save=path)
    obs.session_started(_tiny_session("tiny one", recorded.sessions[0].annotation))
    obs.close()
    rows = read_columns(path, paths.video("tiny one"))
    assert rows["frame"] == list(range(5))
    assert all(m == ["image/jpeg"] for m in rows["EncodedImage:media_type"])
    assert bytes(rows["EncodedImage:blob"][0][0])[:2] == b"\xff\xd8"  # JPEG start marker
    video_entity = inspect_recording(path)["entities"]["/sessions/tiny\\ one/video"]
    assert video_entity["archetypes"] == ["EncodedImage"]  # no VideoStream codec either


@pytest.mark.slow
def test_several_recordings_and_files_at_once(recorded, tmp_path):
    a, b, c = tmp_path / "a.rrd", tmp_path / "sub" / "b.rrd", tmp_path / "c.rrd"
    first = open_recording(save=a, also_save=b, recording_id="first")
    second = open_recording(save=c, recording_id="second")
    first.session_started(_tiny_session("one", recorded.sessions[0].annotation))
    second.session_started(_tiny_session("two", recorded.sessions[0].annotation))
    first.close()
    first.close()  # idempotent
    second.close()
    for path, rid, name in ((a, "first", "one"), (b, "first", "one"), (c, "second", "two")):
        s = inspect_recording(path)
        assert s["recording_id"] == rid
        assert s["entities"][f"/{paths.video(name)}"]["rows"] == 5
        assert not any(
            ep.startswith("/sessions/two" if rid == "first" else "/sessions/one")
            for ep in s["entities"]
        )
        assert s["metrics"] is None  # the run did not finish
        # The blueprint for what was logged, sent at close: no model, no prediction, no tool.
        assert s["blueprints"] == 1
        views = {(v["kind"], v["origin"]) for v in s["views"]}
        assert ("2D", paths.video(name)) in views
        assert not any(kind == "3D" for kind, _ in views)
        assert ("TextDocument", paths.SUMMARY) not in views


def test_odd_frame_sizes_are_cropped_to_even(tmp_path):
    from tt_viz.viz.video import encode_h264, h264_samples

    frames = [np.full((47, 63, 3), 100 + k, dtype=np.uint8) for k in range(4)]
    enc = encode_h264(iter(frames), fps=10.0)
    assert (enc.width, enc.height, enc.n_frames) == (62, 46, 4)
    samples = list(h264_samples(iter(frames), fps=10.0))
    assert [s.frame for s in samples] == [0, 1, 2, 3]
    decoder = av.CodecContext.create("h264", "r")
    (frame,) = decoder.decode(av.Packet(samples[0].data)) + decoder.decode(None)
    assert (frame.width, frame.height) == (62, 46)


@pytest.mark.slow
def test_observer_without_sinks_sends_blueprint_at_the_end(recorded, tmp_path):
    import rerun as rr

    rec = rr.RecordingStream(application_id="tt-viz", recording_id="late-blueprint")
    path = tmp_path / "late.rrd"
    rec.save(path)
    obs = RecordingObserver(rec)
    obs.run_finished(recorded.result)
    obs.close()
    s = inspect_recording(path)
    assert s["blueprints"] == 1
    assert s["metrics"] == json.loads(json.dumps(recorded.result.metrics))


def test_blueprint_for_one_and_several_sessions():
    # Session names alone: one tab each, in the order given, the first active; the model views
    # are the task frames asked for (both by default), in every tab.
    one = make_blueprint(["a"])
    assert [t.name for t in one.root_container.contents] == ["a"]
    assert one.root_container.active_tab == 0
    views = [(k, o) for k, o, _ in _views(one.root_container)]
    assert ("2D", paths.video("a")) in views and ("3D", paths.session("a")) in views
    assert [o for k, o in views if o.startswith(paths.MODEL + "/")] == [
        paths.model("tissue"),
        paths.model("image"),
    ]
    two = make_blueprint(["a", "b c"], task_frames=("tissue",))
    tabs = two.root_container.contents
    assert [t.name for t in tabs] == ["a", "b c"]
    for tab, name in zip(tabs, ["a", "b c"], strict=True):
        views = [(k, o) for k, o, _ in _views(tab)]
        assert ("2D", paths.video(name)) in views
        assert [o for k, o in views if k == "2D"] == [paths.video(name)]  # its own frames only
        assert [o for k, o in views if o.startswith(paths.MODEL + "/")] == [paths.model("tissue")]
    with pytest.raises(ValueError, match="at least one"):
        make_blueprint([])


@pytest.mark.slow
def test_blueprint_one_tab_per_session_the_held_out_first_and_active(recorded):
    names = [s.name for s in recorded.sessions]
    held = recorded.sessions[-1].name
    assert recorded.sessions[-1].held_out and not any(s.held_out for s in recorded.sessions[:-1])
    layouts = [
        SessionLayout(n, held_out=n == held, test_range=(0, N_FRAMES - 1) if n == held else None)
        for n in names
    ]
    bp = make_blueprint(layouts, task_frames=TASK_FRAMES)
    tabs = bp.root_container
    assert tabs.name == "sessions" and tabs.active_tab == 0
    assert [t.name for t in tabs.contents] == [f"{held} (held out)", *names[:-1]]
    for tab, n in zip(tabs.contents, [held, *names[:-1]], strict=True):
        views = _views(tab)  # every view of the tab shows this session (or the whole run)
        assert [(k, o) for k, o, _ in views] == [
            ("2D", paths.video(n)),
            ("TextDocument", paths.session_note(n)),
            ("TextDocument", paths.LEGEND),
            *[("TimeSeries", paths.quantity_plots(n, q)) for q in paths.QUANTITIES],
            ("TimeSeries", f"{paths.error_plots(n)}/position_px"),
            ("TimeSeries", f"{paths.error_plots(n)}/angle_deg"),
            ("TimeSeries", paths.region_plots(n)),
            ("3D", paths.session(n)),
            *[("3D", paths.model(k)) for k in TASK_FRAMES],
            ("TextDocument", paths.SUMMARY),
            ("TextDocument", paths.README),
        ]
        assert f"+ /{paths.frame_plots(n)}/**" in views[8][2]  # conditioning with the regions
        assert views[9][2] == ("+ $origin/tissue_frame/**", "+ $origin/region_means/**")
    assert bp.auto_views is False


def test_blueprint_opens_paused_on_the_first_test_frame():
    # A single-session split: the test frames are selected and looped over; the viewer opens
    # paused at the timeline's start (rerun 0.41's blueprint has no time cursor).
    split = SessionLayout("one", test_range=(20, 29))
    assert opening_order([SessionLayout("a"), split]) == [split, SessionLayout("a")]
    panel = time_panel(split)
    assert (panel.timeline, panel.play_state, panel.loop_mode) == ("frame", "paused", "selection")
    sel = panel.time_selection
    assert (sel.min.value, sel.max.value) == (20, 29)
    # Without test frames: every frame looped, so the viewer still starts at frame 0 paused.
    whole = time_panel(SessionLayout("a"))
    assert (whole.play_state, whole.loop_mode, whole.time_selection) == ("paused", "all", None)
    assert split.title == "one (test from frame 20)"
    assert SessionLayout("a").title == "a"


def test_blueprint_shows_only_what_a_session_has():
    no_tool = SessionLayout("clip", has_tool=False, has_prediction=False)
    bp = make_blueprint([no_tool], task_frames=(), summary=False)
    views = [(k, o) for k, o, _ in _views(bp.root_container)]
    assert views == [
        ("2D", paths.video("clip")),
        ("TextDocument", paths.session_note("clip")),
        ("TextDocument", paths.LEGEND),
        ("TimeSeries", paths.region_plots("clip")),
        ("TextDocument", paths.README),
    ]
    # A tool-less session of a run with a model: GMR bands, 3D frame and model, no errors.
    predicted = SessionLayout("b", has_tool=False)
    bp = make_blueprint([predicted], task_frames=("tissue",))
    views = [(k, o) for k, o, _ in _views(bp.root_container)]
    assert ("TimeSeries", paths.quantity_plots("b", "x")) in views
    assert not any(o.startswith(paths.error_plots("b")) for _, o in views)
    assert ("3D", paths.session("b")) in views and ("3D", paths.model("tissue")) in views


@pytest.mark.slow
def test_session_notes_and_legend_say_what_is_there(recorded):
    note = documents.session_markdown(
        SessionLayout("clip", has_tool=False, has_prediction=False, regions=("r0", "r1")), 10
    )
    assert "no tool seen" in note and "no model applied" in note
    assert "r0 green, r1 violet" in note
    held = documents.session_markdown(SessionLayout("s", held_out=True, test_range=(0, 9)), 10)
    assert held.startswith("**s**: held out, frames 0–9 all test frames")
    legend = documents.legend_markdown()
    for rgb in (OBSERVED_COLOR, PREDICTED_COLOR, TOOL_SHAFT_COLOR, E1_COLOR, E2_COLOR):
        assert style.color_name(rgb) in legend
    assert "red rings: hidden (occluded)" in legend
    for rgb in (style.NORMAL_COLOR, style.CONTACT_COLOR, style.CAMERA_COLOR):
        assert style.color_name(rgb) in legend.split("**Camera space**")[1]
    deep = SessionLayout("d", space_eye=((0.0, 0.0, 0.0), (0.0, 0.0, 50.0)))
    assert "depth: 3D camera space" in documents.session_markdown(deep, 10)
    assert "depth" not in note and "camera space" not in held
    # The recording holds the legend of what it has (no session with depth: no camera space)
    # and one note per session, read back.
    layouts = [
        SessionLayout(r.name, held_out=r.held_out, regions=tuple(r.regions.names))
        for r in recorded.result.sessions
    ]
    text = read_columns(recorded.path, paths.LEGEND, static=True)["TextDocument:text"][-1][0]
    assert text == documents.legend_markdown(layouts) and "**Camera space**" not in text
    assert text == legend.split("\n\n**Camera space**")[0] + "\n"
    for r in recorded.result.sessions:
        rows = read_columns(recorded.path, paths.session_note(r.name), static=True)
        expected = SessionLayout(
            r.name,
            held_out=r.held_out,
            test_range=(0, N_FRAMES - 1) if r.held_out else None,
            regions=tuple(r.regions.names),
        )
        assert rows["TextDocument:text"][0][0] == documents.session_markdown(expected, N_FRAMES)


def test_a_tissue_only_legend_lists_only_what_it_has():
    """No tool pose, no model, no depth: the legend has no tool, GMR, 3D or camera-space
    items (tool landmarks' trails only where there are tool landmarks)."""
    tissue = [SessionLayout("clip", has_tool=False, has_prediction=False)]
    legend = documents.legend_markdown(tissue, tool_landmarks=False)
    for absent in ("tool", "GMR", "predicted", "**Plots**", "**3D**", "**Camera space**"):
        assert absent not in legend, absent
    assert "thin lines: 8-frame trails, region colour" in legend and "PCA reference" in legend
    marked = documents.legend_markdown(tissue, tool_landmarks=True)
    assert "yellow tool tip, cyan shaft" in marked and "GMR" not in marked
    deep = [SessionLayout("d", has_tool=False, has_prediction=False, space_eye=((0.0,) * 3,) * 2)]
    camera = documents.legend_markdown(deep, tool_landmarks=False).split("**Camera space**")[1]
    assert "surface points" in camera and "tool" not in camera and "predicted" not in camera


@pytest.mark.slow
def test_the_session_note_fits_its_pane_at_the_reference_viewport(recorded):
    """At 1600 x 1000 (the browser tests' viewport) the note beside the frame view holds all
    its lines: the blueprint sizes its pane to the note, longer for a tissue-only session's."""
    from tt_viz.viz.blueprint import (
        COLUMN_PX,
        LEGEND_SHARE,
        NOTE_FRAME_PX,
        NOTE_ROW_PX,
        note_lines,
    )

    regions = tuple(f"region_{j}" for j in range(4))
    eye = ((0.0, 0.0, 0.0), (0.0, 0.0, 50.0))
    cases = [
        SessionLayout("synthetic_04", True, (0, 155), regions=regions, space_eye=eye),
        SessionLayout("synthetic_00", test_range=(128, 155), regions=regions),
        SessionLayout("surgt_in_vivo", has_tool=False, has_prediction=False, regions=regions[:3]),
    ]
    for layout in cases:
        n = layout.test_range[1] + 1 if layout.held_out else None
        note = documents.session_markdown(layout, n)
        bp = make_blueprint([layout], task_frames=(), notes={layout.name: note})
        tab = bp.root_container.contents[0]
        column = tab.contents[0].contents[0].contents[1]  # beside the frame view
        assert [v.origin for v in column.contents] == [
            paths.session_note(layout.name),
            paths.LEGEND,
        ]
        share, legend = column.row_shares
        assert legend == LEGEND_SHARE
        pane = COLUMN_PX * share / (share + legend)
        lines = note_lines(note)
        assert pane >= NOTE_FRAME_PX + NOTE_ROW_PX * lines, (layout.name, lines, pane)
        assert lines <= 9, note  # short phrases
    # the recording's own blueprint, read back: each tab's note pane sized to its note
    from rerun.chunk import RrdReader

    from tt_viz.viz.blueprint import note_share

    reader = RrdReader(recorded.path)
    stored = [
        row[0]
        for chunk in reader.stream(store=reader.blueprints()[-1])
        if "ContainerBlueprint:row_shares" in chunk.to_record_batch().schema.names
        for row in [chunk.to_record_batch().column("ContainerBlueprint:row_shares").to_pylist()]
        if row[0] and len(row[0]) == 2 and row[0][1] == pytest.approx(LEGEND_SHARE)
    ]
    notes = [
        read_columns(recorded.path, paths.session_note(r.name), static=True)["TextDocument:text"]
        for r in recorded.result.sessions
    ]
    assert sorted(round(x[0], 4) for x in stored) == sorted(
        round(note_share(n[-1][0]), 4) for n in notes
    )
    # 40 characters a line, a list item's bullet taken off; bold counted wider
    assert note_lines("**a**\n- " + "x" * 37 + "\n- " + "x" * 38) == 2 + 1 + 2


# --- drawing helpers ---------------------------------------------------------------------------


def test_cholesky_2x2_matches_numpy_and_handles_degenerate():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(50, 2, 2))
    cov = A @ np.swapaxes(A, 1, 2) + 1e-3 * np.eye(2)
    np.testing.assert_allclose(shapes.cholesky_2x2(cov), np.linalg.cholesky(cov), atol=1e-12)
    flat = np.array([[4.0, 2.0], [2.0, 1.0]])  # rank 1
    L = shapes.cholesky_2x2(flat)
    np.testing.assert_allclose(L @ L.T, flat, atol=1e-12)
    zero = shapes.cholesky_2x2(np.zeros((2, 2)))
    assert np.all(np.isfinite(zero))


def test_ellipse_points_lie_on_the_contour():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(10, 2, 2))
    cov = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(2)
    mean = rng.normal(size=(10, 2)) * 100
    pts = shapes.ellipse_polylines(mean, cov, 2.0)
    d = pts - mean[:, None]
    m2 = np.einsum("kpi,kij,kpj->kp", d, np.linalg.inv(cov), d)
    np.testing.assert_allclose(m2, 4.0, rtol=1e-10)
    np.testing.assert_array_equal(pts[:, 0], pts[:, -1])  # closed


def test_ellipsoids_rebuild_covariance():
    rng = np.random.default_rng(2)
    A = rng.normal(size=(6, 3, 3))
    cov = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(3)
    half, quat = shapes.ellipsoids(cov)
    R = Rotation.from_quat(quat).as_matrix()
    np.testing.assert_allclose(R @ (half[:, :, None] ** 2 * np.swapaxes(R, 1, 2)), cov, atol=1e-10)


def test_model_space_maps_t_x_y_to_x_y_scaled_t():
    tz = np.array([[0.5, 10.0, 20.0]])
    np.testing.assert_array_equal(model_space(tz), [[10.0, 20.0, 0.5 * TIME_SCALE_PX]])
    cov = np.diag([0.01, 4.0, 9.0])
    np.testing.assert_allclose(
        np.diag(model_space_covariance(cov)), [4.0, 9.0, 0.01 * TIME_SCALE_PX**2]
    )


def test_trails_and_normalised_time():
    xy = np.arange(5 * 2 * 2, dtype=float).reshape(5, 2, 2)
    tr = shapes.trails(xy, 3)
    assert tr.shape == (5, 2, 4, 2)
    np.testing.assert_array_equal(tr[4, 1], xy[1:5, 1])
    np.testing.assert_array_equal(tr[1, 0], xy[[0, 0, 0, 1], 0])
    np.testing.assert_array_equal(t_permille(np.arange(3), 3), [0, 500, 1000])
    np.testing.assert_array_equal(t_permille(np.array([0]), 1), [0])
