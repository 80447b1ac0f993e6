"""The ``rerun`` viewer binary shipped in the rerun-sdk wheel (used to verify, replay, spawn).

The ``rerun`` script on a venv's PATH is a Python wrapper around it: callers start the binary
itself, so stopping it stops the viewer.
"""

from __future__ import annotations

import importlib.util
import shutil
import sys
from pathlib import Path

__all__ = [
    "rerun_binary",
    "rerun_binary_or_none",
]


def rerun_binary() -> Path:
    """The viewer binary of the installed rerun-sdk (``rerun_cli/rerun``), else ``rerun`` on PATH.

    Raises
    ------
    FileNotFoundError
        If neither exists.
    """
    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin is not None:
        exe = Path(spec.origin).parent / (
            "rerun.exe" if sys.platform.startswith("win") else "rerun"
        )
        if exe.is_file():
            return exe
    found = shutil.which("rerun")
    if found is None:
        raise FileNotFoundError("the rerun viewer binary was not found (is rerun-sdk installed?)")
    return Path(found)


def rerun_binary_or_none() -> str | None:
    """:func:`rerun_binary` as a string, or None when there is none (rerun then looks itself)."""
    try:
        return str(rerun_binary())
    except FileNotFoundError:
        return None
