"""``coadapt sweep FILE`` (a grid of experiments, local or on Ray) and ``coadapt report DIR``.

Each command imports what it runs inside its function (start-up time; see ``coadapt.cli``).
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path
from typing import Any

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
from coadapt.errors import UserError


def _echo(message: str) -> None:
    typer.echo(message, err=True)


def _progress(event: dict[str, Any]) -> None:
    kind = event.get("event")
    if kind == "landed":
        host = f" on {event['host']}" if event.get("host") else ""
        _echo(
            f"[{event['done']}/{event['total']}] {event['shard']}: {event['seconds']:.1f} s{host}"
        )
    elif kind == "failed":
        _echo(f"FAILED {event['shard']}: {event['error']}")
    elif kind == "cell":
        _echo(f"  cell {event['cell']}: outputs written")


def sweep_command(
    file: str = typer.Argument(
        ...,
        help="A sweep TOML file, or a shipped sweep: smoke, study, stability, qmix-stability.",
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

    sweep = load_sweep(file, seeds_per_shard=seeds_per_shard)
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
        typer.echo(
            f"{sweep.name}: {len(sweep.cells)} cells, {len(sweep.shards)} shards, "
            f"{sweep.seed_episodes:,} seed-episodes"
        )
        for cell in sweep.cells:
            algorithms = ", ".join(cell.config.algorithms)
            typer.echo(f"  {cell.cell_id}  [{algorithms}]  {cell.overrides}")
        return

    def progress(event: dict[str, Any]) -> None:
        if event.get("event") == "started":  # printed once connected: errors stay one line
            _echo(
                f"sweep {sweep.name}: {len(sweep.cells)} cells, {len(sweep.shards)} shards on "
                f"--engine {engine} -> {root}"
            )
        else:
            _progress(event)

    summary = run_sweep(
        sweep, root, runner, resume=resume, progress=progress, keep_checkpoints=keep_checkpoints
    )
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


def report_command(
    directory: Path = typer.Argument(
        ..., help="A sweep's output folder (with index.json).", parser=checked_path
    ),
    out: Path | None = typer.Option(
        None, "--out", "-o", help="Report file (default DIR/report.html).", parser=checked_path
    ),
    force: bool = typer.Option(
        False, "--force", help="Overwrite an existing --out file (DIR/report.html always is)."
    ),
) -> None:
    """Build report.html for a sweep: per-scenario Table I, IQM, P(CA > base), recovery, optimum."""
    from coadapt.experiment.sweep import sweep_report
    from coadapt.pages.html import check_report_file

    if not directory.is_dir():
        raise UserError(f"{str(directory)!r} is not a folder; give a sweep's --out folder")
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
    typer.echo(str(sweep_report(directory, out)))


def register(app: typer.Typer) -> None:
    app.command("sweep")(sweep_command)
    app.command("report")(report_command)
