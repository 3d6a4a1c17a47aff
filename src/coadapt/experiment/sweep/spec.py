"""A sweep file read, validated and expanded into cells (output folders) and shards (tasks)."""

from __future__ import annotations

import hashlib
import itertools
import json
import re
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from coadapt.config.load import parse_override
from coadapt.config.model import ExperimentConfig
from coadapt.config.presets import shipped_sweep_names, shipped_sweep_path
from coadapt.errors import CoadaptError, UserError
from coadapt.experiment.sweep.keys import (
    BASE_SOURCES,
    base_data,
    cell_config,
    check_key,
    flatten,
    slug,
)
from coadapt.learn.algorithms import algorithm_parts
from coadapt.store.checkpoints import config_fingerprint

#: The tables a sweep file may have.
SWEEP_TABLES = ("sweep", "base", "grid", "scenarios")


#: The keys of the ``[sweep]`` table.
SWEEP_KEYS = ("name", "description", "seeds_per_shard")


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
        so that the shard's parameter snapshots at the malfunction episodes land beside it.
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


#: A cell's folder name is one path part (at most 100 bytes, ``config_checks``); a longer name
#: keeps this many bytes of its start and a digest of the whole.
CELL_ID_KEPT = 87


def shorten_cell_id(cell_id: str) -> str:
    """``cell_id`` itself where it fits a folder name, else its first :data:`CELL_ID_KEPT`
    bytes, ``-`` and 8 hex digits of its sha256 (96 bytes)."""
    raw = cell_id.encode()
    if len(raw) <= 100:
        return cell_id
    digest = hashlib.sha256(raw).hexdigest()[:8]
    kept = raw[:CELL_ID_KEPT].decode(errors="ignore")  # never half a character
    return f"{kept}-{digest}"


def sweep_source(name_or_path: str | Path) -> tuple[str, str, Path | None]:
    """The text, a label and the folder of a sweep file, or of a shipped sweep by name."""
    if not str(name_or_path).strip():  # as a path, "" is the current folder
        raise UserError(
            f"the sweep is empty; give a TOML file or one of {', '.join(shipped_sweep_names())}"
        )
    path = Path(name_or_path)
    if path.is_dir():
        raise UserError(f"sweep file {str(path)!r} is a folder; give a TOML file")
    if path.is_file():
        try:
            return path.read_bytes().decode("utf-8"), str(path), path.parent
        except UnicodeDecodeError:
            raise UserError(f"sweep file {str(path)!r} is not UTF-8 text") from None
    name = str(name_or_path)
    shipped = shipped_sweep_path(name)
    if "/" not in name and not name.endswith(".toml") and shipped.is_file():
        return shipped.read_text(), name, None
    raise UserError(
        f"sweep {name!r} is neither a file nor a shipped sweep; give a path or one of "
        f"{', '.join(shipped_sweep_names()) or '(none)'}"
    )


def load_sweep(
    name_or_path: str | Path,
    seeds_per_shard: int | None = None,
    overrides: Sequence[str] = (),
) -> Sweep:
    """Read, validate and expand a sweep file (or a shipped sweep by name).

    ``seeds_per_shard`` overrides the file's ``[sweep] seeds_per_shard``; ``overrides``
    (``--set key=value``) are laid over its ``[base]``, so the grid and the scenarios still
    set the keys they vary.
    """
    text, label, folder = sweep_source(name_or_path)
    return parse_sweep(
        text, source=label, base_dir=folder, seeds_per_shard=seeds_per_shard, sets=overrides
    )


@dataclass
class _Scenario:
    name: str | None
    overrides: dict[str, Any] = field(default_factory=dict)


