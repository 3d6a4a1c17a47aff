"""The shared prefix: a base algorithm and its CA- variant train as one until a trigger fires.

VDN and CA-VDN (any base and its ``ca-`` variant) run the same program on the same data: they
differ only in what a trigger firing does to the relational network (Fig. 1c). Until the first
firing of any seed of a shard, their states and metrics are bit-identical. So the base shard,
as it trains, writes the CA- variant's checkpoint at the last chunk boundary before the first
firing (``meta["forked_from"]``), and the CA- shard resumes from it instead of training that
prefix again. With the oracle trigger that is the malfunction episode itself (a chunk
boundary); with ``detect`` it is the start of the chunk holding the first firing of any seed.
A run where nothing fires is the CA- variant's whole run.

Correctness rests on the fork being exactly the CA- run's own checkpoint, so every
interleaving is safe: the fork is created only where no checkpoint exists (an exclusive link),
a CA- shard that started on its own overwrites it with its own (identical) progress, and a
fork is only read by a shard of the same config and seeds. The CA- shard must start after the
base has passed the fork point to profit; :func:`fork_order` queues jobs so it does.
Engines whose workers do not share the disk (Ray) never fork.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol, TypeVar

import numpy as np

from coadapt.config.model import ExperimentConfig
from coadapt.errors import CoadaptError
from coadapt.store.checkpoints import (
    read_meta,
    save_checkpoint,
    save_params_snapshot,
    snapshot_path,
)

#: The ``meta`` key of a fork: the base algorithm whose prefix it is.
FORKED_FROM = "forked_from"


def ca_variant(algorithm: str) -> str | None:
    """``"vdn"`` -> ``"ca-vdn"``; None for a CA- algorithm (it has no variant of its own)."""
    key = algorithm.lower()
    return None if key.startswith("ca-") else f"ca-{key}"


def identical_start(base_weights: np.ndarray) -> bool:
    """Whether the CA- variant's relational network stays the base one while nothing fires:
    the CA update keeps ``max(support(no agent), base)``, and support of no agent is the
    identity (relations.support_matrix), so it must leave ``base`` unchanged bit for bit."""
    base = np.asarray(base_weights, np.float32)
    return bool(np.array_equal(np.maximum(np.eye(base.shape[0], dtype=np.float32), base), base))


def fork_file(path: Path) -> bool:
    """Whether the checkpoint at ``path`` is a fork (an unreadable file is not)."""
    try:
        return bool(read_meta(path).get(FORKED_FROM))
    except CoadaptError:
        return False


class PrefixFork:
    """Follows a base shard chunk by chunk and writes its CA- variant's fork checkpoint."""

    def __init__(
        self,
        config: ExperimentConfig,
        algorithm: str,
        checkpoint: Path | None,
        base_weights: np.ndarray,
        meta: Mapping[str, Any],
    ):
        variant = ca_variant(algorithm)
        self.target: Path | None = None
        # Only the run layout ``<root>/<algorithm>/seeds-<a>-<b>.npz`` forks (a temporary
        # checkpoint of a worker without the driver's disk does not).
        if (
            checkpoint is not None
            and variant is not None
            and variant in config.algorithms
            and checkpoint.parent.name == algorithm
            and identical_start(base_weights)
        ):
            self.target = checkpoint.parent.parent / variant / checkpoint.name
        self.variant = variant
        self.meta = {**meta, "algorithm": variant, FORKED_FROM: algorithm}
        self.total = config.episodes
        self.fired = False  # some seed's trigger fired at an episode already trained
        self.point = 0  # the latest episode whose state is shared, held below
        self.leaves: list[np.ndarray] | None = None
        self.metrics: dict[str, list[np.ndarray]] = {}

    @property
    def active(self) -> bool:
        return self.target is not None

    def observe(
        self,
        done: int,
        fired: bool,
        leaves: Sequence[np.ndarray],
        metrics: Mapping[str, Sequence[np.ndarray]],
    ) -> None:
        """After training up to ``done`` (``fired``: a firing at some episode before it);
        ``metrics``: each metric's chunks so far."""
        if self.target is None:
            return
        self.fired = self.fired or fired
        if self.fired:
            self._write(self.point, self.leaves, self.metrics)
            return
        # Copies: the device buffers behind ``leaves`` are donated to the next chunk.
        self.point, self.leaves = done, [np.array(x) for x in leaves]
        self.metrics = {k: list(v) for k, v in metrics.items()}  # the chunks up to ``done``
        if done >= self.total:
            self._write(done, self.leaves, self.metrics)

    def snapshot(self, episode: int, params: Sequence[np.ndarray]) -> None:
        """The CA- variant's parameter snapshot at a malfunction episode, while shared."""
        if self.target is None or self.fired:
            return
        path = snapshot_path(self.target, episode)
        meta = {**self.meta, "episodes_done": episode}
        try:
            save_params_snapshot(path, meta, params, exclusive=True)
        except FileExistsError:
            pass  # the variant's own (identical) snapshot, or an earlier fork's

    def _write(
        self, point: int, leaves: list[np.ndarray] | None, metrics: dict[str, list[np.ndarray]]
    ) -> None:
        target, self.target = self.target, None  # one fork per shard
        if target is None or leaves is None or point <= 0:
            return  # nothing shared (a firing in the first chunk)
        meta = {**self.meta, "episodes_done": point}
        # Inline metrics, in the one file created exclusively: never a chunk file, which could
        # replace one of a CA- shard that started on its own.
        inline = {k: np.concatenate(v) for k, v in metrics.items()}
        try:
            save_checkpoint(target, meta, leaves, inline, exclusive=True)
        except FileExistsError:
            pass  # the variant started on its own: its checkpoint is the same run


class _Job(Protocol):
    @property
    def config_json(self) -> str: ...
    @property
    def algorithm(self) -> str: ...
    @property
    def seeds(self) -> tuple[int, ...]: ...


Job = TypeVar("Job", bound=_Job)


def fork_order(jobs: Sequence[Job], workers: int) -> list[Job]:
    """``jobs`` with each CA- job queued ``workers`` places after its base (same config and
    seeds), so that with a first-in-first-out pool of ``workers`` it starts once its base has
    finished or is well on its way: then it resumes from the fork instead of starting over."""

    def key(job: _Job) -> tuple[str, tuple[int, ...]]:
        return job.config_json, tuple(job.seeds)

    bases = {
        key(j): j.algorithm
        for j in jobs
        if any(
            key(o) == key(j) and o.algorithm == ca_variant(j.algorithm) for o in jobs if o is not j
        )
    }
    waiting = [j for j in jobs if bases.get(key(j)) and j.algorithm == ca_variant(bases[key(j)])]
    queue = [j for j in jobs if not any(j is w for w in waiting)]
    for job in waiting:
        base_at = next(
            i for i, o in enumerate(queue) if key(o) == key(job) and o.algorithm == bases[key(job)]
        )
        queue.insert(min(base_at + max(workers, 1), len(queue)), job)
    return queue
