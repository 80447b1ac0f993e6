"""Accuracy of the tool-pose prediction on synthetic sessions with exact ground truth.

Run by hand: ``python benchmarks/bench_accuracy.py [--family own|regional] [--tracks gt|lk]
[--sessions 5] [--online]``.

``--family own`` (the default) makes the scenes with :mod:`tt_viz.synthetic`, whose assumptions
match the model's; ``--family regional`` with :mod:`tt_viz.synthetic.regional`, which breaks them
(region-local motion, the tool defined in the working region's frame, paces within +-10 %, a
camera zoom).

Both tables come from :func:`accuracy_tables.protocol_rows` (which the tests run on a small
case): the plain reference (scikit-learn GaussianMixture + GMR in the similarity tissue frame),
tt-viz's default (components, regularisation, task frames and, for one session, the
extrapolation rule chosen by held-out prediction error on the training data; the chosen model
averaged with the frame sets scored within the selection's window), the chosen model alone
(``--no-average``) and each task-frame option at ``--components``, fitted on the same data.

1. Leave one session out, for every choice of held-out session. Targets: tt-viz's default no
   worse than the plain reference (position and angle), test/train <= 1.5, on the first family
   test position <= 8 px.
2. The paper's single-session protocol (156 frames, the last 28 held out), beside the paper's
   figures (12.97 / 67.69 px, 1.93 / 5.48°): the held-out frames lie beyond the training times,
   so this measures the extrapolation rule. Target: no worse than the plain reference.
3. With ``--online``: leave one session out, the model ``tt-viz run --horizon K`` fits (its
   settings selected on the training sessions), the offline prediction against the online one
   (:mod:`tt_viz.learn.online`) 5, 10 and 20 frames ahead, the nearest-template baseline (phase of
   the nearest point of the time model's mean curve, nominal rate, no offset) and the naive rule
   (:func:`accuracy_tables.naive_online`: the last observed pose moved along the training sessions'
   mean trajectory from its nearest point). Targets: online 10 frames ahead at least 2x better than
   offline, <= 4 px, and no worse than the naive rule.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np
from accuracy_tables import Row, loso_splits, naive_online, paper_split, protocol_rows

from tt_viz.learn.estimator import ToolTissueModel
from tt_viz.learn.evaluate import session_errors
from tt_viz.learn.online import OnlinePredictor
from tt_viz.learn.selection import ModelSelection
from tt_viz.pipeline import run_pipeline
from tt_viz.records import SessionInput, Settings
from tt_viz.synthetic import (
    make_deforming_demonstrations,
    make_demonstrations,
    make_regional_demonstrations,
    session_input,
)

FAMILIES = {
    "own": make_demonstrations,
    "regional": make_regional_demonstrations,
    "deforming": make_deforming_demonstrations,
}

PAPER = {"train": (12.97, 1.93), "test": (67.69, 5.48)}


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


def _print(rows: list[Row]) -> None:
    print(
        f"  {'model':<18}{'train px':>9}{'test px':>9}{'train °':>9}{'test °':>8}{'ratio':>7}"
        f"{'worst px':>10}"
    )
    for r in rows:
        print(
            f"  {r.model:<18}{r.train_px:>9.2f}{r.test_px:>9.2f}{r.train_deg:>9.2f}"
            f"{r.test_deg:>8.2f}{r.ratio:>7.2f}{r.worst_test_px:>10.2f}"
        )


def _checks(rows: list[Row], checks_px: float | None) -> None:
    by = {r.model: r for r in rows}
    ours, ref = by["tt-viz default"], by["plain reference"]
    checks = {
        "default position <= plain reference": ours.test_px <= ref.test_px,
        "default angle <= plain reference": ours.test_deg <= ref.test_deg,
    }
    if checks_px is not None:
        checks["default test/train <= 1.5"] = ours.ratio <= 1.5
        checks[f"default test position <= {checks_px:g} px"] = ours.test_px <= checks_px
    for name, ok in checks.items():
        print(f"  [{'ok' if ok else 'MISSED'}] {name}")


def _inputs(scenes, held_out: int | None, tracks: dict) -> list[SessionInput]:
    return [
        replace(session_input(s, held_out=i == held_out), tracks=tracks[s.name])
        for i, s in enumerate(scenes)
    ]


HORIZONS = (5, 10, 20)


def _test_px(result, xy, angle) -> float:
    """Mean test position error (px) of a pose per frame against a session's observed one."""
    d = result.demonstration
    e = session_errors(xy, angle, d.tool_xy, d.tool_angle, result.test, d.tool_visible)
    return float(np.nanmean(e.position_px))


