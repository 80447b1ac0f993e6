"""The scikit-learn conventions every estimator of tt-viz keeps.

- Before ``fit``, every predict/score-like method raises scikit-learn's ``NotFittedError``.
- ``__init__`` stores the parameters as given (so that ``sklearn.base.clone`` works and keeps
  them); ``fit`` checks them against ``_parameter_constraints``.
- scikit-learn's private ``sklearn.utils._param_validation`` is imported by one module of ours,
  ``tt_viz.model._validation``, and nowhere else.
"""

from __future__ import annotations

import ast
import importlib
from numbers import Integral
from pathlib import Path

import numpy as np
import pytest
from benchmark_modules import load_benchmark
from sklearn.base import BaseEstimator, clone
from sklearn.exceptions import NotFittedError

from tt_viz.learn.estimator import Demonstration, ToolTissueModel
from tt_viz.learn.online import OnlinePredictor
from tt_viz.learn.reference import PlainReferenceModel
from tt_viz.learn.selection import ModelSelection
from tt_viz.model import TPGMM, _validation
from tt_viz.model._validation import Interval, InvalidParameterError, StrOptions
from tt_viz.tissue.frames import tissue_frames

SelectedModel = load_benchmark("accuracy_tables").SelectedModel  # the benchmarks' own
ROOT = Path(__file__).resolve().parents[1]
PRIVATE = "sklearn.utils._param_validation"


def _demo(T: int = 40) -> Demonstration:
    """Two regions and a tool moving past them (only read by the checks here, never fitted on
    by the not-fitted ones)."""
    k = np.arange(T)
    t = k / (T - 1)
    means = np.stack(
        [np.column_stack([100 + 5 * t, 200 + 3 * t]), np.column_stack([300 - 4 * t, 210 + t])],
        axis=1,
    )
    tool = np.column_stack([150 + 100 * t, 100 + 50 * np.sin(3 * t)])
    return Demonstration("d", k, t, tool, 0.3 * t, tissue_frames(means), region_means=means)


# ------------------------------------------------------------------ the private module


def _imports_private(path: Path) -> bool:
    """Whether the file imports ``sklearn.utils._param_validation`` in any spelling."""
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import) and any(a.name == PRIVATE for a in node.names):
            return True
        if isinstance(node, ast.ImportFrom) and node.module is not None:
            if node.module == PRIVATE:
                return True
            if node.module == "sklearn.utils" and any(
                a.name == "_param_validation" for a in node.names
            ):
                return True
    return False


def test_only_our_validation_module_imports_sklearns_private_one():
    files = [
        p
        for folder in ("tt_viz", "tests", "benchmarks", "examples", "scripts")
        for p in sorted((ROOT / folder).rglob("*.py"))
    ]
    assert len(files) > 50  # the walk found the project
    importers = {p.relative_to(ROOT).as_posix() for p in files if _imports_private(p)}
    ours = Path(_validation.__file__).resolve().relative_to(ROOT).as_posix()
    assert ours.startswith("tt_viz/") and importers == {ours}


def test_the_reexports_are_sklearns_and_behave():
    private = importlib.import_module(PRIVATE)  # (not an import statement: the scan skips it)
    assert (Interval, StrOptions, InvalidParameterError) == (
        private.Interval,
        private.StrOptions,
        private.InvalidParameterError,
    )
    assert issubclass(InvalidParameterError, ValueError)

    class Toy(BaseEstimator):
        _parameter_constraints = {  # noqa: RUF012  (scikit-learn's convention)
            "k": [Interval(Integral, 1, None, closed="left")],
            "mode": [StrOptions({"a", "b"})],
        }

        def __init__(self, k: int = 1, mode: str = "a") -> None:
            self.k = k
            self.mode = mode

        def fit(self) -> Toy:
            self._validate_params()
            return self

    assert Toy(3, "b").fit().k == 3
    with pytest.raises(InvalidParameterError, match=r"The 'k' parameter of Toy must be"):
        Toy(0).fit()
    with pytest.raises(InvalidParameterError, match=r"The 'mode' parameter of Toy must be"):
        Toy(mode="c").fit()


