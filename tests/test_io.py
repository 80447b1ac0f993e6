import json

import cv2
import numpy as np
import pytest

from tt_viz.io import InputError, Tracks, read_landmarks, read_tracks, write_landmarks, write_tracks
from tt_viz.io.frames import ImageFolder, frame_number
from tt_viz.io.landmarks import Annotation, Landmark
from tt_viz.io.outputs import PREDICTION_COLUMNS, prediction_rows, write_predictions
from tt_viz.io.session import load_session, session_names

DOC = {
    "version": 1,
    "frame": 0,
    "landmarks": [
        {"id": "tissue_0_0", "role": "tissue", "cluster": "region_0", "xy": [312.5, 201.0]},
        {"id": "tissue_0_1", "role": "tissue", "cluster": "region_0", "xy": [320.0, 210.0]},
        {"id": "tool_tip", "role": "tool_tip", "xy": [180.2, 266.9]},
        {"id": "tool_shaft_0", "role": "tool_shaft", "xy": [150.1, 240.3]},
    ],
}


def _write(tmp_path, doc):
    p = tmp_path / "landmarks.json"
    p.write_text(json.dumps(doc))
    return p


def test_landmarks_round_trip(tmp_path):
    ann = read_landmarks(_write(tmp_path, DOC), image_size=(640, 512))
    assert ann.frame == 0 and len(ann.landmarks) == 4
    np.testing.assert_array_equal(ann.indices("tool_shaft"), [3])
    np.testing.assert_allclose(ann.xy[2], [180.2, 266.9])
    assert ann.clusters == ["region_0", "region_0", None, None]
    out = tmp_path / "again.json"
    write_landmarks(out, ann)
    assert read_landmarks(out) == ann
    assert json.loads(out.read_text()) == DOC


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d["landmarks"].pop(2), "exactly one 'tool_tip'"),
        (lambda d: d["landmarks"].pop(3), "at least one 'tool_shaft'"),
        (lambda d: d["landmarks"][0].update(role="organ"), "'tissue_0_0' has role 'organ'"),
        (lambda d: d["landmarks"][0].update(xy=[1.0]), "'tissue_0_0' needs 'xy'"),
        (lambda d: d["landmarks"][1].update(id="tissue_0_0"), "appears twice"),
        (lambda d: d["landmarks"][1].update(cluster="region_1"), "'region_0' has 1 landmark"),
        (lambda d: d["landmarks"][2].update(xy=[700.0, 10.0]), "'tool_tip' at .* outside"),
        (lambda d: d["landmarks"][2].update(cluster="a"), "only tissue"),
        (lambda d: d.update(version=2), "unsupported version 2"),
    ],
)
def test_landmarks_errors_name_file_landmark_and_problem(tmp_path, edit, message):
    doc = json.loads(json.dumps(DOC))
    edit(doc)
    path = _write(tmp_path, doc)
    with pytest.raises(InputError, match=message) as info:
        read_landmarks(path, image_size=(640, 512))
    assert str(path) in str(info.value)


def test_landmarks_not_json(tmp_path):
    p = tmp_path / "landmarks.json"
    p.write_text("{nope")
    with pytest.raises(InputError, match="not valid JSON"):
        read_landmarks(p)
    with pytest.raises(InputError, match="file not found"):
        read_landmarks(tmp_path / "missing.json")


def _tracks(T=4, N=3):
    rng = np.random.default_rng(0)
    return Tracks(
        xy=rng.uniform(0, 500, size=(T, N, 2)),
        visible=rng.random((T, N)) > 0.3,
        ids=np.array([f"p{i}" for i in range(N)]),
    )


def test_tracks_round_trip_and_select(tmp_path):
    tr = _tracks()
    write_tracks(tmp_path / "t.npz", tr)
    back = read_tracks(tmp_path / "t.npz")
    np.testing.assert_array_equal(back.xy, tr.xy)
    np.testing.assert_array_equal(back.visible, tr.visible)
    np.testing.assert_array_equal(back.ids, tr.ids)
    sel = back.select(["p2", "p0"])
    np.testing.assert_array_equal(sel.xy, tr.xy[:, [2, 0]])
    with pytest.raises(InputError, match=r"no track for landmark id\(s\) zz of"):
        back.select(["zz"])
    assert not list(tmp_path.glob(".*"))  # no temporary file left