def parse_sweep(
    text: str,
    source: str = "sweep",
    base_dir: Path | None = None,
    seeds_per_shard: int | None = None,
    sets: Sequence[str] = (),
) -> Sweep:
    """Validate a sweep file's text and expand it; any problem is one :class:`CoadaptError`."""
    label = f"sweep {source!r}"
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{label} is not valid TOML: {exc}") from None
    except RecursionError:  # Python's TOML parser recurses once per nesting level
        raise UserError(f"{label} nests its values too deeply; flatten it") from None
    unknown = [k for k in raw if k not in SWEEP_TABLES]
    if unknown:
        raise UserError(f"{label}: unknown table {unknown[0]!r}; use {', '.join(SWEEP_TABLES)}")
    meta = raw.get("sweep", {})
    if not isinstance(meta, dict):
        raise UserError(f"{label}: [sweep] must be a table")
    bad = [k for k in meta if k not in SWEEP_KEYS]
    if bad:
        raise UserError(f"{label}: [sweep] key {bad[0]!r} is unknown; use {', '.join(SWEEP_KEYS)}")
    default_name = Path(source).stem if source.endswith(".toml") else source
    name = meta.get("name", default_name)
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9._-]+", name):
        raise UserError(f"{label}: [sweep] name must be letters, digits, '.', '_' or '-'")
    description = str(meta.get("description", ""))
    per_shard = meta.get("seeds_per_shard") if seeds_per_shard is None else seeds_per_shard
    if per_shard is not None and (
        not isinstance(per_shard, int) or isinstance(per_shard, bool) or per_shard < 1
    ):
        raise UserError(
            f"{label}: [sweep] seeds_per_shard must be a whole number >= 1, got {per_shard!r}"
        )

    # ----- base ---------------------------------------------------------------------------
    base = raw.get("base", {})
    if not isinstance(base, dict):
        raise UserError(f"{label}: [base] must be a table of config keys")
    base_values = base_data(base, f"{label}: [base]", base_dir)
    base_flat = flatten({k: v for k, v in base.items() if k not in BASE_SOURCES})
    for key in base_flat:
        check_key(key, f"{label}: [base]")
    for item in sets:  # --set key=value: a [base] layer
        key, value = parse_override(item)
        check_key(key, "--set")
        base_flat[key] = value

    # ----- grid ---------------------------------------------------------------------------
    grid_raw = raw.get("grid")
    grid: dict[str, list[Any]] = {}
    if grid_raw is not None:
        if not isinstance(grid_raw, dict):
            raise UserError(f"{label}: [grid] must be a table of key = [values]")
        grid = flatten(grid_raw)
        if not grid:
            raise UserError(
                f"{label}: [grid] is empty; add a key with a list of values, e.g. "
                '"trigger.mode" = ["detect", "oracle"], or remove the table'
            )
    for key, values in grid.items():
        check_key(key, f"{label}: [grid]")
        if not isinstance(values, list):
            raise UserError(
                f"{label}: [grid] key {key!r}: expected a list of values, e.g. {key} = "
                f"[{json.dumps(values)}]"
            )
        if not values:
            raise UserError(
                f"{label}: [grid] key {key!r} is an empty list; give at least one value"
            )
        seen = [json.dumps(v, sort_keys=True) for v in values]
        if len(set(seen)) != len(seen):
            raise UserError(f"{label}: [grid] key {key!r} lists a value twice")
    algorithms_axis = grid.pop("algorithms", None)
    if algorithms_axis is not None:
        for a in algorithms_axis:
            if not isinstance(a, str):
                raise UserError(f"{label}: [grid] key 'algorithms': {a!r} is not a name")
            try:
                algorithm_parts(a)
            except CoadaptError as exc:
                raise UserError(f"{label}: [grid] key 'algorithms': {exc}") from None
        algorithms_axis = [a.lower() for a in algorithms_axis]

    # ----- scenarios ----------------------------------------------------------------------
    scenarios_raw = raw.get("scenarios")
    scenarios: list[_Scenario] = []
    if scenarios_raw is not None:
        if not isinstance(scenarios_raw, list) or not scenarios_raw:
            raise UserError(
                f"{label}: scenarios must be [[scenarios]] tables, each with a name and overrides"
            )
        for position, item in enumerate(scenarios_raw):
            where = f"{label}: scenario {position + 1}"
            if not isinstance(item, dict):
                raise UserError(f"{where}: expected a [[scenarios]] table")
            sc_name = item.get("name")
            if not isinstance(sc_name, str) or not re.fullmatch(r"[A-Za-z0-9._-]+", sc_name):
                raise UserError(
                    f"{where}: give it a name of letters, digits, '.', '_' or '-' (name = \"...\")"
                )
            if any(s.name == sc_name for s in scenarios):
                raise UserError(f"{label}: two scenarios are named {sc_name!r}")
            overrides = flatten({k: v for k, v in item.items() if k != "name"})
            for key in overrides:
                check_key(key, f"{label}: scenario {sc_name!r}")
                if key in grid or (key == "algorithms" and algorithms_axis is not None):
                    raise UserError(
                        f"{label}: key {key!r} is set by both [grid] and scenario {sc_name!r}; "
                        "set it in one place"
                    )
            scenarios.append(_Scenario(sc_name, overrides))
    if not grid and algorithms_axis is None and not scenarios:
        raise UserError(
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
                parts.append(f"{short}={slug(value)}")
            full = "__".join(parts) or "default"
            cell_id = shorten_cell_id(full)
            unique, n = cell_id, 2
            while unique in used:  # shortened again where "-N" takes it past 100 bytes
                unique, n = shorten_cell_id(f"{full}-{n}"), n + 1
            used.add(unique)
            config = cell_config(
                base_values, base_flat, overrides, algorithms_axis, name, unique, label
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
