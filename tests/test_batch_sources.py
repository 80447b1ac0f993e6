"""The batch's inputs without a cluster: sources and manifests, content keys, the sessions
table, the selection's fits through another map, and the command's one-line errors."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from tt_viz.batch import SessionSpec, read_manifest, resolve_sources
from tt_viz.batch import keys as K
from tt_viz.batch.outputs import (
    commit_session,
    is_complete,
    load_cached,
    sessions_table,
    store_cached,
)
from tt_viz.batch.sources import scan_sources
from tt_viz.cli import main
from tt_viz.io.errors import InputError
from tt_viz.io.session import load_session
from tt_viz.learn.selection import ModelSelection
from tt_viz.synthetic import make_demonstrations, session_input, write_session


@pytest.fixture(scope="module")
def scenes():
    return make_demonstrations(3, n_frames=20, seed=5)


@pytest.fixture(scope="module")
def shared(scenes, tmp_path_factory):
    root = tmp_path_factory.mktemp("batch") / "all"
    for s in scenes:
        write_session(s, root / s.name, layout="plain", image_format="jpg")
    return root


@pytest.fixture
def root(shared, tmp_path):
    """A copy of the sessions the test may change."""
    return shutil.copytree(shared, tmp_path / "all")


def test_a_folder_of_sessions_and_tests_by_name_or_path(shared, tmp_path):
    root = shared
    names = sorted(p.name for p in root.iterdir())
    specs = resolve_sources([root], [root / names[0]])
    assert [s.name for s in specs] == [names[1], names[2], names[0]]  # held out last
    assert [s.held_out for s in specs] == [False, False, True]
    by_name = resolve_sources([root], [tmp_path / "nowhere" / names[1]])
    assert [s.name for s in by_name if s.held_out] == [names[1]]
    one = resolve_sources([root / names[2]], [root / names[0]])
    assert [(s.name, s.held_out) for s in one] == [(names[2], False), (names[0], True)]


def test_manifests_csv_and_json(root, tmp_path):
    names = sorted(p.name for p in root.iterdir())
    csv = root / "batch.csv"
    csv.write_text(f"session,split,video\n{names[0]},train,\n{names[1]},test,clip.mp4\n")
    specs = read_manifest(csv)
    assert specs == [
        SessionSpec(names[0], root / names[0], False, None),
        SessionSpec(names[1], root / names[1], True, root / "clip.mp4"),
    ]
    js = root / "batch.json"
    js.write_text(json.dumps({"sessions": [{"session": names[2]}, {"session": names[0]}]}))
    assert [(s.name, s.held_out) for s in resolve_sources([js])] == [
        (names[2], False),
        (names[0], False),
    ]
    crops = root / "crops.csv"
    crops.write_text(f'session,crop\n{names[0]}, left \n{names[1]},\n{names[2]},"4,2,30,20"\n')
    assert [(s.name, s.crop, s.held_out) for s in resolve_sources([crops], [root / names[0]])] == [
        (names[1], None, False),
        (names[2], "4,2,30,20", False),
        (names[0], "left", True),  # held out by --test, its crop kept
    ]
    js.write_text(json.dumps([{"session": names[1], "crop": "right", "video": "v.mp4"}]))
    right = SessionSpec(names[1], root / names[1], False, root / "v.mp4", "right")
    assert read_manifest(js) == [right]
    bad = root / "bad.csv"
    bad.write_text(f"session,crop\n{names[0]},4,2,30,20\n")
    with pytest.raises(InputError, match=r"session 1: 5 values for 2 columns \(quote a crop:"):
        read_manifest(bad)
    bad.write_text(f"session,split,zoom\n{names[0]},train,1\n")
    with pytest.raises(InputError, match=r"unknown field\(s\) \['zoom'\]; known: \[.*'crop'\]"):
        read_manifest(bad)
    bad.write_text(f"session,split\n{names[0]},validation\n")
    with pytest.raises(InputError, match="split must be train or test"):
        read_manifest(bad)


def test_bad_sources(root, tmp_path):
    with pytest.raises(InputError, match="not a session folder"):
        resolve_sources([tmp_path / "missing"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no session folders"):
        resolve_sources([tmp_path / "empty"])
    name = next(root.iterdir()).name
    shutil.copytree(root / name, tmp_path / "other" / name)
    with pytest.raises(InputError, match=f"two sessions of one name: {name}"):
        resolve_sources([root, tmp_path / "other" / name])
    with pytest.raises(InputError, match="--test names no session"):
        resolve_sources([root], [tmp_path / "unknown"])


def test_a_session_folder_without_landmarks_is_a_session_that_fails(root, tmp_path):
    """A sub-folder with frames (or a video) but no landmarks.json is a session of the batch,
    whose preparation fails with one line naming the file (not passed over in silence); one
    with neither is listed as ignored."""
    from tt_viz.batch import BatchOptions
    from tt_viz.batch.tasks import Failure, key_task

    names = sorted(p.name for p in root.iterdir())
    (root / names[1] / "landmarks.json").unlink()
    (root / "notes").mkdir()
    (root / "notes" / "todo.txt").write_text("annotate the second session")
    (root / "clip").mkdir()
    (root / "clip" / "case.mp4").write_bytes(b"")  # a video, no landmarks.json
    found = scan_sources([root])
    assert [s.name for s in found.specs] == ["clip", *names]
    assert found.ignored == [root / "notes"]
    failed = key_task(found.specs[2], BatchOptions())
    assert failed == Failure(names[1], f"{root / names[1] / 'landmarks.json'}: file not found")
    # one such folder given as the SOURCE itself, or as --test: a session too
    assert [s.name for s in resolve_sources([root / names[1]])] == [names[1]]
    one = resolve_sources([root / names[0]], [root / names[1]])
    assert [(s.name, s.held_out) for s in one] == [(names[0], False), (names[1], True)]


def test_input_key_follows_the_bytes_of_every_file(root):
    path = sorted(root.iterdir())[0]
    s = load_session(path)
    files = K.session_files(s, use_tracks=True)
    assert len(files) == 2 * s.n_frames + 2  # frames, masks, landmarks.json, tracks.npz
    key = K.input_key(s.name, False, files, {"a": 1})
    assert K.input_key(s.name, False, files, {"a": 1}) == key
    assert K.input_key(s.name, True, files, {"a": 1}) != key  # held out
    assert K.input_key(s.name, False, files, {"a": 2}) != key  # options
    frame = files[3]
    data = bytearray(frame.read_bytes())
    data[-1] ^= 1  # one bit of one frame file
    frame.write_bytes(bytes(data))
    assert K.input_key(s.name, False, files, {"a": 1}) != key
    assert K.file_digest(frame) == __import__("hashlib").sha256(bytes(data)).hexdigest()


def test_a_crop_is_checked_on_the_frames_and_changes_the_key(root):
    """A session's crop (from its manifest row): checked as ``tt-viz track --crop`` checks it,
    one line naming the session's frames when it does not fit; part of its input key; the
    files hashed are the uncropped frames'."""
    from tt_viz.batch import BatchOptions
    from tt_viz.batch.tasks import Failure, key_task, open_session

    path = sorted(p for p in root.iterdir() if p.is_dir())[0]
    w, h = load_session(path).size
    opts = BatchOptions()
    whole = key_task(SessionSpec(path.name, path), opts)
    crop = f"0,0,{w - 1},{h}"
    cut = key_task(SessionSpec(path.name, path, crop=crop), opts)
    assert isinstance(whole, str) and isinstance(cut, str) and cut != whole
    s = open_session(SessionSpec(path.name, path, crop=crop), opts)
    assert s.size == (w - 1, h)
    assert K.session_files(s, False) == K.session_files(load_session(path), False)
    bad = key_task(SessionSpec(path.name, path, crop=f"0,0,{w + 1},{h}"), opts)
    assert bad == Failure(
        path.name,
        f"{path / 'images'}: crop '0,0,{w + 1},{h}' reaches ({w + 1}, {h}), outside the "
        f"{w}x{h} frames",
    )
    odd = key_task(SessionSpec(path.name, path, crop="middle"), opts)
    assert isinstance(odd, Failure) and "expected left, right or x,y,w,h" in odd.message


