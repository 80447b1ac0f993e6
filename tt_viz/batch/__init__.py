"""Many sessions as a Dask task graph (``tt-viz batch``): :func:`run_batch` on a LocalCluster or
a running scheduler; sessions from :func:`resolve_sources`. Dask is imported only when a batch
runs (the ``batch`` extra), the pipeline only with :func:`run_on` (:mod:`tt_viz.batch.graph`)."""

from tt_viz.batch.cluster import BatchError, BatchResult, connect, run_batch
from tt_viz.batch.sources import BatchOptions, SessionSpec, read_manifest, resolve_sources

__all__ = [
    "BatchError",
    "BatchOptions",
    "BatchResult",
    "SessionSpec",
    "connect",
    "read_manifest",
    "resolve_sources",
    "run_batch",
    "run_on",
]


def __getattr__(name: str) -> object:
    if name == "run_on":
        from tt_viz.batch import graph

        return getattr(graph, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
