"""``python -m tt_viz``: the ``tt-viz`` command line."""

from tt_viz.cli import main

__all__: list[str] = []


main(prog_name="tt-viz")
