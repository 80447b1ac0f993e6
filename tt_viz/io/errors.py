"""The one exception type for bad input files."""

from __future__ import annotations

__all__ = [
    "InputError",
    "npz_error",
]


class InputError(ValueError):
    """A session file is missing or malformed; the message names the file and the problem."""


def npz_error(source: str, err: Exception, what: str) -> InputError:
    """The error for a file numpy could not read as an ``.npz`` of plain arrays, saying which
    kind of file (``what``, e.g. ``"a tracks file"``) it is not."""
    message = str(err)
    if "Object arrays cannot be loaded" in message:
        return InputError(f"{source}: not {what}: its arrays hold Python objects, not numbers")
    if "allow_pickle" in message:  # numpy read neither a zip nor an .npy header: not .npz
        message = "neither a zip archive nor an .npy array"
    return InputError(f"{source}: not {what} (not a readable .npz archive: {message})")
