"""Model selection a user does not have to think about: components, regularisation and task
frames, with the plain reference among the candidates.

Every candidate (number of components K, relative covariance regularisation, a set of task
frames with or without the tissue's scale; the plain reference's settings) is scored on the
*training* demonstrations only, by what the user looks at: the error of the model's prediction
(GMR of the tool pose on time, fused over the task frames) on held-out frames.

- **Score** (:data:`CRITERION`, lower is better): the mean held-out position error in pixels over
  the best candidate's of the same stage, plus the mean held-out angle error in degrees over the
  best candidate's (:func:`pose_errors`); a candidate best in both scores 2. Both errors are in
  the image, so candidates of every task-frame set and scale compare.
- **Folds**: with several training demonstrations, leave one demonstration out. With one (the
  paper's protocol, where the test frames lie beyond the training times), forward-chaining
  folds (:func:`forward_folds`): fit on a prefix of the frames, score on the next block, which
  lies beyond the fitted times as the test does; ``n_blocks`` such folds end at the last
  training frame. Blocked folds (each contiguous block held out once) are an option, and the
  fallback where the shortest prefix holds fewer than 4 frames per component of the smallest K.
- **Reported, not used to choose**: the held-out log-likelihood of the observed pose under the
  prediction (:func:`pose_log_likelihood`) and the BIC of the TP-GMM fitted on all training
  frames (comparable across K and regularisation for one task-frame set only).

Candidates within ``tie_tolerance`` of the best score count as ties: the preferred configuration
(:data:`PREFERRED`: the scaled tissue frame, K = 8, regularisation 1e-3, velocity extrapolation)
wins among them where it is one, else the fewest parameters. The grid is walked in stages: (1) the
task-frame sets at the preferred K and regularisation, and the plain reference (:data:`PLAIN`, final
where chosen); (2) K in 4..12 x regularisation for the chosen task-frame set; (3) where more than
one is given (none by default), with forward-chaining folds only, the extrapolation rules for the
chosen candidate (velocity preferred on ties); (4) where more than one is given, the EM
initialisations for it (its own preferred on ties). The folds are :mod:`tt_viz.learn.folds`'. The
chosen model is then averaged with the other task-frame sets that stage 1 scored within ``average``
of its best (Occam's window, :data:`AVERAGE_WINDOW`; ``average=None``: not).

Nothing here sees a test frame: :class:`ModelSelection` is fitted on the demonstrations the model
is fitted on, which the pipeline has already cut to the training split.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from numbers import Integral, Real
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray
from sklearn.base import BaseEstimator
from sklearn.exceptions import ConvergenceWarning

from tt_viz.geometry import wrap_angle
from tt_viz.learn.candidates import (
    Candidate,
    CandidateScore,
    SelectionError,
    SelectionResult,
)
from tt_viz.learn.estimator import Demonstration, PosePrediction, ToolTissueModel
from tt_viz.learn.folds import TIME_FOLDS, training_folds
from tt_viz.learn.task_frames import region_frame
from tt_viz.model._validation import Interval, StrOptions
from tt_viz.model.extrapolation import EXTRAPOLATION_RULES

__all__ = [
    "AVERAGE_WINDOW",
    "PLAIN",
    "PREFERRED",
    "ModelSelection",
    "default_task_frame_sets",
    "paper_fallback",
    "pose_errors",
    "pose_log_likelihood",
]


Array = NDArray[np.float64]
_LOG_2PI = float(np.log(2.0 * np.pi))


def paper_fallback(demos: Sequence[Demonstration], n_components: int = 8) -> Candidate:
    """The paper's model (the tissue frame, unscaled) with at most ``n_components`` components
    and at least 4 seen training frames per component where there are that many (one at
    least): what a run fits when model selection cannot score its candidates."""
    seen = int(sum(int(d.tool_visible.sum()) for d in demos))
    K = max(1, min(int(n_components), seen // 4))
    return Candidate(K, PREFERRED.reg_covar, ("tissue",), False)


def pose_log_likelihood(prediction: PosePrediction, demo: Demonstration) -> Array:
    """Log-density of each observed tool pose under the prediction, shape (n,) for the n frames
    where the tool was seen.

    ``log N(xy | xy_pred, xy_cov) + log N(wrap(angle - angle_pred) | 0, angle_std^2)``: position
    in pixels, angle in radians (the angle's Gaussian on the circle's tangent).
    """
    ok = demo.tool_visible & np.isfinite(demo.tool_xy).all(axis=1) & np.isfinite(demo.tool_angle)
    diff = demo.tool_xy[ok] - prediction.xy[ok]
    cov = prediction.xy_covariance[ok]
    L = np.linalg.cholesky(cov)
    white = np.linalg.solve(L, diff[..., None])[..., 0]
    log_det = 2.0 * np.log(np.diagonal(L, axis1=-2, axis2=-1)).sum(axis=-1)
    ll_xy = -0.5 * (2 * _LOG_2PI + log_det + np.sum(white**2, axis=-1))
    sd = np.maximum(prediction.angle_std[ok], 1e-6)
    da = wrap_angle(demo.tool_angle[ok] - prediction.angle[ok])
    ll_angle = -0.5 * (_LOG_2PI + 2.0 * np.log(sd) + (da / sd) ** 2)
    return ll_xy + ll_angle


def pose_errors(prediction: PosePrediction, demo: Demonstration) -> tuple[Array, Array]:
    """Position error (pixels) and angle error (degrees, wrapped) of each observed tool pose
    against the prediction, each shape (n,) for the n frames where the tool was seen."""
    ok = demo.tool_visible & np.isfinite(demo.tool_xy).all(axis=1) & np.isfinite(demo.tool_angle)
    px = np.linalg.norm(demo.tool_xy[ok] - prediction.xy[ok], axis=1)
    deg = np.degrees(np.abs(wrap_angle(demo.tool_angle[ok] - prediction.angle[ok])))
    return px, deg


def default_task_frame_sets(
    n_regions: int, scale: bool | None = None
) -> list[tuple[tuple[str, ...], bool]]:
    """The task-frame options compared by default, as ``(frames, scale)``: the paper's tissue
    frame, the similarity tissue frame, tissue + image, and per region its own frame alone and
    beside the tissue frame (regions' frames scaled with the tissue). With ``scale`` given, the
    same sets all with that scale."""
    if scale is None:
        sets: list[tuple[tuple[str, ...], bool]] = [
            (("tissue",), False),
            (("tissue",), True),
            (("tissue", "image"), True),
        ]
    else:
        sets = [(("tissue",), scale), (("tissue", "image"), scale)]
    s = True if scale is None else scale
    for j in range(n_regions):
        sets.append(((region_frame(j),), s))
        sets.append((("tissue", region_frame(j)), s))
    return sets


_INITS = ToolTissueModel._parameter_constraints["init"][0].options  # EM initialisations

AVERAGE_WINDOW = 0.3
"""The default Occam's window of :class:`ModelSelection` (``average``): the smallest of the
windows measured (0.15, 0.3, 0.5) with which no mean test error over 25 cases per scene family
and protocol is above the plain reference's (the accuracy history in CHANGELOG.md)."""

PREFERRED = Candidate(8, 1e-3, ("tissue",), True)
"""The configuration preferred on near-ties: the similarity tissue frame, 8 components, relative
regularisation 1e-3 (with the model's default velocity extrapolation)."""

PLAIN = Candidate(8, 1e-6, ("pca",), True, "gmr", "kmeans", "absolute")
"""The plain reference as a candidate (:class:`tt_viz.learn.reference.PlainReferenceModel`'s
settings in :class:`ToolTissueModel`): one GMM over the samples in the per-frame PCA similarity
frame, k-means start, absolute regularisation 1e-6 (scikit-learn's default), plain GMR beyond
the training times. Scored in stage 1 beside the task-frame sets; where it is chosen it is final (no
grid over its settings, no averaging)."""


def _fit_and_score(job: tuple[dict, Sequence[Demonstration], Sequence[Demonstration] | None]):
    """One job of :meth:`ModelSelection._score`: fit ``ToolTissueModel(**params)`` on ``fit_on``;
    with ``score_on``, the held-out log-likelihoods and position / angle errors there, else (the
    full fit) the number of training frames and the mean log-likelihood; the error instead when
    the fit or prediction fails."""
    params, fit_on, score_on = job
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        try:
            m = ToolTissueModel(**params).fit(fit_on)
            if score_on is None:
                return m.n_training_frames_, m.tpgmm_.score(np.concatenate(m.training_samples_))
            preds = [(m.predict(d), d) for d in score_on]
            errs = [pose_errors(p, d) for p, d in preds]
            ll = np.concatenate([pose_log_likelihood(p, d) for p, d in preds])
            return ll, [e[0] for e in errs], [e[1] for e in errs]
        except (ValueError, np.linalg.LinAlgError) as err:
            return _Failed(str(err))


@dataclass(frozen=True)
class _Failed:
    message: str


def _candidate_score(c: Candidate, done: Sequence[object], stage: int) -> CandidateScore:
    """A candidate's score from its fold jobs' results and its full fit's (the last)."""
    fold_ll, lls, pxs, degs, fold_px, fold_deg = [], [], [], [], [], []
    error = None
    try:
        for out in done[:-1]:
            if isinstance(out, _Failed):
                raise ValueError(out.message)
            ll, px_fold, deg_fold = out
            fold_ll.append(float(ll.mean()) if ll.size else np.nan)
            lls.append(ll)
            pxs += px_fold
            degs += deg_fold
            fold_px.append(_mean_or_nan(px_fold))
            fold_deg.append(_mean_or_nan(deg_fold))
        heldout = float(np.concatenate(lls).mean())
        px = float(np.concatenate(pxs).mean())
        deg = float(np.concatenate(degs).mean())
    except ValueError as err:
        error, heldout, px, deg = str(err), -np.inf, np.inf, np.inf
    bic = None
    if isinstance(done[-1], _Failed):
        error = error or done[-1].message
    else:
        n, mean_ll = done[-1]
        bic = float(-2.0 * (mean_ll * n) + c.n_parameters * np.log(n))
    if not np.isfinite(heldout):
        heldout = -np.inf
    if not (np.isfinite(px) and np.isfinite(deg)):
        px = deg = np.inf
        fold_px, fold_deg = [], []
    return CandidateScore(
        c, px, deg, heldout, tuple(fold_ll), bic, stage, error,
        fold_px=tuple(fold_px), fold_deg=tuple(fold_deg),
    )  # fmt: skip


def _scales(finite: Sequence[CandidateScore]) -> tuple[float, float]:
    """The best held-out position (px) and angle (°) among ``finite`` scores: the criterion's
    units."""
    return (
        max(min(s.heldout_px for s in finite), 1e-9),
        max(min(s.heldout_deg for s in finite), 1e-9),
    )


def _mean_or_nan(errors: Sequence[Array]) -> float:
    """The mean of one fold's per-session error arrays (nan for no frames)."""
    joined = np.concatenate(errors) if len(errors) else np.empty(0)
    return float(joined.mean()) if joined.size else np.nan


class ModelSelection(BaseEstimator):
    """Choose K, the covariance regularisation and the task frames by held-out prediction error.

    Parameters
    ----------
    n_components : sequence of int, default=(4, 6, 8, 10, 12)
        Components to compare (one value: fixed, e.g. the user's ``--components``).
    reg_covar : sequence of float, default=(1e-4, 1e-3)
        Relative regularisation levels (fractions of each coordinate's variance).
    task_frame_sets : sequence of (frames, scale) or None, default=None
        Task-frame options; None: :func:`default_task_frame_sets` for the demonstrations' regions.
    n_blocks : int, default=3
        Time folds with a single training demonstration.
    time_folds : {"forward", "blocked"}, default="forward"
        The time folds with a single training demonstration (see :func:`training_folds`).
    tie_tolerance : float, default=0.15
        Candidates whose score (:data:`CRITERION`) is within this of the best count as ties:
        the preferred candidate wins among them, else the one with the fewest parameters.
    tie_se : float or None, default=None
        With a number k, the preferred candidate also wins over a better-scored one unless that
        one is better fold by fold: the mean of the per-fold score differences (preferred -
        best) exceeds k standard errors of that mean (the k-standard-error rule). None: the
        tolerance alone.
    preferred : Candidate or None, default=PREFERRED
        The candidate preferred on ties (where it is in the grid).
    extrapolation : sequence of str, default=("velocity",)
        Extrapolation rules compared, with forward-chaining folds only (there the scored times
        lie beyond the fitted ones, as the test's do), for the candidate stages 1-2 chose; its
        own rule (``model_params``' or ``"velocity"``) wins ties. Not compared where
        ``model_params`` fixes the rule. One rule (the default): no such stage — on the foreign
        family's single sessions, the rule the folds chose (``clamp`` in two of five) did worse
        on the held-out end than the velocity rule alone (``docs/benchmarks.md``).
    model_params : dict or None
        Other :class:`ToolTissueModel` settings (init, extrapolation, ...), shared by all.
    fixed_scale : bool or None, default=None
        With ``task_frame_sets`` None, compare only the default sets with this scale (the user's
        ``--scale`` / ``--no-scale``).
    init : sequence of str, default=("quantile",)
        EM initialisations compared (:class:`ToolTissueModel`'s ``init``) in a last stage, for
        the candidate the stages before chose, whose own (``model_params``' or the model's
        default) wins ties; one value (the default): no such stage.
    plain : bool, default=True
        Whether the plain reference (:data:`PLAIN`, at stage 1's K) is a stage-1 candidate, where
        the task-frame sets are the default ones (``task_frame_sets`` None; not with ``fixed_scale``
        False) and the demonstrations have two regions or more.
    average : float or None, default=AVERAGE_WINDOW (0.3)
        With a window W, the chosen model is averaged with every other stage-1 task-frame set whose
        score is within W of the best stage-1 score (Occam's window; ``best_params_`` then sets
        :class:`ToolTissueModel`'s ``average_frames``): each fitted with the chosen components,
        regularisation, rule and initialisation. None: the chosen model alone.

    Attributes
    ----------
    result_ : SelectionResult
        The table and the choice.
    best_params_ : dict
        The chosen candidate's :class:`ToolTissueModel` parameters.
    """

    _parameter_constraints: ClassVar[dict[str, list[Any]]] = {
        "n_components": ["array-like"],
        "reg_covar": ["array-like"],
        "task_frame_sets": ["array-like", None],
        "n_blocks": [Interval(Integral, 1, None, closed="left")],
        "time_folds": [StrOptions(set(TIME_FOLDS))],
        "tie_tolerance": [Interval(Real, 0.0, None, closed="left")],
        "tie_se": [Interval(Real, 0.0, None, closed="left"), None],
        "preferred": [Candidate, None],
        "extrapolation": ["array-like"],
        "model_params": [dict, None],
        "fixed_scale": ["boolean", None],
        "init": ["array-like"],
        "average": [Real, None],
        "plain": ["boolean"],
    }

    def __init__(
        self,
        n_components: Sequence[int] = (4, 6, 8, 10, 12),
        *,
        reg_covar: Sequence[float] = (1e-4, 1e-3),
        task_frame_sets: Sequence[tuple[Sequence[str], bool]] | None = None,
        n_blocks: int = 3,
        time_folds: str = "forward",
        tie_tolerance: float = 0.15,
        tie_se: float | None = None,
        preferred: Candidate | None = PREFERRED,
        extrapolation: Sequence[str] = ("velocity",),
        model_params: dict[str, object] | None = None,
        fixed_scale: bool | None = None,
        init: Sequence[str] = ("quantile",),
        average: float | None = AVERAGE_WINDOW,
        plain: bool = True,
    ) -> None:
        self.n_components = n_components
        self.reg_covar = reg_covar
        self.task_frame_sets = task_frame_sets
        self.n_blocks = n_blocks
        self.time_folds = time_folds
        self.tie_tolerance = tie_tolerance
        self.tie_se = tie_se
        self.preferred = preferred
        self.extrapolation = extrapolation
        self.model_params = model_params
        self.fixed_scale = fixed_scale
        self.init = init
        self.average = average
        self.plain = plain

    def _score(self, cands: Sequence[Candidate], folds, demos, stage: int, mapper: Callable):
        """The candidates' scores: every fold fit and full fit (for the BIC) of every candidate
        is one job of ``mapper``, so that they can run in parallel."""
        jobs = []
        for c in cands:
            params = {"reg_type": "relative", **(self.model_params or {}), **c.params()}
            jobs += [(params, fit_on, score_on) for _, fit_on, score_on in folds]
            jobs.append((params, demos, None))
        done = list(mapper(_fit_and_score, jobs))
        n = len(folds) + 1
        return [_candidate_score(c, done[i * n : (i + 1) * n], stage) for i, c in enumerate(cands)]

    def _rank(self, scores: Sequence[CandidateScore]) -> list[CandidateScore]:
        """The scores with :data:`CRITERION` filled in, relative to the best of ``scores``."""
        finite = [s for s in scores if np.isfinite(s.heldout_px)]
        if not finite:
            raise SelectionError(
                "model selection: every candidate failed; "
                + (scores[0].error or "no scores" if scores else "no candidates")
            )
        px0, deg0 = _scales(finite)
        return [replace(s, criterion=s.heldout_px / px0 + s.heldout_deg / deg0) for s in scores]

    def _variants(
        self, chosen: CandidateScore, more: Sequence[Candidate], stage: int, folds, demos, mapper
    ) -> list[CandidateScore]:
        """The ranked scores of ``chosen`` (kept, as stage ``stage``) and of ``more``, its
        variants in one setting, scored on the same folds."""
        return self._rank(
            [replace(chosen, stage=stage), *self._score(more, folds, demos, stage, mapper)]
        )

    def _pick(self, scores: Sequence[CandidateScore], preferred: Candidate | None) -> Candidate:
        best = min(s.criterion for s in scores)
        ties = [s for s in scores if s.criterion <= best + self.tie_tolerance]
        for s in ties:
            if s.candidate == preferred:
                return s.candidate
        if self.tie_se is not None and preferred is not None:
            kept = self._within_se(scores, preferred)
            if kept is not None:
                return kept
        return min(ties, key=lambda s: (s.candidate.n_parameters, s.criterion)).candidate

    def _within_se(
        self, scores: Sequence[CandidateScore], preferred: Candidate
    ) -> Candidate | None:
        """``preferred`` when the best-scored candidate does not beat it fold by fold by more
        than ``tie_se`` standard errors (see the parameter), else None."""
        pref = next((s for s in scores if s.candidate == preferred), None)
        top = min(scores, key=lambda s: s.criterion)
        if pref is None or len(pref.fold_px) < 2 or len(pref.fold_px) != len(top.fold_px):
            return None
        px0, deg0 = _scales([s for s in scores if np.isfinite(s.heldout_px)])

        def folds(s: CandidateScore) -> Array:
            return np.asarray(s.fold_px) / px0 + np.asarray(s.fold_deg) / deg0

        diff = folds(pref) - folds(top)
        if not np.isfinite(diff).all():
            return None
        se = diff.std(ddof=1) / np.sqrt(diff.size)
        return preferred if diff.mean() <= self.tie_se * se else None

    def fit(self, demos: Sequence[Demonstration], *, mapper: Callable = map) -> ModelSelection:
        """Score the grid on the (training) demonstrations and choose; each stage's fits (a
        candidate's fold fits and its full fit) go through ``mapper(function, jobs)``, the builtin
        ``map`` or a parallel one (e.g. a Dask client's map and gather): the result is the same.

        Raises
        ------
        ValueError
            With a parameter outside ``_parameter_constraints`` (scikit-learn's
            ``InvalidParameterError``) or an unknown extrapolation rule or initialisation, no
            demonstration, an empty grid, or when every candidate fails.
        """
        self._validate_params()
        for name, allowed in (("extrapolation", EXTRAPOLATION_RULES), ("init", _INITS)):
            unknown = [v for v in getattr(self, name) if v not in allowed]
            if unknown:
                raise ValueError(
                    f"ModelSelection: {name} must be among {sorted(allowed)}, got {unknown!r}"
                )
        demos = list(demos)
        if not demos:
            raise ValueError("model selection needs at least one training demonstration")
        Ks = sorted({int(k) for k in self.n_components})
        regs = sorted({float(r) for r in self.reg_covar})
        if not Ks or not regs:
            raise ValueError("model selection needs at least one n_components and reg_covar")
        if self.task_frame_sets is None:
            rm = demos[0].region_means
            sets = default_task_frame_sets(0 if rm is None else rm.shape[1], self.fixed_scale)
        else:
            sets = [(tuple(f), bool(s)) for f, s in self.task_frame_sets]
        if not sets:
            raise ValueError("model selection needs at least one task-frame set")
        scheme, folds = training_folds(demos, self.n_blocks, self.time_folds)
        if scheme == "forward-chaining":
            shortest = min(int(f[0].tool_visible.sum()) for _, f, _ in folds)
            if shortest < 4 * Ks[0]:  # too short a prefix for the smallest K: blocked folds
                scheme, folds = training_folds(demos, self.n_blocks, "blocked")
        fixed_rule = (self.model_params or {}).get("extrapolation")
        rule = str(fixed_rule) if fixed_rule is not None else "velocity"
        pref = None if self.preferred is None else replace(self.preferred, extrapolation=rule)
        # Stage 1: the task-frame sets at the preferred K and regulariser (where in the grid).
        K0 = pref.n_components if pref is not None and pref.n_components in Ks else None
        r0 = pref.reg_covar if pref is not None and pref.reg_covar in regs else regs[0]
        K0 = Ks[(len(Ks) - 1) // 2] if K0 is None else K0
        stage1: list[CandidateScore] = []
        rm = demos[0].region_means
        plain = (
            replace(PLAIN, n_components=K0, extrapolation=str(fixed_rule or PLAIN.extrapolation))
            if self.plain
            and self.task_frame_sets is None
            and self.fixed_scale is not False
            and rm is not None
            and rm.shape[1] >= 2
            else None
        )
        first = [Candidate(K0, r0, f, s, rule) for f, s in sets] + ([plain] if plain else [])
        if len(first) > 1:
            stage1 = self._rank(self._score(first, folds, demos, 1, mapper))
            p1 = None if pref is None else Candidate(K0, r0, pref.task_frames, pref.scale, rule)
            chosen = self._pick(stage1, p1)
            frames, scale = chosen.task_frames, chosen.scale
        else:
            chosen = None
            frames, scale = sets[0]
        if chosen is not None and chosen == plain:
            return self._finish(
                stage1, plain, scheme, folds, demos, Ks, regs, sets, fixed_rule, averaged=()
            )
        # Stage 2: K x regularisation for that task-frame set (stage 1's scores reused).
        done = {s.candidate: s for s in stage1}
        grid2 = [Candidate(K, r, frames, scale, rule) for r in regs for K in Ks]
        new2 = iter(self._score([c for c in grid2 if c not in done], folds, demos, 2, mapper))
        stage2 = [replace(done[c], stage=2) if c in done else next(new2) for c in grid2]
        stage2 = self._rank(stage2)
        best = self._pick(stage2, pref)
        # Stage 3 (time folds, rule not fixed): the extrapolation rules for that candidate.
        stage3: list[CandidateScore] = []
        rules = [r for r in self.extrapolation if r != rule]
        if scheme == "forward-chaining" and fixed_rule is None and rules:
            first = next(s for s in stage2 if s.candidate == best)
            more = [replace(best, extrapolation=r) for r in rules]
            stage3 = self._variants(first, more, 3, folds, demos, mapper)
            best = self._pick(stage3, best)
        # Stage 4 (more than one initialisation): the initialisations for that candidate.
        stage4: list[CandidateScore] = []
        own = str((self.model_params or {}).get("init", ToolTissueModel().init))
        inits = [str(i) for i in dict.fromkeys(self.init) if i != own]
        if inits:
            first = next(s for s in (stage3 or stage2) if s.candidate == best)
            more = [replace(best, init=i) for i in inits]
            stage4 = self._variants(first, more, 4, folds, demos, mapper)
            best = self._pick(stage4, best)
        averaged: tuple[tuple[tuple[str, ...], bool], ...] = ()
        if self.average is not None and stage1:
            top = min(s.criterion for s in stage1)
            averaged = tuple(
                (s.candidate.task_frames, s.candidate.scale)
                for s in sorted(stage1, key=lambda s: s.criterion)
                if s.criterion <= top + self.average
                and s.candidate != plain
                and (s.candidate.task_frames, s.candidate.scale) != (best.task_frames, best.scale)
            )
        return self._finish(
            stage1 + stage2 + stage3 + stage4,
            best,
            scheme,
            folds,
            demos,
            Ks,
            regs,
            sets,
            fixed_rule,
            averaged=averaged,
        )

    def _finish(
        self,
        ordered: list[CandidateScore],
        best: Candidate,
        scheme: str,
        folds,
        demos: Sequence[Demonstration],
        Ks: Sequence[int],
        regs: Sequence[float],
        sets,
        fixed_rule,
        *,
        averaged: tuple[tuple[tuple[str, ...], bool], ...],
    ) -> ModelSelection:
        """Set ``result_`` and ``best_params_`` from the scores and the choice."""
        # What the user fixed (a grid of one); the extrapolation rule only where it was given
        # (comparing rules is off by default, which fixes nothing).
        overridden = tuple(
            name
            for name, grid in (
                ("n_components", Ks),
                ("reg_covar", regs),
                ("frames", sets),
            )
            if len(grid) == 1
        ) + (("extrapolation",) if fixed_rule is not None else ())
        self.result_ = SelectionResult(
            scores=tuple(ordered),
            best=best,
            scheme=scheme,
            folds=tuple(name for name, _, _ in folds),
            n_training_frames=int(sum(int(d.tool_visible.sum()) for d in demos)),
            tie_tolerance=self.tie_tolerance,
            overridden=overridden,
            tie_se=self.tie_se,
            average=self.average,
            averaged=averaged,
        )
        self.best_params_ = best.params()
        if self.average is not None:
            self.best_params_["average_frames"] = averaged
        return self
