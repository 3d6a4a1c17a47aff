"""One shard: an algorithm trained for a batch of seeds, chunk by chunk, with checkpoints.

The host only slices the episode axis into chunks (for progress, checkpoints and I/O) and the
seed axis into shards (one single-threaded process per CPU core, where XLA runs these small
batched matrix products best). Neither changes a result: each seed's computation depends only
on the config and the seed. Where the shards run is :mod:`coadapt.experiment.engines`;
:func:`train` is the Python API ``coadapt.train`` (the local engine, results in memory).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from coadapt.errors import CoadaptError, NonFiniteError
from coadapt.experiment import prefix
from coadapt.experiment.checkpoints import (
    append_metrics,
    config_fingerprint,
    restore_state,
    save_checkpoint,
    save_params_snapshot,
    snapshot_path,
)
from coadapt.experiment.config import ExperimentConfig, validate

#: XLA settings for worker processes: one thread each, since seeds are sharded across cores.
SINGLE_THREAD_XLA = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
#: Accelerator platforms (``JAX_PLATFORMS``): one worker process then, not one per core.
ACCELERATORS = ("cuda", "gpu", "tpu", "rocm")

Progress = Callable[[dict[str, Any]], None]


@dataclass
class AlgorithmResult:
    """Per-episode metrics of one algorithm: arrays shaped (episodes, seeds, ...)."""

    algorithm: str
    seeds: list[int]
    metrics: dict[str, np.ndarray]


@dataclass
class Results:
    config: ExperimentConfig
    algorithms: dict[str, AlgorithmResult] = field(default_factory=dict)
    wall_seconds: float = 0.0

    def to_frame(self) -> Any:
        from coadapt.experiment.metrics import results_frame

        return results_frame(self)


def on_accelerator() -> bool:
    """Whether JAX is told (or, once imported, found) to run on an accelerator."""
    if os.environ.get("JAX_PLATFORMS", "").startswith(ACCELERATORS):
        return True
    try:
        import jax

        return bool(jax.default_backend() != "cpu")
    except Exception:  # pragma: no cover - jax always imports here
        return False


def worker_count(requested: int | None, n_items: int) -> int:
    """The worker processes for ``n_items`` shards: ``requested``, or (None or 0) one per core
    on the CPU and one on an accelerator; never more than ``n_items``, at least 1."""
    if requested is not None and requested < 0:
        raise CoadaptError(f"--workers must be 0 (one per core) or more, got {requested}")
    if requested:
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


def run_shard(
    config_json: str,
    algorithm: str,
    seeds: list[int],
    checkpoint: str | None,
    resume: bool,
    report: Callable[[dict[str, Any]], None] | None = None,
    stop_after_chunks: int | None = None,
) -> dict[str, np.ndarray]:
    """Train ``algorithm`` for ``seeds`` (vmapped) chunk by chunk; returns stacked metrics."""
    from coadapt.experiment import jax_cache

    jax_cache.enable()
    import jax

    from coadapt.experiment.config import make_trainer

    config = validate(json.loads(config_json))
    fingerprint = config_fingerprint(config)
    trainer = make_trainer(config, algorithm)
    state = trainer.init_batch(seeds)
    leaves = jax.tree_util.tree_leaves(state)
    done = 0
    collected: dict[str, list[np.ndarray]] = {}
    ckpt = Path(checkpoint) if checkpoint else None
    # A fork (experiment/prefix.py) is this shard's own checkpoint, written by its base.
    if ckpt is not None and ckpt.exists() and (resume or prefix.fork_file(ckpt)):
        meta, state, metrics = restore_state(ckpt, state, fingerprint, seeds=seeds)
        done = int(meta["episodes_done"])
        collected = {k: [v] for k, v in metrics.items()}
        if done:  # one chunk file for what came before, then this process's chunks
            append_metrics(ckpt, 0, done, metrics)
    fork = prefix.PrefixFork(
        config,
        algorithm,
        ckpt,
        np.asarray(trainer.base_weights),
        {"fingerprint": fingerprint, "seeds": seeds, "n_leaves": len(leaves)},
    )
    if done:
        fired = bool(collected and np.concatenate(collected["trigger_fired"]).any())
        fork.observe(done, fired, jax.tree_util.tree_leaves(state), collected)
    total = config.episodes
    chunk = config.run.chunk_episodes
    # Chunks also end at each scheduled malfunction episode, where the online parameters are
    # snapshotted (the policy "before" the malfunction, for render/evaluate). Chunk boundaries
    # never change results.
    boundaries = sorted({m.episode for m in config.malfunctions if 0 < m.episode < total})
    chunks_run = 0
    tracker = None
    if config.run.loggers and ckpt is not None:
        from coadapt.experiment.tracking import ShardTracker, tracking_dir

        tracker = ShardTracker(
            config.run.loggers, tracking_dir(ckpt), algorithm, seeds, done,
            config.model_dump(mode="json"), trainer.spec.n_agents,
        )  # fmt: skip
        if done and not resume:  # a fork: its base trained these episodes, for this shard too
            tracker.log_chunk({k: np.concatenate(v) for k, v in collected.items()}, 0)
    try:
        while done < total:
            next_stop = min([b for b in boundaries if b > done] + [total])
            length = min(chunk, next_stop - done)
            state, metrics = trainer.run_chunk(state, done, length)
            host = {k: np.asarray(v) for k, v in metrics.items()}
            # Before anything is saved: the last checkpoint stays the last good one.
            check_finite(algorithm, seeds, done, host, jax.tree_util.tree_leaves(state.params))
            for k, v in host.items():
                collected.setdefault(k, []).append(v)
            if tracker is not None:
                tracker.log_chunk(host, done)
            done += length
            chunks_run += 1
            if ckpt is not None:
                append_metrics(ckpt, done - length, done, host)  # append-only: linear in the run
                meta = {
                    "fingerprint": fingerprint,
                    "algorithm": algorithm,
                    "seeds": seeds,
                    "episodes_done": done,
                    "n_leaves": len(leaves),
                }
                host_leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(state)]
                save_checkpoint(ckpt, meta, host_leaves, {})
                fork.observe(done, bool(host["trigger_fired"].any()), host_leaves, collected)
                if done in boundaries:
                    params = [np.asarray(x) for x in jax.tree_util.tree_leaves(state.params)]
                    save_params_snapshot(snapshot_path(ckpt, done), meta, params)
                    fork.snapshot(done, params)
            if report is not None:
                tests = host["test_reward"].sum(axis=-1)  # team test reward per (episode, seed)
                tested = tests[~np.isnan(tests)]
                report(
                    {
                        "algorithm": algorithm,
                        "seeds": seeds,
                        "episodes_done": done,
                        "episodes_total": total,
                        "advanced": length,
                        "team_test_reward": float(tested[-len(seeds) :].mean())
                        if tested.size
                        else float("nan"),
                    }
                )
            if stop_after_chunks is not None and chunks_run >= stop_after_chunks:
                break
    finally:
        if tracker is not None:
            tracker.close()
    return {k: np.concatenate(v) for k, v in collected.items()}


def check_finite(
    algorithm: str,
    seeds: list[int],
    first_episode: int,
    metrics: dict[str, np.ndarray],
    params: list[Any],
) -> None:
    """The numerical guard: a non-finite TD loss (so a non-finite Q-value) or parameter stops
    the shard, naming the algorithm, the seed and the episode (host side, once per chunk)."""
    loss = metrics.get("loss")
    bad = ~np.isfinite(loss) if loss is not None else None
    if bad is not None and bad.any():
        episode, column = (int(i) for i in np.argwhere(bad.reshape(bad.shape[0], -1))[0])
        what, at = "TD loss", f"episode {first_episode + episode}"
    else:
        column = next(
            (int(np.argwhere(~np.isfinite(np.asarray(p)).reshape(len(seeds), -1))[0][0])
             for p in params if not np.isfinite(np.asarray(p)).all()),
            -1,
        )  # fmt: skip
        if column < 0:
            return
        last = first_episode + len(next(iter(metrics.values())))
        what, at = "network parameters", f"episodes {first_episode}..{last - 1}"
    kept = (
        f"the last good checkpoint (episode {first_episode}) is kept"
        if first_episode
        else "before its first checkpoint"
    )
    raise NonFiniteError(
        f"{algorithm} seed {seeds[column]}: the {what} became non-finite (NaN or inf) at {at}; "
        f"training stopped, {kept}; lower learning.lr or set learning.grad_clip_norm, then "
        "rerun with --force"
    )


def merge_results(
    config: ExperimentConfig, parts: list[tuple[str, list[int], dict[str, np.ndarray]]]
) -> Results:
    """``(algorithm, seeds, metrics)`` of every shard as one :class:`Results`, seed order kept
    as given (metrics are ``(episodes, seeds, ...)``, joined on the seed axis)."""
    results = Results(config=config)
    for algorithm in dict.fromkeys(a for a, _, _ in parts):
        mine = [(s, m) for a, s, m in parts if a == algorithm]
        merged = {k: np.concatenate([m[k] for _, m in mine], axis=1) for k in mine[0][1]}
        results.algorithms[algorithm] = AlgorithmResult(
            algorithm, [seed for s, _ in mine for seed in s], merged
        )
    return results


def train(
    config: ExperimentConfig,
    *,
    workers: int | None = None,
    checkpoint_dir: str | Path | None = None,
    resume: bool = False,
    progress: Progress | None = None,
    algorithms: list[str] | None = None,
) -> Results:
    """Run every algorithm of ``config`` for every seed; the Python API ``coadapt.train``.

    ``workers``: processes (default: ``config.run.workers``, 0 meaning one per core on the CPU
    and one on an accelerator). ``checkpoint_dir``: write a checkpoint per shard after every
    chunk; with ``resume``, continue from them.
    """
    from coadapt.experiment.engines import LocalEngine, ShardOutcome, plan_jobs

    if not isinstance(config, ExperimentConfig):
        config = validate(dict(config) if isinstance(config, Mapping) else config)
    seeds = config.seed_list
    n_workers = worker_count(workers if workers is not None else config.run.workers, len(seeds))
    shards = shard_seeds(seeds, n_workers)
    config_json = json.dumps(config.model_dump(mode="json"))
    root = Path(checkpoint_dir) if checkpoint_dir is not None else None
    algos = list(algorithms or config.algorithms)
    jobs = prefix.fork_order(plan_jobs(config_json, shards, algos, root, resume=resume), n_workers)
    outcomes: dict[str, ShardOutcome] = {}
    start = time.perf_counter()
    LocalEngine(n_workers, in_process=len(shards) == 1).run(
        jobs, lambda o: outcomes.__setitem__(o.shard_id, o), progress=progress
    )
    for job in jobs:
        raise_failure(outcomes[job.shard_id])
    ordered = [
        (job.algorithm, list(job.seeds), outcomes[job.shard_id].metrics or {})
        for algorithm in algos
        for job in jobs
        if job.algorithm == algorithm
    ]
    results = merge_results(config, ordered)
    results.wall_seconds = time.perf_counter() - start
    return results


def raise_failure(outcome: Any) -> None:
    """Re-raise a failed shard's error in the driver (its own exception where it has one)."""
    if outcome.exception is not None:
        raise outcome.exception
    if outcome.error is not None or outcome.metrics is None:
        raise CoadaptError(f"shard {outcome.shard_id} failed: {outcome.error}")
