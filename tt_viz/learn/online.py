"""Online prediction: follow a session done at its own pace.

The offline prediction (:meth:`tt_viz.learn.estimator.ToolTissueModel.predict`) conditions GMR on
the session's normalised time ``t``. Demonstrations done at different paces are at different points
of the task at one ``t``, and a time-only model cannot know how far along a new session is: its
error has a floor set by the spread of paces. While a session plays, its tool poses up to the
current frame are known; :class:`OnlinePredictor` uses them to estimate the session's *phase* (the
model time ``tau`` whose GMR mean matches what was observed) and predicts ``horizon`` frames ahead
at the extrapolated phase.

Method (``method="dtw"``)
-------------------------
1. Template: GMR of each task frame's local pose ``[x, y, cos, sin]`` on ``tau`` over a grid of
   ``n_grid`` phases in [0, 1] (the model's mean curve, in the model's own task frames). The time
   model blurs the task over the training paces, so with the training demonstrations the
   template is sharpened first (``n_align`` rounds): each demonstration's phase is estimated as
   below, a model with the same settings is refitted on phase instead of time, and its mean curve
   becomes the template (and the model the online prediction is made with).
2. Cost of observation ``i`` (a frame where the tool was seen, its local samples
   :meth:`~tt_viz.learn.estimator.ToolTissueModel.local_samples`) at grid phase ``g``: half the
   squared distance to the template, position and direction blocks each scaled by the model's
   mean GMR variance of that block, summed over task frames, plus a weak prior
   ``((tau_g - t_i) / prior_std)^2 / 2`` that the phase is near the time.
3. Open-end dynamic time warping over the observations in order: ``D_i(g) = c_i(g) +
   min_{g - w_i <= g' <= g} D_{i-1}(g')`` (monotone; ``w_i`` allows ``max_rate`` times the nominal
   rate over the frames since the previous observation). The phase estimate after observation
   ``i`` is ``phi_i = argmin_g D_i(g)``: it depends on observations ``<= i`` only.
4. Rate: the least-squares slope of ``phi`` over the observations of the last ``window`` frames,
   relative to the nominal rate ``dt``, clipped to ``rate_bounds`` (1 with fewer than two). The
   default bounds ``(1, 1)`` keep the nominal rate: on the synthetic families the estimated
   slope was noisier than the few per cent of pace it would recover (``bench_accuracy.py``).
5. Offset (``offset``): the residual of the last observation from the template at its phase
   (first task frame's position, and angle; with ``offset_window > 1`` the mean residual of the
   observations of the last ``offset_window`` frames) is added to the prediction, mapped by that
   frame at the frame predicted. The prediction is then the last observed pose moved by the
   template's displacement between its phase and the phase predicted: what the session does
   differently from the mean curve persists. Against a 40-frame mean, the last residual alone
   cut the error 10 frames ahead by a third (regional family) and a fifth (own family), and
   5 frames ahead by a half and two fifths (``bench_accuracy.py``).
   Tried without gain there: a residual that decays with the frames ahead, a rate from the
   whole observed history (least squares, clipped to +-15 %), and a direct K-step GMR of the
   residual on the last phase and residual (a mixture over the training pairs, or a linear
   gain): with a few training sessions these were no better, or worse, on one family or both.
6. The prediction for frame ``f`` with horizon ``K`` takes the last observation ``i*`` at a frame
   ``<= f - K``: ``tau_f = clip(phi_i* + rate_i* (t_f - t_i*), 0, 1)``, and predicts with the
   model's GMR at ``tau_f`` mapped to the image with frame ``f``'s tissue frames (the tissue is
   observed live; the tool pose is what is predicted). Frames with fewer than
   ``min_observations`` observations at frames ``<= f - K`` fall back to the offline prediction
   (``tau_f = t_f``).

``method="nearest"`` is the plain baseline: ``phi_i`` is the grid phase of the template point
nearest observation ``i`` (same cost, no prior, no warping path), extrapolated at the nominal rate
(use it with ``n_align=0, offset=False`` for the plain predictor).

Causality: ``phi_i``, the rate and the offset after observation ``i`` use observations ``<= i``
(poses and tissue frames at those frames); frame ``f`` adds only its own tissue frames. The
tissue frames themselves come from the pipeline, whose reference frame takes its axes from one
training frame of the session (see :func:`tt_viz.pipeline.tissue_stage`): a tissue-only quantity,
not the tool pose.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from numbers import Integral, Real
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray
from sklearn.base import BaseEstimator, clone
from sklearn.utils.validation import check_is_fitted

from tt_viz.learn.estimator import Demonstration, PosePrediction, ToolTissueModel, task_parameters
from tt_viz.learn.task_frames import POSE_DIMS
from tt_viz.model import gmr
from tt_viz.model._validation import Interval, StrOptions

__all__ = [
    "METHODS",
    "OnlinePrediction",
    "OnlinePredictor",
]


Array = NDArray[np.float64]
METHODS = ("dtw", "nearest")
_VAR_FLOOR = 1e-6


@dataclass(frozen=True)
class OnlinePrediction:
    """The online prediction of one session for one horizon.

    Attributes
    ----------
    horizon : frames ahead (the prediction for frame f uses tool poses at frames <= f - horizon).
    phase : shape (T,), the model time each frame was predicted at (``t`` where fallback).
    n_observations : shape (T,), tool poses seen at frames <= f - horizon.
    fallback : shape (T,), True where too few were seen and the offline prediction is used.
    pose : the predicted pose per frame (pixels, radians), as the offline prediction's.
    """

    horizon: int
    phase: Array
    n_observations: NDArray[np.intp]
    fallback: NDArray[np.bool_]
    pose: PosePrediction


class OnlinePredictor(BaseEstimator):
    """Phase-tracking online prediction on top of a fitted :class:`ToolTissueModel`.

    A scikit-learn estimator (``get_params`` / ``set_params`` / ``clone``; parameters checked
    at :meth:`fit`), though it is fitted on a fitted model rather than on data.

    Parameters
    ----------
    method : ``"dtw"`` (open-end time warping against the model's mean curve, with a phase rate
        estimate) or ``"nearest"`` (phase of the nearest template point, nominal rate).
    n_grid : phases in the template grid over [0, 1].
    min_observations : fewest tool poses seen before the online phase replaces the time.
    window : frames over which the phase rate is estimated.
    offset_window : frames over which the residual offset is averaged (1: the last observation's).
    rate_bounds : (low, high) bounds of the phase rate relative to the nominal ``dt`` per frame.
    max_rate : the fastest phase advance the warping path may take, relative to nominal.
    prior_std : standard deviation of the prior of the phase about the normalised time.
    offset : whether the last observation's residual from the template is carried into the
        prediction (the prediction is then the last observed pose moved by the template's
        displacement between the two phases).
    offset_window : frames over which the residual offset is averaged (1: the last
        observation's).
    n_align : rounds of phase alignment of the training demonstrations (see :meth:`fit`).
    direction_weight : weight of the direction block in an observation's cost against the
        template, relative to the position block (0: position alone).
    template : ``"mean"``: with training demonstrations, the template is their mean path over
        phase (each demonstration's local samples interpolated onto the phase grid, then
        averaged), and a prediction's mean follows it; ``"gmr"``: the phase model's GMR mean
        curve (also what ``"mean"`` falls back to without demonstrations).
    """

    _parameter_constraints: ClassVar[dict[str, list[Any]]] = {
        "method": [StrOptions(set(METHODS))],
        "n_grid": [Interval(Integral, 2, None, closed="left")],
        "min_observations": [Interval(Integral, 1, None, closed="left")],
        "window": [Interval(Integral, 2, None, closed="left")],
        "rate_bounds": [tuple, list],
        "max_rate": [Interval(Real, 1.0, None, closed="left")],
        "prior_std": [Interval(Real, 0.0, None, closed="neither")],
        "offset": ["boolean"],
        "offset_window": [Interval(Integral, 1, None, closed="left")],
        "n_align": [Interval(Integral, 0, None, closed="left")],
        "template": [StrOptions({"mean", "gmr"})],
        "direction_weight": [Interval(Real, 0.0, None, closed="left")],
    }

    def __init__(
        self,
        method: str = "dtw",
        *,
        n_grid: int = 401,
        min_observations: int = 2,
        window: int = 40,
        rate_bounds: tuple[float, float] = (1.0, 1.0),
        max_rate: float = 3.0,
        prior_std: float = 0.05,
        offset: bool = True,
        offset_window: int = 1,
        n_align: int = 0,
        template: str = "mean",
        direction_weight: float = 0.0,
    ) -> None:
        self.method = method
        self.n_grid = n_grid
        self.min_observations = min_observations
        self.window = window
        self.rate_bounds = rate_bounds
        self.max_rate = max_rate
        self.prior_std = prior_std
        self.offset = offset
        self.offset_window = offset_window
        self.n_align = n_align
        self.template = template
        self.direction_weight = direction_weight

    def _check_params(self) -> None:
        """scikit-learn's checks of ``_parameter_constraints``, then the rate bounds."""
        self._validate_params()
        lo, hi = self.rate_bounds
        if not 0.0 < lo <= 1.0 <= hi:
            raise ValueError(f"rate_bounds must satisfy 0 < low <= 1 <= high, got {lo, hi}")

    def fit(self, model: ToolTissueModel, demos: Sequence[Demonstration] = ()) -> OnlinePredictor:
        """Build the phase template from a fitted model (and its training demonstrations).

        With ``demos`` (the demonstrations ``model`` was fitted on) and ``n_align > 0``, the
        template is sharpened: each demonstration's phase is estimated against the template
        (made monotone, interpolated over unseen frames), a model with ``model``'s settings is
        refitted on the demonstrations with their phases in place of their times, and its mean
        curve becomes the template; ``n_align`` times. The time model blurs the task over the
        demonstrations' paces; the phase model does not, and predicts at the estimated phase.

        Attributes set
        --------------
        model_ : the time model (the offline prediction, used where online falls back).
        phase_model_ : the model the template comes from and online predictions are made with
            (``model_`` itself without ``demos`` or with ``n_align == 0``).
        grid_ : shape (G,), the template phases in [0, 1].
        template_ : shape (G, P, 4), ``[x, y, cos, sin]`` per phase and task frame (local
            coordinates of each frame): the demonstrations' mean path with ``template="mean"``
            and demonstrations, else the phase model's GMR mean.
        mean_template_ : whether ``template_`` is the demonstrations' mean path.
        inv_var_ : shape (P, 4), per task frame the inverse of the mean GMR variance of its
            position block (first two) and direction block (last two), floored.
        training_phase_ : tuple of arrays of shape (T_i,), each demonstration's phase estimate
            (empty without alignment).
        """
        self._check_params()
        msg = "OnlinePredictor needs a fitted %(name)s; call its fit first"
        check_is_fitted(model, "tpgmm_", msg=msg)
        self.model_ = model
        self._set_template(model)
        phases: tuple[Array, ...] = ()
        if demos and self.n_align:
            for _ in range(self.n_align):
                phases = tuple(self._training_phase(d) for d in demos)
                warped = [replace(d, t=ph) for d, ph in zip(demos, phases, strict=True)]
                self._set_template(clone(model).fit(warped))
        self.training_phase_ = phases
        self.mean_template_ = self.template == "mean" and bool(demos)
        if self.mean_template_:
            self.template_ = self._mean_path(demos, phases or tuple(d.t for d in demos))
        return self

    def _mean_path(self, demos: Sequence[Demonstration], phases: Sequence[Array]) -> Array:
        """The demonstrations' mean local path ``[x, y, cos, sin]`` per grid phase and task frame,
        shape (G, P, 4): each one's seen samples interpolated onto the grid by its phase (held
        at its ends), averaged over the demonstrations."""
        paths = []
        for d, phase in zip(demos, phases, strict=True):
            Z = self.model_.local_samples(d)
            ok = d.tool_visible & np.isfinite(Z).all(axis=(1, 2))
            if ok.sum() < 2:
                continue
            x = np.maximum.accumulate(np.asarray(phase, dtype=np.float64)[ok])
            x, first = np.unique(x, return_index=True)  # interpolation needs rising phases
            z = Z[ok][first][..., 1:]  # (n, P, 4)
            flat = z.reshape(z.shape[0], -1)
            path = np.column_stack(
                [np.interp(self.grid_, x, flat[:, c]) for c in range(flat.shape[1])]
            )
            paths.append(path.reshape(self.grid_.size, *z.shape[1:]))
        if not paths:
            return self.template_
        return np.mean(paths, axis=0)

    def _set_template(self, model: ToolTissueModel) -> None:
        tp = model.tpgmm_
        grid = np.linspace(0.0, 1.0, self.n_grid)
        P = tp.means_.shape[1]
        template = np.empty((self.n_grid, P, len(POSE_DIMS)))
        inv_var = np.empty((P, len(POSE_DIMS)))
        for m in range(P):
            mean, cov, _ = gmr(
                tp.weights_, tp.means_[:, m], tp.covariances_[:, m], grid, (0,), POSE_DIMS
            )
            assert cov is not None
            var = np.diagonal(cov, axis1=-2, axis2=-1).mean(axis=0)  # (4,)
            inv_var[m, :2] = 1.0 / max(float(var[:2].mean()), _VAR_FLOOR)
            inv_var[m, 2:] = 1.0 / max(float(var[2:].mean()), _VAR_FLOOR)
            template[:, m] = mean
        self.phase_model_ = model
        self.grid_ = grid
        self.template_ = template
        self.inv_var_ = inv_var

    def _training_phase(self, demo: Demonstration) -> Array:
        """A training demonstration's phase per frame (T,): the running maximum of its
        phase estimates, interpolated over the frames where the tool was not seen."""
        idx, phi = self.observed_phase(demo)
        if idx.size == 0:
            return demo.t.astype(np.float64)
        return np.interp(demo.frame, demo.frame[idx], np.maximum.accumulate(phi))

    def _check_fitted(self) -> None:
        check_is_fitted(self, "template_")

    # -- phase --------------------------------------------------------------------------------

    def _observations(self, demo: Demonstration) -> tuple[NDArray[np.intp], Array]:
        """Indices (n,) of the frames where the tool was seen, in frame order, and their local
        samples (n, P, 5)."""
        Z = self.model_.local_samples(demo)
        seen = demo.tool_visible & np.isfinite(Z).all(axis=(1, 2))
        idx = np.flatnonzero(seen)
        idx = idx[np.argsort(demo.frame[idx], kind="stable")]
        return idx, Z[idx]

    def _costs(self, Z: Array) -> Array:
        """Cost (n, G) of each observation's local samples (n, P, 5) at each template phase."""
        diff = Z[:, None, :, 1:] - self.template_[None]  # (n, G, P, 4)
        w = self.inv_var_ * np.array([1.0, 1.0, self.direction_weight, self.direction_weight])
        return 0.5 * np.einsum("ngpd,pd->ng", diff**2, w)

    def observed_phase(self, demo: Demonstration) -> tuple[NDArray[np.intp], Array]:
        """The phase estimate after each observation, from the observations up to it only.

        Returns
        -------
        index : shape (n,), indices into the demonstration's frames of the observations (the
            frames where the tool was seen), in frame order.
        phase : shape (n,), ``phi_i`` in [0, 1] (model time) after observation i.
        """
        idx, phase, _, _ = self._track(demo)
        return idx, phase

    def _track(self, demo: Demonstration) -> tuple[NDArray[np.intp], Array, Array, Array]:
        """Observation indices (n,), phases (n,) and the residuals of each observation from the
        template at its phase in the first task frame: position (n, 2) in that frame's units and
        angle (n,) in radians."""
        self._check_fitted()
        idx, Z = self._observations(demo)
        if idx.size == 0:
            return idx, np.empty(0), np.empty((0, 2)), np.empty(0)
        cost = self._costs(Z)
        if self.method == "nearest":
            best = np.argmin(cost, axis=1)
        else:
            best = self._warp(demo, idx, cost)
        tmpl = self.template_[best, 0]  # (n, 4)
        resid_xy = Z[:, 0, 1:3] - tmpl[:, :2]
        resid_angle = np.arctan2(Z[:, 0, 4], Z[:, 0, 3]) - np.arctan2(tmpl[:, 3], tmpl[:, 2])
        resid_angle = np.arctan2(np.sin(resid_angle), np.cos(resid_angle))
        return idx, self.grid_[best], resid_xy, resid_angle

    def _warp(self, demo: Demonstration, idx: NDArray[np.intp], cost: Array) -> NDArray[np.intp]:
        """Open-end monotone warping of the observations (n,) onto the grid; the grid index of
        the best path's end after each observation, shape (n,)."""
        cost = cost + 0.5 * ((self.grid_[None] - demo.t[idx][:, None]) / self.prior_std) ** 2
        dt = _nominal_dt(demo)
        dgrid = self.grid_[1] - self.grid_[0]
        frames = demo.frame[idx]
        gaps = np.diff(frames, prepend=frames[0])
        widths = np.ceil(self.max_rate * np.maximum(gaps, 1) * dt / dgrid).astype(np.intp)
        widths = np.minimum(widths, self.n_grid - 1)
        D = cost[0].copy()
        best = np.empty(idx.size, dtype=np.intp)
        best[0] = int(np.argmin(D))
        for i in range(1, idx.size):
            D = cost[i] + _running_min(D, int(widths[i]))
            D -= D.min()
            best[i] = int(np.argmin(D))
        return best

    def _rates(self, frames: Array, phase: Array, dt: float) -> Array:
        """Relative phase rate after each observation, shape (n,): the least-squares slope of
        ``phase`` over the observations in the last ``window`` frames, over ``dt``, clipped."""
        if self.method == "nearest":
            return np.ones(frames.size)
        x = frames - frames[0] if frames.size else frames
        c = [np.concatenate([[0.0], np.cumsum(v)]) for v in (np.ones_like(x), x, phase, x * x)]
        cxy = np.concatenate([[0.0], np.cumsum(x * phase)])
        hi = np.arange(1, frames.size + 1)
        lo = np.searchsorted(frames, frames - self.window, side="right")
        n, sx, sy, sxx = (v[hi] - v[lo] for v in c)
        sxy = cxy[hi] - cxy[lo]
        den = n * sxx - sx * sx
        with np.errstate(invalid="ignore", divide="ignore"):
            slope = np.where((n >= 2) & (den > 0), (n * sxy - sx * sy) / den, dt)
        return np.clip(slope / dt, *self.rate_bounds)

    def _plan(self, demo: Demonstration, horizon: int) -> dict[str, Array]:
        """Phase, counts, fallback and the residual offsets per frame for ``horizon``."""
        self._check_fitted()
        if int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon must be an integer >= 1 frame, got {horizon!r}")
        idx, phi, resid_xy, resid_angle = self._track(demo)
        frames = demo.frame[idx].astype(np.float64)
        dt = _nominal_dt(demo)
        rate = self._rates(frames, phi, dt)
        n_obs = np.searchsorted(frames, demo.frame - horizon, side="right").astype(np.intp)
        fallback = n_obs < self.min_observations
        last = np.maximum(n_obs - 1, 0)
        phase = demo.t.astype(np.float64).copy()
        T = len(demo)
        off_xy, off_angle = np.zeros((T, 2)), np.zeros(T)
        if idx.size:
            ahead = demo.t - demo.t[idx][last]
            online = np.clip(phi[last] + rate[last] * ahead, 0.0, 1.0)
            phase = np.where(fallback, phase, online)
            if self.offset:
                lo = np.searchsorted(frames, frames - self.offset_window, side="right")
                mean_xy = _window_mean(resid_xy, lo)[last]
                c, s = _window_mean(np.cos(resid_angle), lo), _window_mean(np.sin(resid_angle), lo)
                keep = ~fallback
                off_xy[keep] = mean_xy[keep]
                off_angle[keep] = np.arctan2(s, c)[last][keep]
        return {
            "phase": phase,
            "n_observations": n_obs,
            "fallback": fallback,
            "offset_xy": off_xy,
            "offset_angle": off_angle,
        }

    def predict_phase(
        self, demo: Demonstration, horizon: int
    ) -> tuple[Array, NDArray[np.intp], NDArray[np.bool_]]:
        """The model time to predict each frame at, from tool poses ``horizon`` frames back.

        Parameters
        ----------
        demo : the session (its frame numbers, times, tissue frames and observed tool poses).
        horizon : frames ahead, >= 1.

        Returns
        -------
        phase : shape (T,), in [0, 1]; ``demo.t`` where ``fallback``.
        n_observations : shape (T,), tool poses seen at frames <= frame - horizon.
        fallback : shape (T,), fewer than ``min_observations`` of them.
        """
        plan = self._plan(demo, horizon)
        return plan["phase"], plan["n_observations"], plan["fallback"]

    def predict(self, demo: Demonstration, horizon: int) -> OnlinePrediction:
        """Predict every frame of ``demo`` from its tool poses ``horizon`` frames back (and its
        tissue frames at the frame predicted)."""
        plan = self._plan(demo, horizon)
        pose = self.phase_model_.predict(replace(demo, t=plan["phase"]))
        fb = plan["fallback"]
        if self.phase_model_ is not self.model_ and fb.any():
            off = self.model_.predict(demo)
            pose = PosePrediction(
                xy=np.where(fb[:, None], off.xy, pose.xy),
                xy_covariance=np.where(fb[:, None, None], off.xy_covariance, pose.xy_covariance),
                angle=np.where(fb, off.angle, pose.angle),
                angle_std=np.where(fb, off.angle_std, pose.angle_std),
                frame_xy=np.where(fb[None, :, None], off.frame_xy, pose.frame_xy),
                frame_xy_covariance=np.where(
                    fb[None, :, None, None], off.frame_xy_covariance, pose.frame_xy_covariance
                ),
            )
        if self.mean_template_:
            # The mean follows the mean path in the first task frame (the GMR's covariance stays).
            g = np.clip(np.rint(plan["phase"] * (self.n_grid - 1)).astype(np.intp), 0, None)
            local = self.template_[np.minimum(g, self.n_grid - 1), 0]  # (T, 4)
            A, b = task_parameters(demo, self.model_.task_frames_, scale=self.model_.scale)
            xy = np.einsum("tij,tj->ti", A[:, 0, 1:3, 1:3], local[:, :2]) + b[:, 0, 1:3]
            d = np.einsum("tij,tj->ti", A[:, 0, 3:5, 3:5], local[:, 2:4])
            keep = ~fb
            pose = replace(
                pose,
                xy=np.where(keep[:, None], xy, pose.xy),
                angle=np.where(keep, np.arctan2(d[:, 1], d[:, 0]), pose.angle),
                frame_xy=pose.frame_xy + np.where(keep[:, None], xy - pose.xy, 0.0)[None],
            )
        if self.offset:
            A, _ = task_parameters(demo, self.model_.task_frames_, scale=self.model_.scale)
            shift = np.einsum("tij,tj->ti", A[:, 0, 1:3, 1:3], plan["offset_xy"])
            pose = replace(
                pose,
                xy=pose.xy + shift,
                angle=np.arctan2(
                    np.sin(pose.angle + plan["offset_angle"]),
                    np.cos(pose.angle + plan["offset_angle"]),
                ),
                frame_xy=pose.frame_xy + shift[None],
            )
        return OnlinePrediction(
            horizon=int(horizon),
            phase=plan["phase"],
            n_observations=plan["n_observations"],
            fallback=plan["fallback"],
            pose=pose,
        )


def _window_mean(values: Array, lo: NDArray[np.intp]) -> Array:
    """Mean of ``values`` (n, ...) over rows ``lo[i] .. i`` for each i, shape (n, ...)."""
    c = np.concatenate([np.zeros((1, *values.shape[1:])), np.cumsum(values, axis=0)])
    hi = np.arange(1, values.shape[0] + 1)
    n = (hi - lo).reshape(-1, *([1] * (values.ndim - 1)))
    return (c[hi] - c[lo]) / n


def _nominal_dt(demo: Demonstration) -> float:
    """Normalised time per frame of the session, ``(t_last - t_first) / (frames spanned)``."""
    span = float(demo.frame.max() - demo.frame.min()) if len(demo) > 1 else 0.0
    if span <= 0:
        return 1.0
    return float((demo.t.max() - demo.t.min()) / span) or 1.0


def _running_min(D: Array, width: int) -> Array:
    """``out[g] = min(D[max(0, g - width) : g + 1])``, shape (G,)."""
    out = D.copy()
    for s in range(1, width + 1):
        np.minimum(out[s:], D[:-s], out=out[s:])
    return out
