"""The tool–tissue interaction model: a time-conditioned TP-GMM over frame-relative tool poses.

Each demonstration gives, per frame, normalised time ``t``, the tool pose (tip ``xy``, shaft angle)
in the image and the tissue reference frame. A sample is ``[t, x, y, cos(angle), sin(angle)]``:
the orientation enters as a unit direction, which a task frame rotates like any direction, so the
model handles it linearly and never averages raw angles across ±180°. Each task frame ``m`` is an
affine map ``x = A_m z + b_m`` from its local coordinates to the image:

- ``"tissue"``: ``A = diag(1, R_ref, R_ref)``, ``b = [0, c_ref, 0, 0]`` (optionally with the
  tissue's scale on the position block);
- ``"region:j"``: the frame of tissue region j (0-based, in the regions' order): origin at that
  region's mean, axes the tissue frame's (so it turns with the tissue as a whole, while its
  origin follows the region the tool works on, which may move differently from the far ones);
  with ``scale``, the tissue's scale as well. Needs ``Demonstration.region_means``.
- ``"pca"``: the paper's per-frame PCA frame of the region means
  (:func:`tt_viz.tissue.frames.pca_frames`, computed from ``Demonstration.region_means``, not the
  demonstration's tissue frames), with ``scale`` its spread: the frame of the plain reference model,
  a candidate of the selection;
- ``"image"``: the identity.

The rotation of a region frame is deliberately the tissue frame's, not the region's own: a
region's own orientation (its landmarks' PCA, or a Kabsch fit of them) is ill-conditioned for
the small, near-isotropic groups of landmarks a region holds, while the tissue frame's is
estimated from all region means (see :func:`tt_viz.tissue.frames.tissue_frames`).

Reproduction for a new demonstration runs GMR on ``t`` in each frame, maps each result into the
image with that demonstration's frames and fuses them by a product of Gaussians. The predicted
direction's angle is the orientation: the angle of the GMR mean of ``(cos, sin)``, a weighted
chordal mean on SO(2) of the components' conditional directions (for two unit directions a point
on their SLERP arc, but at the weights' SLERP parameter only when the weights are equal); its
standard deviation comes from the direction's covariance.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from numbers import Integral, Real
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray
from sklearn.base import BaseEstimator
from sklearn.utils.validation import check_is_fitted

from tt_viz.geometry import wrap_angle
from tt_viz.learn.task_frames import (
    POSE_DIMS,
    SAMPLE_DIM,
    TASK_FRAME_NAMES,
    check_task_frames,
    region_index,
    tissue_scale,
)
from tt_viz.model import TPGMM, angle_gaussian_from_direction, to_local
from tt_viz.model._validation import Interval, StrOptions
from tt_viz.model.extrapolation import EXTRAPOLATION_RULES
from tt_viz.tissue.frames import TissueFrames, pca_frames, relative_pose

__all__ = [
    "Demonstration",
    "PosePrediction",
    "TooFewFramesError",
    "ToolTissueModel",
    "average_predictions",
    "local_samples",
    "normalised_time",
    "samples",
    "task_parameters",
]


Array = NDArray[np.float64]


def normalised_time(frame: ArrayLike, n_frames: int) -> Array:
    """Normalised time ``t = frame / (n_frames - 1)`` in [0, 1] of frame numbers (0-based), the
    model's input (0 for a one-frame session)."""
    return np.asarray(frame, dtype=np.float64) / max(int(n_frames) - 1, 1)


class TooFewFramesError(ValueError):
    """Fewer training frames (with the tool seen) than the model has components."""

    def __init__(self, n_frames: int, n_components: int) -> None:
        super().__init__(
            f"{n_frames} training frames with the tool seen are fewer than the model's "
            f"{n_components} components"
        )
        self.n_frames = n_frames
        self.n_components = n_components


