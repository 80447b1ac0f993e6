"""``tt-viz batch`` end to end on a LocalCluster of 2 worker processes: the same files as
``tt-viz run``, resuming, a bad session, a worker killed mid-run, Ctrl-C."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from tt_viz.batch import BatchOptions, resolve_sources, run_on
from tt_viz.cli import main
from tt_viz.synthetic import make_demonstrations, write_session
from tt_viz.viz import read_metrics, validate_recording

pytestmark = pytest.mark.slow
distributed = pytest.importorskip("distributed")
psutil = pytest.importorskip("psutil")

N_FRAMES = 30
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    root = tmp_path_factory.mktemp("batch") / "sessions"
    for s in make_demonstrations(4, n_frames=N_FRAMES, seed=3):
        write_session(s, root / s.name, layout="plain", image_format="jpg")
    return root


@pytest.fixture(scope="module")
def cluster():
    with (
        distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0"
        ) as c,
        distributed.Client(c) as client,
    ):
        yield c, client


@pytest.fixture(scope="module")
def run_out(sessions, tmp_path_factory):
    """``tt-viz run`` on the same sessions: three training, the fourth held out."""
    out = tmp_path_factory.mktemp("run")
    names = sorted(p.name for p in sessions.iterdir())
    res = CliRunner().invoke(
        main,
        [
            "run",
            *(str(sessions / n) for n in names[:3]),
            *("--test", str(sessions / names[3]), "--use-tracks", "--out", str(out), "-q"),
        ],
        catch_exceptions=False,
    )
    assert res.exit_code == 0, res.output
    return out


def _rows(path: Path) -> list[list[str]]:
    with path.open() as f:
        return list(csv.reader(f))


def _batch(sessions, cluster, out, *extra):
    names = sorted(p.name for p in sessions.iterdir())
    args = ["batch", str(sessions), "--test", names[3], "--use-tracks", "--out", str(out)]
    args += ["--scheduler", cluster[0].scheduler_address, *extra]
    return CliRunner().invoke(main, args, catch_exceptions=False)


def _same_as_run(out: Path, run_out: Path) -> None:
    assert (out / "predictions.csv").read_bytes() == (run_out / "predictions.csv").read_bytes()
    batch = json.loads((out / "metrics.json").read_text())
    block = batch.pop("batch")
    assert batch == json.loads((run_out / "metrics.json").read_text())
    assert block["failed"] == []
    rows = _rows(run_out / "predictions.csv")
    for name in batch["sessions"]:
        own = _rows(out / "sessions" / name / "predictions.csv")
        assert own == [rows[0], *(r for r in rows[1:] if r[0] == name)]


def test_the_same_files_as_run(sessions, cluster, run_out, tmp_path):
    out = tmp_path / "batch"
    res = _batch(sessions, cluster, out)
    assert res.exit_code == 0, res.output
    _same_as_run(out, run_out)
    took = next(ln for ln in res.stdout.splitlines() if ln.startswith("  time "))  # stdout
    stages = [part.split()[0] for part in took.split(None, 1)[1].split(",")]
    assert stages == ["start", "keys", "prepare", "fit", "predict", "record", "summary"]
    names = sorted(p.name for p in sessions.iterdir())
    for name in names:
        folder = out / "sessions" / name
        assert {p.name for p in folder.iterdir()} >= {
            "tracks.npz", "predictions.csv", "metrics.json", "recording.rrd", "key.json"
        }  # fmt: skip
        m = read_metrics(folder / "recording.rrd")
        assert list(m["sessions"]) == [name]
        reader = validate_recording(folder / "recording.rrd")
        entities = {str(c.entity_path) for c in reader.stream()}
        assert f"/sessions/{name}/video" in entities  # the frames, encoded
    summary = read_metrics(out / "summary.rrd")
    assert summary["batch"]["sessions"][names[3]]["status"] == "done"
    assert summary["test"] == json.loads((run_out / "metrics.json").read_text())["test"]
    assert not list(out.glob("**/.tt-viz-run.*"))
    # Again, with -q: every session current, the summary still on stdout, nothing on stderr.
    quiet = _batch(sessions, cluster, out, "-q")
    assert quiet.exit_code == 0, quiet.output
    assert quiet.stdout.splitlines()[1] == "tt-viz batch: done" and quiet.stderr == ""
    assert "skipped" in quiet.stdout


def test_resume_skips_finished_sessions(sessions, cluster, run_out, tmp_path):
    client = cluster[1]
    specs = resolve_sources([sessions], [sessions / sorted(p.name for p in sessions.iterdir())[3]])
    opts = BatchOptions(use_tracks=True)
    out = tmp_path / "batch"

    def batch(**kw):
        return run_on(client, specs, opts, out, quiet=True, echo=lambda m: None, **kw)

    first = batch()
    assert "key" not in first.tasks  # sessions new to ``out``: hashed by their prepare tasks
    assert first.tasks["prepare_computed"] == 4 and first.tasks["fit"] == 1
    assert first.tasks["record"] == 4
    again = batch()
    assert again.tasks == {"key": 4, "summary": 1}  # nothing redone
    assert {s["status"] for s in again.sessions.values()} == {"skipped"}
    _same_as_run(out, run_out)
    # A held-out session's landmarks change: only that session is prepared, predicted, recorded.
    test = specs[3].path
    shutil.copytree(test, tmp_path / "orig")
    lm = json.loads((test / "landmarks.json").read_text())
    lm["landmarks"][0]["xy"][0] += 0.5
    (test / "landmarks.json").write_text(json.dumps(lm))
    try:
        third = batch()
        assert third.tasks == {
            "key": 4, "prepare": 1, "prepare_computed": 1, "predict": 1, "predict_computed": 1,
            "record": 1, "record_computed": 1, "summary": 1,
        }  # fmt: skip
        assert third.sessions[specs[3].name]["status"] == "done"
    finally:
        shutil.copyfile(tmp_path / "orig" / "landmarks.json", test / "landmarks.json")
    forced = batch(force=True)
    assert forced.tasks["prepare_computed"] == 4 and forced.tasks["record_computed"] == 4
    _same_as_run(out, run_out)


def test_a_held_out_session_added_to_a_finished_batch(sessions, cluster, tmp_path):
    """A rerun with one more held-out session: the model and the finished sessions are reused;
    only the new one (no key yet) is prepared, predicted and recorded."""
    from tt_viz.batch import SessionSpec

    client = cluster[1]
    specs = resolve_sources([sessions], [sessions / sorted(p.name for p in sessions.iterdir())[3]])
    opts = BatchOptions(use_tracks=True)
    out = tmp_path / "batch"
    first = run_on(client, specs, opts, out, quiet=True, echo=lambda m: None)
    assert first.failed == []
    late = shutil.copytree(specs[3].path, tmp_path / "more" / "late")
    more = [*specs, SessionSpec("late", late, held_out=True)]
    again = run_on(client, more, opts, out, quiet=True, echo=lambda m: None)
    assert again.tasks == {
        "key": 4, "prepare": 1, "prepare_computed": 1, "predict": 1, "predict_computed": 1,
        "record": 1, "record_computed": 1, "summary": 1,
    }  # fmt: skip
    assert again.sessions["late"]["status"] == "done"
    assert {again.sessions[s.name]["status"] for s in specs} == {"skipped"}
    rows = _rows(out / "predictions.csv")
    late_rows = [r[1:] for r in rows[1:] if r[0] == "late"]
    twin = [r[1:] for r in rows[1:] if r[0] == specs[3].name]
    assert late_rows == twin and len(twin) == N_FRAMES  # the same frames, the same predictions


def test_a_bad_session_is_reported_and_the_others_finish(sessions, cluster, tmp_path):
    root = shutil.copytree(sessions, tmp_path / "sessions")
    names = sorted(p.name for p in root.iterdir())
    bad = root / names[1] / "landmarks.json"
    doc = json.loads(bad.read_text())
    doc["landmarks"] = [lm for lm in doc["landmarks"] if lm["role"] != "tool_tip"]
    bad.write_text(json.dumps(doc))
    out = tmp_path / "batch"
    res = _batch(root, cluster, out)
    assert res.exit_code == 1, res.output
    assert f"{names[1]:<12}  train  failed   Error: {bad}: " in res.output
    m = json.loads((out / "metrics.json").read_text())
    assert m["batch"]["failed"] == [names[1]]
    assert "exactly one 'tool_tip'" in m["batch"]["sessions"][names[1]]["error"]
    assert list(m["sessions"]) == [names[0], names[2], names[3]]
    assert not (out / "sessions" / names[1] / "key.json").exists()
    for n in (names[0], names[2], names[3]):
        assert (out / "sessions" / n / "key.json").is_file()
    assert "Traceback" not in res.output


def test_a_session_without_landmarks_fails_and_a_folder_of_neither_is_ignored(
    sessions, cluster, tmp_path
):
    """A sub-folder with frames but no landmarks.json is that session's one-line error (the
    others finish, exit 1), not a batch of one session fewer; a folder with neither frames, a
    video nor landmarks.json is listed as ignored."""
    root = shutil.copytree(sessions, tmp_path / "sessions")
    names = sorted(p.name for p in root.iterdir())
    (root / names[1] / "landmarks.json").unlink()
    (root / "zz_notes").mkdir()  # last in name order: _batch holds out the fourth folder
    out = tmp_path / "batch"
    res = _batch(root, cluster, out)
    assert res.exit_code == 1, res.output
    missing = root / names[1] / "landmarks.json"
    assert f"{names[1]:<12}  train  failed   Error: {missing}: file not found" in res.output
    assert f"ignored (no images/, video or landmarks.json): {root / 'zz_notes'}" in res.output
    m = json.loads((out / "metrics.json").read_text())
    assert m["batch"]["failed"] == [names[1]]
    assert list(m["sessions"]) == [names[0], names[2], names[3]]


def test_a_worker_killed_mid_run(sessions, cluster, run_out, tmp_path):
    """A worker process killed (SIGKILL, by its PID) while it records: its task runs again on
    another worker, and every output is there, whole and the same as ``tt-viz run``'s."""
    client = cluster[1]
    specs = resolve_sources([sessions], [sessions / sorted(p.name for p in sessions.iterdir())[3]])
    out = tmp_path / "batch"
    done: dict[str, object] = {}

    def batch():
        done["result"] = run_on(
            client, specs, BatchOptions(use_tracks=True), out, quiet=True, echo=lambda m: None
        )

    thread = threading.Thread(target=batch)
    thread.start()
    killed = None
    deadline = time.monotonic() + 120
    while killed is None and time.monotonic() < deadline and thread.is_alive():
        busy = {w: ks for w, ks in client.processing().items() if any("record-" in k for k in ks)}
        if busy:
            pids = client.run(os.getpid)
            killed = pids[next(iter(busy))]
            os.kill(killed, signal.SIGKILL)
        time.sleep(0.05)
    thread.join(timeout=180)
    assert killed is not None and not thread.is_alive()
    assert not psutil.pid_exists(killed) or psutil.Process(killed).status() == "zombie"
    result = done["result"]
    assert result.failed == []
    _same_as_run(out, run_out)
    for spec in specs:
        validate_recording(out / "sessions" / spec.name / "recording.rrd")
    client.wait_for_workers(2, timeout=60)  # the nanny brought it back


