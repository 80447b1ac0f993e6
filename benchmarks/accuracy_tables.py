"""The accuracy tables of ``benchmarks/bench_accuracy.py``, as functions a test can run small
(a sibling module of the benchmarks; the tests load it by its path).

Two protocols on sessions with exact ground truth: leave one session out (train on the others,
test on the unseen one, every choice of held-out session) and the paper's (one session, its last
frames held out). Each row is one model, fitted and scored by :func:`fit_and_score`
on the same demonstrations: the plain reference (:class:`tt_viz.learn.reference.
PlainReferenceModel`), tt-viz's default (settings chosen by
:class:`tt_viz.learn.selection.ModelSelection` on the training data) and each task-frame option at
fixed settings. :func:`protocol_cases` keeps each held-out case's figures, so that
:func:`paired_comparison` can pair a model with the reference case by case (a mean difference with
its bootstrap interval, wins and losses, a Wilcoxon signed-rank test).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any, ClassVar, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.stats import wilcoxon
from sklearn.base import BaseEstimator
from sklearn.exceptions import ConvergenceWarning
from sklearn.utils.validation import check_is_fitted

from tt_viz.io.tracks import Tracks
from tt_viz.learn.estimator import (
    Demonstration,
    PosePrediction,
    ToolTissueModel,
    local_samples,
    task_parameters,
)
from tt_viz.learn.evaluate import session_errors, summarise
from tt_viz.learn.reference import PlainReferenceModel
from tt_viz.learn.selection import ModelSelection
from tt_viz.pipeline import run_pipeline
from tt_viz.records import SessionInput, Settings
from tt_viz.synthetic import session_input

Array = NDArray[np.float64]


class PoseModel(Protocol):
    """What :func:`fit_and_score` needs of a model: ``fit(demos)`` and ``predict(demo)`` giving
    an object with ``xy`` (T, 2) and ``angle`` (T,) (ToolTissueModel, PlainReferenceModel)."""

    def fit(self, demos: Sequence[Any]) -> object: ...
    def predict(self, demo: Any) -> Any: ...


def fit_and_score(
    model: PoseModel, demos: Sequence[Any], tests: Sequence[NDArray[np.bool_]]
) -> dict[str, dict[str, float | int | None]]:
    """Fit ``model`` on the training frames of ``demos`` and score every frame.

    Parameters
    ----------
    model : a :class:`PoseModel` (fitted in place).
    demos : the demonstrations (:class:`tt_viz.learn.estimator.Demonstration`), all frames.
    tests : per demonstration, its test mask (T,): True frames are held out of the fit.

    Returns
    -------
    summary : :func:`summarise` of the per-session errors (``train`` / ``test`` means).
    """
    training = [d.subset(~t) for d, t in zip(demos, tests, strict=True) if (~t).any()]
    if not training:
        raise ValueError("no training frames: every session is held out")
    model.fit(training)
    errors = {}
    for d, t in zip(demos, tests, strict=True):
        p = model.predict(d)
        errors[d.name] = session_errors(
            p.xy, p.angle, d.tool_xy, d.tool_angle, t, seen=d.tool_visible
        )
    return summarise(errors)


class SelectedModel(BaseEstimator):
    """A :class:`ToolTissueModel` whose settings :class:`ModelSelection` chooses at fit time.

    ``fit(demos)`` runs the selection on ``demos`` (the training demonstrations) and fits the
    chosen model on them; ``predict`` is the fitted model's.

    Parameters
    ----------
    selection : ModelSelection or None
        The search (default ``ModelSelection()``).

    Attributes
    ----------
    model_ : ToolTissueModel
        The chosen model, fitted.
    result_ : SelectionResult
        The selection's table.
    """

    _parameter_constraints: ClassVar[dict[str, list[Any]]] = {"selection": [ModelSelection, None]}

    def __init__(self, selection: ModelSelection | None = None) -> None:
        self.selection = selection

    def fit(self, demos: Sequence[Demonstration]) -> SelectedModel:
        self._validate_params()
        sel = (self.selection or ModelSelection()).fit(demos)
        self.result_ = sel.result_
        params = {**(sel.model_params or {}), **sel.best_params_}
        self.model_ = ToolTissueModel(**params).fit(demos)
        return self

    def predict(self, demo: Demonstration) -> PosePrediction:
        check_is_fitted(self, "model_")
        return self.model_.predict(demo)


ModelFactory = Callable[[int], PoseModel]
"""Makes a fresh model given the benchmark's fixed number of components."""

