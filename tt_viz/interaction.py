"""The tool–tissue interaction model: a time-conditioned TP-GMM over frame-relative tool poses.

Each demonstration gives, per frame, normalised time ``t``, the tool pose (tip ``xy``, shaft angle)
in the image and the tissue reference frame. A sample is ``[t, x, y, cos(angle), sin(angle)]``:
the orientation enters as a unit direction, which a task frame rotates like any direction, so the
model handles it linearly and never averages raw angles across ±180°. Each task frame ``m`` is an
affine map ``x = A_m z + b_m`` from its local coordinates to the image:

- ``"tissue"``: ``A = diag(1, R_ref, R_ref)``, ``b = [0, c_ref, 0, 0]`` (optionally with the
  tissue's scale on the position block);
- ``"image"``: the identity.

Reproduction for a new demonstration runs GMR on ``t`` in each frame, maps each result into the
image with that demonstration's frames and fuses them by a product of Gaussians. The predicted
direction's angle is the orientation: for two components this is their SLERP, in general the
chordal mean on SO(2); its standard deviation comes from the direction's covariance.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tt_viz.frames import ReferenceFrames
from tt_viz.model import TPGMM, angle_gaussian_from_direction, to_local

Array = NDArray[np.float64]
FRAME_KINDS = ("tissue", "image")
_D = 5  # t, x, y, cos, sin
_OUT = (1, 2, 3, 4)
SCALE_REF = 100.0  # px: with scale=True, local positions are in units of (tissue spread / 100)


@dataclass(frozen=True)
class Demonstration:
    """One demonstration's model inputs (all arrays share the leading frame axis T).

    Attributes
    ----------
    name : session name.
    frame : shape (T,), frame numbers (0-based) in the session.
    t : shape (T,), normalised time ``frame / (n_frames - 1)``.
    tool_xy : shape (T, 2), tool tip in pixels.
    tool_angle : shape (T,), tool angle, radians.
    frames : the tissue reference frames at those frames.
    """

    name: str
    frame: NDArray[np.intp]
    t: Array
    tool_xy: Array
    tool_angle: Array
    frames: ReferenceFrames

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def subset(self, mask: NDArray[np.bool_]) -> Demonstration:
        """The frames where ``mask`` (shape (T,)) is True (times are kept, not renormalised)."""
        f = self.frames
        return Demonstration(
            name=self.name,
            frame=self.frame[mask],
            t=self.t[mask],
            tool_xy=self.tool_xy[mask],
            tool_angle=self.tool_angle[mask],
            frames=ReferenceFrames(
                origin=f.origin[mask], angle=f.angle[mask], axes=f.axes[mask], spread=f.spread[mask]
            ),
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
    """

    xy: Array
    xy_covariance: Array
    angle: Array
    angle_std: Array
    frame_xy: Array
    frame_xy_covariance: Array

    @property
    def xy_std(self) -> Array:
        """Marginal standard deviations of x and y, shape (T, 2)."""
        return np.sqrt(np.diagonal(self.xy_covariance, axis1=-2, axis2=-1))


def samples(demo: Demonstration) -> Array:
    """Model samples ``[t, x, y, cos, sin]`` of a demonstration, shape (T, 5)."""
    return np.column_stack([demo.t, demo.tool_xy, np.cos(demo.tool_angle), np.sin(demo.tool_angle)])


def task_parameters(
    demo: Demonstration, kinds: Sequence[str], *, scale: bool = False
) -> tuple[Array, Array]:
    """Task frames of a demonstration: ``A`` (T, P, 5, 5) and ``b`` (T, P, 5), local -> image.

    With ``scale``, the tissue frame's position block is also scaled by the geometric mean of the
    tissue's principal spreads divided by ``SCALE_REF`` pixels, so local positions are measured in
    units of the tissue's own size and a tissue seen closer or farther gives the same local path.
    """
    T = len(demo)
    A = np.zeros((T, len(kinds), _D, _D))
    b = np.zeros((T, len(kinds), _D))
    for m, kind in enumerate(kinds):
        A[:, m] = np.eye(_D)
        if kind == "image":
            continue
        if kind != "tissue":
            raise ValueError(f"unknown task frame {kind!r}; expected one of {FRAME_KINDS}")
        R = demo.frames.axes
        s = np.ones(T)
        if scale:
            g = np.sqrt(np.prod(demo.frames.spread, axis=-1))
            s = g / SCALE_REF
        A[:, m, 1:3, 1:3] = R * s[:, None, None]
        A[:, m, 3:5, 3:5] = R
        b[:, m, 1:3] = demo.frames.origin
    return A, b


