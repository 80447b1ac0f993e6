"""The annotation server alone (no browser): what it serves, what it refuses, what it writes."""

from __future__ import annotations

import http.client
import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path
from urllib.parse import urlsplit

import cv2
import numpy as np
import pytest
from annotate_session import MASK_BOX, SHIFT, SIZE, texture_session, valid_document
from click.testing import CliRunner

from tt_viz.annotate import MAX_BODY, open_workspace, running
from tt_viz.annotate import server as server_module
from tt_viz.cli import main
from tt_viz.io.errors import InputError
from tt_viz.io.landmarks import read_landmarks

REPO = Path(__file__).resolve().parents[1]


class Client:
    """Raw HTTP requests to the server (no path normalisation, any header)."""

    def __init__(self, url: str) -> None:
        parts = urlsplit(url)
        self.host, self.port = parts.hostname, parts.port

    def request(self, method, path, body=None, headers=None, host=None, length=True):
        conn = http.client.HTTPConnection(self.host, self.port, timeout=30)
        try:
            conn.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
            if host is not False:
                conn.putheader("Host", host or f"127.0.0.1:{self.port}")
            for k, v in (headers or {}).items():
                conn.putheader(k, v)
            if body is not None and length:
                conn.putheader("Content-Length", str(len(body)))
            conn.endheaders()
            if body is not None:
                conn.send(body)
            res = conn.getresponse()
            return res.status, dict(res.getheaders()), res.read()
        finally:
            conn.close()

    def post(self, path, doc, headers=None):
        body = doc if isinstance(doc, bytes) else json.dumps(doc).encode()
        return self.request(
            "POST", path, body, {"Content-Type": "application/json", **(headers or {})}
        )


@pytest.fixture
def session(tmp_path):
    return texture_session(tmp_path / "s")


@pytest.fixture
def served(session):
    with running(open_workspace(session)) as url:
        yield Client(url), session


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}


# --------------------------------------------------------------------------- what it serves


def test_serves_the_page_its_assets_and_the_session(served):
    client, _ = served
    status, headers, body = client.request("GET", "/")
    assert status == 200 and headers["Content-Type"].startswith("text/html")
    assert b"/static/app.js" in body and b"http" not in body.replace(b"http-equiv", b"")
    assert "default-src 'self'" in headers["Content-Security-Policy"]
    for name, ctype in [("app.js", "text/javascript"), ("style.css", "text/css")]:
        status, headers, body = client.request("GET", f"/static/{name}")
        assert status == 200 and headers["Content-Type"].startswith(ctype)
        assert body == (REPO / "tt_viz/annotate/static" / name).read_bytes()
    status, _, body = client.request("GET", "/api/session")
    info = json.loads(body)
    assert (info["width"], info["height"], info["n_frames"]) == (*SIZE, 8)
    assert info["masks"] is True and info["frame"] == 0 and info["error"] is None
    assert info["annotation"] == valid_document()


def test_frames_and_masks_come_back_pixel_for_pixel(served):
    client, session = served
    status, headers, body = client.request("GET", "/api/frame/3.png")
    assert status == 200 and headers["Content-Type"] == "image/png"
    got = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(got, cv2.imread(str(session / "images/000003.png")))
    status, _, body = client.request("GET", "/api/mask/3.png")
    rgba = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_UNCHANGED)
    x0, y0, x1, y1 = MASK_BOX
    tool = np.zeros(SIZE[::-1], bool)
    tool[y0:y1, x0:x1] = True
    np.testing.assert_array_equal(rgba[..., 3] == 255, tool)
    assert (rgba[..., 3][~tool] == 0).all()


# --------------------------------------------------------------------------- what it refuses


@pytest.mark.parametrize(
    "path",
    [
        "/static/../server.py",
        "/static/..%2Fserver.py",
        "/static/%2e%2e/workspace.py",
        "/static//etc/passwd",
        "/static/../../../../etc/passwd",
        "/static/__init__.py",
        "/../landmarks.json",
        "/landmarks.json",
        "/etc/passwd",
        "//etc/passwd",
        "/api/frame/../../landmarks.json",
        "/api/frame/-1.png",
        "/api/frame/8.png",
        "/api/frame/1.png/../../landmarks.json",
        "/api/frame/%31.png",
        "/api/frame/1.jpg",
        "/api/mask/000001.png/..",
        "/images/000000.png",
    ],
)
def test_traversal_and_unknown_paths_are_refused(served, path):
    client, _ = served
    status, _, body = client.request("GET", path)
    assert status == 404
    assert set(json.loads(body)) == {"error"}


