"""``tt-viz annotate``: a page on 127.0.0.1 where the expert places and labels the landmarks.

- :mod:`~tt_viz.annotate.workspace`: the session's frames and masks, ``landmarks.json`` checked
  by ``tt-viz run``'s own code, saved atomically with a backup, and tracked ahead for a preview.
- :mod:`~tt_viz.annotate.server`: the standard library's HTTP server serving the page (plain
  HTML, CSS and JavaScript in ``static/``) and its JSON API, refusing foreign hosts and origins.
"""

from tt_viz.annotate.server import MAX_BODY, AnnotationServer, running, serve
from tt_viz.annotate.workspace import (
    Workspace,
    check_document,
    load_existing,
    open_workspace,
    preview_tracks,
    save_document,
)

__all__ = [
    "MAX_BODY",
    "AnnotationServer",
    "Workspace",
    "check_document",
    "load_existing",
    "open_workspace",
    "preview_tracks",
    "running",
    "save_document",
    "serve",
]
