"""The model and its selection from a user's choices: what ``tt-viz run`` (and ``tt-viz batch``)
fit for the options given, for the library too.

``model_and_selection(None, None, None, select=True)`` is what ``tt-viz run`` fits without
options: a :class:`~tt_viz.learn.selection.ModelSelection` that chooses the components, the
regularisation and the task frames on the training demonstrations and averages the chosen model
with the task-frame sets that score within its window; :func:`tt_viz.pipeline.fit_model` (and
:func:`tt_viz.pipeline.run_pipeline` with ``selection=``) runs it and sets its choice on the
model before the fit.
"""

from __future__ import annotations

from tt_viz.io.errors import InputError
from tt_viz.learn.estimator import ToolTissueModel
from tt_viz.learn.selection import ModelSelection

__all__ = ["averaging", "model_and_selection"]


def averaging(average: float | None, no_average: bool, select: bool) -> dict[str, object]:
    """The :class:`ModelSelection` keyword for the user's ``--average W`` / ``--no-average``
    (empty: the selection's default window).

    Raises
    ------
    InputError
        Both given, or ``--average`` without model selection.
    """
    if average is not None and no_average:
        raise InputError("--average W and --no-average: give one")
    if average is not None and not select:
        raise InputError("--average needs model selection (drop --no-select)")
    if no_average:
        return {"average": None}
    return {} if average is None else {"average": average}


def model_and_selection(
    n_components: int | None,
    task_frames: tuple[str, ...] | None,
    scale: bool | None,
    select: bool,
    average: float | None = None,
    no_average: bool = False,
) -> tuple[ToolTissueModel, ModelSelection | None]:
    """The model, and the selection that sets what the user did not fix (None: no selection).

    ``n_components``, ``task_frames`` and ``scale`` are the user's choices, None where left to
    the selection (or, with ``select`` False, to the defaults: 8 components, the tissue frame,
    no scale). ``average``: the selection's Occam's window (None: its default,
    :data:`~tt_viz.learn.selection.AVERAGE_WINDOW`); ``no_average``: the chosen model alone.

    Raises
    ------
    InputError
        ``average`` without ``select``, or with ``no_average``.
    """
    model = ToolTissueModel(
        n_components=n_components if n_components is not None else 8,
        task_frames=task_frames if task_frames is not None else ("tissue",),
        scale=bool(scale),
    )
    grid: dict[str, object] = averaging(average, no_average, select)
    if not select:
        return model, None
    if n_components is not None:
        grid["n_components"] = (n_components,)
    if task_frames is not None:
        both = [(task_frames, False), (task_frames, True)]
        if task_frames == ("image",):  # the image frame has no scale
            both = [(task_frames, False)]
        grid["task_frame_sets"] = [(task_frames, scale)] if scale is not None else both
    else:
        grid["fixed_scale"] = scale
    return model, ModelSelection(**grid)
