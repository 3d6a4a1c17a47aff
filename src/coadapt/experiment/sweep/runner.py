"""Running a sweep: the shards that have not landed, on an engine, into a sweep folder."""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from coadapt.errors import CoadaptError, RunError, UserError
from coadapt.experiment.outputs import run_files, write_outputs
from coadapt.experiment.rundir import FolderKind, guard_out_dir
from coadapt.experiment.sweep.spec import Cell, Sweep
from coadapt.experiment.sweep.store import (
    INDEX_JSON,
    SWEEP_COPY,
    SweepIndex,
    cell_results,
    now_utc,
    read_index,
    shard_meta,
)
from coadapt.io import atomic_write_bytes, remove_temp_files
from coadapt.pages.html import check_report_file
from coadapt.pages.sweep_report import write_sweep_report
from coadapt.report.analysis import read_analysis
from coadapt.runtime.engines import Engine
from coadapt.runtime.jobs import Progress, ShardJob, ShardOutcome, worker_count
from coadapt.runtime.prefix import fork_order
from coadapt.store.checkpoints import (
    check_fingerprint,
    load_shard_result,
    remove_checkpoint,
    save_shard_result,
)
from coadapt.store.manifest import lock_run_folder, undo_created
from coadapt.store.provenance import read_run_config


def default_out(sweep: Sweep) -> Path:
    return Path("runs") / "sweeps" / sweep.name


def write_cell(root: Path, sweep: Sweep, cell: Cell, index: SweepIndex) -> None:
    """Write a finished cell's outputs (``coadapt reproduce``'s format) and mark it done."""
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


#: What a sweep folder holds (no --force: a sweep is continued, never replaced in place).
SWEEP_FOLDER = FolderKind("sweep", INDEX_JSON)


def check_keep_checkpoints(engine: Engine, keep_checkpoints: bool) -> None:
    """Checkpoints are kept only where the engine's workers write to this machine's disk."""
    if keep_checkpoints and not engine.shares_disk:
        raise UserError(
            f"--keep-checkpoints needs --engine local (--engine {engine.name}'s tasks may run "
            "on other machines and write no checkpoints here); drop it, or run the sweep locally"
        )


def check_out(root: Path, sweep: Sweep, resume: bool) -> dict[str, Any] | None:
    """Refuse to mix sweeps in one folder; return the previous index when resuming."""
    if not guard_out_dir(root, SWEEP_FOLDER, resume=resume):
        return None
    previous = read_index(root)
    if previous.get("fingerprint") != sweep.fingerprint:
        raise UserError(
            f"{str(root)!r} holds a sweep started from a different sweep file (its cells, "
            "seeds or configs changed); restore the file or choose another --out"
        )
    return previous


def _previous_cell(previous: dict[str, Any] | None, cell_id: str) -> dict[str, Any] | None:
    """The cell's entry in the index of an earlier run, if it was marked done there."""
    for entry in (previous or {}).get("cells", []):
        if entry.get("cell") == cell_id and entry.get("status") == "done":
            return dict(entry)
    return None


def _landed_shards(root: Path, sweep: Sweep) -> dict[str, dict[str, Any]]:
    """The metadata of every shard whose result file exists, each read and checked against
    the sweep (refused, naming the file, when unreadable or another config's); writes
    nothing."""
    landed = {}
    for shard in sweep.shards:
        path = root / shard.result_path
        if not path.is_file():
            continue
        meta, _ = load_shard_result(path)
        expected = shard_meta(sweep, shard)
        check_fingerprint(
            meta,
            expected.pop("fingerprint"),
            path,
            seeds=expected.pop("seeds"),
            also=expected,
            what="shard result",
            fix="delete it or choose another --out",
        )
        landed[shard.shard_id] = meta
    return landed


