"""A config from a file or a shipped preset, with ``--set`` overrides applied."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from coadapt.config.model import ExperimentConfig, validate
from coadapt.config.presets import preset_text
from coadapt.errors import ConfigError, UserError, os_error_message


def _parse_value(raw: str) -> Any:
    if "\n" in raw or "\r" in raw:  # TOML would read the rest as more keys, silently dropped
        raise ConfigError(f"--set value {raw!r} holds a line break; give one key=value per --set")
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw
    except RecursionError:  # Python's TOML parser recurses once per nesting level
        raise ConfigError(f"--set value {raw[:40]!r}... is nested too deeply; flatten it") from None


def apply_overrides(data: dict[str, Any], overrides: list[str] | None) -> dict[str, Any]:
    """``["learning.lr=3e-4", "seeds=2"]``: dotted keys, TOML values (bare words are strings)."""
    out = _deep_copy(data)
    for item in overrides or []:
        key, value = parse_override(item)
        parts = key.split(".")
        node = out
        for part in parts[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise UserError(f"--set {item!r}: {part} is not a section")
            node = child
        node[parts[-1]] = value
    return out


def parse_override(item: str) -> tuple[str, Any]:
    """One ``--set`` item: ``"learning.lr=3e-4"`` -> ``("learning.lr", 0.0003)``."""
    if "=" not in item:
        raise UserError(f"--set {item!r}: expected key=value, e.g. --set learning.lr=3e-4")
    key, raw = item.split("=", 1)
    parts = [p for p in key.strip().split(".") if p]
    if not parts:
        raise UserError(f"--set {item!r}: empty key")
    return ".".join(parts), _parse_value(raw.strip())


def _deep_copy(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _deep_copy(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_deep_copy(v) for v in value]
    return value


def load_toml(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"config file {str(p)!r} is a folder; give a TOML file")
    if not p.exists():
        raise ConfigError(f"config file {str(p)!r} does not exist; check the path")
    if not p.is_file():  # /dev/null, a FIFO, a socket
        raise ConfigError(f"config file {str(p)!r} is not a regular file; give a TOML file")
    try:
        return tomllib.loads(p.read_bytes().decode("utf-8"))
    except UnicodeDecodeError:
        raise ConfigError(f"config file {str(p)!r} is not UTF-8 text; give a TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {str(p)!r} is not valid TOML: {exc}") from None
    except RecursionError:  # Python's TOML parser recurses once per nesting level
        raise ConfigError(
            f"config file {str(p)!r} nests its values too deeply; flatten it"
        ) from None
    except OSError as exc:
        raise ConfigError(f"config file: {os_error_message(exc, str(p))}") from None


def load_config(
    source: str | Path | None = None,
    overrides: list[str] | None = None,
    preset: str | None = None,
) -> ExperimentConfig:
    """A config from a file or a shipped preset, with ``--set`` overrides applied."""
    if preset is not None:
        data = tomllib.loads(preset_text(preset))
    elif source is not None:
        data = load_toml(source)
    else:
        data = {}
    return validate(apply_overrides(data, overrides))
