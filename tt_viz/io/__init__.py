"""Reading and writing sessions: landmarks.json, tracks.npz, frames and masks."""

from tt_viz.io.errors import InputError
from tt_viz.io.landmarks import ROLES, Annotation, Landmark, read_landmarks, write_landmarks
from tt_viz.io.tracks import ToolPose, Tracks, read_tracks, write_tracks

__all__ = [
    "ROLES",
    "Annotation",
    "InputError",
    "Landmark",
    "ToolPose",
    "Tracks",
    "read_landmarks",
    "read_tracks",
    "write_landmarks",
    "write_tracks",
]
