"""Model core: Gaussians, GMR, TP-GMM and SO(2) orientation statistics.

numpy for the numerics; scikit-learn for the estimator base class, its parameter
validation and the k-means initialisation (:mod:`tt_viz.model.em`).
"""

from tt_viz.model.gaussian import log_gaussian_density, product_of_gaussians, transform_gaussians
from tt_viz.model.gmr import gmr
from tt_viz.model.orientation import (
    angle_gaussian_from_direction,
    circular_mean,
    circular_std,
    slerp,
)
from tt_viz.model.tpgmm import TPGMM, Reproduction, to_local

__all__ = [
    "TPGMM",
    "Reproduction",
    "angle_gaussian_from_direction",
    "circular_mean",
    "circular_std",
    "gmr",
    "log_gaussian_density",
    "product_of_gaussians",
    "slerp",
    "to_local",
    "transform_gaussians",
]