def _fold_tasks(client, specs, out) -> int:
    """The fold fits that ran as tasks of their own in a fresh batch on ``client``."""
    with distributed.get_task_stream(client) as stream:
        run_on(client, specs, BatchOptions(use_tracks=True), out, quiet=True, echo=lambda m: None)
    return sum(str(t["key"]).startswith("_fit_and_score") for t in stream.data)


def test_fold_fits_are_tasks_where_more_than_one_thread_can_run_them(sessions, cluster, tmp_path):
    specs = resolve_sources([sessions], [sessions / sorted(p.name for p in sessions.iterdir())[3]])
    assert _fold_tasks(cluster[1], specs, tmp_path / "two") > 10
    with (
        distributed.LocalCluster(
            n_workers=1, threads_per_worker=1, processes=True, dashboard_address=":0"
        ) as one,
        distributed.Client(one) as client,
    ):
        assert _fold_tasks(client, specs, tmp_path / "one") == 0  # run in the fit task itself
    a, b = (json.loads((tmp_path / d / "metrics.json").read_text()) for d in ("two", "one"))
    assert a == b


def _descendants(pid: int) -> list[int]:
    return [p.pid for p in psutil.Process(pid).children(recursive=True)]


def test_ctrl_c_leaves_no_worker(sessions, tmp_path):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    names = sorted(p.name for p in sessions.iterdir())
    proc = subprocess.Popen(
        [
            *(sys.executable, "-c", "from tt_viz.cli import main; main()", "batch", str(sessions)),
            *("--test", names[3], "--out", str(tmp_path / "o"), "--workers", "2"),
        ],
        env=env,
        stderr=subprocess.PIPE,
        text=True,
        # Started as a shell script's background job would be: SIGINT ignored, which Python keeps.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stderr), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and not any("dashboard" in ln for ln in lines):
            time.sleep(0.1)
        assert any("dashboard" in ln for ln in lines), "the batch did not start"
        time.sleep(1.0)  # the batch under way (tracking: no --use-tracks)
        everything = _descendants(proc.pid)
        assert len(everything) >= 2  # the two workers (and multiprocessing's helpers)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
        reader.join(timeout=10)
        err = "".join(lines)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode != 0
    assert "Traceback" not in err, err
    time.sleep(1.0)
    alive = [
        p for p in everything if psutil.pid_exists(p) and psutil.Process(p).status() != "zombie"
    ]
    assert alive == []


def _worker_state(
    dask_worker,
) -> tuple[dict[str, str | None], list[str], list[int], int, list[str]]:
    import cv2
    import threadpoolctl

    names = ("MALLOC_TRIM_THRESHOLD_", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")
    return (
        {k: os.environ.get(k) for k in names},
        sorted(dask_worker.periodic_callbacks),
        sorted({i["num_threads"] for i in threadpoolctl.threadpool_info()}),
        cv2.getNumThreads(),
        [m for m in ("tt_viz.batch.tasks", "tt_viz.viz.log_batch", "rerun") if m in sys.modules],
    )


@pytest.mark.parametrize("workers", [1, 2])
def test_the_local_cluster_shares_the_cores_out(workers, monkeypatch):
    """The LocalCluster's workers: the machine's cores shared out among them for the numerical
    libraries and OpenCV (the thread counts threadpoolctl and OpenCV report), glibc's own memory
    trimming, no statistical profiler, the tasks' modules imported as they started; the client's
    environment is as it was once the cluster is gone."""
    from tt_viz.batch.cluster import connect, usable_cores

    names = (
        "MALLOC_TRIM_THRESHOLD_",
        "PYTHONHASHSEED",
        "OMP_NUM_THREADS",
        "MKL_NUM_THREADS",
        "OPENCV_FOR_THREADS_NUM",
    )
    for k in (*names, "OPENBLAS_NUM_THREADS"):  # unset, as in a shell (other clusters set them)
        monkeypatch.delenv(k, raising=False)
    before = {k: os.environ.get(k) for k in names}
    threads = max(1, usable_cores() // workers)
    with connect(workers, None) as client:
        states = list(client.run(_worker_state).values())
    assert len(states) == workers
    for env, callbacks, blas, opencv, modules in states:
        assert env == {
            "MALLOC_TRIM_THRESHOLD_": None,
            "OMP_NUM_THREADS": str(threads),
            "OPENBLAS_NUM_THREADS": str(threads),
        }
        assert "heartbeat" in callbacks and "profile" not in callbacks
        assert blas == [threads]
        assert opencv == threads
        assert modules == ["tt_viz.batch.tasks", "tt_viz.viz.log_batch", "rerun"]
    assert {k: os.environ.get(k) for k in names} == before


@pytest.mark.skipif(
    not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2,
    reason="needs a CPU affinity to set and at least 2 cores",
)
def test_a_local_cluster_counts_only_the_cores_this_process_may_use(monkeypatch):
    """Pinned to one of the machine's cores (as ``taskset`` or a batch scheduler's allocation
    pins it), a batch without ``--workers`` starts one worker, its libraries on one thread: not
    one worker per core of the machine, each with the machine's cores."""
    from tt_viz.batch.cluster import connect

    for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "OPENCV_FOR_THREADS_NUM"):
        monkeypatch.delenv(k, raising=False)
    allowed = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(allowed)})
    try:
        with connect(None, None) as client:
            states = list(client.run(_worker_state).values())
    finally:
        os.sched_setaffinity(0, allowed)
    assert len(states) == 1
    env, _, blas, opencv, _ = states[0]
    assert env["OMP_NUM_THREADS"] == env["OPENBLAS_NUM_THREADS"] == "1"
    assert blas == [1] and opencv == 1


