"""What each command does once the command line's options are read (click-free; :mod:`tt_viz.cli`
parses the options and calls these):

- :mod:`~tt_viz.commands.run`: ``tt-viz run`` and ``tt-viz demo`` (the pipeline with progress
  bars and a recording, the run's files written all at once), with the terminal's bars and status
  lines in :mod:`~tt_viz.commands.progress`;
- :mod:`~tt_viz.commands.track`: ``tt-viz track`` (the tissue stages of one session);
- :mod:`~tt_viz.commands.batch`: ``tt-viz batch`` (the sessions on Dask, :mod:`tt_viz.batch`);
- :mod:`~tt_viz.commands.import_tracks`: ``tt-viz import-tracks``;
- :mod:`~tt_viz.commands.score_tracks`: ``tt-viz score-tracks``;
- :mod:`~tt_viz.commands.compare`: ``tt-viz compare``.
"""

__all__: list[str] = []
