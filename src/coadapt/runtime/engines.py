"""Where a sweep's shards run: local processes, or Ray tasks on a cluster.

An engine takes :class:`ShardJob` s and hands each :class:`ShardOutcome` to a callback in the
driver as it finishes; the driver (``experiment.sweep.runner.run_sweep`` or
``experiment.run.run_experiment``) alone writes results.

Both ``coadapt reproduce`` (a run folder: one cell, see ``experiment.run``) and ``coadapt
sweep`` run their shards through an engine:

* :class:`LocalEngine`: one spawned process per core, each with single-threaded XLA (the
  fastest way to run these small batched products on a CPU, see ``jobs.SINGLE_THREAD_XLA``),
  or the driver's own process for a single worker. The workers share the driver's disk, so an
  interrupted shard resumes from its last chunk; their chunk events reach ``progress``.
* :class:`~coadapt.runtime.ray_engine.RayEngine`: one Ray task per shard (``num_cpus=1``, ``num_gpus`` configurable),
  retried by Ray when its worker dies (``max_retries``). The task returns the shard's arrays
  (and, with ``ShardJob.return_files``, its checkpoint files) to the driver, so cluster nodes
  need no shared disk.

This module imports no JAX: a spawned worker unpickles its task from here, and
:func:`execute_shard` sets the worker's XLA flags before it imports the shard worker.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import multiprocessing as mp
import multiprocessing.connection as mp_connection
import os
import signal
import socket
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from typing import Any, Protocol

from coadapt.errors import ShardFailed, UserError, os_error_message
from coadapt.runtime import jax_cache
from coadapt.runtime.jobs import (
    SINGLE_THREAD_XLA,
    OnResult,
    Progress,
    ShardJob,
    ShardOutcome,
    worker_count,
)
from coadapt.runtime.worker_events import exit_with_parent, progress_queue, reporter


class Engine(Protocol):
    """What ``run_sweep`` and ``run_experiment`` need of an engine."""

    name: str
    #: Whether the workers see the driver's disk (then shards keep chunk checkpoints there).
    shares_disk: bool

    def start(self) -> None: ...

    def run(
        self, jobs: Sequence[ShardJob], on_result: OnResult, progress: Progress | None = None
    ) -> None: ...

    def close(self) -> None: ...


def _prepare_worker_env(single_thread: bool) -> None:
    if single_thread and "jax" not in sys.modules:
        os.environ["XLA_FLAGS"] = SINGLE_THREAD_XLA
        os.environ.setdefault("JAX_PLATFORMS", "cpu")


def execute_shard(
    job: ShardJob, report: Callable[[dict[str, Any]], None] | None = None
) -> ShardOutcome:
    """Train one shard in this process (a spawned worker or a Ray worker) and time it."""
    _prepare_worker_env(job.single_thread_xla)
    jax_cache.enable()  # before JAX is imported, as are the XLA flags
    # The worker entry point: the shard worker imports JAX, so only now that the flags are set.
    from coadapt.runtime.worker import run_shard

    start = time.perf_counter()
    cpu_start = time.process_time()
    files: dict[str, bytes] = {}
    with contextlib.ExitStack() as stack:
        checkpoint = job.checkpoint
        if job.return_files:
            folder = stack.enter_context(tempfile.TemporaryDirectory(prefix="coadapt-shard-"))
            checkpoint = os.path.join(folder, f"seeds-{job.seeds[0]}-{job.seeds[-1]}.npz")
        metrics = run_shard(
            job.config_json,
            job.algorithm,
            list(job.seeds),
            checkpoint,
            job.resume and checkpoint is not None,
            report=report,
        )
        if job.return_files:
            for name in sorted(os.listdir(folder)):
                with open(os.path.join(folder, name), "rb") as handle:
                    files[name] = handle.read()
    return ShardOutcome(
        shard_id=job.shard_id,
        metrics=metrics,
        seconds=time.perf_counter() - start,
        host=socket.gethostname(),
        pid=os.getpid(),
        cpu_seconds=time.process_time() - cpu_start,
        files=files,
    )


def _execute_reporting(job: ShardJob, events: Any) -> ShardOutcome:
    """:func:`execute_shard` in a local worker, its chunk events put on a manager queue (first
    a ``started`` event with the worker's PID, so that the driver can name a dead worker's
    shard)."""
    put = reporter(events)
    put({"started": job.shard_id, "pid": os.getpid()})
    return execute_shard(job, report=put)


def error_text(exc: BaseException) -> str:
    """A failed shard's error as one line (an error about a named file as the CLI words it:
    the file and a fix)."""
    if isinstance(exc, OSError) and exc.errno is not None and exc.filename is not None:
        return os_error_message(exc)
    lines = [line for line in str(exc).strip().splitlines() if line.strip()]
    return f"{type(exc).__name__}: {lines[-1] if lines else ''}".strip()


# ----- local ---------------------------------------------------------------------------------
@contextmanager
def _child_env(single_thread: bool) -> Iterator[None]:
    """Children inherit the environment at spawn, before they import JAX."""
    saved = os.environ.get("XLA_FLAGS")
    if single_thread:
        os.environ["XLA_FLAGS"] = SINGLE_THREAD_XLA
    try:
        yield
    finally:
        if saved is None:
            os.environ.pop("XLA_FLAGS", None)
        else:
            os.environ["XLA_FLAGS"] = saved


class LocalEngine:
    """Shards in spawned, single-threaded worker processes on this machine, or (``in_process``)
    one after another in the driver's own process.

    A worker that dies (``kill -9``, the out-of-memory killer) breaks the pool: the other
    workers are stopped, and the dead worker's shard fails with a message naming it and
    ``--resume``; with ``retries`` the unfinished shards first run again, in a fresh pool, from
    their last checkpoints.
    """

    name = "local"
    shares_disk = True

    def __init__(
        self, workers: int | None = None, *, in_process: bool = False, retries: int = 0
    ) -> None:
        worker_count(workers, 1)  # the one rule of --workers
        if retries < 0:
            raise UserError(f"--retries must be 0 or more, got {retries}")
        self.workers = workers
        self.in_process = in_process
        self.retries = retries

    def start(self) -> None:
        pass

    def close(self) -> None:
        pass

    def run(
        self, jobs: Sequence[ShardJob], on_result: OnResult, progress: Progress | None = None
    ) -> None:
        if not jobs:
            return
        if self.in_process:
            for job in jobs:
                try:
                    outcome = execute_shard(job, report=progress)
                except Exception as exc:
                    outcome = _failed(job, error_text(exc), exc)
                on_result(outcome)
            return
        single = all(job.single_thread_xla for job in jobs)
        pending = list(jobs)
        for attempt in range(self.retries + 1):
            tracker = _Tracker(progress)
            n = worker_count(self.workers, len(pending))
            with _child_env(single), progress_queue(tracker) as events:
                lost = self._run_pool(pending, on_result, n, events, tracker)
            if not lost:
                return
            if attempt == self.retries:
                for outcome in lost:
                    on_result(outcome)
                return
            retrying = f"retrying the unfinished shards ({attempt + 1} of {self.retries})"
            print(f"coadapt: {lost[0].error}; {retrying}", file=sys.stderr, flush=True)
            unfinished = {o.shard_id for o in lost}
            # This run's own checkpoints are valid: the retry continues from them.
            pending = [
                dataclasses.replace(job, resume=job.checkpoint is not None)
                for job in pending
                if job.shard_id in unfinished
            ]

    def _run_pool(
        self,
        jobs: Sequence[ShardJob],
        on_result: OnResult,
        n: int,
        events: Any,
        tracker: _Tracker,
    ) -> list[ShardOutcome]:
        """Run ``jobs``; returns the outcomes lost to a dead worker (the dead one's first)."""
        pool = ProcessPoolExecutor(
            n, mp_context=mp.get_context("spawn"), initializer=exit_with_parent,
            initargs=(os.getpid(),),
        )  # fmt: skip
        broken: list[ShardJob] = []
        try:
            futures: dict[Future[ShardOutcome], ShardJob] = {
                pool.submit(_execute_reporting, job, events): job for job in jobs
            }
            remaining = set(futures)
            while remaining:
                tracker.watch(pool)  # the workers, while the pool still lists them
                done, remaining = wait(remaining, timeout=1.0, return_when=FIRST_COMPLETED)
                # Completion order within a batch: the submission order, for stable logs.
                for future in sorted(done, key=lambda f: jobs.index(futures[f])):
                    job = futures[future]
                    try:
                        outcome = future.result()
                    except BrokenProcessPool:
                        broken.append(job)
                        continue
                    except Exception as exc:
                        outcome = _failed(job, error_text(exc), exc)
                    on_result(outcome)
        except BaseException:
            # shutdown(wait=False) alone leaves running workers training on, orphaned once
            # this process exits: stop them first.
            _stop_workers(pool)
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown(wait=True)
        if not broken:
            return []
        return tracker.lost(broken)


def _stop_workers(pool: ProcessPoolExecutor) -> None:
    """Terminate a pool's workers (its private table: Python < 3.14 has no public way), then
    kill those still running after 5 s."""
    # One snapshot: the pool's own thread may clear its table once a worker has ended. That
    # thread also reaps the workers, so an end is told by the worker's sentinel (its pipe
    # closes): Process.is_alive reads a worker that another thread reaped as still alive.
    running = {p.sentinel: p for p in (getattr(pool, "_processes", None) or {}).values()}
    for stop in ("terminate", "kill"):
        for process in running.values():
            getattr(process, stop)()
        deadline = time.monotonic() + 5.0
        while running and (left := deadline - time.monotonic()) > 0:
            for sentinel in mp_connection.wait(list(running), left):
                running.pop(sentinel)


class _Tracker:
    """Which shard each local worker runs (from the workers' ``started`` events), and which
    worker died first: what names the shard of a dead worker. Forwards the other events."""

    def __init__(self, progress: Progress | None) -> None:
        self.progress = progress
        self.running: dict[int, str] = {}  # worker PID -> shard id
        self.processes: dict[int, Any] = {}  # worker PID -> its multiprocessing Process

    def __call__(self, event: dict[str, Any]) -> None:
        if "started" in event:
            self.running[int(event["pid"])] = str(event["started"])
        elif self.progress is not None:
            self.progress(event)

    def watch(self, pool: ProcessPoolExecutor) -> None:
        # The pool's own process table (private, and cleared once the pool breaks): keep the
        # Process objects, which still tell their exit codes after the pool has dropped them.
        for pid, process in list((getattr(pool, "_processes", None) or {}).items()):
            self.processes.setdefault(pid, process)

    def exits(self) -> list[tuple[int, int]]:
        """(PID, exit code) of the workers that have ended abnormally."""
        found = []
        for pid, process in self.processes.items():
            process.join(timeout=1.0)
            if process.exitcode not in (None, 0):
                found.append((pid, int(process.exitcode)))
        return found

    def lost(self, broken: list[ShardJob]) -> list[ShardOutcome]:
        time.sleep(0.3)  # let the last started events arrive through the queue
        # The pool stops the other workers with SIGTERM once one has died: a worker that ended
        # otherwise (SIGKILL from the OOM killer, a crash) is the one that died first.
        stopped = -int(signal.SIGTERM)
        order = sorted(self.exits(), key=lambda item: item[1] == stopped)
        ids = {job.shard_id for job in broken}
        dead = next(((pid, code) for pid, code in order if self.running.get(pid) in ids), None)
        if dead is None and order and order[0][1] != stopped:
            # Killed before its ``started`` event was heard: still the cause, shard unknown.
            dead = order[0]
        known = self.running.get(dead[0]) if dead else None
        dead_shard = known if known in ids else broken[0].shard_id
        how = _exit_text(dead[1]) if dead else "died"
        pid_text = f" (PID {dead[0]})" if dead else ""
        cause = (
            f"the worker process{pid_text} of shard {dead_shard} {how}"
            if known in ids or dead is None
            else f"a worker process{pid_text} {how} while running one of the shards "
            + ", ".join(sorted(ids))
        )
        first = next(job for job in broken if job.shard_id == dead_shard)
        rerun = "rerun with --resume to continue from the last checkpoints"
        outcomes = [_failed(first, f"{cause}; the other workers were stopped; {rerun}")]
        outcomes += [
            _failed(job, f"stopped: the worker of shard {dead_shard} died; rerun with --resume")
            for job in broken
            if job is not first
        ]
        for outcome in outcomes:
            outcome.exception = ShardFailed(f"shard {outcome.shard_id} failed: {outcome.error}")
        return outcomes


def _exit_text(code: int) -> str:
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        hint = ", e.g. by the out-of-memory killer" if -code == signal.SIGKILL else ""
        return f"was killed ({name}{hint})"
    return f"exited with status {code}"


def _failed(job: ShardJob, error: str, exc: BaseException | None = None) -> ShardOutcome:
    return ShardOutcome(job.shard_id, None, 0.0, socket.gethostname(), 0, error, exception=exc)


def check_engine_options(num_gpus: float, max_retries: int, connect_timeout: float) -> None:
    """The Ray options' ranges, checked for every engine (the local one ignores them, but a
    value no engine could take is still a mistake worth naming)."""
    if not (math.isfinite(num_gpus) and num_gpus >= 0) or (
        num_gpus > 1 and not float(num_gpus).is_integer()
    ):
        raise UserError(
            f"--gpus-per-shard must be a fraction in [0, 1] or a whole number of GPUs (as Ray "
            f"requires), got {num_gpus}"
        )
    if not (math.isfinite(connect_timeout) and connect_timeout > 0):
        raise UserError(
            f"--connect-timeout must be a positive number of seconds, got {connect_timeout}"
        )
    if max_retries < 0:
        raise UserError(f"--max-retries must be >= 0, got {max_retries}")
