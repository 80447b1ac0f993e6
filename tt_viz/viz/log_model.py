"""Logging the model: the TP-GMM in each task frame over (x, y, t) with its training samples and
GMR mean (static), and the model selection's scores over the number of components.

Model views draw t scaled to pixels (:data:`~tt_viz.viz.style.TIME_SCALE_PX`) beside positions
in pixels: :func:`model_space` maps (t, x, y) to view coordinates (x, y, s·t).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import rerun as rr

from tt_viz.learn.candidates import SelectionFailure, SelectionResult
from tt_viz.learn.estimator import ToolTissueModel
from tt_viz.model import gmr
from tt_viz.viz import paths, shapes
from tt_viz.viz.blueprint import Bounds
from tt_viz.viz.style import (
    COMPONENT_FILL_ALPHA,
    PREDICTED_COLOR,
    SESSION_COLORS,
    TIME_SCALE_PX,
    TOOL_ARROW_PX,
    region_color,
)
from tt_viz.viz.writer import Array, Writer

__all__ = [
    "log_component_directions",
    "log_components",
    "log_gmr_curve",
    "log_model",
    "log_selection",
    "log_training_data",
    "model_bounds",
    "model_space",
    "model_space_covariance",
]


def model_space(tz: Array) -> Array:
    """Model-view coordinates (x, y, s·t) of (..., 3) points given as (t, x, y)."""
    tz = np.asarray(tz, dtype=np.float64)
    return np.stack([tz[..., 1], tz[..., 2], TIME_SCALE_PX * tz[..., 0]], axis=-1)


def model_space_covariance(cov: Array) -> Array:
    """Covariances over (t, x, y), shape (..., 3, 3), in model-view coordinates (x, y, s·t)."""
    S = np.zeros((3, 3))
    S[0, 1] = S[1, 2] = 1.0
    S[2, 0] = TIME_SCALE_PX
    return S @ np.asarray(cov, dtype=np.float64) @ S.T


def model_bounds(model: ToolTissueModel) -> dict[str, Bounds]:
    """Per task frame, the corners of what its model view draws (training samples and component
    means, view coordinates (x, y, s·t)), for the view's eye."""
    tp = model.tpgmm_
    out: dict[str, Bounds] = {}
    for m, task_frame in enumerate(model.task_frames_):
        pts = [model_space(z[:, m, :3]) for z in model.training_samples_]
        pts.append(model_space(tp.means_[:, m, :3]))
        xyz = np.concatenate(pts)
        lo, hi = xyz.min(axis=0), xyz.max(axis=0)
        out[task_frame] = (
            (float(lo[0]), float(lo[1]), float(lo[2])),
            (float(hi[0]), float(hi[1]), float(hi[2])),
        )
    return out


def log_model(out: Writer, model: ToolTissueModel) -> tuple[str, ...]:
    """Per task frame: components over (x, y, t·s), their directions, the training samples and
    the GMR mean (static). Returns the task frames, in the model's order."""
    tp = model.tpgmm_
    task_frames = tuple(model.task_frames_)
    local = model.training_samples_  # per demonstration, (n, P, 5): what EM ran on
    for m, task_frame in enumerate(task_frames):
        out.static(paths.model(task_frame), rr.ViewCoordinates.RDF)
        mu, cov = tp.means_[:, m], tp.covariances_[:, m]  # (K, 5), (K, 5, 5): t, x, y, c, s
        log_components(out, task_frame, tp.weights_, mu, cov)
        log_component_directions(out, task_frame, mu)
        log_training_data(out, task_frame, [z[:, m, :3] for z in local])
        log_gmr_curve(out, task_frame, tp.weights_, mu, cov)
    return task_frames


def log_components(out: Writer, task_frame: str, weights: Array, mu: Array, cov: Array) -> None:
    """The components' (t, x, y) marginals as 1σ ellipsoids, t scaled to pixels: a faint fill
    in the component's colour and its major circles, so the samples inside still show."""
    half, quat = shapes.ellipsoids(model_space_covariance(cov[:, :3, :3]))
    K = weights.shape[0]
    out.static(
        paths.model_part(task_frame, "components"),
        rr.Ellipsoids3D(
            centers=model_space(mu[:, :3]),
            half_sizes=half,
            quaternions=quat,
            colors=[(*region_color(j), COMPONENT_FILL_ALPHA) for j in range(K)],
            line_radii=[1.0],
            labels=[f"component {j} (w={w:.2f})" for j, w in enumerate(weights)],
            show_labels=False,
            fill_mode=rr.components.FillMode.TransparentFillMajorWireframe,
        ),
    )


def log_component_directions(out: Writer, task_frame: str, mu: Array) -> None:
    """Each component's mean tool direction (cos, sin) as an arrow from its centre."""
    K = mu.shape[0]
    out.static(
        paths.model_part(task_frame, "orientation"),
        rr.Arrows3D(
            origins=model_space(mu[:, :3]),
            vectors=TOOL_ARROW_PX * np.column_stack([mu[:, 3], mu[:, 4], np.zeros(K)]),
            colors=[region_color(j) for j in range(K)],
            radii=[1.5],
        ),
    )


def log_training_data(out: Writer, task_frame: str, per_demo: Sequence[Array]) -> None:
    """The training samples (t, x, y) in the task frame, one colour per demonstration."""
    pts = [model_space(z) for z in per_demo]
    colors = np.concatenate(
        [np.tile(SESSION_COLORS[i % len(SESSION_COLORS)], (len(p), 1)) for i, p in enumerate(pts)]
    ).astype(np.uint8)
    out.static(
        paths.model_part(task_frame, "data"),
        rr.Points3D(np.concatenate(pts), colors=colors, radii=[1.5]),
    )


def log_gmr_curve(out: Writer, task_frame: str, weights: Array, mu: Array, cov: Array) -> None:
    """GMR of (x, y) on t in the task frame itself, over t in [0, 1] (101 points)."""
    t_grid = np.linspace(0.0, 1.0, 101)
    mean, _, _ = gmr(weights, mu, cov, t_grid, in_idx=(0,), out_idx=(1, 2))
    curve = model_space(np.column_stack([t_grid, mean]))
    out.static(
        paths.model_part(task_frame, "gmr"),
        rr.LineStrips3D([curve], colors=[PREDICTED_COLOR], radii=[2.0]),
    )


def log_selection(out: Writer, selection: SelectionResult | SelectionFailure) -> None:
    """Held-out log-likelihood and BIC over the components, one series per regularisation
    level (the chosen frames) and per task-frame set compared (on the ``n_components`` timeline)."""
    groups: dict[str, list[tuple[int, float, float | None]]] = {}
    for sc in selection.scores:
        c = sc.candidate
        key = f"reg_{c.reg_covar:.0e}" if sc.stage == 2 else f"frames/{c.frames_label}"
        groups.setdefault(key, []).append((c.n_components, sc.heldout_ll, sc.bic))
    for j, (key, rows) in enumerate(groups.items()):
        rows.sort()
        K = np.array([r[0] for r in rows], dtype=np.int64)
        for score, col in (("heldout_ll", 1), ("bic", 2)):
            v = np.array([np.nan if r[col] is None else r[col] for r in rows], dtype=float)
            v[~np.isfinite(v)] = np.nan
            entity = paths.selection_plot(score, key)
            out.static(
                entity,
                rr.SeriesLines(colors=[region_color(j)], names=[key], widths=[1.5]),
            )
            out.rec.send_columns(
                entity,
                indexes=[rr.TimeColumn("n_components", sequence=K)],
                columns=rr.Scalars.columns(scalars=v),
            )
