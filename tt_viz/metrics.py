"""metrics.json of a run: the errors per split and session, what each session's tracking and
tissue frame looked like, the model's settings, the extrapolation, online errors and the
selection's table (assembled from the pipeline's results)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from tt_viz.io.tracks import Tracks
from tt_viz.learn.candidates import SelectionFailure, SelectionResult
from tt_viz.learn.estimator import ToolTissueModel
from tt_viz.learn.evaluate import summarise
from tt_viz.learn.online import OnlinePredictor
from tt_viz.records import SessionResult, Settings
from tt_viz.tissue.frames import frame_conditioning_summary
from tt_viz.tissue.lift import UNIT, contact_error
from tt_viz.tissue.regions import RegionGaussians, Regions, frame_ranges

__all__ = [
    "contact_summary",
    "model_settings",
    "online_summary",
    "run_metrics",
    "tracking_summary",
]


def tracking_summary(
    tracks: Tracks,
    regions: Regions,
    gaussians: RegionGaussians,
    tool_seen: NDArray[np.bool_] | None = None,
) -> dict[str, object]:
    """How much of the session was seen: visible fractions, and per region the frames whose
    Gaussian was carried from another frame (too few visible points): their count and inclusive
    ``[start, end]`` ranges; regions never reliable in the session are listed apart. With
    ``tool_seen`` (T,), the share of frames with a tool pose and the ranges without one."""
    vis = tracks.visible
    tissue = regions.landmark_index
    tool = np.setdiff1d(np.arange(vis.shape[1]), tissue)
    g = gaussians
    carried = (~g.valid).sum(axis=0)
    names = regions.names
    seen: dict[str, object] = {}
    if tool_seen is not None:
        seen["tool_seen"] = float(tool_seen.mean())
        seen["tool_unseen_ranges"] = frame_ranges(~tool_seen).tolist()
    return {
        "tissue_visible": float(vis[:, tissue].mean()),
        "tool_visible": float(vis[:, tool].mean()) if tool.size else None,
        **seen,
        "tissue_confidence": float(tracks.effective_confidence[:, tissue].mean()),
        "region_frames_carried": {name: int(n) for name, n in zip(names, carried, strict=True)},
        "region_carried_ranges": {
            name: frame_ranges(~g.valid[:, j]).tolist() for j, name in enumerate(names)
        },
        "region_min_visible": {name: int(n) for name, n in zip(names, g.min_visible, strict=True)},
        "regions_never_valid": [name for name, v in zip(names, g.never_valid, strict=True) if v],
    }


def model_settings(model: ToolTissueModel) -> dict[str, object]:
    """The model's parameters as metrics.json's ``model`` block holds them: the task frames as a
    list under the file's key ``frames``."""
    params = model.get_params()
    return {"frames": list(params.pop("task_frames")), **params}


def online_summary(
    results: Sequence[SessionResult],
    offline: dict[str, dict[str, float | int | None]],
    predictor: OnlinePredictor,
) -> dict[str, object]:
    """Metrics ``online``: the predictor's settings and, per horizon (key ``str(K)``), the errors
    per split as :func:`~tt_viz.learn.evaluate.summarise` gives them plus ``frames_fallback``
    (frames predicted offline: too few poses seen), and ``offline_over_online``: the offline over
    the online mean position error per split (None where either is missing)."""
    horizons = sorted({k for r in results for k in r.online})
    params = predictor.get_params()
    params["rate_bounds"] = list(params["rate_bounds"])
    out: dict[str, object] = {"settings": params, "horizons": {}}
    per: dict[str, object] = {}
    for k in horizons:
        s = summarise({r.name: r.online[k][1] for r in results})
        for split, want in (("train", False), ("test", True)):
            s[split]["frames_fallback"] = int(
                sum(int((r.online[k][0].fallback & (r.test == want)).sum()) for r in results)
            )
        s.pop("position_ratio", None)
        s["test"].pop("position_ratio", None)
        ratio: dict[str, float | None] = {}
        for split in ("train", "test"):
            off, on = offline[split]["position_px"], s[split]["position_px"]
            ratio[split] = float(off / on) if off is not None and on else None
        per[str(k)] = {**s, "offline_over_online": ratio}
    out["horizons"] = per
    return out


def _extrapolated(r: SessionResult) -> list[list[int]]:
    """Inclusive ``[start, end]`` frame ranges where the prediction extrapolated in time."""
    ext = r.prediction.extrapolated
    return [] if ext is None else frame_ranges(ext).tolist()


