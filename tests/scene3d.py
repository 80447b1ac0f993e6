"""A :class:`~tt_viz.tissue.session3d.Session3D` made from a synthetic scene's exact 3D truth.

Shared by the 3D recording tests, ``benchmarks/bench_recording.py`` and
``scripts/screenshot_3d.py`` (the pipeline's own 3D stage computes one from the depth maps;
here every number is the scene's ground truth, so the tests know what the recording must hold).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import rerun as rr

from tt_viz.learn.estimator import Demonstration
from tt_viz.records import SessionInput, SessionResult
from tt_viz.synthetic import SyntheticSession, scene_depth
from tt_viz.synthetic.depth import SceneDepth
from tt_viz.tissue.frame3d import region_means_3d, tissue_frames_3d
from tt_viz.tissue.regions import Regions, assign_regions
from tt_viz.tissue.session3d import Session3D
from tt_viz.tissue.surface import point_cloud
from tt_viz.viz import RecordingObserver

CONTACT_MM = 1.0
"""The contact threshold of these sessions, mm."""


def tool_points(s: SyntheticSession, d: SceneDepth) -> np.ndarray:
    """The tool landmarks (tip first, then the shaft's) in 3D, (T, L, 3): on their pixels' rays
    at the tool's depth (the tip's depth, rising ``shaft_rise`` mm per pixel along the shaft)."""
    ann = s.annotation
    tool = np.concatenate([ann.indices("tool_tip"), ann.indices("tool_shaft")])
    xy = s.tracks.xy[:, tool]  # (T, L, 2)
    tip_z = d.tip_3d()[:, 2]
    along = np.linalg.norm(xy - s.tool_xy[:, None, :], axis=-1)
    z = tip_z[:, None] - d.config.shaft_rise * along
    return d.camera.back_project(xy, z)


def region_covariances(points: np.ndarray, labels: np.ndarray, n_regions: int) -> np.ndarray:
    """Each region's covariance of its finite points per frame, (T, R, 3, 3) (1/n, NaN where
    fewer than two points)."""
    T = points.shape[0]
    out = np.full((T, n_regions, 3, 3), np.nan)
    for t in range(T):
        for r in range(n_regions):
            p = points[t, labels == r]
            p = p[np.isfinite(p).all(axis=1)]
            if len(p) >= 2:
                out[t, r] = np.cov(p.T, bias=True)
    return out


def exact_session3d(
    s: SyntheticSession,
    *,
    budget: int = 1000,
    stride: int = 5,
    predicted: bool = True,
) -> tuple[Session3D, SceneDepth, Regions]:
    """The scene's Session3D from its exact truth: tissue landmarks on the plane (NaN where the
    tool hides them), tool landmarks at the tool's depth, region means and covariances of the
    visible tissue points, the 3D frame of those means, the tip's exact height as its distance,
    a cloud of ``budget`` points every ``stride``-th frame from the rendered frame and depth
    map, and (``predicted``) the true tip's surface point as the predicted contact."""
    d = scene_depth(s)
    regions = assign_regions(s.annotation)
    idx = regions.landmark_index
    tool = tool_points(s, d)
    ann = s.annotation
    tool_idx = np.concatenate([ann.indices("tool_tip"), ann.indices("tool_shaft")])
    landmarks = d.landmarks_3d()
    hidden = ~s.tracks.visible[:, idx]
    tissue = landmarks[:, idx]
    tissue[hidden] = np.nan
    landmarks[:, idx] = tissue
    landmarks[:, tool_idx] = tool
    means = region_means_3d(tissue, regions.labels, regions.n_regions)
    covs = region_covariances(tissue, regions.labels, regions.n_regions)
    clouds = []
    for k in range(0, s.n_frames, stride):
        rgb, mask = s.render(k)
        c = point_cloud(d.camera, d.depth(k, mask), rgb, mask, budget=budget)
        clouds.append((k, c))
    pos = np.concatenate([c.positions for _, c in clouds])
    col = np.concatenate([c.colors for _, c in clouds])
    frames = np.concatenate([np.full(c.n_points, k, np.int32) for k, c in clouds])
    pred = None
    if predicted:
        pred = np.stack([d.tissue_points(k, s.tool_xy[k]) for k in range(s.n_frames)])
    g = Session3D(
        camera=d.camera,
        landmarks=landmarks,
        region_means=means,
        region_covariances=covs,
        frame=tissue_frames_3d(means),
        tool=tool,
        tip=d.tip_3d(),
        distance=d.tip_height.copy(),
        contact_threshold=CONTACT_MM,
        cloud_positions=pos,
        cloud_colors=col,
        cloud_frames=frames,
        predicted_tip=pred,
    )
    return g, d, regions


class GeometryObserver(RecordingObserver):
    """tt-viz's recording observer, handed the 3D geometry of the sessions named in
    ``geometry`` as the pipeline's 3D stage hands it: after the tool stage
    (``geometry_ready``) and with the prediction (``SessionResult.geometry``)."""

    def __init__(self, rec: rr.RecordingStream, geometry: dict[str, Session3D], **kw) -> None:
        super().__init__(rec, **kw)
        self.geometry = geometry

    def tool_ready(self, session: SessionInput, demonstration: Demonstration) -> None:
        super().tool_ready(session, demonstration)
        if session.name in self.geometry:
            g = self.geometry[session.name]
            self.geometry_ready(session, dataclasses.replace(g, predicted_tip=None))

    def prediction_ready(self, result: SessionResult) -> None:
        g = self.geometry.get(result.name)
        super().prediction_ready(result if g is None else dataclasses.replace(result, geometry=g))
