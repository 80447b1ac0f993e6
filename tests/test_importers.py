"""Converters and the file importer for LocoTrack / TAPIR / CoTracker output."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tt_viz.io.errors import InputError
from tt_viz.io.importers import (
    import_tracks,
    tracks_from_cotracker,
    tracks_from_locotrack,
    tracks_from_tapir,
)
from tt_viz.io.landmarks import Annotation, Landmark

T, N = 12, 5
FRAME = (640, 512)


@pytest.fixture
def truth():
    rng = np.random.default_rng(0)
    xy = rng.uniform([20, 20], [600, 480], (N, 2))
    motion = np.cumsum(rng.normal(0, 1.0, (T, N, 2)), axis=0)
    motion[0] = 0.0
    tracks = xy[None] + motion  # (T, N, 2), positions on the 640x512 frames
    visible = rng.random((T, N)) > 0.3
    visible[0] = True
    return tracks, visible


def _annotation(xy0: np.ndarray, frame: int = 0) -> Annotation:
    roles = ["tissue", "tissue", "tissue", "tool_tip", "tool_shaft"]
    lms = tuple(
        Landmark(
            id=f"lm_{i}",
            role=roles[i],
            xy=(float(p[0]), float(p[1])),
            cluster="r" if roles[i] == "tissue" else None,
        )
        for i, p in enumerate(xy0)
    )
    return Annotation(frame=frame, landmarks=lms)


def _logits(visible: np.ndarray) -> np.ndarray:
    return np.where(visible, -6.0, 6.0)


def _co(xy: np.ndarray) -> np.ndarray:
    """Our pixel coordinates in CoTracker's convention (pixel centres at integers)."""
    return xy - 0.5


def test_locotrack_arrays_round_trip(truth):
    tracks, visible = truth
    ids = [f"p{i}" for i in range(N)]
    lt = tracks.transpose(1, 0, 2)[None]  # (1, N, T, 2)
    occ = _logits(visible).T[None]  # (1, N, T)
    dist = np.full_like(occ, -6.0)
    out = tracks_from_locotrack(lt, occ, dist, ids)
    np.testing.assert_allclose(out.xy, tracks)
    np.testing.assert_array_equal(out.visible, visible)
    np.testing.assert_array_equal(out.ids, ids)
    # Unbatched, no expected_dist, boolean occlusion: the same.
    out2 = tracks_from_locotrack(lt[0], ~visible.T, None, ids)
    np.testing.assert_allclose(out2.xy, tracks)
    np.testing.assert_array_equal(out2.visible, visible)
    out3 = tracks_from_tapir(lt[0], occ[0], dist[0], ids)
    np.testing.assert_array_equal(out3.visible, visible)


def test_locotrack_visibility_combines_occlusion_and_distance():
    lt = np.zeros((4, 1, 2))  # N = 4 points, T = 1 frame
    # (1 - sigmoid(occ)) * (1 - sigmoid(dist)) > 0.5
    occ = np.array([[-2.0], [-1.0], [0.0], [3.0]])
    dist = np.array([[-2.0], [-0.5], [-20.0], [-20.0]])
    vis = tracks_from_locotrack(lt, occ, dist).visible[0]
    # 0.88*0.88 = 0.78 yes; 0.73*0.62 = 0.45 no (though each alone would pass); 0.5*1 = 0.5 no.
    np.testing.assert_array_equal(vis, [True, False, False, False])
    np.testing.assert_array_equal(tracks_from_locotrack(lt, occ).visible[0], [1, 1, 0, 0])


def test_cotracker_arrays_and_scale(truth):
    tracks, visible = truth
    ct = _co(tracks)[None]  # (1, T, N, 2)
    out = tracks_from_cotracker(ct, visible[None].astype(np.float32) * 0.9)
    np.testing.assert_allclose(out.xy, tracks)
    np.testing.assert_array_equal(out.visible, visible)
    assert out.ids[0] == "point_0"
    scaled = tracks_from_cotracker(_co(tracks / [2.5, 2.0]), visible, scale=(2.5, 2.0))
    np.testing.assert_allclose(scaled.xy, tracks)
    assert tracks_from_cotracker(_co(tracks)).visible.all()


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: tracks_from_locotrack(np.zeros((N, T, 3)), np.zeros((N, T))), "shape"),
        (lambda: tracks_from_locotrack(np.zeros((2, N, T, 2)), np.zeros((N, T))), "batch"),
        (lambda: tracks_from_locotrack(np.zeros((N, T, 2)), np.zeros((T, N))), "occlusion"),
        (lambda: tracks_from_locotrack(np.full((N, T, 2), np.nan), np.zeros((N, T))), "non-finite"),
        (lambda: tracks_from_locotrack(np.zeros((N, T, 2)), np.zeros((N, T)), ids=["a"]), "ids"),
        (lambda: tracks_from_cotracker(np.zeros((T, N, 2)), np.zeros((N, T))), "visibility"),
        (lambda: tracks_from_cotracker(np.array([["a", "b"]])), "numeric"),
    ],
)
def test_converters_reject_bad_arrays(call, match):
    with pytest.raises(InputError, match=match):
        call()


