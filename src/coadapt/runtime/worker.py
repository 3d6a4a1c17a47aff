"""The shard worker: an algorithm trained for a batch of seeds, chunk by chunk, with
checkpoints.

The host only slices the episode axis into chunks (for progress, checkpoints and I/O) and the
seed axis into shards (one single-threaded process per CPU core, where XLA runs these small
batched matrix products best). Neither changes a result: each seed's computation depends only
on the config and the seed. Where the shards run is :mod:`coadapt.runtime.engines`; the
Python API ``coadapt.train`` is :func:`coadapt.experiment.run.train`.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

from coadapt.config.bridge import make_trainer
from coadapt.config.model import validate
from coadapt.errors import NonFiniteError
from coadapt.learn.chunk import run_chunk
from coadapt.runtime import jax_cache, prefix
from coadapt.runtime.tracking import ShardTracker, tracking_dir
from coadapt.store.checkpoints import (
    append_metrics,
    config_fingerprint,
    restore_state,
    save_checkpoint,
    save_params_snapshot,
    snapshot_path,
)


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
    jax_cache.enable()  # the engines' entry point has enabled it before JAX was imported
    config = validate(json.loads(config_json))
    fingerprint = config_fingerprint(config)
    trainer = make_trainer(config, algorithm)
    state = trainer.init_batch(seeds)
    leaves = jax.tree_util.tree_leaves(state)
    done = 0
    collected: dict[str, list[np.ndarray]] = {}
    ckpt = Path(checkpoint) if checkpoint else None
    # A fork (runtime/prefix.py) is this shard's own checkpoint, written by its base.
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
            state, metrics = run_chunk(trainer, state, done, length)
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
