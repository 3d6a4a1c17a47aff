"""Sweeps beyond the paper: a TOML grid expanded into cells and shards, an index, resume.

The paper runs one scenario (the green agent immobile from episode 5,000, VDN vs CA-VDN) and
names its follow-up in "Conclusion and Future Work": more complex environments, several agents
with different malfunctions, other algorithms. A sweep file describes such a study:

* ``[sweep]``: ``name``, ``description``, ``seeds_per_shard``;
* ``[base]``: a partial :class:`~coadapt.experiment.config.ExperimentConfig`, optionally on top
  of a shipped preset (``preset = "paper"``) or a config file (``file = "my.toml"``);
* ``[grid]``: dotted config keys mapped to lists of values (their cartesian product);
  ``algorithms`` lists the algorithms run in every cell;
* ``[[scenarios]]``: named bundles of overrides, each combined with every grid point.

``malfunction.agent``, ``.type``, ``.episode``, ``.count`` and ``.stagger`` are shorthands
that build the ``malfunctions`` list (``count`` consecutive agents from ``agent``, the i-th
failing at ``episode + i * stagger``).

A *cell* is one scenario-and-grid point: one output folder in the format of ``coadapt
reproduce``, holding all its algorithms. A *shard* is one algorithm of one cell with a batch of
seeds, trained by the vmapped :func:`~coadapt.experiment.runner.run_shard`. Each landed shard
is stored atomically as ``DIR/<cell>/shards/<algorithm>-seeds-<a>-<b>.npz``; the index
(``index.json``, ``index.csv``) is rewritten after every landing, and a cell's outputs are
written once all of its shards have landed. The shard files are the source of truth on
``--resume``: a shard whose file exists (and matches) is never rerun, every other one is.
"""

from __future__ import annotations

import csv
import hashlib
import io
import itertools
import json
import math
import re
import time
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import BaseModel

from coadapt.errors import CoadaptError
from coadapt.experiment.config import (
    ExperimentConfig,
    MalfunctionSpec,
    algorithm_parts,
    load_toml,
    preset_text,
    validate,
)
from coadapt.experiment.runner import AlgorithmResult, Results, config_fingerprint

if TYPE_CHECKING:
    from coadapt.experiment.engines import Engine

#: The tables a sweep file may have.
SWEEP_TABLES = ("sweep", "base", "grid", "scenarios")
#: The keys of the ``[sweep]`` table.
SWEEP_KEYS = ("name", "description", "seeds_per_shard")
#: Keys of ``[base]`` that choose what the base config starts from.
BASE_SOURCES = ("preset", "file")
#: The ``malfunction.*`` shorthands and what they mean.
MALFUNCTION_KEYS = ("agent", "type", "episode", "count", "stagger")
#: Files at the sweep root.
INDEX_JSON = "index.json"
INDEX_CSV = "index.csv"
SWEEP_COPY = "sweep.toml"
INDEX_VERSION = 1
#: The columns of ``index.csv``: one row per shard.
INDEX_COLUMNS = (
    "shard",
    "cell",
    "scenario",
    "algorithm",
    "seeds",
    "status",
    "overrides",
    "result",
    "cell_dir",
    "cell_report",
    "seconds",
    "cpu_seconds",
    "host",
    "finished_at",
    "error",
)

Progress = Callable[[dict[str, Any]], None]


# ============================================================================================
# The sweep file
# ============================================================================================


@dataclass(frozen=True)
class Cell:
    """One scenario-and-grid point: a validated config and the overrides that made it."""

    cell_id: str
    scenario: str | None
    overrides: dict[str, Any]
    config: ExperimentConfig


@dataclass(frozen=True)
class Shard:
    """One algorithm of one cell for a contiguous batch of seeds."""

    cell_id: str
    algorithm: str
    seeds: tuple[int, ...]

    @property
    def shard_id(self) -> str:
        return f"{self.cell_id}/{self.algorithm}/seeds-{self.seeds[0]}-{self.seeds[-1]}"

    @property
    def result_path(self) -> str:
        """Where the shard's result lands, relative to the sweep root."""
        return f"{self.cell_id}/shards/{self.algorithm}-seeds-{self.seeds[0]}-{self.seeds[-1]}.npz"

    @property
    def checkpoint_path(self) -> str:
        """The chunk checkpoint of a shard in progress (engines that share the disk).

        The layout of ``coadapt reproduce`` (``checkpoints/<algorithm>/seeds-<a>-<b>.npz``),
        so that the runner's parameter snapshots at the malfunction episodes land beside it.
        """
        return f"{self.cell_id}/checkpoints/{self.algorithm}/seeds-{self.seeds[0]}-{self.seeds[-1]}.npz"


@dataclass(frozen=True)
class Sweep:
    """An expanded sweep: its cells (folders) and shards (tasks), in run order."""

    name: str
    description: str
    source: str
    text: str
    seeds_per_shard: int | None
    cells: tuple[Cell, ...]
    shards: tuple[Shard, ...]

    def cell(self, cell_id: str) -> Cell:
        for cell in self.cells:
            if cell.cell_id == cell_id:
                return cell
        raise KeyError(cell_id)

    def shards_of(self, cell_id: str) -> list[Shard]:
        return [s for s in self.shards if s.cell_id == cell_id]

    @property
    def fingerprint(self) -> str:
        """A hash of everything that changes a shard's result (not ``run`` or names)."""
        items = [
            (
                c.cell_id,
                config_fingerprint(c.config),
                [list(s.seeds) for s in self.shards_of(c.cell_id)],
            )
            for c in self.cells
        ]
        items_alg = [(s.shard_id, s.algorithm) for s in self.shards]
        payload = json.dumps([items, items_alg], sort_keys=True)
        return hashlib.sha256(payload.encode()).hexdigest()[:16]

    @property
    def seed_episodes(self) -> int:
        """Seed-episodes of the whole sweep: the unit of its cost."""
        return sum(len(s.seeds) * self.cell(s.cell_id).config.episodes for s in self.shards)


