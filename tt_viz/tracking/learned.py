"""Adapter that runs a LocoTrack- or CoTracker-style torch point tracker as a :class:`PointTracker`.

The model comes from a local file or object only (nothing is ever downloaded):

- an ``nn.Module`` (or any callable with the model's call signature) passed in directly;
- a ``torch.export`` program (``torch.export.save``, a ``.pt2`` file; export it with dynamic
  frame and query counts, since windows and query sets vary);
- a TorchScript file (``torch.jit.save``);
- a state dict (``torch.save(model.state_dict(), path)``, optionally inside ``{"state_dict": ...}``
  or ``{"model": ...}``) together with ``model_factory``, a callable that builds the empty model;
- a whole pickled module (``torch.save(model, path)``), only with ``allow_pickle=True``: unpickling
  runs code from the file, so use it for files you trust.

Call conventions (``convention=``):

``"locotrack"`` (also TAPIR / BootsTAPIR ports)
    ``out = model(video, queries)`` with ``video`` float32 of shape (1, T, H, W, 3) in [-1, 1],
    H and W multiples of 8, and ``queries`` (1, N, 3) as ``(t, y, x)``. ``out`` is a dict (or a
    sequence in this order) with ``tracks`` (1, N, T, 2) as ``(x, y)``, ``occlusion`` logits
    (1, N, T) and optionally ``expected_dist`` logits (1, N, T). A point is visible where
    ``(1 - sigmoid(occlusion)) * (1 - sigmoid(expected_dist)) > threshold``. Pixel centres sit at
    half-integers (``x = column + 0.5``), as in this project.
``"cotracker"``
    ``out = model(video, queries=queries)`` with ``video`` float32 of shape (1, T, 3, H, W) in
    0..255 and ``queries`` (1, N, 3) as ``(t, x, y)``; ``out`` is a sequence ``(tracks (1, T, N, 2),
    visibility (1, T, N), [confidence (1, T, N)])``. Visibility may be boolean or a probability; a
    probability (times the confidence, when given) above ``threshold`` is visible. Pixel centres
    sit at integers (``x = column``), so half a pixel is added and removed on the way.

Coordinates go to and from the model through :mod:`tt_viz.io.model_coords`, the conversion
``tt-viz import-tracks`` uses too.

Frames are resized to ``resize`` (width, height) before they reach the model and coordinates are
scaled back (``None`` keeps the frame size; for LocoTrack the frames are then padded at the
bottom and right to multiples of 8, which leaves coordinates unchanged).

Long videos run in windows of ``window`` frames overlapping by ``overlap``: the window holding the
query frame runs first with the given queries; each further window (forward to the end, then
backward to frame 0) is queried with the estimates of the window before it, at a frame of their
overlap where each point is seen. Memory grows with the window, not the video: frames are read as
a stream (the backward windows, needed only when the query frame is not 0, each re-read the video
from its start).
"""

from __future__ import annotations

import math
import os
import warnings
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from tt_viz.io.model_coords import from_model_xy, model_scale, to_model_xy
from tt_viz.tracking.base import (
    Array,
    FrameSource,
    MaskSource,
    Progress,
    ProgressReporter,
    TrackResult,
    check_queries,
)

__all__ = ["CONVENTIONS", "TorchPointTracker", "load_torch_model"]

CONVENTIONS = ("locotrack", "cotracker")


def _torch() -> Any:
    try:
        import torch
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError(
            "TorchPointTracker needs PyTorch: pip install torch (the CPU build is enough)"
        ) from err
    return torch


def load_torch_model(
    source: Any,
    *,
    model_factory: Callable[[], Any] | None = None,
    allow_pickle: bool = False,
) -> Any:
    """Load a point-tracking model from a local file, or pass a model object through.

    Parameters
    ----------
    source : nn.Module, callable, or path of a local file (``.pt2`` torch.export program,
        TorchScript, state dict, pickled module).
    model_factory : builds the empty model that a state-dict file is loaded into.
    allow_pickle : allow unpickling a whole module (runs code from the file).

    Raises
    ------
    FileNotFoundError
        If the path does not exist (nothing is downloaded).
    ValueError
        If the file is none of the accepted kinds.
    """
    if not isinstance(source, str | os.PathLike):
        if callable(source):
            return source
        raise TypeError(f"Expected a model, a callable or a checkpoint path, got {type(source)}")
    torch = _torch()
    path = Path(source)
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: checkpoint not found (TorchPointTracker loads local files only and never "
            "downloads weights)"
        )
    if model_factory is not None:
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as err:
            raise ValueError(f"{path}: not a loadable state dict ({err})") from None
        if isinstance(state, dict):
            for key in ("state_dict", "model", "model_state_dict"):
                if key in state and isinstance(state[key], dict):
                    state = state[key]
                    break
        model = model_factory()
        try:
            model.load_state_dict(state)
        except Exception as err:
            raise ValueError(f"{path}: state dict does not fit the model ({err})") from None
        return model
    if path.suffix.lower() == ".pt2":
        try:
            return torch.export.load(str(path)).module()
        except Exception as err:
            raise ValueError(f"{path}: not a loadable torch.export program ({err})") from None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # TorchScript is deprecated
            return torch.jit.load(str(path), map_location="cpu")
    except Exception:
        pass
    if not allow_pickle:
        raise ValueError(
            f"{path}: not a TorchScript file (nor a .pt2 torch.export program); pass "
            "model_factory= to load a state dict into a model, or allow_pickle=True to unpickle "
            "a whole module (only for files you trust)"
        )
    try:
        obj = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:
        raise ValueError(f"{path}: not a loadable torch file ({err})") from None
    if not callable(obj):
        raise ValueError(f"{path}: holds a {type(obj).__name__}, not a model")
    return obj


