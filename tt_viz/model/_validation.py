"""scikit-learn's parameter-validation helpers, behind one module of ours.

The estimators (:class:`~tt_viz.learn.estimator.ToolTissueModel`,
:class:`~tt_viz.learn.selection.ModelSelection`, :class:`~tt_viz.learn.online.OnlinePredictor`,
:class:`~tt_viz.model.TPGMM`, ...) declare ``_parameter_constraints`` and check them at ``fit``
with ``BaseEstimator._validate_params``. The constraint objects live in scikit-learn's private
``sklearn.utils._param_validation``, which its maintainers may change without warning; this is
the only module of tt-viz that imports it, so that a change there is a change here alone
(``tests/test_estimators.py`` keeps it so).

- :class:`Interval`: a numeric range, e.g. ``Interval(Integral, 1, None, closed="left")``;
- :class:`StrOptions`: a set of allowed strings;
- :class:`InvalidParameterError`: what a violated constraint raises (a ``ValueError`` and a
  ``TypeError``), its message naming the parameter and the estimator.
"""

from sklearn.utils._param_validation import Interval, InvalidParameterError, StrOptions

__all__ = ["Interval", "InvalidParameterError", "StrOptions"]