def _save(tmp_path, name, **arrays):
    path = tmp_path / name
    np.savez(path, **arrays)
    return path


def test_import_locotrack_by_order(tmp_path, truth):
    tracks, visible = truth
    path = _save(
        tmp_path,
        "loco.npz",
        tracks=tracks.transpose(1, 0, 2)[None],
        occlusion=_logits(visible).T[None],
        expected_dist=np.full((1, N, T), -6.0),
    )
    ann = _annotation(tracks[0])
    out = import_tracks(path, "locotrack", ann, n_frames=T)
    np.testing.assert_array_equal(out.ids, ann.ids)
    np.testing.assert_allclose(out.xy, tracks)
    np.testing.assert_array_equal(out.visible, visible)


def test_import_matches_queries_in_each_convention(tmp_path, truth):
    tracks, visible = truth
    ann = _annotation(tracks[3], frame=3)
    # The model's points come in another order, with an extra point nobody annotated.
    perm = np.array([2, 4, 0, 3, 1])
    extra = tracks[:, :1] + 100.0
    model_tracks = np.concatenate([tracks[:, perm], extra], axis=1)  # (T, N + 1, 2)
    model_vis = np.concatenate([visible[:, perm], np.ones((T, 1), bool)], axis=1)
    qxy = model_tracks[3]
    t = np.full((N + 1, 1), 3.0)
    loco = _save(
        tmp_path,
        "loco.npz",
        tracks=model_tracks.transpose(1, 0, 2),
        occlusion=_logits(model_vis).T,
        queries=np.concatenate([t, qxy[:, ::-1]], axis=1),  # (t, y, x)
    )
    co = _save(
        tmp_path,
        "co.npz",
        pred_tracks=_co(model_tracks)[None],
        pred_visibility=model_vis[None],
        queries=np.concatenate([t, _co(qxy)], axis=1)[None],  # (t, x, y)
    )
    for path, fmt in ((loco, "locotrack"), (loco, "tapir"), (co, "cotracker")):
        out = import_tracks(path, fmt, ann)
        np.testing.assert_array_equal(out.ids, ann.ids)
        np.testing.assert_allclose(out.xy, tracks)
        np.testing.assert_array_equal(out.visible, visible)
    # Reading LocoTrack queries as CoTracker's (x and y swapped) finds no match: a clear error.
    swapped = _save(
        tmp_path,
        "swapped.npz",
        tracks=model_tracks,
        visibility=model_vis,
        queries=np.concatenate([t, qxy[:, ::-1]], axis=1),
    )
    with pytest.raises(InputError, match=r"swapped\.npz.*no imported point.*\(t, x, y\)"):
        import_tracks(swapped, "cotracker", ann)


def test_import_queries_off_the_annotated_frame_use_the_tracks(tmp_path, truth):
    tracks, visible = truth
    ann = _annotation(tracks[5], frame=5)
    q = np.concatenate([np.zeros((N, 1)), _co(tracks[0])], axis=1)  # on frame 0, (t, x, y)
    path = _save(tmp_path, "co.npz", tracks=_co(tracks), visibility=visible, queries=q)
    out = import_tracks(path, "cotracker", ann, match="queries")
    np.testing.assert_allclose(out.xy, tracks)


def test_import_rescales_from_the_model_video_size(tmp_path, truth):
    tracks, visible = truth
    small = tracks * [256 / 640, 256 / 512]
    q = np.concatenate([np.zeros((N, 1)), small[0][:, ::-1]], axis=1)  # (t, y, x) at 256x256
    ann = _annotation(tracks[0])
    path = _save(
        tmp_path,
        "loco.npz",
        tracks=small.transpose(1, 0, 2),
        occlusion=_logits(visible).T,
        queries=q,
        video_size=np.array([256, 256]),
    )
    out = import_tracks(path, "locotrack", ann, frame_size=FRAME)
    np.testing.assert_allclose(out.xy, tracks)
    with pytest.raises(InputError, match="frame_size"):
        import_tracks(path, "locotrack", ann)
    # An explicit video_size overrides the file's.
    out2 = import_tracks(path, "locotrack", ann, video_size=(256, 256), frame_size=FRAME)
    np.testing.assert_allclose(out2.xy, tracks)


