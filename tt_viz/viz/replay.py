"""Opening a saved recording: the native viewer, or the web viewer served on 127.0.0.1 only.

The viewer is the ``rerun`` binary shipped in the rerun-sdk wheel, started directly (the ``rerun``
script on a venv's PATH is a Python wrapper: killing it would leave the binary running) in its own
process group. Stopping sends SIGTERM to that group (``rerun --serve-web`` does not stop on SIGINT
within seconds), then SIGKILL if it is still there after a grace period, and waits for it, so no
process is left behind.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import webbrowser
from collections.abc import Callable, Iterator
from pathlib import Path
from types import FrameType
from urllib.parse import quote

from tt_viz.viz.binary import rerun_binary
from tt_viz.viz.inspect import validate_recording

LOOPBACK = "127.0.0.1"


class ViewerError(RuntimeError):
    """A viewer cannot be started here (e.g. no display for a native window)."""


class PortInUseError(OSError):
    """A port asked for is taken; ``option`` names the setting that chose it."""

    def __init__(self, port: int, option: str) -> None:
        super().__init__(f"port {port} on {LOOPBACK} is already in use; choose another")
        self.port = port
        self.option = option


class _LostPort(Exception):
    """The server could not bind a port that was free when chosen."""


STOP_GRACE_S = 10.0


def web_url(web_port: int, grpc_port: int, host: str = LOOPBACK) -> str:
    """The web viewer's address with the recording's gRPC proxy as its ``url`` parameter."""
    proxy = quote(f"rerun+http://{host}:{grpc_port}/proxy", safe="")
    return f"http://{host}:{web_port}/?url={proxy}"


def has_display() -> bool:
    """Whether a native window can open (X11 / Wayland on Linux; always on macOS / Windows)."""
    if sys.platform.startswith("linux"):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((LOOPBACK, port))
        except OSError:
            return False
    return True


def _port_open(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.5)
        return s.connect_ex((LOOPBACK, port)) == 0


def free_port() -> int:
    """A port on 127.0.0.1 that is free right now (for tests)."""
    return free_ports(None)[0]


def free_ports(*ports: int | None) -> tuple[int, ...]:
    """``ports`` with each None replaced by a distinct port that is free on 127.0.0.1 now (the
    system's choice: bound to port 0, then released)."""
    with contextlib.ExitStack() as stack:
        out = []
        for port in ports:
            if port is None:
                s = stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_STREAM))
                s.bind((LOOPBACK, 0))  # held until all are chosen, so no two are the same
                port = int(s.getsockname()[1])
            out.append(port)
    return tuple(out)


def stop_process_group(proc: subprocess.Popen, grace_s: float = STOP_GRACE_S) -> int:
    """SIGTERM the process's group (it leads one), SIGKILL after ``grace_s``; wait; return code."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    # Anything the viewer started in its group goes with it.
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    return int(proc.returncode)


class WebServer:
    """``rerun --serve-web --bind 127.0.0.1`` on a file, as a child process group.

    ``web_port`` / ``grpc_port`` None: free ports, picked at :meth:`start` (and picked again if
    another process takes one first). Use :func:`serve_web` (a context manager) unless the
    process itself is needed.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        web_port: int | None = None,
        grpc_port: int | None = None,
        startup_timeout_s: float = 60.0,
    ) -> None:
        self.path = Path(path)
        self.fixed = (web_port, grpc_port)
        self.web_port = web_port or 0
        self.grpc_port = grpc_port or 0
        self.startup_timeout_s = startup_timeout_s
        self.proc: subprocess.Popen | None = None
        self._log = tempfile.TemporaryFile(mode="w+b")

    @property
    def url(self) -> str:
        return web_url(self.web_port, self.grpc_port)

    def start(self, attempts: int = 3) -> str:
        """Start the server and wait until both ports accept connections; return the URL.

        Raises
        ------
        RecordingError
            If the file is not a readable recording.
        PortInUseError
            If a port given is taken.
        OSError
            If the server does not come up.
        """
        validate_recording(self.path, require_footer=False)
        for attempt in range(attempts):
            web, grpc = self.fixed
            for port, option in ((web, "--port"), (grpc, "--grpc-port")):
                if port is not None and not _port_free(port):
                    raise PortInUseError(port, option)
            self.web_port, self.grpc_port = free_ports(web, grpc)
            try:
                self._start_once()
                return self.url
            except _LostPort:
                # Another process took a port between the choice and the bind: choose again.
                if attempt == attempts - 1 or None not in self.fixed:
                    raise OSError(
                        f"rerun --serve-web could not bind ports {self.web_port} and "
                        f"{self.grpc_port} on {LOOPBACK}"
                    ) from None
        raise AssertionError("unreachable")

    def _start_once(self) -> None:
        cmd = [
            str(rerun_binary()),
            "--serve-web",
            "--bind",
            LOOPBACK,
            "--web-viewer-port",
            str(self.web_port),
            "--port",
            str(self.grpc_port),
            str(self.path),
        ]
        self._log.seek(0)
        self._log.truncate()
        self.proc = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        deadline = time.monotonic() + self.startup_timeout_s
        while not (_port_open(self.web_port) and _port_open(self.grpc_port)):
            if self.proc.poll() is not None:
                out = self.output()
                self.stop()
                if "in use" in out.lower():
                    raise _LostPort
                raise OSError(f"rerun --serve-web exited with code {self.proc.returncode}:\n{out}")
            if time.monotonic() > deadline:
                out = self.output()
                self.stop()
                raise OSError(
                    f"rerun --serve-web did not start in {self.startup_timeout_s:g} s:\n{out}"
                )
            time.sleep(0.2)

    def output(self, tail: int = 20) -> str:
        """The server's last output lines."""
        self._log.flush()
        self._log.seek(0)
        lines = self._log.read().decode(errors="replace").splitlines()
        self._log.seek(0, os.SEEK_END)
        return "\n".join(lines[-tail:])

    def stop(self) -> None:
        """Stop the server's process group (idempotent)."""
        if self.proc is not None:
            stop_process_group(self.proc)

    def close(self) -> None:
        self.stop()
        self._log.close()


