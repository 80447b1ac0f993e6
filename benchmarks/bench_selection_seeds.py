"""Model-selection settings compared on seeds other than the reported ones.

Run by hand::

    .venv/bin/python benchmarks/bench_selection_seeds.py
        [--family own|regional|deforming|foreign] [--seeds 1,2]
        [--default-only | --settings "average 0.3 (default); tie 0.15; tie 0.15 + 1 SE"]

``--family foreign`` takes the sessions of ``benchmarks/foreign_scenes.py`` (a generator that
shares no code with tt-viz's) with their exact tracks. ``bench_accuracy.py`` reports seed 0; the
selection's own settings (the tie tolerance, the regularisation grid) are compared here on other
seeds, so that the default is not tuned on the figures it is reported with. For each seed and
protocol (leave one of 5 sessions out; each session alone with its last 28 of 156 frames held
out) it prints the test position (px) and angle (°) of the plain reference and of the selected
model under each setting, and counts, per setting, the cases where it is no worse than the
reference on both. With ``--default-only`` and ``--seeds 0,1,2,3,4`` it shows how the default
fares against the reference beyond the one seed ``bench_accuracy.py`` reports.

At the end, per setting and protocol, the held-out cases of every seed (each held-out session
of leave one out, each session of the paper's protocol) are paired with the reference's
(:func:`accuracy_tables.paired_comparison`): the mean difference (setting - reference; negative
is better) with its 95 % bootstrap interval, the cases won and lost, and the Wilcoxon signed-rank
p-value, for the test position and the test angle. One seed's mean says little where the two
models are close; the paired differences over 25 cases say how close.

The ``average W`` settings average the selected model with the other stage-1 frame sets scored
within W of the best (``ModelSelection(average=W)``, Occam's window) instead of choosing one.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
from accuracy_tables import (
    SelectedModel,
    _demonstrations,
    loso_splits,
    paired_comparison,
    paper_split,
    protocol_cases,
    rows_from_cases,
)

from tt_viz.io.landmarks import Annotation, Landmark
from tt_viz.io.tracks import Tracks
from tt_viz.learn.estimator import ToolTissueModel
from tt_viz.learn.reference import PlainReferenceModel
from tt_viz.learn.selection import ModelSelection
from tt_viz.records import SessionInput, Settings
from tt_viz.synthetic import (
    make_deforming_demonstrations,
    make_demonstrations,
    make_regional_demonstrations,
)

FAMILIES = {
    "own": make_demonstrations,
    "regional": make_regional_demonstrations,
    "deforming": make_deforming_demonstrations,
}

SETTINGS: dict[str, dict[str, object]] = {
    "average 0.3 (default)": {},
    "tie 0.15": {"tie_tolerance": 0.15, "average": None},
    "tie 0.10": {"tie_tolerance": 0.10, "average": None},
    "tie 0.05": {"tie_tolerance": 0.05, "average": None},
    "tie 0.15, reg 1e-4": {"tie_tolerance": 0.15, "reg_covar": (1e-4,), "average": None},
    "tie 0.05, reg 1e-4": {"tie_tolerance": 0.05, "reg_covar": (1e-4,), "average": None},
    "tie 0.15 + 1 SE": {"tie_tolerance": 0.15, "tie_se": 1.0, "average": None},
    "tie 0.15 + 2 SE": {"tie_tolerance": 0.15, "tie_se": 2.0, "average": None},
    "tie 0.15 + init stage": {"init": ("quantile", "kmeans"), "average": None},
    "average 0.15": {"average": 0.15},
    "average 0.5": {"average": 0.5},
    "velocity only": {"extrapolation": ("velocity",)},
    "velocity only, no average": {"extrapolation": ("velocity",), "average": None},
    "no plain candidate": {"plain": False},
}
"""Selection settings by name: ``ModelSelection`` keywords (``{}``: its defaults). The ``tie``
settings choose one model (``average=None``: ``tt-viz run --no-average``); ``tie 0.15`` is the
default before averaging."""


FIXED = "tissue scaled, K 8 (no selection)"


def foreign_inputs(seed: int, n_sessions: int = 5) -> list[SessionInput]:
    """The foreign family's sessions (``benchmarks/foreign_scenes.py``, a generator that shares
    no code with tt-viz's) with their exact tracks, nothing rendered."""
    spec = importlib.util.spec_from_file_location(
        "foreign_scenes", Path(__file__).resolve().parent / "foreign_scenes.py"
    )
    assert spec is not None and spec.loader is not None
    fs = importlib.util.module_from_spec(spec)
    sys.modules["foreign_scenes"] = fs
    spec.loader.exec_module(fs)
    out = []
    for i in range(n_sessions):
        scene = fs.make_scene(seed, i)
        xy, visible = scene.tracks()
        landmarks = tuple(
            Landmark(
                lid,
                role,
                (float(xy[0, j, 0]), float(xy[0, j, 1])),
                scene.clusters[j] if role == "tissue" else None,
            )
            for j, (lid, role) in enumerate(zip(scene.ids, scene.roles, strict=True))
        )
        out.append(
            SessionInput(
                name=f"s{i}",
                annotation=Annotation(frame=0, landmarks=landmarks),
                tracks=Tracks(xy=xy, visible=visible, ids=np.array(scene.ids)),
                image_size=scene.size,
            )
        )
    return out


