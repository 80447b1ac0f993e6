"""A plain reference model to measure tt-viz against: scikit-learn's GaussianMixture + GMR.

The frame is the one a user writes first: per frame, the paper's PCA of the region means
(origin their mean, first axis their principal direction, its sign towards the later regions at
the first frame and kept from frame to frame) with its position block scaled by the spread of
the means (:func:`tt_viz.tissue.frames.pca_frames`), computed from the demonstration's region means
alone — not tt-viz's tissue frames. The samples are ``[t, x, y, cos, sin]`` in that frame; one
scikit-learn ``GaussianMixture`` (full covariances, k-means initialisation, its default absolute
``reg_covar``) is fitted to them, and the pose at time ``t`` is the GMR of the last four
coordinates on ``t`` (:func:`tt_viz.model.gmr`), mapped back into the image with the
demonstration's own frames. No task-frame product, no selection, plain GMR beyond the training
times: the simplest model a user could write by hand, so that any choice tt-viz makes on top of
it has to earn its keep in the benchmark (``benchmarks/bench_accuracy.py``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from numbers import Integral, Real
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray
from sklearn.base import BaseEstimator
from sklearn.mixture import GaussianMixture
from sklearn.utils.validation import check_is_fitted

from tt_viz.learn.estimator import Demonstration, PosePrediction, local_samples, task_parameters
from tt_viz.learn.task_frames import POSE_DIMS
from tt_viz.model import angle_gaussian_from_direction, gmr, transform_gaussians
from tt_viz.model._validation import Interval
from tt_viz.tissue.frames import pca_frames

__all__ = [
    "PlainReferenceModel",
]


Array = NDArray[np.float64]
_OUT = np.asarray(POSE_DIMS)  # for indexing


class PlainReferenceModel(BaseEstimator):
    """scikit-learn ``GaussianMixture`` + GMR in the per-frame PCA similarity frame.

    Parameters
    ----------
    n_components : int, default=8
        Mixture components.
    reg_covar : float, default=1e-6
        scikit-learn's absolute diagonal regulariser (its default).
    random_state : int or None, default=0
        Seed of the k-means initialisation.

    Attributes
    ----------
    gmm_ : sklearn.mixture.GaussianMixture
        The fitted mixture over ``[t, x, y, cos, sin]`` (positions in tissue-spread units).
    n_training_frames_ : int
        Samples it was fitted on (frames where the tool was seen).
    """

    _parameter_constraints: ClassVar[dict[str, list[Any]]] = {
        "n_components": [Interval(Integral, 1, None, closed="left")],
        "reg_covar": [Interval(Real, 0.0, None, closed="left")],
        "random_state": ["random_state"],
    }

    def __init__(
        self, n_components: int = 8, *, reg_covar: float = 1e-6, random_state: int | None = 0
    ) -> None:
        self.n_components = n_components
        self.reg_covar = reg_covar
        self.random_state = random_state

    def fit(self, demos: Sequence[Demonstration]) -> PlainReferenceModel:
        """Fit on the demonstrations' frames where the tool was seen (the parameters are checked
        against ``_parameter_constraints`` first)."""
        self._validate_params()
        if not demos:
            raise ValueError("fit needs at least one demonstration")
        Z = np.concatenate([self._samples(d) for d in demos])
        self.gmm_ = GaussianMixture(
            self.n_components,
            covariance_type="full",
            reg_covar=self.reg_covar,
            random_state=self.random_state,
        ).fit(Z)
        self.n_training_frames_ = int(Z.shape[0])
        return self

    @staticmethod
    def _in_pca_frames(demo: Demonstration) -> Demonstration:
        """``demo`` with its tissue frames replaced by :func:`pca_frames` of its region means."""
        if demo.region_means is None:
            raise ValueError(f"demonstration {demo.name!r}: the plain reference needs region_means")
        return replace(demo, tissue_frames=pca_frames(demo.region_means))

    @classmethod
    def _samples(cls, demo: Demonstration) -> Array:
        """Seen samples of ``demo`` in the similarity PCA frame, shape (n, 5)."""
        z = local_samples(cls._in_pca_frames(demo), ("tissue",), True)[:, 0]
        return z[demo.tool_visible & np.isfinite(z).all(axis=1)]

    def predict(self, demo: Demonstration) -> PosePrediction:
        """The pose at every time of ``demo`` from its tissue frames alone."""
        check_is_fitted(self, "gmm_")
        g = self.gmm_
        mean, cov, _ = gmr(g.weights_, g.means_, g.covariances_, demo.t[:, None], [0], _OUT)
        A, b = task_parameters(self._in_pca_frames(demo), ("tissue",), scale=True)
        A_oo = A[:, 0, _OUT[:, None], _OUT]  # (T, 4, 4)
        mean, cov = transform_gaussians(A_oo, b[:, 0, _OUT], mean, cov)
        angle, angle_std = angle_gaussian_from_direction(mean[:, 2:4], cov[:, 2:4, 2:4])
        return PosePrediction(
            xy=mean[:, :2],
            xy_covariance=cov[:, :2, :2],
            angle=angle,
            angle_std=angle_std,
            frame_xy=mean[None, :, :2],
            frame_xy_covariance=cov[None, :, :2, :2],
        )