def test_symlinks_out_of_the_session_are_refused(tmp_path):
    session = texture_session(tmp_path / "s", n_frames=3)
    outside = tmp_path / "outside.png"
    (session / "images" / "000001.png").rename(outside)
    (session / "images" / "000001.png").symlink_to(outside)
    (session / "images" / "000002.png").rename(session / "kept.png")
    (session / "images" / "000002.png").symlink_to(session / "kept.png")  # inside: served
    with running(open_workspace(session)) as url:
        client = Client(url)
        assert client.request("GET", "/api/frame/0.png")[0] == 200
        status, _, body = client.request("GET", "/api/frame/1.png")
        assert status == 403 and b"outside the session" in body
        assert client.request("GET", "/api/frame/2.png")[0] == 200


def test_a_symlinked_asset_is_refused(tmp_path, monkeypatch):
    static = tmp_path / "static"
    static.mkdir()
    (tmp_path / "secret").write_text("secret")
    (static / "app.js").symlink_to(tmp_path / "secret")
    (static / "style.css").write_text("body {}")
    monkeypatch.setattr(server_module, "STATIC", static)
    with pytest.raises(server_module.Refused) as err:
        server_module._asset("app.js")
    assert err.value.status == 404
    assert server_module._asset("style.css") == b"body {}"


@pytest.mark.parametrize(
    "host", ["evil.example:80", "127.0.0.1", "127.0.0.1:1", "localhost", "0.0.0.0:{port}", False]
)
def test_a_foreign_host_is_refused(served, host):
    client, session = served
    if isinstance(host, str):
        host = host.format(port=client.port)
    for method, path, body in [("GET", "/api/session", None), ("GET", "/", None)]:
        assert client.request(method, path, body, host=host)[0] == 403
    before = _files(session)
    status, _, _ = client.request(
        "POST",
        "/api/save",
        json.dumps(valid_document()).encode(),
        {"Content-Type": "application/json"},
        host=host,
    )
    assert status == 403 and _files(session) == before


def test_localhost_by_name_is_its_own_host(served):
    client, _ = served
    assert client.request("GET", "/api/session", host=f"localhost:{client.port}")[0] == 200


@pytest.mark.parametrize(
    "headers",
    [
        {"Origin": "http://evil.example"},
        {"Origin": "null"},
        {"Origin": "http://127.0.0.1:1"},
        {"Origin": "https://127.0.0.1:{port}"},
        {"Sec-Fetch-Site": "cross-site"},
        {"Sec-Fetch-Site": "same-site"},
    ],
)
def test_a_foreign_origin_cannot_read_or_write(served, headers):
    client, session = served
    headers = {k: v.format(port=client.port) for k, v in headers.items()}
    doc = valid_document()
    doc["landmarks"][0]["xy"] = [1.0, 1.0]
    before = _files(session)
    status, _, body = client.post("/api/save", doc, headers)
    assert status == 403 and "error" in json.loads(body)
    assert _files(session) == before
    assert client.request("GET", "/api/frame/0.png", headers=headers)[0] == 403


def test_its_own_origin_may_save(served):
    client, _ = served
    own = {"Origin": f"http://127.0.0.1:{client.port}", "Sec-Fetch-Site": "same-origin"}
    assert client.post("/api/save", valid_document(), own)[0] == 200


def test_bodies_that_are_not_bounded_json_objects_are_refused(served):
    client, session = served
    before = _files(session)
    good = json.dumps(valid_document()).encode()
    js = {"Content-Type": "application/json"}
    bad_length = js | {"Content-Length": "-5"}
    cases = [
        (client.post("/api/save", b"{"), 400),
        (client.post("/api/save", b'{"version": NaN}'), 400),
        (client.post("/api/save", b"[1, 2]"), 400),
        (client.post("/api/save", b'{"a": "\xff\xfe"}'), 400),
        (client.post("/api/save", b""), 400),
        (client.request("POST", "/api/save", good, {"Content-Type": "text/plain"}), 415),
        (client.request("POST", "/api/save", good), 415),
        (client.request("POST", "/api/save", good, js, length=False), 411),
        (client.request("POST", "/api/save", good, bad_length, length=False), 400),
        (client.post("/api/save", b" " * (MAX_BODY + 1)), 413),
        (client.post("/api/nothing", good), 404),
    ]  # fmt: skip
    for (status, _, body), expected in cases:
        assert status == expected, body
        assert set(json.loads(body)) == {"error"}
    # A body of exactly the limit is read (and here refused as an annotation, not for its size).
    status, _, body = client.post("/api/save", b"{}" + b" " * (MAX_BODY - 2))
    assert status == 422
    assert _files(session) == before
    assert client.request("PUT", "/api/save", good)[0] == 501


