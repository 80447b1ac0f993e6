"""Depth maps (``depth/``) and the camera (``poses_bounds.npy``) of an EndoNeRF session.

Depth files
-----------
One PNG per frame, paired with the frames by frame number like the masks
(``depth/frame-000000.depth.png`` or ``depth/000000.png``), single channel, 8 or 16 bit (an RGB
file whose three channels are equal is read as grey). The public EndoNeRF loaders (EndoNeRF's own
``load_llff.py``, EndoGaussian's and Deform3DGS's ``endo_loader.py``, EndoSurf's preprocessing)
read the stored value as the depth itself, unscaled, in the scene's unit (EndoSurf pads its
bounding boxes in millimetres), and treat **0 as invalid** (no stereo match; the loaders take
percentiles over ``depth != 0`` only and EndoSurf also zeroes the tool pixels). So here:

- ``z = value * depth_scale`` (``depth_scale`` default 1: EndoNeRF's files), the point's z in
  camera space (along the optical axis; see :mod:`tt_viz.geometry.camera`);
- a stored 0 is invalid and becomes NaN;
- nothing is clipped: those loaders clip to the 3rd..99.8th percentile of the valid values for
  training, while tt-viz samples depth robustly (medians, fits) where it uses it.

``poses_bounds.npy``
--------------------
LLFF's format, shape (T, 17): per frame a 3x5 matrix stored row by row (columns: the camera's
axes ``[down, right, back]`` in the world, the camera centre, and ``[H, W, focal]``), then the
``near`` and ``far`` depth bounds. The axes are converted to OpenCV's ``[right, down, forward]``
(:func:`~tt_viz.geometry.camera.llff_to_opencv`); the intrinsics are ``fx = fy = focal`` with
the principal point at the image centre ``(W / 2, H / 2)`` in docs/formats.md's pixel convention
(EndoSurf's ``(W - 1) / 2`` in pixel-index coordinates; EndoGaussian and Deform3DGS use
``W // 2``, half a pixel off). EndoNeRF's own recordings keep the camera still (the same pose in
every row); its loader then skips LLFF's axis swap (``davinci_endoscopic``), so its camera space
is the one that matters and tt-viz works in camera space throughout.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from tt_viz.geometry.camera import CameraPoses, Pinhole, llff_to_opencv, opencv_to_llff
from tt_viz.io.errors import InputError
from tt_viz.io.frames import read_image

Array = NDArray[np.float64]

POSES_FILE = "poses_bounds.npy"
DEPTH_DIR = "depth"

__all__ = [
    "DEPTH_DIR",
    "POSES_FILE",
    "encode_depth",
    "read_depth",
    "read_poses_bounds",
    "write_depth",
    "write_poses_bounds",
]


def read_depth(path: Path, size: tuple[int, int], depth_scale: float = 1.0) -> NDArray[np.float32]:
    """A depth map (H, W) float32 in scene units, NaN where the file stores 0 (invalid).

    Parameters
    ----------
    path : the PNG file.
    size : the frames' (width, height); the depth map must have it.
    depth_scale : scene units per stored value (EndoNeRF: 1).

    Raises
    ------
    InputError
        For a missing, truncated or undecodable file, a colour file, or a size other than the
        frames'.
    """
    raw = read_image(path, cv2.IMREAD_UNCHANGED, "depth map")
    if raw.ndim == 3:
        if raw.shape[2] >= 3 and (raw[..., :3] == raw[..., :1]).all():
            raw = raw[..., 0]
        else:
            raise InputError(
                f"{path}: depth map has {raw.shape[2]} channels that differ (expected grey)"
            )
    if raw.dtype not in (np.uint8, np.uint16):
        raise InputError(f"{path}: depth map is {raw.dtype}, expected 8- or 16-bit values")
    if (raw.shape[1], raw.shape[0]) != tuple(size):
        raise InputError(
            f"{path}: depth map is {raw.shape[1]}x{raw.shape[0]}, frames are {size[0]}x{size[1]}"
        )
    depth = raw.astype(np.float32) * np.float32(depth_scale)
    depth[raw == 0] = np.nan
    return depth


def encode_depth(depth: NDArray, depth_scale: float) -> NDArray[np.uint16]:
    """Depth (H, W) in scene units as 16-bit stored values (``round(z / depth_scale)``; NaN and
    z <= 0 stored as 0, the invalid value).

    Raises
    ------
    ValueError
        If a depth does not fit 16 bits at this scale.
    """
    d = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(d) & (d > 0)
    q = np.where(valid, np.rint(np.where(valid, d, 0.0) / depth_scale), 0.0)
    if q.max(initial=0.0) > 65535:
        raise ValueError(
            f"depth up to {d[valid].max():g} does not fit 16 bits at depth_scale {depth_scale:g}"
        )
    q[valid & (q < 1)] = 1  # a valid depth never becomes the invalid 0
    return q.astype(np.uint16)


def write_depth(path: Path, depth: NDArray, depth_scale: float) -> None:
    """Write a depth map (H, W) in scene units as a 16-bit PNG (see :func:`encode_depth`)."""
    if not cv2.imwrite(str(path), encode_depth(depth, depth_scale)):
        raise OSError(f"{path}: could not write depth map")


def read_poses_bounds(path: Path, n_frames: int, size: tuple[int, int]) -> CameraPoses:
    """The camera of a session from its ``poses_bounds.npy`` (see the module docstring).

    Parameters
    ----------
    path : the file.
    n_frames : the session's frame count (one row per frame).
    size : the frames' (width, height), which the file's ``[H, W]`` must equal.

    Raises
    ------
    InputError
        For an unreadable file, a shape other than (n_frames, 17), non-finite values, a size or
        a focal length that is wrong, or rotations that are not rotations.
    """
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as err:
        raise InputError(f"{path}: not a readable .npy array ({err})") from None
    if arr.ndim != 2 or arr.shape[1] != 17:
        raise InputError(
            f"{path}: expected shape (frames, 17) (LLFF poses_bounds), got {arr.shape}"
        )
    if arr.shape[0] != n_frames:
        raise InputError(f"{path}: {arr.shape[0]} rows, the session has {n_frames} frames")
    if not np.issubdtype(arr.dtype, np.number) or not np.isfinite(arr).all():
        raise InputError(f"{path}: values must be finite numbers")
    arr = arr.astype(np.float64)
    m = arr[:, :15].reshape(-1, 3, 5)
    hwf = m[0, :, 4]
    h, w, focal = hwf
    if (round(w), round(h)) != tuple(size) or not np.allclose(m[:, :, 4], hwf):
        raise InputError(
            f"{path}: [H, W] is {h:g}x{w:g} (H x W), frames are {size[1]}x{size[0]}, and must be "
            "the same in every row"
        )
    if not focal > 0:
        raise InputError(f"{path}: focal length must be > 0, got {focal:g}")
    rot = llff_to_opencv(m[:, :, :3])
    err = np.abs(np.einsum("tji,tjk->tik", rot, rot) - np.eye(3)).max()
    if err > 1e-3 or (np.linalg.det(rot) < 0).any():
        raise InputError(f"{path}: the 3x3 blocks are not rotations (off by {err:.2g})")
    c2w = np.tile(np.eye(4), (n_frames, 1, 1))
    c2w[:, :3, :3] = rot
    c2w[:, :3, 3] = m[:, :, 3]
    near, far = arr[:, 15].copy(), arr[:, 16].copy()
    return CameraPoses(Pinhole.from_hwf(round(h), round(w), focal), c2w, near, far)


def write_poses_bounds(
    path: Path, camera_to_world: NDArray, intrinsics: Pinhole, bounds: Sequence[NDArray]
) -> None:
    """Write LLFF's ``poses_bounds.npy`` (T, 17) from OpenCV camera-to-world poses (T, 4, 4),
    the intrinsics (one focal length: ``fx`` is written) and the per-frame ``(near, far)``."""
    c2w = np.asarray(camera_to_world, dtype=np.float64)
    T = c2w.shape[0]
    m = np.empty((T, 3, 5))
    m[:, :, :3] = opencv_to_llff(c2w[:, :3, :3])
    m[:, :, 3] = c2w[:, :3, 3]
    m[:, :, 4] = [intrinsics.height, intrinsics.width, intrinsics.fx]
    near, far = (np.broadcast_to(np.asarray(b, dtype=np.float64), (T,)) for b in bounds)
    np.save(path, np.concatenate([m.reshape(T, 15), near[:, None], far[:, None]], axis=1))
