"""Accuracy of the tool-pose prediction on synthetic sessions with exact ground truth.

Run by hand: ``python benchmarks/bench_accuracy.py [--family own|regional] [--tracks gt|lk]
[--sessions 5] [--online]``.

``--family own`` (the default) makes the scenes with :mod:`tt_viz.synthetic`, whose assumptions
match the model's; ``--family regional`` with :mod:`tt_viz.synthetic_regional`, which breaks them
(region-local motion, the tool defined in the working region's frame, paces within +-10 %, a
camera zoom).

1. Cross-session protocol, leave one session out (train on the others, test on the unseen one),
   for every choice of held-out session: the TP-GMM in the tissue frame (the default), in tissue +
   image frames, and the same model fit in image coordinates only. Targets: test position
   <= 10 px, angle <= 3°, test/train <= 2, and the TP-GMM at least 3x better on test position
   than image-only.
2. The paper's single-session protocol (156 frames, the last 28 held out), beside the paper's
   figures (12.97 / 67.69 px, 1.93 / 5.48°).
3. With ``--online``: leave one session out, the offline prediction against the online one
   (:mod:`tt_viz.online`) 5, 10 and 20 frames ahead and the plain baseline (phase of the nearest
   point of the time model's mean curve, nominal rate). Target on the regional family: online
   10 frames ahead at least 2x better than offline and <= 5 px.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

from tt_viz.evaluate import session_errors
from tt_viz.interaction import ToolTissueModel
from tt_viz.online import OnlinePredictor
from tt_viz.pipeline import SessionInput, Settings, run_pipeline
from tt_viz.synthetic import make_demonstrations
from tt_viz.synthetic_regional import make_regional_demonstrations

FAMILIES = {"own": make_demonstrations, "regional": make_regional_demonstrations}

PAPER = {"train": (12.97, 1.93), "test": (67.69, 5.48)}


def _inputs(scenes, held_out: int | None, tracks: dict) -> list[SessionInput]:
    return [
        replace(SessionInput.from_scene(s, held_out=i == held_out), tracks=tracks[s.name])
        for i, s in enumerate(scenes)
    ]


def _lk_tracks(scenes) -> dict:
    from tt_viz.tracking import track_landmarks

    out = {}
    for s in scenes:
        out[s.name] = track_landmarks(
            s.annotation,
            lambda s=s: (rgb for rgb, _ in s.iter_frames()),
            s.config.n_frames,
            masks=lambda s=s: (m for _, m in s.iter_frames()),
        )
    return out


def cross_session(scenes, tracks, n_components: int) -> None:
    print(f"\n== Cross-session protocol: leave one of {len(scenes)} sessions out")
    print(
        f"{'held out':<14}{'model':<16}{'train px':>10}{'test px':>10}{'train °':>9}"
        f"{'test °':>8}{'ratio':>7}"
    )
    variants = {
        "tissue": {"frames": ("tissue",)},
        "tissue scaled": {"frames": ("tissue",), "scale": True},
        "tissue+image": {"frames": ("tissue", "image")},
        "image only": {"frames": ("image",)},
    }
    rows: dict[str, list] = {label: [] for label in variants}
    for h in range(len(scenes)):
        for label, params in variants.items():
            model = ToolTissueModel(n_components=n_components, **params)
            m = run_pipeline(_inputs(scenes, h, tracks), model).metrics
            tr, te = m["train"], m["test"]
            rows[label].append(
                (tr["position_px"], te["position_px"], tr["angle_deg"], te["angle_deg"])
            )
            print(
                f"{scenes[h].name:<14}{label:<16}{tr['position_px']:>10.2f}"
                f"{te['position_px']:>10.2f}{tr['angle_deg']:>9.2f}{te['angle_deg']:>8.2f}"
                f"{te['position_px'] / tr['position_px']:>7.2f}"
            )
    print("\nmean over held-out choices:")
    for label in variants:
        r = np.mean(rows[label], axis=0)
        print(
            f"  {label:<14} train {r[0]:6.2f} px / {r[2]:5.2f}°   test {r[1]:6.2f} px / "
            f"{r[3]:5.2f}°   test/train {r[1] / r[0]:.2f}   "
            f"worst test {np.max(rows[label], 0)[1]:.2f} px"
        )
    tp = np.mean(rows["tissue"], axis=0)
    im = np.mean(rows["image only"], axis=0)
    print(f"image-only / TP-GMM (tissue frame) test position error: {im[1] / tp[1]:.2f}x")
    checks = {
        "test position <= 10 px": tp[1] <= 10,
        "test angle <= 3°": tp[3] <= 3,
        "test/train <= 2": tp[1] / tp[0] <= 2,
        "TP-GMM >= 3x better than image only": im[1] / tp[1] >= 3,
    }
    for name, ok in checks.items():
        print(f"  [{'ok' if ok else 'MISSED'}] {name}")


def single_session(scene, tracks, n_components: int) -> None:
    print(f"\n== Paper protocol: one session ({scene.config.n_frames} frames), last 28 held out")
    model = ToolTissueModel(n_components=n_components)
    m = run_pipeline(_inputs([scene], None, tracks), model, Settings(test_frames=28)).metrics
    print(f"{'':<10}{'ours px':>9}{'paper px':>10}{'ours °':>8}{'paper °':>9}")
    for split in ("train", "test"):
        s = m[split]
        print(
            f"{split:<10}{s['position_px']:>9.2f}{PAPER[split][0]:>10.2f}"
            f"{s['angle_deg']:>8.2f}{PAPER[split][1]:>9.2f}"
        )
    print(
        f"test/train position ratio: ours {m['test']['position_ratio']:.2f}x, paper 5.2x "
        "(the held-out frames lie beyond the training times: GMR extrapolates)"
    )


HORIZONS = (5, 10, 20)


def online_rows(
    scenes, tracks: dict, n_components: int, horizons: tuple[int, ...] = HORIZONS
) -> list[dict[str, float]]:
    """Leave one session out: per held-out session, the mean test position error (px) offline,
    online (``online_<K>``) and of the nearest-template baseline (``nearest_<K>``) per horizon,
    over the frames where the tool was seen (fallback frames included, as in metrics.json)."""
    rows = []
    baseline = OnlinePredictor("nearest", offset=False, n_align=0)
    for h in range(len(scenes)):
        model = ToolTissueModel(n_components=n_components)
        run = run_pipeline(_inputs(scenes, h, tracks), model, Settings(horizons=horizons))
        r = run.sessions[h]
        d = r.demonstration
        row = {"session": scenes[h].name, "offline": run.metrics["test"]["position_px"]}
        for k in horizons:
            row[f"online_{k}"] = run.metrics["online"]["horizons"][str(k)]["test"]["position_px"]
            o = baseline.fit(model).predict(d, k)
            e = session_errors(
                o.pose.xy, o.pose.angle, d.tool_xy, d.tool_angle, r.test, d.tool_visible
            )
            row[f"nearest_{k}"] = float(np.nanmean(e.position_px))
        rows.append(row)
    return rows


def online(scenes, tracks, n_components: int) -> None:
    print(f"\n== Online prediction: leave one of {len(scenes)} sessions out, test position px")
    rows = online_rows(scenes, tracks, n_components)
    keys = ["offline"] + [f"{m}_{k}" for m in ("online", "nearest") for k in HORIZONS]
    print(f"{'held out':<14}" + "".join(f"{k:>11}" for k in keys))
    for r in rows:
        print(f"{r['session']:<14}" + "".join(f"{r[k]:>11.2f}" for k in keys))
    mean = {k: float(np.mean([r[k] for r in rows])) for k in keys}
    print(f"{'mean':<14}" + "".join(f"{mean[k]:>11.2f}" for k in keys))
    for k in HORIZONS:
        print(
            f"  K={k:<3} offline/online {mean['offline'] / mean[f'online_{k}']:.2f}x   "
            f"offline/nearest {mean['offline'] / mean[f'nearest_{k}']:.2f}x"
        )
    checks = {
        "online K=10 >= 2x better than offline": mean["offline"] / mean["online_10"] >= 2,
        "online K=10 <= 5 px": mean["online_10"] <= 5,
    }
    for name, ok in checks.items():
        print(f"  [{'ok' if ok else 'MISSED'}] {name}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--family", choices=tuple(FAMILIES), default="own")
    parser.add_argument("--tracks", choices=("gt", "lk"), default="gt")
    parser.add_argument("--sessions", type=int, default=5)
    parser.add_argument("--components", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--online", action="store_true", help="Only the online section.")
    args = parser.parse_args()
    t0 = time.perf_counter()
    scenes = FAMILIES[args.family](args.sessions, n_frames=156, seed=args.seed)
    tracks = {s.name: s.tracks for s in scenes} if args.tracks == "gt" else _lk_tracks(scenes)
    family = "" if args.family == "own" else f"{args.family} "
    print(
        f"{args.sessions} {family}synthetic sessions x 156 frames, tracks: {args.tracks} "
        f"({time.perf_counter() - t0:.1f} s to make)"
    )
    if args.online:
        online(scenes, tracks, args.components)
    else:
        cross_session(scenes, tracks, args.components)
        single_session(scenes[0], tracks, args.components)
    print(f"\ntotal {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