# ------------------------------------------------------------------ not fitted


_NOT_FITTED = {
    "ToolTissueModel.predict": lambda d: ToolTissueModel().predict(d),
    "SelectedModel.predict": lambda d: SelectedModel().predict(d),
    "PlainReferenceModel.predict": lambda d: PlainReferenceModel().predict(d),
    "OnlinePredictor.predict": lambda d: OnlinePredictor().predict(d, 5),
    "OnlinePredictor.predict_phase": lambda d: OnlinePredictor().predict_phase(d, 5),
    "OnlinePredictor.observed_phase": lambda d: OnlinePredictor().observed_phase(d),
    "TPGMM.score": lambda d: TPGMM(2).score(np.zeros((3, 1, 5))),
    "TPGMM.predict_proba": lambda d: TPGMM(2).predict_proba(np.zeros((3, 1, 5))),
    "TPGMM.predict": lambda d: TPGMM(2).predict(
        d.t[:, None], np.eye(5)[None, None].repeat(len(d), 0), np.zeros((len(d), 1, 5))
    ),
}


@pytest.mark.parametrize("call", sorted(_NOT_FITTED))
def test_every_estimator_raises_not_fitted_before_fit(call):
    name = call.split(".")[0]
    with pytest.raises(NotFittedError, match=rf"This {name} instance is not fitted yet"):
        _NOT_FITTED[call](_demo())


def test_the_online_predictor_refuses_an_unfitted_model_as_not_fitted():
    with pytest.raises(NotFittedError, match="OnlinePredictor needs a fitted ToolTissueModel"):
        OnlinePredictor().fit(ToolTissueModel())


# ------------------------------------------------------------------ parameters


def test_model_selection_stores_its_parameters_as_given_and_clones():
    rules, inits, ks = ["velocity", "gmr"], ["quantile", "kmeans"], [3, 4]
    sel = ModelSelection(ks, extrapolation=rules, init=inits)
    assert sel.extrapolation is rules and sel.init is inits and sel.n_components is ks
    copy = clone(sel)
    assert copy.extrapolation == rules and isinstance(copy.extrapolation, list)
    assert copy.get_params() == sel.get_params()
    assert clone(SelectedModel(sel)).selection.get_params()["extrapolation"] == rules


@pytest.mark.parametrize(
    ("params", "name"),
    [
        ({"n_blocks": 0}, "n_blocks"),
        ({"time_folds": "random"}, "time_folds"),
        ({"tie_tolerance": -0.1}, "tie_tolerance"),
        ({"tie_se": -1.0}, "tie_se"),
        ({"extrapolation": "velocity"}, "extrapolation"),  # a string, not a sequence of rules
        ({"model_params": [("init", "time")]}, "model_params"),
        ({"preferred": "tissue"}, "preferred"),
        ({"plain": "yes"}, "plain"),
    ],
)
def test_model_selection_checks_its_parameters_at_fit(params, name):
    sel = ModelSelection(**params)  # construction checks nothing
    with pytest.raises(InvalidParameterError, match=rf"'{name}' parameter of ModelSelection"):
        sel.fit([_demo()])


@pytest.mark.parametrize(("name", "bad"), [("extrapolation", "linear"), ("init", "random")])
def test_model_selection_refuses_an_unknown_rule_or_initialisation(name, bad):
    sel = ModelSelection(**{name: ["velocity" if name == "extrapolation" else "quantile", bad]})
    with pytest.raises(ValueError, match=rf"ModelSelection: {name} must be among .*'{bad}'"):
        sel.fit([_demo()])


def test_the_other_estimators_check_their_parameters_at_fit():
    demo = _demo()
    with pytest.raises(InvalidParameterError, match="'n_components' parameter of PlainReference"):
        PlainReferenceModel(0).fit([demo])
    with pytest.raises(InvalidParameterError, match="'reg_covar' parameter of PlainReference"):
        PlainReferenceModel(reg_covar=-1.0).fit([demo])
    with pytest.raises(InvalidParameterError, match="'selection' parameter of SelectedModel"):
        SelectedModel(selection="grid").fit([demo])