@dataclass(frozen=True)
class Demonstration:
    """One demonstration's model inputs (all arrays share the leading frame axis T).

    Attributes
    ----------
    name : session name.
    frame : shape (T,), frame numbers (0-based) in the session.
    t : shape (T,), normalised time ``frame / (n_frames - 1)``.
    tool_xy : shape (T, 2), tool tip in pixels; NaN allowed where ``tool_visible`` is False.
    tool_angle : shape (T,), tool angle, radians; NaN allowed where ``tool_visible`` is False.
    tissue_frames : the tissue reference frames at those frames.
    tool_visible : shape (T,), whether the tool pose was seen (a mask gave it, or the point
        tracker saw the tip and shaft); the model is fitted and scored on these frames only and
        predicts every frame. None (the default) means seen in every frame.
    tool_confidence : shape (T,), the tracker's confidence in the pose, in [0, 1] (0 where not
        seen). None (the default) means 1 where seen.
    region_means : shape (T, R, 2), pixels: each tissue region's mean (the origins of the
        ``"region:j"`` task frames), or None where not known.
    region_valid : shape (T, R), where each region's mean was measured (not carried; the
        weights of the layout's fit and alignment, :mod:`tt_viz.tissue.layout`), or None (all).
    """

    name: str
    frame: NDArray[np.intp]
    t: Array
    tool_xy: Array
    tool_angle: Array
    tissue_frames: TissueFrames
    # None is replaced by the default arrays on construction: never None afterwards.
    tool_visible: NDArray[np.bool_] | None = None
    tool_confidence: Array | None = None
    region_means: Array | None = None
    region_valid: NDArray[np.bool_] | None = None

    def __post_init__(self) -> None:
        T = int(np.shape(self.t)[0])
        seen = (
            np.ones(T, dtype=bool)
            if self.tool_visible is None
            else np.asarray(self.tool_visible, dtype=bool)
        )
        if seen.shape != (T,):
            raise ValueError(f"Expected tool_visible of shape ({T},), got {seen.shape}")
        conf = (
            seen.astype(np.float64)
            if self.tool_confidence is None
            else np.asarray(self.tool_confidence, dtype=np.float64)
        )
        if conf.shape != (T,):
            raise ValueError(f"Expected tool_confidence of shape ({T},), got {conf.shape}")
        if self.region_means is not None:
            rm = np.asarray(self.region_means, dtype=np.float64)
            if rm.ndim != 3 or rm.shape[0] != T or rm.shape[2] != 2:
                raise ValueError(f"Expected region_means of shape ({T}, R, 2), got {rm.shape}")
            object.__setattr__(self, "region_means", rm)
        if self.region_valid is not None:
            rv = np.asarray(self.region_valid, dtype=bool)
            if self.region_means is None or rv.shape != self.region_means.shape[:2]:
                raise ValueError(
                    f"Expected region_valid of the region means' shape (T, R), got {rv.shape}"
                )
            object.__setattr__(self, "region_valid", rv)
        object.__setattr__(self, "tool_visible", seen)
        object.__setattr__(self, "tool_confidence", conf)

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def subset(self, mask: NDArray[np.bool_]) -> Demonstration:
        """The frames where ``mask`` (shape (T,)) is True (times are kept, not renormalised)."""
        f = self.tissue_frames
        return Demonstration(
            name=self.name,
            frame=self.frame[mask],
            t=self.t[mask],
            tool_xy=self.tool_xy[mask],
            tool_angle=self.tool_angle[mask],
            tissue_frames=TissueFrames(
                origin=f.origin[mask],
                angle=f.angle[mask],
                axes=f.axes[mask],
                spread=f.spread[mask],
                layout=f.layout,
            ),
            tool_visible=self.tool_visible[mask],
            tool_confidence=self.tool_confidence[mask],
            region_means=None if self.region_means is None else self.region_means[mask],
            region_valid=None if self.region_valid is None else self.region_valid[mask],
        )


@dataclass(frozen=True)
class PosePrediction:
    """Predicted tool pose per frame.

    Attributes
    ----------
    xy : shape (T, 2), pixels.
    xy_covariance : shape (T, 2, 2), pixels^2.
    angle : shape (T,), radians.
    angle_std : shape (T,), radians.
    frame_xy : shape (P, T, 2), each task frame's own prediction before fusion (image pixels).
    frame_xy_covariance : shape (P, T, 2, 2).
    extrapolated : shape (T,), True where the frame's time lies outside the training times
        (the model's extrapolation rule decided the prediction there); None where unknown.
    """

    xy: Array
    xy_covariance: Array
    angle: Array
    angle_std: Array
    frame_xy: Array
    frame_xy_covariance: Array
    extrapolated: NDArray[np.bool_] | None = None

    @property
    def xy_std(self) -> Array:
        """Marginal standard deviations of x and y, shape (T, 2)."""
        return np.sqrt(np.diagonal(self.xy_covariance, axis1=-2, axis2=-1))