def outputs_whole(folder: Path, cell: Cell) -> bool:
    """Whether a written cell's outputs are all there and readable: every file
    :func:`~coadapt.experiment.outputs.write_outputs` writes is a file, and the ones read back
    (``config.toml``, ``analysis.json``, ``metrics.parquet``) parse. ``--resume`` rewrites a
    cell whose outputs are not (from its landed shard results)."""
    # evaluation.csv is `coadapt evaluate`'s, never written with the cell.
    # (and tracking/, the live loggers' folder, is not an output).
    expected = [
        p
        for p in run_files(folder, cell.config, [])
        if p.name not in ("evaluation.csv", "tracking")
    ]
    if not all(path.is_file() for path in expected):
        return False
    try:
        read_run_config(folder)
        read_analysis(folder)
        pq.read_metadata(folder / "metrics.parquet")
    except (OSError, ValueError, CoadaptError, pa.ArrowException):
        return False
    return True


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
    ``coadapt evaluate`` and ``render``. The folder is locked for the whole sweep, as a run
    folder is (:mod:`~coadapt.store.manifest`): a second writer is refused.
    """
    root = Path(out)
    check_keep_checkpoints(engine, keep_checkpoints)
    check_out(root, sweep, resume)  # refused before the engine starts: nothing written
    engine.start()
    lock = None
    try:
        # The run folders' lock: a second writer is refused with the holder's PID, and the
        # folder is checked again under it (another sweep may have written it meanwhile).
        lock, created = lock_run_folder(root)
        try:
            previous = check_out(root, sweep, resume)
            # The result files, not the old index, decide what has landed; every one is read
            # and checked before anything is written or printed: a refused resume (a damaged
            # or foreign shard result) leaves the folder as it was, its lock file included.
            landed_meta = _landed_shards(root, sweep)
            for cell in sweep.cells:  # found now, not once the cell's shards have trained
                check_report_file(
                    root / cell.cell_id / "report.html",
                    "remove or rename it, then rerun the sweep with --resume",
                )
        except BaseException:
            undo_created(root, created, lock)
            raise
        if progress is not None:
            progress({"event": "started", "engine": engine.name, "root": str(root)})
        index = SweepIndex(root, sweep, engine.name)
        if previous is not None:
            index.started_at = str(previous.get("started_at", index.started_at))
        skipped = 0
        for shard_id, meta in landed_meta.items():
            index.shards[shard_id].update(
                status="done",
                seconds=meta.get("seconds"),
                cpu_seconds=meta.get("cpu_seconds"),
                host=meta.get("host"),
                finished_at=meta.get("finished_at"),
            )
            skipped += 1
        if not (root / SWEEP_COPY).is_file():
            atomic_write_bytes(root / SWEEP_COPY, sweep.text.encode())
        index.save()
        cells_written = 0
        for cell in sweep.cells:
            if all(
                index.shards[s.shard_id]["status"] == "done" for s in sweep.shards_of(cell.cell_id)
            ):
                before = _previous_cell(previous, cell.cell_id)
                if before is not None and outputs_whole(root / cell.cell_id, cell):
                    # Written in an earlier run (its status is set only after the write).
                    index.cells[cell.cell_id].update(
                        status="done", report=before.get("report"), seconds=before.get("seconds")
                    )
                else:
                    # Never written, or damaged since (a file missing or unreadable): rewritten
                    # from the landed shard results, nothing retrained.
                    write_cell(root, sweep, cell, index)
                    cells_written += 1
                    if before is not None and progress is not None:
                        progress({"event": "cell", "cell": cell.cell_id})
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
        # A CA- shard resumes from its base's shared prefix (experiment/prefix.py).
        jobs = fork_order(jobs, worker_count(getattr(engine, "workers", None), len(jobs) or 1))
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
                raise RunError(f"shard {shard.shard_id} landed twice; this is a bug")
            if outcome.error is not None or outcome.metrics is None:
                entry.update(status="failed", error=outcome.error, host=outcome.host)
                failed.append(shard.shard_id)
                index.save()
                if progress is not None:
                    progress({"event": "failed", "shard": shard.shard_id, "error": outcome.error})
                return
            meta = {
                **shard_meta(sweep, shard),
                "seconds": round(outcome.seconds, 3),
                "cpu_seconds": round(outcome.cpu_seconds, 3),
                "host": outcome.host,
                "finished_at": now_utc(),
                "engine": engine.name,
            }
            save_shard_result(root / shard.result_path, meta, outcome.metrics)
            if not keep_checkpoints:
                # The full training state (replay buffers) is large; the landed result and the
                # shard's parameter snapshots at the malfunction episodes stay.
                remove_checkpoint(root / shard.checkpoint_path)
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
                left = sum(
                    len(s.seeds) * sweep.cell(s.cell_id).config.episodes
                    for s in sweep.shards
                    if index.shards[s.shard_id]["status"] != "done"
                )
                progress(
                    {
                        "event": "landed",
                        "shard": shard.shard_id,
                        "seconds": outcome.seconds,
                        "host": outcome.host,
                        "done": done,
                        "total": len(index.shards),
                        "seed_episodes": len(shard.seeds)
                        * sweep.cell(shard.cell_id).config.episodes,
                        "seed_episodes_left": left,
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

        # Where the workers write (the driver's own writes clean up after themselves).
        worker_folders = {(root / s.checkpoint_path).parent for s in pending}
        if jobs:
            try:
                engine.run(jobs, landed)
            finally:
                # A worker stopped mid-write (Ctrl-C stops the workers with SIGTERM; kill -9
                # before a resume) leaves its temp file; none runs now, the folder is locked.
                for folder in worker_folders:
                    remove_temp_files(folder)
        seconds = time.perf_counter() - start
    finally:
        if lock is not None:
            lock.release()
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


def sweep_report(root: str | Path, out: str | Path | None = None) -> Path:
    """``report.html`` of a sweep folder (see :mod:`coadapt.pages.sweep_report`)."""
    base = Path(root)
    return write_sweep_report(base, read_index(base), out)
