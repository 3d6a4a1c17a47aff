"""The engine options shared by ``coadapt reproduce``/``train`` and ``coadapt sweep``, and the
engine they name (:func:`make_engine`)."""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Annotated, Literal

import typer

from coadapt.config.presets import preset_names
from coadapt.defaults import CONNECT_TIMEOUT, MAX_RETRIES
from coadapt.errors import UserError

if TYPE_CHECKING:
    from coadapt.config.model import ExperimentConfig
    from coadapt.runtime.engines import Engine

__all__ = ["CONNECT_TIMEOUT", "ENGINES", "MAX_RETRIES", "Address", "ConnectTimeout"]
__all__ += ["EngineName", "GpusPerShard", "MaxRetries", "Overrides", "Retries", "RunOptions"]
__all__ += ["JsonFlag", "make_engine", "preset_help"]

ENGINES = ("local", "ray")

EngineName = Annotated[
    Literal["local", "ray"],
    typer.Option("--engine", help="local (processes) or ray (one Ray task per shard)."),
]
Overrides = Annotated[
    list[str] | None,
    typer.Option(
        "--set",
        metavar="KEY=VALUE",
        help="Override a config key, e.g. --set learning.lr=3e-4 (repeatable).",
    ),
]


JsonFlag = Annotated[
    bool,
    typer.Option(
        "--json", help="Print the results as one JSON object on stdout (progress stays on stderr)."
    ),
]


def preset_help(what: str) -> str:
    """``--preset``'s help, naming every shipped preset."""
    return f"{what}: {', '.join(preset_names())} (`coadapt config list`)."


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


@dataclass(frozen=True, kw_only=True)
class RunOptions:
    """How ``coadapt train`` and ``coadapt reproduce`` run a config into a run folder: the
    options the two commands share, checked once here."""

    resume: bool = False
    force: bool = False
    workers: int | None = None
    engine: str = "local"
    address: str | None = None
    gpus_per_shard: float = 0.0
    max_retries: int = MAX_RETRIES
    connect_timeout: float = CONNECT_TIMEOUT
    retries: int = 0

    def __post_init__(self) -> None:
        if self.workers is not None and self.workers < 1:
            raise UserError(f"--workers must be at least 1, got {self.workers}")
        if self.retries < 0:
            raise UserError(f"--retries must be at least 0, got {self.retries}")

    @property
    def named_engine(self) -> bool:
        """Whether the options name an engine other than the local one run_experiment builds
        itself (in the driver's process for one shard)."""
        return self.engine != "local" or self.address is not None or self.gpus_per_shard != 0

    def make_engine(self) -> Engine:
        return make_engine(
            self.engine,
            workers=self.workers,
            address=self.address,
            num_gpus=self.gpus_per_shard,
            max_retries=self.max_retries,
            connect_timeout=self.connect_timeout,
        )


def make_engine(
    engine: str,
    *,
    workers: int | None = None,
    address: str | None = None,
    num_gpus: float = 0.0,
    max_retries: int = MAX_RETRIES,
    connect_timeout: float = CONNECT_TIMEOUT,
) -> Engine:
    """The engine named on the command line."""
    # Here, not at the top: the command line imports the engines only for a command that runs.
    from coadapt.runtime.engines import LocalEngine, check_engine_options
    from coadapt.runtime.ray_engine import RayEngine

    if engine == "local":
        check_engine_options(num_gpus, max_retries, connect_timeout)  # RayEngine checks its own
        if address is not None:
            raise UserError("--address needs --engine ray")
        if num_gpus != 0:
            raise UserError("--gpus-per-shard needs --engine ray (local workers use the CPUs)")
        return LocalEngine(workers)
    if engine == "ray":
        return RayEngine(
            address,
            workers=workers,
            num_gpus=num_gpus,
            max_retries=max_retries,
            connect_timeout=connect_timeout,
        )
    raise UserError(f"unknown engine {engine!r}; use one of {', '.join(ENGINES)}")


__all__ += ["LoggerBackend", "Loggers", "with_loggers"]


class LoggerBackend(enum.StrEnum):
    """``--logger``'s choices (an enum: typer lists no ``Literal`` inside a list)."""

    csv = "csv"
    tensorboard = "tensorboard"
    wandb = "wandb"
    mlflow = "mlflow"


Loggers = Annotated[
    list[LoggerBackend] | None,
    typer.Option(
        "--logger",
        metavar="<csv|tensorboard|wandb|mlflow>",
        help="Live tracking while it trains (repeatable; docs/tracking.md).",
    ),
]


def with_loggers(config: ExperimentConfig, loggers: Sequence[str] | None) -> ExperimentConfig:
    """``config`` with ``run.loggers`` set from ``--logger`` (checked as the config checks it),
    refused before anything is written if a backend's package is missing."""
    if not loggers:
        return config
    # Inside: the config model and the tracking module cost `coadapt --help` its start-up.
    from coadapt.config.model import validate
    from coadapt.runtime.tracking import check_installed

    data = config.model_dump(mode="json")
    data["run"]["loggers"] = list(dict.fromkeys(str(backend) for backend in loggers))
    checked = validate(data)
    check_installed(checked.run.loggers)
    return checked
