"""The shipped presets (``src/coadapt/configs/*.toml``): their names, text and one-sentence
summaries; the shipped sweeps' names. Light on purpose (no pydantic): the command line lists them in its ``--help``."""

from __future__ import annotations

import re
from importlib import resources

from coadapt.errors import UserError


def preset_names() -> list[str]:
    folder = resources.files("coadapt") / "configs"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def shipped_sweep_names() -> list[str]:
    folder = resources.files("coadapt") / "configs" / "sweeps"
    if not folder.is_dir():
        return []
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def preset_text(name: str) -> str:
    path = resources.files("coadapt") / "configs" / f"{name}.toml"
    if not path.is_file():
        raise UserError(f"unknown preset {name!r}; use one of {', '.join(preset_names())}")
    return path.read_text()


def preset_summary(name: str) -> str:
    """The first sentence of the preset's leading comment (the comment's lines joined)."""
    lines = []
    for line in preset_text(name).splitlines():
        if not line.startswith("#"):
            break
        lines.append(line.lstrip("#").strip())
    text = " ".join(lines)
    sentence = re.match(r"(.+?[.;])(\s|$)", text)
    return sentence.group(1).rstrip(";") if sentence else text
