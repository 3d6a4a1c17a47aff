"""Every command and option of the command line appears in the README or docs/ (an option
name anywhere in them: one shared by two commands counts for both)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from coadapt.cli import app

ROOT = Path(__file__).resolve().parents[2]
DOCS = "\n".join(p.read_text() for p in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))])


def commands(group: Any, prefix: str = "coadapt") -> dict[str, Any]:
    """``{"coadapt env solve": command, ...}``: every leaf command under ``group`` (typer's own
    copy of click's classes, so read by their attributes)."""
    if not hasattr(group, "commands"):
        return {prefix: group}
    out: dict[str, Any] = {}
    for name, command in group.commands.items():
        out.update(commands(command, f"{prefix} {name}"))
    return out


def test_every_command_and_option_appears_in_the_docs() -> None:
    leaves = commands(typer.main.get_command(app))
    assert "coadapt env solve" in leaves and "coadapt cache clear" in leaves
    missing = []
    for path, command in leaves.items():
        *_, group, name = ["", *path.split()]
        if f"{path}" not in DOCS and f"{group} {name}" not in DOCS and f"{name}|" not in DOCS:
            missing.append(path)
        for param in command.params:
            if param.param_type_name == "option":
                opts = [*param.opts, *param.secondary_opts]
                flags = [f for f in opts if f.startswith("--") and f != "--help"]
                if flags and not any(f in DOCS for f in flags):
                    missing.append(f"{path} {flags[0]}")
    assert missing == [], missing
