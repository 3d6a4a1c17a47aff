"""The one exception type that user-facing code raises for bad input."""

from __future__ import annotations


class CoadaptError(ValueError):
    """Bad input from a user: the message names the problem and the fix, on one line.

    The CLI prints it to stderr without a traceback and exits with status 2.
    """
