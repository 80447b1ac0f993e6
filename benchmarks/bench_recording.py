"""Recording the demo: its bytes per entity kind, ``send_columns`` against one ``rr.log`` per
frame, the video's keyframe interval and seeking in the web viewer.

    .venv/bin/python benchmarks/bench_recording.py [--sessions 5] [--frames 156]

1. The pipeline runs once on the demo as ``tt-viz demo`` makes it (5 synthetic sessions x 156
   frames of 640x512, tracked, the last held out with its depth and camera) and every observer
   call is kept, so logging is timed apart from computing.
2. Non-image data (everything but the video): the same observer calls are replayed into two
   recordings written to files, once with one ``send_columns`` per entity (what tt-viz does) and
   once with one ``rr.log`` per frame and entity, side by side. Reported: the whole observer
   (drawing geometry included, identical in both) and the sending alone (the same prepared
   columns sent both ways), best of ``--repeat`` runs. Target: send_columns at least 20x faster.
3. The full recording (the video an H.264 ``VideoStream``, a keyframe every
   ``KEYFRAME_INTERVAL`` frames, sent in batches while encoding) is written and its bytes
   reported per session and per entity kind (each kind's chunks written alone, less an empty
   file), the blueprint's apart. Targets: at most 1.2 MB per 156-frame session; at most 2 MB
   for 3 sessions x 60 frames (``--sessions 3 --frames 60``).

    .venv/bin/python benchmarks/bench_recording.py --seek [--frames 156] [--browser]

instead measures the video alone: for each keyframe interval, x264 tune and quality, one
session's encoded bytes, its PSNR and what seeking to 60 random frames costs libavcodec (frames
decoded from the keyframe before the target, and the time, one thread), over the first and the
last demo session. With ``--browser``, each keyframe interval's video (the held-out session) is
also opened in rerun's web viewer in headless Chromium and the time cursor clicked to random
frames: the decoder's log in the page (``tests/browser.py``) gives the frames decoded per seek
and the time from the click to the target frame drawn. Target: a seek under 0.25 s.

    .venv/bin/python benchmarks/bench_recording.py --space3d [--frames 156]

measures the 3D camera space of one synthetic session with depth (its exact 3D truth,
``tests/scene3d.py``): the bytes and seconds each entity kind adds to a recording, the surface
cloud's point budget x frame stride options, and as alternatives to a cloud a ``DepthImage``
(rerun back-projects it under a Pinhole) at reduced resolution, raw or PNG-encoded
(``EncodedDepthImage``). Target: at most 0.5 MB added per 156-frame session at the default.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import re
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import rerun as rr

from tt_viz.commands.progress import landmark_tracker
from tt_viz.learn.estimator import ToolTissueModel
from tt_viz.pipeline import run_pipeline
from tt_viz.records import Observer, SessionInput, Settings
from tt_viz.synthetic import make_demonstrations, scene_depth, session_input
from tt_viz.viz import RecordingObserver, inspect_recording
from tt_viz.viz.columns import Columns, log_rows, send
from tt_viz.viz.video import CRF, KEYFRAME_INTERVAL, TUNE, encode_h264, seek_cost
from tt_viz.viz.writer import Writer

HOOKS = tuple(name for name in vars(Observer) if not name.startswith("_"))
"""The pipeline's stages, as :class:`~tt_viz.records.Observer` names them."""


