"""The error types a user can cause; the CLI turns each into one line and exit status 2.

A leaf module: every layer's own input error (``RecordError``, ``StructureError``, ``ConfigError``,
``PriorError``, ...) subclasses :class:`UserError`, so this module imports nothing of the package.
"""

from __future__ import annotations


class UserError(ValueError):
    """Bad input (a file, a field, an option): the message names the culprit."""


class UsageError(UserError):
    """A bad command-line value (the message names the option)."""


class OutputError(UserError):
    """An output cannot be written (a full disk, an I/O error): the message names the output."""


class ArgumentError(UserError):
    """A bad value passed to a function of the Python API (the message names the argument); a ValueError."""


class WorkError(UserError):
    """The work asked for cannot finish in reasonable time (estimated before it starts); the message names
    the option or field and the estimate."""


#: exceptions that are the user's input, not a bug: one line, exit status 2
USER_ERRORS: tuple[type[BaseException], ...] = (UserError,)
