"""``coadapt train`` (any experiment config, same outputs as reproduce) and ``coadapt config``.

Each command imports what it runs inside its function (start-up time; see ``coadapt.cli``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from coadapt.cli.engine_options import (
    CONNECT_TIMEOUT,
    MAX_RETRIES,
    Address,
    ConnectTimeout,
    EngineName,
    GpusPerShard,
    JsonFlag,
    Loggers,
    MaxRetries,
    Overrides,
    Retries,
    RunOptions,
    preset_help,
    with_loggers,
)
from coadapt.cli.paths import checked_path
from coadapt.errors import UserError

config_app = typer.Typer(
    help="Show, list and validate experiment configs.",
    no_args_is_help=True,
)


def train(
    config: Annotated[
        Path | None,
        typer.Option(
            help="Experiment TOML (e.g. a run folder's config.toml).", parser=checked_path
        ),
    ] = None,
    preset: Annotated[
        str | None,
        typer.Option(metavar="NAME", help=preset_help("A shipped preset instead of --config")),
    ] = None,
    set_: Overrides = None,
    out: Annotated[
        Path | None,
        typer.Option(help="Run folder (default: runs/<config name>).", parser=checked_path),
    ] = None,
    resume: Annotated[
        bool, typer.Option("--resume", help="Continue the run in --out from its checkpoints.")
    ] = False,
    force: Annotated[
        bool, typer.Option("--force", help="Replace the run in --out (start over).")
    ] = False,
    workers: Annotated[
        int | None, typer.Option(help="Processes (default: one per CPU core).")
    ] = None,
    engine: EngineName = "local",
    address: Address = None,
    gpus_per_shard: GpusPerShard = 0.0,
    max_retries: MaxRetries = MAX_RETRIES,
    connect_timeout: ConnectTimeout = CONNECT_TIMEOUT,
    retries: Retries = 0,
    logger: Loggers = None,
    as_json: JsonFlag = False,
) -> None:
    """Train any experiment config and write the same outputs as `coadapt reproduce`."""
    from coadapt.cli.reproduce_cmd import run_and_report
    from coadapt.config.load import load_config

    if (config is None) == (preset is None):
        raise UserError("give exactly one of --config FILE or --preset NAME")
    experiment = with_loggers(load_config(config, set_, preset=preset), logger)
    target = out if out is not None else Path("runs") / experiment.name
    options = RunOptions(
        resume=resume, force=force, workers=workers, engine=engine, address=address,
        gpus_per_shard=gpus_per_shard, max_retries=max_retries,
        connect_timeout=connect_timeout, retries=retries,
    )  # fmt: skip
    run_and_report(experiment, target, options, as_json=as_json)


@config_app.command("show")
def show(
    name: Annotated[str, typer.Argument(metavar="NAME", help=preset_help("A shipped preset"))],
) -> None:
    """Print a shipped preset (TOML)."""
    from coadapt.config.presets import preset_text

    typer.echo(preset_text(name), nl=False)


@config_app.command("list")
def list_presets() -> None:
    """List the shipped presets, each with the first sentence of its description."""
    import shutil
    import textwrap

    from coadapt.config.presets import preset_names, preset_summary

    names = preset_names()
    column = max(len(name) for name in names) + 2
    width = max(shutil.get_terminal_size().columns, column + 30)
    for name in names:
        lines = textwrap.wrap(preset_summary(name), width - column) or [""]
        typer.echo(f"{name:<{column}}{lines[0]}")
        for line in lines[1:]:
            typer.echo(" " * column + line)


@config_app.command("validate")
def validate_file(
    file: Annotated[
        Path,
        typer.Argument(
            help="Experiment TOML to check, or a shipped preset (paper, quick, tiny, ...).",
            parser=checked_path,
        ),
    ],
    set_: Overrides = None,
) -> None:
    """Validate an experiment config; prints a one-line summary, or the first problem."""
    from coadapt.config.load import load_config
    from coadapt.config.presets import preset_names

    # A preset's name where no such file exists, as `train --preset` takes it.
    if not file.exists() and str(file) in preset_names():
        config = load_config(None, set_, preset=str(file))
    else:
        config = load_config(file, set_)
    malfunctions = ", ".join(f"{m.agent} {m.type} from {m.episode}" for m in config.malfunctions)
    typer.echo(
        f"{file}: valid ({config.name}: {', '.join(config.algorithms)}; {config.seeds} seeds x "
        f"{config.episodes} episodes; malfunctions: {malfunctions or 'none'})"
    )


def register(app: typer.Typer) -> None:
    app.command("train")(train)
    app.add_typer(config_app, name="config")
