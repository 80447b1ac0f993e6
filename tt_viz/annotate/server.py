"""The annotation page's HTTP server: the standard library's, on 127.0.0.1 only.

Routes: ``GET /`` (the page), ``GET /static/<asset>`` (the package's own files, by name from a
fixed list), ``GET /api/session``, ``GET /api/frame/<k>.png``, ``GET /api/mask/<k>.png`` (frames
by integer index only), ``POST /api/validate``, ``/api/save`` and ``/api/preview`` (a JSON object
of at most :data:`MAX_BODY` bytes).

Refused: a ``Host`` other than ``127.0.0.1:PORT`` / ``localhost:PORT`` and an ``Origin`` other
than the same (403, so that no other page in the browser and no rebound DNS name can read
frames or write landmarks); a cross-site ``Sec-Fetch-Site`` (403); a body that is not
``application/json`` (415), has no length (411), is over the limit (413) or is not a JSON object
(400); an annotation ``tt-viz run`` would refuse (422, with run's message; nothing written).
Any other failure is a 500 with a one-line message.
"""

from __future__ import annotations

import json
import re
import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

from tt_viz.annotate.workspace import (
    MAX_PREVIEW_FRAMES,
    Workspace,
    check_document,
    check_moved,
    frame_png,
    load_existing,
    mask_png,
    other_frame_warning,
    preview_tracks,
    save_document,
)
from tt_viz.io.errors import InputError

__all__ = [
    "ASSETS",
    "MAX_BODY",
    "STATIC",
    "AnnotationServer",
    "Refused",
    "running",
    "serve",
]


MAX_BODY = 1 << 20
"""Largest request body accepted, bytes (1 MiB: some ten thousand landmarks)."""
STATIC = Path(__file__).resolve().parent / "static"
ASSETS = {
    "index.html": "text/html; charset=utf-8",
    "app.js": "text/javascript; charset=utf-8",
    "style.css": "text/css; charset=utf-8",
}
_FRAME = re.compile(r"/api/(frame|mask)/(\d{1,9})\.png")
_HEADERS = {
    "Cache-Control": "no-store",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cross-Origin-Resource-Policy": "same-origin",
    "Content-Security-Policy": "default-src 'self'; img-src 'self' blob:; "
    "frame-ancestors 'none'; form-action 'none'; base-uri 'none'",
    "X-Frame-Options": "DENY",
}


class Refused(Exception):
    """A request answered with ``status`` and a one-line ``message``."""

    def __init__(self, status: HTTPStatus, message: str) -> None:
        super().__init__(message)
        self.status = status


def _asset(name: str) -> bytes:
    """A static asset of the package by name (only :data:`ASSETS`; never a symlink)."""
    path = STATIC / name
    if name not in ASSETS or path.is_symlink() or not path.is_file():
        raise Refused(HTTPStatus.NOT_FOUND, f"no asset {name!r}")
    return path.read_bytes()


def _strict_json(text: str) -> object:
    def refuse(name: str) -> object:
        raise ValueError(f"{name} is not JSON")

    return json.loads(text, parse_constant=refuse)


