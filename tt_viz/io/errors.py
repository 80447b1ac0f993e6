"""The one exception type for bad input files."""

from __future__ import annotations


class InputError(ValueError):
    """A session file is missing or malformed; the message names the file and the problem."""


def npz_error(source: str, err: Exception, what: str) -> InputError:
    """The error for a file numpy could not read as an ``.npz`` of plain arrays, saying which
    kind of file (``what``, e.g. ``"a tracks file"``) it is not."""
    if "allow_pickle" in str(err):  # numpy's refusal of object arrays
        return InputError(f"{source}: not {what}: its arrays hold Python objects, not numbers")
    return InputError(f"{source}: not {what} (not a readable .npz archive: {err})")
