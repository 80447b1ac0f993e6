"""Does the tissue frame mean the same tissue direction in every session?

Run by hand: ``python benchmarks/bench_frame_offset.py [--family deforming|regional|own]
[--sessions 5] [--seed 0]``.

On synthetic sessions with exact ground-truth tracks the tissue's true rotation per frame is
known (the scene's global similarity ``G(k)``). A frame that follows the tissue keeps a constant
angle to it; what matters across sessions is that this *offset* is the same in every session:
a held-out session whose frame is turned by d° against the training sessions' gets every
predicted pose turned by d° about the tissue centre. Per session: the circular mean over its
frames of (frame angle - true rotation), and the standard deviation about it (the frame's jitter
through time). Frames compared, on the same tracks:

- ``per-frame PCA``: the paper's frame, each frame's principal axes of the region means (sign
  kept frame to frame), the frame the plain reference uses;
- ``one reference frame``: the PCA axes of the first well-conditioned frame, carried by each
  frame's Kabsch rotation (tt-viz's frame before the layouts);
- ``own layout``: each session aligned to its own layout (the Procrustes mean of its frames);
- ``shared layout (held out)``: tt-viz's default, leave one session out: the held-out session
  aligned to the layout of the four training sessions (one offset per session, each measured in
  the fold that holds it out).

It also checks the frame's scale: per session the mean of the scaled frame's scale over the
true scale (the similarity's), whose spread across sessions is the scale's cross-session error.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

from tt_viz.geometry import wrap_angle
from tt_viz.learn.task_frames import tissue_scale
from tt_viz.pipeline import prepare_session, run_pipeline
from tt_viz.records import Settings
from tt_viz.synthetic import (
    make_deforming_demonstrations,
    make_demonstrations,
    make_regional_demonstrations,
    session_input,
)
from tt_viz.tissue.frames import tissue_frames

FAMILIES = {
    "deforming": make_deforming_demonstrations,
    "regional": make_regional_demonstrations,
    "own": make_demonstrations,
}


def true_rotation_scale(session) -> tuple[np.ndarray, np.ndarray]:
    """The tissue's global rotation (T,) and scale (T,) from the scene's similarities."""
    G = np.asarray(session.tissue_transform)
    return np.arctan2(G[:, 1, 0], G[:, 0, 0]), np.hypot(G[:, 0, 0], G[:, 1, 0])


def per_frame_pca(means: np.ndarray) -> np.ndarray:
    """The paper's frame angle per frame (T,): principal axis of the region means, its sign
    towards the later regions at frame 0 and kept frame to frame."""
    d = means - means.mean(axis=1, keepdims=True)
    evecs = np.linalg.eigh(np.einsum("tki,tkj->tij", d, d))[1][..., 1]  # (T, 2)
    K = means.shape[1]
    if np.sum((np.arange(K) - (K - 1) / 2) * (d[0] @ evecs[0])) < 0:
        evecs[0] = -evecs[0]
    for t in range(1, evecs.shape[0]):
        if evecs[t] @ evecs[t - 1] < 0:
            evecs[t] = -evecs[t]
    return np.arctan2(evecs[:, 1], evecs[:, 0])


def one_reference_frame(means: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """tt-viz's frame before the layouts: the PCA axes of the first frame whose conditioning is
    at least 0.2 (sign towards the later regions), turned by each frame's weighted Kabsch
    rotation from that frame."""
    d = means - means.mean(axis=1, keepdims=True)
    S = np.einsum("tki,tkj->tij", d, d)
    a, b, c = S[:, 0, 0], S[:, 0, 1], S[:, 1, 1]
    cond = np.hypot(a - c, 2 * b) / np.maximum(a + c, 1e-12)
    r = int(np.argmax(cond >= 0.2)) if (cond >= 0.2).any() else int(np.argmax(cond))
    theta = 0.5 * np.arctan2(2 * b[r], a[r] - c[r])
    K = means.shape[1]
    e1 = np.array([np.cos(theta), np.sin(theta)])
    if np.sum((np.arange(K) - (K - 1) / 2) * (d[r] @ e1)) < 0:
        theta += np.pi
    w = valid[r][None] * valid
    z = means[..., 0] + 1j * means[..., 1]
    zr = z[r][None] - (w * z[r][None]).sum(1, keepdims=True) / w.sum(1, keepdims=True)
    zt = z - (w * z).sum(1, keepdims=True) / w.sum(1, keepdims=True)
    return theta + np.angle((w * np.conj(zr) * zt).sum(axis=1))


def offsets(angle: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Circular mean (degrees) and standard deviation about it (degrees) of angle - truth."""
    diff = wrap_angle(angle - truth)
    mean = float(np.angle(np.mean(np.exp(1j * diff))))
    return float(np.degrees(mean)), float(np.degrees(np.std(wrap_angle(diff - mean))))


