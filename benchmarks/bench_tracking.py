"""Point tracking on synthetic scenes and on real tissue texture, every candidate in one run.

Run by hand::

    .venv/bin/python benchmarks/bench_tracking.py [--sessions 2] [--frames 156] [--points 30]
                                                  [--texture-frames 60] [--fast]
                                                  [--only synthetic|texture|instruments]

Two sets, each with exact ground truth:

- *synthetic*: the project's own scenes (640 x 512, procedural texture, noise, flicker, a tool
  sweeping over the tissue, masks);
- *real texture*: real in-vivo frames (the frame shipped in the package, and the shared clip's
  frames where ``../shared`` is there) under known smooth non-rigid motion, with illumination
  changes, moving specular highlights, blur and haze, and a composited tool with its mask
  (``tt_viz.synthetic.real_texture_suite``: one sequence per stress and one with all).

Candidates: tt-viz's ``LKTracker`` with the tool masks and without them; plain pyramidal LK
(21 x 21, 3 levels, no checks); OpenCV's RLOF (contrib, one point per call); DIS (ultrafast,
medium) and Farnebäck dense flow sampled at the points; CSRT per point (``--fast`` leaves out
RLOF and CSRT, which run at about 1 frame/s). Only tt-viz's tracker uses masks or declares
occlusion. RLOF and CSRT need OpenCV's contrib build (the ``baselines`` extra, in place of the
plain build: see docs/tracking.md); without it the run skips them and says so.

Per candidate and set: median and 95th percentile end-point error over the (frame, point) pairs
the ground truth shows, STIR's delta_avg (mean share within 4, 8, 16, 32, 64 px), TAP-Vid's
average Jaccard (AJ) and occlusion accuracy (OA), visible recall (visible pairs marked visible),
occlusion recall (hidden pairs marked hidden), frames per second (wall clock, frames in memory,
decode excluded). The query frame is left out of the scores. Below: the real-texture sequences
one by one for tt-viz against plain LK (issue 7's targets: delta_avg at least plain LK's and
median no larger; visible recall >= 0.95 where illumination and highlights change and nothing
occludes; occlusion recall >= 0.9 under the tool); then the instrument sequences
(``tt_viz.synthetic.instrument_suite``, issue 22): points on two instruments labelled tissue
(wrong role), the tool's tip and shaft landmarks without masks at two speeds, and a wide tool
passing over the tissue (visible recall after the points come out from under it, frames until
they are marked visible again); the tool pose from masks, and decoding speed. ``--only`` runs
one part.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from tt_viz.geometry import wrap_angle
from tt_viz.io.frames import ImageFolder, numbered_images, read_mask
from tt_viz.synthetic import (
    BODY_POINTS,
    TOOL_LANDMARKS,
    SceneConfig,
    WarpedSequence,
    default_bases,
    instrument_suite,
    make_demonstrations,
    real_texture_suite,
    write_session,
)
from tt_viz.tracking import LKTracker, fuse_tool_landmarks, tool_poses_from_masks
from tt_viz.tracking.base import PointTracker
from tt_viz.tracking.baselines import (
    CSRTTracker,
    DenseFlowTracker,
    PlainLKTracker,
    RLOFTracker,
    missing_contrib,
)
from tt_viz.tracking.metrics import TrackingScores, score_tracks


class Clip:
    """One sequence in memory with its ground truth: frames (T, H, W, 3), masks (T, H, W),
    points (T, N, 2), visible (T, N)."""

    def __init__(self, name: str, frames, masks, points, visible) -> None:
        self.name = name
        self.frames = list(frames)
        self.masks = list(masks)
        self.points = np.asarray(points, dtype=np.float64)
        self.visible = np.asarray(visible, dtype=bool)

    @property
    def n_frames(self) -> int:
        return len(self.frames)


def candidates(fast: bool) -> dict[str, tuple[PointTracker, bool]]:
    """Name -> (tracker, whether it is given the tool masks); RLOF and CSRT only where this
    OpenCV build has them (see :func:`skipped`)."""
    out: dict[str, tuple[PointTracker, bool]] = {
        "tt-viz LK + masks": (LKTracker(), True),
        "tt-viz LK, no masks": (LKTracker(), False),
        "plain LK": (PlainLKTracker(), False),
        "DIS ultrafast": (DenseFlowTracker("dis-ultrafast"), False),
        "DIS medium": (DenseFlowTracker("dis-medium"), False),
        "Farneback": (DenseFlowTracker("farneback"), False),
    }
    if not fast:
        missing = missing_contrib()
        for name, tracker in (("RLOF", RLOFTracker()), ("CSRT", CSRTTracker())):
            if name not in missing:
                out[name] = (tracker, False)
    return out


def skipped(fast: bool) -> list[str]:
    """The candidates :func:`candidates` leaves out, each with why."""
    if fast:
        return [f"{name}: left out by --fast" for name in ("RLOF", "CSRT")]
    return list(missing_contrib().values())


def run_candidate(
    tracker: PointTracker, clip: Clip, use_masks: bool
) -> tuple[np.ndarray, np.ndarray, float]:
    """Track the clip's frame-0 points; positions (T, N, 2), visibility (T, N), seconds."""
    masks: Callable | None = (lambda: iter(clip.masks)) if use_masks else None
    t0 = time.perf_counter()
    res = tracker.track(lambda: iter(clip.frames), clip.n_frames, clip.points[0], 0, masks)
    return res.xy, res.visible, time.perf_counter() - t0