@contextlib.contextmanager
def serve_web(
    path: str | Path,
    *,
    web_port: int | None = None,
    grpc_port: int | None = None,
    startup_timeout_s: float = 60.0,
) -> Iterator[str]:
    """Serve the web viewer on 127.0.0.1 with ``path`` loaded (on free ports where a port is
    None); yield its URL; always stop it."""
    server = WebServer(
        path, web_port=web_port, grpc_port=grpc_port, startup_timeout_s=startup_timeout_s
    )
    try:
        yield server.start()
    finally:
        server.close()


class _Terminated(Exception):
    """SIGTERM received."""


def _on_sigterm(signum: int, frame: FrameType | None) -> None:
    raise _Terminated


def _echo_stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _echo_stdout(message: str) -> None:
    print(message, flush=True)


def replay(
    path: str | Path,
    *,
    web: bool = False,
    web_port: int | None = None,
    grpc_port: int | None = None,
    open_browser: bool = False,
    echo: Callable[[str], None] = _echo_stderr,
    show_url: Callable[[str], None] = _echo_stdout,
) -> int:
    """Open a saved recording: the native viewer if a display exists, else (or with ``web``) the
    web viewer on 127.0.0.1 (``web_port`` / ``grpc_port`` None: free ports), until the viewer
    exits or Ctrl-C / SIGTERM stops it. The native viewer is always a new one, its own server on
    127.0.0.1 (port 9876, or a free one when that is taken). Status lines go to ``echo``
    (stderr), the web viewer's URL, alone on its line, to ``show_url`` (stdout).

    Returns the viewer's exit code (0 when stopped by Ctrl-C / SIGTERM).

    Raises
    ------
    RecordingError
        For a missing, truncated or non-rrd file (checked before anything starts).
    PortInUseError
        If a port given is taken.
    OSError
        If the viewer does not start.
    """
    p = Path(path)
    validate_recording(p, require_footer=False)
    previous = None
    previous_int = None
    if _in_main_thread():
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
        # A process started in the background by a shell script inherits SIGINT ignored; Ctrl-C
        # and `kill -INT` must still stop the viewer.
        previous_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    proc: subprocess.Popen | None = None
    server: WebServer | None = None
    try:
        if not web and has_display():
            echo(f"opening {p} in the rerun viewer (close its window or press Ctrl-C to stop)")
            proc = subprocess.Popen(
                [str(rerun_binary()), "--bind", LOOPBACK, "--new", str(p)],
                stdin=subprocess.DEVNULL,
                start_new_session=True,
            )
        else:
            if not web:
                echo("no display found: serving the web viewer instead")
            server = WebServer(p, web_port=web_port, grpc_port=grpc_port)
            url = server.start()
            proc = server.proc
            echo(f"serving {p} on {LOOPBACK} only; open this URL in a browser (Ctrl-C stops it):")
            show_url(url)
            if open_browser:
                webbrowser.open(url)
        assert proc is not None
        return int(proc.wait())
    except (KeyboardInterrupt, _Terminated):
        echo("stopping the viewer")
        return 0
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, signal.SIG_IGN)  # no second interrupt mid-cleanup
        if server is not None:
            server.close()
        elif proc is not None:
            stop_process_group(proc)
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        if previous_int is not None:
            signal.signal(signal.SIGINT, previous_int)


def _in_main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


__all__ = [
    "LOOPBACK",
    "PortInUseError",
    "ViewerError",
    "WebServer",
    "free_port",
    "free_ports",
    "has_display",
    "replay",
    "serve_web",
    "stop_process_group",
    "web_url",
]
