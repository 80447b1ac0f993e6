"""The one exception type for bad input files."""


class InputError(ValueError):
    """A session file is missing or malformed; the message names the file and the problem."""