@pytest.mark.parametrize(
    ("arrays", "message"),
    [
        ({"xy": np.zeros((4, 3)), "visible": np.ones((4, 3), bool)}, "lacks the array.s. ids"),
        (
            {"xy": np.zeros((4, 3)), "visible": np.ones((4, 3), bool), "ids": np.array(["a"] * 3)},
            r"shape \(T, N, 2\)",
        ),
        (
            {
                "xy": np.full((4, 3, 2), np.nan),
                "visible": np.ones((4, 3), bool),
                "ids": np.array(["a", "b", "c"]),
            },
            "non-finite",
        ),
        (
            {
                "xy": np.zeros((4, 3, 2)),
                "visible": np.ones((4, 2), bool),
                "ids": np.array(["a", "b", "c"]),
            },
            "'visible' must have shape",
        ),
        (
            {
                "xy": np.zeros((4, 3, 2)),
                "visible": np.ones((4, 3), bool),
                "ids": np.array(["a", "a", "c"]),
            },
            "duplicates",
        ),
    ],
)
def test_tracks_errors(tmp_path, arrays, message):
    if "ids" not in arrays and "lacks" not in message:
        arrays["ids"] = np.array(["a", "b", "c"])
    path = tmp_path / "tracks.npz"
    np.savez(path, **arrays)
    with pytest.raises(InputError, match=message):
        read_tracks(path)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(
        InputError, match=r"not a tracks file \(not a readable .npz archive: neither a zip"
    ):
        read_tracks(tmp_path / "bad.npz")


def test_tracks_file_of_python_objects_is_not_a_tracks_file(tmp_path):
    path = tmp_path / "objects.npz"
    arrays = {"visible": np.ones((2, 1), bool), "ids": np.array(["a"])}
    np.savez(path, xy=np.array([[{"x": 1}], [{"x": 2}]], dtype=object), **arrays)
    with pytest.raises(InputError) as err:
        read_tracks(path)
    assert str(err.value) == (
        f"{path}: not a tracks file: its arrays hold Python objects, not numbers"
    )  # and no advice to unpickle it
    np.savez(path, positions=np.zeros((2, 1, 2)))
    with pytest.raises(InputError, match=r"not a tracks file: it lacks the array\(s\) xy, visible"):
        read_tracks(path)


def test_track_errors_name_landmarks_as_text_not_numpy_reprs(tmp_path):
    path = tmp_path / "tracks.npz"
    xy = np.zeros((3, 2, 2))
    xy[1, 1] = np.nan
    np.savez(path, xy=xy, visible=np.ones((3, 2), bool), ids=np.array(["p0", "tissue_0_4"]))
    with pytest.raises(InputError) as err:
        read_tracks(path)
    assert str(err.value).endswith("(first: frame 1, landmark 'tissue_0_4')")
    ok = Tracks(np.zeros((3, 2, 2)), np.ones((3, 2), bool), np.array(["p0", "p1"]))
    with pytest.raises(InputError) as err:
        ok.select(np.array(["p0", "zz", "yy"]))
    assert "id(s) zz, yy of landmarks.json" in str(err.value) and "np.str_" not in str(err.value)


def test_tracks_confidence_round_trip_select_and_default(tmp_path):
    tr = _tracks()
    conf = np.where(tr.visible, 0.25 + 0.5 * np.arange(3)[None, :] / 2, 0.0)
    with_conf = Tracks(xy=tr.xy, visible=tr.visible, ids=tr.ids, confidence=conf)
    write_tracks(tmp_path / "c.npz", with_conf)
    back = read_tracks(tmp_path / "c.npz")
    np.testing.assert_array_equal(back.confidence, conf)
    np.testing.assert_array_equal(back.effective_confidence, conf)
    np.testing.assert_array_equal(back.select(["p2", "p0"]).confidence, conf[:, [2, 0]])
    # Old files without the array read as before: 1 where visible, 0 where hidden.
    write_tracks(tmp_path / "old.npz", tr)
    with np.load(tmp_path / "old.npz") as data:
        assert "confidence" not in data
    old = read_tracks(tmp_path / "old.npz")
    assert old.confidence is None and old.select(["p1"]).confidence is None
    np.testing.assert_array_equal(old.effective_confidence, tr.visible.astype(float))


