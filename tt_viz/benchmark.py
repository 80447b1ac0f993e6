"""The accuracy tables of ``benchmarks/bench_accuracy.py``, as functions a test can run small.

Two protocols on sessions with exact ground truth: leave one session out (train on the others,
test on the unseen one, every choice of held-out session) and the paper's (one session, its last
frames held out). Each row is one model, fitted and scored by :func:`tt_viz.evaluate.fit_and_score`
on the same demonstrations: the plain reference (:class:`tt_viz.reference_model.
PlainReferenceModel`), tt-viz's default (settings chosen by :class:`tt_viz.selection.ModelSelection`
on the training data) and each task-frame option at fixed settings.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray
from sklearn.exceptions import ConvergenceWarning

from tt_viz.evaluate import PoseModel, fit_and_score
from tt_viz.interaction import Demonstration, ToolTissueModel
from tt_viz.io.tracks import Tracks
from tt_viz.pipeline import SessionInput, Settings, run_pipeline
from tt_viz.reference_model import PlainReferenceModel
from tt_viz.selection import SelectedModel
from tt_viz.synthetic import session_input

ModelFactory = Callable[[int], PoseModel]
"""Makes a fresh model given the benchmark's fixed number of components."""

VARIANTS: dict[str, ModelFactory] = {
    "plain reference": lambda K: PlainReferenceModel(K),
    "tt-viz default": lambda K: SelectedModel(),
    "tissue": lambda K: ToolTissueModel(K),
    "tissue scaled": lambda K: ToolTissueModel(K, scale=True),
    "tissue+image": lambda K: ToolTissueModel(K, task_frames=("tissue", "image"), scale=True),
    "region:0": lambda K: ToolTissueModel(K, task_frames=("region:0",), scale=True),
    "tissue+region:0": lambda K: ToolTissueModel(K, task_frames=("tissue", "region:0"), scale=True),
    "image only": lambda K: ToolTissueModel(K, task_frames=("image",)),
}
"""The models of each table, by row label (``tt-viz default`` is the selected model)."""


@dataclass(frozen=True)
class Row:
    """One model's figures: means over the protocol's folds (pixels, degrees)."""

    model: str
    train_px: float
    test_px: float
    train_deg: float
    test_deg: float
    worst_test_px: float

    @property
    def ratio(self) -> float:
        """Test over train position error."""
        return self.test_px / self.train_px


Split = tuple[list[Demonstration], list[NDArray[np.bool_]]]


def _demonstrations(inputs: Sequence[SessionInput], settings: Settings) -> Split:
    """The demonstrations and test masks of the pipeline's stages (the model is not used)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        run = run_pipeline(inputs, ToolTissueModel(1), settings)
    return [s.demonstration for s in run.sessions], [s.test for s in run.sessions]


def loso_splits(scenes: Sequence, tracks: dict[str, Tracks] | None = None) -> list[Split]:
    """Per held-out session, the demonstrations and test masks (from ``scenes``' exact tracks,
    or from ``tracks`` by session name)."""
    out = []
    for h in range(len(scenes)):
        inputs = [
            replace(
                session_input(s, held_out=i == h),
                tracks=(tracks or {}).get(s.name, s.tracks),
            )
            for i, s in enumerate(scenes)
        ]
        out.append(_demonstrations(inputs, Settings()))
    return out


def paper_split(scene, n_test: int = 28, tracks: Tracks | None = None) -> Split:
    """One session with its last ``n_test`` frames held out (the paper's protocol)."""
    inputs = [replace(session_input(scene), tracks=tracks or scene.tracks)]
    return _demonstrations(inputs, Settings(test_frames=n_test))


def protocol_rows(
    splits: Sequence[Split],
    n_components: int = 8,
    variants: dict[str, ModelFactory] | None = None,
) -> list[Row]:
    """Every variant fitted and scored on every split; one :class:`Row` of means per variant."""
    rows = []
    for label, make in (variants or VARIANTS).items():
        figs = []
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            for demos, tests in splits:
                s = fit_and_score(make(n_components), demos, tests)
                tr, te = s["train"], s["test"]
                figs.append(
                    (tr["position_px"], te["position_px"], tr["angle_deg"], te["angle_deg"])
                )
        f = np.asarray(figs, dtype=np.float64)
        m = f.mean(axis=0)
        rows.append(Row(label, m[0], m[1], m[2], m[3], float(f[:, 1].max())))
    return rows