def test_import_by_ids_and_npy(tmp_path, truth):
    tracks, visible = truth
    ann = _annotation(tracks[0])
    ids = ann.ids[::-1]
    path = _save(
        tmp_path, "co.npz", tracks=_co(tracks[:, ::-1]), visibility=visible[:, ::-1], ids=ids
    )
    out = import_tracks(path, "cotracker", ann)
    np.testing.assert_allclose(out.xy, tracks)
    np.testing.assert_array_equal(out.visible, visible)
    npy = tmp_path / "tracks.npy"
    np.save(npy, tracks.transpose(1, 0, 2))
    out = import_tracks(npy, "locotrack", ann)
    np.testing.assert_allclose(out.xy, tracks)
    assert out.visible.all()


def test_import_errors_name_the_file(tmp_path, truth):
    tracks, visible = truth
    ann = _annotation(tracks[0])
    good = dict(tracks=tracks.transpose(1, 0, 2), occlusion=_logits(visible).T)
    cases = [
        (_save(tmp_path, "a.npz", **good), "cotrackr", r"a\.npz: unknown format"),
        (tmp_path / "missing.npz", "locotrack", r"missing\.npz: file not found"),
        (_save(tmp_path, "b.npz", occlusion=good["occlusion"]), "locotrack", r"b\.npz: no tracks"),
        (_save(tmp_path, "c.npz", tracks=good["tracks"]), "locotrack", r"c\.npz: no occlusion"),
        (
            _save(tmp_path, "d.npz", tracks=good["tracks"][:, :, :1], occlusion=good["occlusion"]),
            "locotrack",
            r"d\.npz: 'tracks' must have shape",
        ),
        (
            _save(
                tmp_path,
                "e.npz",
                tracks=np.full_like(good["tracks"], np.nan),
                occlusion=good["occlusion"],
            ),
            "locotrack",
            r"e\.npz: 'tracks' has \d+ non-finite",
        ),
        (
            _save(tmp_path, "f.npz", tracks=good["tracks"][:3], occlusion=good["occlusion"][:3]),
            "locotrack",
            r"f\.npz: 3 tracked points but 5 landmarks",
        ),
    ]
    for path, fmt, match in cases:
        with pytest.raises(InputError, match=match):
            import_tracks(path, fmt, ann)
    (tmp_path / "junk.npz").write_text("not a zip")
    with pytest.raises(InputError, match=r"junk\.npz: not locotrack output tt-viz can read"):
        import_tracks(tmp_path / "junk.npz", "locotrack", ann)
    with pytest.raises(InputError, match="session has 99"):
        import_tracks(_save(tmp_path, "g.npz", **good), "locotrack", ann, n_frames=99)
    with pytest.raises(InputError, match="no 'queries'"):
        import_tracks(_save(tmp_path, "h.npz", **good), "locotrack", ann, match="queries")


def test_a_file_of_python_objects_says_what_tt_viz_reads(tmp_path, truth):
    """An object-array .npz (or .npy, or a file that is no archive): one line naming the file
    and the array, and what tt-viz reads instead; not numpy's advice to load it unsafely."""
    tracks, visible = truth
    ann = _annotation(tracks[0])
    good = dict(tracks=tracks.transpose(1, 0, 2), occlusion=_logits(visible).T)
    ragged = np.empty(2, dtype=object)
    ragged[:] = [[1.0, 2.0], "x"]
    cases = [
        (_save(tmp_path, "obj.npz", tracks=ragged), "locotrack", "its array 'tracks' holds Python "
         "objects, not numbers", "tracks (N, T, 2) and occlusion (N, T)"),
        (_save(tmp_path, "q.npz", **good, queries=ragged), "tapir", "its array 'queries' holds",
         "tracks (N, T, 2) and occlusion (N, T)"),
        (_save(tmp_path, "ids.npz", **good, ids=np.array(["a", "b"], dtype=object)), "cotracker",
         "its array 'ids' holds Python objects, not strings", "tracks (T, N, 2); optional "
         "visibility (T, N)"),
    ]  # fmt: skip
    npy = tmp_path / "obj.npy"
    np.save(npy, ragged, allow_pickle=True)
    cases.append((npy, "locotrack", "it holds Python objects", "or an .npy of the tracks alone"))
    junk = tmp_path / "junk.npz"
    junk.write_text("not a zip")
    cases.append((junk, "locotrack", "neither a zip archive of arrays nor an .npy array", ".npz"))
    for path, fmt, problem, accepted in cases:
        with pytest.raises(InputError) as err:
            import_tracks(path, fmt, ann)
        message = str(err.value)
        assert message.startswith(f"{path}: not {fmt} output tt-viz can read ("), message
        assert problem in message and accepted in message, message
        assert "allow_pickle" not in message and "pickle" not in message, message
    d = _session_dir(tmp_path, _session()[0])
    res = _invoke(tmp_path / "obj.npz", "--format", "locotrack", "--session", d)
    _one_line_error(res, "obj.npz: not locotrack output", "Python objects", "it reads an .npz")
    assert "allow_pickle" not in res.output