def pooled_scores(runs: list[tuple[Clip, np.ndarray, np.ndarray]]) -> TrackingScores:
    """Scores over all clips at once (their points side by side; clips of one set share T)."""
    lengths = {c.n_frames for c, _, _ in runs}
    if len(lengths) != 1:
        raise ValueError("clips of one set must have the same number of frames")
    xy = np.concatenate([xy for _, xy, _ in runs], axis=1)
    vis = np.concatenate([v for _, _, v in runs], axis=1)
    gt = np.concatenate([c.points for c, _, _ in runs], axis=1)
    gv = np.concatenate([c.visible for c, _, _ in runs], axis=1)
    return score_tracks(xy, vis, gt, gv, exclude_frame=0)


def synthetic_clips(n_sessions: int, n_frames: int, n_points: int, seed: int) -> list[Clip]:
    sessions = make_demonstrations(n_sessions, seed=seed, config=SceneConfig(n_frames=n_frames))
    clips = []
    for s in sessions:
        rendered = [s.render(k) for k in range(s.n_frames)]
        tissue = s.annotation.indices("tissue")[:n_points]
        clips.append(
            Clip(
                s.name,
                [f for f, _ in rendered],
                [m for _, m in rendered],
                s.tracks.xy[:, tissue],
                s.tracks.visible[:, tissue],
            )
        )
    return clips


def texture_clips(n_frames: int, seed: int) -> list[Clip]:
    return [
        Clip(s.name, s.frames, s.masks, s.points, s.visible)
        for s in real_texture_suite(n_frames=n_frames, seed=seed)
    ]


def _fmt(v: float, spec: str, width: int) -> str:
    return f"{v:{width}{spec}}" if np.isfinite(v) else f"{'-':>{width}}"


HEADER = (
    f"{'':<22}{'median px':>10}{'p95 px':>9}{'delta_avg':>10}{'AJ':>7}{'OA':>7}{'vis rec':>9}"
    f"{'occ rec':>9}{'fps':>8}"
)


def _row(name: str, sc: TrackingScores, fps: float | None = None) -> str:
    return (
        f"{name:<22}{_fmt(sc.median_px, '.3f', 10)}{_fmt(sc.p95_px, '.2f', 9)}"
        f"{_fmt(sc.delta_avg, '.3f', 10)}{_fmt(sc.average_jaccard, '.3f', 7)}"
        f"{_fmt(sc.occlusion_accuracy, '.3f', 7)}{_fmt(sc.visible_recall, '.3f', 9)}"
        f"{_fmt(sc.occlusion_recall, '.3f', 9)}" + (f"{fps:8.0f}" if fps is not None else "")
    )


