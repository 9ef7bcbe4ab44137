"""Exceptions the command line maps to exit codes.

`InputError` (exit 2) means the user gave a bad value or file and can fix it;
`PuupError` (exit 1) means the work itself failed.

A library function names its own parameters, a command names its flags: an InputError
about a parameter writes the name as a ``{name}`` placeholder and lists it in ``params``.
``str(exc)`` reads ``rate must be a number >= 1, got 0`` for a Python caller, and the CLI
renders the same error as ``--rate must be a number >= 1, got 0``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence


class PuupError(RuntimeError):
    """A runtime failure: the input was acceptable but the work could not be done."""


class WriteError(PuupError, OSError):
    """Writing an output failed (disk full, an I/O error): a runtime failure (exit 1) that is
    still the OSError it was; the message names the output, not its temporary file."""


class InputError(ValueError):
    """A bad file or option value; the message names it and says what to do.

    message: the text, with ``{param}`` where a parameter's name goes (only the names in
    ``params`` are replaced; other braces are left alone, so paths and values are safe).
    """

    def __init__(self, message: str, *, params: Sequence[str] = ()):
        self.template = message
        self.params = tuple(params)
        super().__init__(self.render())

    def render(self, name_of: Callable[[str], str] | None = None) -> str:
        """The message with each parameter written as ``name_of(param)`` (default: the
        parameter's own name, as a Python caller spells it)."""
        text = self.template
        for param in self.params:
            text = text.replace("{" + param + "}", name_of(param) if name_of else param)
        return text
