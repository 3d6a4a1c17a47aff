"""The Ray engine: one Ray task per shard, on a cluster or a local Ray instance.

Before connecting, the cluster's address is probed over TCP (:func:`check_reachable`), so a
dead address fails in seconds with one line. Ray is an optional extra (``coadapt[ray]``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import socket
import sys
import traceback
import warnings
from collections.abc import Callable, Sequence
from typing import Any

from coadapt.defaults import CONNECT_TIMEOUT, MAX_RETRIES
from coadapt.errors import UserError
from coadapt.runtime.engines import check_engine_options, error_text, execute_shard
from coadapt.runtime.jobs import OnResult, Progress, ShardJob, ShardOutcome, check_workers


def import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise UserError(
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
            raise UserError(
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
        raise UserError(f"--address {address!r}: no host; use HOST:6379, ray://HOST:10001 or auto")
    try:
        port = int(port_text) if port_text else default_port
    except ValueError:
        raise UserError(f"--address {address!r}: the port {port_text!r} is not a number") from None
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
        raise UserError(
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
        max_retries: int = MAX_RETRIES,
        connect_timeout: float = CONNECT_TIMEOUT,
        task: Callable[[ShardJob], ShardOutcome] | None = None,
    ):
        check_engine_options(num_gpus, max_retries, connect_timeout)
        check_workers(workers)
        self.address = address or None
        self.workers = workers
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
        if not ray.is_initialized():
            self._init(ray)
        gpus = float(ray.cluster_resources().get("GPU", 0.0))
        if self.num_gpus > gpus:
            asked = f"--gpus-per-shard {self.num_gpus:g} asks each shard for more GPUs than"
            if self.address is not None:
                # A cluster's autoscaler may still add GPU nodes for the queued tasks.
                print(
                    f"coadapt: warning: {asked} the Ray cluster has now ({gpus:g}); its shards "
                    "wait until GPU nodes join",
                    file=sys.stderr,
                )
                return
            # A local instance never grows: Ray would queue every task forever, silently.
            self.close()
            raise UserError(
                f"{asked} this machine has ({gpus:g}); lower it (0 runs on CPUs), or give "
                "--address of a cluster with GPU nodes"
            )

    def _init(self, ray: Any) -> None:
        # Ray's own INFO lines ("Started a local Ray instance") would break one-line errors.
        options: dict[str, Any] = {"log_to_driver": False, "logging_level": logging.WARNING}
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
            raise UserError(f"could not start or reach {where}: {error_text(exc)}") from None
        self._owns_ray = True

    def close(self) -> None:
        if self._owns_ray and self._ray is not None:
            self._ray.shutdown()
        self._owns_ray = False

    def run(
        self, jobs: Sequence[ShardJob], on_result: OnResult, progress: Progress | None = None
    ) -> None:
        """Run ``jobs`` as Ray tasks; ``progress`` is not fed (Ray workers report no chunks)."""
        ray = self._ray or import_ray()
        jobs = [
            dataclasses.replace(j, checkpoint=None, single_thread_xla=self.num_gpus == 0)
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
        waiting = list(jobs)
        pending: dict[Any, ShardJob] = {}
        try:
            while waiting or pending:
                while waiting and len(pending) < limit:
                    job = waiting.pop(0)
                    pending[remote.remote(self.task, job)] = job
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    job = pending.pop(ref)
                    try:
                        outcome = ray.get(ref)
                    except Exception as exc:  # RayTaskError, WorkerCrashedError, ...
                        outcome = ShardOutcome(
                            job.shard_id, None, 0.0, "", 0,
                            f"{error_text(exc)} (after up to {self.max_retries} retries)",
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