def bench_set(
    title: str, clips: list[Clip], cands: dict[str, tuple[PointTracker, bool]]
) -> dict[str, list[tuple[Clip, np.ndarray, np.ndarray]]]:
    """Run every candidate on every clip; print one pooled row per candidate."""
    print(f"\n{title}")
    print(HEADER)
    results: dict[str, list[tuple[Clip, np.ndarray, np.ndarray]]] = {}
    for name, (tracker, use_masks) in cands.items():
        runs, seconds, frames = [], 0.0, 0
        for clip in clips:
            xy, vis, dt = run_candidate(tracker, clip, use_masks)
            runs.append((clip, xy, vis))
            seconds += dt
            frames += clip.n_frames
        results[name] = runs
        print(_row(name, pooled_scores(runs), frames / seconds), flush=True)
    return results


def per_sequence(results: dict[str, list[tuple[Clip, np.ndarray, np.ndarray]]]) -> None:
    print("\nreal texture, one sequence at a time (tt-viz LK with masks / plain LK)")
    print(
        f"{'sequence':<14}{'median px':>16}{'delta_avg':>16}{'AJ':>16}{'vis rec':>16}"
        f"{'occ rec':>10}{'hidden':>8}"
    )
    ours = results["tt-viz LK + masks"]
    plain = results["plain LK"]
    for (clip, xy, vis), (_, pxy, pvis) in zip(ours, plain, strict=True):
        a = score_tracks(xy, vis, clip.points, clip.visible, exclude_frame=0)
        b = score_tracks(pxy, pvis, clip.points, clip.visible, exclude_frame=0)
        print(
            f"{clip.name:<14}{a.median_px:8.3f} /{b.median_px:6.3f}"
            f"{a.delta_avg:8.3f} /{b.delta_avg:6.3f}"
            f"{a.average_jaccard:8.3f} /{b.average_jaccard:6.3f}"
            f"{a.visible_recall:8.3f} /{b.visible_recall:6.3f}"
            f"{_fmt(a.occlusion_recall, '.3f', 10)}{(~clip.visible[1:]).mean():8.1%}"
        )


def reacquired_after(visible: np.ndarray, truth_visible: np.ndarray) -> np.ndarray:
    """Each time a point comes out from under the tool (hidden in the truth on one frame, seen
    on the next): the frames until the tracker marks it visible again, within that stretch of
    truth-visible frames (0: at once; inf: not within it)."""
    waits = []
    for i in range(truth_visible.shape[1]):
        g, v = truth_visible[:, i], visible[:, i]
        starts = np.flatnonzero(g[1:] & ~g[:-1]) + 1
        for t in starts:
            end = t + int(np.argmin(g[t:])) if not g[t:].all() else len(g)
            seen = np.flatnonzero(v[t:end])
            waits.append(float(seen[0]) if seen.size else np.inf)
    return np.array(waits)


def _track_seq(tracker, seq: WarpedSequence, q, *, masks: bool = False, groups=None):
    m = (lambda: iter(seq.masks)) if masks else None
    return tracker.track(lambda: iter(seq.frames), seq.n_frames, q, 0, m, groups=groups)


IHEADER = f"{'':<30}{'median px':>10}{'p95 px':>9}{'delta_avg':>10}{'AJ':>7}{'OA':>7}{'vis rec':>9}"


def _irow(name: str, sc: TrackingScores) -> str:
    return (
        f"{name:<30}{_fmt(sc.median_px, '.3f', 10)}{_fmt(sc.p95_px, '.2f', 9)}"
        f"{_fmt(sc.delta_avg, '.3f', 10)}{_fmt(sc.average_jaccard, '.3f', 7)}"
        f"{_fmt(sc.occlusion_accuracy, '.3f', 7)}{_fmt(sc.visible_recall, '.3f', 9)}"
    )