def test_every_matching_checks_the_annotated_positions(tmp_path, truth):
    tracks, visible = truth
    ann = _annotation(tracks[0])
    # CoTracker output with every point at (0, 0) and no queries: matched by order, then refused.
    zeros = _save(tmp_path, "zeros.npz", pred_tracks=np.zeros((1, T, N, 2)))
    with pytest.raises(InputError) as err:
        import_tracks(zeros, "cotracker", ann)
    msg = str(err.value)
    assert "\n" not in msg
    assert msg.startswith(f"{zeros}: 5 of 5 imported points lie more than 3 px")
    d = np.linalg.norm(tracks[0] - 0.5, axis=-1)  # (0, 0) in CoTracker's convention is (0.5, 0.5)
    assert f"largest {d.max():.1f} px, at 'lm_{int(np.argmax(d))}'" in msg
    assert f"median {np.median(d):.1f} px" in msg
    # By ids: two points swapped by their ids are refused; the tolerance decides.
    moved = tracks.copy()
    moved[:, 1] += [2.0, 0.0]  # 2 px off on the annotated frame
    path = _save(tmp_path, "ids.npz", tracks=_co(moved), ids=ann.ids[[1, 0, 2, 3, 4]])
    with pytest.raises(InputError, match=r"2 of 5 imported points lie more than 3 px"):
        import_tracks(path, "cotracker", ann)
    path = _save(tmp_path, "ids2.npz", tracks=_co(moved), ids=ann.ids)
    np.testing.assert_allclose(import_tracks(path, "cotracker", ann).xy, moved)
    with pytest.raises(InputError, match=r"1 of 5 .* more than 1\.5 px"):
        import_tracks(path, "cotracker", ann, tolerance=1.5)
    # By queries: the queries match, but the tracks on the annotated frame do not.
    off = tracks.copy()
    off[0] += 10.0
    q = np.concatenate([np.zeros((N, 1)), tracks[0][:, ::-1]], axis=1)  # (t, y, x)
    path = _save(
        tmp_path, "q.npz", tracks=off.transpose(1, 0, 2), occlusion=_logits(visible).T, queries=q
    )
    with pytest.raises(InputError, match=r"5 of 5 .*annotated frame 0 .*matched by queries"):
        import_tracks(path, "locotrack", ann)


def test_model_coordinates_one_conversion():
    from tt_viz.io.model_coords import from_model_xy, model_scale, to_model_xy

    xy = np.array([[0.5, 0.5], [639.5, 511.5], [100.25, 3.0]])  # pixel centres and a point
    s = model_scale((640, 512), (256, 256))
    np.testing.assert_allclose(s, [2.5, 2.0])
    # CoTracker: centre of pixel 0 at 0; the last pixel's centre at 255 on the 256-wide video.
    co = to_model_xy(xy, "cotracker", s)
    np.testing.assert_allclose(co[:2], [[-0.3, -0.25], [255.3, 255.25]])
    np.testing.assert_allclose(to_model_xy([[1.25, 1.0]], "cotracker", s), [[0.0, 0.0]])
    np.testing.assert_allclose(from_model_xy(co, "cotracker", s), xy)
    # LocoTrack / TAPIR share this project's corner convention: only the scale.
    for conv in ("locotrack", "tapir"):
        np.testing.assert_allclose(to_model_xy(xy, conv, s), xy / s)
        np.testing.assert_allclose(from_model_xy(xy / s, conv, s), xy)
    np.testing.assert_array_equal(from_model_xy(xy, "cotracker"), xy + 0.5)
    with pytest.raises(ValueError, match="convention"):
        from_model_xy(xy, "raft")
    with pytest.raises(ValueError, match="scale"):
        from_model_xy(xy, "cotracker", (0.0, 1.0))