def samples(demo: Demonstration) -> Array:
    """Model samples ``[t, x, y, cos, sin]`` of a demonstration, shape (T, 5) (NaN where the
    tool pose is NaN)."""
    return np.column_stack([demo.t, demo.tool_xy, np.cos(demo.tool_angle), np.sin(demo.tool_angle)])


def task_parameters(
    demo: Demonstration, task_frames: Sequence[str], *, scale: bool = False
) -> tuple[Array, Array]:
    """Task frames of a demonstration: ``A`` (T, P, 5, 5) and ``b`` (T, P, 5), local -> image.

    With ``scale``, the tissue frame's position block is also scaled by :func:`tissue_scale`, so
    local positions are measured in units of the tissue's own size and a tissue seen closer or
    farther gives the same local path.
    """
    T = len(demo)
    A = np.zeros((T, len(task_frames), SAMPLE_DIM, SAMPLE_DIM))
    b = np.zeros((T, len(task_frames), SAMPLE_DIM))
    s = None
    for m, name in enumerate(task_frames):
        A[:, m] = np.eye(SAMPLE_DIM)
        if name == "image":
            continue
        j = region_index(name)
        if name not in ("tissue", "pca") and j is None:
            raise ValueError(
                f"unknown task frame {name!r}; expected one of {TASK_FRAME_NAMES} or "
                "'region:<index>'"
            )
        if name == "pca":
            if demo.region_means is None:
                raise ValueError("task frame 'pca' needs the demonstration's region_means")
            pca = pca_frames(demo.region_means)
            R = pca.axes
            sp = tissue_scale(pca) if scale else np.ones(T)
            A[:, m, 1:3, 1:3] = R * sp[:, None, None]
            A[:, m, 3:5, 3:5] = R
            b[:, m, 1:3] = pca.origin
            continue
        if j is None:
            origin = demo.tissue_frames.origin
        else:
            if demo.region_means is None:
                raise ValueError(f"task frame {name!r} needs the demonstration's region_means")
            if j >= demo.region_means.shape[1]:
                raise ValueError(
                    f"task frame {name!r}: the demonstration has "
                    f"{demo.region_means.shape[1]} regions"
                )
            origin = demo.region_means[:, j]
        R = demo.tissue_frames.axes
        if s is None:
            s = tissue_scale(demo.tissue_frames) if scale else np.ones(T)
        A[:, m, 1:3, 1:3] = R * s[:, None, None]
        A[:, m, 3:5, 3:5] = R
        b[:, m, 1:3] = origin
    return A, b


def local_samples(demo: Demonstration, task_frames: Sequence[str], scale: bool) -> Array:
    """The samples of ``demo`` in each of ``task_frames``, shape (T, P, 5) (with ``scale``,
    the tissue frame scaled; see :func:`task_parameters`); rows where the pose is not finite are
    NaN. :meth:`ToolTissueModel.local_samples` is this with the model's settings."""
    X = samples(demo)
    A, b = task_parameters(demo, task_frames, scale=scale)
    ok = np.isfinite(X).all(axis=1)
    Z = np.full((len(demo), len(task_frames), SAMPLE_DIM), np.nan)
    Z[ok] = to_local(X[ok], A[ok], b[ok])
    return Z