def _padded_copy(src: Path, dest: Path, left: int, top: int) -> None:
    """``src`` with every frame and mask inside a larger picture (``left`` / ``top`` pixels of
    border, 5 more right and below), as lossless PNG; landmarks and tracks unchanged."""
    import cv2

    dest.mkdir(parents=True)
    for name in ("landmarks.json", "tracks.npz"):
        shutil.copy(src / name, dest / name)
    for sub in ("images", "masks"):
        if not (src / sub).is_dir():
            continue
        (dest / sub).mkdir()
        for f in sorted((src / sub).iterdir()):
            img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
            pad = [(top, 5), (left, 5)] + [(0, 0)] * (img.ndim - 2)
            cv2.imwrite(str(dest / sub / f"{f.stem}.png"), np.pad(img, pad))


def test_a_manifest_crops_a_session_and_a_bad_crop_fails_only_its_session(
    sessions, cluster, run_out, tmp_path
):
    """A manifest row's crop cuts the session's frames and masks before anything reads them:
    a session padded by a border and cropped back gives ``tt-viz run``'s results on the
    original and the video of the original frames; a crop that leaves the frames is that
    session's one-line error, and the others finish."""
    import pickle

    from tt_viz.io.session import load_session
    from tt_viz.viz.video import encode_h264

    names = sorted(p.name for p in sessions.iterdir())
    w, h = load_session(sessions / names[1]).size
    _padded_copy(sessions / names[1], tmp_path / "padded" / names[1], left=8, top=6)
    shutil.copytree(sessions / names[2], tmp_path / "bad" / "broken")
    manifest = tmp_path / "batch.csv"
    manifest.write_text(
        "session,split,crop\n"
        f"{sessions / names[0]},train,\n"
        f'padded/{names[1]},train,"8,6,{w},{h}"\n'
        f"{sessions / names[2]},train,\n"
        f'bad/broken,train,"0,0,{w + 1},{h}"\n'
        f"{sessions / names[3]},test,\n"
    )
    out = tmp_path / "batch"
    args = ["batch", str(manifest), "--use-tracks", "--out", str(out)]
    res = CliRunner().invoke(main, [*args, "--scheduler", cluster[0].scheduler_address])
    assert res.exit_code == 1, res.output
    error = f"{tmp_path / 'bad' / 'broken' / 'images'}: crop '0,0,{w + 1},{h}' reaches"
    assert f"broken        train  failed   Error: {error}" in res.output
    assert (out / "predictions.csv").read_bytes() == (run_out / "predictions.csv").read_bytes()
    metrics = json.loads((out / "metrics.json").read_text())
    block = metrics.pop("batch")
    assert metrics == json.loads((run_out / "metrics.json").read_text())
    assert block["failed"] == ["broken"] and block["sessions"]["broken"]["error"].startswith(error)
    with open(out / "sessions" / names[1] / "prepared.pkl", "rb") as f:
        _, (_, video, _) = pickle.load(f)  # (key, (prepared, video, 3D))
    assert video == encode_h264(load_session(sessions / names[1]).iter_frames()).data