def shipped_sweep_names() -> list[str]:
    folder = resources.files("coadapt") / "configs" / "sweeps"
    if not folder.is_dir():
        return []
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def sweep_source(name_or_path: str | Path) -> tuple[str, str, Path | None]:
    """The text, a label and the folder of a sweep file, or of a shipped sweep by name."""
    path = Path(name_or_path)
    if path.is_file():
        return path.read_text(), str(path), path.parent
    name = str(name_or_path)
    shipped = resources.files("coadapt") / "configs" / "sweeps" / f"{name}.toml"
    if "/" not in name and not name.endswith(".toml") and shipped.is_file():
        return shipped.read_text(), name, None
    raise CoadaptError(
        f"sweep {name!r} is neither a file nor a shipped sweep; give a path or one of "
        f"{', '.join(shipped_sweep_names()) or '(none)'}"
    )


def load_sweep(name_or_path: str | Path, seeds_per_shard: int | None = None) -> Sweep:
    """Read, validate and expand a sweep file (or a shipped sweep by name).

    ``seeds_per_shard`` overrides the file's ``[sweep] seeds_per_shard``.
    """
    text, label, folder = sweep_source(name_or_path)
    return parse_sweep(text, source=label, base_dir=folder, seeds_per_shard=seeds_per_shard)


def _flatten(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"trigger": {"mode": x}}`` -> ``{"trigger.mode": x}``; lists are values, not tables."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flatten(value, dotted + "."))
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


def _check_key(key: str, where: str) -> None:
    """Refuse a dotted key that names no config field, before anything is expanded."""
    parts = key.split(".")
    if not all(parts):
        raise CoadaptError(f"{where} key {key!r}: empty part in the dotted key")
    if parts[0] == "malfunction":
        if len(parts) != 2 or parts[1] not in MALFUNCTION_KEYS:
            raise CoadaptError(
                f"{where} key {key!r}: unknown malfunction shorthand; use malfunction."
                + ", malfunction.".join(MALFUNCTION_KEYS)
            )
        return
    model: type[BaseModel] | None = ExperimentConfig
    for depth, part in enumerate(parts):
        if model is None:
            raise CoadaptError(
                f"{where} key {key!r}: {'.'.join(parts[:depth])} is a value, not a section"
            )
        fields = model.model_fields
        if part not in fields:
            section = ".".join(parts[:depth]) or "the config"
            raise CoadaptError(
                f"{where} key {key!r}: unknown key {part!r} in {section}; use one of "
                f"{', '.join(fields)}" + (" (or malfunction.*)" if depth == 0 else "")
            )
        model = _section_model(fields[part].annotation)
    if model is not None:
        raise CoadaptError(
            f"{where} key {key!r}: {key} is a section; set one of its keys, e.g. "
            f"{key}.{next(iter(model.model_fields))}"
        )


def _slug(value: Any) -> str:
    """A grid value as part of a folder name: ``erratic:0.3`` -> ``erratic_0.3``; a list of
    agents -> ``agent_0+agent_4``."""
    if isinstance(value, list) and all(not isinstance(v, list | dict) for v in value):
        return "+".join(_slug(v) for v in value) or "empty"
    text = value if isinstance(value, str) else json.dumps(value, separators=(",", ":"))
    return re.sub(r"[^A-Za-z0-9.+-]+", "_", str(text)).strip("_") or "x"


@dataclass
class _Scenario:
    name: str | None
    overrides: dict[str, Any] = field(default_factory=dict)


def _expand_malfunctions(
    shorthand: Mapping[str, Any], template: Mapping[str, Any], layout: str
) -> list[dict[str, Any]]:
    """The ``malfunctions`` list of the ``malfunction.*`` shorthands (see the module doc)."""
    from coadapt.env.core import agent_index
    from coadapt.env.layouts import get_layout

    n_agents = get_layout(layout).n_agents
    kind = shorthand.get("type", template.get("type", MalfunctionSpec().type))
    agent = shorthand.get("agent", template.get("agent", MalfunctionSpec().agent))
    episode = shorthand.get("episode", template.get("episode", MalfunctionSpec().episode))
    stagger = shorthand.get("stagger", 0)
    count = shorthand.get("count")
    if not isinstance(stagger, int) or isinstance(stagger, bool) or stagger < 0:
        raise CoadaptError(f"malfunction.stagger must be a whole number >= 0, got {stagger!r}")
    if isinstance(agent, list):
        agents = [f"agent_{agent_index(a, n_agents)}" for a in agent]
        if count is not None and count != len(agents):
            raise CoadaptError(
                f"malfunction.count = {count!r} but malfunction.agent lists {len(agents)} "
                "agents; drop count or make them agree"
            )
    else:
        if count is None:
            count = 1
        if not isinstance(count, int) or isinstance(count, bool) or not 1 <= count <= n_agents:
            raise CoadaptError(
                f"malfunction.count must be a whole number in 1..{n_agents} (the layout's "
                f"agents), got {count!r}"
            )
        first = agent_index(agent, n_agents)
        agents = [f"agent_{(first + i) % n_agents}" for i in range(count)]
    if isinstance(episode, list):
        if len(episode) != len(agents):
            raise CoadaptError(
                f"malfunction.episode lists {len(episode)} episodes for {len(agents)} agents; "
                "give one episode per failing agent (or one for all)"
            )
        episodes = list(episode)
    else:
        episodes = [episode + i * stagger if isinstance(episode, int) else episode
                    for i in range(len(agents))]  # fmt: skip
    return [{"agent": a, "type": kind, "episode": e} for a, e in zip(agents, episodes, strict=True)]


def _base_data(base: Mapping[str, Any], where: str, base_dir: Path | None) -> dict[str, Any]:
    if "preset" in base and "file" in base:
        raise CoadaptError(f"{where}: give preset or file, not both")
    data: dict[str, Any] = {}
    if "preset" in base:
        if not isinstance(base["preset"], str):
            raise CoadaptError(f"{where} key 'preset': expected a preset name, e.g. \"paper\"")
        data = tomllib.loads(preset_text(base["preset"]))
    elif "file" in base:
        path = Path(str(base["file"]))
        if not path.is_absolute() and base_dir is not None:
            path = base_dir / path
        data = load_toml(path)
    return data