@pytest.mark.parametrize("convention", ["cotracker", "locotrack"])
def test_adapter_and_importer_agree_on_the_same_raw_output(tmp_path, convention):
    torch = pytest.importorskip("torch")
    from tt_viz.tracking.learned import TorchPointTracker

    t, size, model_size = 6, (80, 48), (40, 24)
    rng = np.random.default_rng(3)
    ann = _annotation(rng.uniform([4, 4], [76, 44], (N, 2)))
    model_xy = np.empty((t, N, 2), np.float32)  # what the model answers, its coordinates

    class Fixed(torch.nn.Module):
        """Answers its queries on their frame and drifts 0.3 px per frame (model pixels)."""

        def forward(self, video, queries):
            q = queries[0].numpy().astype(np.float64)
            xy = q[:, [1, 2]] if convention == "cotracker" else q[:, [2, 1]]
            model_xy[:] = (xy[None] + 0.3 * np.arange(t)[:, None, None]).astype(np.float32)
            if convention == "cotracker":
                return torch.from_numpy(model_xy[None]), torch.ones(1, t, N, dtype=torch.bool)
            return {
                "tracks": torch.from_numpy(model_xy.transpose(1, 0, 2)[None]),
                "occlusion": torch.full((1, N, t), -9.0),
            }

    frames = [np.full((size[1], size[0], 3), 128, np.uint8)] * t
    tracker = TorchPointTracker(Fixed(), convention=convention, window=None, resize=model_size)
    adapted = tracker.track(lambda: iter(frames), t, ann.xy, 0).xy
    if convention == "cotracker":
        arrays = {"pred_tracks": model_xy[None]}
    else:
        arrays = {"tracks": model_xy.transpose(1, 0, 2), "occlusion": np.full((N, t), -9.0)}
    path = _save(tmp_path, "raw.npz", video_size=np.array(model_size), **arrays)
    imported = import_tracks(path, convention, ann, frame_size=size, match="order").xy
    np.testing.assert_array_equal(imported, adapted)  # bit for bit: one conversion
    np.testing.assert_allclose(imported[0], ann.xy, atol=1e-9)  # the queries come back


# --------------------------------------------------------------------- the front end's cluster CSV
HEADER = "frame,cluster,point_id,x,y,translation_x,translation_y,rotation_rad"


def _session(clusters=("r0", "r0", "r0", "r1", "r1", "r1"), frame=2, t=8):
    """Six tissue landmarks in two regions, a tip and a shaft; their true tracks (t, 8, 2)."""
    rng = np.random.default_rng(5)
    xy0 = rng.uniform([30, 30], [610, 480], (8, 2))
    tracks = xy0[None] + np.cumsum(rng.normal(0, 1.5, (t, 8, 2)), axis=0)
    tracks += xy0 - tracks[frame]  # the annotation is on `frame`
    roles = ["tissue"] * 6 + ["tool_tip", "tool_shaft"]
    lms = tuple(
        Landmark(
            id=f"lm_{i}",
            role=roles[i],
            xy=(float(p[0]), float(p[1])),
            cluster=clusters[i] if i < 6 else None,
        )
        for i, p in enumerate(xy0)
    )
    return Annotation(frame=frame, landmarks=lms), tracks


def _csv(path, tracks, names, skip=(), extra=None):
    """Write the front end's CSV for tissue points (T, n, 2) named (cluster, point_id)."""
    lines = [HEADER]
    for t in range(tracks.shape[0]):
        for i, (c, p) in enumerate(names):
            if (t, i) in skip:
                continue
            x, y = tracks[t, i]
            lines.append(f"{t},{c},{p},{float(x)!r},{float(y)!r},1.5,-0.5,0.01")
    if extra:
        lines += extra
    path.write_text("\n".join(lines) + "\n")
    return path


def _tool(tracks, ann):
    from tt_viz.io.tracks import Tracks

    t = tracks.shape[0]
    return Tracks(xy=tracks.copy(), visible=np.ones((t, 8), bool), ids=ann.ids).select(
        ["lm_6", "lm_7"]
    )