class Tape:
    """An observer that keeps every call, to replay it into other observers."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, tuple[Any, ...]]] = []

    def __getattr__(self, name: str) -> Callable[..., None]:
        if name not in HOOKS:
            raise AttributeError(name)
        return lambda *args: self.calls.append((name, args))

    def replay(self, observer: Any) -> None:
        for name, args in self.calls:
            getattr(observer, name)(*args)


def demo_sessions(n_sessions: int, n_frames: int, *, as_demo: bool = False) -> list[SessionInput]:
    """The demo's synthetic sessions, the last held out; ``as_demo``: as ``tt-viz demo`` gives
    them (landmarks tracked, the held-out session with its depth maps and camera), else with
    their exact tracks and no depth."""
    scenes = make_demonstrations(n_sessions, n_frames=n_frames, seed=0)
    sessions = []
    for i, s in enumerate(scenes):
        held_out = i == n_sessions - 1
        session = session_input(s, held_out=held_out, exact_tracks=not as_demo)
        if as_demo and held_out:
            d = scene_depth(s)
            session = dataclasses.replace(session, iter_depth=d.iter_depth, camera=d.camera)
        sessions.append(session)
    return sessions


def entity_kind(path: str) -> str:
    """An entity path with its session, region and horizon parts as ``<s>``, ``<r>``, ``<K>``."""
    p = re.sub(r"^/sessions/[^/]+", "/sessions/<s>", path)
    p = re.sub(r"^/plots/(?!model_selection)[^/]+", "/plots/<s>", p)
    p = re.sub(r"^/run/sessions/[^/]+", "/run/sessions/<s>", p)
    p = re.sub(r"/regions/[^/]+$", "/regions/<r>", p) if p.startswith("/sessions/") else p
    return re.sub(r"/h\d+(/|$)", r"/h<K>\1", p)


def _saved_bytes(chunks: list[Any], folder: Path) -> int:
    """Bytes of an ``.rrd`` holding ``chunks`` alone, less those of an empty one."""

    def size(items: list[Any], name: str) -> int:
        path = folder / name
        rec = recording(path, "sizes")
        if items:
            rec.send_chunks(items)
        rec.flush()
        rec.disconnect()
        return path.stat().st_size

    return size(chunks, "some.rrd") - size([], "none.rrd")


def recording_sizes(path: Path) -> tuple[dict[str, int], int]:
    """Bytes per entity kind (:func:`entity_kind`; each kind's chunks in a file of their own,
    so a kind's figure carries a file's overhead of about 1 kB), and the bytes of everything
    but the recording's own data: the blueprint (the file less the recording written alone)."""
    from collections import defaultdict

    from rerun.chunk import RrdReader

    chunks: dict[str, list[Any]] = defaultdict(list)
    for chunk in RrdReader(path).stream().to_chunks():
        chunks[entity_kind(chunk.entity_path)].append(chunk)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        kinds = {kind: _saved_bytes(cs, folder) for kind, cs in chunks.items()}
        data = _saved_bytes([c for cs in chunks.values() for c in cs], folder)
    return kinds, path.stat().st_size - data


KIND_GROUPS = (
    ("video", r"^/sessions/<s>/video$"),
    ("2D overlays", r"^/sessions/<s>/video/"),
    ("3D camera space", r"^/sessions/<s>/camera_space/"),
    ("3D tissue frame", r"^/sessions/<s>/(tissue_frame|region_means)"),
    ("plots", r"^/plots/"),
    ("model", r"^/model/"),
    ("text and session context", r"^/(run/|sessions/<s>$|sessions$|__properties)"),
)
"""How :func:`report_sizes` sums the entity kinds (the first pattern a kind matches)."""


def report_sizes(path: Path, n_sessions: int, top: int = 12) -> float:
    """Print the recording's bytes per session: by group of entity kinds, the largest kinds,
    the blueprint; returns MB per session."""
    kinds, blueprint = recording_sizes(path)
    size = path.stat().st_size
    groups: dict[str, int] = {}
    for kind, b in kinds.items():
        label = next((g for g, pattern in KIND_GROUPS if re.search(pattern, kind)), "other")
        groups[label] = groups.get(label, 0) + b
    groups["blueprint (layout)"] = blueprint
    per = size / n_sessions
    print(f"  total {size / 1e6:.2f} MB = {per / 1e6:.2f} MB per session; kB per session:")
    for label, b in sorted(groups.items(), key=lambda kv: -kv[1]):
        print(f"    {label:<34}{b / 1e3 / n_sessions:>8.1f}")
    print(f"  the {top} largest entity kinds, kB per session:")
    for kind, b in sorted(kinds.items(), key=lambda kv: -kv[1])[:top]:
        print(f"    {kind:<58}{b / 1e3 / n_sessions:>8.1f}")
    return per / 1e6


