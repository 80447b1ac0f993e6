"""The pinhole camera: intrinsics, projection and back-projection, and the LLFF pose convention.

Camera space is OpenCV's: x right, y down, z forward (along the optical axis), in the scene's
length unit (EndoNeRF: millimetres). Pixel coordinates follow docs/formats.md (x right, y down,
origin at the top-left pixel's *corner*), so pixel ``(i, j)`` of an image has its centre at
``(i + 0.5, j + 0.5)`` and a principal point at the image centre is ``(W / 2, H / 2)``.

A depth value is the point's z in camera space (distance along the optical axis, not along the
ray), so the point seen at pixel coordinates ``(x, y)`` with depth ``z`` is
``((x - cx) / fx * z, (y - cy) / fy * z, z)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

__all__ = [
    "CameraPoses",
    "Pinhole",
    "llff_to_opencv",
    "opencv_to_llff",
]


@dataclass(frozen=True)
class Pinhole:
    """Pinhole intrinsics (no distortion).

    Attributes
    ----------
    fx, fy : focal lengths, pixels.
    cx, cy : principal point, pixel coordinates (docs/formats.md convention).
    width, height : image size, pixels.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        values = (self.fx, self.fy, self.cx, self.cy)
        if not (np.isfinite(values).all() and self.fx > 0 and self.fy > 0):
            raise ValueError(f"Pinhole: expected finite intrinsics and focal > 0, got {self}")
        if self.width < 1 or self.height < 1:
            raise ValueError(f"Pinhole: expected a positive image size, got {self}")

    @classmethod
    def from_hwf(cls, height: int, width: int, focal: float) -> Pinhole:
        """LLFF's ``[H, W, focal]`` column: one focal length, principal point at the centre."""
        return cls(float(focal), float(focal), width / 2.0, height / 2.0, int(width), int(height))

    @property
    def size(self) -> tuple[int, int]:
        """(width, height), pixels."""
        return self.width, self.height

    @property
    def matrix(self) -> Array:
        """The 3x3 intrinsic matrix K (pixel coordinates of the docs/formats.md convention)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def cropped(self, x: int, y: int, width: int, height: int) -> Pinhole:
        """The intrinsics of the rectangle with top-left corner ``(x, y)`` of the image."""
        return Pinhole(self.fx, self.fy, self.cx - x, self.cy - y, int(width), int(height))

    def rays(self, xy: ArrayLike) -> Array:
        """Rays ``(x', y', 1)`` (..., 3) through pixel coordinates ``xy`` (..., 2): camera-space
        points at depth 1."""
        xy = np.asarray(xy, dtype=np.float64)
        x = (xy[..., 0] - self.cx) / self.fx
        y = (xy[..., 1] - self.cy) / self.fy
        return np.stack([x, y, np.ones_like(x)], axis=-1)

    def back_project(self, xy: ArrayLike, depth: ArrayLike) -> Array:
        """Camera-space points (..., 3) seen at ``xy`` (..., 2) with depth (z) ``depth`` (...).

        NaN depth gives NaN points."""
        return self.rays(xy) * np.asarray(depth, dtype=np.float64)[..., None]

    def project(self, points: ArrayLike) -> Array:
        """Pixel coordinates (..., 2) of camera-space points (..., 3) (NaN where z <= 0)."""
        p = np.asarray(points, dtype=np.float64)
        z = np.where(p[..., 2] > 0, p[..., 2], np.nan)
        return np.stack([self.fx * p[..., 0] / z + self.cx, self.fy * p[..., 1] / z + self.cy], -1)

    def pixel_centres(self) -> Array:
        """Pixel-centre coordinates (H, W, 2) of the whole image."""
        x = np.arange(self.width) + 0.5
        y = np.arange(self.height) + 0.5
        gx, gy = np.meshgrid(x, y)
        return np.stack([gx, gy], axis=-1)

    def depth_to_points(self, depth: ArrayLike) -> Array:
        """Camera-space points (H, W, 3) of a depth map (H, W) sampled at the pixel centres."""
        d = np.asarray(depth, dtype=np.float64)
        if d.shape != (self.height, self.width):
            raise ValueError(f"Expected a depth map of {self.height}x{self.width}, got {d.shape}")
        return self.back_project(self.pixel_centres(), d)


def llff_to_opencv(rotation: ArrayLike) -> Array:
    """Camera-to-world rotations (..., 3, 3) from LLFF's axes to OpenCV's.

    LLFF (``poses_bounds.npy``) stores the camera's axes as the columns ``[down, right, back]``;
    OpenCV's are ``[right, down, forward]``, so the OpenCV columns are LLFF's second, first and
    negated third. Both are proper rotations (the swap and the negation each flip handedness).
    """
    r = np.asarray(rotation, dtype=np.float64)
    return np.stack([r[..., :, 1], r[..., :, 0], -r[..., :, 2]], axis=-1)


def opencv_to_llff(rotation: ArrayLike) -> Array:
    """The inverse of :func:`llff_to_opencv`: OpenCV ``[right, down, forward]`` columns to
    LLFF's ``[down, right, back]``."""
    r = np.asarray(rotation, dtype=np.float64)
    return np.stack([r[..., :, 1], r[..., :, 0], -r[..., :, 2]], axis=-1)


@dataclass(frozen=True)
class CameraPoses:
    """A session's camera: one pinhole and a camera-to-world pose per frame.

    Attributes
    ----------
    intrinsics : the pinhole (one for every frame, as in LLFF files).
    camera_to_world : shape (T, 4, 4), OpenCV axes (x right, y down, z forward), scene units.
    near, far : shape (T,), the depth bounds per frame (LLFF's), scene units.
    """

    intrinsics: Pinhole
    camera_to_world: Array
    near: Array
    far: Array

    @property
    def n_frames(self) -> int:
        return int(self.camera_to_world.shape[0])

    @property
    def rotation(self) -> Array:
        """Camera-to-world rotations (T, 3, 3), OpenCV axes."""
        return self.camera_to_world[:, :3, :3]

    @property
    def translation(self) -> Array:
        """Camera centres in the world (T, 3)."""
        return self.camera_to_world[:, :3, 3]

    def to_world(self, k: int, points: ArrayLike) -> Array:
        """Camera-space points (..., 3) of frame ``k`` in world coordinates."""
        p = np.asarray(points, dtype=np.float64)
        return p @ self.rotation[k].T + self.translation[k]

    def cropped(self, x: int, y: int, width: int, height: int) -> CameraPoses:
        """The same poses with the intrinsics of a crop (see :meth:`Pinhole.cropped`)."""
        return CameraPoses(
            self.intrinsics.cropped(x, y, width, height), self.camera_to_world, self.near, self.far
        )
