"""STIR and TAP-Vid label readers on files written here, and the arrays-only unpickler."""

from __future__ import annotations

import json
import os
import pickle
import re
from pathlib import Path

import numpy as np
import pytest

from tt_viz.io.errors import InputError
from tt_viz.io.labels import read_stir_labels, read_tapvid_labels

SEQ = "/workspace/data/11/left/seq26"


def _write_json(path: Path, obj: object) -> Path:
    path.write_text(json.dumps(obj))
    return path


@pytest.fixture
def stir_files(tmp_path):
    start = {SEQ: [[403.0, 906.0], [333.5, 979.0]], "/workspace/data/22/left/seq12": [[1, 2]]}
    end = {SEQ: [[410.0, 900.0], [330.0, 985.0], [700.0, 600.0]]}
    end["/workspace/data/22/left/seq12"] = [[3, 4]]
    return (
        _write_json(tmp_path / "gt_positions_start_all_test.json", start),
        _write_json(tmp_path / "gt_positions_end_all_test.json", end),
    )


def test_stir_start_and_end_files(stir_files):
    start, end = stir_files
    lab = read_stir_labels([start, end], n_frames=30, sequence="seq26")
    assert lab.sequence == SEQ and not lab.paired and lab.size is None
    np.testing.assert_array_equal(lab.frames, [0, 29])
    assert lab.xy.shape == (2, 3, 2)
    np.testing.assert_array_equal(lab.visible, [[True, True, False], [True, True, True]])
    np.testing.assert_allclose(lab.xy[0, :2], [[403.0, 906.0], [333.5, 979.0]])
    assert np.isnan(lab.xy[0, 2]).all()
    np.testing.assert_allclose(lab.xy[1, 2], [700.0, 600.0])


def test_stir_end_file_found_beside_the_start_file_and_order_by_name(stir_files):
    start, end = stir_files
    a = read_stir_labels(start, n_frames=5, sequence="11/left/seq26")
    b = read_stir_labels([end, start], n_frames=5, sequence=SEQ)  # names say which is which
    np.testing.assert_array_equal(a.xy, b.xy)
    assert a.visible[0].sum() == 2


def test_stir_single_sequence_needs_no_name(tmp_path):
    s = _write_json(tmp_path / "s.json", {"seqA": [[1.0, 2.0]]})
    e = _write_json(tmp_path / "e.json", {"seqA": [[1.5, 2.5]]})
    lab = read_stir_labels([s, e], n_frames=3)
    assert lab.sequence == "seqA" and lab.xy.shape == (2, 1, 2)


def _stir_error(files, **kw) -> str:
    with pytest.raises(InputError) as info:
        read_stir_labels(files, **({"n_frames": 10} | kw))
    msg = str(info.value)
    assert "\n" not in msg
    return msg


def test_stir_bad_inputs_name_the_file(tmp_path, stir_files):
    start, end = stir_files
    assert re.match(rf"{re.escape(str(start))}: holds 2 sequences", _stir_error([start, end]))
    assert "no sequence 'seq99'" in _stir_error([start, end], sequence="seq99")
    missing = tmp_path / "nope_end.json"
    assert _stir_error([start, missing], sequence="seq26") == f"{missing}: file not found"
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert _stir_error([bad, end]).startswith(f"{bad}: not valid JSON")
    lst = _write_json(tmp_path / "list.json", [[1, 2]])
    assert _stir_error([lst, end]).startswith(f"{lst}: expected a JSON object")
    empty = _write_json(tmp_path / "empty_end.json", {SEQ: []})
    assert (
        _stir_error([start, empty], sequence="seq26") == f"{empty}: sequence {SEQ!r} has no points"
    )
    three = _write_json(tmp_path / "three.json", {SEQ: [[1, 2, 3]]})
    assert "list of [x, y] points" in _stir_error([three, end], sequence="seq26")
    nan = _write_json(tmp_path / "nan.json", {SEQ: [[1, "x"]]})
    assert "not a list of [x, y] points" in _stir_error([nan, end], sequence="seq26")
    other = _write_json(tmp_path / "other_end.json", {"seqB": [[1, 2]]})
    assert _stir_error([start, other], sequence="seq26").startswith(f"{other}: no sequence")
    lone = _write_json(tmp_path / "labels.json", {SEQ: [[1, 2]]})
    assert _stir_error(lone).startswith(f"{lone}: give the end-points file too")
    assert "at least 2 frames" in _stir_error([start, end], n_frames=1)


# ---------------------------------------------------------------------------- TAP-Vid

T, N, W, H = 5, 3, 40, 20


