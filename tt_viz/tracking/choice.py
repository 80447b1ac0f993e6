"""The point tracker a user names: ``lk`` (the default Lucas-Kanade tracker) or
``torch:CHECKPOINT[:locotrack|cotracker]`` (a learned model from a local checkpoint file, run by
:class:`~tt_viz.tracking.learned.TorchPointTracker`; nothing is ever downloaded).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

from tt_viz.io.errors import InputError
from tt_viz.tracking.base import PointTracker
from tt_viz.tracking.learned import CONVENTIONS, TorchPointTracker

__all__ = [
    "TorchOptions",
    "TrackerSpec",
    "Tracking",
    "choose_tracker",
    "make_tracker",
    "parse_tracker_spec",
]

_DEVICE = re.compile(r"cpu|cuda(:\d+)?")


@dataclass(frozen=True)
class TrackerSpec:
    """A parsed tracker name: ``kind`` ``"lk"`` or ``"torch"``; for torch, the checkpoint file
    and the model's call convention (``"locotrack"``, also TAPIR; or ``"cotracker"``)."""

    kind: str = "lk"
    checkpoint: Path | None = None
    convention: str = "locotrack"

    def describe(self) -> str:
        """The spec as the user would write it (``lk``, ``torch:model.pt:cotracker``)."""
        if self.kind == "lk":
            return "lk"
        return f"torch:{self.checkpoint}:{self.convention}"


@dataclass(frozen=True)
class TorchOptions:
    """How a learned model runs: ``device`` (``cpu``, ``cuda``, ``cuda:<i>``), ``window``
    frames per model call (None: the whole video at once), ``overlap`` frames between windows,
    ``model_size`` (width, height) the frames are resized to (None: the frame size)."""

    device: str = "cpu"
    window: int | None = 64
    overlap: int = 8
    model_size: tuple[int, int] | None = (256, 256)


def parse_tracker_spec(spec: str) -> TrackerSpec:
    """``lk`` or ``torch:CHECKPOINT[:locotrack|cotracker]`` (default convention locotrack).

    The checkpoint may itself hold colons; only a last ``:locotrack`` / ``:cotracker`` is taken
    as the convention.

    Raises
    ------
    ValueError
        For any other form, or ``torch:`` without a checkpoint.
    """
    text = spec.strip()
    if text == "lk":
        return TrackerSpec()
    if not text.startswith("torch:"):
        raise ValueError(f"expected lk or torch:CHECKPOINT[:locotrack|cotracker], got {spec!r}")
    rest = text[len("torch:") :]
    convention = "locotrack"
    head, sep, tail = rest.rpartition(":")
    if sep and tail in CONVENTIONS:
        rest, convention = head, tail
    if not rest:
        raise ValueError(f"torch: needs a checkpoint file, e.g. torch:locotrack.pt2, got {spec!r}")
    return TrackerSpec("torch", Path(rest), convention)


def make_tracker(spec: TrackerSpec, options: TorchOptions | None = None) -> PointTracker | None:
    """The point tracker ``spec`` names (None for ``lk``: the callers' default LK tracker).

    A torch checkpoint is loaded here, so a bad one fails before any tracking: a TorchScript
    file or a ``torch.export`` program (``.pt2``); a state dict or a pickled module needs the
    library (:class:`~tt_viz.tracking.learned.TorchPointTracker` with ``model_factory`` or
    ``allow_pickle``).

    Raises
    ------
    InputError
        If the checkpoint is missing or unloadable, torch is not installed, the device is not
        ``cpu`` / ``cuda[:i]`` or has no CUDA, or the window settings are invalid.
    """
    if spec.kind == "lk":
        return None
    options = options if options is not None else TorchOptions()
    path = spec.checkpoint
    if not _DEVICE.fullmatch(options.device):
        raise InputError(f"device {options.device!r}: expected cpu, cuda or cuda:<index>")
    if path is None or not path.is_file():
        raise InputError(f"{path}: checkpoint not found (local files only; nothing is downloaded)")
    try:
        import torch  # noqa: F401
    except ImportError:
        raise InputError(
            f"{path}: the learned tracker needs PyTorch, which is not installed "
            '(the CPU build: pip install torch==2.13.0, then pip install -e ".[torch]")'
        ) from None
    try:
        return TorchPointTracker(
            path,
            convention=spec.convention,
            device=options.device,
            window=options.window,
            overlap=options.overlap,
            resize=options.model_size,
        )
    except ValueError as err:
        message = str(err)
        if "allow_pickle" in message:
            message = (
                f"{path}: not a TorchScript file nor a .pt2 torch.export program (the two kinds "
                "the command line loads; a state dict or a pickled module needs the library's "
                "TorchPointTracker)"
            )
        elif not message.startswith(str(path)):
            message = f"{path}: {message}"
        raise InputError(message) from None


@dataclass(frozen=True)
class Tracking:
    """The point tracker chosen (None: the default LK tracker) and ``info``, its description
    for summaries (``name`` as the user wrote it; a torch tracker's settings)."""

    tracker: PointTracker | None = None
    info: dict[str, object] = field(default_factory=lambda: {"name": "lk"})


def choose_tracker(
    spec: str = "lk",
    device: str = "cpu",
    window: int | None = 64,
    overlap: int = 8,
    model_size: str = "256x256",
) -> Tracking:
    """The tracker named by ``spec`` (see :func:`parse_tracker_spec`) with a torch model's
    settings (see :class:`TorchOptions`; ``model_size`` as ``WxH`` or ``frame``), built.

    Raises
    ------
    InputError
        With one line naming the bad value (or see :func:`make_tracker`).
    """
    try:
        parsed = parse_tracker_spec(spec)
    except ValueError as err:
        raise InputError(f"tracker: {err}") from None
    if parsed.kind == "lk":
        return Tracking()
    size: tuple[int, int] | None = None
    if model_size.strip().lower() != "frame":
        try:
            w, h = (int(v) for v in model_size.lower().split("x"))
        except ValueError:
            raise InputError(f"model size: expected WxH or frame, got {model_size!r}") from None
        size = (w, h)
    if window is not None and not 1 <= overlap < window:
        raise InputError(f"windows: expected 1 <= overlap < window, got {overlap} and {window}")
    options = TorchOptions(device, window, overlap, size)
    info: dict[str, object] = {"name": parsed.describe(), **vars(options)}
    return Tracking(make_tracker(parsed, options), info)
