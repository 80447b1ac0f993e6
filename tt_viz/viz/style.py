"""How a recording looks: sizes, the palette, and the class ids of the annotation context.

Every logging module draws with these; ``tests`` and ``benchmarks`` read them to check colours.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import rerun as rr
from numpy.typing import NDArray

from tt_viz.tissue.regions import Regions

__all__ = [
    "CAMERA_COLOR",
    "CARRIED_COLOR",
    "CLASS_REGION",
    "CLASS_TOOL_SHAFT",
    "CLASS_TOOL_TIP",
    "COLOR_NAMES",
    "COMPONENT_FILL_ALPHA",
    "CONTACT_COLOR",
    "ERROR_COLORS",
    "HIDDEN",
    "LANDMARK_RADIUS",
    "LAYOUT_COLOR",
    "NORMAL_COLOR",
    "OBSERVED_COLOR",
    "ONLINE_COLORS",
    "PREDICTED_COLOR",
    "REGION_COLORS",
    "REGION_COLOR_NAMES",
    "SESSION_COLORS",
    "SIGMAS",
    "TASK_FRAME_COLORS",
    "TIME_SCALE_PX",
    "TOOL_ARROW_PX",
    "TOOL_SHAFT_COLOR",
    "TOOL_TIP_COLOR",
    "TRAIL_FRAMES",
    "annotation_context",
    "color_name",
    "landmark_classes",
    "region_color",
    "region_color_name",
]


TIME_SCALE_PX = 400.0
"""Pixels per unit of normalised time in the model views: t in [0, 1] is drawn over 400 px."""
TRAIL_FRAMES = 8
"""Frames in a landmark's trail."""
TOOL_ARROW_PX = 60.0
"""Length of the drawn tool arrows (pixels); the arrow ends at the tip."""

# Class ids of the annotation context logged at each session's root.
CLASS_TOOL_TIP = 1
CLASS_TOOL_SHAFT = 2
CLASS_REGION = 10
"""Region r has class ``CLASS_REGION + r``."""
HIDDEN = 1000
"""Added to a landmark's class where it is not visible (drawn dimmed)."""
LANDMARK_RADIUS = 4.0
"""Radius of a drawn landmark, pixels; a hidden one is a hollow circle of this radius."""
CARRIED_COLOR = (150, 150, 150)
"""A region's ellipses and mean where its Gaussian is carried (unreliable)."""

REGION_COLORS = (
    (46, 204, 113),
    (155, 89, 255),
    (52, 172, 255),
    (255, 105, 200),
    (190, 255, 60),
    (0, 210, 180),
    (235, 235, 235),
    (255, 150, 40),
)
TOOL_TIP_COLOR = (255, 210, 0)
TOOL_SHAFT_COLOR = (0, 230, 255)
OBSERVED_COLOR = (255, 210, 0)
PREDICTED_COLOR = (40, 120, 255)
ONLINE_COLORS = ((0, 200, 200), (200, 0, 200), (255, 120, 0), (120, 220, 80))
"""Online predictions, by horizon rank (cycled)."""
TASK_FRAME_COLORS = {"tissue": (255, 0, 255), "image": (200, 200, 200)}
E1_COLOR, E2_COLOR = (255, 60, 60), (60, 255, 60)
LAYOUT_COLOR = (255, 255, 255)
"""The regions' layout mapped onto each frame (the shape the frame's axes come from)."""
NORMAL_COLOR = (110, 110, 255)
"""The 3D tissue frame's normal n (beside e1 red, e2 green)."""
CONTACT_COLOR = (255, 40, 40)
"""Frames where the tip touches the tissue (markers on the distance plot)."""
CAMERA_COLOR = (200, 200, 200)
"""The camera's frustum in the 3D view."""
TRAIN_COLOR, TEST_COLOR = (40, 200, 90), (255, 80, 40)
ERROR_COLORS = {
    (kind, split): TRAIN_COLOR if split == "train" else TEST_COLOR
    for kind in ("position_px", "angle_deg")
    for split in ("train", "test")
}
"""Per-frame errors: px and degrees are plotted apart, so train / test keep one colour each."""
SESSION_COLORS = (
    (255, 99, 71),
    (65, 105, 225),
    (50, 205, 50),
    (238, 130, 238),
    (255, 165, 0),
    (0, 206, 209),
    (218, 165, 32),
    (199, 21, 133),
)
SIGMAS = (1.0, 2.0)
COMPONENT_FILL_ALPHA = 60
"""Opacity (0..255) of the model's component ellipsoids' fill, so the data inside shows."""

REGION_COLOR_NAMES = (
    "green",
    "violet",
    "sky blue",
    "pink",
    "lime",
    "teal",
    "white",
    "orange",
)
"""The names of :data:`REGION_COLORS`, in order: the legend and the session notes use them."""
COLOR_NAMES = {
    TOOL_TIP_COLOR: "yellow",
    TOOL_SHAFT_COLOR: "cyan",
    PREDICTED_COLOR: "blue",
    E1_COLOR: "red",
    E2_COLOR: "green",
    LAYOUT_COLOR: "white",
    NORMAL_COLOR: "light blue",
    CONTACT_COLOR: "red",
    CARRIED_COLOR: "grey",
    TRAIN_COLOR: "green",
    TEST_COLOR: "orange-red",
    TASK_FRAME_COLORS["tissue"]: "magenta",
    TASK_FRAME_COLORS["image"]: "light grey",
}
"""What the legend calls each colour it names (the observed tool is the tip's yellow)."""


def region_color(r: int) -> tuple[int, int, int]:
    """Colour of region (or component, or series) ``r``, cycling through the palette."""
    return REGION_COLORS[r % len(REGION_COLORS)]


def region_color_name(r: int) -> str:
    """The name of :func:`region_color` ``(r)``."""
    return REGION_COLOR_NAMES[r % len(REGION_COLOR_NAMES)]


def color_name(rgb: tuple[int, int, int]) -> str:
    """The legend's name of a palette colour (:data:`COLOR_NAMES`)."""
    return COLOR_NAMES[tuple(rgb)]


def landmark_classes(
    roles: Sequence[str], regions: Regions | None, n_landmarks: int
) -> NDArray[np.uint16]:
    """Class id of each landmark, shape (N,): tool tip, tool shaft, or its tissue region."""
    cls = np.zeros(n_landmarks, dtype=np.uint16)
    for i, role in enumerate(roles):
        if role == "tool_tip":
            cls[i] = CLASS_TOOL_TIP
        elif role == "tool_shaft":
            cls[i] = CLASS_TOOL_SHAFT
    if regions is not None:
        cls[regions.landmark_index] = CLASS_REGION + regions.labels
    return cls


def annotation_context(regions: Regions) -> rr.AnnotationContext:
    """Class names and colours: tool parts and regions, each also dimmed as ``(hidden)``."""
    classes = [
        (CLASS_TOOL_TIP, "tool tip", TOOL_TIP_COLOR),
        (CLASS_TOOL_SHAFT, "tool shaft", TOOL_SHAFT_COLOR),
    ]
    classes += [(CLASS_REGION + r, name, region_color(r)) for r, name in enumerate(regions.names)]
    descriptions = []
    for cid, label, color in classes:
        descriptions.append(rr.AnnotationInfo(id=cid, label=label, color=(*color, 255)))
        descriptions.append(
            rr.AnnotationInfo(id=cid + HIDDEN, label=f"{label} (hidden)", color=(*color, 70))
        )
    return rr.AnnotationContext(descriptions)