def wrong_role(seq: WarpedSequence) -> None:
    """Points on both instruments labelled tissue, tracked beside the tissue points."""
    on = [seq.on_instrument(i, BODY_POINTS) for i in range(len(seq.instruments))]
    pts = np.concatenate([seq.points] + [p for p, _ in on], axis=1)
    vis = np.concatenate([seq.visible] + [v for _, v in on], axis=1)
    n_t = seq.points.shape[1]
    print(
        f"\nwrong role ({seq.name}): {pts.shape[1] - n_t} points on {len(on)} instruments "
        f"labelled tissue, beside {n_t} tissue points"
    )
    print(IHEADER)
    runs = [
        ("tt-viz LK + masks", LKTracker(), True),
        ("tt-viz LK, no masks", LKTracker(), False),
        ("plain LK", PlainLKTracker(), False),
    ]
    for name, tracker, masks in runs:
        res = _track_seq(tracker, seq, pts[0], masks=masks)
        for part, sl in (("instrument pts", slice(n_t, None)), ("tissue pts", slice(0, n_t))):
            sc = score_tracks(res.xy[:, sl], res.visible[:, sl], pts[:, sl], vis[:, sl],
                              exclude_frame=0)  # fmt: skip
            print(_irow(f"{name}: {part}", sc), flush=True)


def tool_without_masks(seqs: list[WarpedSequence]) -> None:
    """The tool's tip and shaft landmarks as a group of their own beside the tissue, no masks."""
    print("\ntool tip and shaft without masks (3 landmarks as a user places them, own group)")
    print(IHEADER)
    pooled: dict[str, list] = {"tt-viz LK": [], "plain LK": []}
    for seq in seqs:
        lm, lv = seq.on_instrument(0, TOOL_LANDMARKS)
        n_t = seq.points.shape[1]
        q = np.concatenate([seq.query_xy, lm[0]])
        groups = np.r_[np.zeros(n_t, np.intp), np.ones(len(TOOL_LANDMARKS), np.intp)]
        speed = np.linalg.norm(np.diff(lm, axis=0), axis=-1)
        for name, tracker in (("tt-viz LK", LKTracker()), ("plain LK", PlainLKTracker())):
            res = _track_seq(tracker, seq, q, groups=groups)
            xy, v = res.xy[:, n_t:], res.visible[:, n_t:]
            pooled[name].append((xy, v, lm, lv))
            sc = score_tracks(xy, v, lm, lv, exclude_frame=0)
            label = f"{seq.name} ({np.median(speed):.0f}/{speed.max():.0f} px/f): {name}"
            print(_irow(label, sc), flush=True)
    for name, runs in pooled.items():
        cat = [np.concatenate([r[j] for r in runs], axis=1) for j in range(4)]
        print(_irow(f"all three: {name}", score_tracks(*cat, exclude_frame=0)))


def sweep(seqs: list[WarpedSequence]) -> None:
    """A wide tool crosses the tissue and leaves: are the points it covered found again?"""
    hidden = np.concatenate([~s.visible for s in seqs], axis=1)
    print(
        f"\nsweep ({len(seqs)} seeds x {seqs[0].n_frames} frames, with masks): "
        f"{int(hidden.any(0).sum())} of {hidden.shape[1]} points covered, "
        f"{hidden.mean():.1%} of the pairs hidden"
    )
    print(
        f"{IHEADER}{'occ rec':>9}  reacquired after (median / <=3 frames / worst); visible "
        "recall after uncovering"
    )
    for name, tracker, masks in (
        ("tt-viz LK + masks", LKTracker(), True),
        ("plain LK", PlainLKTracker(), False),
    ):
        runs = [_track_seq(tracker, s, s.query_xy, masks=masks) for s in seqs]
        xy = np.concatenate([r.xy for r in runs], axis=1)
        vis = np.concatenate([r.visible for r in runs], axis=1)
        gt = np.concatenate([s.points for s in seqs], axis=1)
        gv = np.concatenate([s.visible for s in seqs], axis=1)
        sc = score_tracks(xy, vis, gt, gv, exclude_frame=0)
        wait = reacquired_after(vis, gv)
        # Visible pairs of the covered points after their first uncovering.
        after = gv & (np.cumsum(~gv, axis=0) > 0)
        print(
            f"{_irow(name, sc)}{_fmt(sc.occlusion_recall, '.3f', 9)}  "
            f"{np.median(wait):.0f} / {(wait <= 3).mean():.0%} / {wait.max():.0f} "
            f"({wait.size} uncoverings); {vis[after].mean():.3f}",
            flush=True,
        )