def recording(path: Path, recording_id: str) -> rr.RecordingStream:
    rec = rr.RecordingStream(application_id="tt-viz-bench", recording_id=recording_id)
    rec.save(path)
    return rec


def time_observer(tape: Tape, path: Path, **kwargs: Any) -> tuple[float, RecordingObserver]:
    """Seconds to replay the tape into a RecordingObserver writing to ``path`` (flush included)."""
    obs = RecordingObserver(recording(path, path.stem), blueprint_sent=True, **kwargs)
    t0 = time.perf_counter()
    tape.replay(obs)
    obs.close()
    return time.perf_counter() - t0, obs


class _Collect(RecordingObserver):
    """Keeps the prepared columns instead of sending them."""

    def __init__(self, rec: rr.RecordingStream) -> None:
        super().__init__(rec, blueprint_sent=True, video="none")
        self.collected: list[Columns] = []
        self.out = Writer(rec, lambda _rec, cols: self.collected.append(cols))


def time_sending(columns: list[Columns], path: Path, sender: Callable[..., None]) -> float:
    rec = recording(path, path.stem)
    t0 = time.perf_counter()
    for cols in columns:
        sender(rec, cols)
    rec.flush()
    rec.disconnect()
    return time.perf_counter() - t0


SEEK_SETTINGS = (
    # (label, keyframe interval in frames, tune, crf, scale)
    ("every frame, fastdecode (previous default)", 1, "fastdecode", 29, 1),
    ("every frame", 1, None, 32, 1),
    ("every 5 frames", 5, None, 32, 1),
    ("every 10 frames (default)", KEYFRAME_INTERVAL, TUNE, CRF, 1),
    ("every 10 frames, fastdecode", 10, "fastdecode", 32, 1),
    ("every 10 frames, crf 29", 10, None, 29, 1),
    ("every 15 frames", 15, None, 32, 1),
    ("every 20 frames", 20, None, 32, 1),
    ("every 30 frames", 30, None, 32, 1),
    ("x264 default (<= 250 frames)", None, None, 32, 1),
    ("every 10 frames, half size 320x256", 10, None, 32, 2),
)


def _psnr(data: bytes, frames: list[Any], scale: int) -> float:
    """Mean PSNR (dB) of an MP4's decoded frames against the frames encoded."""
    import av
    import numpy as np

    with av.open(io.BytesIO(data)) as container:
        decoded = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    db = []
    for rgb, frame in zip(decoded, frames, strict=True):
        ref = np.asarray(frame)[::scale, ::scale][: rgb.shape[0], : rgb.shape[1]]
        mse = np.mean((rgb.astype(np.float64) - ref.astype(np.float64)) ** 2)
        db.append(10 * np.log10(255.0**2 / mse))
    return float(np.mean(db))


def bench_seek(n_frames: int, repeat: int) -> None:
    """The table of :data:`SEEK_SETTINGS`: MB, PSNR, frames decoded and ms per seek."""
    import numpy as np

    scenes = make_demonstrations(5, n_frames=n_frames, seed=0)
    videos = [list(session_input(scenes[i]).iter_frames()) for i in (0, 4)]
    targets = np.random.default_rng(0).integers(0, n_frames, 60).tolist()
    print(f"video alone: {n_frames} frames of 640x512, sessions 0 and 4; 60 random seeks")
    print(f"  {'keyframes':<44}{'crf':>4}{'MB':>12}{'dB':>7}{'decoded':>9}{'ms/seek':>9}")
    for label, interval, tune, crf, scale in SEEK_SETTINGS:
        sizes, decoded, ms, db = [], [], [], []
        for frames in videos:
            enc = encode_h264(
                iter(frames), 25.0, keyframe_interval=interval, tune=tune, crf=crf, scale=scale
            )
            costs = [seek_cost(enc.data, targets) for _ in range(repeat)]
            sizes.append(len(enc.data) / 1e6)
            decoded.append(costs[0].frames_decoded)
            ms.append(min(c.ms for c in costs))
            db.append(_psnr(enc.data, frames, scale))
        mb = f"{min(sizes):.2f}-{max(sizes):.2f}"
        print(
            f"  {label:<44}{crf:>4}{mb:>12}{np.mean(db):>7.1f}{np.mean(decoded):>9.1f}"
            f"{np.mean(ms):>9.1f}"
        )


