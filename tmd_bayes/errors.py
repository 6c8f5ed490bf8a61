"""The error types a user can cause; the CLI turns each into one line and exit status 2."""

from __future__ import annotations

from .config import ConfigError
from .records import RecordError
from .structure import StructureError


class UsageError(ValueError):
    """A bad command-line value (the message names the option)."""


#: exceptions that are the user's input, not a bug: one line, exit status 2
USER_ERRORS: tuple[type[BaseException], ...] = (ConfigError, RecordError, StructureError, UsageError)