def instruments(n_frames: int, seed: int) -> None:
    seqs = {s.name: s for s in instrument_suite(n_frames=n_frames, seed=seed)}
    tool = real_texture_suite(n_frames=n_frames, seed=seed, names=["tool"])[0]
    print(f"\ninstrument sequences: {', '.join(seqs)} x {n_frames} frames (sweep 1.5x)")
    wrong_role(seqs["two_tools"])
    tool_without_masks([tool, seqs["fast_tool"], seqs["two_tools"]])
    sweeps = [seqs["sweep"]] + [
        instrument_suite(n_frames=n_frames, seed=seed + 10 * j, names=["sweep"])[0] for j in (1, 2)
    ]
    sweep(sweeps)


def tool_from_masks(n_frames: int, seed: int) -> None:
    s = make_demonstrations(1, seed=seed, config=SceneConfig(n_frames=n_frames))[0]
    masks = [s.render(k)[1] for k in range(s.n_frames)]
    t0 = time.perf_counter()
    poses = tool_poses_from_masks(masks)
    wall = time.perf_counter() - t0
    fused = fuse_tool_landmarks(s.annotation, poses, s.size)
    raw_err = np.linalg.norm(poses.tip - s.tool_xy, axis=1)
    fused_err = np.linalg.norm(fused.xy[:, 0] - s.tool_xy, axis=1)
    ang = np.degrees(np.abs(wrap_angle(poses.angle - s.tool_angle)))
    print(
        f"\ntool from masks (synthetic): tip median {np.median(fused_err):.2f} px "
        f"(p95 {np.percentile(fused_err, 95):.2f}) fused with the annotation; raw extreme point "
        f"{np.median(raw_err):.2f} px; angle median {np.median(ang):.3f} deg; pose found in "
        f"{poses.ok.mean():.0%} of frames; {s.n_frames / wall:.0f} masks/s"
    )
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "session"
        write_session(s, folder)
        images = ImageFolder.open(folder / "images")
        t0 = time.perf_counter()
        for _ in images:
            pass
        img_fps = s.n_frames / (time.perf_counter() - t0)
        paths = list(numbered_images(folder / "masks").values())
        t0 = time.perf_counter()
        for p in paths:
            read_mask(p, images.size)
        mask_fps = s.n_frames / (time.perf_counter() - t0)
    print(f"decode from disk (PNG, 640x512): frames {img_fps:.0f}/s, masks {mask_fps:.0f}/s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--sessions", type=int, default=2)
    ap.add_argument("--frames", type=int, default=156)
    ap.add_argument("--points", type=int, default=30)
    ap.add_argument("--texture-frames", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fast", action="store_true", help="leave out RLOF and CSRT (slow)")
    ap.add_argument(
        "--only",
        choices=["synthetic", "texture", "instruments"],
        help="run one part only (default: all)",
    )
    args = ap.parse_args()
    cands = candidates(args.fast)
    n_bases = len(default_bases())
    print(
        f"{os.cpu_count()} CPU cores; {args.points} points a sequence; frames in memory; "
        f"real-texture bases: {n_bases} real frame(s)"
    )
    for why in skipped(args.fast):
        print(f"skipped: {why}")
    if args.only in (None, "synthetic"):
        bench_set(
            f"synthetic: {args.sessions} sessions x {args.frames} frames (own generator)",
            synthetic_clips(args.sessions, args.frames, args.points, args.seed),
            cands,
        )
    if args.only in (None, "texture"):
        clips = texture_clips(args.texture_frames, args.seed)
        results = bench_set(
            f"real texture: {len(clips)} sequences x {args.texture_frames} frames "
            f"({', '.join(c.name for c in clips)})",
            clips,
            cands,
        )
        per_sequence(results)
    if args.only in (None, "instruments"):
        instruments(args.texture_frames, args.seed)
    if args.only is None:
        tool_from_masks(args.frames, args.seed)


if __name__ == "__main__":
    main()
