"""Write real-texture tracking sequences (known motion, exact ground truth) as session folders.

    python examples/real_texture_sequences.py [--out DIR] [--frames 60] [--names motion tool ...]

Each sequence of ``tt_viz.synthetic.real_texture_suite`` (a real in-vivo frame warped by a
known smooth non-rigid motion, with illumination change, moving highlights, blur and haze or a
tool, one stress at a time and all together) lands in ``DIR/<name>/`` (default
``out/real_texture_sequences``) laid out like an EndoNeRF sequence:

    images/frame-000000.color.png ...   the rendered frames
    masks/frame-000000.mask.png ...     the tool's exact mask (255 = tool; all 0 without a tool)
    tracks.npz                          the ground truth: xy (T, N, 2), visible (T, N), ids (N,)
    landmarks.json                      frame 0's landmarks, for sequences with a tool only (the
                                        format needs a tool tip): tissue points, tool tip, shaft

Score a tracker by tracking ``tracks.npz``'s frame-0 points through ``images/`` and comparing
with ``xy`` where ``visible``. The base frames are the real frames shipped in ``tt_viz/data/``
(``tt_viz.synthetic.default_bases``).
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from tt_viz.io.landmarks import Annotation, Landmark, write_landmarks
from tt_viz.io.tracks import Tracks, write_tracks
from tt_viz.synthetic import WarpedSequence, real_texture_suite, suite_configs

SHAFT_PX = (60.0, 120.0)  # tool_shaft landmarks: distances from the tip along the shaft
PNG = [cv2.IMWRITE_PNG_COMPRESSION, 1]


def session_tracks(seq: WarpedSequence) -> tuple[Tracks, Annotation | None]:
    """The ground truth as tracks (tissue points, then tool tip and shaft where there is a tool)."""
    n = seq.points.shape[1]
    ids = [f"tissue_{i:02d}" for i in range(n)]
    xy, visible = seq.points, seq.visible
    roles = ["tissue"] * n
    if seq.config.tool:
        d = np.stack([np.cos(seq.tool_angle), np.sin(seq.tool_angle)], -1)
        dist = np.array([0.0, *SHAFT_PX])
        tool = seq.tool_xy[:, None, :] - dist[None, :, None] * d[:, None, :]  # (T, 1 + S, 2)
        w, h = seq.size
        inside = (tool[..., 0] >= 0) & (tool[..., 0] < w) & (tool[..., 1] >= 0) & (tool[..., 1] < h)
        xy = np.concatenate([xy, tool], axis=1)
        visible = np.concatenate([visible, inside], axis=1)
        ids += ["tool_tip"] + [f"tool_shaft_{i}" for i in range(len(SHAFT_PX))]
        roles += ["tool_tip"] + ["tool_shaft"] * len(SHAFT_PX)
    tracks = Tracks(xy=xy, visible=visible, ids=np.array(ids, dtype=str)).validate()
    if not seq.config.tool:
        return tracks, None
    annotation = Annotation(
        frame=0,
        landmarks=tuple(
            Landmark(id=i, role=r, xy=(float(p[0]), float(p[1])))
            for i, r, p in zip(ids, roles, xy[0], strict=True)
        ),
    )
    annotation.validate(image_size=seq.size, source=seq.name)
    return tracks, annotation


def write_sequence(seq: WarpedSequence, folder: Path) -> Path:
    """Write one sequence as a session folder (stale frames there are removed first)."""
    images, masks = folder / "images", folder / "masks"
    for sub in (images, masks):
        sub.mkdir(parents=True, exist_ok=True)
        for p in sub.glob("*.png"):
            p.unlink()

    def save(path: Path, image: np.ndarray) -> None:
        if not cv2.imwrite(str(path), image, PNG):
            raise OSError(f"{path}: could not write image")

    with ThreadPoolExecutor(max_workers=2) as pool:
        jobs = []
        for k, (rgb, mask) in enumerate(zip(seq.frames, seq.masks, strict=True)):
            bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
            jobs.append(pool.submit(save, images / f"frame-{k:06d}.color.png", bgr))
            m8 = mask.astype(np.uint8) * np.uint8(255)
            jobs.append(pool.submit(save, masks / f"frame-{k:06d}.mask.png", m8))
        for job in jobs:
            job.result()
    tracks, annotation = session_tracks(seq)
    write_tracks(folder / "tracks.npz", tracks)
    if annotation is not None:
        write_landmarks(folder / "landmarks.json", annotation)
    else:
        (folder / "landmarks.json").unlink(missing_ok=True)
    return folder


def main(argv: list[str] | None = None) -> list[Path]:
    names = list(suite_configs())
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--out",
        type=Path,
        default=Path("out/real_texture_sequences"),
        help="folder to write the sequences into (default out/real_texture_sequences)",
    )
    ap.add_argument("--frames", type=int, default=60, help="frames per sequence (default 60)")
    ap.add_argument("--names", nargs="+", choices=names, default=names, help="which sequences")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.frames < 2:
        ap.error("--frames must be at least 2")
    start = time.perf_counter()
    suite = real_texture_suite(n_frames=args.frames, seed=args.seed, names=args.names)
    print(f"made {len(suite)} sequences in {time.perf_counter() - start:.1f} s")
    written = []
    for seq in suite:
        folder = write_sequence(seq, args.out / seq.name)
        hidden = 1.0 - seq.visible.mean()
        print(
            f"{folder}: {seq.n_frames} frames, {seq.points.shape[1]} points "
            f"({hidden:.1%} of point-frames hidden by the tool)"
        )
        written.append(folder)
    return written


if __name__ == "__main__":
    main()
