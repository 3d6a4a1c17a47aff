"""The exception types that coadapt raises on purpose, named by who is at fault.

Every one is a :class:`CoadaptError` with a one-line message naming the problem and the fix.
It is one of two kinds:

* :class:`UserError`: bad input from a user (a config, a path, an option); the user fixes it.
  The CLI prints the line to stderr without a traceback and exits with status 2.
* :class:`RunError`: the input was fine, but a run failed (a worker died, training went
  non-finite). The CLI prints the line likewise and exits with status 1.

The Python API raises them as they are.
"""

from __future__ import annotations

import errno
import os


class CoadaptError(Exception):
    """An error raised on purpose, its message one line; a :class:`UserError` or a
    :class:`RunError`."""


class UserError(CoadaptError, ValueError):
    """Bad input from a user: the message names the problem and the fix, on one line.

    The CLI prints it to stderr without a traceback and exits with status 2.
    """


class RunError(CoadaptError, RuntimeError):
    """A run that failed on good input: the message says what failed and how to go on (often
    ``--resume``). The CLI prints it without a traceback and exits with status 1."""


class ConfigError(UserError):
    """An experiment config that does not validate (a key, a type, a value, a schedule)."""


class RunFolderError(UserError):
    """An ``--out`` folder that cannot be used: not a run, not empty, locked, not writable."""


class SolverBudgetError(UserError):
    """The exact solver ran out of its state or time budget (the fix: a larger budget, or a
    smaller instance)."""


class ShardFailed(RunError):
    """A shard of a run failed: its worker died, or training stopped (see the message)."""


class NonFiniteError(ShardFailed):
    """Training produced a non-finite loss or Q-value (the numerical guard)."""


#: The CLI's exit status for each kind of error.
EXIT_USER_ERROR = 2
EXIT_RUN_ERROR = 1


def os_error_message(exc: OSError | UnicodeError, what: str | None = None) -> str:
    """One line for a file-system error, naming the path and a fix."""
    if isinstance(exc, UnicodeError):
        return f"{what or 'a file'} is not UTF-8 text ({type(exc).__name__}); give a text file"
    name = exc.filename if exc.filename is not None else what
    path = repr(os.fsdecode(name)) if name is not None else "a path"
    code = exc.errno
    if isinstance(exc, PermissionError) or code in (errno.EACCES, errno.EPERM, errno.EROFS):
        # Raised for reads and writes alike, so the fix covers both.
        fix = (
            "permission denied (or a read-only file system); fix its permissions or choose a "
            "path you can read and write"
        )
    elif isinstance(exc, IsADirectoryError):
        fix = "is a folder; give a file"
    elif isinstance(exc, NotADirectoryError):
        fix = "a part of this path is a file, not a folder; choose another path"
    elif isinstance(exc, FileNotFoundError):
        fix = "no such file or folder; check the path"
    elif isinstance(exc, FileExistsError):
        fix = "already exists and is in the way; choose another path"
    elif code == errno.ENAMETOOLONG:
        fix = "a name in this path is too long; choose a shorter one"
    elif code == errno.ENOSPC:
        fix = "the disk is full; free some space, then rerun (with --resume for a run)"
    elif code == errno.EFBIG:
        fix = (
            "file too large for this process's file-size limit (ulimit -f) or the file "
            "system; raise the limit or write elsewhere, then rerun (with --resume for a run)"
        )
    elif code == errno.EDQUOT:
        fix = "the disk quota is used up; free some space, then rerun (with --resume for a run)"
    else:
        fix = f"{exc.strerror or type(exc).__name__}"
    return f"{path}: {fix}"