VARIANTS: dict[str, ModelFactory] = {
    "plain reference": lambda K: PlainReferenceModel(K),
    "tt-viz default": lambda K: SelectedModel(),
    "tt-viz, one model": lambda K: SelectedModel(ModelSelection(average=None)),
    "tissue": lambda K: ToolTissueModel(K),
    "tissue scaled": lambda K: ToolTissueModel(K, scale=True),
    "tissue+image": lambda K: ToolTissueModel(K, task_frames=("tissue", "image"), scale=True),
    "region:0": lambda K: ToolTissueModel(K, task_frames=("region:0",), scale=True),
    "tissue+region:0": lambda K: ToolTissueModel(K, task_frames=("tissue", "region:0"), scale=True),
    "image only": lambda K: ToolTissueModel(K, task_frames=("image",)),
}
"""The models of each table, by row label (``tt-viz default`` is the selected model, averaged
over the frame sets within the selection's window; ``tt-viz, one model`` the chosen one alone,
``tt-viz run --no-average``)."""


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


def protocol_cases(
    splits: Sequence[Split],
    n_components: int = 8,
    variants: dict[str, ModelFactory] | None = None,
) -> dict[str, Array]:
    """Every variant fitted and scored on every split, per variant an array (n_splits, 4) of
    train px, test px, train °, test ° (one row per split: with leave one session out, the
    held-out session; with the paper's protocol, the session), the cases a
    :func:`paired_comparison` pairs."""
    out = {}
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
        out[label] = np.asarray(figs, dtype=np.float64)
    return out


def rows_from_cases(cases: dict[str, Array]) -> list[Row]:
    """One :class:`Row` of means over the splits per variant of :func:`protocol_cases`."""
    rows = []
    for label, f in cases.items():
        m = f.mean(axis=0)
        rows.append(Row(label, m[0], m[1], m[2], m[3], float(f[:, 1].max())))
    return rows


def protocol_rows(
    splits: Sequence[Split],
    n_components: int = 8,
    variants: dict[str, ModelFactory] | None = None,
) -> list[Row]:
    """Every variant fitted and scored on every split; one :class:`Row` of means per variant."""
    return rows_from_cases(protocol_cases(splits, n_components, variants))