def test_session_outputs_complete_only_with_their_key(tmp_path):
    folder = tmp_path / "sessions" / "s"

    def write(tmp):
        (tmp / "a.txt").write_text("a")
        (tmp / "b.txt").write_text("b")

    files = commit_session(folder, {"output": "k1"}, write)
    assert files == ["a.txt", "b.txt"]
    assert is_complete(folder, "k1") and not is_complete(folder, "k2")
    (folder / "b.txt").unlink()
    assert not is_complete(folder, "k1")

    def fail(tmp):
        (tmp / "a.txt").write_text("new")
        raise OSError("disk full")

    with pytest.raises(OSError):
        commit_session(folder, {"output": "k3"}, fail)
    assert (folder / "a.txt").read_text() == "a"  # the old file, untouched
    assert not (folder / "key.json").exists()  # and never complete
    assert [p.name for p in folder.iterdir()] == ["a.txt"]


def test_a_cache_of_a_module_gone_is_stale(tmp_path):
    """A cache pickled by a tt-viz whose classes lived in other modules (``tt_viz.interaction``
    before ``tt_viz.learn``) reads as no cache, so the batch makes it again."""
    import pickle

    store_cached(tmp_path / "ok.pkl", "k", {"a": 1})
    assert load_cached(tmp_path / "ok.pkl", "k") == {"a": 1}
    assert load_cached(tmp_path / "ok.pkl", "other") is None
    gone = pickle.dumps(("k", ModelSelection()), protocol=pickle.HIGHEST_PROTOCOL)
    here = b"tt_viz.learn.selection"
    assert here in gone
    old = gone.replace(here, b"tt_viz.gone_.selection")  # as long: the pickle stays whole
    with pytest.raises(ImportError):
        pickle.loads(old)
    (tmp_path / "old.pkl").write_bytes(old)
    assert load_cached(tmp_path / "old.pkl", "k") is None


