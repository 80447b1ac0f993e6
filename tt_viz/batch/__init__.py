"""Many sessions as a Dask task graph (``tt-viz batch``): :func:`run_batch` on a LocalCluster or
a running scheduler; sessions from :func:`resolve_sources`. Dask is imported only when a batch
runs (the ``batch`` extra)."""

from tt_viz.batch.graph import BatchError, BatchResult, connect, run_batch, run_on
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
