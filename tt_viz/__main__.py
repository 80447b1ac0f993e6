"""``python -m tt_viz``: the ``tt-viz`` command line."""

from tt_viz.cli import main

main(prog_name="tt-viz")