def test_sessions_table():
    text = sessions_table(
        {
            "a": {"split": "train", "status": "done", "test_position_px": None},
            "b": {
                "split": "test",
                "status": "done",
                "test_position_px": 3.14159,
                "test_angle_deg": 2.0,
            },
            "c": {"split": "test", "status": "failed", "error": "x|y: bad"},
        }
    )
    lines = text.splitlines()
    assert lines[4] == "| a | train | done | – | – |  |"
    assert lines[5] == "| b | test | done | 3.14 | 2.00 |  |"
    assert lines[6] == "| c | test | failed | – | – | x\\|y: bad |"


def test_selection_is_the_same_through_another_map(scenes):
    """The fold fits as jobs of any map (here in reverse order): the same table and choice."""
    from tt_viz.learn.estimator import ToolTissueModel
    from tt_viz.pipeline import prepare_session, training_demonstrations

    demos = training_demonstrations(
        [prepare_session(session_input(s), _settings()) for s in scenes]
    )
    calls = []

    def backwards(fn, jobs):
        jobs = list(jobs)
        calls.append(len(jobs))
        return list(reversed([fn(j) for j in reversed(jobs)]))

    grid = {
        "n_components": (3, 4),
        "reg_covar": (1e-3,),
        "task_frame_sets": [(("tissue",), False), (("tissue",), True)],
    }
    a = ModelSelection(**grid).fit(demos)
    b = ModelSelection(**grid).fit(demos, mapper=backwards)
    assert a.result_.to_dict() == b.result_.to_dict()
    assert a.best_params_ == b.best_params_
    assert calls == [2 * (3 + 1), 1 * (3 + 1)]  # per stage: new candidates x (3 folds + full fit)
    # The choice is the table's best, and the model it gives (with the frame sets averaged in,
    # their fits through the map as well) predicts the same through either map.
    assert a.best_params_ == {**a.result_.best.params(), "average_frames": a.result_.averaged}
    calls.clear()
    plain = ToolTissueModel(**a.best_params_).fit(demos)
    other = ToolTissueModel(**b.best_params_).fit(demos, mapper=backwards)
    assert calls == [len(a.result_.averaged)] and len(other.members_) == len(a.result_.averaged)
    for d in demos:
        p, q = plain.predict(d), other.predict(d)
        np.testing.assert_array_equal(p.xy, q.xy)
        np.testing.assert_array_equal(p.xy_covariance, q.xy_covariance)
        np.testing.assert_array_equal(p.angle, q.angle)


def _settings():
    from tt_viz.records import Settings

    return Settings()


def test_command_line_errors(shared, tmp_path):
    root = shared
    run = CliRunner().invoke
    res = run(main, ["batch", str(root), "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "Error: nothing to test" in res.output
    res = run(
        main, ["batch", str(tmp_path / "nope"), "--out", str(tmp_path / "o"), "--test-frames", "5"]
    )
    assert res.exit_code == 2
    assert res.output.strip().splitlines() == [
        f"Error: {tmp_path / 'nope'}: not a session folder, a folder of sessions or a manifest"
    ]
    res = run(
        main,
        [
            "batch",
            str(root),
            "--out",
            str(tmp_path / "o"),
            "--test-frames",
            "5",
            "--workers",
            "1",
            "--scheduler",
            "tcp://x:1",
        ],
    )
    assert res.exit_code == 2 and "--scheduler uses a running one" in res.output


def _tree(root):
    """Every path under ``root`` with its size and modification time."""
    return {
        p.relative_to(root).as_posix(): (p.stat().st_size, p.stat().st_mtime_ns)
        for p in sorted(root.rglob("*"))
    }


@pytest.mark.slow  # waits for the connection's timeout
def test_no_scheduler_at_the_address(shared, tmp_path):
    before = _tree(shared)
    res = CliRunner().invoke(
        main,
        [
            "batch",
            str(shared),
            "--out",
            str(tmp_path / "o"),
            "--test-frames",
            "5",
            "--scheduler",
            "tcp://127.0.0.1:9",
        ],
    )
    assert res.exit_code == 2
    assert res.output.startswith("Error: cannot reach the Dask scheduler at tcp://127.0.0.1:9")
    assert len(res.output.strip().splitlines()) == 1
    assert not (tmp_path / "o" / "sessions").exists()
    assert _tree(shared) == before  # the sources untouched: nothing written, moved or removed
