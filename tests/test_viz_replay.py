"""``replay`` / ``serve_web``: the web viewer bound to 127.0.0.1 only, stopped with nothing left.

Each test starts the real ``rerun --serve-web`` binary on free ports and checks, from
``/proc/net/tcp*``, that it listens on loopback only and that, after Ctrl-C / SIGTERM or leaving
the context manager, neither the ports nor any process serving the file remain.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time
import urllib.parse
import urllib.request
import warnings
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from tt_viz.viz import (
    RecordingError,
    ViewerError,
    inspect_recording,
    open_recording,
    replay,
    serve_web,
)
from tt_viz.viz.binary import rerun_binary
from tt_viz.viz.inspect import validate_recording
from tt_viz.viz.replay import WebServer, free_port, stop_process_group, web_url

pytestmark = [
    pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/net/tcp (Linux)"),
    pytest.mark.slow,  # rerun's viewer and servers started, recordings read back
]


@pytest.fixture(scope="module")
def small_rrd(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("replay") / "small.rrd"
    rec = rr.RecordingStream(application_id="tt-viz", recording_id="small")
    rec.save(path)
    rec.send_columns(
        "points",
        indexes=[rr.TimeColumn("frame", sequence=np.arange(3))],
        columns=rr.Points2D.columns(positions=np.arange(6.0).reshape(3, 2)),
    )
    rec.flush()
    rec.disconnect()
    return path


def _listeners(port: int) -> set[str]:
    """Local addresses (hex, as in /proc/net/tcp*) listening on ``port``."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        if not os.path.exists(table):
            continue
        with open(table) as f:
            next(f)
            for line in f:
                fields = line.split()
                addr, state = fields[1], fields[3]
                host, hex_port = addr.rsplit(":", 1)
                if state == "0A" and int(hex_port, 16) == port:
                    found.add(host)
    return found


def _serving(path: Path) -> list[int]:
    """PIDs of processes whose command line names ``path`` (the viewer serving it)."""
    pids = []
    needle = str(path).encode()
    for entry in os.listdir("/proc"):
        if not entry.isdigit() or int(entry) == os.getpid():
            continue
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                cmd = f.read()
        except OSError:
            continue
        if needle in cmd:
            pids.append(int(entry))
    return pids


def _wait_gone(path: Path, ports: tuple[int, ...], timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not _serving(path) and not any(_listeners(p) for p in ports):
            return
        time.sleep(0.2)
    raise AssertionError(f"still running: pids {_serving(path)}, ports {ports}")


def test_web_url_points_at_the_loopback_proxy():
    assert web_url(9090, 9876) == (
        "http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9876%2Fproxy"
    )


def test_serve_web_on_loopback_only_and_stopped_after(small_rrd):
    web, grpc = free_port(), free_port()
    with serve_web(small_rrd, web_port=web, grpc_port=grpc) as url:
        assert url == web_url(web, grpc)
        for port in (web, grpc):
            assert _listeners(port) == {"0100007F"}  # 127.0.0.1, and nothing else
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10) as resp:
            assert resp.status == 200
            assert b"<html" in resp.read(4096).lower()
        assert _serving(small_rrd)
    _wait_gone(small_rrd, (web, grpc), timeout_s=1.0)


def test_serve_web_stops_when_the_body_raises(small_rrd):
    web, grpc = free_port(), free_port()
    with (
        pytest.raises(RuntimeError, match="boom"),
        serve_web(small_rrd, web_port=web, grpc_port=grpc),
    ):
        raise RuntimeError("boom")
    _wait_gone(small_rrd, (web, grpc), timeout_s=1.0)


def test_port_in_use_is_a_clear_error(small_rrd):
    web, grpc = free_port(), free_port()
    server = WebServer(small_rrd, web_port=web, grpc_port=grpc)
    server.start()
    try:
        with (
            pytest.raises(OSError, match="already in use"),
            serve_web(small_rrd, web_port=web, grpc_port=free_port()),
        ):
            pass
    finally:
        server.close()
    assert server.proc is not None and server.proc.poll() is not None
    _wait_gone(small_rrd, (web, grpc), timeout_s=1.0)


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # what a shell does to a background job