def parse_sweep(
    text: str,
    source: str = "sweep",
    base_dir: Path | None = None,
    seeds_per_shard: int | None = None,
) -> Sweep:
    """Validate a sweep file's text and expand it; any problem is one :class:`CoadaptError`."""
    label = f"sweep {source!r}"
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CoadaptError(f"{label} is not valid TOML: {exc}") from None
    unknown = [k for k in raw if k not in SWEEP_TABLES]
    if unknown:
        raise CoadaptError(f"{label}: unknown table {unknown[0]!r}; use {', '.join(SWEEP_TABLES)}")
    meta = raw.get("sweep", {})
    if not isinstance(meta, dict):
        raise CoadaptError(f"{label}: [sweep] must be a table")
    bad = [k for k in meta if k not in SWEEP_KEYS]
    if bad:
        raise CoadaptError(
            f"{label}: [sweep] key {bad[0]!r} is unknown; use {', '.join(SWEEP_KEYS)}"
        )
    default_name = Path(source).stem if source.endswith(".toml") else source
    name = meta.get("name", default_name)
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9._-]+", name):
        raise CoadaptError(f"{label}: [sweep] name must be letters, digits, '.', '_' or '-'")
    description = str(meta.get("description", ""))
    per_shard = meta.get("seeds_per_shard") if seeds_per_shard is None else seeds_per_shard
    if per_shard is not None and (
        not isinstance(per_shard, int) or isinstance(per_shard, bool) or per_shard < 1
    ):
        raise CoadaptError(
            f"{label}: [sweep] seeds_per_shard must be a whole number >= 1, got {per_shard!r}"
        )

    # ----- base ---------------------------------------------------------------------------
    base = raw.get("base", {})
    if not isinstance(base, dict):
        raise CoadaptError(f"{label}: [base] must be a table of config keys")
    base_data = _base_data(base, f"{label}: [base]", base_dir)
    base_flat = _flatten({k: v for k, v in base.items() if k not in BASE_SOURCES})
    for key in base_flat:
        _check_key(key, f"{label}: [base]")

    # ----- grid ---------------------------------------------------------------------------
    grid_raw = raw.get("grid")
    grid: dict[str, list[Any]] = {}
    if grid_raw is not None:
        if not isinstance(grid_raw, dict):
            raise CoadaptError(f"{label}: [grid] must be a table of key = [values]")
        grid = _flatten(grid_raw)
        if not grid:
            raise CoadaptError(
                f"{label}: [grid] is empty; add a key with a list of values, e.g. "
                '"trigger.mode" = ["detect", "oracle"], or remove the table'
            )
    for key, values in grid.items():
        _check_key(key, f"{label}: [grid]")
        if not isinstance(values, list):
            raise CoadaptError(
                f"{label}: [grid] key {key!r}: expected a list of values, e.g. {key} = "
                f"[{json.dumps(values)}]"
            )
        if not values:
            raise CoadaptError(
                f"{label}: [grid] key {key!r} is an empty list; give at least one value"
            )
        seen = [json.dumps(v, sort_keys=True) for v in values]
        if len(set(seen)) != len(seen):
            raise CoadaptError(f"{label}: [grid] key {key!r} lists a value twice")
    algorithms_axis = grid.pop("algorithms", None)
    if algorithms_axis is not None:
        for a in algorithms_axis:
            if not isinstance(a, str):
                raise CoadaptError(f"{label}: [grid] key 'algorithms': {a!r} is not a name")
            try:
                algorithm_parts(a)
            except CoadaptError as exc:
                raise CoadaptError(f"{label}: [grid] key 'algorithms': {exc}") from None
        algorithms_axis = [a.lower() for a in algorithms_axis]

    # ----- scenarios ----------------------------------------------------------------------
    scenarios_raw = raw.get("scenarios")
    scenarios: list[_Scenario] = []
    if scenarios_raw is not None:
        if not isinstance(scenarios_raw, list) or not scenarios_raw:
            raise CoadaptError(
                f"{label}: scenarios must be [[scenarios]] tables, each with a name and overrides"
            )
        for position, item in enumerate(scenarios_raw):
            where = f"{label}: scenario {position + 1}"
            if not isinstance(item, dict):
                raise CoadaptError(f"{where}: expected a [[scenarios]] table")
            sc_name = item.get("name")
            if not isinstance(sc_name, str) or not re.fullmatch(r"[A-Za-z0-9._-]+", sc_name):
                raise CoadaptError(
                    f"{where}: give it a name of letters, digits, '.', '_' or '-' (name = \"...\")"
                )
            if any(s.name == sc_name for s in scenarios):
                raise CoadaptError(f"{label}: two scenarios are named {sc_name!r}")
            overrides = _flatten({k: v for k, v in item.items() if k != "name"})
            for key in overrides:
                _check_key(key, f"{label}: scenario {sc_name!r}")
                if key in grid or (key == "algorithms" and algorithms_axis is not None):
                    raise CoadaptError(
                        f"{label}: key {key!r} is set by both [grid] and scenario {sc_name!r}; "
                        "set it in one place"
                    )
            scenarios.append(_Scenario(sc_name, overrides))
    if not grid and algorithms_axis is None and not scenarios:
        raise CoadaptError(
            f"{label}: nothing to sweep; add a [grid] table (key = [values]) or [[scenarios]]"
        )
    if not scenarios:
        scenarios = [_Scenario(None)]

    # ----- cells --------------------------------------------------------------------------
    cells: list[Cell] = []
    used: set[str] = set()
    keys = list(grid)
    for scenario in scenarios:
        for combo in itertools.product(*(grid[k] for k in keys)):
            point = dict(zip(keys, combo, strict=True))
            overrides = {**scenario.overrides, **point}
            parts = [scenario.name] if scenario.name else []
            for key, value in point.items():
                short = key.removeprefix("malfunction.")
                if isinstance(value, dict) or (
                    isinstance(value, list) and any(isinstance(v, list | dict) for v in value)
                ):
                    value = f"v{grid[key].index(value) + 1}"
                parts.append(f"{short}={_slug(value)}")
            cell_id = "__".join(parts) or "default"
            if len(cell_id) > 120:
                digest = hashlib.sha256(cell_id.encode()).hexdigest()[:8]
                cell_id = f"{cell_id[:100]}-{digest}"
            unique, n = cell_id, 2
            while unique in used:
                unique, n = f"{cell_id}-{n}", n + 1
            used.add(unique)
            config = _cell_config(
                base_data, base_flat, overrides, algorithms_axis, name, unique, label
            )
            cells.append(Cell(unique, scenario.name, overrides, config))

    shards = []
    for cell in cells:
        seeds = cell.config.seed_list
        size = per_shard or len(seeds)
        for algorithm in cell.config.algorithms:
            for start in range(0, len(seeds), size):
                shards.append(Shard(cell.cell_id, algorithm, tuple(seeds[start : start + size])))
    return Sweep(name, description, source, text, per_shard, tuple(cells), tuple(shards))


