"""The public API at ``tt_viz``: what ``__all__`` names, each loaded from its one home on first
use, so that importing the package (and the command line) stays light."""

from __future__ import annotations

import importlib
import inspect
import subprocess
import sys

import pytest

import tt_viz

HEAVY = ("sklearn", "scipy", "rerun", "cv2", "torch", "dask")
"""What ``import tt_viz`` and the command line's import must not load (seconds each)."""


def test_all_is_the_public_api_and_each_name_comes_from_its_home():
    assert tt_viz.__all__ == sorted(tt_viz.__all__)
    assert set(tt_viz.__all__) == set(tt_viz._HOMES)
    for name in tt_viz.__all__:
        home = importlib.import_module(tt_viz._HOMES[name])
        obj = getattr(tt_viz, name)
        assert obj is getattr(home, name), name
        assert name in home.__all__, f"{name} is not in {home.__name__}.__all__"
        if inspect.isclass(obj) or inspect.isfunction(obj):
            assert obj.__module__ == home.__name__, f"{name} is defined in {obj.__module__}"
    assert set(tt_viz.__all__) <= set(dir(tt_viz))


def test_the_api_holds_what_the_issue_asks_for():
    wanted = {
        "ToolTissueModel",
        "ModelSelection",
        "OnlinePredictor",
        "Demonstration",
        "SessionInput",
        "run_pipeline",
        "LKTracker",
        "TorchPointTracker",
        "PointTracker",
    }
    assert wanted <= set(tt_viz.__all__)


def test_an_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no_such_name"):
        getattr(tt_viz, "no_such_name")  # noqa: B009


def test_importing_the_package_and_the_command_line_stays_light():
    code = (
        f"import sys, tt_viz, tt_viz.cli; print(' '.join(m for m in {HEAVY!r} if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == [], f"import tt_viz.cli loaded {out.stdout.split()}"