@pytest.mark.parametrize(
    ("confidence", "message"),
    [
        (np.full((4, 2), 0.5), r"'confidence' must have shape \(4, 3\)"),
        (np.full((4, 3), 1.5), r"'confidence' must lie in \[0, 1\]"),
        (np.full((4, 3), -0.1), r"'confidence' must lie in \[0, 1\]"),
        (np.full((4, 3), np.nan), "'confidence' has 12 non-finite"),
        (np.full((4, 3), "high"), "'confidence' must be numeric"),
    ],
)
def test_tracks_bad_confidence_names_the_file(tmp_path, confidence, message):
    tr = _tracks()
    path = tmp_path / "tracks.npz"
    np.savez(path, xy=tr.xy, visible=tr.visible, ids=tr.ids, confidence=confidence)
    with pytest.raises(InputError, match=message) as info:
        read_tracks(path)
    assert str(path) in str(info.value)


def test_tracks_own_motion_round_trip_select_and_default(tmp_path):
    """The optional per-point flag of points followed on their own evidence: written only when
    present, read back as it was, reordered by select; old files have none."""
    tr = _tracks()
    own = np.zeros(tr.visible.shape, bool)
    own[2:, 1] = True
    flagged = Tracks(xy=tr.xy, visible=tr.visible, ids=tr.ids, own_motion=own)
    write_tracks(tmp_path / "o.npz", flagged)
    back = read_tracks(tmp_path / "o.npz")
    assert back.own_motion is not None and back.own_motion.dtype == np.bool_
    np.testing.assert_array_equal(back.own_motion, own)
    np.testing.assert_array_equal(back.select(["p1", "p0"]).own_motion, own[:, [1, 0]])
    write_tracks(tmp_path / "old.npz", tr)
    with np.load(tmp_path / "old.npz") as data:
        assert "own_motion" not in data
    assert read_tracks(tmp_path / "old.npz").own_motion is None
    path = tmp_path / "bad.npz"
    np.savez(path, xy=tr.xy, visible=tr.visible, ids=tr.ids, own_motion=np.zeros((4, 2), bool))
    with pytest.raises(InputError, match=r"'own_motion' must have shape \(4, 3\)"):
        read_tracks(path)
    np.savez(path, xy=tr.xy, visible=tr.visible, ids=tr.ids, own_motion=np.full((4, 3), 0.5))
    with pytest.raises(InputError, match="'own_motion' must be boolean"):
        read_tracks(path)


def test_frame_numbers():
    from pathlib import Path

    assert frame_number(Path("frame-000012.color.png")) == 12
    assert frame_number(Path("000007.png")) == 7
    with pytest.raises(InputError, match="no frame number"):
        frame_number(Path("cover.png"))


def _session(tmp_path, names, mask_names=None, size=(64, 48)):
    (tmp_path / "images").mkdir(parents=True)
    for i, n in enumerate(names):
        img = np.full((size[1], size[0], 3), 10 * i, np.uint8)
        cv2.imwrite(str(tmp_path / "images" / n), img)
    if mask_names:
        (tmp_path / "masks").mkdir()
        for n in mask_names:
            cv2.imwrite(str(tmp_path / "masks" / n), np.zeros((size[1], size[0]), np.uint8))
    doc = json.loads(json.dumps(DOC))
    for lm in doc["landmarks"]:
        lm["xy"] = [lm["xy"][0] / 10, lm["xy"][1] / 10]
    _write(tmp_path, doc)
    return tmp_path


