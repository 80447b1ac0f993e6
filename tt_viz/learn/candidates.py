"""The points of model selection's grid, their scores, and the table a selection leaves
(metrics.json's ``model_selection``, the run summary's table): plain records, no fitting here
(:mod:`tt_viz.learn.selection` fits and chooses)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from tt_viz.learn.task_frames import SAMPLE_DIM

__all__ = [
    "CRITERION",
    "Candidate",
    "CandidateScore",
    "SelectionFailure",
    "SelectionResult",
    "frames_label",
]

CRITERION = (
    "held-out GMR prediction error: mean position px / the best candidate's + mean angle deg / "
    "the best candidate's (lower is better)"
)


class SelectionError(ValueError):
    """Model selection cannot score its candidates on these training frames."""


def frames_label(task_frames: Sequence[str], scale: bool, init: str | None = None) -> str:
    """A task-frame set as tables show it: ``"tissue+region:0 (scaled)"``, `` [kmeans]`` with an
    init."""
    return "+".join(task_frames) + (" (scaled)" if scale else "") + (f" [{init}]" if init else "")


@dataclass(frozen=True)
class Candidate:
    """One point of the grid: the model settings that selection chooses between."""

    n_components: int
    reg_covar: float
    task_frames: tuple[str, ...]
    scale: bool
    extrapolation: str = "velocity"
    init: str | None = None
    reg_type: str = "relative"

    @property
    def frames_label(self) -> str:
        """``"tissue+region:0 (scaled)"`` (`` [kmeans]`` with an init): as shown in tables."""
        return frames_label(self.task_frames, self.scale, self.init)

    @property
    def n_parameters(self) -> int:
        """Free parameters of the TP-GMM: K - 1 weights, per component and frame a mean (5)
        and a symmetric covariance (15)."""
        P = len(self.task_frames)
        return (self.n_components - 1) + self.n_components * P * (
            SAMPLE_DIM + SAMPLE_DIM * (SAMPLE_DIM + 1) // 2
        )

    def to_json(self) -> dict[str, object]:
        """As in metrics.json's ``model_selection.chosen``: :meth:`params` with the task frames
        as a list under ``frames`` (the file's key)."""
        p = self.params()
        return {"frames": list(p.pop("task_frames")), **p}

    def params(self) -> dict[str, object]:
        """The :class:`ToolTissueModel` parameters it sets."""
        return {
            "n_components": self.n_components,
            "reg_covar": self.reg_covar,
            "task_frames": self.task_frames,
            "scale": self.scale,
            "extrapolation": self.extrapolation,
            **({} if self.init is None else {"init": self.init}),
            **({} if self.reg_type == "relative" else {"reg_type": self.reg_type}),
        }


@dataclass(frozen=True)
class CandidateScore:
    """A candidate's scores.

    Attributes
    ----------
    candidate : the settings.
    heldout_px : mean held-out position error of the GMR prediction (pixels; inf where a fold
        failed), pooled over the folds' held-out frames.
    heldout_deg : mean held-out angle error (degrees; inf where a fold failed).
    heldout_ll : mean held-out log-likelihood per frame of the prediction (nats; -inf where a
        fold failed): reported, not used to choose.
    fold_ll : per fold, the mean log-likelihood over its held-out frames.
    bic : BIC of the model fitted on all training frames (None where that fit failed).
    stage : 1 (task-frame sets), 2 (components x regularisation), 3 (extrapolation rules) or 4
        (initialisations).
    error : why a fit failed, or None.
    fold_px, fold_deg : per fold, the mean position (px) and angle (°) error over its held-out
        frames (empty where a fold failed).
    """

    candidate: Candidate
    heldout_px: float
    heldout_deg: float
    heldout_ll: float
    fold_ll: tuple[float, ...]
    bic: float | None
    stage: int
    error: str | None = None
    criterion: float = np.inf
    fold_px: tuple[float, ...] = ()
    fold_deg: tuple[float, ...] = ()


@dataclass(frozen=True)
class SelectionResult:
    """The table of scores and the choice (frozen; :meth:`to_dict` is ``model_selection``)."""

    scores: tuple[CandidateScore, ...]
    best: Candidate
    scheme: str
    folds: tuple[str, ...]
    n_training_frames: int
    tie_tolerance: float
    overridden: tuple[str, ...] = field(default=())
    tie_se: float | None = None
    average: float | None = None
    averaged: tuple[tuple[tuple[str, ...], bool], ...] = ()

    def to_dict(self) -> dict[str, object]:
        """JSON-ready: the scheme, folds, the choice and one row per candidate."""
        return {
            "criterion": CRITERION,
            "scheme": self.scheme,
            "folds": list(self.folds),
            "training_frames": self.n_training_frames,
            "tie_tolerance": self.tie_tolerance,
            "tie_se": self.tie_se,
            "overridden": list(self.overridden),
            "chosen": self.best.to_json(),
            "average": self.average,
            "averaged_with": [{"frames": list(f), "scale": sc} for f, sc in self.averaged],
            "candidates": [
                {
                    "n_components": s.candidate.n_components,
                    "reg_covar": s.candidate.reg_covar,
                    "frames": list(s.candidate.task_frames),
                    "scale": s.candidate.scale,
                    "extrapolation": s.candidate.extrapolation,
                    "init": s.candidate.init,
                    "n_parameters": s.candidate.n_parameters,
                    "heldout_px": _finite_or_none(s.heldout_px),
                    "heldout_deg": _finite_or_none(s.heldout_deg),
                    "criterion": _finite_or_none(s.criterion),
                    "heldout_ll": _finite_or_none(s.heldout_ll),
                    "fold_ll": [_finite_or_none(v) for v in s.fold_ll],
                    "fold_px": [_finite_or_none(v) for v in s.fold_px],
                    "fold_deg": [_finite_or_none(v) for v in s.fold_deg],
                    "bic": s.bic,
                    "stage": s.stage,
                    "chosen": s.candidate == self.best,
                    "error": s.error,
                }
                for s in self.scores
            ],
        }

    def table_lines(self) -> list[str]:
        """A compact text table (the run summary's): one row per candidate, best marked."""
        lines = [
            f"model selection ({self.scheme}, {len(self.folds)} folds, "
            f"{self.n_training_frames} training frames; score: held-out px / best + "
            "held-out deg / best)",
            f"  {'':2}{'frames':<30}{'K':>4}{'reg':>8}{'extrap.':>10}{'params':>8}{'px':>8}"
            f"{'deg':>7}{'score':>7}{'held-out ll':>13}{'BIC':>11}",
        ]
        for s in self.scores:
            c = s.candidate
            mark = "*" if c == self.best else ""
            ok = np.isfinite(s.heldout_px)
            px = f"{s.heldout_px:.2f}" if ok else "failed"
            deg = f"{s.heldout_deg:.2f}" if ok else "-"
            crit = f"{s.criterion:.3f}" if np.isfinite(s.criterion) else "-"
            ll = f"{s.heldout_ll:.3f}" if np.isfinite(s.heldout_ll) else "-"
            bic = f"{s.bic:.0f}" if s.bic is not None else "-"
            lines.append(
                f"  {mark:<2}{c.frames_label:<30}{c.n_components:>4}{c.reg_covar:>8.0e}"
                f"{c.extrapolation:>10}{c.n_parameters:>8}{px:>8}{deg:>7}{crit:>7}{ll:>13}{bic:>11}"
            )
        if self.averaged:
            labels = ", ".join(frames_label(f, sc) for f, sc in self.averaged)
            lines.append(f"  * averaged with (stage-1 score within {self.average:g}): {labels}")
        return lines


@dataclass(frozen=True)
class SelectionFailure:
    """A selection that could not score any candidate, and the model fitted instead.

    ``table_lines`` and ``to_dict`` stand in for :class:`SelectionResult`'s (no scores)."""

    message: str
    fallback: Candidate
    scores: tuple[CandidateScore, ...] = ()

    def to_dict(self) -> dict[str, object]:
        """JSON-ready: what failed and the model fitted instead (metrics ``model_selection``)."""
        return {
            "criterion": CRITERION,
            "failed": self.message,
            "fallback": self.fallback.to_json(),
            "chosen": self.fallback.to_json(),
            "candidates": [],
        }

    def table_lines(self) -> list[str]:
        c = self.fallback
        return [
            f"model selection failed ({self.message}); fitted the paper's model instead: "
            f"{c.frames_label}, {c.n_components} components"
        ]


def _finite_or_none(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None
