"""The engine options shared by ``coadapt reproduce``/``train`` and ``coadapt sweep``."""

from __future__ import annotations

from typing import Annotated, Any

import typer

from coadapt.experiment.defaults import CONNECT_TIMEOUT, MAX_RETRIES

__all__ = ["CONNECT_TIMEOUT", "MAX_RETRIES", "Address", "ConnectTimeout", "EngineName"]
__all__ += ["GpusPerShard", "MaxRetries", "Retries"]

EngineName = Annotated[
    str, typer.Option("--engine", help="local (processes) or ray (one Ray task per shard).")
]
Address = Annotated[
    str | None,
    typer.Option(
        "--address",
        help="Ray cluster: auto, HOST:6379 or ray://HOST:10001. Without it, --engine ray "
        "starts a local Ray instance.",
    ),
]
GpusPerShard = Annotated[
    float, typer.Option("--gpus-per-shard", help="GPUs each Ray task requests (fractions allowed).")
]
MaxRetries = Annotated[
    int, typer.Option("--max-retries", help="Ray retries of a shard whose worker died.")
]
ConnectTimeout = Annotated[
    float, typer.Option("--connect-timeout", help="Seconds to wait for the Ray cluster's port.")
]
Retries = Annotated[
    int,
    typer.Option(
        "--retries",
        help="Local engine: times to rerun the unfinished shards, from their checkpoints, when "
        "a worker process dies (0: stop and say --resume).",
    ),
]

__all__ += ["Loggers", "with_loggers"]

Loggers = Annotated[
    list[str] | None,
    typer.Option(
        "--logger",
        metavar="BACKEND",
        help="Live tracking while it trains: csv, tensorboard, wandb or mlflow (repeatable; "
        "docs/tracking.md).",
    ),
]


def with_loggers(config: Any, loggers: list[str] | None) -> Any:
    """``config`` with ``run.loggers`` set from ``--logger`` (checked as the config checks it),
    refused before anything is written if a backend's package is missing."""
    if not loggers:
        return config
    from coadapt.experiment.config import validate
    from coadapt.experiment.tracking import check_installed

    data = config.model_dump(mode="json")
    data["run"]["loggers"] = list(dict.fromkeys(loggers))
    checked = validate(data)
    check_installed(checked.run.loggers)
    return checked