class ToolTissueModel(BaseEstimator):
    """Time-conditioned TP-GMM of the tool pose in tissue (and image) task frames.

    A scikit-learn estimator: its parameters are checked against ``_parameter_constraints`` at
    :meth:`fit`, and ``get_params`` / ``set_params`` / ``sklearn.base.clone`` work on it.

    ``ToolTissueModel()`` is fitted as given: the paper's model (8 components, the tissue frame
    alone, unscaled), one model. **It is not what ``tt-viz run`` fits.** By default ``tt-viz run``
    lets a :class:`~tt_viz.learn.selection.ModelSelection` choose the components, the
    regularisation, the task frames and the scale (``scale=True`` is preferred on ties) by
    held-out error on the training demonstrations, and averages the chosen model with the other
    task-frame sets that score within its window (``average_frames``). The same in the library:
    ``model, selection = model_and_selection(None, None, None, select=True)``
    (:mod:`tt_viz.learn.choices`), then ``run_pipeline(sessions, model, selection=selection)``,
    or on demonstrations :func:`tt_viz.pipeline.fit_model` ``(demos, model,
    selection=selection)`` (the selection fitted, its ``best_params_`` set on the model, the
    model fitted).

    Parameters
    ----------
    n_components : number of Gaussian components.
    task_frames : the task frames, distinct names among ``"tissue"``, ``"image"`` and
        ``"region:j"``, in any order. The default is the
        paper's: the tissue frame alone. Adding the image frame makes the reproduction a product
        of both frames' Gaussians (Calinon's TP-GMM); with only a few demonstrations the image
        frame's covariances are underestimated and pull the fused prediction towards the
        training sessions' image positions (see ``benchmarks/bench_accuracy.py``).
    init : TP-GMM initialisation, ``"quantile"`` (equal-count time bins), ``"time"`` (equal-width
        time bins, PbDlib's) or ``"kmeans"``.
    reg_covar : diagonal regularisation added to each covariance in EM; with ``reg_type``
        ``"relative"``, a fraction of each coordinate's variance in each task frame (time,
        positions and directions each on their own scale), with ``"absolute"`` in data units
        squared (the same number for time in [0, 1] and for pixels).
    reg_type : ``"relative"`` or ``"absolute"``, see ``reg_covar``.
    extrapolation : what GMR does at times outside the training times (see
        :meth:`tt_viz.model.TPGMM.predict`): ``"gmr"``, ``"clamp"``, ``"last"`` or
        ``"velocity"``. Predictions there are flagged in ``PosePrediction.extrapolated``.
    output_reg : regularisation added to each frame's GMR output covariance.
    scale : whether the tissue frame scales with the tissue's spread (a similarity instead of the
        paper's SE(2) frame): absorbs zoom and tissue stretch between demonstrations.
    average_frames : other task-frame sets, ``(task_frames, scale)`` pairs, whose models (the same
        settings otherwise) are fitted beside this one and averaged with it: the prediction is
        the equal-weight mixture of the models' (positions: its mean and moment-matched
        covariance; angles: the circular mean, the spread of the members' angles added to
        their variance). Empty (the default): this model alone. Everything else (the task
        frames, the TP-GMM, the samples, ``frame_xy``) is this model's own.
    max_iter, tol, random_state : EM settings.
    """

    _parameter_constraints: ClassVar[dict[str, list[Any]]] = {
        "n_components": [Interval(Integral, 1, None, closed="left")],
        "task_frames": ["array-like"],
        "init": [StrOptions({"quantile", "time", "kmeans"})],
        "reg_covar": [Interval(Real, 0.0, None, closed="left")],
        "reg_type": [StrOptions({"relative", "absolute"})],
        "extrapolation": [StrOptions(set(EXTRAPOLATION_RULES))],
        "output_reg": [Interval(Real, 0.0, None, closed="left")],
        "scale": ["boolean"],
        "average_frames": [list, tuple],
        "max_iter": [Interval(Integral, 1, None, closed="left")],
        "tol": [Interval(Real, 0.0, None, closed="left")],
        "random_state": ["random_state"],
    }

    def __init__(
        self,
        n_components: int = 8,
        *,
        task_frames: Sequence[str] = ("tissue",),
        init: str = "quantile",
        reg_covar: float = 1e-3,
        reg_type: str = "relative",
        extrapolation: str = "velocity",
        output_reg: float = 1e-4,
        scale: bool = False,
        average_frames: Sequence[tuple[Sequence[str], bool]] = (),
        max_iter: int = 200,
        tol: float = 1e-5,
        random_state: int | None = 0,
    ) -> None:
        self.n_components = n_components
        self.task_frames = task_frames
        self.init = init
        self.reg_covar = reg_covar
        self.reg_type = reg_type
        self.extrapolation = extrapolation
        self.output_reg = output_reg
        self.scale = scale
        self.average_frames = average_frames
        self.max_iter = max_iter
        self.tol = tol
        self.random_state = random_state

    def _check_task_frames(self) -> tuple[str, ...]:
        return check_task_frames(self.task_frames)

    def _check_average_frames(self, own: tuple[str, ...]) -> list[tuple[tuple[str, ...], bool]]:
        """``average_frames`` checked, this model's own set and repeats left out."""
        sets: list[tuple[tuple[str, ...], bool]] = []
        for item in self.average_frames:
            if not (isinstance(item, tuple | list) and len(item) == 2):
                raise ValueError(
                    f"average_frames: expected (task_frames, scale) pairs, got {item!r}"
                )
            frames, scale = item
            if not isinstance(scale, bool | np.bool_):
                raise ValueError(f"average_frames: scale must be a bool, got {scale!r}")
            key = (check_task_frames(frames), bool(scale))
            if key != (own, bool(self.scale)) and key not in sets:
                sets.append(key)
        return sets

    def local_samples(self, demo: Demonstration) -> Array:
        """The demonstration's samples in each of the model's task frames, shape (T, P, 5).

        Row ``[t, x, y, cos, sin]`` per frame and task frame (``task_frames`` order), with positions
        in that frame's units (pixels; with ``scale``, tissue-spread units in the tissue frame).
        These are exactly what :meth:`fit` runs EM on; rows where the tool was not seen are NaN.
        """
        return local_samples(demo, self._check_task_frames(), self.scale)

    def tissue_scale(self, frames: TissueFrames) -> Array:
        """Scale of the tissue frame's positions per frame, shape (T,): :func:`tissue_scale`
        with ``scale``, else 1 (a frame's local position ``p`` is at ``origin + s R p``)."""
        return tissue_scale(frames) if self.scale else np.ones(frames.origin.shape[0])

    def tissue_pose(
        self, demo: Demonstration, xy: Array | None = None, angle: Array | None = None
    ) -> tuple[Array, Array]:
        """A tool pose in the tissue frame as the model measures it:
        :func:`~tt_viz.tissue.frames.relative_pose` with the model's :meth:`tissue_scale`.

        Parameters
        ----------
        demo : the demonstration (its tissue frames).
        xy : shape (T, 2), pixels, and angle : shape (T,), radians: the pose to express (e.g. a
            prediction); by default the demonstration's observed pose.

        Returns
        -------
        rel_xy : shape (T, 2), the position in the tissue frame (pixels; with ``scale``, in
            units of the tissue spread / ``SCALE_REF``); NaN where the pose is NaN.
        rel_angle : shape (T,), radians in (-pi, pi]; NaN where the pose is NaN.
        """
        if xy is None or angle is None:
            xy, angle = demo.tool_xy, demo.tool_angle
        frames = demo.tissue_frames
        rel_xy, rel_angle = relative_pose(xy, angle, frames, self.tissue_scale(frames))
        ok = np.isfinite(rel_xy).all(axis=1) & np.isfinite(rel_angle)
        return np.where(ok[:, None], rel_xy, np.nan), np.where(ok, rel_angle, np.nan)

    def fit(
        self,
        demos: Sequence[Demonstration],
        *,
        progress: Callable[[int, float], object] | None = None,
        mapper: Callable = map,
    ) -> ToolTissueModel:
        """Fit the TP-GMM with EM on the demonstrations' frame-relative samples.

        Only the frames where the tool was seen (``Demonstration.tool_visible``) enter EM; the
        others are counted in ``n_unseen_frames_``. ``progress``, if given, is called with
        ``(iteration, mean log-likelihood)`` after each EM iteration (of this model's own fit).
        The members of ``average_frames`` are fitted through ``mapper(function, jobs)``: the
        builtin ``map`` or a parallel one (e.g. a Dask client's); the result is the same.

        Attributes set
        --------------
        tpgmm_ : the fitted :class:`tt_viz.model.TPGMM`.
        task_frames_ : the task frames, in order.
        training_samples_ : tuple of arrays of shape (n_i, P, 5), per demonstration the local
            samples EM ran on (see :meth:`local_samples`; seen frames only).
        training_frames_ : tuple of arrays of shape (n_i,), their frame numbers.
        n_training_frames_ : total number of samples EM ran on.
        n_unseen_frames_ : frames of the demonstrations left out because the tool was not seen.
        time_range_ : (t_min, t_max), the training times; beyond them a prediction is an
            extrapolation.
        members_ : tuple of ToolTissueModel, the fitted models of ``average_frames`` (empty
            without).
        """
        self._validate_params()
        if not demos:
            raise ValueError("fit needs at least one demonstration")
        task_frames = self._check_task_frames()
        averaged = self._check_average_frames(task_frames)
        local = [local_samples(d, task_frames, self.scale) for d in demos]
        seen = [
            d.tool_visible & np.isfinite(z).all(axis=(1, 2))
            for d, z in zip(demos, local, strict=True)
        ]
        per_demo = tuple(z[ok] for z, ok in zip(local, seen, strict=True))
        Z = np.concatenate(per_demo, axis=0)
        if Z.shape[0] < self.n_components:
            raise TooFewFramesError(int(Z.shape[0]), self.n_components)
        if self.init != "kmeans" and np.ptp(Z[:, 0, 0]) == 0:  # time-binned starts
            names = ", ".join(d.name for d, ok in zip(demos, seen, strict=True) if ok.any())
            raise ValueError(
                f"session {names}: the {Z.shape[0]} training frame(s) with the tool seen all lie "
                "at one time; a model over time needs training frames at two times at least"
            )
        self.tpgmm_ = TPGMM(
            self.n_components,
            init=self.init,
            reg_covar=self.reg_covar,
            reg_type=self.reg_type,
            max_iter=self.max_iter,
            tol=self.tol,
            random_state=self.random_state,
        ).fit(Z, progress=progress)
        self.task_frames_ = task_frames
        self.training_samples_ = per_demo
        self.training_frames_ = tuple(d.frame[ok] for d, ok in zip(demos, seen, strict=True))
        self.n_training_frames_ = int(Z.shape[0])
        self.n_unseen_frames_ = int(sum(int((~ok).sum()) for ok in seen))
        self.time_range_ = (float(Z[:, 0, 0].min()), float(Z[:, 0, 0].max()))
        own = {**self.get_params(), "average_frames": ()}
        jobs = [({**own, "task_frames": f, "scale": sc}, list(demos)) for f, sc in averaged]
        self.members_ = tuple(mapper(_fit_member, jobs))
        return self

    def _check_fitted(self) -> None:
        check_is_fitted(self, "tpgmm_")

    def predict(self, demo: Demonstration) -> PosePrediction:
        """Predict the tool pose at every one of the demonstration's times from its tissue
        frames alone (the observed tool pose is not used, seen or not); with ``average_frames``,
        the mixture of this model's prediction and its members' (see the parameter)."""
        self._check_fitted()
        own = self._predict_own(demo)
        members = getattr(self, "members_", ())  # a model pickled before averaging existed
        if not members:
            return own
        return average_predictions([own, *(m.predict(demo) for m in members)])

    def _predict_own(self, demo: Demonstration) -> PosePrediction:
        A, b = task_parameters(demo, self.task_frames_, scale=self.scale)
        rep = self.tpgmm_.predict(
            demo.t[:, None],
            A,
            b,
            in_idx=(0,),
            out_idx=POSE_DIMS,
            reg=self.output_reg,
            extrapolation=self.extrapolation,
        )
        lo, hi = self.time_range_
        angle, angle_std = angle_gaussian_from_direction(
            rep.mean[:, 2:4], rep.covariance[:, 2:4, 2:4]
        )
        return PosePrediction(
            xy=rep.mean[:, :2],
            xy_covariance=rep.covariance[:, :2, :2],
            angle=angle,
            angle_std=angle_std,
            frame_xy=rep.frame_means[..., :2],
            frame_xy_covariance=rep.frame_covariances[..., :2, :2],
            extrapolated=(demo.t < lo) | (demo.t > hi),
        )


