"""The library alone, on plain arrays: no files, no rerun.

Three demonstrations of one task: a tool tip sweeping across a tissue that moves differently in
each. The tissue reference frame comes from four regions of tracked tissue points; the model is
fit on two demonstrations and predicts the third from its tissue motion alone.

    python examples/library_on_arrays.py
"""

from __future__ import annotations

import numpy as np

from tt_viz import Demonstration, ToolTissueModel, region_gaussians, tissue_frames, tool_pose
from tt_viz.geometry import apply_transform, transform_from_pose
from tt_viz.learn.evaluate import angle_errors_deg, position_errors

T = 120
rng = np.random.default_rng(0)
k = np.arange(T)
t = k / (T - 1)

# Tissue points in the tissue's own coordinates: 4 regions of 6 points, laid out along x.
centres = np.array([[-150.0, -20.0], [-50.0, 15.0], [50.0, -15.0], [150.0, 20.0]])
points = np.concatenate([c + rng.normal(scale=10.0, size=(6, 2)) for c in centres])
labels = np.repeat(np.arange(4), 6)

# The task, in tissue coordinates: the tip cuts from left to right with a small wave while the
# shaft (two points behind the tip) turns by 20 degrees.
tip_local = np.stack([-120 + 240 * t, 25 * np.sin(2 * np.pi * t)], axis=-1)
angle_local = np.radians(-70 + 20 * t)
shaft_dir = np.stack([np.cos(angle_local), np.sin(angle_local)], axis=-1)
shaft_local = tip_local[:, None, :] - np.array([60.0, 120.0])[None, :, None] * shaft_dir[:, None]


def demonstration(i: int) -> Demonstration:
    """One demonstration: the tissue moves rigidly (its own path), observed with 0.5 px noise."""
    r = np.random.default_rng(100 + i)
    origin = (
        np.array([320.0, 256.0])
        + r.uniform(-60, 60, 2)
        + np.stack([25 * np.sin(2 * t + i), 15 * np.cos(3 * t)], axis=-1)
    )
    G = transform_from_pose(origin, r.uniform(-0.4, 0.4) + 0.3 * np.sin(2 * np.pi * t + i))
    tissue = apply_transform(G, np.broadcast_to(points, (T, *points.shape)))
    tissue = tissue + r.normal(scale=0.5, size=tissue.shape)
    tip = apply_transform(G, tip_local[:, None])[:, 0]
    shaft = apply_transform(G, shaft_local)
    # Stages: region Gaussians from the visible points, PCA frame, tool pose.
    visible = np.ones(tissue.shape[:2], dtype=bool)
    gaussians = region_gaussians(tissue, visible, labels, n_regions=4)
    frames = tissue_frames(gaussians.means)
    pose = tool_pose(tip, shaft)
    return Demonstration(
        name=f"demo_{i}",
        frame=k,
        t=t,
        tool_xy=pose.tip,
        tool_angle=pose.angle,
        tissue_frames=frames,
    )


demos = [demonstration(i) for i in range(3)]
model = ToolTissueModel(n_components=6).fit(demos[:2])
for demo in demos:
    pred = model.predict(demo)
    pos = position_errors(pred.xy, demo.tool_xy).mean()
    ang = angle_errors_deg(pred.angle, demo.tool_angle).mean()
    role = "train" if demo is not demos[2] else "test "
    print(
        f"{demo.name} ({role}): position {pos:5.2f} px, angle {ang:4.2f}°, "
        f"mean predicted std {pred.xy_std.mean():.2f} px / {np.degrees(pred.angle_std).mean():.2f}°"
    )