def _stats(v: NDArray[np.float64]) -> dict[str, float | None]:
    f = v[np.isfinite(v)]
    if not f.size:
        return {"min": None, "median": None, "max": None}
    return {"min": float(f.min()), "median": float(np.median(f)), "max": float(f.max())}


def contact_summary(result: SessionResult) -> dict[str, object]:
    """``metrics.json``'s ``sessions/<s>/contact`` block, as ``{"contact": {...}}`` (``{}``
    for a session without geometry): unit, threshold, the frames with a distance and its
    min / median / max, the contact frames (count and inclusive ranges), the share of visible
    tissue landmarks lifted, and the predicted contact's error (mean and median, mm, over the
    train / test frames scored where both points are known)."""
    g = result.geometry
    if g is None:
        return {}
    contact = g.contact
    err = contact_error(g)
    scored = result.errors.scored & np.isfinite(err)
    prediction: dict[str, object] = {}
    for split, mask in (("train", scored & ~result.test), ("test", scored & result.test)):
        e = err[mask]
        prediction[split] = {
            "mean": float(e.mean()) if e.size else None,
            "median": float(np.median(e)) if e.size else None,
            "frames": int(e.size),
        }
    idx = result.regions.landmark_index
    visible = result.tracks.visible[:, idx]
    lifted = np.isfinite(g.landmarks[:, idx]).all(axis=-1)[visible]
    return {
        "contact": {
            "unit": UNIT,
            "threshold": g.contact_threshold,
            "frames_measured": int(np.isfinite(g.distance).sum()),
            "distance": _stats(g.distance),
            "contact_frames": int(contact.sum()),
            "contact_ranges": frame_ranges(contact).tolist(),
            "landmarks_lifted": float(lifted.mean()) if lifted.size else None,
            "predicted_contact_error": prediction,
        }
    }


def run_metrics(
    results: Sequence[SessionResult],
    model: ToolTissueModel,
    settings: Settings,
    *,
    online: OnlinePredictor | None = None,
    selection: SelectionResult | SelectionFailure | None = None,
) -> dict[str, object]:
    """metrics.json of a run: the errors over ``results`` (in their order), per session, the
    model, the extrapolation, the settings, online errors and the selection's table."""
    summary = summarise({r.name: r.errors for r in results})
    metrics: dict[str, object] = {
        **summary,
        "sessions": {
            r.name: {
                "held_out": r.held_out,
                "frames": int(r.test.size),
                "test_frames": int(r.test.sum()),
                **{
                    f"{split}_{key}": (float(v[mask].mean()) if mask.any() else None)
                    for split, mask in (
                        ("train", ~r.test & r.errors.scored),
                        ("test", r.test & r.errors.scored),
                    )
                    for key, v in (
                        ("position_px", r.errors.position_px),
                        ("angle_deg", r.errors.angle_deg),
                    )
                },
                **{
                    f"{split}_frames_{what}": int((mask & (r.errors.scored == want)).sum())
                    for split, mask in (("train", ~r.test), ("test", r.test))
                    for what, want in (("scored", True), ("unseen", False))
                },
                "extrapolated_frames": _extrapolated(r),
                "tracking": tracking_summary(
                    r.tracks, r.regions, r.gaussians, r.demonstration.tool_visible
                ),
                "frame_conditioning": frame_conditioning_summary(r.tissue_frames),
                **contact_summary(r),
            }
            for r in results
        },
        "model": {
            **model_settings(model),
            "n_iter": int(model.tpgmm_.n_iter_),
            "converged": bool(model.tpgmm_.converged_),
            "training_frames": model.n_training_frames_,
            "training_frames_unseen": model.n_unseen_frames_,
        },
        "extrapolation": {
            "rule": model.extrapolation,
            "training_time_range": list(model.time_range_),
            "frames": {
                split: int(
                    sum(int((r.prediction.extrapolated & (r.test == want)).sum()) for r in results)
                )
                for split, want in (("train", False), ("test", True))
            },
        },
        "settings": {
            "test_frames": settings.test_frames,
            "n_clusters": settings.n_clusters,
            "min_region_points": settings.min_region_points,
            "process_noise_px2": settings.process_noise_px2,
            "regions": list(results[0].regions.names),
            "seed": settings.seed,
            "sessions": [r.name for r in results],
        },
    }
    if online is not None:
        metrics["online"] = online_summary(results, summary, online)
    if selection is not None:
        metrics["model_selection"] = selection.to_dict()
    return metrics
