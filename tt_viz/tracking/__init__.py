"""Point tracking: landmarks from the annotated frame through the video.

- :class:`PointTracker` is the interface; :class:`LKTracker` the default CPU tracker (OpenCV
  Lucas–Kanade, made robust for tissue; its settings an :class:`LKSettings`);
  :class:`TorchPointTracker` runs a LocoTrack- or CoTracker-style model from a local checkpoint
  (torch is imported only when it is used).
- :func:`tool_pose_from_mask` and :func:`fuse_tool_landmarks` place the tool landmarks from the
  tool masks, independent of the shiny instrument's texture; :func:`tool_pose` is the tool's pose
  from its landmarks, :func:`tool_pose_from_tracks` a session's (the masks' where the tracks
  have it).
- :func:`track_landmarks` is what the pipeline calls: tissue landmarks by the point tracker, tool
  landmarks by the masks when there are masks (by the point tracker otherwise).
"""

from tt_viz.tracking.base import (
    FrameSource,
    MaskSource,
    PointTracker,
    Progress,
    TrackResult,
)
from tt_viz.tracking.landmarks import track_landmarks
from tt_viz.tracking.learned import TorchPointTracker
from tt_viz.tracking.lk import LKTracker
from tt_viz.tracking.lk_settings import LKSettings
from tt_viz.tracking.tool import (
    MaskPoses,
    ToolLandmarks,
    fuse_tool_landmarks,
    tool_pose,
    tool_pose_from_mask,
    tool_pose_from_tracks,
    tool_poses_from_masks,
)

__all__ = [
    "FrameSource",
    "LKSettings",
    "LKTracker",
    "MaskPoses",
    "MaskSource",
    "PointTracker",
    "Progress",
    "ToolLandmarks",
    "TorchPointTracker",
    "TrackResult",
    "fuse_tool_landmarks",
    "tool_pose",
    "tool_pose_from_mask",
    "tool_pose_from_tracks",
    "tool_poses_from_masks",
    "track_landmarks",
]
