"""Trained greedy policies read back from a run folder's checkpoints (or retrained to them)."""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import numpy as np

from coadapt.config.bridge import host_schedule, make_trainer, state_template
from coadapt.config.model import ExperimentConfig
from coadapt.errors import UserError
from coadapt.io import folder_holder
from coadapt.learn.chunk import run_chunk
from coadapt.runtime.jobs import shard_name
from coadapt.store.checkpoints import (
    check_algorithm,
    check_fingerprint,
    check_leaves,
    existing_shards,
    is_params_snapshot,
    load_checkpoint,
    load_params_snapshot,
    metrics_chunk_owner,
    snapshot_path,
)
from coadapt.store.provenance import read_run_config


@dataclass
class Policy:
    """Greedy policies of one shard: ``params`` batched over ``seeds`` (TrainState.params),
    trained for ``episodes_done`` episodes; ``source`` is the file they came from."""

    algorithm: str
    seeds: list[int]
    params: Any
    episodes_done: int
    source: Path
    recomputed: bool = False

    def for_seed(self, seed: int) -> Any:
        index = self.seeds.index(seed)
        return jax.tree_util.tree_map(lambda x: x[index], self.params)


def read_policy_file(path: Path, config: ExperimentConfig, algorithm: str | None = None) -> Policy:
    """A shard checkpoint (``seeds-*.npz``) or a parameter snapshot (``*.params-ep*.npz``)."""
    if not path.exists():
        raise UserError(f"checkpoint {str(path)!r} does not exist; check the path")
    if not path.is_file():
        raise UserError(
            f"checkpoint {str(path)!r} is not a file; give a checkpoint (.npz) in the run's "
            "checkpoints/ folder"
        )
    if path.suffix != ".npz":
        raise UserError(
            f"{str(path)!r} is not a checkpoint; give a .npz file from the run's checkpoints/ "
            "folder (seeds-<a>-<b>.npz, or seeds-<a>-<b>.params-ep<M>.npz)"
        )
    if metrics_chunk_owner(path) is not None:
        raise UserError(
            f"{str(path)!r} holds a chunk of a shard's metrics, not a policy; give the shard's "
            "checkpoint (seeds-<a>-<b>.npz) or a parameter snapshot (*.params-ep<M>.npz)"
        )
    is_snapshot = is_params_snapshot(path)
    if is_snapshot:
        meta, leaves = load_params_snapshot(path)
    else:
        meta, leaves, _ = load_checkpoint(path, with_metrics=False)
    check_fingerprint(
        meta,
        config,
        path,
        fix="pass a checkpoint of this run folder (or restore its config.toml, if edited)",
    )
    name = str(meta["algorithm"])
    retrain = "restore it, or retrain the run (--force)"
    if algorithm is not None:
        check_algorithm(meta, algorithm, path, fix=retrain)
    seeds = [int(s) for s in meta["seeds"]]
    _, structure = state_template(config, name, seeds)
    target = structure.params if is_snapshot else structure
    treedef = jax.tree_util.tree_structure(target)
    check_leaves(path, leaves, target, fix=retrain)
    tree = jax.tree_util.tree_unflatten(treedef, [np.asarray(x) for x in leaves])
    params = tree if is_snapshot else tree.params
    return Policy(name, seeds, params, int(meta["episodes_done"]), path)


def _retrain_params(config: ExperimentConfig, algorithm: str, seeds: list[int], until: int) -> Any:
    """Train one shard from scratch to episode ``until`` (chunked like shards.run_shard)."""
    trainer = make_trainer(config, algorithm)
    state = trainer.init_batch(seeds)
    done = 0
    while done < until:
        length = min(config.run.chunk_episodes, until - done)
        state, _ = run_chunk(trainer, state, done, length)
        done += length
    return state.params


def load_policies(
    out_dir: str | os.PathLike[str],
    algorithm: str,
    when: str = "after",
    *,
    config: ExperimentConfig | None = None,
    log: Callable[[str], None] | None = None,
    seed: int | None = None,
) -> list[Policy]:
    """Every shard's policies of ``algorithm`` (only the shard of ``seed`` if given): ``after``
    = the final checkpoints (training must have finished), ``before`` = the parameters at the
    first malfunction episode (the shard's snapshot; retrained from scratch, deterministically,
    if the snapshot is missing).
    """
    out = Path(out_dir)
    config = config if config is not None else read_run_config(out)
    if algorithm not in config.algorithms:
        raise UserError(
            f"this run has no {algorithm!r}; choose one of {', '.join(config.algorithms)}"
        )
    if when not in ("before", "after"):
        raise UserError(f"--when must be 'before' or 'after', got {when!r}")
    shards = existing_shards(out / "checkpoints", algorithm)
    holder = folder_holder(out)
    if not shards:
        raise UserError(
            f"{str(out)!r} has no checkpoints of {algorithm} yet; "
            + (
                f"it is being trained (PID {holder}): wait for its first checkpoint"
                if holder is not None
                else "train it first (or --resume)"
            )
        )
    split = host_schedule(config).first_malfunction()
    policies = []

    def named_seeds(seeds: list[int], path: Path, first: int, last: int) -> list[int]:
        # A file copied over another would count its seeds twice in every statistic.
        if list(seeds) != list(range(first, last + 1)):
            raise UserError(
                f"{str(path)!r} holds seeds {shard_name(list(seeds))}, but its name says "
                f"seeds {shard_name(list(range(first, last + 1)))}: it was copied or renamed; "
                "restore the run's own file (or train again)"
            )
        return seeds

    for (first, last), path in shards.items():
        if seed is not None and not first <= seed <= last:
            continue
        if when == "after":
            policy = read_policy_file(path, config, algorithm)
            named_seeds(list(policy.seeds), path, first, last)
            if policy.episodes_done < config.episodes:
                raise UserError(
                    f"{algorithm} seeds {shard_name(policy.seeds)} trained only "
                    f"{policy.episodes_done} of {config.episodes} episodes; "
                    + (
                        f"the run is still training (PID {holder}): wait for it to finish"
                        if holder is not None
                        else "finish the run with --resume first"
                    )
                )
            policies.append(policy)
            continue
        if split is None:
            raise UserError(
                "this run schedules no malfunction during training, so there is no 'before'; "
                "use --when after"
            )
        snapshot = snapshot_path(path, split)
        if snapshot.is_file():
            policy = read_policy_file(snapshot, config, algorithm)
            named_seeds(list(policy.seeds), snapshot, first, last)
            policies.append(policy)
            continue
        meta, _, _ = load_checkpoint(path, with_metrics=False)
        seeds = named_seeds([int(s) for s in meta["seeds"]], path, first, last)
        if log is not None:
            log(
                f"no parameter snapshot at episode {split} for {algorithm} seeds "
                f"{shard_name(seeds)}; retraining them to it from scratch (deterministic)"
            )
        params = _retrain_params(config, algorithm, seeds, split)
        policies.append(Policy(algorithm, seeds, params, split, path, recomputed=True))
    return policies
