"""``coadapt sweep FILE`` (a grid of experiments, local or on Ray) and ``coadapt report DIR``
(a sweep's or a run's report, rebuilt from its folder).

Each command imports what it runs inside its function (start-up time; see ``coadapt.cli``).
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Any

import typer

from coadapt.cli.engine_options import (
    CONNECT_TIMEOUT,
    MAX_RETRIES,
    Address,
    ConnectTimeout,
    EngineName,
    GpusPerShard,
    Loggers,
    MaxRetries,
    make_engine,
    with_loggers,
)
from coadapt.cli.paths import checked_path
from coadapt.config.presets import shipped_sweep_names
from coadapt.errors import UserError


def _echo(message: str) -> None:
    typer.echo(message, err=True)


def sweep_command(
    file: str = typer.Argument(
        ...,
        metavar="FILE",
        help=f"A sweep TOML file, or a shipped sweep: {', '.join(shipped_sweep_names())}.",
    ),
    out: Path | None = typer.Option(
        None,
        "--out",
        "-o",
        help="Output folder (default: runs/sweeps/<name>).",
        parser=checked_path,
    ),
    engine: EngineName = "local",
    address: Address = None,
    resume: bool = typer.Option(
        False, "--resume", help="Continue a sweep in --out: skip landed shards, rerun the rest."
    ),
    workers: int | None = typer.Option(
        None,
        "--workers",
        "-w",
        help="Processes (local) or CPUs of the local Ray instance (default: one per core).",
    ),
    gpus_per_shard: GpusPerShard = 0.0,
    max_retries: MaxRetries = MAX_RETRIES,
    connect_timeout: ConnectTimeout = CONNECT_TIMEOUT,
    seeds_per_shard: int | None = typer.Option(
        None,
        "--seeds-per-shard",
        help="Seeds per shard, overriding the file's [sweep] seeds_per_shard (resume with the "
        "same value).",
    ),
    dry_run: bool = typer.Option(
        False, "--dry-run", help="Validate and list the cells and shards; run nothing."
    ),
    keep_checkpoints: bool = typer.Option(
        False,
        "--keep-checkpoints",
        help="Keep each shard's final training state in <cell>/checkpoints/ (local engine).",
    ),
    report: bool = typer.Option(
        True, "--report/--no-report", help="Build DIR/report.html when the sweep is complete."
    ),
    logger: Loggers = None,
    set_: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            metavar="KEY=VALUE",
            help="Override a [base] key of the sweep (repeatable); the grid and scenarios still "
            "set the keys they vary.",
        ),
    ] = None,
    as_json: bool = typer.Option(
        False, "--json", help="With --dry-run: print the cells and shards as one JSON object."
    ),
) -> None:
    """Expand a sweep file into cells and shards and run them (see docs/sweeps.md)."""
    from coadapt.experiment.sweep import (
        check_keep_checkpoints,
        check_out,
        default_out,
        load_sweep,
        run_sweep,
    )
    from coadapt.pages.html import check_report_file
    from coadapt.report.format import format_duration

    if as_json and not dry_run:
        raise UserError("--json lists a sweep without running it; add --dry-run")
    sweep = load_sweep(file, seeds_per_shard=seeds_per_shard, overrides=set_ or ())
    if logger:  # [run] keys: the sweep's fingerprint, and so --resume, ignore them
        cells = tuple(replace(c, config=with_loggers(c.config, logger)) for c in sweep.cells)
        sweep = replace(sweep, cells=cells)
    root = out if out is not None else default_out(sweep)
    if report and not dry_run:
        # Refused before anything runs, not once the sweep is done.
        check_report_file(
            root / "report.html",
            "remove or rename it, or add --no-report (and build the report with `coadapt "
            "report DIR --out FILE`)",
        )
    # Every option is checked before --dry-run lists anything: building an engine connects to
    # nothing (that is engine.start(), in run_sweep).
    runner = make_engine(
        engine,
        workers=workers,
        address=address,
        num_gpus=gpus_per_shard,
        max_retries=max_retries,
        connect_timeout=connect_timeout,
    )
    if dry_run:
        check_keep_checkpoints(runner, keep_checkpoints)
        # --out too: not a file, another kind of folder, or another sweep (this sweep's own
        # folder is fine: listing it is what a --resume would need).
        check_out(root, sweep, resume=True)
        _list_sweep(sweep, as_json)
        return

    from coadapt.runtime.progress import SweepProgress

    display = SweepProgress(len(sweep.shards))

    def progress(event: dict[str, Any]) -> None:
        if event.get("event") == "started":  # printed once connected: errors stay one line
            _echo(
                f"sweep {sweep.name}: {len(sweep.cells)} cells, {len(sweep.shards)} shards on "
                f"--engine {engine} -> {root}"
            )
            display.__enter__()
        else:
            display(event)

    try:
        summary = run_sweep(
            sweep, root, runner, resume=resume, progress=progress, keep_checkpoints=keep_checkpoints
        )
    finally:
        display.__exit__()
    rate = summary.seed_episodes_per_second
    _echo(
        f"{summary.shards_total} shards: {summary.shards_skipped} already landed, "
        f"{summary.shards_run} run, {len(summary.shards_failed)} failed in "
        f"{format_duration(summary.seconds)}"
        + (
            f" ({rate:,.0f} seed-episodes/s; shards: {summary.shard_cpu_seconds:,.0f} CPU-s)"
            if summary.shards_run
            else ""
        )
    )
    if summary.shards_failed:
        _echo(
            f"{len(summary.shards_failed)} shard(s) failed (see {root}/index.csv); rerun with --resume"
        )
        raise typer.Exit(1)
    if report:
        from coadapt.experiment.sweep import sweep_report

        path = sweep_report(root)
        _echo(f"report: {path}")


def _list_sweep(sweep: Any, as_json: bool) -> None:
    """``--dry-run``'s listing: a line per cell, or one JSON object."""
    import json

    cells = [
        {
            "cell": cell.cell_id,
            "scenario": cell.scenario,
            "algorithms": list(cell.config.algorithms),
            "overrides": cell.overrides,
            "seeds": cell.config.seeds,
            "episodes": cell.config.episodes,
            "shards": [
                {"id": s.shard_id, "algorithm": s.algorithm, "seeds": list(s.seeds)}
                for s in sweep.shards_of(cell.cell_id)
            ],
        }
        for cell in sweep.cells
    ]
    if as_json:
        summary = {"name": sweep.name, "shards": len(sweep.shards)}
        summary |= {"seed_episodes": sweep.seed_episodes, "cells": cells}
        typer.echo(json.dumps(summary, indent=2, default=str))
        return
    typer.echo(
        f"{sweep.name}: {len(sweep.cells)} cells, {len(sweep.shards)} shards, "
        f"{sweep.seed_episodes:,} seed-episodes"
    )
    for cell in cells:
        changes = ", ".join(f"{k}={v}" for k, v in cell["overrides"].items()) or "the [base]"
        typer.echo(f"  {cell['cell']}  [{', '.join(cell['algorithms'])}]  {changes}")


