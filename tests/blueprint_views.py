"""The views of a rerun blueprint, for the tests that read a layout."""

from __future__ import annotations


def views(container) -> list[tuple[str, str, tuple[str, ...]]]:
    """(kind, origin, contents) of every view under a blueprint container, in order."""
    out = []
    for c in container.contents:
        if hasattr(c, "class_identifier"):
            contents = (c.contents,) if isinstance(c.contents, str) else tuple(c.contents)
            out.append((c.class_identifier, str(c.origin), contents))
        else:
            out += views(c)
    return out