def _video(i: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(i)
    occluded = np.zeros((N, T), bool)
    occluded[1, 2:] = True
    return {
        "video": np.zeros((T, H, W, 3), np.uint8),
        "points": rng.uniform(0, 1, (N, T, 2)).astype(np.float32),
        "occluded": occluded,
    }


def _pickle(path: Path, obj: object, protocol: int = pickle.HIGHEST_PROTOCOL) -> Path:
    with path.open("wb") as fh:
        pickle.dump(obj, fh, protocol=protocol)
    return path


def _check_scaled(lab, video, size=(W, H)):
    assert lab.paired and lab.size == size
    np.testing.assert_array_equal(lab.frames, np.arange(T))
    expected = video["points"].astype(np.float64).transpose(1, 0, 2) * np.array(size)
    np.testing.assert_allclose(lab.xy, expected)
    np.testing.assert_array_equal(lab.visible, ~video["occluded"].T)


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_tapvid_pickle_dict_of_videos(tmp_path, protocol):
    videos = {"bear": _video(0), "car": _video(1)}
    path = _pickle(tmp_path / "tapvid_davis.pkl", videos, protocol)
    lab = read_tapvid_labels(path, sequence="car")
    assert lab.sequence == "car"
    _check_scaled(lab, videos["car"])


def test_tapvid_pickle_list_single_and_size_option(tmp_path):
    v = _video(2)
    lab = read_tapvid_labels(_pickle(tmp_path / "one.pkl", [v]))
    assert lab.sequence == "0"
    _check_scaled(lab, v)
    single = {k: v[k] for k in ("points", "occluded")}
    lab = read_tapvid_labels(_pickle(tmp_path / "single.pkl", single), size=(640, 512))
    _check_scaled(lab, v, size=(640, 512))


def test_tapvid_pickle_written_by_numpy_1(tmp_path):
    # numpy 1 names numpy.core.multiarray; numpy 2 reads it as numpy._core.
    raw = pickle.dumps(_video(3), protocol=2)
    raw = raw.replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
    path = tmp_path / "old.pkl"
    path.write_bytes(raw)
    _check_scaled(read_tapvid_labels(path), _video(3))


def test_tapvid_kinetics_style_encoded_frames(tmp_path):
    import cv2

    ok, jpg = cv2.imencode(".jpg", np.zeros((H, W, 3), np.uint8))
    assert ok
    v = _video(4)
    v["video"] = [jpg.tobytes()] * T
    _check_scaled(
        read_tapvid_labels(_pickle(tmp_path / "kinetics.pkl", [v, _video(5)]), sequence="0"), v
    )


def test_tapvid_npz(tmp_path):
    v = _video(6)
    np.savez(tmp_path / "labels.npz", **v)
    _check_scaled(read_tapvid_labels(tmp_path / "labels.npz"), v)
    np.savez(tmp_path / "nov.npz", points=v["points"], occluded=v["occluded"].astype(np.uint8))
    _check_scaled(read_tapvid_labels(tmp_path / "nov.npz", size=(W, H)), v)


class _Evil:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_malicious_pickle_is_refused_and_nothing_runs(tmp_path):
    marker = tmp_path / "ran"
    for i, payload in enumerate([_Evil(marker), {"points": _Evil(marker), "occluded": 1}]):
        path = _pickle(tmp_path / f"evil{i}.pkl", payload)
        with pytest.raises(InputError, match=r"refused to load (posix|nt|os)\.system") as info:
            read_tapvid_labels(path)
        assert str(info.value).startswith(f"{path}: ")
    # A protocol-0 pickle naming a global by text.
    path = tmp_path / "evil_text.pkl"
    path.write_bytes(b"cbuiltins\neval\n(S'1+1'\ntR.")
    with pytest.raises(InputError, match=r"refused to load builtins\.eval"):
        read_tapvid_labels(path)
    assert not marker.exists()


def _tapvid_error(path, **kw) -> str:
    with pytest.raises(InputError) as info:
        read_tapvid_labels(path, **kw)
    msg = str(info.value)
    assert msg.startswith(f"{path}: ") and "\n" not in msg
    return msg


def test_tapvid_bad_inputs_name_the_file(tmp_path):
    assert "file not found" in _tapvid_error(tmp_path / "missing.pkl")
    junk = tmp_path / "junk.pkl"
    junk.write_bytes(b"\x80\x05not a pickle")
    assert "pickle" in _tapvid_error(junk)
    zjunk = tmp_path / "junk.npz"
    zjunk.write_bytes(b"PK\x03\x04garbage")
    assert "not a readable .npz" in _tapvid_error(zjunk)
    two = _pickle(tmp_path / "two.pkl", {"a": _video(0), "b": _video(1)})
    assert "holds 2 sequences; pick one with --sequence" in _tapvid_error(two)
    assert "no sequence 'c'" in _tapvid_error(two, sequence="c")
    v = _video(0)
    no_occ = _pickle(tmp_path / "no_occ.pkl", {"points": v["points"], "video": v["video"]})
    assert "missing ['occluded']" in _tapvid_error(no_occ)
    shape = _pickle(tmp_path / "shape.pkl", v | {"points": v["points"][..., 0]})
    assert "'points' must have shape (N, T, 2)" in _tapvid_error(shape)
    occ = _pickle(tmp_path / "occ.pkl", v | {"occluded": v["occluded"][:, :2]})
    assert "'occluded' must have shape (3, 5)" in _tapvid_error(occ)
    occ2 = _pickle(tmp_path / "occ2.pkl", v | {"occluded": np.full((N, T), 0.5)})
    assert "boolean" in _tapvid_error(occ2)
    nan = v["points"].copy()
    nan[0, 0] = np.nan
    assert "non-finite" in _tapvid_error(_pickle(tmp_path / "nan.pkl", v | {"points": nan}))
    px = _pickle(tmp_path / "px.pkl", v | {"points": v["points"] * 256})
    assert "normalised to [0, 1]" in _tapvid_error(px)
    nosize = _pickle(tmp_path / "nosize.pkl", {"points": v["points"], "occluded": v["occluded"]})
    assert "give the frame size (--size WxH)" in _tapvid_error(nosize)
    short = _pickle(tmp_path / "short.pkl", v | {"video": v["video"][:2]})
    assert "'video' has 2 frames" in _tapvid_error(short)
    assert "expected a dict" in _tapvid_error(_pickle(tmp_path / "num.pkl", 3))