def test_session_endonerf_and_plain_layouts(tmp_path):
    endo = _session(
        tmp_path / "endo",
        [f"frame-{k:06d}.color.png" for k in (2, 0, 1)],
        [f"frame-{k:06d}.mask.png" for k in (0, 1, 2)],
    )
    (endo / "depth").mkdir()  # empty: no depth (poses_bounds.npy and depth/ are read if there)
    s = load_session(endo)
    assert s.depth_paths is None and s.camera is None
    assert s.n_frames == 3 and s.size == (64, 48) and s.name == "endo"
    assert [p.name for p in s.mask_paths] == [f"frame-{k:06d}.mask.png" for k in (0, 1, 2)]
    firsts = [int(f[0, 0, 0]) for f in s.iter_frames()]
    assert firsts == [10, 20, 0]  # sorted by frame number, not by file listing
    assert all(m.shape == (48, 64) and not m.any() for m in s.iter_masks())
    plain = _session(tmp_path / "plain", ["000000.png", "000001.jpg"])
    s2 = load_session(plain)
    assert s2.n_frames == 2 and s2.mask_paths is None and s2.tracks_path is None


def test_session_names_by_the_shortest_distinct_end_of_their_paths(tmp_path):
    paths = [tmp_path / "day1" / "s1", tmp_path / "day2" / "s1", tmp_path / "day2" / "s2"]
    assert session_names(paths) == ["day1/s1", "day2/s1", "s2"]
    deep = [tmp_path / "a" / "x" / "s", tmp_path / "b" / "x" / "s"]
    assert session_names(deep) == ["a/x/s", "b/x/s"]
    assert session_names([tmp_path / "only"]) == ["only"]
    with pytest.raises(InputError, match="given twice"):
        session_names([tmp_path / "s1", tmp_path / "x" / ".." / "s1"])


@pytest.mark.parametrize("suffix", [".png", ".jpg"])
def test_truncated_frame_is_refused_before_decoding(tmp_path, suffix):
    folder = _session(tmp_path / "s", ["000000" + suffix, "000001" + suffix])
    path = folder / "images" / ("000001" + suffix)
    whole = path.read_bytes()
    frames = load_session(folder).frames
    assert frames.read(1).shape == (48, 64, 3)
    path.write_bytes(whole[: len(whole) // 2])
    with pytest.raises(InputError) as err:
        frames.read(1)
    assert str(err.value) == f"{path}: truncated image (the file ends before the image does)"


def test_session_errors(tmp_path):
    with pytest.raises(InputError, match="session folder not found"):
        load_session(tmp_path / "nope")
    empty = tmp_path / "empty"
    (empty / "images").mkdir(parents=True)
    with pytest.raises(InputError, match="no frames"):
        load_session(empty)
    mixed = _session(tmp_path / "mixed", ["000000.png", "000001.png"])
    cv2.imwrite(str(mixed / "images" / "000001.png"), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(
        InputError, match=r"000001\.png: frame is 10x10, but the first frame is 64x48"
    ):
        ImageFolder.open(mixed / "images")
    nomask = _session(tmp_path / "nomask", ["000000.png", "000001.png"], ["000000.png"])
    with pytest.raises(InputError, match=r"no mask for frame\(s\) \[1\]"):
        load_session(nomask)
    (mixed / "images" / "000001.png").write_bytes(b"garbage")
    with pytest.raises(InputError, match=r"000001\.png: unreadable image"):
        load_session(mixed)


def test_prediction_csv(tmp_path):
    rows = prediction_rows(
        "s",
        np.arange(2),
        np.array([0.0, 1.0]),
        np.array([False, True]),
        np.array([[1.0, 2.0], [3.0, 4.0]]),
        np.array([0.0, np.pi / 2]),
        np.array([[0.5, 0.25], [1.0, 2.0]]),
    )
    write_predictions(tmp_path / "p.csv", rows)
    lines = (tmp_path / "p.csv").read_text().splitlines()
    assert lines[0] == ",".join(PREDICTION_COLUMNS)
    assert lines[2].split(",") == [
        "s",
        "1",
        "1.000000",
        "test",
        "3.0000",
        "4.0000",
        "90.0000",
        "1.0000",
        "2.0000",
    ]


def test_annotation_validate_image_size():
    ann = Annotation(
        frame=0,
        landmarks=(
            Landmark("a", "tissue", (1.0, 1.0), "r"),
            Landmark("b", "tissue", (2.0, 2.0), "r"),
            Landmark("tip", "tool_tip", (64.0, 1.0)),
            Landmark("s", "tool_shaft", (3.0, 3.0)),
        ),
    )
    with pytest.raises(InputError, match="'tip' at \\(64, 1\\) lies outside the 64x48 image"):
        ann.validate((64, 48))
