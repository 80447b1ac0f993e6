"""Tracking accuracy and speed on synthetic sessions, beside OpenCV's DIS dense flow.

Run by hand::

    .venv/bin/python benchmarks/bench_tracking.py [--sessions 3] [--frames 156] [--points 30]

For each synthetic session (640 x 512, noise, flicker, a tool sweeping over the tissue) it reports,
against the exact ground truth:

- tissue points: median / 95th percentile end-point error over the frames where they are visible,
  occlusion recall (hidden points marked hidden), for ``LKTracker`` with the tool masks and
  without them, and for DIS optical flow (presets ultrafast and medium) sampled at the points and
  chained frame to frame;
- the tool tip from the masks (raw extreme point, and fused with the annotation) and its angle;
- speed in frames per second for ``--points`` tissue points, on frames already in memory (decode
  excluded), wall clock and CPU time, and separately the time to decode the same frames and masks
  from PNG files on disk.

Targets (issue 4): tissue median error <= 1 px, tool tip <= 3 px, >= 100 frames/s for 30 points.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
import warnings
from pathlib import Path

import cv2
import numpy as np

from tt_viz.geometry import wrap_angle
from tt_viz.io.frames import ImageFolder, numbered_images, read_mask
from tt_viz.io.landmarks import Annotation
from tt_viz.synthetic import SceneConfig, make_demonstrations, write_session
from tt_viz.tracking import (
    LKTracker,
    fuse_tool_landmarks,
    tool_poses_from_masks,
    track_landmarks,
)


def _timed(fn):
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w0, time.process_time() - c0


def dis_track(frames: list[np.ndarray], query_xy: np.ndarray, preset: int) -> np.ndarray:
    """Chain DIS flow frame to frame, sampled (bilinearly) at the points: (T, N, 2)."""
    dis = cv2.DISOpticalFlow_create(preset)
    xy = np.zeros((len(frames), *query_xy.shape))
    xy[0] = query_xy
    prev = cv2.cvtColor(frames[0], cv2.COLOR_RGB2GRAY)
    for k in range(1, len(frames)):
        cur = cv2.cvtColor(frames[k], cv2.COLOR_RGB2GRAY)
        flow = dis.calc(prev, cur, None)
        p = (xy[k - 1] - 0.5).astype(np.float32)
        fx = cv2.remap(flow[..., 0], p[:, 0:1], p[:, 1:2], cv2.INTER_LINEAR)
        fy = cv2.remap(flow[..., 1], p[:, 0:1], p[:, 1:2], cv2.INTER_LINEAR)
        xy[k] = xy[k - 1] + np.concatenate([fx, fy], axis=1)
        prev = cur
    return xy


def _errors(xy: np.ndarray, gt: np.ndarray, gt_visible: np.ndarray) -> tuple[float, float]:
    err = np.linalg.norm(xy - gt, axis=-1)[gt_visible]
    return float(np.median(err)), float(np.percentile(err, 95))


def _decode_fps(session, folder: Path, n_frames: int) -> tuple[float, float]:
    write_session(session, folder)
    images = ImageFolder.open(folder / "images")
    masks = numbered_images(folder / "masks")
    _, w_img, _ = _timed(lambda: [None for _ in images])
    mask_paths = list(masks.values())
    _, w_mask, _ = _timed(lambda: [read_mask(p, images.size) for p in mask_paths])
    return n_frames / w_img, n_frames / w_mask


def bench_session(s, n_points: int) -> tuple[dict[str, tuple[float, ...]], tuple[float, ...]]:
    """Accuracy and speed of each method on one session."""
    rendered = [s.render(k) for k in range(s.n_frames)]
    frames = [f for f, _ in rendered]
    masks = [m for _, m in rendered]
    tissue = s.annotation.indices("tissue")
    gt = s.tracks.xy[:, tissue]
    gv = s.tracks.visible[:, tissue]
    q = s.annotation.xy[tissue]
    sel = np.arange(min(n_points, tissue.size))
    T = s.n_frames
    rows: dict[str, tuple[float, ...]] = {}

    def lk(use_masks: bool, points: np.ndarray):
        return LKTracker().track(
            lambda: iter(frames), T, q[points], 0, (lambda: iter(masks)) if use_masks else None
        )

    for name, use_masks in (("LK + masks", True), ("LK, no masks", False)):
        res = lk(use_masks, np.arange(tissue.size))
        med, p95 = _errors(res.xy, gt, gv)
        hidden = ~gv
        recall = float((~res.visible[hidden]).mean()) if hidden.any() else float("nan")
        _, wall, cpu = _timed(lambda use_masks=use_masks: lk(use_masks, sel))
        rows[name] = (med, p95, recall, T / wall, T / cpu)
    # Everything the pipeline asks for: tissue points by LK with masks, tool from the masks.
    sub = Annotation(
        frame=s.annotation.frame,
        landmarks=tuple(
            lm
            for i, lm in enumerate(s.annotation.landmarks)
            if lm.role != "tissue" or i in set(tissue[sel].tolist())
        ),
    )
    _, wall, cpu = _timed(
        lambda: track_landmarks(sub, lambda: iter(frames), T, lambda: iter(masks))
    )
    rows["track_landmarks"] = (float("nan"),) * 3 + (T / wall, T / cpu)
    for name, preset in (
        ("DIS ultrafast", cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST),
        ("DIS medium", cv2.DISOPTICAL_FLOW_PRESET_MEDIUM),
    ):
        xy = dis_track(frames, q, preset)
        med, p95 = _errors(xy, gt, gv)
        _, wall, cpu = _timed(lambda preset=preset: dis_track(frames, q[sel], preset))
        rows[name] = (med, p95, float("nan"), T / wall, T / cpu)

    poses, wall, _ = _timed(lambda: tool_poses_from_masks(masks))
    fused = fuse_tool_landmarks(s.annotation, poses, s.size)
    raw_err = np.linalg.norm(poses.tip - s.tool_xy, axis=1)
    fused_err = np.linalg.norm(fused.xy[:, 0] - s.tool_xy, axis=1)
    ang = np.degrees(np.abs(wrap_angle(poses.angle - s.tool_angle)))
    tool = (
        float(np.median(raw_err)),
        float(np.median(fused_err)),
        float(np.percentile(fused_err, 95)),
        float(np.median(ang)),
        float(poses.ok.mean()),
        T / wall,
    )
    return rows, tool


def _fmt(v: float, spec: str, width: int) -> str:
    return f"{v:{width}{spec}}" if np.isfinite(v) else f"{'-':>{width}}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--sessions", type=int, default=3)
    ap.add_argument("--frames", type=int, default=156)
    ap.add_argument("--points", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    cfg = SceneConfig(n_frames=args.frames)
    sessions = make_demonstrations(args.sessions, seed=args.seed, config=cfg)
    print(
        f"{args.sessions} synthetic sessions x {args.frames} frames, {cfg.width}x{cfg.height}, "
        f"noise sigma {cfg.noise_sigma}, flicker +-{cfg.flicker:.0%}; speed for "
        f"{args.points} tissue points, frames in memory (decode excluded), "
        f"{os.cpu_count()} CPU cores\n"
    )
    per: dict[str, list[tuple[float, ...]]] = {}
    tool_rows = []
    for s in sessions:
        rows, tool = bench_session(s, args.points)
        for k, v in rows.items():
            per.setdefault(k, []).append(v)
        tool_rows.append(tool)

    print(
        f"{'tissue points':<17}{'median px':>10}{'p95 px':>9}{'recall':>8}"
        f"{'fps wall':>10}{'fps cpu':>9}"
    )
    for name, vals in per.items():
        a = np.array(vals)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns stay NaN
            m = np.nanmean(a, axis=0)
        print(
            f"{name:<17}{_fmt(m[0], '.3f', 10)}{_fmt(m[1], '.3f', 9)}{_fmt(m[2], '.3f', 8)}"
            f"{np.median(a[:, 3]):10.0f}{np.median(a[:, 4]):9.0f}"
        )
    t = np.array(tool_rows)
    print(
        f"\ntool from masks: tip median {np.mean(t[:, 1]):.2f} px (p95 {np.mean(t[:, 2]):.2f}) "
        f"fused with the annotation; raw extreme point {np.mean(t[:, 0]):.2f} px (the jaws end "
        f"3 px past the tip landmark); angle median {np.mean(t[:, 3]):.3f} deg; "
        f"pose found in {np.mean(t[:, 4]):.0%} of frames; {np.median(t[:, 5]):.0f} masks/s"
    )
    with tempfile.TemporaryDirectory() as tmp:
        img_fps, mask_fps = _decode_fps(sessions[0], Path(tmp) / "session", args.frames)
    print(
        f"decode from disk (PNG, {cfg.width}x{cfg.height}): frames {img_fps:.0f}/s, "
        f"masks {mask_fps:.0f}/s"
    )
    print("(fps cpu: frames per CPU-second, all threads; fps wall: per elapsed second)")


if __name__ == "__main__":
    main()