# --------------------------------------------------------------------------- what it writes


def _run_message(doc: dict, tmp_path: Path) -> str:
    """What ``tt-viz run``'s reader says of ``doc``, without its file name."""
    path = tmp_path / "landmarks.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(InputError) as err:
        read_landmarks(path, image_size=SIZE)
    return str(err.value).removeprefix(f"{path}: ")


def _broken(edit) -> dict:
    doc = valid_document()
    edit(doc)
    return doc


BROKEN = {
    "no tool tip": _broken(lambda d: d["landmarks"].pop(4)),
    "a region of one point": _broken(lambda d: d["landmarks"][1].update(cluster="c")),
    "a point outside": _broken(lambda d: d["landmarks"][2].update(xy=[SIZE[0] + 0.5, 10.0])),
    "two tool tips": _broken(lambda d: d["landmarks"][5].update(role="tool_tip")),
    "no shaft": _broken(lambda d: d["landmarks"].pop(5)),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_a_failed_check_says_what_run_says_and_writes_nothing(served, tmp_path, case):
    client, session = served
    doc = BROKEN[case]
    expected = _run_message(doc, tmp_path)
    before = _files(session)
    status, _, body = client.post("/api/save", doc)
    assert status == 422
    assert json.loads(body)["error"] == f"{session / 'landmarks.json'}: {expected}"
    status, _, body = client.post("/api/validate", doc)
    assert status == 200
    assert json.loads(body) == {"ok": False, "error": f"{session / 'landmarks.json'}: {expected}"}
    assert _files(session) == before
    assert sorted(p.name for p in session.iterdir()) == ["images", "landmarks.json", "masks"]


def test_a_frame_past_the_last_is_refused(served):
    client, _ = served
    doc = valid_document() | {"frame": 8}
    status, _, body = client.post("/api/save", doc)
    assert status == 422 and "past the last frame (7)" in json.loads(body)["error"]


def test_save_writes_the_file_and_keeps_the_previous_one(served):
    client, session = served
    original = (session / "landmarks.json").read_bytes()
    first = valid_document() | {"frame": 2}
    for lm in first["landmarks"]:  # each moved onto frame 2: the texture moved 2 px right
        lm["xy"] = [lm["xy"][0] + 2 * SHIFT, lm["xy"][1]]
    first["landmarks"][0]["xy"] = [12.345, 67.891]
    status, _, body = client.post("/api/save", first)
    assert status == 200
    assert json.loads(body) == {"saved": "landmarks.json", "backup": "landmarks.json.bak"}
    assert (session / "landmarks.json.bak").read_bytes() == original
    ann = read_landmarks(session / "landmarks.json", image_size=SIZE)
    assert ann.frame == 2 and ann.landmarks[0].xy == (12.345, 67.891)
    assert [lm.id for lm in ann.landmarks] == [lm["id"] for lm in first["landmarks"]]
    assert ann.clusters == ["a", "a", "b", "b", None, None]
    # A second save backs up the first.
    saved_first = (session / "landmarks.json").read_bytes()
    second = valid_document()
    assert client.post("/api/save", second)[0] == 200
    assert (session / "landmarks.json.bak").read_bytes() == saved_first
    assert read_landmarks(session / "landmarks.json").frame == 0
    # No temporary files are left.
    assert sorted(p.name for p in session.iterdir()) == [
        "images",
        "landmarks.json",
        "landmarks.json.bak",
        "masks",
    ]
    # Reopening shows what was saved.
    info = json.loads(client.request("GET", "/api/session")[2])
    assert info["annotation"] == second


def test_points_of_another_frame_are_not_saved_as_this_frames(session, monkeypatch):
    """Opened with --frame 5 on landmarks annotated on frame 0: the page warns that the points
    shown over frame 5 were placed on frame 0, the check line says so, and Save refuses until
    each is moved (or the page goes back to frame 0); the command warns on stderr too."""
    original = (session / "landmarks.json").read_bytes()
    with running(open_workspace(session), frame=5) as url:
        client = Client(url)
        info = json.loads(client.request("GET", "/api/session")[2])
        assert info["frame"] == 5 and info["annotation"]["frame"] == 0
        assert info["warning"].startswith(
            "These landmarks were placed on frame 0, not on frame 5 shown under them: move each"
        )
        stale = valid_document() | {"frame": 5}
        stale["landmarks"][0]["xy"] = [45.25, 50.5]  # one moved, five left where they were
        expected = (
            f"{session / 'landmarks.json'}: 5 of 6 landmarks (tissue_1, tissue_2, tissue_3, "
            "tool_tip, tool_shaft_0) are where this file has them on frame 0: move them onto "
            "frame 5 before saving, or go back to frame 0"
        )
        status, _, body = client.post("/api/validate", stale)
        assert status == 200 and json.loads(body) == {"ok": False, "error": expected}
        status, _, body = client.post("/api/save", stale)
        assert status == 422 and json.loads(body)["error"] == expected
        assert (session / "landmarks.json").read_bytes() == original  # nothing written
        assert not (session / "landmarks.json.bak").exists()
        # on the file's own frame the same points save; moved onto frame 5, they save too
        assert json.loads(client.post("/api/validate", valid_document())[2]) == {"ok": True}
        for lm in stale["landmarks"]:
            lm["xy"] = [lm["xy"][0] + 5 * SHIFT, lm["xy"][1]]
        assert client.post("/api/save", stale)[0] == 200
        assert read_landmarks(session / "landmarks.json").frame == 5
        info = json.loads(client.request("GET", "/api/session")[2])
        assert info["warning"] is None  # the file is frame 5's now
    with running(open_workspace(session)) as url:  # opened on the file's own frame
        assert json.loads(Client(url).request("GET", "/api/session")[2])["warning"] is None
    served = []
    monkeypatch.setattr("tt_viz.annotate.serve", lambda ws, **kw: served.append(kw["frame"]))
    res = CliRunner().invoke(main, ["annotate", str(session), "--frame", "2"])
    assert res.exit_code == 0 and served == [2], res.output
    assert res.stderr.startswith("warning: These landmarks were placed on frame 5, not on ")


def test_a_first_save_has_no_backup(tmp_path):
    session = texture_session(tmp_path / "s", n_frames=3, landmarks=False)
    with running(open_workspace(session)) as url:
        client = Client(url)
        info = json.loads(client.request("GET", "/api/session")[2])
        assert info["annotation"] is None and info["error"] is None
        status, _, body = client.post("/api/save", valid_document())
    assert status == 200 and json.loads(body)["backup"] is None
    assert not (session / "landmarks.json.bak").exists()
    assert read_landmarks(session / "landmarks.json").ids.tolist() == [
        lm["id"] for lm in valid_document()["landmarks"]
    ]


def test_an_invalid_file_opens_with_runs_message(tmp_path):
    session = texture_session(tmp_path / "s", n_frames=3)
    doc = BROKEN["a region of one point"]
    (session / "landmarks.json").write_text(json.dumps(doc))
    with running(open_workspace(session), frame=2) as url:
        info = json.loads(Client(url).request("GET", "/api/session")[2])
    assert info["annotation"] == doc and info["frame"] == 2
    assert info["error"] == f"{session / 'landmarks.json'}: {_run_message(doc, tmp_path)}"


def test_preview_tracks_the_next_frames(tmp_path):
    session = texture_session(tmp_path / "s", n_frames=8, masks=False)
    with running(open_workspace(session)) as url:
        client = Client(url)
        doc = valid_document() | {"frame": 1}
        status, _, body = client.post("/api/preview", {"annotation": doc, "n_frames": 5})
        assert status == 200, body
        pv = json.loads(body)
        # Past the end of the video: the frames there are.
        status, _, tail = client.post(
            "/api/preview", {"annotation": valid_document() | {"frame": 5}, "n_frames": 20}
        )
        bad = client.post("/api/preview", {"annotation": BROKEN["no tool tip"], "n_frames": 5})
        huge = client.post("/api/preview", {"annotation": doc, "n_frames": 10_000})
    assert pv["start"] == 1 and pv["ids"] == [lm["id"] for lm in doc["landmarks"]]
    xy = np.array(pv["xy"])
    assert xy.shape == (5, 6, 2)
    start = np.array([lm["xy"] for lm in doc["landmarks"]])
    # The texture moves SHIFT px right per frame.
    expected = start[None] + np.arange(5)[:, None, None] * np.array([SHIFT, 0.0])
    np.testing.assert_allclose(xy, expected, atol=0.15)
    assert np.array(pv["visible"]).all()
    assert np.array(json.loads(tail)["xy"]).shape == (3, 6, 2)
    assert bad[0] == 422 and "tool_tip" in json.loads(bad[2])["error"]
    assert huge[0] == 422 and "from 2 to 200" in json.loads(huge[2])["error"]


# --------------------------------------------------------------------------- the command


def test_command_errors_are_one_line(tmp_path):
    runner = CliRunner()
    res = runner.invoke(main, ["annotate", str(tmp_path / "nowhere")])
    assert res.exit_code == 2 and res.output.count("\n") == 1
    assert res.output.startswith("Error: ") and "session folder not found" in res.output
    session = texture_session(tmp_path / "s", n_frames=3)
    res = runner.invoke(main, ["annotate", str(session), "--frame", "3"])
    assert res.exit_code == 2 and "--frame 3 is past the last frame (2)" in res.output
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        res = runner.invoke(main, ["annotate", str(session), "--port", str(port)])
    assert res.exit_code == 2 and res.output.count("\n") == 1
    assert res.output.startswith(f"Error: cannot serve on 127.0.0.1:{port}")
    res = runner.invoke(main, ["annotate", "--help"])
    assert res.exit_code == 0 and "landmarks.json.bak" in res.output


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("sig", "parent_ignores_sigint"),
    [(signal.SIGINT, False), (signal.SIGTERM, False), (signal.SIGINT, True)],
    ids=["sigint", "sigterm", "sigint-started-with-sigint-ignored"],
)
def test_the_command_stops_cleanly_and_keeps_what_was_saved(tmp_path, sig, parent_ignores_sigint):
    # A shell script's background job inherits SIGINT ignored: Ctrl-C must stop it all the same.
    session = texture_session(tmp_path / "s", n_frames=3, landmarks=False)
    env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}
    code = "from tt_viz.cli import main; main()"
    proc = subprocess.Popen(
        [sys.executable, "-c", code, "annotate", str(session)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        preexec_fn=_ignore_sigint if parent_ignores_sigint else None,
    )
    try:
        line = proc.stdout.readline()
        assert "http://127.0.0.1:" in line, proc.stderr.read()
        url = line.split()[2]
        client = Client(url)
        assert client.post("/api/save", valid_document())[0] == 200
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "annotation server stopped" in out and "Traceback" not in err
    assert read_landmarks(session / "landmarks.json").ids.tolist() == [
        lm["id"] for lm in valid_document()["landmarks"]
    ]
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection(("127.0.0.1", client.port), timeout=2).close()


def test_an_unexpected_failure_is_one_line_not_a_traceback(served, monkeypatch):
    client, _ = served

    def boom(*args):
        raise RuntimeError("the tracker broke")

    monkeypatch.setattr(server_module, "preview_tracks", boom)
    status, _, body = client.post("/api/preview", {"annotation": valid_document()})
    assert status == 500
    assert json.loads(body) == {"error": "RuntimeError: the tracker broke"}
    assert client.request("GET", "/api/session")[0] == 200


def test_a_session_of_one_video_file_serves_its_frames(tmp_path):
    session = tmp_path / "v"
    session.mkdir()
    writer = cv2.VideoWriter(str(session / "clip.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 25, SIZE)
    for k in range(5):
        writer.write(np.full((SIZE[1], SIZE[0], 3), 40 * k, np.uint8))
    writer.release()
    with running(open_workspace(session)) as url:
        client = Client(url)
        info = json.loads(client.request("GET", "/api/session")[2])
        status, _, body = client.request("GET", "/api/frame/3.png")
        no_mask = client.request("GET", "/api/mask/3.png")[0]
        saved = client.post("/api/save", valid_document())[0]
    assert (info["n_frames"], info["masks"]) == (5, False)
    grey = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_GRAYSCALE)
    assert status == 200 and abs(float(grey.mean()) - 120) < 4
    assert no_mask == 404 and saved == 200
