"""The job types that engines and workers share: a shard's job and outcome, the progress
callback, the worker count, the seed shards, and the XLA flags of a worker.

A leaf: it imports nothing of coadapt's JAX layers, so a script may import
:data:`SINGLE_THREAD_XLA` from here before it imports JAX.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from coadapt.errors import ShardFailed, UserError

#: XLA settings for worker processes: one thread each, since seeds are sharded across cores.
SINGLE_THREAD_XLA = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
#: Accelerator platforms (``JAX_PLATFORMS``): one worker process then, not one per core.
ACCELERATORS = ("cuda", "gpu", "tpu", "rocm")

#: What receives a shard's chunk events (``runtime.worker.run_shard``'s ``report``).
Progress = Callable[[dict[str, Any]], None]


@dataclass(frozen=True)
class ShardJob:
    """What a worker needs to train one shard; small and picklable."""

    shard_id: str
    config_json: str
    algorithm: str
    seeds: tuple[int, ...]
    checkpoint: str | None = None
    #: Set XLA_FLAGS to single-threaded CPU XLA in the worker before it imports JAX.
    single_thread_xla: bool = True
    #: Continue from ``checkpoint`` if it exists (else it is overwritten).
    resume: bool = True
    #: Checkpoint in a temporary folder of the worker and return the files (by name) in the
    #: outcome: for engines whose workers do not share the driver's disk.
    return_files: bool = False


@dataclass
class ShardOutcome:
    shard_id: str
    metrics: dict[str, np.ndarray] | None
    seconds: float
    host: str
    pid: int
    error: str | None = None
    #: CPU time of the worker process for the shard (all its threads): unlike ``seconds`` it
    #: does not grow when other processes compete for the cores.
    cpu_seconds: float = 0.0
    #: The checkpoint files of a ``return_files`` job: file name -> bytes.
    files: dict[str, bytes] = dataclasses.field(default_factory=dict)
    #: The exception of a shard that failed in a local worker (re-raised by
    #: ``experiment.run.train``).
    exception: BaseException | None = None


OnResult = Callable[[ShardOutcome], None]


def on_accelerator() -> bool:
    """Whether JAX is told (or, once imported, found) to run on an accelerator."""
    if os.environ.get("JAX_PLATFORMS", "").startswith(ACCELERATORS):
        return True
    try:
        # Here, not at the top: this leaf imports no JAX (scripts import it before JAX).
        import jax

        return bool(jax.default_backend() != "cpu")
    except Exception:  # pragma: no cover - jax always imports here
        return False


def check_workers(workers: int | None) -> None:
    """The one rule of a worker count (``--workers``, ``workers=``, ``RayEngine(workers=)``): at
    least 1, or None for the default (a config's ``run.workers``, where 0 means that default)."""
    if workers is not None and workers < 1:
        raise UserError(f"--workers must be at least 1, got {workers}")


def worker_count(requested: int | None, n_items: int) -> int:
    """The worker processes for ``n_items`` shards: ``requested`` (:func:`check_workers`), or
    (None) one per core on the CPU and one on an accelerator; never more than ``n_items``, at
    least 1."""
    check_workers(requested)
    if requested is not None:
        chosen = requested
    else:
        chosen = 1 if on_accelerator() else (os.cpu_count() or 1)
    return max(1, min(chosen, n_items))


def shard_seeds(seeds: list[int], workers: int) -> list[list[int]]:
    """Contiguous, near-equal shards of the seed list."""
    workers = max(1, min(workers, len(seeds)))
    bounds = np.linspace(0, len(seeds), workers + 1).round().astype(int)
    return [seeds[a:b] for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]


def shard_name(seeds: list[int] | tuple[int, ...]) -> str:
    return f"{seeds[0]}-{seeds[-1]}" if len(seeds) > 1 else str(seeds[0])


def raise_failure(outcome: Any) -> None:
    """Re-raise a failed shard's error in the driver (its own exception where it has one)."""
    if outcome.exception is not None:
        raise outcome.exception
    if outcome.error is not None or outcome.metrics is None:
        raise ShardFailed(f"shard {outcome.shard_id} failed: {outcome.error}")