def test_sessions_with_depth_give_runs_3d_files(cluster, tmp_path):
    """Sessions with depth/ and poses_bounds.npy: batch writes run's contact.csv and contact
    metrics (per session and for the batch), and each session's recording has its camera space."""
    from tt_viz.synthetic import SceneConfig, scene_depth

    cfg = SceneConfig(width=320, height=256, n_frames=N_FRAMES)
    root = tmp_path / "depth"
    for s in make_demonstrations(3, n_frames=N_FRAMES, seed=7, config=cfg):
        write_session(s, root / s.name, layout="endonerf", depth=scene_depth(s))
    names = sorted(p.name for p in root.iterdir())
    model = ["--use-tracks", "--no-select", "--components", "3"]
    scale = ["--depth-scale", "0.01"]
    training = [str(root / n) for n in names[:2]]
    run_out, out = tmp_path / "run", tmp_path / "batch"
    run_args = ["run", *training, "--test", str(root / names[2]), *model, *scale]
    res = CliRunner().invoke(main, [*run_args, "--out", str(run_out), "-q"])
    assert res.exit_code == 0, res.output
    batch = ["batch", str(root), "--test", names[2], *model, "--out", str(out)]
    batch += ["--scheduler", cluster[0].scheduler_address]
    res = CliRunner().invoke(main, [*batch, *scale], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    _same_as_run(out, run_out)  # metrics.json's contact blocks included
    assert (out / "contact.csv").read_bytes() == (run_out / "contact.csv").read_bytes()
    assert "contact" in json.loads((out / "metrics.json").read_text())["sessions"][names[2]]
    rows = _rows(run_out / "contact.csv")
    for name in names:
        folder = out / "sessions" / name
        assert _rows(folder / "contact.csv") == [rows[0], *(r for r in rows[1:] if r[0] == name)]
        reader = validate_recording(folder / "recording.rrd")
        assert f"/sessions/{name}/camera_space/surface" in {
            str(c.entity_path) for c in reader.stream()
        }
    # Without --depth-scale the depth maps read 100x deeper: other inputs, every session redone.
    again = CliRunner().invoke(main, batch, catch_exceptions=False)
    assert again.exit_code == 0, again.output
    assert (out / "contact.csv").read_bytes() != (run_out / "contact.csv").read_bytes()