def _fit_member(job: tuple[dict[str, Any], list[Demonstration]]) -> ToolTissueModel:
    """One job of :meth:`ToolTissueModel.fit`'s ``mapper``: a member fitted."""
    params, demos = job
    return ToolTissueModel(**params).fit(demos)


def average_predictions(preds: Sequence[PosePrediction]) -> PosePrediction:
    """The equal-weight mixture of pose predictions of one demonstration.

    Positions: the mixture's mean and moment-matched covariance (mean of the covariances plus
    the spread of the means). Angles: the circular mean; the variance is the mean of the
    members' variances plus the mean squared (wrapped) deviation of their angles from it.
    ``frame_xy``, ``frame_xy_covariance`` and ``extrapolated`` are the first prediction's.
    """
    if not preds:
        raise ValueError("average_predictions needs at least one prediction")
    xy = np.mean([p.xy for p in preds], axis=0)
    dev = np.stack([p.xy - xy for p in preds])  # (M, T, 2)
    cov = np.mean([p.xy_covariance for p in preds], axis=0)
    cov = cov + np.einsum("mti,mtj->tij", dev, dev) / len(preds)
    angle = np.angle(np.mean([np.exp(1j * p.angle) for p in preds], axis=0))
    d_angle = wrap_angle(np.stack([p.angle for p in preds]) - angle)
    var = np.mean([p.angle_std**2 for p in preds], axis=0) + np.mean(d_angle**2, axis=0)
    first = preds[0]
    return PosePrediction(
        xy=xy,
        xy_covariance=cov,
        angle=angle,
        angle_std=np.sqrt(var),
        frame_xy=first.frame_xy,
        frame_xy_covariance=first.frame_xy_covariance,
        extrapolated=first.extrapolated,
    )
