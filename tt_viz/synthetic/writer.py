"""Writing a synthetic session as a session folder (docs/formats.md) with its ground truth."""

from __future__ import annotations

from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from tt_viz.io.depth import DEPTH_DIR, POSES_FILE, write_depth, write_poses_bounds
from tt_viz.io.landmarks import write_landmarks
from tt_viz.io.tracks import write_tracks
from tt_viz.synthetic.depth import SceneDepth
from tt_viz.synthetic.session import SyntheticSession

__all__ = [
    "SYNTHETIC_DEPTH_SCALE",
    "write_session",
]


_LAYOUTS = {
    "endonerf": ("frame-{k:06d}.color.{ext}", "frame-{k:06d}.mask.png"),
    "plain": ("{k:06d}.{ext}", "{k:06d}.png"),
}
_DEPTH_NAMES = {"endonerf": "frame-{k:06d}.depth.png", "plain": "{k:06d}.png"}
SYNTHETIC_DEPTH_SCALE = 0.01
"""Millimetres per stored depth value in the depth maps :func:`write_session` writes (16 bit:
up to 655 mm); read them with ``load_session(folder, depth_scale=0.01)``."""
# Noisy frames hardly compress: the fastest zlib settings cost little in size (about 580 kB a
# frame). PNG filter selection needs OpenCV >= 4.11; older versions use their default.
_PNG_PARAMS = [
    cv2.IMWRITE_PNG_COMPRESSION,
    1,
    cv2.IMWRITE_PNG_STRATEGY,
    cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
]
if hasattr(cv2, "IMWRITE_PNG_FILTER"):
    _PNG_PARAMS += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FAST_FILTERS]
_IMAGE_FORMATS = {"png": _PNG_PARAMS, "jpg": [cv2.IMWRITE_JPEG_QUALITY, 95]}


def write_session(
    session: SyntheticSession,
    folder: str | Path,
    *,
    layout: str = "endonerf",
    image_format: str = "png",
    tracks: bool = True,
    overwrite: bool = True,
    depth: SceneDepth | None = None,
    depth_scale: float = SYNTHETIC_DEPTH_SCALE,
) -> Path:
    """Write ``session`` as a session folder (docs/formats.md) and return the folder.

    ``folder`` is the session folder itself (created if needed)::

        images/  frame-000000.color.png ... (layout "endonerf") or 000000.png ... ("plain")
        masks/   frame-000000.mask.png ...  or 000000.png ...  (255 = tool, 0 = tissue)
        landmarks.json, tracks.npz (when ``tracks``), ground_truth.npz

    ``ground_truth.npz`` holds ``tool_xy`` (T, 2), ``tool_angle_deg`` (T,), ``tissue_transform``
    (T, 3, 3), ``tool_xy_tissue`` (T, 2), ``tool_angle_tissue_deg`` (T,), ``tissue_xy_tissue``
    (M, 2), ``tissue_ids`` (M,), ``region_centres_tissue`` (R, 2) and ``stroke_time`` (T,).

    With ``depth`` (the session's :func:`~tt_viz.synthetic.depth.scene_depth`) also
    ``depth/`` (``frame-000000.depth.png`` or ``000000.png``: 16-bit, ``depth_scale`` mm per
    value, 0 = invalid; see :mod:`tt_viz.io.depth`), ``poses_bounds.npy`` (the still camera)
    and in ``ground_truth.npz`` ``tissue_normal`` (T, 3), ``tip_3d`` (T, 3), ``tip_height_mm``
    (T,) and ``landmarks_3d`` (T, N, 3) (camera space, mm). Without it, the files are exactly
    those of a session written without depth.

    With ``overwrite`` (default) image files already in ``images/``, ``masks/`` and ``depth/``
    (and a ``poses_bounds.npy``) are removed first (so no stale frames mix in); without it a
    non-empty folder is an error.
    """
    if layout not in _LAYOUTS:
        raise ValueError(f"Expected layout in {sorted(_LAYOUTS)}, got {layout!r}")
    if image_format not in _IMAGE_FORMATS:
        raise ValueError(f"Expected image_format in {sorted(_IMAGE_FORMATS)}, got {image_format!r}")
    folder = Path(folder)
    if folder.exists() and any(folder.iterdir()):
        if not overwrite:
            raise FileExistsError(f"{folder}: folder is not empty (pass overwrite=True)")
    images, masks = folder / "images", folder / "masks"
    depth_dir = folder / DEPTH_DIR
    for sub in (images, masks, depth_dir):
        if sub == depth_dir and not (depth is not None or sub.is_dir()):
            continue
        sub.mkdir(parents=True, exist_ok=True)
        for p in sub.iterdir():
            if p.is_file() and p.suffix.lower() in (".png", ".jpg", ".jpeg"):
                p.unlink()
    if depth is None and depth_dir.is_dir() and not any(depth_dir.iterdir()):
        depth_dir.rmdir()
    (folder / POSES_FILE).unlink(missing_ok=True)
    image_name, mask_name = _LAYOUTS[layout]
    params = _IMAGE_FORMATS[image_format]
    mask_params = _IMAGE_FORMATS["png"]

    def save(path: Path, image: NDArray[np.uint8], p: list[int]) -> None:
        if not cv2.imwrite(str(path), image, p):
            raise OSError(f"{path}: could not write image")

    # Encoding runs in worker threads (OpenCV releases the GIL) while the next frame renders.
    with ThreadPoolExecutor(max_workers=2) as pool:
        pending: deque[Future[None]] = deque()
        for k, (rgb, mask) in enumerate(session.iter_frames()):
            bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
            path = images / image_name.format(k=k, ext=image_format)
            pending.append(pool.submit(save, path, bgr, params))
            m8 = mask.astype(np.uint8) * np.uint8(255)
            pending.append(pool.submit(save, masks / mask_name.format(k=k), m8, mask_params))
            if depth is not None:
                path = depth_dir / _DEPTH_NAMES[layout].format(k=k)
                pending.append(pool.submit(write_depth, path, depth.depth(k, mask), depth_scale))
            while len(pending) > 8:
                pending.popleft().result()
        for fut in pending:
            fut.result()
    write_landmarks(folder / "landmarks.json", session.annotation)
    if tracks:
        write_tracks(folder / "tracks.npz", session.tracks)
    else:
        (folder / "tracks.npz").unlink(missing_ok=True)
    tissue_ids = session.tracks.ids[session.annotation.indices("tissue")]
    extra = {}
    if depth is not None:
        write_poses_bounds(
            folder / POSES_FILE,
            np.tile(np.eye(4), (session.n_frames, 1, 1)),
            depth.camera,
            depth.bounds(),
        )
        extra = {
            "tissue_normal": depth.normal,
            "tip_3d": depth.tip_3d(),
            "tip_height_mm": depth.tip_height,
            "landmarks_3d": depth.landmarks_3d(),
        }
    np.savez_compressed(
        folder / "ground_truth.npz",
        tool_xy=session.tool_xy,
        tool_angle_deg=np.rad2deg(session.tool_angle),
        tissue_transform=session.tissue_transform,
        tool_xy_tissue=session.tool_xy_tissue,
        tool_angle_tissue_deg=np.rad2deg(session.tool_angle_tissue),
        tissue_xy_tissue=session.tissue_xy_tissue,
        tissue_ids=tissue_ids,
        region_centres_tissue=session.region_centres_tissue,
        stroke_time=session.stroke_time,
        **extra,
    )
    return folder
