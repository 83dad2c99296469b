"""Exceptions that carry the exit code of DESIGN.md's command conventions.

Core functions raise these; only the command layer (``surfcli.cli``) turns them into a
one-line message on stderr and an exit code.

Exit codes: 0 success; 1 the method found no answer; 2 bad input or usage;
3 refused for safety or no hardware.
"""

from __future__ import annotations


class SurfcliError(Exception):
    """Base class: a failure with a one-line message for the user."""

    exit_code = 2

    def __init__(self, message: str, hint: str | None = None):
        super().__init__(message)
        self.message = message
        self.hint = hint

    def __str__(self) -> str:  # one line, with the fix when we know it
        return self.message if not self.hint else f"{self.message} ({self.hint})"


class InputError(SurfcliError, ValueError):
    """Malformed, missing or wrong input (exit code 2)."""

    exit_code = 2


class SchemaError(InputError):
    """A JSON file of another schema or version (exit code 2)."""


class NoAnswerError(SurfcliError):
    """The method ran but found no answer: no subject, no reachable view (exit code 1)."""

    exit_code = 1


class UnreachableError(NoAnswerError):
    """A requested pose is out of reach or in collision (exit code 1)."""


class SafetyError(SurfcliError):
    """Refused for safety, or the hardware is missing (exit code 3)."""

    exit_code = 3


def interrupt_in(exc: BaseException) -> KeyboardInterrupt | None:
    """The ``KeyboardInterrupt`` (Ctrl-C, or SIGTERM turned into one) hidden in ``exc``.

    A signal that arrives while a numba-compiled function runs has its handler run while
    numba boxes the function's results; the handler's exception then surfaces as a
    ``SystemError`` ("returned a result with an exception set") whose cause chain holds
    it. Returns that interrupt, or None when ``exc`` is not such a ``SystemError``."""
    seen = 0
    e: BaseException | None = exc
    while isinstance(e, SystemError) and seen < 16:
        nxt = e.__cause__ or e.__context__
        if isinstance(nxt, KeyboardInterrupt):
            return nxt
        e, seen = nxt, seen + 1
    return None
