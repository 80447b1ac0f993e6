"""Frames from a video file: a session whose images are one .mp4, and tracking on real tissue.

    python examples/video_file.py

1. A synthetic session is encoded to H.264 (PyAV) and placed in a session folder beside its
   ``landmarks.json`` and masks; :func:`tt_viz.io.session.load_session` finds the video in place of
   ``images/`` (``tt-viz run SESSION`` does the same; ``--video FILE`` names one explicitly). The
   frames are decoded one at a time, never all held in memory. The landmarks are tracked through
   the decoded video and compared with the scene's exact tracks. The session is written to a
   temporary folder, removed at the end.
2. The real in-vivo clip shipped in ``tt_viz/data/`` (stereo side by side; the left eye is the
   left half) is read with :class:`tt_viz.io.frames.VideoFile`, a grid of tissue points is
   tracked forward and back, and the round-trip error is printed.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import av
import numpy as np

from tt_viz import LKTracker, load_session, track_landmarks
from tt_viz.io.frames import VideoFile
from tt_viz.synthetic import REAL_CLIP, SceneConfig, make_session, write_session


def encode(frames, size: tuple[int, int], path: Path, fps: int = 25) -> None:
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height = size
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": "14"}
        for rgb in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(rgb, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def synthetic_video_session() -> None:
    with tempfile.TemporaryDirectory(prefix="video_session_") as tmp:  # removed at the end
        _video_session(Path(tmp))


def _video_session(tmp: Path) -> None:
    scene = make_session(3, name="video_session", config=SceneConfig(n_frames=60))
    written = write_session(scene, tmp / "written", layout="plain", tracks=False)
    folder = tmp / "video_session"
    folder.mkdir()
    shutil.copy(written / "landmarks.json", folder)
    shutil.copytree(written / "masks", folder / "masks")
    encode((rgb for rgb, _ in scene.iter_frames()), scene.size, folder / "clip.mp4")
    session = load_session(folder)  # finds clip.mp4 in place of images/
    print(
        f"{folder}: {session.n_frames} frames of {session.size[0]}x{session.size[1]} "
        f"at {session.fps:g} fps from {session.frames.path.name}"
    )
    tracks = track_landmarks(
        session.annotation, session.iter_frames, session.n_frames, session.iter_masks
    )
    tissue = session.annotation.indices("tissue")
    err = np.linalg.norm(tracks.xy[:, tissue] - scene.tracks.xy[:, tissue], axis=-1)
    seen = scene.tracks.visible[:, tissue]
    print(
        f"tissue points through H.264: median error {np.median(err[seen]):.2f} px, "
        f"95th percentile {np.percentile(err[seen], 95):.2f} px"
    )


def real_clip(clip: Path = REAL_CLIP) -> None:
    video = VideoFile.open(clip)
    w, h = video.size[0] // 2, video.size[1]  # left eye

    def left_eye():
        return (frame[:, :w] for frame in video)

    gx, gy = np.meshgrid(np.linspace(0.15 * w, 0.85 * w, 8), np.linspace(0.15 * h, 0.85 * h, 6))
    q = np.column_stack([gx.ravel(), gy.ravel()])
    tracker = LKTracker()
    fwd = tracker.track(left_eye, video.n_frames, q, 0)
    frames = list(left_eye())[::-1]  # 10 frames: small enough to hold for the backward pass
    back = tracker.track(lambda: iter(frames), len(frames), fwd.xy[-1], 0)
    err = np.linalg.norm(back.xy[-1] - q, axis=-1)
    print(
        f"real clip ({video.n_frames} frames, left eye {w}x{h}): {len(q)} points, "
        f"forward-backward error median {np.median(err):.2f} px, max {err.max():.2f} px"
    )


if __name__ == "__main__":
    synthetic_video_session()
    real_clip()
