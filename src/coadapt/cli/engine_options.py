"""The engine options shared by ``coadapt reproduce``/``train`` and ``coadapt sweep``."""

from __future__ import annotations

from typing import Annotated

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
