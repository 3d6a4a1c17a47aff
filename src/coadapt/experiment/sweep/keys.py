"""The keys of a sweep file: dotted config keys checked against the config model, folder
names of grid values, and the ``malfunction.*`` shorthands expanded into ``malfunctions``.
"""

from __future__ import annotations

import json
import re
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from coadapt.agents import agent_index
from coadapt.config.load import load_toml
from coadapt.config.model import ExperimentConfig, MalfunctionSpec, validate
from coadapt.config.presets import preset_text
from coadapt.env.layouts import get_layout
from coadapt.errors import CoadaptError, UserError

#: Keys of ``[base]`` that choose what the base config starts from.
BASE_SOURCES = ("preset", "file")


#: The ``malfunction.*`` shorthands and what they mean.
MALFUNCTION_KEYS = ("agent", "type", "episode", "count", "stagger")


def flatten(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"trigger": {"mode": x}}`` -> ``{"trigger.mode": x}``; lists are values, not tables."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, dotted + "."))
        else:
            out[dotted] = value
    return out


def _set_dotted(data: dict[str, Any], key: str, value: Any) -> None:
    node = data
    parts = key.split(".")
    for part in parts[:-1]:
        child = node.get(part)
        if not isinstance(child, dict):
            child = {}
            node[part] = child
        node = child
    node[parts[-1]] = value


def _section_model(annotation: Any) -> type[BaseModel] | None:
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    return None


def check_key(key: str, where: str) -> None:
    """Refuse a dotted key that names no config field, before anything is expanded."""
    parts = key.split(".")
    if not all(parts):
        raise UserError(f"{where} key {key!r}: empty part in the dotted key")
    if parts[0] == "malfunction":
        if len(parts) != 2 or parts[1] not in MALFUNCTION_KEYS:
            raise UserError(
                f"{where} key {key!r}: unknown malfunction shorthand; use malfunction."
                + ", malfunction.".join(MALFUNCTION_KEYS)
            )
        return
    model: type[BaseModel] | None = ExperimentConfig
    for depth, part in enumerate(parts):
        if model is None:
            raise UserError(
                f"{where} key {key!r}: {'.'.join(parts[:depth])} is a value, not a section"
            )
        fields = model.model_fields
        if part not in fields:
            section = ".".join(parts[:depth]) or "the config"
            raise UserError(
                f"{where} key {key!r}: unknown key {part!r} in {section}; use one of "
                f"{', '.join(fields)}" + (" (or malfunction.*)" if depth == 0 else "")
            )
        model = _section_model(fields[part].annotation)
    if model is not None:
        raise UserError(
            f"{where} key {key!r}: {key} is a section; set one of its keys, e.g. "
            f"{key}.{next(iter(model.model_fields))}"
        )


def slug(value: Any) -> str:
    """A grid value as part of a folder name: ``erratic:0.3`` -> ``erratic_0.3``; a list of
    agents -> ``agent_0+agent_4``."""
    if isinstance(value, list) and all(not isinstance(v, list | dict) for v in value):
        return "+".join(slug(v) for v in value) or "empty"
    text = value if isinstance(value, str) else json.dumps(value, separators=(",", ":"))
    return re.sub(r"[^A-Za-z0-9.+-]+", "_", str(text)).strip("_") or "x"


def _expand_malfunctions(
    shorthand: Mapping[str, Any], template: Mapping[str, Any], layout: str
) -> list[dict[str, Any]]:
    """The ``malfunctions`` list of the ``malfunction.*`` shorthands (see the module doc)."""
    n_agents = get_layout(layout).n_agents
    kind = shorthand.get("type", template.get("type", MalfunctionSpec().type))
    agent = shorthand.get("agent", template.get("agent", MalfunctionSpec().agent))
    episode = shorthand.get("episode", template.get("episode", MalfunctionSpec().episode))
    stagger = shorthand.get("stagger", 0)
    count = shorthand.get("count")
    if not isinstance(stagger, int) or isinstance(stagger, bool) or stagger < 0:
        raise UserError(f"malfunction.stagger must be a whole number >= 0, got {stagger!r}")
    if isinstance(agent, list):
        agents = [f"agent_{agent_index(a, n_agents)}" for a in agent]
        if count is not None and count != len(agents):
            raise UserError(
                f"malfunction.count = {count!r} but malfunction.agent lists {len(agents)} "
                "agents; drop count or make them agree"
            )
    else:
        if count is None:
            count = 1
        if not isinstance(count, int) or isinstance(count, bool) or not 1 <= count <= n_agents:
            raise UserError(
                f"malfunction.count must be a whole number in 1..{n_agents} (the layout's "
                f"agents), got {count!r}"
            )
        first = agent_index(agent, n_agents)
        agents = [f"agent_{(first + i) % n_agents}" for i in range(count)]
    if isinstance(episode, list):
        if len(episode) != len(agents):
            raise UserError(
                f"malfunction.episode lists {len(episode)} episodes for {len(agents)} agents; "
                "give one episode per failing agent (or one for all)"
            )
        episodes = list(episode)
    else:
        episodes = [episode + i * stagger if isinstance(episode, int) else episode
                    for i in range(len(agents))]  # fmt: skip
    return [{"agent": a, "type": kind, "episode": e} for a, e in zip(agents, episodes, strict=True)]


def base_data(base: Mapping[str, Any], where: str, base_dir: Path | None) -> dict[str, Any]:
    if "preset" in base and "file" in base:
        raise UserError(f"{where}: give preset or file, not both")
    data: dict[str, Any] = {}
    if "preset" in base:
        if not isinstance(base["preset"], str):
            raise UserError(f"{where} key 'preset': expected a preset name, e.g. \"paper\"")
        data = tomllib.loads(preset_text(base["preset"]))
    elif "file" in base:
        path = Path(str(base["file"]))
        if not path.is_absolute() and base_dir is not None:
            path = base_dir / path
        data = load_toml(path)
    return data


def cell_config(
    base_data: dict[str, Any],
    base_flat: dict[str, Any],
    overrides: dict[str, Any],
    algorithms: list[str] | None,
    sweep_name: str,
    cell_id: str,
    label: str,
) -> ExperimentConfig:
    data = json.loads(json.dumps(base_data))
    where = f"{label}: cell {cell_id!r}"
    layers = {**base_flat, **overrides}
    for key, value in layers.items():
        if not key.startswith("malfunction."):
            _set_dotted(data, key, value)
    if algorithms is not None:
        data["algorithms"] = algorithms
    data["name"] = f"{sweep_name}/{cell_id}"
    own = {k[12:]: v for k, v in overrides.items() if k.startswith("malfunction.")}
    if "malfunctions" in overrides:
        if own:
            raise UserError(
                f"{where}: both malfunctions and malfunction.* are set; use one of them"
            )
        # An explicit list in a scenario or the grid replaces the base's shorthands.
        shorthand = {}
    else:
        base_own = {k[12:]: v for k, v in base_flat.items() if k.startswith("malfunction.")}
        shorthand = {**base_own, **own}
    if shorthand:
        existing = data.get("malfunctions") or [{}]
        template = existing[0] if isinstance(existing, list) and existing else {}
        layout = data.get("env", {}).get("layout", "paper")
        try:
            data["malfunctions"] = _expand_malfunctions(shorthand, template, layout)
        except CoadaptError as exc:
            raise UserError(f"{where}: {exc}") from None
    try:
        return validate(data)
    except CoadaptError as exc:
        raise UserError(f"{where}: {exc}") from None
