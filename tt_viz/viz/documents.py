"""The recording's text documents: what is where (``run/readme``), the run (``run/summary``) and
its metrics as JSON (``run/metrics``).
"""

from __future__ import annotations

import rerun as rr

from tt_viz.pipeline import RunResult
from tt_viz.report import metrics_json, summary_markdown
from tt_viz.viz import paths
from tt_viz.viz.style import TIME_SCALE_PX, TRAIL_FRAMES
from tt_viz.viz.writer import Writer


def readme_markdown() -> str:
    """The static description of the recording: what is where, units, timelines."""
    return f"""# tt-viz recording

Tool–tissue interaction learned with a time-conditioned TP-GMM over the tool's SE(2) pose in a
PCA tissue reference frame. Every stage of the pipeline is logged here.

**Timelines**: `frame` is the frame number k; `t` is normalised time k / (T − 1) in
**per-mille** (0 … 1000), so sessions of different lengths line up on `t`.

**Coordinates**: image pixels, x to the right, y down. Angles are in degrees in the plots.

- `sessions/<s>/video`: the video (H.264) with overlays: tracked landmarks coloured by the
  tracker's confidence (red 0, yellow 0.5, green 1), hidden ones drawn hollow at their estimated
  positions (`landmarks/lost`), with {TRAIL_FRAMES}-frame trails; each region's Gaussian as its
  1σ and 2σ ellipses and mean, grey where too few of its points are visible and the last
  Gaussian is carried (its covariance growing); the PCA reference frame (e1 red, e2 green, each
  scaled by the spread of the region means along it); the tool pose, observed (yellow) and
  predicted by GMR (blue, with its 1σ / 2σ position ellipses and each task frame's own
  prediction); with `--horizon K`, the online prediction K frames ahead
  (`tool/predicted_online/h<K>`, from the tool poses seen up to K frames before, with its
  ellipses).
- `sessions/<s>/tissue_frame`: 3D transform hierarchy image → tissue reference frame (scaled as
  the model's, with `--scale`) → tool (observed `tool`, where it was seen; predicted
  `tool_predicted`): the poses under it are the model's own local samples.
- `model/<frame>`: the TP-GMM components (1σ ellipsoids) in each task frame over (x, y, t), with
  the training samples and the GMR mean. **t is scaled to {TIME_SCALE_PX:g} px** (t = 1 is drawn
  {TIME_SCALE_PX:g} px deep) so it is visible beside positions in pixels; the arrows are the
  components' mean tool directions.
- `plots/<s>`: x, y and angle over time: observed, GMR mean and ±2σ; per-frame position and angle
  errors, train and test frames as separate series; per region (`plots/<s>/regions/<r>`) its
  visible landmarks and `reliable` (1 where its Gaussian is valid, 0 where carried);
  `plots/<s>/frame/conditioning`: how well the region means define PCA axes, 0 (isotropic: the
  frame carries its orientation with the regions' rotation) to 1 (collinear), with its
  `threshold`.
- `run/summary`: sessions, settings and metrics; `run/metrics`: the same metrics as JSON.
"""


def log_readme(out: Writer) -> None:
    """The static description of the recording (:func:`readme_markdown`)."""
    out.static(paths.README, rr.TextDocument(readme_markdown(), media_type="text/markdown"))


def log_run(out: Writer, result: RunResult) -> None:
    """The run summary (markdown) and the metrics (JSON)."""
    out.static(paths.SUMMARY, rr.TextDocument(summary_markdown(result), media_type="text/markdown"))
    out.static(
        paths.METRICS,
        rr.TextDocument(metrics_json(result.metrics), media_type="application/json"),
    )
