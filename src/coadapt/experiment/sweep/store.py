"""A sweep folder's records: the landed shard results and the index (``index.json``,
``index.csv``), written only by the driver, atomically.
"""

from __future__ import annotations

import csv
import io
import json
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ValidationError, field_validator

from coadapt.errors import UserError
from coadapt.experiment.sweep.spec import Cell, Shard, Sweep
from coadapt.io import atomic_write_bytes
from coadapt.store.checkpoints import config_fingerprint, load_shard_result
from coadapt.store.metrics import AlgorithmResult, Results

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


def shard_meta(sweep: Sweep, shard: Shard) -> dict[str, Any]:
    return {
        "shard": shard.shard_id,
        "cell": shard.cell_id,
        "algorithm": shard.algorithm,
        "seeds": list(shard.seeds),
        "fingerprint": config_fingerprint(sweep.cell(shard.cell_id).config),
    }


def now_utc() -> str:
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
        self.started_at = now_utc()

    def to_json(self) -> dict[str, Any]:
        return {
            "version": INDEX_VERSION,
            "sweep": self.sweep.name,
            "description": self.sweep.description,
            "source": self.sweep.source,
            "fingerprint": self.sweep.fingerprint,
            "engine": self.engine,
            "started_at": self.started_at,
            "updated_at": now_utc(),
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
        atomic_write_bytes(self.root / INDEX_JSON, text.encode())
        atomic_write_bytes(self.root / INDEX_CSV, self.to_csv().encode())


def read_index(root: str | Path) -> dict[str, Any]:
    path = Path(root) / INDEX_JSON
    if not path.is_file():
        raise UserError(
            f"{str(root)!r} holds no sweep ({INDEX_JSON} is missing); run `coadapt sweep FILE "
            "--out DIR` first"
        )
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise UserError(
            f"{str(path)!r} is not UTF-8 text, so not a sweep index; {_REBUILD}"
        ) from None
    except json.JSONDecodeError as exc:
        raise UserError(f"{str(path)!r} is not valid JSON ({exc}); {_REBUILD}") from None
    try:
        _IndexShape.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(p) for p in err["loc"]) or "the file"
        raise UserError(
            f"{str(path)!r} is not a coadapt sweep index ({where}: {err['msg']}); {_REBUILD}"
        ) from None
    return dict(data)


#: An index that cannot be read cannot be resumed either (--resume reads it too).
_REBUILD = "restore it, or run the sweep again into another --out"


class _CellShape(BaseModel, extra="allow"):
    """What the sweep's readers take from a cell entry (:class:`SweepIndex` writes more)."""

    cell: str
    status: str | None = None
    scenario: str | None = None
    overrides: dict[str, Any] = {}
    algorithms: list[str] = []
    report: str | None = None

    @field_validator("cell")
    @classmethod
    def _inside_the_sweep(cls, name: str) -> str:
        if name in ("", ".", "..") or "/" in name:
            raise ValueError("a cell is a folder name inside the sweep's folder")
        return name


class _ShardShape(BaseModel, extra="allow"):
    status: str | None = None
    seconds: float | None = None
    cpu_seconds: float | None = None


class _IndexShape(BaseModel, extra="allow"):
    """``index.json`` as the resume check and the sweep report read it."""

    cells: list[_CellShape] = []
    shards: list[_ShardShape] = []
    sweep: str | None = None
    description: str | None = None
    engine: str | None = None
    seed_episodes: int = 0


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