def test_cluster_csv_becomes_tracks_and_checks_the_regions(tmp_path):
    from tt_viz.io.cluster_csv import import_cluster_csv

    ann, tracks = _session()
    # The file's order differs; point ids count within each cluster; two rows are missing.
    perm = [4, 0, 5, 2, 3, 1]
    names = [("B" if k >= 3 else "A", str(j)) for j, k in enumerate(perm)]
    path = _csv(tmp_path / "c.csv", tracks[:, perm], names, skip={(0, 1), (5, 2), (6, 2)})
    res = import_cluster_csv(path, ann, n_frames=8, tool_tracks=_tool(tracks, ann))
    out = res.tracks
    np.testing.assert_array_equal(out.ids, ann.ids)
    expected = tracks.copy()
    # Missing rows: not visible, positions held at the ends and interpolated inside.
    lm0, lm5 = 0, 5  # file point 1 is lm_0 (missing on frame 0), point 2 is lm_5 (frames 5, 6)
    expected[0, lm0] = tracks[1, lm0]
    expected[5, lm5] = tracks[4, lm5] + (tracks[7, lm5] - tracks[4, lm5]) / 3
    expected[6, lm5] = tracks[4, lm5] + 2 * (tracks[7, lm5] - tracks[4, lm5]) / 3
    np.testing.assert_allclose(out.xy, expected, atol=1e-9)
    hidden = np.zeros((8, 8), bool)
    hidden[0, lm0] = hidden[5, lm5] = hidden[6, lm5] = True
    np.testing.assert_array_equal(out.visible, ~hidden)
    assert out.confidence is None
    # landmarks.json's regions r0/r1 are the file's A/B: the same grouping, nothing new.
    assert res.clusters == {f"lm_{i}": "A" if i < 3 else "B" for i in range(6)}
    assert not res.new_clusters and res.dropped == ()
    # Through import_tracks: the same tracks.
    same = import_tracks(path, "cluster-csv", ann, n_frames=8, tool_tracks=_tool(tracks, ann))
    np.testing.assert_array_equal(same.xy, out.xy)

    # Without clusters in landmarks.json the file's become the regions (point ids global here).
    bare, _ = _session(clusters=(None,) * 6)
    names_global = [(c, str(10 + j)) for j, (c, _) in enumerate(names)]
    path2 = _csv(tmp_path / "g.csv", tracks[:, perm], names_global)
    res2 = import_cluster_csv(path2, bare, tool_tracks=_tool(tracks, ann))
    assert res2.new_clusters
    assert [lm.cluster for lm in res2.annotated(bare).landmarks] == [*"AAABBB", None, None]
    res2.annotated(bare).validate()

    # A grouping that disagrees: lm_0 and lm_3 swapped between the file's clusters.
    crossed = [("A", "0"), ("A", "1"), ("A", "2"), ("B", "0"), ("B", "1"), ("B", "2")]
    path3 = _csv(tmp_path / "x.csv", tracks[:, [3, 1, 2, 0, 4, 5]], crossed)
    with pytest.raises(
        InputError, match=r"x\.csv: .*region 'r0' is split over the file's clusters 'B' and 'A' "
    ):
        import_cluster_csv(path3, ann, tool_tracks=_tool(tracks, ann))
    merged, _ = _session(clusters=("r0", "r0", "r1", "r1", "r1", "r1"))
    with pytest.raises(InputError, match=r"cluster 'A' holds .* regions 'r0' and 'r1' .*'lm_2'"):
        import_cluster_csv(path2, merged, tool_tracks=_tool(tracks, ann))
    half, _ = _session(clusters=("r0", "r0", None, None, "r1", "r1"))
    with pytest.raises(InputError, match=r"gives a cluster to 4 of the 6 tissue landmarks"):
        import_cluster_csv(path2, half, tool_tracks=_tool(tracks, ann))


