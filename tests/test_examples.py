"""The example scripts run as a user would run them, from a fresh clone, and say what they did.

Each runs from a copy of the repository's tracked ``tt_viz/`` and ``examples/`` in a temporary
folder with nothing beside it (no ``../shared``), importing that copy of the package: what a clone
of the repository holds is all an example may need.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples"
# Every example script, each run by a test below.
RUN = (
    "endonerf_session.py",
    "import_locotrack.py",
    "library_on_arrays.py",
    "make_synthetic_sessions.py",
    "real_clip.py",
    "real_texture_sequences.py",
    "video_file.py",
)


pytestmark = pytest.mark.slow  # the example scripts, each run as a user would run it


def _tracked(folder: str) -> list[str]:
    """The files git tracks under ``folder`` (every file there when this is not a checkout)."""
    try:
        out = subprocess.run(
            ["git", "-C", str(REPO), "ls-files", "-z", "--", folder],
            capture_output=True,
            check=True,
            timeout=60,
        ).stdout
    except (OSError, subprocess.SubprocessError):
        out = b""
    names = [n for n in out.decode().split("\0") if n]
    if names:
        return names
    return [
        p.relative_to(REPO).as_posix()
        for p in (REPO / folder).rglob("*")
        if p.is_file() and "__pycache__" not in p.parts
    ]


@pytest.fixture(scope="module")
def clone(tmp_path_factory) -> Path:
    """A copy of the tracked ``tt_viz/`` and ``examples/`` with no ``../shared`` beside it."""
    root = tmp_path_factory.mktemp("fresh") / "tt-viz"
    for rel in _tracked("tt_viz") + _tracked("examples"):
        if (REPO / rel).is_file():  # a tracked file deleted in the work tree is not copied
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / rel, root / rel)
    assert not (root.parent / "shared").exists()
    proc = subprocess.run(
        [sys.executable, "-c", "import tt_viz; print(tt_viz.__file__)"],
        cwd=root.parent,
        capture_output=True,
        text=True,
        timeout=120,
        env=_env(root),
    )
    assert Path(proc.stdout.strip()) == root / "tt_viz" / "__init__.py", proc.stderr
    return root


def _env(root: Path, **extra: str) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(root), **extra}


def test_every_example_is_run_here():
    assert sorted(p.name for p in EXAMPLES.glob("*.py")) == sorted(RUN)


def _run(clone: Path, script: str, *args: str, cwd: Path) -> str:
    """Run an example of the clone in ``cwd`` with a temporary folder of its own, which it must
    leave empty."""
    assert script in RUN
    tmp = cwd.parent / f"{cwd.name}.tmpdir"
    tmp.mkdir()
    proc = subprocess.run(
        [sys.executable, str(clone / "examples" / script), *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=600,
        env=_env(clone, TMPDIR=str(tmp)),
    )
    assert proc.returncode == 0, proc.stderr
    assert not list(tmp.iterdir()), f"{script} left {list(tmp.iterdir())} in its temporary folder"
    tmp.rmdir()
    return proc.stdout


def _number_after(text: str, marker: str) -> float:
    return float(text.split(marker, 1)[1].split()[0])


def test_library_on_arrays(clone, tmp_path):
    out = _run(clone, "library_on_arrays.py", cwd=tmp_path)
    test_line = next(ln for ln in out.splitlines() if "(test )" in ln)
    assert _number_after(test_line, "position") < 3.0
    assert not list(tmp_path.iterdir())  # no files, no recording


def test_endonerf_session(clone, tmp_path):
    out = _run(clone, "endonerf_session.py", "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert "test: 60 frames" in out
    assert (tmp_path / "out" / "recording.rrd").stat().st_size > 100_000
    # The synthetic sessions it made are under the folder named, and nothing is elsewhere.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert len([p for p in (tmp_path / "out" / "sessions").iterdir() if p.is_dir()]) == 3


def test_import_locotrack(clone, tmp_path):
    from tt_viz.io import read_tracks

    out = _run(clone, "import_locotrack.py", "--out", str(tmp_path), cwd=tmp_path)
    tracks = read_tracks(tmp_path / "tracks.npz")
    assert tracks.xy.shape[:2] == (40, 35)
    assert _number_after(out, "against the ground truth: median") < 0.5
    assert "visibility agrees 100.0%" in out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["locotrack_output.npz", "tracks.npz"]


def test_video_file(clone, tmp_path):
    out = _run(clone, "video_file.py", cwd=tmp_path)  # its session folder is removed at the end
    assert _number_after(out, "median error") < 1.0
    assert not list(tmp_path.iterdir())
    # The real clip shipped in tt_viz/data: its part always runs.
    assert "real clip (10 frames, left eye 1280x1024)" in out
    assert _number_after(out, "forward-backward error median") < 0.5


@pytest.mark.parametrize("n", [1, 2])
def test_make_synthetic_sessions(clone, tmp_path, n):
    """It writes where --out says (nothing in the working folder), as many sessions as asked,
    one line each, then the command that runs them."""
    out = _run(
        clone,
        "make_synthetic_sessions.py",
        *("--out", str(tmp_path / "s"), "--sessions", str(n), "--n-frames", "12"),
        cwd=tmp_path,
    )
    written = [tmp_path / "s" / f"synthetic_{i:02d}" for i in range(n)]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s"]
    assert sorted((tmp_path / "s").iterdir()) == written
    for p in written:
        assert (p / "landmarks.json").is_file() and (p / "tracks.npz").is_file()
        assert len(list((p / "images").iterdir())) == 12
    lines = out.splitlines()
    assert len(lines) == n + 1  # one line per session, then what to run
    if n == 1:
        assert lines[-1] == f"try: tt-viz run {written[0]} --test-frames 2"
    else:
        assert lines[-1] == f"try: tt-viz run {written[0]} --test {written[1]}"


def test_real_clip_recording(clone, tmp_path):
    from tt_viz.viz import inspect_recording

    out = _run(clone, "real_clip.py", "--out", str(tmp_path / "real.rrd"), cwd=tmp_path)
    assert "10 frames, 45 points in 3 regions" in out
    summary = inspect_recording(tmp_path / "real.rrd")
    entities = summary["entities"]
    video = entities["/sessions/surgt_in_vivo/video"]
    assert "VideoStream" in video["archetypes"] and video["rows"] == 10
    assert entities["/sessions/surgt_in_vivo/video/regions/auto_2"]["rows"] == 10
    # A finished tissue-only recording, not an unfinished run.
    assert summary["kind"] == "tissue" and summary["metrics"] is None
    proc = subprocess.run(
        [sys.executable, "-m", "tt_viz", "inspect", str(tmp_path / "real.rrd")],
        capture_output=True,
        text=True,
        timeout=120,
        env=_env(clone),
    )
    assert proc.returncode == 0, proc.stderr
    assert "(none: a tissue-only recording, with no tool and no model)" in proc.stdout
    assert "did not finish" not in proc.stdout


def test_real_texture_sequences(clone, tmp_path):
    from tt_viz.io import read_tracks
    from tt_viz.io.session import load_session

    out = _run(
        clone,
        "real_texture_sequences.py",
        "--out",
        str(tmp_path / "seq"),
        "--frames",
        "6",
        "--names",
        "motion",
        "tool",
        cwd=tmp_path,
    )
    assert "made 2 sequences" in out
    assert sorted(p.name for p in (tmp_path / "seq").iterdir()) == ["motion", "tool"]
    tracks = read_tracks(tmp_path / "seq" / "motion" / "tracks.npz")
    assert tracks.xy.shape == (6, 30, 2) and tracks.visible.all()
    assert len(list((tmp_path / "seq" / "motion" / "images").iterdir())) == 6
    assert not (tmp_path / "seq" / "motion" / "landmarks.json").exists()
    session = load_session(tmp_path / "seq" / "tool")  # a tool: a complete session folder
    assert session.frames.n_frames == 6
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seq"]  # nothing else left behind