def report_command(
    directory: Path = typer.Argument(
        ...,
        help="A sweep's output folder (with index.json), or a run folder (with config.toml "
        "and metrics.parquet: the --out of reproduce/train, or a sweep's cell).",
        parser=checked_path,
    ),
    out: Path | None = typer.Option(
        None, "--out", "-o", help="Report file (default DIR/report.html).", parser=checked_path
    ),
    force: bool = typer.Option(
        False, "--force", help="Overwrite an existing --out file (DIR/report.html always is)."
    ),
) -> None:
    """Rebuild DIR/report.html from the files on disk, training nothing.

    A sweep: per-scenario Table I, IQM, P(CA > base), recovery, optimum. A run: its own report
    (Table I, figures, per-seed panels, the trigger's drop, the GIFs, the command).
    """
    from coadapt.experiment.outputs import is_run_folder, rebuild_report
    from coadapt.experiment.sweep import sweep_report
    from coadapt.experiment.sweep.store import INDEX_JSON
    from coadapt.pages.html import check_report_file

    if not directory.is_dir():
        raise UserError(f"{str(directory)!r} is not a folder; give a sweep's or a run's folder")
    run = is_run_folder(directory)
    if not run and not (directory / INDEX_JSON).is_file():
        raise UserError(
            f"{str(directory)!r} holds neither a sweep ({INDEX_JSON}) nor a finished run "
            "(config.toml and metrics.parquet); give a sweep's --out or a run's --out"
        )
    if out is not None and out.is_dir():
        raise UserError(f"--out {str(out)!r} is a folder; give the report's file name")
    own = directory / "report.html"
    if out is None:
        check_report_file(own, "remove or rename it, or give --out FILE")
    # lexists: a dangling link is the user's too.
    if out is not None and os.path.lexists(out) and not force and out.resolve() != own.resolve():
        raise UserError(
            f"--out {str(out)!r} exists; add --force to overwrite it, or choose another --out"
        )
    typer.echo(str(rebuild_report(directory, out) if run else sweep_report(directory, out)))


def register(app: typer.Typer) -> None:
    app.command("sweep")(sweep_command)
    app.command("report")(report_command)