def test_cluster_csv_matching_and_errors(tmp_path):
    from tt_viz.io.cluster_csv import import_cluster_csv, read_cluster_csv

    ann, tracks = _session()
    names = [("A", "0"), ("A", "1"), ("A", "2"), ("B", "0"), ("B", "1"), ("B", "2")]
    tool = _tool(tracks, ann)
    # An extra point nobody annotated is dropped; coordinates rescale from the front end's video.
    small = np.concatenate([tracks[:, :6], tracks[:, :1] + 50.0], axis=1) * [0.4, 0.5]
    path = _csv(tmp_path / "s.csv", small, [*names, ("C", "0")])
    res = import_cluster_csv(
        path, ann, video_size=(256, 256), frame_size=(640, 512), tool_tracks=tool
    )
    np.testing.assert_allclose(res.tracks.xy, tracks, atol=1e-9)
    assert res.dropped == ("C/0",)
    # The tool landmarks need tracks from elsewhere.
    good = _csv(tmp_path / "good.csv", tracks[:, :6], names)
    with pytest.raises(InputError, match=r"good\.csv: the file tracks tissue only.*'lm_6', 'lm_7'"):
        import_cluster_csv(good, ann)
    with pytest.raises(InputError, match=r"tool tracks have 8 frames, .*good\.csv 9"):
        import_cluster_csv(good, ann, n_frames=9, tool_tracks=tool)
    # Tool tracks of another session: refused by the check on the annotated frame.
    moved = replace(tool, xy=tool.xy + 20.0)
    with pytest.raises(InputError, match=r"2 of 8 imported points lie more than 3 px"):
        import_cluster_csv(good, ann, tool_tracks=moved)
    # A point too far from its landmark.
    off = tracks[:, :6].copy()
    off[:, 4] += [4.0, 0.0]
    with pytest.raises(
        InputError, match=r"landmark 'lm_4' has no point of the file within 3 px .*'B/1', 4\.0 px"
    ):
        import_cluster_csv(_csv(tmp_path / "off.csv", off, names), ann, tool_tracks=tool)
    assert import_cluster_csv(tmp_path / "off.csv", ann, tool_tracks=tool, tolerance=5).tracks
    # Fewer points than tissue landmarks; a cluster left with one point.
    with pytest.raises(InputError, match=r"5 points for 6 tissue landmarks"):
        import_cluster_csv(
            _csv(tmp_path / "few.csv", tracks[:, :5], names[:5]), ann, tool_tracks=tool
        )
    bare, _ = _session(clusters=(None,) * 6)
    lone = [("A", "0"), ("A", "1"), ("A", "2"), ("A", "3"), ("A", "4"), ("B", "0")]
    with pytest.raises(InputError, match=r"cluster\(s\) \['B'\] keep fewer than 2 points"):
        import_cluster_csv(_csv(tmp_path / "lone.csv", tracks[:, :6], lone), bare, tool_tracks=tool)
    # Malformed files.
    cases = {
        "frame,cluster,x,y\n0,A,1,2\n": r"missing column\(s\) \['point_id'\]",
        f"{HEADER}\n": "no rows",
        f"{HEADER}\n0,A,0,1,2,0,0,0\n0,A,0,3,4,0,0,0\n": (
            r"line 3: point '0' of cluster 'A' has a second row"
        ),
        f"{HEADER}\n0.5,A,0,1,2,0,0,0\n": r"line 2: 'frame' must be a non-negative integer",
        f"{HEADER}\n-1,A,0,1,2,0,0,0\n": r"line 2: 'frame' must be a non-negative integer",
        f"{HEADER}\n0,A,0,nan,2,0,0,0\n": r"line 2: 'x' is not finite",
        f"{HEADER}\n0,A,0,1,y,0,0,0\n": r"line 2: 'y' is not a number",
        f"{HEADER}\n0,,0,1,2,0,0,0\n": r"line 2: empty 'cluster'",
        "frame,cluster,point_id,x,y\n0,A,0,1\n": r"line 2 has not as many fields",
    }
    for i, (text, match) in enumerate(cases.items()):
        p = tmp_path / f"bad{i}.csv"
        p.write_text(text)
        with pytest.raises(InputError, match=rf"bad{i}\.csv: {match}"):
            read_cluster_csv(p)
    with pytest.raises(InputError, match=r"rows for frame 7, but the session has 5 frames"):
        read_cluster_csv(good, n_frames=5)
    with pytest.raises(InputError, match=r"missing\.csv: file not found"):
        read_cluster_csv(tmp_path / "missing.csv")
    # Only the five columns: the motion columns are optional; point ids sort 2 before 10.
    p = tmp_path / "min.csv"
    p.write_text("frame,cluster,point_id,x,y\n0,A,10,1,2\n0,A,2,3,4\n1,A,2,5,6\n")
    table = read_cluster_csv(p)
    assert table.names() == ["A/2", "A/10"]
    np.testing.assert_array_equal(table.visible, [[True, True], [True, False]])
    np.testing.assert_allclose(table.xy[1], [[5, 6], [1, 2]])


