"""A session in 3D camera space: what the depth maps and the camera make of its tracks and tool.

Everything is in the camera space of :mod:`tt_viz.geometry.camera` (OpenCV axes: x right, y
down, z forward; the scene's unit, millimetres for EndoNeRF). Only sessions with depth and a
camera (``Session.has_depth``) get one; the others are as before.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tt_viz.geometry.camera import Pinhole
from tt_viz.tissue.frame3d import TissueFrames3D
from tt_viz.tissue.surface import contact_frames

Array = NDArray[np.float64]

__all__ = ["Session3D"]


@dataclass(frozen=True, eq=False)
class Session3D:
    """One session lifted to 3D.

    Attributes
    ----------
    camera : the intrinsics the depth maps are lifted with.
    landmarks : shape (T, N, 3), the tracked landmarks (ordered like the tracks) lifted onto the
        depth surface; NaN where a point is lost or has no valid depth near it.
    region_means : shape (T, R, 3), each tissue region's mean of its lifted landmarks.
    region_covariances : shape (T, R, 3, 3), their covariances (NaN where undefined).
    frame : the 3D tissue frame (plane through the region means).
    tool : shape (T, L, 3), the tool landmarks (tip first, then the shaft's) lifted from the
        tool's own depth pixels; NaN where unknown.
    tip : shape (T, 3), the tool tip in 3D.
    distance : shape (T,), signed distance of the tip from the tissue surface along its normal
        (positive above it), scene units; NaN where unknown.
    contact_threshold : distance below which the tip touches the tissue, scene units (> 0).
    cloud_positions : shape (M, 3) float32, the tissue surface's points of every frame that has
        a cloud, frame after frame.
    cloud_colors : shape (M, 3) uint8, their RGB colours.
    cloud_frames : shape (M,) int32, non-decreasing, the frame of each point.
    predicted_tip : shape (T, 3), the predicted tip pixel put on the tissue surface (the
        predicted contact point), or None before prediction.
    tip_surface : shape (T, 3), the observed tip pixel put on the tissue surface the same way
        (what ``predicted_tip`` is scored against), or None before prediction.
    """

    camera: Pinhole
    landmarks: Array
    region_means: Array
    region_covariances: Array
    frame: TissueFrames3D
    tool: Array
    tip: Array
    distance: Array
    contact_threshold: float
    cloud_positions: NDArray[np.float32]
    cloud_colors: NDArray[np.uint8]
    cloud_frames: NDArray[np.int32]
    predicted_tip: Array | None = None
    tip_surface: Array | None = None

    @property
    def n_frames(self) -> int:
        return int(self.landmarks.shape[0])

    @property
    def contact(self) -> NDArray[np.bool_]:
        """Frames (T,) where the tip is within :attr:`contact_threshold` of the surface."""
        return contact_frames(self.distance, self.contact_threshold)

    def cloud(self, k: int) -> slice:
        """The rows of frame ``k``'s cloud in ``cloud_positions`` / ``cloud_colors``."""
        lo, hi = np.searchsorted(self.cloud_frames, [k, k + 1])
        return slice(int(lo), int(hi))