class ToolTissueModel:
    """Time-conditioned TP-GMM of the tool pose in tissue (and image) task frames.

    Parameters
    ----------
    n_components : number of Gaussian components.
    frames : task frames, a subset of ``("tissue", "image")`` in any order. The default is the
        paper's: the tissue frame alone. Adding the image frame makes the reproduction a product
        of both frames' Gaussians (Calinon's TP-GMM); with only a few demonstrations the image
        frame's covariances are underestimated and pull the fused prediction towards the
        training sessions' image positions (see ``benchmarks/bench_accuracy.py``).
    init : TP-GMM initialisation, ``"time"`` (equal time bins) or ``"kmeans"``.
    reg_covar : diagonal regularisation added to each covariance in EM.
    output_reg : regularisation added to each frame's GMR output covariance.
    scale : whether the tissue frame scales with the tissue's spread (a similarity instead of the
        paper's SE(2) frame): absorbs zoom and tissue stretch between demonstrations.
    max_iter, tol, random_state : EM settings.
    """

    def __init__(
        self,
        n_components: int = 8,
        *,
        frames: Sequence[str] = ("tissue",),
        init: str = "time",
        reg_covar: float = 1e-4,
        output_reg: float = 1e-4,
        scale: bool = False,
        max_iter: int = 200,
        tol: float = 1e-5,
        random_state: int | None = 0,
    ) -> None:
        self.n_components = n_components
        self.frames = frames
        self.init = init
        self.reg_covar = reg_covar
        self.output_reg = output_reg
        self.scale = scale
        self.max_iter = max_iter
        self.tol = tol
        self.random_state = random_state

    def get_params(self) -> dict[str, object]:
        """The model's settings (as stored in metrics.json)."""
        return {
            "n_components": self.n_components,
            "frames": list(self.frames),
            "init": self.init,
            "reg_covar": self.reg_covar,
            "output_reg": self.output_reg,
            "scale": self.scale,
            "max_iter": self.max_iter,
            "tol": self.tol,
            "random_state": self.random_state,
        }

    def _check_frames(self) -> tuple[str, ...]:
        kinds = tuple(self.frames)
        if not kinds or len(set(kinds)) != len(kinds) or not set(kinds) <= set(FRAME_KINDS):
            raise ValueError(f"frames must be distinct names from {FRAME_KINDS}, got {kinds}")
        return kinds

    def _local(self, demos: Sequence[Demonstration]) -> Array:
        kinds = self._check_frames()
        Z = []
        for demo in demos:
            A, b = task_parameters(demo, kinds, scale=self.scale)
            Z.append(to_local(samples(demo), A, b))
        return np.concatenate(Z, axis=0)

    def fit(
        self,
        demos: Sequence[Demonstration],
        *,
        progress: Callable[[int, float], object] | None = None,
    ) -> ToolTissueModel:
        """Fit the TP-GMM with EM on the demonstrations' frame-relative samples.

        ``progress``, if given, is called with ``(iteration, mean log-likelihood)`` after each EM
        iteration.
        """
        if not demos:
            raise ValueError("fit needs at least one demonstration")
        Z = self._local(demos)
        if Z.shape[0] < self.n_components:
            raise ValueError(
                f"{Z.shape[0]} training frames are fewer than n_components={self.n_components}"
            )
        self.tpgmm_ = TPGMM(
            self.n_components,
            init=self.init,
            reg_covar=self.reg_covar,
            max_iter=self.max_iter,
            tol=self.tol,
            random_state=self.random_state,
        ).fit(Z, progress=progress)
        self.frame_kinds_ = self._check_frames()
        self.n_training_frames_ = int(Z.shape[0])
        return self

    def _check_fitted(self) -> None:
        if not hasattr(self, "tpgmm_"):
            raise RuntimeError("ToolTissueModel is not fitted yet; call fit first")

    def predict(self, demo: Demonstration) -> PosePrediction:
        """Predict the tool pose at the demonstration's times from its tissue frames alone."""
        self._check_fitted()
        A, b = task_parameters(demo, self.frame_kinds_, scale=self.scale)
        rep = self.tpgmm_.predict(
            demo.t[:, None], A, b, in_idx=(0,), out_idx=_OUT, reg=self.output_reg
        )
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
        )

    def score(self, demo: Demonstration) -> float:
        """Mean log-likelihood of the demonstration's samples under the model."""
        self._check_fitted()
        return float(self.tpgmm_.score(self._local([demo])))
