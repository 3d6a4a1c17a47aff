"""The shipped presets (``src/coadapt/configs/*.toml``): their names, text and one-sentence
summaries; the shipped sweeps (``configs/sweeps/*.toml``). Light on purpose (no pydantic): the
command line lists them in its ``--help``."""

from __future__ import annotations

import re
from importlib import resources
from importlib.resources.abc import Traversable

from coadapt.errors import UserError

_CONFIGS = resources.files("coadapt") / "configs"


def _toml_names(folder: Traversable) -> list[str]:
    if not folder.is_dir():
        return []
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def preset_names() -> list[str]:
    return _toml_names(_CONFIGS)


def shipped_sweep_names() -> list[str]:
    return _toml_names(_CONFIGS / "sweeps")


def shipped_sweep_path(name: str) -> Traversable:
    """Where the shipped sweep ``name`` would be (it may not exist)."""
    return _CONFIGS / "sweeps" / f"{name}.toml"


def preset_text(name: str) -> str:
    path = _CONFIGS / f"{name}.toml"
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
