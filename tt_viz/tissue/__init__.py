"""The tissue: everything computed from the tracked tissue landmarks, below the model.

- :mod:`~tt_viz.tissue.regions`: the landmarks grouped into regions and each region's Gaussian
  per frame;
- :mod:`~tt_viz.tissue.layout`: the regions' layout over frames and sessions (generalised
  Procrustes) and each frame's similarity alignment to it;
- :mod:`~tt_viz.tissue.frames`: the tissue reference frame (its axes from the layout), the paper's
  PCA frame, poses relative to the frame;
- :mod:`~tt_viz.tissue.surface`: the tissue surface from depth (clouds, lifted points, the tool
  tip's distance, contact);
- :mod:`~tt_viz.tissue.frame3d`: the 3D tissue frame;
- :mod:`~tt_viz.tissue.session3d`: a session in 3D camera space;
- :mod:`~tt_viz.tissue.lift`: a session with depth lifted to its :class:`Session3D` in one pass.

Nothing here imports the model, the pipeline's records or the logging layer.
"""

__all__: list[str] = []