def measure(family: str, n_sessions: int, seed: int) -> dict[str, list[tuple[float, float]]]:
    """Per frame kind, per session: (offset, jitter), degrees; and the scale ratios."""
    scenes = FAMILIES[family](n_sessions, n_frames=156, seed=seed)
    settings = Settings()
    rows: dict[str, list[tuple[float, float]]] = {k: [] for k in KINDS}
    scale_rows: dict[str, list[float]] = {"own layout": [], "shared layout (held out)": []}
    truths = [true_rotation_scale(s) for s in scenes]
    for s, (rot, scale) in zip(scenes, truths, strict=True):
        p = prepare_session(session_input(s), settings)
        g = p.gaussians
        rows["per-frame PCA"].append(offsets(per_frame_pca(g.means), rot))
        rows["one reference frame"].append(offsets(one_reference_frame(g.means, g.valid), rot))
        own = tissue_frames(g.means, g.covariances, weights=g.valid)
        rows["own layout"].append(offsets(own.angle, rot))
        scale_rows["own layout"].append(float(np.mean(tissue_scale(own) / scale)))
    for h in range(len(scenes)):
        inputs = [replace(session_input(x), held_out=i == h) for i, x in enumerate(scenes)]
        run = run_pipeline(inputs, _one_component(), settings)
        frames = run.sessions[h].tissue_frames
        rows["shared layout (held out)"].append(offsets(frames.angle, truths[h][0]))
        scale_rows["shared layout (held out)"].append(
            float(np.mean(tissue_scale(frames) / truths[h][1]))
        )
    return rows, scale_rows


def _one_component():
    from tt_viz.learn.estimator import ToolTissueModel

    return ToolTissueModel(1)


KINDS = ("per-frame PCA", "one reference frame", "own layout", "shared layout (held out)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--family", choices=tuple(FAMILIES), default="deforming")
    parser.add_argument("--sessions", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    t0 = time.perf_counter()
    rows, scales = measure(args.family, args.sessions, args.seed)
    print(
        f"{args.sessions} {args.family} sessions x 156 frames (seed {args.seed}), ground-truth "
        "tracks: frame angle - true tissue rotation per session, degrees (offset / jitter)"
    )
    print(f"  {'frame':<26}" + "".join(f"{'s' + str(i):>13}" for i in range(args.sessions)))
    print(f"  {'':<26}" + "".join(f"{'':>13}" for _ in range(args.sessions)) + "   spread")
    for kind in KINDS:
        cells = "".join(f"{o:>7.2f} /{j:>4.2f}" for o, j in rows[kind])
        off = np.array([o for o, _ in rows[kind]])
        spread = np.degrees(np.ptp(np.unwrap(np.radians(off))))
        print(f"  {kind:<26}{cells}   {spread:6.2f}°")
    print("\n  scale of the scaled frame / true scale, per session (spread: max / min - 1)")
    for kind, ratios in scales.items():
        r = np.array(ratios)
        cells = "".join(f"{v:>13.4f}" for v in r)
        print(f"  {kind:<26}{cells}   {100 * (r.max() / r.min() - 1):5.2f} %")
    print(f"\ntotal {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
