"""tt-viz: learn and inspect tool-tissue interaction from surgical video.

The library's public API, importable from ``tt_viz`` itself (each name is loaded when it is
first used, so that ``import tt_viz`` and the command line stay fast):

- the pipeline on sessions: :class:`SessionInput` (one session; :func:`load_session` reads a
  session folder for :meth:`SessionInput.from_session`), :class:`Settings`,
  :func:`run_pipeline` (tracks, regions, the tissue frames, the tool poses, the TP-GMM, the
  predictions, errors and metrics) and its :class:`RunResult`;
- the model: :class:`Demonstration` (a demonstration's arrays), :class:`ToolTissueModel` (the
  time-conditioned TP-GMM) and its :class:`PosePrediction`; :class:`ModelSelection` and
  :func:`model_and_selection`, the choice ``tt-viz run`` makes (``ToolTissueModel()`` alone is
  the paper's model, not what ``tt-viz run`` fits); :class:`OnlinePredictor`, K frames ahead;
- the stages on plain arrays: :func:`region_gaussians`, :func:`tissue_frames`, :func:`tool_pose`;
- the trackers: :class:`PointTracker` (the protocol), :class:`LKTracker` (with
  :class:`LKSettings`), :class:`TorchPointTracker`, and :func:`track_landmarks`, what the
  pipeline calls.

Beneath it, the packages by what they hold: ``tt_viz.io`` (files), ``tt_viz.geometry``,
``tt_viz.tracking``, ``tt_viz.tissue`` (regions, the tissue frame, 3D), ``tt_viz.model`` (the
TP-GMM's maths), ``tt_viz.learn`` (the estimators), ``tt_viz.records`` / ``tt_viz.pipeline`` /
``tt_viz.metrics`` / ``tt_viz.report`` (the wiring), ``tt_viz.synthetic`` (scenes with exact
ground truth), ``tt_viz.commands`` (what each command does), ``tt_viz.viz`` (the only part that
talks to rerun) and ``tt_viz.cli`` (the only part that reads the command line).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from tt_viz.io.session import load_session
    from tt_viz.learn.choices import model_and_selection
    from tt_viz.learn.estimator import Demonstration, PosePrediction, ToolTissueModel
    from tt_viz.learn.online import OnlinePredictor
    from tt_viz.learn.selection import ModelSelection
    from tt_viz.pipeline import run_pipeline
    from tt_viz.records import RunResult, SessionInput, Settings
    from tt_viz.tissue.frames import tissue_frames
    from tt_viz.tissue.regions import region_gaussians
    from tt_viz.tracking.base import PointTracker
    from tt_viz.tracking.landmarks import track_landmarks
    from tt_viz.tracking.learned import TorchPointTracker
    from tt_viz.tracking.lk import LKTracker
    from tt_viz.tracking.lk_settings import LKSettings
    from tt_viz.tracking.tool import tool_pose

__version__ = "0.1.0"

__all__ = [
    "Demonstration",
    "LKSettings",
    "LKTracker",
    "ModelSelection",
    "OnlinePredictor",
    "PointTracker",
    "PosePrediction",
    "RunResult",
    "SessionInput",
    "Settings",
    "ToolTissueModel",
    "TorchPointTracker",
    "load_session",
    "model_and_selection",
    "region_gaussians",
    "run_pipeline",
    "tissue_frames",
    "tool_pose",
    "track_landmarks",
]

_HOMES = {
    "Demonstration": "tt_viz.learn.estimator",
    "LKSettings": "tt_viz.tracking.lk_settings",
    "LKTracker": "tt_viz.tracking.lk",
    "ModelSelection": "tt_viz.learn.selection",
    "OnlinePredictor": "tt_viz.learn.online",
    "PointTracker": "tt_viz.tracking.base",
    "PosePrediction": "tt_viz.learn.estimator",
    "RunResult": "tt_viz.records",
    "SessionInput": "tt_viz.records",
    "Settings": "tt_viz.records",
    "ToolTissueModel": "tt_viz.learn.estimator",
    "TorchPointTracker": "tt_viz.tracking.learned",
    "load_session": "tt_viz.io.session",
    "model_and_selection": "tt_viz.learn.choices",
    "region_gaussians": "tt_viz.tissue.regions",
    "run_pipeline": "tt_viz.pipeline",
    "tissue_frames": "tt_viz.tissue.frames",
    "tool_pose": "tt_viz.tracking.tool",
    "track_landmarks": "tt_viz.tracking.landmarks",
}
"""Where each name of :data:`__all__` is defined (the module it is imported from on first use)."""


def __getattr__(name: str) -> Any:
    home = _HOMES.get(name)
    if home is None:
        raise AttributeError(f"module 'tt_viz' has no attribute {name!r}")
    value = getattr(importlib.import_module(home), name)
    globals()[name] = value  # looked up once
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
