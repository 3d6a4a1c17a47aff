"""Where a sweep's shards run: local processes, or Ray tasks on a cluster.

An engine takes :class:`ShardJob` s and hands each :class:`ShardOutcome` to a callback in the
driver as it finishes; the driver (``sweeps.run_sweep``) alone writes results and the index.

* :class:`LocalEngine`: one spawned process per core, each with single-threaded XLA (the
  fastest way to run these small batched products on a CPU, see ``runner.SINGLE_THREAD_XLA``).
  The workers share the driver's disk, so an interrupted shard resumes from its last chunk.
* :class:`RayEngine`: one Ray task per shard (``num_cpus=1``, ``num_gpus`` configurable),
  retried by Ray when its worker dies (``max_retries``). The task returns the shard's arrays
  to the driver, so cluster nodes need no shared disk.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import socket
import sys
import time
import traceback
import warnings
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from coadapt.errors import CoadaptError
from coadapt.experiment.runner import SINGLE_THREAD_XLA

ENGINES = ("local", "ray")
#: Seconds to wait for a Ray cluster's port before giving up.
DEFAULT_CONNECT_TIMEOUT = 5.0
DEFAULT_MAX_RETRIES = 3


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


OnResult = Callable[[ShardOutcome], None]


class Engine(Protocol):
    """What ``sweeps.run_sweep`` needs of an engine."""

    name: str
    #: Whether the workers see the driver's disk (then shards keep chunk checkpoints there).
    shares_disk: bool

    def start(self) -> None: ...

    def run(self, jobs: Sequence[ShardJob], on_result: OnResult) -> None: ...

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
    from coadapt.experiment.runner import run_shard

    start = time.perf_counter()
    cpu_start = time.process_time()
    metrics = run_shard(
        job.config_json,
        job.algorithm,
        list(job.seeds),
        job.checkpoint,
        job.checkpoint is not None,
        report=report,
    )
    return ShardOutcome(
        shard_id=job.shard_id,
        metrics=metrics,
        seconds=time.perf_counter() - start,
        host=socket.gethostname(),
        pid=os.getpid(),
        cpu_seconds=time.process_time() - cpu_start,
    )


def _error_text(exc: BaseException) -> str:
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


def default_local_workers(n_jobs: int) -> int:
    """One process per core on a CPU; one process when JAX is told to use an accelerator."""
    if os.environ.get("JAX_PLATFORMS", "").startswith(("cuda", "gpu", "tpu", "rocm")):
        return 1
    return max(1, min(n_jobs, os.cpu_count() or 1))


class LocalEngine:
    """Shards in spawned, single-threaded worker processes on this machine."""

    name = "local"
    shares_disk = True

    def __init__(self, workers: int | None = None):
        if workers is not None and workers < 0:
            raise CoadaptError(f"--workers must be 0 (one per core) or more, got {workers}")
        self.workers = workers or None

    def start(self) -> None:
        pass

    def close(self) -> None:
        pass

    def run(self, jobs: Sequence[ShardJob], on_result: OnResult) -> None:
        if not jobs:
            return
        n = min(len(jobs), self.workers or default_local_workers(len(jobs)))
        single = all(job.single_thread_xla for job in jobs)
        with _child_env(single):
            pool = ProcessPoolExecutor(n, mp_context=mp.get_context("spawn"))
            try:
                futures: dict[Future[ShardOutcome], ShardJob] = {
                    pool.submit(execute_shard, job): job for job in jobs
                }
                remaining = set(futures)
                while remaining:
                    done, remaining = wait(remaining, return_when=FIRST_COMPLETED)
                    # Completion order within a batch: the submission order, for stable logs.
                    for future in sorted(done, key=lambda f: jobs.index(futures[f])):
                        job = futures[future]
                        try:
                            outcome = future.result()
                        except BrokenProcessPool:
                            outcome = ShardOutcome(
                                job.shard_id, None, 0.0, socket.gethostname(), 0,
                                "a worker process died (killed or out of memory); rerun with "
                                "--resume",
                            )  # fmt: skip
                        except Exception as exc:
                            outcome = ShardOutcome(
                                job.shard_id, None, 0.0, socket.gethostname(), 0, _error_text(exc)
                            )
                        on_result(outcome)
            except BaseException:
                pool.shutdown(wait=False, cancel_futures=True)
                raise
            pool.shutdown(wait=True)


# ----- ray -----------------------------------------------------------------------------------
def import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise CoadaptError(
            "--engine ray needs Ray, an optional extra: pip install 'coadapt[ray]' (or use "
            "--engine local)"
        ) from None
    return ray


def ray_endpoint(address: str) -> tuple[str, int] | None:
    """The TCP endpoint behind a Ray address (``host[:6379]``, ``ray://host[:10001]``, ``auto``).

    ``auto`` is resolved as Ray does (``RAY_ADDRESS``, then the last ``ray start`` on this
    machine); None when Ray cannot resolve it here (``ray.init`` then reports it).
    """
    text = address.strip()
    if text == "auto":
        text = os.environ.get("RAY_ADDRESS", "").strip() or text
    if text == "auto":
        try:
            from ray._private.services import canonicalize_bootstrap_address
        except Exception:  # pragma: no cover - private API moved: let ray.init decide
            return None
        try:
            resolved = canonicalize_bootstrap_address("auto")
        except ConnectionError:
            raise CoadaptError(
                "--address auto: no running Ray cluster found on this machine; start one with "
                "`ray start --head`, or pass --address HEAD:6379 (or leave --address out to "
                "start a local Ray instance)"
            ) from None
        if not resolved:
            return None
        text = resolved
    default_port = 6379
    if text.startswith("ray://"):
        text, default_port = text[len("ray://") :], 10001
    text = text.split("/", 1)[0]
    if text.startswith("["):  # [ipv6]:port
        host, _, rest = text[1:].partition("]")
        port_text = rest.removeprefix(":")
    elif text.count(":") == 1:
        host, port_text = text.split(":")
    else:
        host, port_text = text, ""
    if not host:
        raise CoadaptError(
            f"--address {address!r}: no host; use HOST:6379, ray://HOST:10001 or auto"
        )
    try:
        port = int(port_text) if port_text else default_port
    except ValueError:
        raise CoadaptError(
            f"--address {address!r}: the port {port_text!r} is not a number"
        ) from None
    return host, port


def check_reachable(address: str, timeout: float) -> None:
    """Fail within ``timeout`` seconds, in one line, if nothing listens at the Ray address.

    ``ray.init`` on a dead GCS address was still retrying after 100 s (Ray 2.61), and it takes
    30 s to give up on a dead ``ray://`` client address, so the sweep probes the TCP port first.
    """
    endpoint = ray_endpoint(address)
    if endpoint is None:
        return
    host, port = endpoint
    try:
        with socket.create_connection((host, port), timeout=timeout):
            pass
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        if isinstance(exc, TimeoutError | socket.timeout):
            reason = "timed out"
        raise CoadaptError(
            f"cannot reach the Ray cluster at {address} ({host}:{port}: {reason.lower()}, "
            f"waited up to {timeout:g} s); start its head with `ray start --head`, or check "
            "--address"
        ) from None


class RayEngine:
    """Shards as Ray tasks on an existing cluster (``address``) or a local Ray instance.

    ``address=None`` starts a local instance with ``workers`` CPUs (all cores if None);
    ``"auto"``, ``"HOST:6379"`` or ``"ray://HOST:10001"`` connect to a running cluster after a
    TCP probe of ``connect_timeout`` seconds. If Ray is already initialised in this process
    (e.g. by a test), that instance is used and left running. ``task`` replaces
    :func:`execute_shard` (it must accept a :class:`ShardJob` and return a
    :class:`ShardOutcome`), for fault-injection tests.
    """

    name = "ray"
    shares_disk = False

    def __init__(
        self,
        address: str | None = None,
        *,
        workers: int | None = None,
        num_gpus: float = 0.0,
        max_retries: int = DEFAULT_MAX_RETRIES,
        connect_timeout: float = DEFAULT_CONNECT_TIMEOUT,
        task: Callable[[ShardJob], ShardOutcome] | None = None,
    ):
        if num_gpus < 0:
            raise CoadaptError(f"--gpus-per-shard must be >= 0, got {num_gpus}")
        if max_retries < 0:
            raise CoadaptError(f"--max-retries must be >= 0, got {max_retries}")
        if workers is not None and workers < 0:
            raise CoadaptError(f"--workers must be 0 (all CPUs) or more, got {workers}")
        self.address = address or None
        self.workers = workers or None
        self.num_gpus = float(num_gpus)
        self.max_retries = int(max_retries)
        self.connect_timeout = float(connect_timeout)
        self.task = task or execute_shard
        self._owns_ray = False
        self._ray: Any = None

    def start(self) -> None:
        """Connect (or start a local instance); a one-line error and nothing started if not."""
        ray = import_ray()
        self._ray = ray
        if self.address is not None:
            # Before anything else: a dead address must fail in seconds, not in minutes.
            check_reachable(self.address, self.connect_timeout)
        if ray.is_initialized():
            return
        options: dict[str, Any] = {"log_to_driver": False}
        if self.address is None:
            options.update(include_dashboard=False, num_cpus=self.workers)
        else:
            options["address"] = self.address
        try:
            with warnings.catch_warnings():
                # Ray starts its daemons by fork+exec; JAX (imported while the sweep's configs
                # were validated) warns about any fork, needlessly here.
                warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
                ray.init(**options)
        except Exception as exc:  # ray raises many types here; the user needs one line
            with contextlib.suppress(Exception):
                ray.shutdown()  # do not leave half-started daemons behind
            where = f"the Ray cluster at {self.address}" if self.address else "a local Ray instance"
            raise CoadaptError(f"could not start or reach {where}: {_error_text(exc)}") from None
        self._owns_ray = True

    def close(self) -> None:
        if self._owns_ray and self._ray is not None:
            self._ray.shutdown()
        self._owns_ray = False

    def run(self, jobs: Sequence[ShardJob], on_result: OnResult) -> None:
        ray = self._ray or import_ray()
        jobs = [
            ShardJob(j.shard_id, j.config_json, j.algorithm, j.seeds, None, self.num_gpus == 0)
            for j in jobs
        ]
        # The task travels as an argument, so any callable works (a functools.partial too).
        remote = ray.remote(_call_task).options(
            num_cpus=1,
            num_gpus=self.num_gpus,
            max_retries=self.max_retries,
            retry_exceptions=False,  # a bug in a shard fails it; only lost workers are retried
            name="coadapt-shard",
        )
        # On a cluster, `workers` caps the shards in flight; by default Ray's resources decide.
        limit = self.workers if (self.workers and self.address is not None) else len(jobs)
        queue = list(jobs)
        pending: dict[Any, ShardJob] = {}
        try:
            while queue or pending:
                while queue and len(pending) < limit:
                    job = queue.pop(0)
                    pending[remote.remote(self.task, job)] = job
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    job = pending.pop(ref)
                    try:
                        outcome = ray.get(ref)
                    except Exception as exc:  # RayTaskError, WorkerCrashedError, ...
                        outcome = ShardOutcome(
                            job.shard_id, None, 0.0, "", 0,
                            f"{_error_text(exc)} (after up to {self.max_retries} retries)",
                        )  # fmt: skip
                    on_result(outcome)
        except BaseException:
            for ref in pending:
                try:
                    ray.cancel(ref, force=True)
                except Exception:
                    traceback.print_exc()
            raise


def _call_task(task: Callable[[ShardJob], ShardOutcome], job: ShardJob) -> ShardOutcome:
    """The body of a Ray shard task (runs in a Ray worker)."""
    return task(job)


def make_engine(
    engine: str,
    *,
    workers: int | None = None,
    address: str | None = None,
    num_gpus: float = 0.0,
    max_retries: int = DEFAULT_MAX_RETRIES,
    connect_timeout: float = DEFAULT_CONNECT_TIMEOUT,
) -> LocalEngine | RayEngine:
    """The engine named on the command line."""
    if engine == "local":
        if address is not None:
            raise CoadaptError("--address needs --engine ray")
        return LocalEngine(workers)
    if engine == "ray":
        return RayEngine(
            address,
            workers=workers,
            num_gpus=num_gpus,
            max_retries=max_retries,
            connect_timeout=connect_timeout,
        )
    raise CoadaptError(f"unknown engine {engine!r}; use one of {', '.join(ENGINES)}")