BROWSER_INTERVALS = (1, 5, 10, 20, 30)
"""The keyframe intervals seeking is measured with in the web viewer (crf 32, no tune)."""


def video_recording(path: Path, frames: list[Any], interval: int) -> None:
    """A recording of one session's video alone (keyframes ``interval`` apart) with a layout
    of its frame view alone, opened as tt-viz's open: paused on ``frame``, every frame in the
    time panel's selection (the bar a click seeks on)."""
    import rerun.blueprint as rrb

    from tt_viz.viz import paths
    from tt_viz.viz.log_video import log_h264_samples
    from tt_viz.viz.video import h264_samples

    n = len(frames)
    name = "seek"
    blueprint = rrb.Blueprint(
        rrb.Spatial2DView(origin=paths.video(name), name=f"{name}: frame"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(
            state="collapsed",
            timeline="frame",
            play_state="paused",
            loop_mode="selection",
            time_selection=rrb.components.AbsoluteTimeRange(min=0, max=n - 1),
        ),
        auto_views=False,
    )
    rec = rr.RecordingStream(application_id="tt-viz-bench", recording_id=path.stem)
    rec.save(path, default_blueprint=blueprint)
    samples = h264_samples(iter(frames), 25.0, keyframe_interval=interval)
    log_h264_samples(Writer(rec), paths.video(name), samples, n)
    rec.flush()
    rec.disconnect()


def bench_browser_seek(n_frames: int, n_seeks: int) -> None:
    """Seeking in rerun's web viewer (headless Chromium, software GL): per keyframe interval of
    :data:`BROWSER_INTERVALS`, ``n_seeks`` clicks on the time bar at random frames; the frames
    the decoder gave back until the target and the time until the page drew after it."""
    import sys

    import numpy as np

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from browser import DECODER_LOG_JS, find_chromium, region_stats, seek, viewer_page, wait_until

    from tt_viz.viz import serve_web
    from tt_viz.viz.replay import free_port

    if find_chromium() is None:
        print("\nno Chromium: the web viewer's seeking is not measured")
        return
    scenes = make_demonstrations(5, n_frames=n_frames, seed=0)
    frames = list(session_input(scenes[4]).iter_frames())
    view = (0.01, 0.06, 0.99, 0.93)  # the frame view, alone in the layout
    print("\nseeking in the web viewer (headless Chromium, software GL, 1600x1000): session 4,")
    print(f"  {n_seeks} clicks on the time bar at random frames per keyframe interval")
    print(
        f"  {'keyframes':<22}{'MB':>6}{'first s':>9}{'decoded':>12}{'seek s min/med/max':>22}"
        f"{'decode ms med/max':>19}{'draw s':>8}"
    )
    rng = np.random.default_rng(1)
    with tempfile.TemporaryDirectory() as tmp:
        for interval in BROWSER_INTERVALS:
            path = Path(tmp) / f"seek{interval}.rrd"
            video_recording(path, frames, interval)
            targets = rng.permutation(n_frames)[:n_seeks].tolist()  # no frame twice
            with (
                serve_web(path, web_port=free_port(), grpc_port=free_port()) as url,
                viewer_page(url, init_script=DECODER_LOG_JS) as page,
            ):
                _, first, ok = wait_until(
                    page, lambda rgb: region_stats(rgb, view).rendered, timeout_s=240, poll_s=1
                )
                time.sleep(3.0)
                seeks = [seek(page, k, n_frames) for k in targets] if ok else []
            found = [x.ms / 1e3 for x in seeks if x.ms is not None]
            decoded = [x.decoded for x in seeks if x.ms is not None]
            draws = [x.draw_ms / 1e3 for x in seeks if x.draw_ms is not None]
            dms = [x.decode_ms for x in seeks if x.decode_ms is not None]
            dtimes = f"{np.median(dms):.0f} / {max(dms):.0f}" if dms else "-"
            label = "every frame" if interval == 1 else f"every {interval} frames"
            times = (
                f"{min(found):.1f} / {np.median(found):.1f} / {max(found):.1f}" if found else "-"
            )
            dec = f"{np.mean(decoded):.1f} (<= {max(decoded)})" if decoded else "-"
            missed = len(seeks) - len(found)
            print(
                f"  {label:<22}{path.stat().st_size / 1e6:>6.2f}{first:>9.0f}{dec:>12}"
                f"{times:>22}{dtimes:>19}{np.median(draws) if draws else float('nan'):>8.2f}"
                + (f"  ({missed} not shown within 40 s)" if missed else "")
            )
    print("target: a seek under 0.25 s")


CLOUD_OPTIONS = (
    (4000, 1),
    (2000, 1),
    (1000, 1),
    (500, 1),
    (4000, 5),
    (2000, 5),
    (1000, 5),
    (500, 5),
    (2000, 10),
    (1000, 10),
)
"""(points per cloud, every n-th frame)."""
DEPTH_OPTIONS = ((160, 128, 1), (160, 128, 5), (80, 64, 1), (80, 64, 5))
"""(width, height, every n-th frame) of the depth-image alternative."""
DEPTH_UNIT = 10.0
"""Depth-image values per mm (uint16 at 0.1 mm)."""


def _rrd_bytes(log: Callable[[Writer], None], path: Path) -> tuple[int, float]:
    """Bytes a recording with only ``log``'s entities takes beyond an empty one, and the
    seconds logging and writing them took."""
    empty = recording(path.with_suffix(".empty.rrd"), "empty")
    empty.flush()
    empty.disconnect()
    rec = recording(path, "one")
    t0 = time.perf_counter()
    log(Writer(rec))
    rec.flush()
    rec.disconnect()
    seconds = time.perf_counter() - t0
    return path.stat().st_size - path.with_suffix(".empty.rrd").stat().st_size, seconds


def _depth_image(depth: Any, size: tuple[int, int]) -> Any:
    """A depth map (H, W) mm, NaN invalid, subsampled to ``size`` (the pixel nearest each
    cell's centre), as uint16 at :data:`DEPTH_UNIT` per mm (0 = invalid)."""
    import numpy as np

    h, w = depth.shape
    rows = ((np.arange(size[1]) + 0.5) * h / size[1]).astype(int)
    cols = ((np.arange(size[0]) + 0.5) * w / size[0]).astype(int)
    d = depth[np.ix_(rows, cols)]
    return np.where(np.isfinite(d), np.rint(d * DEPTH_UNIT), 0).astype(np.uint16)


def bench_space3d(n_frames: int, repeat: int) -> None:
    """The 3D camera space's bytes and seconds per entity kind and per surface option."""
    import sys

    import cv2
    import numpy as np

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from scene3d import exact_session3d

    from tt_viz.synthetic import make_session
    from tt_viz.synthetic.scene import SceneConfig
    from tt_viz.tissue.regions import assign_regions
    from tt_viz.tissue.surface import point_cloud
    from tt_viz.viz import log_space3d
    from tt_viz.viz.columns import time_indexes
    from tt_viz.viz.style import landmark_classes

    s = make_session(0, config=SceneConfig(n_frames=n_frames))
    t0 = time.perf_counter()
    g, d, regions = exact_session3d(s, budget=1, stride=n_frames)
    roles = tuple(s.annotation.roles.tolist())
    classes = landmark_classes(roles, assign_regions(s.annotation), len(roles))
    clouds: dict[tuple[int, int], list[Any]] = {o: [] for o in CLOUD_OPTIONS}
    depths: dict[tuple[int, int, int], list[Any]] = {o: [] for o in DEPTH_OPTIONS}
    t_cloud = 0.0
    for k in range(n_frames):
        rgb, mask = s.render(k)
        depth = d.depth(k, mask)
        for (budget, stride), out in clouds.items():
            if k % stride == 0:
                t1 = time.perf_counter()
                out.append((k, point_cloud(d.camera, depth, rgb, mask, budget=budget)))
                t_cloud += time.perf_counter() - t1 if (budget, stride) == (1000, 5) else 0.0
        tissue_depth = np.where(mask, np.nan, depth)
        for (w, h, stride), out in depths.items():
            if k % stride == 0:
                out.append((k, _depth_image(tissue_depth, (w, h))))
    print(f"3D camera space: one synthetic session, {n_frames} frames of 640x512 with depth")
    print(f"  scene and clouds made in {time.perf_counter() - t0:.1f} s (not timed below; one")
    print(f"  1,000-point cloud takes {1000 * t_cloud / len(clouds[(1000, 5)]):.1f} ms)\n")

    def with_clouds(option: tuple[int, int]) -> Any:
        cs = clouds[option]
        return dataclasses.replace(
            g,
            cloud_positions=np.concatenate([c.positions for _, c in cs]),
            cloud_colors=np.concatenate([c.colors for _, c in cs]),
            cloud_frames=np.concatenate([np.full(c.n_points, k, np.int32) for k, c in cs]),
        )

    name = s.name
    parts: list[tuple[str, Callable[[Writer], None]]] = [
        ("camera (Pinhole, static)", lambda w: log_space3d.log_camera(w, name, g)),
        ("lifted landmarks", lambda w: log_space3d.log_landmarks_3d(w, name, g, classes)),
        ("region ellipsoids", lambda w: log_space3d.log_regions_3d(w, name, g, regions.names)),
        ("3D tissue frame (arrows)", lambda w: log_space3d.log_tissue_frame(w, name, g)),
        ("tool (strip + tip)", lambda w: log_space3d.log_tool_3d(w, name, g)),
        ("predicted contact", lambda w: log_space3d.log_predicted_contact(w, name, g)),
        ("distance plot (3 series)", lambda w: log_space3d.log_distance(w, name, g)),
    ]

    def best(log: Callable[[Writer], None], path: Path) -> tuple[int, float]:
        runs = [_rrd_bytes(log, path) for _ in range(repeat)]
        return runs[0][0], min(t for _, t in runs)

    with tempfile.TemporaryDirectory() as tmp:
        tmpd = Path(tmp)
        print(f"  {'entity kind':<40}{'kB':>9}{'ms':>9}")
        fixed = 0
        for i, (label, log) in enumerate(parts):
            b, t = best(log, tmpd / f"part{i}.rrd")
            fixed += b
            print(f"  {label:<40}{b / 1e3:>9.1f}{1e3 * t:>9.1f}")
        print(f"  {'all but the surface':<40}{fixed / 1e3:>9.1f}\n")

        print(f"  {'surface as a point cloud':<40}{'points':>9}{'kB':>9}{'ms':>9}{'+ rest':>10}")
        for budget, stride in CLOUD_OPTIONS:
            gc = with_clouds((budget, stride))
            b, t = best(lambda w, gc=gc: log_space3d.log_surface(w, name, gc), tmpd / "cloud.rrd")
            label = f"{budget:,} every {'frame' if stride == 1 else f'{stride}th frame'}"
            mark = " (default)" if (budget, stride) == DEFAULT_CLOUD else ""
            print(
                f"  {label + mark:<40}{gc.cloud_frames.size:>9,}{b / 1e3:>9.1f}{1e3 * t:>9.1f}"
                f"{(b + fixed) / 1e6:>8.2f} MB"
            )
        print()
        cam = d.camera
        print(f"  {'surface as a depth image under a Pinhole':<40}{'frames':>9}{'kB':>9}{'ms':>9}")
        for (w, h, stride), imgs in depths.items():
            sx, sy = w / cam.width, h / cam.height
            k_small = np.diag([sx, sy, 1.0]) @ cam.matrix
            for encoded in (False, True):

                def log(wr: Writer, imgs=imgs, k_small=k_small, w=w, h=h, encoded=encoded):
                    entity = paths_depth(name)
                    wr.static(entity, rr.Pinhole(image_from_camera=k_small, resolution=[w, h]))
                    ks = np.array([k for k, _ in imgs])
                    idx = time_indexes(ks, n_frames)
                    if encoded:
                        blobs = [cv2.imencode(".png", im)[1].tobytes() for _, im in imgs]
                        cols = rr.EncodedDepthImage.columns(
                            blob=blobs, media_type=["image/png"] * len(blobs)
                        )
                        wr.static(entity, rr.EncodedDepthImage.from_fields(meter=DEPTH_UNIT))
                    else:
                        fmt = rr.components.ImageFormat(
                            width=w, height=h, channel_datatype="U16", color_model=None
                        )
                        cols = rr.DepthImage.columns(
                            buffer=[im.tobytes() for _, im in imgs], format=[fmt] * len(imgs)
                        )
                        wr.static(entity, rr.DepthImage.from_fields(meter=DEPTH_UNIT))
                    wr.rec.send_columns(entity, indexes=idx, columns=cols)

                b, t = best(log, tmpd / "depth.rrd")
                label = (
                    f"{w}x{h} {'PNG' if encoded else 'raw u16'} every "
                    f"{'frame' if stride == 1 else f'{stride}th frame'}"
                )
                print(f"  {label:<40}{len(imgs):>9}{b / 1e3:>9.1f}{1e3 * t:>9.1f}")
        print()
        gd = with_clouds(DEFAULT_CLOUD)
        b, t = best(
            lambda w: log_space3d.log_session3d(w, name, gd, classes, regions.names),
            tmpd / "all.rrd",
        )
        ok = b <= 0.5e6
        print(
            f"  everything at the default ({DEFAULT_CLOUD[0]:,} points every "
            f"{DEFAULT_CLOUD[1]}th frame): {b / 1e6:.2f} MB, {1e3 * t:.0f} ms"
        )
        print(f"target <= 0.5 MB added per {n_frames}-frame session: {'met' if ok else 'NOT met'}")


DEFAULT_CLOUD = (1000, 10)
"""The recommended surface: 1,000 points every 10th frame (0.46 MB with the rest; 1,000 every
5th frame is 0.70 MB)."""


def paths_depth(name: str) -> str:
    """Where the depth-image alternative goes (benchmark only)."""
    from tt_viz.viz import paths

    return f"{paths.camera_space(name)}/depth"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sessions", type=int, default=5)
    parser.add_argument("--frames", type=int, default=156)
    parser.add_argument("--repeat", type=int, default=3, help="timings: best of N runs")
    parser.add_argument("--no-jpeg", action="store_true", help="skip the JPEG comparison")
    parser.add_argument("--seek", action="store_true", help="the video seeking table only")
    parser.add_argument(
        "--browser", action="store_true", help="with --seek: also seek in the web viewer"
    )
    parser.add_argument("--seeks", type=int, default=8, help="--browser: seeks per interval")
    parser.add_argument("--space3d", action="store_true", help="the 3D camera space only")
    args = parser.parse_args()
    if args.seek:
        bench_seek(args.frames, args.repeat)
        if args.browser:
            bench_browser_seek(args.frames, args.seeks)
        return
    if args.space3d:
        bench_space3d(args.frames, args.repeat)
        return
    n_s, n_f = args.sessions, args.frames

    print(f"demo: {n_s} sessions x {n_f} frames of 640x512, as tt-viz demo makes them")
    sessions = demo_sessions(n_s, n_f, as_demo=True)
    tape = Tape()
    t0 = time.perf_counter()
    run_pipeline(
        sessions,
        ToolTissueModel(n_components=8),
        Settings(seed=0),
        observer=tape,
        tracker=landmark_tracker(quiet=True),
    )
    print(f"pipeline (not timed below): {time.perf_counter() - t0:.1f} s\n")

    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        r = args.repeat
        t_cols = min(time_observer(tape, d / f"columns{i}.rrd", video="none")[0] for i in range(r))
        t_rows = min(
            time_observer(tape, d / f"rows{i}.rrd", columnar=False, video="none")[0]
            for i in range(r)
        )
        collect = _Collect(recording(d / "dry.rrd", "dry"))
        tape.replay(collect)
        collect.close()
        cols = collect.collected
        n_rows = sum(c.n_rows for c in cols)
        s_cols = min(time_sending(cols, d / f"send_columns{i}.rrd", send) for i in range(r))
        s_rows = min(time_sending(cols, d / f"log_rows{i}.rrd", log_rows) for i in range(r))
        size_cols = (d / "columns0.rrd").stat().st_size
        size_rows = (d / "rows0.rrd").stat().st_size

        print(f"non-image data (no video), written to .rrd files; best of {r} runs")
        print(f"  {len(cols)} per-frame entities, {n_rows} rows in all")
        print(f"  {'':<34}{'send_columns':>14}{'rr.log / frame':>16}{'ratio':>9}")
        print(
            f"  {'whole observer (geometry incl.)':<34}{t_cols:>12.2f} s{t_rows:>14.2f} s"
            f"{t_rows / t_cols:>8.1f}x"
        )
        print(
            f"  {'sending alone (same columns)':<34}{s_cols:>12.3f} s{s_rows:>14.2f} s"
            f"{s_rows / s_cols:>8.1f}x"
        )
        print(f"  {'file size':<34}{size_cols / 1e6:>11.2f} MB{size_rows / 1e6:>13.2f} MB\n")

        t_video, obs = time_observer(tape, d / "full.rrd", video="h264")
        full = d / "full.rrd"
        summary = inspect_recording(full)
        video = sum(obs.video_bytes.values())
        print(
            f"full recording, the video an H.264 VideoStream (PyAV, crf {CRF}, tune {TUNE}, "
            f"yuv420p, no B-frames, a keyframe every {KEYFRAME_INTERVAL} frames)"
        )
        print(f"  written in {t_video:.1f} s (encoding included), {summary['chunks']} chunks")
        print(f"  the video alone: {t_video - t_cols:.1f} s more than without it")
        print(f"  video samples {video / 1e6 / n_s:.2f} MB per session")
        per_session = report_sizes(full, n_s)
        raw = 640 * 512 * 3 * n_f
        print(f"  (raw frames would be {raw / 1e6:.0f} MB per session)")
        if not args.no_jpeg:
            t_jpeg, _ = time_observer(tape, d / "jpeg.rrd", video="jpeg")
            size_j = (d / "jpeg.rrd").stat().st_size
            print(
                f"  JPEG (quality 75) instead: {size_j / 1e6 / n_s:.2f} MB per session "
                f"({t_jpeg:.1f} s)"
            )
        total = full.stat().st_size / 1e6
        print()
        ok_speed = s_rows / s_cols >= 20
        print(f"target send_columns >= 20x faster: {'met' if ok_speed else 'NOT met'}")
        if n_f == 156:
            ok = per_session <= 1.2
            print(f"target <= 1.2 MB per 156-frame session: {'met' if ok else 'NOT met'}")
        if (n_s, n_f) == (3, 60):
            print(
                f"target <= 2 MB for 3 sessions x 60 frames: {'met' if total <= 2 else 'NOT met'}"
            )


if __name__ == "__main__":
    main()