def online_rows(
    scenes,
    tracks: dict,
    n_components: int,
    horizons: tuple[int, ...] = HORIZONS,
    *,
    select: bool = True,
) -> list[dict[str, float]]:
    """Leave one session out, the model as ``tt-viz run --horizon K`` fits it (settings chosen
    by the selection on the training sessions; ``select=False``: ``n_components`` in the tissue
    frame): per held-out session, the mean test position error (px) offline,
    online (``online_<K>``), of the nearest-template baseline (``nearest_<K>``) and of the
    naive rule (``naive_<K>``, :func:`accuracy_tables.naive_online`) per horizon, over the
    frames where the tool was seen (fallback frames included, as in metrics.json)."""
    rows = []
    baseline = OnlinePredictor("nearest", offset=False, n_align=0)
    for h in range(len(scenes)):
        model = ToolTissueModel(n_components=n_components)
        selection = ModelSelection() if select else None
        run = run_pipeline(
            _inputs(scenes, h, tracks), model, Settings(horizons=horizons), selection=selection
        )
        r = run.sessions[h]
        d = r.demonstration
        training = [s.demonstration for i, s in enumerate(run.sessions) if i != h]
        row = {"session": scenes[h].name, "offline": run.metrics["test"]["position_px"]}

        for k in horizons:
            row[f"online_{k}"] = run.metrics["online"]["horizons"][str(k)]["test"]["position_px"]
            o = baseline.fit(model).predict(d, k)
            row[f"nearest_{k}"] = _test_px(r, o.pose.xy, o.pose.angle)
            row[f"naive_{k}"] = _test_px(r, *naive_online(training, d, k))
        rows.append(row)
    return rows


def online(scenes, tracks, n_components: int) -> None:
    print(f"\n== Online prediction: leave one of {len(scenes)} sessions out, test position px")
    rows = online_rows(scenes, tracks, n_components)
    keys = ["offline"] + [f"{m}_{k}" for m in ("online", "nearest", "naive") for k in HORIZONS]
    print(f"{'held out':<14}" + "".join(f"{k:>11}" for k in keys))
    for r in rows:
        print(f"{r['session']:<14}" + "".join(f"{r[k]:>11.2f}" for k in keys))
    mean = {k: float(np.mean([r[k] for r in rows])) for k in keys}
    print(f"{'mean':<14}" + "".join(f"{mean[k]:>11.2f}" for k in keys))
    for k in HORIZONS:
        print(
            f"  K={k:<3} offline/online {mean['offline'] / mean[f'online_{k}']:.2f}x   "
            f"offline/nearest {mean['offline'] / mean[f'nearest_{k}']:.2f}x   "
            f"naive/online {mean[f'naive_{k}'] / mean[f'online_{k}']:.2f}x"
        )
    checks = {
        "online K=10 >= 2x better than offline": mean["offline"] / mean["online_10"] >= 2,
        "online K=10 <= 4 px": mean["online_10"] <= 4,
        "online K=10 <= the naive rule": mean["online_10"] <= mean["naive_10"],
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
        print(f"\n== Leave one of {len(scenes)} sessions out (means over held-out choices)")
        rows = protocol_rows(loso_splits(scenes, tracks), args.components)
        _print(rows)
        _checks(rows, 8.0 if args.family == "own" else None)
        print("\n== Paper protocol: each session alone, its last 28 of 156 frames held out (mean)")
        rows = protocol_rows([paper_split(s, 28, tracks[s.name]) for s in scenes], args.components)
        _print(rows)
        _checks(rows, None)
        print(
            f"  the paper: train {PAPER['train'][0]} px / {PAPER['train'][1]}°, test "
            f"{PAPER['test'][0]} px / {PAPER['test'][1]}°"
        )
    print(f"\ntotal {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
