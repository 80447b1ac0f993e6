"""The benchmarks' own modules for the tests: ``benchmarks/`` is no package, so a module of it is
loaded from its path and registered under its name, with ``benchmarks/`` on the path while it
runs, so that it imports its siblings (``accuracy_tables``) by name as it does when run from its
folder."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"

__all__ = ["BENCHMARKS", "load_benchmark"]


def load_benchmark(name: str) -> ModuleType:
    """``benchmarks/<name>.py``, imported once (``sys.modules[name]``)."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    sys.path.insert(0, str(BENCHMARKS))
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
    finally:
        sys.path.remove(str(BENCHMARKS))
    return module
