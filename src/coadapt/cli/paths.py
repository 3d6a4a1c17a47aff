"""The one parser of the command line's path arguments (``--out``, ``--config``, run folders)."""

from __future__ import annotations

from pathlib import Path

import typer


def checked_path(text: str) -> Path:
    """``text`` as a path. Refused: an empty one (``Path("")`` is the current folder, so
    ``--out ''`` would train into it) and one holding a control character (a line break, say:
    a folder no listing shows as it is)."""
    if not text:
        raise typer.BadParameter("is empty; give a path")
    if any(ord(ch) < 32 or ord(ch) == 127 for ch in text):
        raise typer.BadParameter(
            f"{text!r} holds a control character (a line break?); give a path without one"
        )
    return Path(text)
