"""docs/configuration.md's table of keys and defaults against the config model itself.

The key list comes from the pydantic model, so a key added to the config must be documented
(with its default) before this passes.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from coadapt.config.model import ExperimentConfig

DOC = Path(__file__).resolve().parents[2] / "docs" / "configuration.md"
#: Keys the table documents in a row of their own kind (a list of tables) or not at all.
NOT_TABULATED = {"name", "malfunctions"}


def model_defaults(model: type[BaseModel] = ExperimentConfig, prefix: str = "") -> dict[str, Any]:
    """``{"trigger.window": 100, ...}``: every leaf key of the config and its default."""
    out: dict[str, Any] = {}
    instance = model()
    for name, info in model.model_fields.items():
        annotation = info.annotation
        value = getattr(instance, name)
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            out.update(model_defaults(annotation, f"{prefix}{name}."))
        elif f"{prefix}{name}" not in NOT_TABULATED:
            out[f"{prefix}{name}"] = value.model_dump() if isinstance(value, BaseModel) else value
    return out


def _value(text: str) -> Any:
    text = text.strip().strip("`").strip()
    if text.startswith("["):
        return tomllib.loads(f"v = {text}")["v"]
    if text in ("true", "false"):
        return text == "true"
    token = text.split()[0] if text else text
    try:
        return float(token.replace(",", ""))
    except ValueError:
        return token


def documented() -> dict[str, Any]:
    """The table's ``{dotted key: default}``; a row's short names take its first key's section."""
    rows: dict[str, Any] = {}
    for line in DOC.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) < 3 or not cells[0].startswith("`"):
            continue
        keys = re.findall(r"`([^`]+)`", cells[0])
        if keys[0].startswith("[["):
            continue  # the malfunctions row: a list of tables
        section = keys[0].rpartition(".")[0]
        full = [k if "." in k or not section else f"{section}.{k}" for k in keys]
        values = re.split(r",\s+(?![^\[]*\])", cells[1]) if len(full) > 1 else [cells[1]]
        assert len(values) == len(full), f"{line}: {len(full)} keys but {len(values)} defaults"
        rows.update({k: _value(v) for k, v in zip(full, values, strict=True)})
    return rows


def _resolved(key: str, default: Any) -> Any:
    """A None default the config resolves elsewhere, as the docs give it."""
    if key == "env.max_steps" and default is None:
        from coadapt.env.layouts import default_max_steps

        return default_max_steps(ExperimentConfig().env.layout)
    return list(default) if isinstance(default, tuple) else default


def _same(doc: Any, default: Any) -> bool:
    if isinstance(default, bool) or default is None or isinstance(default, str | list):
        return doc == default or str(doc) == str(default)
    return float(doc) == float(default)


def test_every_config_key_is_documented_with_its_default() -> None:
    defaults = model_defaults()
    doc = documented()
    missing = sorted(set(defaults) - set(doc))
    assert not missing, f"docs/configuration.md does not list {missing}"
    unknown = sorted(set(doc) - set(defaults))
    assert not unknown, f"docs/configuration.md lists keys the config does not have: {unknown}"
    wrong = {k: (doc[k], v) for k, d in defaults.items() if not _same(doc[k], v := _resolved(k, d))}
    assert not wrong, f"docs/configuration.md's defaults differ (doc, config): {wrong}"


def test_the_key_list_comes_from_the_model() -> None:
    defaults = model_defaults()
    assert defaults["trigger.window"] == ExperimentConfig().trigger.window
    assert "learning.lr" in defaults and "name" not in defaults
    assert all(not isinstance(v, BaseModel) for v in defaults.values())
