"""Drive the compiled trainer: shards of seeds across processes, chunks, checkpoints, resume.

The host only slices the episode axis into chunks (for progress, checkpoints and I/O) and the
seed axis into shards (one single-threaded process per CPU core, where XLA runs these small
batched matrix products best). Neither changes a result: each seed's computation depends only
on the config and the seed.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from coadapt.errors import CoadaptError
from coadapt.experiment.config import ExperimentConfig, validate

#: XLA settings for worker processes: one thread each, since seeds are sharded across cores.
SINGLE_THREAD_XLA = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"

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


def config_fingerprint(config: ExperimentConfig) -> str:
    """A hash of everything that changes a result (the ``run`` section and name do not)."""
    data = config.model_dump(mode="json")
    data.pop("run", None)
    data.pop("name", None)
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def default_workers(n_seeds: int) -> int:
    """One process per core on the CPU, one process on an accelerator."""
    if os.environ.get("JAX_PLATFORMS", "").startswith(("cuda", "gpu", "tpu")):
        return 1
    try:
        import jax

        if jax.default_backend() != "cpu":
            return 1
    except Exception:  # pragma: no cover - jax always imports here
        pass
    return max(1, min(n_seeds, os.cpu_count() or 1))


def shard_seeds(seeds: list[int], workers: int) -> list[list[int]]:
    """Contiguous, near-equal shards of the seed list."""
    workers = max(1, min(workers, len(seeds)))
    bounds = np.linspace(0, len(seeds), workers + 1).round().astype(int)
    return [seeds[a:b] for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]


# ----- checkpoints ---------------------------------------------------------------------------
def _atomic_savez(path: Path, arrays: dict[str, np.ndarray]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp-{os.getpid()}")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)  # type: ignore[arg-type]
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def shard_checkpoint_path(root: Path, algorithm: str, seeds: list[int]) -> Path:
    return root / algorithm / f"seeds-{seeds[0]}-{seeds[-1]}.npz"


def snapshot_path(checkpoint: Path, episode: int) -> Path:
    """Where the online parameters of a shard are kept at a malfunction episode."""
    return checkpoint.with_name(f"{checkpoint.stem}.params-ep{episode}.npz")


def load_params_snapshot(path: Path) -> tuple[dict[str, Any], list[np.ndarray]]:
    """``(meta, leaves)`` of :func:`snapshot_path`; unflatten with ``TrainState.params``."""
    with np.load(path, allow_pickle=False) as data:
        meta = json.loads(str(data["meta"]))
        n = sum(1 for k in data.files if k.startswith("params/"))
        return meta, [data[f"params/{i}"] for i in range(n)]


def save_checkpoint(
    path: Path, meta: dict[str, Any], state_leaves: list[np.ndarray], metrics: dict[str, np.ndarray]
) -> None:
    arrays: dict[str, np.ndarray] = {"meta": np.array(json.dumps(meta))}
    arrays.update({f"state/{i}": leaf for i, leaf in enumerate(state_leaves)})
    arrays.update({f"metrics/{k}": v for k, v in metrics.items()})
    _atomic_savez(path, arrays)


def load_checkpoint(path: Path) -> tuple[dict[str, Any], list[np.ndarray], dict[str, np.ndarray]]:
    """Read a shard checkpoint; a truncated or foreign file is refused clearly."""
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            leaves = [data[f"state/{i}"] for i in range(int(meta["n_leaves"]))]
            metrics = {k[8:]: data[k] for k in data.files if k.startswith("metrics/")}
    except Exception as exc:
        raise CoadaptError(
            f"checkpoint {str(path)!r} is corrupt or unreadable ({type(exc).__name__}); "
            "delete it or rerun with --force"
        ) from None
    return meta, leaves, metrics


# ----- one shard -----------------------------------------------------------------------------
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
    import jax

    from coadapt.learn.trainer import Trainer

    config = validate(json.loads(config_json))
    fingerprint = config_fingerprint(config)
    trainer = Trainer(config, algorithm)
    state = trainer.init_batch(seeds)
    leaves, treedef = jax.tree_util.tree_flatten(state)
    done = 0
    collected: dict[str, list[np.ndarray]] = {}
    ckpt = Path(checkpoint) if checkpoint else None
    if ckpt is not None and resume and ckpt.exists():
        meta, saved, metrics = load_checkpoint(ckpt)
        if meta.get("fingerprint") != fingerprint or meta.get("seeds") != seeds:
            raise CoadaptError(
                f"checkpoint {str(ckpt)!r} belongs to another config or seed set; "
                "use a new --out folder or --force to start over"
            )
        if len(saved) != len(leaves) or any(
            a.shape != b.shape for a, b in zip(saved, leaves, strict=True)
        ):
            raise CoadaptError(
                f"checkpoint {str(ckpt)!r} does not match this trainer; rerun with --force"
            )
        state = jax.tree_util.tree_unflatten(treedef, [jax.numpy.asarray(a) for a in saved])
        done = int(meta["episodes_done"])
        collected = {k: [v] for k, v in metrics.items()}
    total = config.episodes
    chunk = config.run.chunk_episodes
    # Chunks also end at each scheduled malfunction episode, where the online parameters are
    # snapshotted (the policy "before" the malfunction, for render/evaluate). Chunk boundaries
    # never change results.
    boundaries = sorted({m.episode for m in config.malfunctions if 0 < m.episode < total})
    chunks_run = 0
    while done < total:
        next_stop = min([b for b in boundaries if b > done] + [total])
        length = min(chunk, next_stop - done)
        state, metrics = trainer.run_chunk(state, done, length)
        host = {k: np.asarray(v) for k, v in metrics.items()}
        for k, v in host.items():
            collected.setdefault(k, []).append(v)
        done += length
        chunks_run += 1
        if ckpt is not None:
            merged = {k: np.concatenate(v) for k, v in collected.items()}
            collected = {k: [v] for k, v in merged.items()}
            meta = {
                "fingerprint": fingerprint,
                "algorithm": algorithm,
                "seeds": seeds,
                "episodes_done": done,
                "n_leaves": len(leaves),
            }
            save_checkpoint(
                ckpt, meta, [np.asarray(x) for x in jax.tree_util.tree_leaves(state)], merged
            )
            if done in boundaries:
                params = [np.asarray(x) for x in jax.tree_util.tree_leaves(state.params)]
                _atomic_savez(
                    snapshot_path(ckpt, done),
                    {"meta": np.array(json.dumps(meta))}
                    | {f"params/{i}": p for i, p in enumerate(params)},
                )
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
    return {k: np.concatenate(v) for k, v in collected.items()}


def _worker_entry(args: tuple, events: Any) -> dict[str, np.ndarray]:
    config_json, algorithm, seeds, checkpoint, resume = args
    return run_shard(config_json, algorithm, seeds, checkpoint, resume, report=events.put)


# ----- all shards ----------------------------------------------------------------------------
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
    import time

    if not isinstance(config, ExperimentConfig):
        config = validate(dict(config))
    seeds = config.seed_list
    n_workers = (
        workers if workers is not None else (config.run.workers or default_workers(len(seeds)))
    )
    shards = shard_seeds(seeds, n_workers)
    config_json = json.dumps(config.model_dump(mode="json"))
    root = Path(checkpoint_dir) if checkpoint_dir is not None else None
    algos = list(algorithms or config.algorithms)
    jobs = []
    # Shard-major order: the algorithms of one seed shard run side by side, so comparable
    # results (VDN and CA-VDN on the same seeds) land together.
    for shard in shards:
        for algorithm in algos:
            ckpt = str(shard_checkpoint_path(root, algorithm, shard)) if root is not None else None
            jobs.append((config_json, algorithm, shard, ckpt, resume))
    start = time.perf_counter()
    if len(shards) == 1:
        outputs = [run_shard(*job, report=progress) for job in jobs]
    else:
        outputs = _run_in_processes(jobs, len(shards), progress)
    results = Results(config=config)
    for algorithm in algos:
        parts = [
            (job[2], out) for job, out in zip(jobs, outputs, strict=True) if job[1] == algorithm
        ]
        merged = {k: np.concatenate([out[k] for _, out in parts], axis=1) for k in parts[0][1]}
        ordered = [s for shard, _ in parts for s in shard]
        results.algorithms[algorithm] = AlgorithmResult(algorithm, ordered, merged)
    results.wall_seconds = time.perf_counter() - start
    return results


def _run_in_processes(jobs: list[tuple], n_procs: int, progress: Progress | None) -> list[dict]:
    """One spawned, single-threaded process per shard slot; progress events via a queue."""
    ctx = mp.get_context("spawn")
    saved = os.environ.get("XLA_FLAGS")
    # Children inherit the environment at spawn, before they import JAX.
    os.environ["XLA_FLAGS"] = SINGLE_THREAD_XLA
    try:
        with ctx.Manager() as manager:
            events = manager.Queue()
            stop = threading.Event()

            def pump() -> None:
                while not stop.is_set():
                    try:
                        event = events.get(timeout=0.2)
                    except queue.Empty:
                        continue
                    except (EOFError, BrokenPipeError, ConnectionError):
                        return  # the manager is gone: progress stops, results still arrive
                    if progress is not None:
                        progress(event)

            thread = threading.Thread(target=pump, daemon=True)
            thread.start()
            try:
                with ctx.Pool(n_procs, maxtasksperchild=1) as pool:
                    pending = [pool.apply_async(_worker_entry, (job, events)) for job in jobs]
                    outputs = [p.get() for p in pending]
            finally:
                stop.set()
                thread.join()
                while True:  # deliver what arrived after the pump stopped
                    try:
                        event = events.get_nowait()
                    except (queue.Empty, EOFError, BrokenPipeError, ConnectionError):
                        break
                    if progress is not None:
                        progress(event)
    finally:
        if saved is None:
            os.environ.pop("XLA_FLAGS", None)
        else:
            os.environ["XLA_FLAGS"] = saved
    return outputs