def naive_online(
    training: Sequence[Demonstration], demo: Demonstration, horizon: int, n_grid: int = 401
) -> tuple[Array, Array]:
    """The naive online rule, the reference of ``bench_accuracy.py --online``: tool pose per
    frame of ``demo`` (xy (T, 2) px, angle (T,) rad) from what was seen up to ``horizon``
    frames before it.

    The training sessions' mean trajectory ``m`` of the tool pose ``[x, y, cos, sin]`` in the
    similarity tissue frame (each session's seen frames interpolated onto ``n_grid`` normalised
    times, then averaged); for frame ``f``, the last seen pose ``p`` at a frame ``i <= f -
    horizon``, its nearest trajectory point ``j`` (position), and the prediction ``p + m(t_j +
    (f - i) dt) - m(t_j)`` in the tissue frame at ``f`` (``dt`` one frame of ``demo``). Frames
    with nothing seen before them get the mean trajectory at their own time.
    """
    grid = np.linspace(0.0, 1.0, n_grid)
    curves = []
    for d in training:
        z = local_samples(d, ("tissue",), True)[:, 0]
        ok = d.tool_visible & np.isfinite(z).all(axis=1)
        if ok.sum() >= 2:
            curves.append(
                np.column_stack([np.interp(grid, z[ok, 0], z[ok, c]) for c in range(1, 5)])
            )
    if not curves:
        raise ValueError("naive_online: no training session has two seen poses")
    m = np.mean(curves, axis=0)  # (G, 4)
    z = local_samples(demo, ("tissue",), True)[:, 0]
    T = len(demo)
    seen = demo.tool_visible & np.isfinite(z).all(axis=1)
    k = np.arange(T)
    last = np.maximum.accumulate(np.where(seen, k, -1))  # last seen frame at or before each
    src = np.where(k - horizon >= 0, last[np.maximum(k - horizon, 0)], -1)
    dist = np.linalg.norm(z[:, None, 1:3] - m[None, :, :2], axis=-1)  # (T, G)
    j = np.argmin(np.where(np.isfinite(dist), dist, np.inf), axis=1)
    step = (n_grid - 1) / max(T - 1, 1)  # grid points per frame
    i = np.maximum(src, 0)
    ahead = np.clip(np.rint(j[i] + (k - i) * step).astype(int), 0, n_grid - 1)
    local = z[i, 1:5] + m[ahead] - m[j[i]]
    own = m[np.clip(np.rint(demo.t * (n_grid - 1)).astype(int), 0, n_grid - 1)]
    local = np.where((src >= 0)[:, None], local, own)
    A, b = task_parameters(demo, ("tissue",), scale=True)
    xy = np.einsum("tij,tj->ti", A[:, 0, 1:3, 1:3], local[:, :2]) + b[:, 0, 1:3]
    direction = np.einsum("tij,tj->ti", A[:, 0, 3:5, 3:5], local[:, 2:4])
    return xy, np.arctan2(direction[:, 1], direction[:, 0])


@dataclass(frozen=True)
class Paired:
    """A model's held-out errors against the reference's on the same cases.

    Attributes
    ----------
    n : number of paired cases.
    model_mean, reference_mean : the two models' mean errors (px or °).
    difference : mean of model - reference (negative: the model is better).
    ci : (low, high), the 95 % percentile-bootstrap interval of ``difference``.
    wins, losses : cases where the model is better / worse (ties count as neither).
    p_value : two-sided Wilcoxon signed-rank test of a zero median difference (1 where every
        difference is 0).
    """

    n: int
    model_mean: float
    reference_mean: float
    difference: float
    ci: tuple[float, float]
    wins: int
    losses: int
    p_value: float

    @property
    def relative(self) -> float:
        """``difference`` over the reference's mean error."""
        return self.difference / self.reference_mean


def paired_comparison(
    model: ArrayLike, reference: ArrayLike, *, n_boot: int = 10_000, seed: int = 0
) -> Paired:
    """Pair a model's errors with the reference's, case by case.

    Parameters
    ----------
    model, reference : shape (n,), errors on the same n cases (n >= 2).
    n_boot : bootstrap resamples of the cases for the interval.
    seed : the bootstrap's random seed.
    """
    a = np.asarray(model, dtype=np.float64)
    b = np.asarray(reference, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1 or a.size < 2:
        raise ValueError(
            f"Expected two error arrays of one shape (n >= 2), got {a.shape}, {b.shape}"
        )
    d = a - b
    rng = np.random.default_rng(seed)
    boot = d[rng.integers(0, d.size, size=(n_boot, d.size))].mean(axis=1)
    low, high = np.percentile(boot, [2.5, 97.5])
    p = 1.0 if not np.any(d) else float(wilcoxon(d).pvalue)
    return Paired(
        n=int(d.size),
        model_mean=float(a.mean()),
        reference_mean=float(b.mean()),
        difference=float(d.mean()),
        ci=(float(low), float(high)),
        wins=int((d < 0).sum()),
        losses=int((d > 0).sum()),
        p_value=p,
    )