class TorchPointTracker:
    """Run a LocoTrack- or CoTracker-style torch model as a point tracker.

    Parameters
    ----------
    model_or_checkpoint : an nn.Module / callable, or the path of a local checkpoint (see
        :func:`load_torch_model`).
    convention : ``"locotrack"`` (also TAPIR) or ``"cotracker"``; see the module docstring.
    device : ``"cpu"``, ``"cuda"`` or ``"cuda:<i>"``.
    window : frames per model call (None = the whole video in one call).
    overlap : frames shared by consecutive windows (>= 1, < window).
    resize : ``(width, height)`` the model sees, or None for the frame size.
    threshold : visibility threshold on the model's visibility probability.
    model_factory, allow_pickle : see :func:`load_torch_model`.
    """

    def __init__(
        self,
        model_or_checkpoint: Any,
        *,
        convention: str = "locotrack",
        device: str = "cpu",
        window: int | None = 64,
        overlap: int = 8,
        resize: tuple[int, int] | None = (256, 256),
        threshold: float = 0.5,
        model_factory: Callable[[], Any] | None = None,
        allow_pickle: bool = False,
    ) -> None:
        if convention not in CONVENTIONS:
            raise ValueError(f"Expected convention in {CONVENTIONS}, got {convention!r}")
        if window is not None and window < 2:
            raise ValueError(f"Expected window >= 2 or None, got {window}")
        if window is not None and not 1 <= overlap < window:
            raise ValueError(f"Expected 1 <= overlap < window, got overlap={overlap}")
        if resize is not None and (len(resize) != 2 or min(resize) < 8):
            raise ValueError(f"Expected resize as (width, height) >= 8, got {resize}")
        if convention == "locotrack" and resize is not None and (resize[0] % 8 or resize[1] % 8):
            raise ValueError(f"LocoTrack needs sizes that are multiples of 8, got {resize}")
        if not 0.0 < threshold < 1.0:
            raise ValueError(f"Expected 0 < threshold < 1, got {threshold}")
        self.convention = convention
        self.device = device
        self.window = window
        self.overlap = overlap
        self.resize = None if resize is None else (int(resize[0]), int(resize[1]))
        self.threshold = threshold
        torch = _torch()
        if str(device).startswith("cuda") and not torch.cuda.is_available():
            raise ValueError(f"device {device!r} requested but CUDA is not available")
        self.model = load_torch_model(
            model_or_checkpoint, model_factory=model_factory, allow_pickle=allow_pickle
        )
        if hasattr(self.model, "to"):
            self.model = self.model.to(device)
        if hasattr(self.model, "eval"):
            try:
                self.model.eval()
            except NotImplementedError:  # torch.export modules have no train/eval switch
                pass

    # ------------------------------------------------------------------ geometry
    def _model_size(self, size: tuple[int, int]) -> tuple[tuple[int, int], tuple[int, int]]:
        """(resized size, padded size) the model sees, both (width, height)."""
        w, h = size if self.resize is None else self.resize
        if self.convention == "locotrack":
            return (w, h), (8 * math.ceil(w / 8), 8 * math.ceil(h / 8))
        return (w, h), (w, h)

    def to_model(self, xy: Array, size: tuple[int, int]) -> Array:
        """Our pixel coordinates (..., 2) on frames of ``size`` -> the model's (x, y)."""
        resized, _ = self._model_size(size)
        return to_model_xy(xy, self.convention, model_scale(size, resized))

    def from_model(self, xy: Array, size: tuple[int, int]) -> Array:
        """The model's (x, y) (..., 2) -> our pixel coordinates on frames of ``size``."""
        resized, _ = self._model_size(size)
        return from_model_xy(xy, self.convention, model_scale(size, resized))

    def _prepare(self, rgb: NDArray[np.uint8], size: tuple[int, int]) -> NDArray[np.uint8]:
        (w, h), (pw, ph) = self._model_size(size)
        img = np.ascontiguousarray(rgb[..., :3])
        if (img.shape[1], img.shape[0]) != (w, h):
            shrink = w < img.shape[1] and h < img.shape[0]
            img = cv2.resize(
                img, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
            )
        if (pw, ph) != (w, h):
            img = cv2.copyMakeBorder(img, 0, ph - h, 0, pw - w, cv2.BORDER_REPLICATE)
        return img

    # ------------------------------------------------------------------ the model call
    def _run(self, clip: NDArray[np.uint8], queries_txy: Array) -> tuple[Array, Array, Array]:
        """One model call on ``clip`` (L, h, w, 3) uint8 with queries (N, 3) as (t, x, y) in model
        coordinates; returns tracks (L, N, 2) model (x, y), visibility (L, N) bool and a
        confidence (L, N) in [0, 1]."""
        torch = _torch()
        L = clip.shape[0]
        n = queries_txy.shape[0]
        with torch.inference_mode():
            v = torch.from_numpy(np.ascontiguousarray(clip)).to(self.device)
            if self.convention == "locotrack":
                video = (v.float() / 127.5 - 1.0)[None]  # (1, L, H, W, 3)
                q = queries_txy[:, [0, 2, 1]]  # (t, y, x)
                qt = torch.from_numpy(q.astype(np.float32))[None].to(self.device)
                out = self.model(video, qt)
                tracks, occ, dist = _unpack_locotrack(out)
                tracks_np = _np(tracks).reshape(n, L, 2).transpose(1, 0, 2)
                occ_np = _np(occ).reshape(n, L).T
                p = 1.0 - _sigmoid(occ_np)
                if dist is not None:
                    p = p * (1.0 - _sigmoid(_np(dist).reshape(n, L).T))
                return tracks_np, p > self.threshold, p
            video = v.permute(0, 3, 1, 2).float()[None]  # (1, L, 3, H, W) in 0..255
            qt = torch.from_numpy(queries_txy.astype(np.float32))[None].to(self.device)
            out = self.model(video, queries=qt)
            if isinstance(out, dict):
                out = [out[k] for k in ("tracks", "visibility", "confidence") if k in out]
            if not isinstance(out, Sequence) or len(out) < 2:
                raise ValueError(
                    "a CoTracker-style model must return (tracks, visibility[, confidence])"
                )
            tracks_np = _np(out[0]).reshape(L, n, 2)
            vis = _np(out[1]).reshape(L, n)
            if vis.dtype == np.bool_:
                p = vis.astype(np.float64)
            else:
                p = vis.astype(np.float64)
                if len(out) > 2 and out[2] is not None:
                    p = p * _np(out[2]).reshape(L, n)
            return tracks_np, p > self.threshold, p

    # ------------------------------------------------------------------ windows
    def _windows(self, n_frames: int) -> list[tuple[int, int]]:
        if self.window is None or self.window >= n_frames:
            return [(0, n_frames)]
        stride = self.window - self.overlap
        starts = list(range(0, n_frames - self.window + 1, stride))
        if starts[-1] + self.window < n_frames:
            starts.append(n_frames - self.window)
        return [(s, s + self.window) for s in starts]

    def track(
        self,
        frames: FrameSource,
        n_frames: int,
        query_xy: Array,
        query_frame: int = 0,
        masks: MaskSource | None = None,
        progress: Progress | None = None,
        *,
        groups: NDArray[np.intp] | None = None,
    ) -> TrackResult:
        """Track ``query_xy`` on frame ``query_frame``; ``masks`` are not used (the model
        predicts occlusion itself), nor are ``groups`` (each point is tracked on its own). See
        :class:`tt_viz.tracking.base.PointTracker`."""
        q = check_queries(query_xy, query_frame, n_frames)
        report = ProgressReporter(progress)
        T, N = n_frames, q.shape[0]
        xy = np.zeros((T, N, 2))
        vis = np.zeros((T, N), bool)
        conf = np.zeros((T, N))
        if N == 0:
            report.advance(T)
            return TrackResult(xy=xy, visible=vis, confidence=conf)
        wins = self._windows(T)
        containing = [i for i, (a, b) in enumerate(wins) if a <= query_frame < b]
        first = min(containing, key=lambda i: abs((wins[i][0] + wins[i][1] - 1) / 2 - query_frame))
        size: tuple[int, int] | None = None
        done = np.zeros(T, bool)

        def put(a: int, res: tuple[Array, Array, Array], take: NDArray[np.bool_]) -> None:
            """Write a window's results where ``take`` (L, N) is set."""
            t_xy, t_vis, t_conf = res
            assert size is not None
            ours = self.from_model(t_xy, size)
            sl = slice(a, a + take.shape[0])
            xy[sl] = np.where(take[..., None], ours, xy[sl])
            vis[sl] = np.where(take, t_vis, vis[sl])
            conf[sl] = np.where(take, t_conf, conf[sl])

        def seeds(a: int, lo: int, hi: int) -> tuple[Array, Array]:
            """Queries for the window starting at ``a`` from the estimates on frames [lo, hi) of
            the overlap: per point the frame nearest the overlap's middle where it is seen (the
            middle when it is seen nowhere there). Returns model queries (N, 3) as
            ``(t - a, x, y)`` and the seed frames (N,)."""
            ks = np.arange(lo, hi)
            mid = (lo + hi - 1) / 2.0
            seen = vis[lo:hi]  # (O, N)
            cost = np.abs(ks - mid)[:, None] + np.where(seen, 0.0, 1e6)
            pick = ks[np.argmin(cost, axis=0)]  # (N,)
            assert size is not None
            pos = self.to_model(xy[pick, np.arange(N)], size)
            return np.column_stack([pick - a, pos]), pick

        # The window holding the query frame, then forward windows on one stream of frames.
        stream = iter(frames())
        held: deque[tuple[int, NDArray[np.uint8]]] = deque()
        next_k = 0

        def clip_of(a: int, b: int) -> NDArray[np.uint8]:
            """Frames [a, b) prepared for the model, read on from the stream (kept: overlap)."""
            nonlocal next_k, size
            while held and held[0][0] < a:
                held.popleft()
            while next_k < b:
                try:
                    rgb = next(stream)
                except StopIteration:
                    raise ValueError(
                        f"the frame source gave {next_k} frames, expected {T}"
                    ) from None
                if size is None:
                    size = (int(rgb.shape[1]), int(rgb.shape[0]))
                if next_k >= a:
                    held.append((next_k, self._prepare(rgb, size)))
                next_k += 1
            return np.stack([img for k, img in held if a <= k < b])

        a0, b0 = wins[first]
        clip = clip_of(a0, b0)
        assert size is not None
        query = np.column_stack([np.full(N, query_frame - a0), self.to_model(q, size)])
        res = self._run(clip, query)
        put(a0, res, np.ones((b0 - a0, N), bool))
        done[a0:b0] = True
        report.advance(b0 - a0)
        prev_b = b0
        for a, b in wins[first + 1 :]:
            lo, hi = a, prev_b  # overlap
            queries, pick = seeds(a, lo, hi)
            res = self._run(clip_of(a, b), queries)
            take = np.arange(a, b)[:, None] > pick[None, :]
            put(a, res, take)
            report.advance(int((~done[a:b]).sum()))
            done[a:b] = True
            prev_b = b
        held.clear()

        # Backward windows: each re-reads the video up to its end.
        nxt_a = a0
        for a, b in reversed(wins[:first]):
            lo, hi = nxt_a, b
            queries, pick = seeds(a, lo, hi)
            buf = []
            for k, rgb in enumerate(frames()):
                if k >= b:
                    break
                if k >= a:
                    buf.append(self._prepare(rgb, size))
            if len(buf) != b - a:
                raise ValueError(f"the frame source ended before frame {b - 1}")
            res = self._run(np.stack(buf), queries)
            take = np.arange(a, b)[:, None] < pick[None, :]
            put(a, res, take)
            report.advance(int((~done[a:b]).sum()))
            done[a:b] = True
            nxt_a = a
        if not np.isfinite(xy).all():
            raise ValueError("the model returned non-finite track positions")
        return TrackResult(xy=xy, visible=vis, confidence=np.clip(conf, 0.0, 1.0))


def _np(t: Any) -> NDArray:
    if hasattr(t, "detach"):
        t = t.detach().float().cpu().numpy() if t.dtype != _torch().bool else t.cpu().numpy()
    return np.asarray(t)


def _sigmoid(x: NDArray) -> NDArray[np.float64]:
    return 0.5 * (1.0 + np.tanh(0.5 * np.asarray(x, dtype=np.float64)))


def _unpack_locotrack(out: Any) -> tuple[Any, Any, Any]:
    if isinstance(out, dict):
        if "tracks" not in out or "occlusion" not in out:
            raise ValueError(
                "a LocoTrack-style model must return a dict with 'tracks' and 'occlusion' "
                f"(and optionally 'expected_dist'); got keys {sorted(out)}"
            )
        return out["tracks"], out["occlusion"], out.get("expected_dist")
    if isinstance(out, Sequence) and len(out) >= 2:
        return out[0], out[1], out[2] if len(out) > 2 else None
    raise ValueError("a LocoTrack-style model must return a dict or (tracks, occlusion[, dist])")