# --------------------------------------------------------------------- the command
def _session_dir(tmp_path, ann, t=8, size=(640, 512)):
    import cv2

    from tt_viz.io.landmarks import write_landmarks

    d = tmp_path / "sess"
    (d / "images").mkdir(parents=True)
    img = np.full((size[1], size[0], 3), 90, np.uint8)
    for k in range(t):
        cv2.imwrite(str(d / "images" / f"{k:06d}.png"), img)
    write_landmarks(d / "landmarks.json", ann)
    return d


def _invoke(*args):
    from click.testing import CliRunner

    from tt_viz.cli import main

    return CliRunner().invoke(main, ["import-tracks", *map(str, args)])


def _one_line_error(res, *parts):
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), res.output
    assert "Traceback" not in res.output
    for part in parts:
        assert part in lines[0], lines[0]


def test_command_refuses_files_that_do_not_fit_and_prints_the_next_command(tmp_path):
    from tt_viz.io.tracks import read_tracks

    ann, tracks = _session()
    d = _session_dir(tmp_path, ann)
    zeros = _save(tmp_path, "zeros.npz", pred_tracks=np.zeros((1, 8, 8, 2)))
    res = _invoke(zeros, "--format", "cotracker", "--session", d)
    _one_line_error(res, "zeros.npz", "8 of 8 imported points lie more than 3 px", "largest")
    assert not (d / "tracks.npz").exists()

    good = _save(tmp_path, "co.npz", pred_tracks=_co(tracks)[None])
    out = tmp_path / "elsewhere" / "t.npz"
    res = _invoke(good, "--format", "cotracker", "--session", d, "--out", out)
    assert res.exit_code == 0, res.output
    np.testing.assert_allclose(read_tracks(out).xy, tracks, atol=1e-9)
    lines = res.output.strip().splitlines()
    assert lines[0].startswith(f"wrote {out}: 8 landmarks x 8 frames")
    assert lines[-1] == f"use it with: cp {out} {d / 'tracks.npz'} && tt-viz run {d} --use-tracks"
    res = _invoke(good, "--format", "cotracker", "--session", d)
    assert res.exit_code == 0, res.output
    assert res.output.strip().splitlines()[-1] == f"use it with: tt-viz run {d} --use-tracks"
    res = _invoke(good, "--format", "cotracker", "--session", d, "--out", d / "tracks.npz")
    assert res.output.strip().splitlines()[-1] == f"use it with: tt-viz run {d} --use-tracks"
    res = _invoke(good, "--format", "cotracker", "--session", d, "--tool-tracks", out)
    assert res.exit_code == 2 and "only with --format cluster-csv" in res.output


def test_command_cluster_csv_writes_tracks_and_regions(tmp_path):
    from tt_viz.io.landmarks import read_landmarks
    from tt_viz.io.tracks import read_tracks, write_tracks

    ann, tracks = _session(clusters=(None,) * 6)
    d = _session_dir(tmp_path, ann)
    names = [("A", "0"), ("A", "1"), ("A", "2"), ("B", "0"), ("B", "1"), ("B", "2")]
    csv = _csv(tmp_path / "front.csv", tracks[:, :6], names, extra=["3,C,0,5.0,5.0,0,0,0"])
    res = _invoke(csv, "--format", "cluster-csv", "--session", d)
    _one_line_error(res, "front.csv", "tissue only", "'lm_6', 'lm_7'")
    assert read_landmarks(d / "landmarks.json").clusters == [None] * 8  # nothing written
    tool = tmp_path / "tool.npz"
    write_tracks(tool, _tool(tracks, ann))
    res = _invoke(csv, "--format", "cluster-csv", "--session", d, "--tool-tracks", tool)
    assert res.exit_code == 0, res.output
    np.testing.assert_allclose(read_tracks(d / "tracks.npz").xy, tracks, atol=1e-9)
    assert read_landmarks(d / "landmarks.json").clusters == [*"AAABBB", None, None]
    assert f"wrote the file's clusters ['A', 'B'] into {d / 'landmarks.json'}" in res.output
    assert "left out 1 point(s)" in res.output and "['C/0']" in res.output
    # Again: now landmarks.json has the same regions, so nothing more is written.
    res = _invoke(csv, "--format", "cluster-csv", "--session", d, "--tool-tracks", tool)
    assert res.exit_code == 0 and "clusters" not in res.output.split("left out")[0]
    # A grouping that disagrees with them: exit 2, one line.
    crossed = _csv(tmp_path / "x.csv", tracks[:, [3, 1, 2, 0, 4, 5]], names)
    res = _invoke(crossed, "--format", "cluster-csv", "--session", d, "--tool-tracks", tool)
    _one_line_error(res, "x.csv", "the two groupings must agree")