def _cell_config(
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
            raise CoadaptError(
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
            raise CoadaptError(f"{where}: {exc}") from None
    try:
        return validate(data)
    except CoadaptError as exc:
        raise CoadaptError(f"{where}: {exc}") from None


# ============================================================================================
# Shard results and the index
# ============================================================================================


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    from coadapt.report import atomic_write_bytes

    atomic_write_bytes(path, data)


def save_shard_result(
    path: Path, meta: Mapping[str, Any], metrics: Mapping[str, np.ndarray]
) -> None:
    """One shard's metrics and provenance, written atomically (temp file, then rename)."""
    buffer = io.BytesIO()
    arrays: dict[str, np.ndarray] = {"meta": np.array(json.dumps(dict(meta), sort_keys=True))}
    arrays.update({f"metrics/{k}": np.asarray(v) for k, v in metrics.items()})
    np.savez(buffer, **arrays)  # type: ignore[arg-type]
    _atomic_write_bytes(path, buffer.getvalue())


def load_shard_result(path: Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            metrics = {k[8:]: data[k] for k in data.files if k.startswith("metrics/")}
    except Exception as exc:
        raise CoadaptError(
            f"shard result {str(path)!r} is unreadable ({type(exc).__name__}); delete it and "
            "rerun with --resume to recompute that shard"
        ) from None
    return meta, metrics


def _shard_meta(sweep: Sweep, shard: Shard) -> dict[str, Any]:
    return {
        "shard": shard.shard_id,
        "cell": shard.cell_id,
        "algorithm": shard.algorithm,
        "seeds": list(shard.seeds),
        "fingerprint": config_fingerprint(sweep.cell(shard.cell_id).config),
    }


def _now() -> str:
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


class SweepIndex:
    """``index.json`` (cells and shards) and ``index.csv`` (one row per shard) at the root.

    Only the driver writes them, atomically, after a shard's result file has landed.
    """

    def __init__(self, root: Path, sweep: Sweep, engine: str):
        self.root = root
        self.sweep = sweep
        self.engine = engine
        self.cells: dict[str, dict[str, Any]] = {
            c.cell_id: {
                "cell": c.cell_id,
                "scenario": c.scenario,
                "overrides": c.overrides,
                "algorithms": list(c.config.algorithms),
                "seeds": c.config.seed_list,
                "status": "pending",
                "dir": c.cell_id,
                "report": None,
                "seconds": None,
            }
            for c in sweep.cells
        }
        self.shards: dict[str, dict[str, Any]] = {
            s.shard_id: {
                "shard": s.shard_id,
                "cell": s.cell_id,
                "algorithm": s.algorithm,
                "seeds": list(s.seeds),
                "status": "pending",
                "result": s.result_path,
                "seconds": None,
                "cpu_seconds": None,
                "host": None,
                "finished_at": None,
                "error": None,
            }
            for s in sweep.shards
        }
        self.started_at = _now()

    def to_json(self) -> dict[str, Any]:
        return {
            "version": INDEX_VERSION,
            "sweep": self.sweep.name,
            "description": self.sweep.description,
            "source": self.sweep.source,
            "fingerprint": self.sweep.fingerprint,
            "engine": self.engine,
            "started_at": self.started_at,
            "updated_at": _now(),
            "seed_episodes": self.sweep.seed_episodes,
            "cells": list(self.cells.values()),
            "shards": list(self.shards.values()),
        }

    def to_csv(self) -> str:
        out = io.StringIO()
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow(INDEX_COLUMNS)
        for row in self.shards.values():
            cell = self.cells[row["cell"]]
            writer.writerow(
                [
                    row["shard"],
                    row["cell"],
                    cell["scenario"] or "",
                    row["algorithm"],
                    " ".join(map(str, row["seeds"])),
                    row["status"],
                    json.dumps(cell["overrides"], sort_keys=True),
                    row["result"],
                    cell["dir"],
                    cell["report"] or "",
                    "" if row["seconds"] is None else f"{row['seconds']:.3f}",
                    "" if row["cpu_seconds"] is None else f"{row['cpu_seconds']:.3f}",
                    row["host"] or "",
                    row["finished_at"] or "",
                    row["error"] or "",
                ]
            )
        return out.getvalue()

    def save(self) -> None:
        text = json.dumps(self.to_json(), indent=1, sort_keys=False) + "\n"
        _atomic_write_bytes(self.root / INDEX_JSON, text.encode())
        _atomic_write_bytes(self.root / INDEX_CSV, self.to_csv().encode())


def read_index(root: str | Path) -> dict[str, Any]:
    path = Path(root) / INDEX_JSON
    if not path.is_file():
        raise CoadaptError(
            f"{str(root)!r} holds no sweep ({INDEX_JSON} is missing); run `coadapt sweep FILE "
            "--out DIR` first"
        )
    try:
        data: dict[str, Any] = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise CoadaptError(
            f"{str(path)!r} is not valid JSON ({exc}); rerun with --resume"
        ) from None
    return data


# ============================================================================================
# Running a sweep
# ============================================================================================


def default_out(sweep: Sweep) -> Path:
    return Path("runs") / "sweeps" / sweep.name


def cell_results(root: Path, sweep: Sweep, cell: Cell) -> Results:
    """The landed shards of a cell merged along the seed axis (seed order as in the config)."""
    results = Results(config=cell.config)
    seconds = 0.0
    for algorithm in cell.config.algorithms:
        parts = [s for s in sweep.shards_of(cell.cell_id) if s.algorithm == algorithm]
        arrays = []
        for shard in parts:
            meta, metrics = load_shard_result(root / shard.result_path)
            seconds += float(meta.get("seconds") or 0.0)
            arrays.append(metrics)
        merged = {k: np.concatenate([a[k] for a in arrays], axis=1) for k in arrays[0]}
        seeds = [seed for shard in parts for seed in shard.seeds]
        results.algorithms[algorithm] = AlgorithmResult(algorithm, seeds, merged)
    results.wall_seconds = seconds
    return results


def write_cell(root: Path, sweep: Sweep, cell: Cell, index: SweepIndex) -> None:
    """Write a finished cell's outputs (``coadapt reproduce``'s format) and mark it done."""
    from coadapt.experiment.pipeline import write_outputs

    results = cell_results(root, sweep, cell)
    shards = sweep.shards_of(cell.cell_id)
    write_outputs(
        results,
        root / cell.cell_id,
        run_info={
            "sweep": sweep.name,
            "cell": cell.cell_id,
            "overrides": json.dumps(cell.overrides, sort_keys=True),
            "engine": index.engine,
            "shards": str(len(shards)),
            "run time": "sum of the shards' wall times (they ran in parallel)",
        },
    )
    entry = index.cells[cell.cell_id]
    entry["status"] = "done"
    entry["seconds"] = round(results.wall_seconds, 3)
    report = root / cell.cell_id / "report.html"
    entry["report"] = f"{cell.cell_id}/report.html" if report.is_file() else None
    index.save()


def _check_out(root: Path, sweep: Sweep, resume: bool) -> dict[str, Any] | None:
    """Refuse to mix sweeps in one folder; return the previous index when resuming."""
    index_path = root / INDEX_JSON
    if index_path.is_file():
        if not resume:
            raise CoadaptError(
                f"{str(root)!r} already holds a sweep; pass --resume to continue it, or choose "
                "another --out"
            )
        previous = read_index(root)
        if previous.get("fingerprint") != sweep.fingerprint:
            raise CoadaptError(
                f"{str(root)!r} holds a sweep started from a different sweep file (its cells, "
                "seeds or configs changed); restore the file or choose another --out"
            )
        return previous
    if root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise CoadaptError(
            f"{str(root)!r} exists and is not an empty sweep folder; choose another --out"
        )
    return None


def _previous_cell(previous: dict[str, Any] | None, cell_id: str) -> dict[str, Any] | None:
    """The cell's entry in the index of an earlier run, if it was marked done there."""
    for entry in (previous or {}).get("cells", []):
        if entry.get("cell") == cell_id and entry.get("status") == "done":
            return dict(entry)
    return None


@dataclass
class SweepSummary:
    root: Path
    shards_total: int
    shards_skipped: int
    shards_run: int
    shards_failed: list[str]
    cells_written: int
    seconds: float
    shard_seconds: float
    shard_cpu_seconds: float
    seed_episodes_run: int

    @property
    def seed_episodes_per_second(self) -> float:
        return self.seed_episodes_run / self.seconds if self.seconds > 0 else math.nan


def run_sweep(
    sweep: Sweep,
    out: str | Path,
    engine: Engine,
    *,
    resume: bool = False,
    progress: Progress | None = None,
    keep_checkpoints: bool = False,
) -> SweepSummary:
    """Run every shard of ``sweep`` that has not landed yet on ``engine`` (see engines.py).

    Nothing is written before the engine has started (connected to its cluster): a bad address
    leaves no trace. Each landed shard is saved atomically, then the index is rewritten; once a
    cell's shards have all landed, its outputs are written. ``keep_checkpoints`` keeps each
    shard's final training state (``<cell>/checkpoints/``, engines that share the disk) for
    ``coadapt evaluate`` and ``render``.
    """
    from coadapt.experiment.engines import ShardJob, ShardOutcome

    root = Path(out)
    previous = _check_out(root, sweep, resume)
    engine.start()
    try:
        if progress is not None:
            progress({"event": "started", "engine": engine.name, "root": str(root)})
        root.mkdir(parents=True, exist_ok=True)
        index = SweepIndex(root, sweep, engine.name)
        if previous is not None:
            index.started_at = str(previous.get("started_at", index.started_at))
        # The result files, not the old index, decide what has landed.
        skipped = 0
        for shard in sweep.shards:
            path = root / shard.result_path
            if not path.is_file():
                continue
            meta, _ = load_shard_result(path)
            expected = _shard_meta(sweep, shard)
            if any(meta.get(k) != v for k, v in expected.items()):
                raise CoadaptError(
                    f"shard result {str(path)!r} belongs to another config or seed set; "
                    "delete it or choose another --out"
                )
            entry = index.shards[shard.shard_id]
            entry.update(
                status="done",
                seconds=meta.get("seconds"),
                cpu_seconds=meta.get("cpu_seconds"),
                host=meta.get("host"),
                finished_at=meta.get("finished_at"),
            )
            skipped += 1
        if not (root / SWEEP_COPY).is_file():
            _atomic_write_bytes(root / SWEEP_COPY, sweep.text.encode())
        index.save()
        cells_written = 0
        for cell in sweep.cells:
            if all(
                index.shards[s.shard_id]["status"] == "done" for s in sweep.shards_of(cell.cell_id)
            ):
                before = _previous_cell(previous, cell.cell_id)
                if before is not None and (root / cell.cell_id / "metrics.parquet").is_file():
                    # Written in an earlier run (its status is set only after the write).
                    index.cells[cell.cell_id].update(
                        status="done", report=before.get("report"), seconds=before.get("seconds")
                    )
                else:
                    write_cell(root, sweep, cell, index)
                    cells_written += 1
        index.save()

        pending = [s for s in sweep.shards if index.shards[s.shard_id]["status"] != "done"]
        by_id = {s.shard_id: s for s in pending}
        jobs = [
            ShardJob(
                shard_id=s.shard_id,
                config_json=json.dumps(sweep.cell(s.cell_id).config.model_dump(mode="json")),
                algorithm=s.algorithm,
                seeds=s.seeds,
                checkpoint=str(root / s.checkpoint_path) if engine.shares_disk else None,
            )
            for s in pending
        ]
        failed: list[str] = []
        ran = 0
        shard_seconds = 0.0
        shard_cpu_seconds = 0.0
        seed_episodes = 0
        start = time.perf_counter()

        def landed(outcome: ShardOutcome) -> None:
            nonlocal ran, shard_seconds, shard_cpu_seconds, seed_episodes, cells_written
            shard = by_id[outcome.shard_id]
            entry = index.shards[shard.shard_id]
            if entry["status"] == "done":
                # A task can only land once; a duplicate (never expected) must not overwrite.
                raise CoadaptError(f"shard {shard.shard_id} landed twice; this is a bug")
            if outcome.error is not None or outcome.metrics is None:
                entry.update(status="failed", error=outcome.error, host=outcome.host)
                failed.append(shard.shard_id)
                index.save()
                if progress is not None:
                    progress({"event": "failed", "shard": shard.shard_id, "error": outcome.error})
                return
            meta = {
                **_shard_meta(sweep, shard),
                "seconds": round(outcome.seconds, 3),
                "cpu_seconds": round(outcome.cpu_seconds, 3),
                "host": outcome.host,
                "finished_at": _now(),
                "engine": engine.name,
            }
            save_shard_result(root / shard.result_path, meta, outcome.metrics)
            if not keep_checkpoints:
                # The full training state (replay buffers) is large; the landed result and the
                # runner's parameter snapshots at the malfunction episodes stay.
                (root / shard.checkpoint_path).unlink(missing_ok=True)
            entry.update(
                status="done",
                seconds=meta["seconds"],
                cpu_seconds=meta["cpu_seconds"],
                host=meta["host"],
                finished_at=meta["finished_at"],
                error=None,
            )
            index.save()
            ran += 1
            shard_seconds += outcome.seconds
            shard_cpu_seconds += outcome.cpu_seconds
            seed_episodes += len(shard.seeds) * sweep.cell(shard.cell_id).config.episodes
            if progress is not None:
                done = sum(e["status"] == "done" for e in index.shards.values())
                progress(
                    {
                        "event": "landed",
                        "shard": shard.shard_id,
                        "seconds": outcome.seconds,
                        "host": outcome.host,
                        "done": done,
                        "total": len(index.shards),
                    }
                )
            cell = sweep.cell(shard.cell_id)
            if all(
                index.shards[s.shard_id]["status"] == "done" for s in sweep.shards_of(cell.cell_id)
            ):
                write_cell(root, sweep, cell, index)
                cells_written += 1
                if progress is not None:
                    progress({"event": "cell", "cell": cell.cell_id})

        if jobs:
            engine.run(jobs, landed)
        seconds = time.perf_counter() - start
    finally:
        engine.close()
    return SweepSummary(
        root=root,
        shards_total=len(sweep.shards),
        shards_skipped=skipped,
        shards_run=ran,
        shards_failed=failed,
        cells_written=cells_written,
        seconds=seconds,
        shard_seconds=shard_seconds,
        shard_cpu_seconds=shard_cpu_seconds,
        seed_episodes_run=seed_episodes,
    )


# ============================================================================================
# The sweep's report
# ============================================================================================

#: Bootstrap replicates of the sweep report's IQM and P(X > Y) intervals.
REPORT_REPS = 10_000


def _interval_text(mean: float, low: float, high: float, digits: int = 2) -> str:
    if not math.isfinite(mean):
        return "–"
    if not (math.isfinite(low) and math.isfinite(high)):
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def _optimum(folder: Path) -> dict[str, dict[str, float]] | None:
    """The exact optimum of a cell as its ``table.csv`` holds it (pipeline.optimal_returns).

    Reading it back spares the solver a second run; None where the solver could not compute it
    (erratic malfunctions, worlds too large).
    """
    import pandas as pd

    from coadapt.report.tables import OPTIMAL, TEAM

    path = folder / "table.csv"
    if not path.is_file():
        return None
    table = pd.read_csv(path)
    rows = table[(table["algorithm"] == OPTIMAL) & (table["agent"] != TEAM)]
    optimum: dict[str, dict[str, float]] = {}
    for phase, group in rows.groupby("phase"):
        optimum[str(phase)] = {
            str(a): float(v) for a, v in zip(group["agent"], group["mean"], strict=True)
        }
    return optimum or None


@dataclass
class CellReport:
    """Everything the sweep report shows about one finished cell."""

    cell_id: str
    config: ExperimentConfig
    table: Any
    robust: Any
    recovery: Any
    detections: Any
    optimum: dict[str, dict[str, float]] | None
    scores: Any


def analyse_cell(root: Path, cell_id: str) -> CellReport:
    """Table I, the robust summary, recovery and detections of one finished cell's metrics."""
    import pandas as pd

    from coadapt.experiment.pipeline import TABLE_WINDOW, malfunction_episode, read_run_config
    from coadapt.report.tables import (
        detections_from_metrics,
        per_run_scores,
        recovery_summary,
        recovery_table,
        robust_summary,
        table_one,
    )

    folder = root / cell_id
    config = read_run_config(folder)
    metrics = pd.read_parquet(folder / "metrics.parquet")
    split = malfunction_episode(config)
    episode = split if split is not None else config.episodes
    optimum = _optimum(folder)
    table = table_one(metrics, episode, window=TABLE_WINDOW, optimal=optimum)
    scores = per_run_scores(metrics, episode, TABLE_WINDOW)
    detections = detections_from_metrics(metrics)
    try:
        robust = robust_summary(scores, phase="after", reps=REPORT_REPS)
    except (CoadaptError, ValueError):  # too few runs for the bootstrap
        robust = pd.DataFrame(
            columns=["statistic", "algorithm", "estimate", "ci_low", "ci_high", "n_runs"]
        )
    recovery = recovery_summary(
        recovery_table(metrics, episode, window=TABLE_WINDOW, detections=detections)
    )
    return CellReport(cell_id, config, table, robust, recovery, detections, optimum, scores)


def _table_cell(frame: Any) -> str:
    if frame.empty:
        return "–"
    row = frame.iloc[0]
    return _interval_text(float(row["mean"]), float(row["ci95_low"]), float(row["ci95_high"]))


def _estimate_cell(rows: Any, empty: str) -> str:
    if rows.empty:
        return empty
    row = rows.iloc[0]
    return _interval_text(float(row["estimate"]), float(row["ci_low"]), float(row["ci_high"]), 3)


def _recovery_cell(summary: Any, metric: str) -> str:
    """A recovery metric's mean [CI]; for the recovery time also how many runs recovered."""
    if metric not in summary.index:
        return "–"
    row = summary.loc[metric]
    text = _interval_text(float(row["mean"]), float(row["ci95_low"]), float(row["ci95_high"]), 1)
    if metric == "episodes_to_recovery":
        text += f" ({int(row['n'])}/{int(row['runs'])} recovered)"
    return text


def _summary_rows(report: CellReport, scenario: str | None) -> list[dict[str, Any]]:
    from coadapt.report.tables import OPTIMAL, TEAM, algorithm_name

    table, robust, recovery = report.table, report.robust, report.recovery
    optimum_after = math.nan
    if report.optimum is not None:
        rows = table[
            (table["algorithm"] == OPTIMAL) & (table["agent"] == TEAM) & (table["phase"] == "after")
        ]
        if not rows.empty:
            optimum_after = float(rows["mean"].iat[0])
    out = []
    for algorithm in report.config.algorithms:
        team = table[(table["algorithm"] == algorithm) & (table["agent"] == TEAM)]
        after = team[team["phase"] == "after"]
        before = team[team["phase"] == "before"]

        iqm = robust[(robust["statistic"] == "iqm") & (robust["algorithm"] == algorithm)]
        poi = robust[
            (robust["statistic"] == "P(X>Y)")
            & (robust["algorithm"].str.startswith(f"{algorithm}>"))
        ]
        rec = recovery[
            (recovery["algorithm"] == algorithm) & (recovery["agent"] == TEAM)
        ].set_index("metric")
        after_mean = float(after["mean"].iat[0]) if not after.empty else math.nan
        out.append(
            {
                "cell": report.cell_id,
                "scenario": scenario or "",
                "algorithm": algorithm_name(algorithm),
                "team before": _table_cell(before),
                "team after": _table_cell(after),
                "IQM after": _estimate_cell(iqm, "–"),
                "P(CA > base)": _estimate_cell(poi, ""),
                "drop depth": _recovery_cell(rec, "drop_depth"),
                "episodes to 90%": _recovery_cell(rec, "episodes_to_recovery"),
                "post-malfunction AUC": _recovery_cell(rec, "post_auc"),
                "detection delay": _recovery_cell(rec, "detection_delay"),
                "gap to optimum": f"{after_mean - optimum_after:.2f}"
                if math.isfinite(optimum_after) and math.isfinite(after_mean) else "–",
            }
        )  # fmt: skip
    return out


def _overall_robust(reports: Sequence[CellReport]) -> Any:
    """IQM and P(CA > base) across all cells: runs x scenarios score matrices (rliable)."""
    import pandas as pd

    from coadapt.report.tables import TEAM, robust_summary

    parts = []
    for report in reports:
        team = report.scores[(report.scores["agent"] == TEAM)].copy()
        team["agent"] = report.cell_id  # each cell is one task
        parts.append(team)
    scores = pd.concat(parts, ignore_index=True)
    algorithms = set.intersection(*(set(r.config.algorithms) for r in reports))
    scores = scores[scores["algorithm"].isin(algorithms)]
    tasks = [r.cell_id for r in reports]
    return robust_summary(scores, phase="after", tasks=tasks, reps=REPORT_REPS)


def _robust_display(robust: Any) -> Any:
    from coadapt.report.tables import algorithm_name

    frame = robust.copy()
    frame["algorithm"] = [
        " > ".join(algorithm_name(part) for part in str(a).split(">")) for a in frame["algorithm"]
    ]
    return frame


def _recovery_display(recovery: Any) -> Any:
    """recovery_summary as one row per algorithm and agent, one column per metric."""
    import pandas as pd

    from coadapt.report.tables import RECOVERY_METRICS, agent_name, algorithm_name

    rows = []
    for (algorithm, agent), group in recovery.groupby(["algorithm", "agent"], sort=False):
        by_metric = group.set_index("metric")
        row = {"algorithm": algorithm_name(str(algorithm)), "agent": agent_name(str(agent))}
        for metric in RECOVERY_METRICS:
            row[metric.replace("_", " ")] = _recovery_cell(by_metric, metric)
        rows.append(row)
    return pd.DataFrame(rows)


def _summary_figure(reports: Sequence[CellReport]) -> Any:
    """Team test reward after the malfunction per cell and algorithm (mean, 95% CI)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    from coadapt.report.figures import algorithm_color
    from coadapt.report.tables import TEAM, algorithm_name

    algorithms: list[str] = []
    for report in reports:
        algorithms += [a for a in report.config.algorithms if a not in algorithms]
    fig = Figure(figsize=(max(6.0, 0.55 * len(reports) * max(1, len(algorithms)) / 2 + 2), 4.2))
    ax = fig.add_subplot(1, 1, 1)
    width = 0.8 / max(1, len(algorithms))
    for k, algorithm in enumerate(algorithms):
        means: list[float] = []
        xs: list[float] = []
        errors: list[list[float]] = [[], []]
        for i, report in enumerate(reports):
            rows = report.table[
                (report.table["algorithm"] == algorithm)
                & (report.table["agent"] == TEAM)
                & (report.table["phase"] == "after")
            ]
            if rows.empty:
                continue
            row = rows.iloc[0]
            mean = float(row["mean"])
            xs.append(i + (k - (len(algorithms) - 1) / 2) * width)
            means.append(mean)
            errors[0].append(
                max(0.0, mean - float(row["ci95_low"]))
                if math.isfinite(float(row["ci95_low"]))
                else 0.0
            )
            errors[1].append(
                max(0.0, float(row["ci95_high"]) - mean)
                if math.isfinite(float(row["ci95_high"]))
                else 0.0
            )
        ax.bar(xs, means, width, yerr=errors, capsize=2, label=algorithm_name(algorithm),
               color=algorithm_color(algorithm, k))  # fmt: skip
    ax.set_xticks(range(len(reports)))
    ax.set_xticklabels([r.cell_id for r in reports], rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("team test reward after the malfunction")
    ax.axhline(0.0, color="#888", linewidth=0.6)
    ax.legend(fontsize=8, ncols=min(4, len(algorithms)))
    fig.tight_layout()
    return fig


def sweep_report(root: str | Path, out: str | Path | None = None) -> Path:
    """``report.html`` of a sweep folder: per-cell Table I, robust statistics, recovery, optimum.

    Cells whose shards have not all landed are listed but not analysed; rerun after
    ``coadapt sweep ... --resume``.
    """
    import pandas as pd

    from coadapt.report.html import (
        Image,
        KeyValues,
        Paragraph,
        Section,
        Table,
        build_report,
        detection_section,
        format_duration,
        table_section,
    )
    from coadapt.report.tables import algorithm_name

    base = Path(root)
    index = read_index(base)
    cells = index.get("cells", [])
    shards = index.get("shards", [])
    done = [c for c in cells if c.get("status") == "done"]
    if not done:
        raise CoadaptError(
            f"{str(base)!r}: no cell of the sweep has finished yet; run `coadapt sweep ... "
            "--resume` first"
        )
    reports = [analyse_cell(base, c["cell"]) for c in done]
    scenario_of = {c["cell"]: c.get("scenario") for c in cells}
    shard_seconds = sum(float(s.get("seconds") or 0.0) for s in shards if s.get("status") == "done")
    facts = {
        "sweep": index.get("sweep"),
        "description": index.get("description") or "–",
        "cells finished": f"{len(done)} of {len(cells)}",
        "shards landed": f"{sum(s.get('status') == 'done' for s in shards)} of {len(shards)}",
        "seed-episodes": f"{int(index.get('seed_episodes', 0)):,}",
        "shards' wall time (sum)": format_duration(shard_seconds),
        "shards' CPU time (sum)": format_duration(
            sum(float(s.get("cpu_seconds") or 0.0) for s in shards if s.get("status") == "done")
        ),
        "engine (last run)": index.get("engine"),
    }
    cell_table = pd.DataFrame(
        [
            {
                "cell": c["cell"],
                "scenario": c.get("scenario") or "",
                "overrides": ", ".join(f"{k}={json.dumps(v)}" for k, v in c.get("overrides", {}).items()),
                "algorithms": ", ".join(algorithm_name(a) for a in c.get("algorithms", [])),
                "status": c.get("status"),
                "report": c.get("report") or "",
            }
            for c in cells
        ]
    )  # fmt: skip
    summary = pd.DataFrame(
        [row for r in reports for row in _summary_rows(r, scenario_of.get(r.cell_id))]
    )
    sections = [
        Section(
            "Sweep",
            [KeyValues(facts), Table(cell_table, caption="Cells (one output folder each)")],
        ),
        Section(
            "Summary across scenarios",
            [
                Paragraph(
                    "Team (sum over agents) greedy test reward per cell and algorithm, mean over "
                    "runs with its 95% Student-t interval, before and after the (first) "
                    "malfunction as in Table I. IQM: interquartile mean of the runs' after-"
                    "malfunction team scores with a 95% stratified-bootstrap interval; P(CA > "
                    "base): the probability that a CA- run beats a run of its base algorithm "
                    "(Agarwal et al. 2021). Recovery (team curve, mean and 95% CI over runs): "
                    "drop depth below the pre-malfunction level, episodes until the curve is "
                    "back to 90% of that level, the time-average of the post-malfunction curve "
                    "(AUC), the trigger's detection delay. Gap to optimum: team after minus the "
                    "exact optimum of the malfunctioned world (deterministic worlds only)."
                ),
                Table(summary, caption="One row per cell and algorithm"),
                Image(_summary_figure(reports), caption="Team test reward after the malfunction (mean, 95% CI)"),
            ],
        ),
    ]  # fmt: skip
    if len(reports) > 1:
        try:
            overall = _overall_robust(reports)
        except CoadaptError:
            overall = None
        if overall is not None and not overall.empty:
            sections.append(
                Section(
                    "All scenarios together",
                    [
                        Paragraph(
                            "The runs' after-malfunction team scores of every finished cell as one "
                            "runs x scenarios matrix per algorithm: IQM and P(X > Y) with 95% "
                            "stratified-bootstrap intervals (each scenario a stratum)."
                        ),
                        Table(_robust_display(overall), float_format="{:.3f}"),
                    ],
                )
            )
    for report in reports:
        scenario = scenario_of.get(report.cell_id)
        blocks: list[Any] = [
            Paragraph(
                f"Overrides: {json.dumps(next(c for c in cells if c['cell'] == report.cell_id).get('overrides', {}))}. "
                f"Malfunctions: "
                + "; ".join(f"{m.agent} {m.type} from episode {m.episode}" for m in report.config.malfunctions)
                + f". Full report: {report.cell_id}/report.html."
            ),
            table_section(report.table, title="Table I"),
            Section("Robust statistics (after the malfunction)",
                    [Table(_robust_display(report.robust), float_format="{:.3f}")]),
            Section("Recovery", [Table(_recovery_display(report.recovery),
                                       caption="Mean [95% CI] over runs")]),
        ]  # fmt: skip
        if not report.detections.empty:
            blocks.append(detection_section(report.detections))
        title = report.cell_id if not scenario else f"{report.cell_id}"
        sections.append(Section(f"Cell {title}", blocks))
    target = Path(out) if out is not None else base / "report.html"
    return build_report(
        target,
        title=f"Sweep {index.get('sweep')}",
        subtitle=index.get("description") or "",
        sections=sections,
    )
