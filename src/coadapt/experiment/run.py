"""A run: ``coadapt reproduce`` and ``coadapt train`` into a run folder
(:func:`run_experiment`), and the Python API ``coadapt.train`` (:func:`train`, results in
memory).

A run is a one-cell sweep: its seed shards times its algorithms are :class:`ShardJob` s
(:func:`plan_jobs`), run on an engine (the local one by default, Ray with ``--engine ray``),
checkpointed under ``checkpoints/``; once all have landed, :func:`~.outputs.write_outputs`
writes the folder.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

from coadapt.config.model import ExperimentConfig, validate
from coadapt.errors import UserError
from coadapt.evaluation.optimum import solver_note
from coadapt.experiment.outputs import results_from_checkpoints, run_files, write_outputs
from coadapt.experiment.rundir import check_out_dir, effective_workers, resume_point
from coadapt.io import atomic_write_bytes, atomic_write_text, remove_temp_files
from coadapt.runtime.engines import Engine, LocalEngine
from coadapt.runtime.jobs import (
    Progress,
    ShardJob,
    ShardOutcome,
    raise_failure,
    shard_name,
    shard_seeds,
)
from coadapt.runtime.prefix import fork_order
from coadapt.runtime.progress import ProgressDisplay, stderr_console
from coadapt.store.checkpoints import shard_checkpoint_path
from coadapt.store.manifest import lock_run_folder, record, undo_created
from coadapt.store.metrics import Results, merge_results
from coadapt.store.provenance import config_text


def run_experiment(
    config: ExperimentConfig,
    out_dir: str | os.PathLike[str],
    *,
    resume: bool = False,
    force: bool = False,
    workers: int | None = None,
    show_progress: bool = True,
    engine: Engine | None = None,
    retries: int = 0,
) -> Path:
    """Train every algorithm of ``config`` with checkpoints in ``out_dir/checkpoints``, then
    :func:`write_outputs`. Returns the run folder.

    A non-empty ``out_dir`` is refused unless ``resume`` (continue the run in it: same config,
    same seed sharding; a finished run only has its outputs rewritten) or ``force`` (remove
    what a run writes, then start over). Results are a pure function of the config: a resumed
    run ends with the same metrics as an uninterrupted one. ``engine`` (default: local
    processes, or this process for one worker) runs the shards; on an engine whose workers do
    not share the disk (Ray) a shard returns its checkpoint files, and an unfinished shard of
    a resumed run starts over. ``retries``: reruns of a shard whose local worker died.

    The folder is locked for the whole run (:mod:`~.manifest`): a second writer is refused.
    """
    out = Path(out_dir)
    if retries and engine is not None:
        # Only the local engine built here reruns a dead worker's shards; never ignored.
        raise UserError(
            f"--retries is the local engine's; on --engine {engine.name} a shard whose worker "
            "died is rerun by the engine itself (Ray: --max-retries)"
        )
    # Every check that needs no lock comes first: a refused run writes nothing.
    check_out_dir(out, config, resume, force, dry=True)
    n_workers = effective_workers(config, workers)
    lock, created = lock_run_folder(out)
    wrote = False
    started = False
    try:
        if force and engine is not None:
            # Before --force deletes the old run: a bad --address must leave it as it was.
            engine.start()
            started = True
        # Under the lock: a second writer is refused before it can clear or mix the folder.
        check_out_dir(out, config, resume, force)
        # Known before training: whether the exact optimum can be solved (never hours later).
        note = solver_note(config, log=_log if show_progress else None)
        start: dict[tuple[str, tuple[int, ...]], int] = {}
        if resume:
            kept, start = resume_point(out, config, n_workers)
            if kept != n_workers and show_progress:
                stderr_console().print(
                    f"resuming with the run's own seed sharding: {kept} worker(s) instead of "
                    f"{n_workers}"
                )
            n_workers = kept
        shards = shard_seeds(config.seed_list, n_workers)
        if engine is None:
            engine = LocalEngine(n_workers, in_process=len(shards) == 1, retries=retries)
        finished = len(start) == len(config.algorithms) * len(shards) and all(
            done >= config.episodes for done in start.values()
        )
        root = out / "checkpoints"
        config_json = json.dumps(config.model_dump(mode="json"))
        all_jobs = plan_jobs(
            config_json,
            shards,
            config.algorithms,
            root,
            resume=resume,
            return_files=not engine.shares_disk,
        )
        jobs = [
            job
            for job in all_jobs
            # Workers without the driver's disk rerun only the shards that have not finished.
            if engine.shares_disk or start.get((job.algorithm, job.seeds), 0) < config.episodes
        ]
        jobs = fork_order(jobs, n_workers)  # a CA- shard resumes from its base's shared prefix
        began = time.perf_counter()
        if not finished and not started:
            engine.start()  # before anything is written: a bad address leaves no trace
            started = True
        try:
            # The manifest first: whatever lands next is known to be the run's own (--force).
            record(out, run_files(out, config, all_jobs))
            wrote = True
            atomic_write_text(out / "config.toml", config_text(config))
            if show_progress and note:
                stderr_console().print(note, highlight=False, soft_wrap=True)
            if show_progress:
                stderr_console().print(
                    f"{config.name}: {', '.join(config.algorithms)}, {config.seeds} seeds x "
                    f"{config.episodes} episodes on {n_workers} worker(s)"
                    + (f" (--engine {engine.name})" if engine.name != "local" else "")
                    + f"; checkpoints in {root}",
                    highlight=False,
                    soft_wrap=True,
                )
            if not finished:
                # Nothing left to train otherwise: the outputs come from the checkpoints.
                display = ProgressDisplay(config, shards, start, enabled=show_progress)
                with display:
                    _run_jobs(engine, jobs, root, config.episodes, display)
        finally:
            if started:
                engine.close()
                started = False
            # A worker stopped mid-write (Ctrl-C stops the workers with SIGTERM; kill -9 before
            # a resume) leaves its temp file; none runs now, and the folder is still locked.
            remove_temp_files(root)
        results = results_from_checkpoints(out, config)
        if not finished:
            results.wall_seconds = time.perf_counter() - began
        info = {"workers": str(n_workers), "seed shards": ", ".join(shard_name(s) for s in shards)}
        if engine.name != "local":
            info["engine"] = engine.name
        if finished:
            info["resumed"] = "training had finished: outputs rewritten from the checkpoints"
        elif start:
            info["resumed"] = "; ".join(
                f"{a} seeds {shard_name(list(s))} from episode {d}"
                for (a, s), d in sorted(start.items())
            )
        write_outputs(results, out, run_info=info)
    except BaseException:
        if not wrote:
            undo_created(out, created, lock)
        raise
    finally:
        if started and engine is not None:  # started for --force, then refused
            engine.close()
        lock.release()
    return out


def _log(text: str) -> None:
    stderr_console().print(text, highlight=False, soft_wrap=True)


def _run_jobs(
    engine: Engine, jobs: list[ShardJob], root: Path, episodes: int, display: ProgressDisplay
) -> None:
    """Run ``jobs`` on ``engine``; land returned checkpoint files; raise the first failure."""
    outcomes: list[ShardOutcome] = []

    def landed(outcome: ShardOutcome) -> None:
        outcomes.append(outcome)
        job = next(j for j in jobs if j.shard_id == outcome.shard_id)
        if outcome.error is None and outcome.files:
            for name, data in outcome.files.items():
                atomic_write_bytes(root / job.algorithm / name, data)
            # Workers that do not share the disk report no chunks: the shard is done.
            display(
                {"algorithm": job.algorithm, "seeds": list(job.seeds), "episodes_done": episodes}
            )

    engine.run(jobs, landed, progress=display)
    for outcome in outcomes:
        raise_failure(outcome)


def plan_jobs(
    config_json: str,
    shards: Sequence[Sequence[int]],
    algorithms: Sequence[str],
    checkpoint_root: Path | None,
    *,
    resume: bool,
    return_files: bool = False,
) -> list[ShardJob]:
    """The jobs of a run: every seed shard times every algorithm, shard-major (the algorithms
    of one seed shard run side by side, so comparable results land together), each with its
    checkpoint ``<root>/<algorithm>/seeds-<a>-<b>.npz`` when ``checkpoint_root`` is given."""
    return [
        ShardJob(
            shard_id=f"{algorithm}/seeds-{shard_name(tuple(shard))}",
            config_json=config_json,
            algorithm=algorithm,
            seeds=tuple(shard),
            checkpoint=(
                str(shard_checkpoint_path(checkpoint_root, algorithm, shard))
                if checkpoint_root is not None
                else None
            ),
            resume=resume,
            return_files=return_files,
        )
        for shard in shards
        for algorithm in algorithms
    ]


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

    ``workers``: processes, at least 1 (default: ``config.run.workers``, 0 meaning one per core
    on the CPU and one on an accelerator). ``checkpoint_dir``: write a checkpoint per shard after every
    chunk; with ``resume``, continue from them.
    """
    if not isinstance(config, ExperimentConfig):
        config = validate(dict(config) if isinstance(config, Mapping) else config)
    seeds = config.seed_list
    n_workers = effective_workers(config, workers)
    shards = shard_seeds(seeds, n_workers)
    config_json = json.dumps(config.model_dump(mode="json"))
    root = Path(checkpoint_dir) if checkpoint_dir is not None else None
    algos = list(algorithms or config.algorithms)
    jobs = fork_order(plan_jobs(config_json, shards, algos, root, resume=resume), n_workers)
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