class _Handler(BaseHTTPRequestHandler):
    server: AnnotationServer
    timeout = 20  # seconds a client may take to send its request
    server_version = "tt-viz-annotate"
    sys_version = ""

    def log_message(self, format: str, *args: object) -> None:
        pass

    # ------------------------------------------------------------------ answers

    def _send(self, status: HTTPStatus, body: bytes, ctype: str) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        for k, v in _HEADERS.items():
            self.send_header(k, v)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, obj: object, status: HTTPStatus = HTTPStatus.OK) -> None:
        self._send(status, json.dumps(obj).encode(), "application/json")

    def _refuse(self, err: Refused) -> None:
        self.close_connection = True
        self._json({"error": str(err)}, err.status)

    # ------------------------------------------------------------------ checks

    def _check_origin(self) -> None:
        own = self.server.own_hosts
        if self.headers.get("Host", "") not in own:
            raise Refused(HTTPStatus.FORBIDDEN, "this server answers only to its own address")
        origin = self.headers.get("Origin")
        if origin is not None and origin not in {f"http://{h}" for h in own}:
            raise Refused(HTTPStatus.FORBIDDEN, f"requests from {origin} are not accepted")
        site = self.headers.get("Sec-Fetch-Site")
        if site is not None and site not in ("same-origin", "none"):
            raise Refused(HTTPStatus.FORBIDDEN, f"{site} requests are not accepted")

    def _body(self) -> dict:
        ctype = self.headers.get("Content-Type", "").split(";")[0].strip().lower()
        if ctype != "application/json":
            raise Refused(HTTPStatus.UNSUPPORTED_MEDIA_TYPE, "the body must be application/json")
        if "Transfer-Encoding" in self.headers:
            raise Refused(HTTPStatus.LENGTH_REQUIRED, "send the body with a Content-Length")
        length = self.headers.get("Content-Length")
        if length is None:
            raise Refused(HTTPStatus.LENGTH_REQUIRED, "send the body with a Content-Length")
        if not length.isdigit():
            raise Refused(HTTPStatus.BAD_REQUEST, "malformed Content-Length")
        if int(length) > MAX_BODY:
            self._drain(int(length))
            raise Refused(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, f"body over {MAX_BODY} bytes")
        raw = self.rfile.read(int(length))
        try:
            doc = _strict_json(raw.decode("utf-8"))
        except (UnicodeDecodeError, ValueError) as err:
            raise Refused(HTTPStatus.BAD_REQUEST, f"malformed JSON ({err})") from None
        if not isinstance(doc, dict):
            raise Refused(HTTPStatus.BAD_REQUEST, "the body must be a JSON object")
        return doc

    def _drain(self, length: int) -> None:
        """Read and drop a refused body (up to 8 MiB) so that the client sees the answer
        rather than a reset connection."""
        left = min(length, 8 * MAX_BODY)
        try:
            while left > 0 and (chunk := self.rfile.read(min(left, 1 << 16))):
                left -= len(chunk)
        except OSError:
            pass

    # ------------------------------------------------------------------ routes

    def do_GET(self) -> None:
        self._answer(lambda: self._get(self.path.split("?", 1)[0]))

    do_HEAD = do_GET

    def do_POST(self) -> None:
        self._answer(self._post)

    def _answer(self, respond: Callable[[], None]) -> None:
        try:
            self._check_origin()
            respond()
        except Refused as err:
            self._refuse(err)
        except Exception as err:  # one line for the page, no traceback in the terminal
            message = f"{type(err).__name__}: {err}"
            self._refuse(Refused(HTTPStatus.INTERNAL_SERVER_ERROR, message))

    def _post(self) -> None:
        route = self.server.posts.get(self.path)
        if route is None:
            raise Refused(HTTPStatus.NOT_FOUND, f"no route {self.path!r}")
        doc = self._body()
        try:
            status, answer = route(doc)
        except InputError as err:
            status, answer = HTTPStatus.UNPROCESSABLE_ENTITY, {"error": str(err)}
        self._json(answer, status)

    def _get(self, path: str) -> None:
        ws = self.server.workspace
        if path in ("/", "/index.html"):
            self._send(HTTPStatus.OK, _asset("index.html"), ASSETS["index.html"])
        elif path.startswith("/static/"):
            name = path.removeprefix("/static/")
            self._send(HTTPStatus.OK, _asset(name), ASSETS.get(name, ""))
        elif path == "/favicon.ico":
            self._send(HTTPStatus.NO_CONTENT, b"", "image/x-icon")
        elif path == "/api/session":
            self._json(self.server.session_info())
        elif m := _FRAME.fullmatch(path):
            kind, k = m.group(1), int(m.group(2))
            if k >= ws.n_frames or (kind == "mask" and ws.mask_paths is None):
                raise Refused(HTTPStatus.NOT_FOUND, f"no {kind} {k}")
            try:
                png = frame_png(ws, k) if kind == "frame" else mask_png(ws, k)
            except PermissionError as err:
                raise Refused(HTTPStatus.FORBIDDEN, str(err)) from None
            except InputError as err:
                raise Refused(HTTPStatus.INTERNAL_SERVER_ERROR, str(err)) from None
            self._send(HTTPStatus.OK, png, "image/png")
        else:
            raise Refused(HTTPStatus.NOT_FOUND, f"no route {path!r}")