def splits_of(family: str, seed: int) -> dict[str, list]:
    """Both protocols' splits of a family's five sessions of seed ``seed``."""
    if family == "foreign":
        inputs = foreign_inputs(seed)
        loso = [
            _demonstrations([replace(s, held_out=i == h) for i, s in enumerate(inputs)], Settings())
            for h in range(len(inputs))
        ]
        paper = [_demonstrations([s], Settings(test_frames=28)) for s in inputs]
        return {"leave one out": loso, "paper (last 28)": paper}
    scenes = FAMILIES[family](5, n_frames=156, seed=seed)
    tracks = {s.name: s.tracks for s in scenes}
    return {
        "leave one out": loso_splits(scenes, tracks),
        "paper (last 28)": [paper_split(s, 28, tracks[s.name]) for s in scenes],
    }


def variants(names: list[str]) -> dict:
    out = {"plain reference": lambda K: PlainReferenceModel(K)}
    for name in names:
        if name == FIXED:
            out[name] = lambda K: ToolTissueModel(K, scale=True)
        else:
            out[name] = lambda K, kw=SETTINGS[name]: SelectedModel(ModelSelection(**kw))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--family", choices=(*FAMILIES, "foreign"), default="own")
    ap.add_argument("--seeds", default="1,2")
    ap.add_argument(
        "--default-only",
        action="store_true",
        help="Only the default setting beside the reference (e.g. over --seeds 0,1,2,3,4).",
    )
    ap.add_argument(
        "--settings",
        default=None,
        help="Settings to compare, by name, separated by ';' (default: all). Names: "
        + "; ".join([*SETTINGS, FIXED]),
    )
    args = ap.parse_args()
    names = [next(iter(SETTINGS))] if args.default_only else list(SETTINGS)
    if args.settings is not None:
        names = [n.strip() for n in args.settings.split(";") if n.strip()]
        unknown = [n for n in names if n not in SETTINGS and n != FIXED]
        if unknown:
            ap.error(f"unknown settings {unknown}; known: {list(SETTINGS)}")
    wins = dict.fromkeys(names, 0)
    cases = 0
    pooled: dict[tuple[str, str], list[np.ndarray]] = {}
    for seed in (int(s) for s in args.seeds.split(",")):
        for proto, splits in splits_of(args.family, seed).items():
            per_case = protocol_cases(splits, 8, variants(names))
            for name, figs in per_case.items():
                pooled.setdefault((proto, name), []).append(figs)
            rows = {r.model: r for r in rows_from_cases(per_case)}
            ref = rows["plain reference"]
            print(f"\n{args.family}, seed {seed}, {proto}: test px / deg")
            for name, r in rows.items():
                ok = r.test_px <= ref.test_px and r.test_deg <= ref.test_deg
                mark = "" if name == "plain reference" else ("  ok" if ok else "  worse")
                print(f"  {name:<22}{r.test_px:8.2f}{r.test_deg:8.3f}{mark}")
                if name in wins:
                    wins[name] += ok
            cases += 1
    print(f"\nno worse than the reference on both, of {cases} cases:")
    for name, n in wins.items():
        print(f"  {name:<22}{n}")
    print("\npaired with the reference over every seed's held-out cases (setting - reference):")
    for proto in ("leave one out", "paper (last 28)"):
        ref = np.concatenate(pooled[(proto, "plain reference")])
        for name in names:
            ours = np.concatenate(pooled[(proto, name)])
            for col, unit in ((1, "px"), (3, "deg")):
                p = paired_comparison(ours[:, col], ref[:, col])
                print(
                    f"  {args.family}, {proto}, {name}, test {unit}: n {p.n}, "
                    f"{p.model_mean:.3f} vs {p.reference_mean:.3f}, difference "
                    f"{p.difference:+.3f} [{p.ci[0]:+.3f}, {p.ci[1]:+.3f}] "
                    f"({100 * p.relative:+.1f} %), won {p.wins} lost {p.losses}, "
                    f"Wilcoxon p {p.p_value:.3g}"
                )


if __name__ == "__main__":
    main()
