"""The base of every config section (a frozen, strict pydantic model) and the one-line message
of a value that does not validate."""

from __future__ import annotations

import difflib
import typing
from typing import Any

from pydantic import BaseModel, ConfigDict, ValidationError


class Section(BaseModel):
    """A config section. Strict: no bool-as-int (``seeds=true``), no float-as-int
    (``seeds=1e20``), no strings as numbers; every float finite (``learning.lr=inf`` would
    train on NaN losses); frozen, so hashable."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


def format_error(
    exc: ValidationError, what: str = "config", model: type[BaseModel] | None = None
) -> str:
    """``exc``'s first error as one line: ``<what>: <key>: <problem>``; an unknown key of
    ``model`` (or of a section inside it) gets the nearest known keys."""
    err = exc.errors()[0]
    key = ".".join(str(p) for p in err["loc"])
    msg = str(err["msg"]).removeprefix("Value error, ")
    if err["type"] == "extra_forbidden":
        msg = "unknown key; " + _did_you_mean(model, err["loc"])
    elif err["type"] in ("int_type", "int_from_float", "int_parsing"):
        msg = f"expected a whole number, got {_shown(err.get('input'))}"
    elif err["type"] in ("float_type", "float_parsing"):
        msg = f"expected a number, got {_shown(err.get('input'))}"
    elif err["type"] in ("bool_type", "bool_parsing"):
        msg = f"expected true or false, got {_shown(err.get('input'))}"
    elif err["type"] == "finite_number":
        msg = f"expected a finite number, got {_shown(err.get('input'))}"
    elif err["type"] == "string_type":
        msg = f"expected a string, got {_shown(err.get('input'))}"
    elif err["type"] in ("model_type", "model_attributes_type", "dict_type"):
        got = _shown(err.get("input"))
        if len(err["loc"]) == 1:  # a section: [learning], or --set learning.lr=...
            msg = f"expected a table of keys ([{key}] in TOML, or --set {key}.KEY=VALUE), got {got}"
        else:  # an entry of a list of tables, e.g. one malfunction
            msg = f"expected a table of keys, e.g. {{agent='agent_3', ...}}, got {got}"
    # A check across sections names its own key (e.g. "malfunctions.0.episode: ...").
    return f"{what}: {key}: {msg}" if key else f"{what}: {msg}"


def _did_you_mean(model: type[BaseModel] | None, loc: tuple[int | str, ...]) -> str:
    fallback = "check the spelling against `coadapt config show paper`"
    for part in loc[:-1]:
        if model is None:
            break
        if isinstance(part, int):  # an entry of a list of tables: the same model
            continue
        field = model.model_fields.get(part)
        model = _section_model(field.annotation) if field is not None else None
    if model is None or not isinstance(loc[-1], str):
        return fallback
    close = difflib.get_close_matches(loc[-1], list(model.model_fields), n=3, cutoff=0.6)
    if not close:
        return f"{fallback} (this table's keys: {', '.join(model.model_fields)})"
    prefix = ".".join(str(p) for p in loc[:-1])
    names = [f"{prefix}.{name}" if prefix else name for name in close]
    return f"did you mean {' or '.join(names)}?"


def _section_model(annotation: Any) -> type[BaseModel] | None:
    """The model a field holds: itself, or inside ``X | None``, ``tuple[X, ...]``, ``list[X]``."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in typing.get_args(annotation):
        found = _section_model(arg)
        if found is not None:
            return found
    return None


def _shown(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."