class AnnotationServer(ThreadingHTTPServer):
    """The server of one session's annotation page, bound to 127.0.0.1.

    Requests are answered on threads that :meth:`server_close` waits for (each connection
    carries one request), so a save in progress finishes before the server goes.
    """

    daemon_threads = False
    block_on_close = True

    def __init__(self, workspace: Workspace, port: int = 0, frame: int | None = None) -> None:
        super().__init__(("127.0.0.1", port), _Handler)
        self.workspace = workspace
        self.start_frame = frame
        self.save_lock = threading.Lock()
        self.posts: dict[str, Callable[[dict], tuple[HTTPStatus, dict]]] = {
            "/api/validate": self._validate,
            "/api/save": self._save,
            "/api/preview": self._preview,
        }

    @property
    def port(self) -> int:
        return int(self.server_address[1])

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/"

    @property
    def own_hosts(self) -> set[str]:
        return {f"127.0.0.1:{self.port}", f"localhost:{self.port}"}

    def session_info(self) -> dict:
        ws = self.workspace
        existing = load_existing(ws)
        frame = self.start_frame
        if frame is None:
            frame = existing.document["frame"] if existing.document is not None else 0
        frame = min(int(frame), ws.n_frames - 1)
        return {
            "name": ws.path.name,
            "width": ws.size[0],
            "height": ws.size[1],
            "n_frames": ws.n_frames,
            "masks": ws.mask_paths is not None,
            "frame": frame,
            "annotation": existing.document,
            "error": existing.error,
            "warning": other_frame_warning(ws, frame),
            "max_preview": MAX_PREVIEW_FRAMES,
        }

    def _validate(self, doc: dict) -> tuple[HTTPStatus, dict]:
        try:
            check_moved(self.workspace, check_document(self.workspace, doc))
        except InputError as err:
            return HTTPStatus.OK, {"ok": False, "error": str(err)}
        return HTTPStatus.OK, {"ok": True}

    def _save(self, doc: dict) -> tuple[HTTPStatus, dict]:
        with self.save_lock:
            saved = save_document(self.workspace, doc)
        backup = None if saved.backup is None else saved.backup.name
        return HTTPStatus.OK, {"saved": saved.path.name, "backup": backup}

    def _preview(self, doc: dict) -> tuple[HTTPStatus, dict]:
        n = doc.get("n_frames", 20)
        if not isinstance(n, int) or isinstance(n, bool):
            raise InputError("preview: 'n_frames' must be an integer")
        return HTTPStatus.OK, preview_tracks(self.workspace, doc.get("annotation"), n)


@contextmanager
def running(workspace: Workspace, port: int = 0, frame: int | None = None) -> Iterator[str]:
    """Serve the page on a thread for the ``with`` block; yields its URL (tests, scripts)."""
    server = AnnotationServer(workspace, port, frame)
    thread = threading.Thread(target=server.serve_forever, name="tt-viz-annotate")
    thread.start()
    try:
        yield server.url
    finally:
        server.shutdown()
        thread.join()
        server.server_close()


def serve(
    workspace: Workspace,
    port: int = 0,
    frame: int | None = None,
    echo: Callable[[str], None] = print,
) -> None:
    """Serve the page until Ctrl-C or SIGTERM, then close every connection and return.

    Raises
    ------
    OSError
        If the port cannot be bound.
    """
    server = AnnotationServer(workspace, port, frame)

    def stop(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    previous = previous_int = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, stop)
        # A process started in the background by a shell script inherits SIGINT ignored (and
        # Python keeps it so): Ctrl-C and kill -INT must stop the server all the same.
        previous_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    echo(f"annotating {workspace.path.name}: {server.url}  (Ctrl-C stops the server)")
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        if previous_int is not None:
            signal.signal(signal.SIGINT, previous_int)
    echo("annotation server stopped")
