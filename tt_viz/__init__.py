"""tt-viz: learn and inspect tool-tissue interaction from surgical video.

The library is a set of pure stages (``frames``, ``model``, ``evaluate``, ...) that take arrays
in and give arrays out; ``tt_viz.viz`` is the only part that talks to rerun and ``tt_viz.cli``
the only part that reads the command line.
"""

__version__ = "0.1.0"