@pytest.mark.parametrize(
    ("sig", "start"),
    [(signal.SIGINT, None), (signal.SIGTERM, None), (signal.SIGINT, _ignore_sigint)],
    ids=["ctrl-c", "sigterm", "ctrl-c-started-with-sigint-ignored"],
)
def test_replay_web_stops_cleanly_on_signal(small_rrd, sig, start):
    web, grpc = free_port(), free_port()
    code = (
        "import sys; from tt_viz.viz import replay; "
        f"sys.exit(replay({str(small_rrd)!r}, web=True, web_port={web}, grpc_port={grpc}))"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    proc = subprocess.Popen(
        [sys.executable, "-c", code],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        preexec_fn=start,
    )
    try:
        url = _first_line(proc.stdout)  # the URL alone, on stdout (the status lines: stderr)
        assert url.strip() == web_url(web, grpc), url
        assert _listeners(web) == {"0100007F"} and _listeners(grpc) == {"0100007F"}
        proc.send_signal(sig)
        assert proc.wait(timeout=20) == 0
        err = proc.stderr.read()
        assert "only; open this URL in a browser (Ctrl-C stops it):" in err and "stopping" in err
        assert "http" not in err, err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    _wait_gone(small_rrd, (web, grpc))


def test_replay_without_display_falls_back_to_web(small_rrd, monkeypatch):
    web, grpc = free_port(), free_port()
    code = (
        "import sys; from tt_viz.viz import replay; "
        f"sys.exit(replay({str(small_rrd)!r}, web_port={web}, grpc_port={grpc}))"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=env,
    )  # fmt: skip
    try:
        first = proc.stderr.readline()
        assert "no display" in first
        assert _first_line(proc.stdout).startswith("http://127.0.0.1:"), "no URL on stdout"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    _wait_gone(small_rrd, (web, grpc))


def test_replay_rejects_broken_files_before_starting(small_rrd, tmp_path):
    with pytest.raises(RecordingError, match="not found"):
        replay(tmp_path / "missing.rrd", web=True)
    truncated = tmp_path / "truncated.rrd"
    data = small_rrd.read_bytes()
    truncated.write_bytes(data[: len(data) - 40])
    with pytest.raises(RecordingError, match="truncated"):
        replay(truncated, web=True)
    text = tmp_path / "text.rrd"
    text.write_text("not a recording")
    with pytest.raises(RecordingError, match="not a rerun"):
        replay(text, web=True)
    assert not _serving(truncated) and not _serving(text)


def test_open_recording_streams_to_a_running_server(tmp_path):
    """--connect: the recording (and its blueprint) reaches a rerun server over gRPC."""
    port = free_port()
    received = tmp_path / "received.rrd"
    server = subprocess.Popen(
        [str(rerun_binary()), "--bind", "127.0.0.1", "--port", str(port), "--save", str(received)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
        # Ctrl-C must reach the saver even where this test runs as a background job (SIGINT
        # ignored, which a child inherits).
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        deadline = time.monotonic() + 30
        while not _listeners(port):
            assert time.monotonic() < deadline and server.poll() is None
            time.sleep(0.1)
        obs = open_recording(
            connect=f"rerun+http://127.0.0.1:{port}/proxy",
            save=tmp_path / "local.rrd",
            sessions=["one"],
            recording_id="streamed",
        )
        obs.rec.log("probe", rr.Points2D([[1.0, 2.0]]))
        obs.close()
        time.sleep(1.0)
        os.killpg(server.pid, signal.SIGINT)  # the saver finishes its file on Ctrl-C
        server.wait(timeout=20)
    finally:
        stop_process_group(server)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a viewer's --save writes no footer
        reader = RrdReader(received)
        assert [r.recording_id for r in reader.recordings()] == ["streamed"]
        assert len(reader.blueprints()) == 1
        entities = {c.entity_path for c in reader.stream()}
    assert {"/probe", "/run/readme"} <= entities
    # A viewer's file without a footer replays, but is not a finished tt-viz recording.
    with pytest.raises(RecordingError, match="truncated or unfinished"):
        inspect_recording(received)
    validate_recording(received, require_footer=False)


def test_spawn_without_display_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(ViewerError, match="no display"):
        open_recording(spawn=True, save=tmp_path / "x.rrd")


def _start_cli_replay(path: Path, *args: str) -> subprocess.Popen:
    """``tt-viz replay PATH --web ARGS`` in a process of its own (no display)."""
    code = "from tt_viz.cli import main; main()"
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    return subprocess.Popen(
        [sys.executable, "-c", code, "replay", str(path), "--web", *args],
        stderr=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )


def _first_line(stream, timeout_s: float = 60.0) -> str:
    """The first line of a child's pipe, or "" when none comes within ``timeout_s``."""
    ready, _, _ = select.select([stream], [], [], timeout_s)
    return stream.readline() if ready else ""


def _served_url(proc: subprocess.Popen) -> str:
    """The URL ``tt-viz replay --web`` prints, alone on its line, on stdout."""
    line = _first_line(proc.stdout)
    assert line.startswith("http://127.0.0.1:"), f"replay ended early (exit {proc.poll()})"
    return line.strip()


def test_two_replays_at_once_serve_on_free_ports(small_rrd):
    first = _start_cli_replay(small_rrd)
    second = _start_cli_replay(small_rrd)
    ports: list[tuple[int, int]] = []
    try:
        urls = [_served_url(first), _served_url(second)]
        for url in urls:
            parsed = urllib.parse.urlsplit(url)
            grpc = urllib.parse.unquote(urllib.parse.parse_qs(parsed.query)["url"][0])
            ports.append((parsed.port, urllib.parse.urlsplit(grpc).port))
        assert len({p for pair in ports for p in pair}) == 4  # four distinct ports
        for web, grpc in ports:
            assert _listeners(web) == {"0100007F"} and _listeners(grpc) == {"0100007F"}
            with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10) as resp:
                assert resp.status == 200 and b"<html" in resp.read(4096).lower()
        for proc in (first, second):
            os.kill(proc.pid, signal.SIGTERM)
            assert proc.wait(timeout=20) == 0
    finally:
        for proc in (first, second):
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    _wait_gone(small_rrd, tuple(p for pair in ports for p in pair))


def test_replay_on_a_taken_port_is_one_line_exit_2(small_rrd):
    web, grpc = free_port(), free_port()
    with serve_web(small_rrd, web_port=web, grpc_port=grpc):
        for option, port in (("--port", web), ("--grpc-port", grpc)):
            proc = _start_cli_replay(small_rrd, option, str(port))
            _, err = proc.communicate(timeout=60)
            assert proc.returncode == 2
            assert err.splitlines() == [
                f"Error: port {port} on 127.0.0.1 is already in use; choose another with "
                f"{option}, or leave {option} out for a free one"
            ]
    _wait_gone(small_rrd, (web, grpc), timeout_s=5.0)


def test_replay_of_a_broken_file_is_one_line_exit_2(tmp_path):
    text = tmp_path / "text.rrd"
    text.write_text("not a recording")
    proc = _start_cli_replay(text)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert err.splitlines() == [
        f"Error: {text}: not a rerun .rrd file (it does not start with an RRF header)"
    ]


def test_inspect_tells_a_tissue_only_recording_from_an_unfinished_run(small_rrd):
    from tt_viz.viz import format_summary
    from tt_viz.viz.inspect import recording_kind

    tissue = {"/sessions/s/video/landmarks": {}, "/sessions/s/video/regions/r0": {}}
    unfinished = {**tissue, "/sessions/s/video/tool/observed": {}}
    modelled = {**tissue, "/model/tissue/components": {}}
    assert recording_kind(tissue, None) == "tissue"
    assert recording_kind(unfinished, None) == "unfinished"
    assert recording_kind(modelled, None) == "unfinished"
    assert recording_kind(unfinished, {"train": {}}) == "run"
    summary = inspect_recording(small_rrd)  # one entity, /points: no tool, no model
    assert summary["kind"] == "tissue"
    text = format_summary(summary)
    assert text.startswith(f"{small_rrd}: a tissue-only recording (no tool, no model)\n")
    assert "metrics\n  (none: a tissue-only recording, with no tool and no model)\n" in text
    text = format_summary({**summary, "kind": "unfinished"})
    assert text.startswith(f"{small_rrd}: an unfinished run (a tool or model but no metrics")
    assert "metrics\n  (none: the run did not finish)\n" in text
