"""Synthetic scenes with exact ground truth, in three families.

- The *own* family (:mod:`~tt_viz.synthetic.session`): procedural tissue under one similarity and
  a few pixels of smooth waves, a rigid tool on a task in the tissue frame (the model's
  assumptions). Its parts: :mod:`~tt_viz.synthetic.scene` (settings, task, global motion),
  :mod:`~tt_viz.synthetic.deformation`, :mod:`~tt_viz.synthetic.texture`,
  :mod:`~tt_viz.synthetic.tool` (the sprite), :mod:`~tt_viz.synthetic.appearance` (vignette,
  noise, glints), :mod:`~tt_viz.synthetic.landmarks` and :mod:`~tt_viz.synthetic.writer`;
  :mod:`~tt_viz.synthetic.depth` lays a 3D surface, a camera and depth maps under it.
- The *regional* family (:mod:`~tt_viz.synthetic.regional`): the same scene parts, with
  region-local motion, a task in the working region's frame, paces and a zoom (breaking them).
- *Real texture* (:mod:`~tt_viz.synthetic.real_texture`): a real frame warped by a known motion,
  with light, highlights, blur, haze, a tool and noise, for scoring point trackers.

:func:`session_input` hands a scene of the first two families to the pipeline.
"""

from tt_viz.synthetic.depth import DepthConfig, SceneDepth, scene_depth
from tt_viz.synthetic.inputs import session_input
from tt_viz.synthetic.real_config import WarpConfig
from tt_viz.synthetic.real_frames import (
    BUNDLED_FRAME,
    REAL_CLIP,
    SHARED_CLIP,
    bundled_frame,
    default_bases,
    load_real_frames,
)
from tt_viz.synthetic.real_suite import (
    instrument_configs,
    instrument_suite,
    real_texture_suite,
    suite_configs,
)
from tt_viz.synthetic.real_texture import (
    BODY_POINTS,
    TOOL_LANDMARKS,
    Instrument,
    WarpedSequence,
    make_sequence,
)
from tt_viz.synthetic.real_warp import TissueWarp
from tt_viz.synthetic.regional import (
    RegionalSession,
    make_deforming_demonstrations,
    make_regional_demonstrations,
    make_regional_session,
    write_regional_session,
)
from tt_viz.synthetic.regional_scene import DEFORMING_CONFIG, REGIONAL_VARIATION, RegionalConfig
from tt_viz.synthetic.scene import SceneConfig, Variation
from tt_viz.synthetic.session import SyntheticSession, make_demonstrations, make_session
from tt_viz.synthetic.writer import write_session

__all__ = [
    "BODY_POINTS",
    "BUNDLED_FRAME",
    "DEFORMING_CONFIG",
    "REAL_CLIP",
    "REGIONAL_VARIATION",
    "SHARED_CLIP",
    "TOOL_LANDMARKS",
    "DepthConfig",
    "Instrument",
    "RegionalConfig",
    "RegionalSession",
    "SceneConfig",
    "SceneDepth",
    "SyntheticSession",
    "TissueWarp",
    "Variation",
    "WarpConfig",
    "WarpedSequence",
    "bundled_frame",
    "default_bases",
    "instrument_configs",
    "instrument_suite",
    "load_real_frames",
    "make_deforming_demonstrations",
    "make_demonstrations",
    "make_regional_demonstrations",
    "make_regional_session",
    "make_sequence",
    "make_session",
    "real_texture_suite",
    "scene_depth",
    "session_input",
    "suite_configs",
    "write_regional_session",
    "write_session",
]
