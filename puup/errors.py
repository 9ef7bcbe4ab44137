"""Exceptions the command line maps to exit codes.

`InputError` (exit 2) means the user gave a bad value or file and can fix it;
`PuupError` (exit 1) means the work itself failed.
"""


class PuupError(RuntimeError):
    """A runtime failure: the input was acceptable but the work could not be done."""


class InputError(ValueError):
    """A bad file or option value; the message names it and says what to do."""
