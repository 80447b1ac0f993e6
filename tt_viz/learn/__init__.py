"""Learning the tool's pose in the tissue: the estimator and what chooses, scores and extends it.

- :mod:`~tt_viz.learn.task_frames`: the task frames' names and the tissue's scale;
- :mod:`~tt_viz.learn.estimator`: :class:`Demonstration` (the model's inputs),
  :class:`ToolTissueModel` (the time-conditioned TP-GMM, fit on demonstrations, predict new
  ones) and :class:`PosePrediction`;
- :mod:`~tt_viz.learn.selection`: :class:`ModelSelection`, its grid and table in
  :mod:`~tt_viz.learn.candidates`, its cross-validation folds in :mod:`~tt_viz.learn.folds`;
- :mod:`~tt_viz.learn.choices`: the model and selection for a user's choices (what ``tt-viz
  run`` fits);
- :mod:`~tt_viz.learn.online`: :class:`OnlinePredictor`, K frames ahead from the session's phase;
- :mod:`~tt_viz.learn.evaluate`: errors and the paper's split;
- :mod:`~tt_viz.learn.reference`: the plain scikit-learn GMM + GMR reference.

Below the pipeline and its records; nothing here imports them, the logging layer or the CLI.
"""

__all__: list[str] = []
