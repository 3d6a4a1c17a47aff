"""Live tracking: each shard's curves go to CSV, TensorBoard, W&B or MLflow while it trains.

``run.loggers`` (``--logger``, repeatable, on ``train``, ``reproduce`` and ``sweep``) names the
backends. The worker that trains a shard logs, after every chunk, one point per greedy test
(every ``evaluation.test_every`` episodes), per seed, with the episode as the step:

* ``test/team`` and ``test/<agent>``: the greedy test's returns (what Table I averages);
* ``train/team``, ``train/<agent>``, ``train/relational_team`` (eq. 2's reward, what the
  learner maximises), ``train/loss``, ``train/episode_length``: means over the episodes
  since the last point;
  ``train/epsilon`` at the point;
* ``trigger/firings``: the trigger's firings since the last point; ``trigger/drop/<agent>``:
  its windowed drop (docs/adaptation.md) at the point, where the ring is full;
* ``relations/<i>/<j>``: eq. (2)'s weight ``w_ij``, at a chunk's first point and on change.

Where they go, under the run folder (a sweep's cell folder), or the backend's own store:

* ``csv``: ``tracking/<algorithm>/seeds-<a>-<b>.csv``, one row per (seed, point);
* ``tensorboard``: ``tracking/tensorboard/<algorithm>/seed-<s>`` (``tensorboard --logdir
  <run>/tracking/tensorboard``), written with TensorBoard's own event writer (no TensorFlow);
* ``wandb``: one W&B run per (algorithm, seed), grouped by the run folder's name, in the
  project ``WANDB_PROJECT`` (default ``coadapt``); ``WANDB_MODE=offline`` keeps it on disk;
* ``mlflow``: one MLflow run per (algorithm, seed) in the experiment named after the config,
  at ``MLFLOW_TRACKING_URI`` or else ``sqlite:///<run>/tracking/mlflow.db``.

A resumed shard logs from its checkpoint on: the CSV drops the rows after it and TensorBoard
is told to purge the later events (a ``SessionLog.START`` at that step); W&B and MLflow receive
those steps again. Tracking never changes a result: it reads the metrics the chunk returned.
"""

from __future__ import annotations

import csv
import hashlib
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from filelock import FileLock

from coadapt.agents import agent_label
from coadapt.errors import UserError
from coadapt.io import atomic_write_text
from coadapt.runtime.jobs import shard_name

__all__ = [
    "LOGGERS",
    "ShardTracker",
    "check_installed",
    "chunk_points",
    "point_keys",
    "tracking_dir",
]

#: The backends ``run.loggers`` accepts.
LOGGERS = ("csv", "tensorboard", "wandb", "mlflow")
#: The Python package each backend needs (and the extra that installs it).
_PACKAGES = {"tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}


def tracking_dir(checkpoint: str | os.PathLike[str]) -> Path:
    """``<run>/tracking`` for a shard whose checkpoint is ``<run>/checkpoints/<alg>/<file>``."""
    return Path(checkpoint).resolve().parent.parent.parent / "tracking"


def check_installed(loggers: tuple[str, ...]) -> None:
    """Refuse, before anything is written, a backend whose package is missing, or W&B online
    without a login (its worker processes cannot answer a prompt)."""
    import importlib.util
    import netrc

    for name in loggers:
        package = _PACKAGES.get(name)
        if package and importlib.util.find_spec(package) is None:
            raise UserError(
                f"--logger {name} needs the {package} package; install it with "
                f"pip install 'coadapt[tracking]' (or pip install {package})"
            )
    offline = os.environ.get("WANDB_MODE", "").lower() in ("offline", "disabled", "dryrun")
    if "wandb" in loggers and not offline and not os.environ.get("WANDB_API_KEY"):
        try:
            logged_in = netrc.netrc().authenticators("api.wandb.ai") is not None
        except (OSError, netrc.NetrcParseError):
            logged_in = False
        if not logged_in:
            raise UserError(
                "--logger wandb: not logged in to W&B; run `wandb login`, set WANDB_API_KEY, "
                "or set WANDB_MODE=offline to keep the runs on disk (`wandb sync` uploads them)"
            )


def _mean(values: np.ndarray) -> float:
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if finite.size else float("nan")


def chunk_points(
    host: dict[str, np.ndarray], start: int
) -> list[tuple[int, int, dict[str, float]]]:
    """``(seed index, episode, scalars)`` for each greedy test of a chunk that began at
    episode ``start`` (``host``: the chunk's metrics, ``(episodes, seeds, ...)``); a chunk
    without a test gives one point at its last episode."""
    tests = host["test_reward"]  # (T, S, n), NaN where no test ran
    length, n_seeds, n_agents = tests.shape
    points = []
    for s in range(n_seeds):
        tested = np.nonzero(~np.isnan(tests[:, s, 0]))[0]
        ends = [int(t) for t in tested] if tested.size else [length - 1]
        previous = -1
        weights_before = None  # a chunk's first point logs the weights, later ones on change
        for t in ends:
            block = slice(previous + 1, t + 1)
            previous = t
            values = {
                "train/team": _mean(host["team_reward"][block, s]),
                "train/relational_team": _mean(host["relational_team_reward"][block, s]),
                "train/loss": _mean(host["loss"][block, s]),
                "train/episode_length": _mean(host["episode_length"][block, s].astype(float)),
                "train/epsilon": float(host["epsilon"][t, s]),
                "trigger/firings": float(host["trigger_fired"][block, s].sum()),
            }
            for k in range(n_agents):
                values[f"train/{agent_label(k)}"] = _mean(host["train_reward"][block, s, k])
            if not np.isnan(tests[t, s, 0]):
                values["test/team"] = float(tests[t, s].sum())
                for k in range(n_agents):
                    values[f"test/{agent_label(k)}"] = float(tests[t, s, k])
            weights = host["relation_weights"][t, s]  # (n, n): row i weighs agent j's reward
            if weights_before is None or not np.array_equal(weights, weights_before):
                for i in range(n_agents):
                    for j in range(n_agents):
                        values[f"relations/{agent_label(i)}/{agent_label(j)}"] = float(
                            weights[i, j]
                        )
            weights_before = weights
            drop = host["trigger_drop"][t, s]
            if np.isfinite(drop).all():
                for k in range(n_agents):
                    values[f"trigger/drop/{agent_label(k)}"] = float(drop[k])
            points.append((s, start + int(t), values))
    return points


def point_keys(n_agents: int) -> list[str]:
    """Every key a point can hold, in the CSV's column order."""
    labels = [agent_label(k) for k in range(n_agents)]
    return [
        "test/team",
        *(f"test/{a}" for a in labels),
        "train/team",
        *(f"train/{a}" for a in labels),
        "train/relational_team",
        "train/loss",
        "train/episode_length",
        "train/epsilon",
        "trigger/firings",
        *(f"trigger/drop/{a}" for a in labels),
        *(f"relations/{a}/{b}" for a in labels for b in labels),
    ]


class _Backend:
    """What :class:`ShardTracker` calls: ``log`` each point, ``flush`` after a chunk."""

    def log(self, seed: int, episode: int, values: dict[str, float]) -> None:
        raise NotImplementedError

    def flush(self) -> None:
        """Make the chunk's points readable (the default: the backend sends as it logs)."""

    def close(self) -> None:
        pass


class _Csv(_Backend):
    """One CSV per shard (empty cells where a point has no value); a resumed shard keeps the
    rows up to its checkpoint."""

    def __init__(self, root: Path, algorithm: str, seeds: list[int], done: int, n: int) -> None:
        self.path = root / algorithm / f"seeds-{shard_name(seeds)}.csv"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.columns = ["seed", "episode", *point_keys(n)]
        kept = []
        if done and self.path.exists():
            with self.path.open(newline="") as f:
                kept = [r for r in csv.DictReader(f) if int(r["episode"]) <= done]
        lines = [",".join(self.columns)] + [",".join(r[c] for c in self.columns) for r in kept]
        atomic_write_text(self.path, "\n".join(lines) + "\n")

        self.pending: list[str] = []

    def log(self, seed: int, episode: int, values: dict[str, float]) -> None:
        row = {"seed": str(seed), "episode": str(episode)}
        row.update((k, repr(v)) for k, v in values.items())
        self.pending.append(",".join(row.get(c, "") for c in self.columns) + "\n")

    def flush(self) -> None:
        """Append the chunk's rows in one write."""
        with self.path.open("a", newline="") as f:
            f.write("".join(self.pending))
        self.pending.clear()


class _TensorBoard(_Backend):
    """TensorBoard's own event writer, one log folder per seed."""

    def __init__(self, root: Path, algorithm: str, seeds: list[int], done: int) -> None:
        from tensorboard.compat.proto import event_pb2, summary_pb2
        from tensorboard.summary.writer.event_file_writer import EventFileWriter

        self._event, self._summary = event_pb2, summary_pb2
        self.writers = {}
        for seed in seeds:
            writer = EventFileWriter(str(root / "tensorboard" / algorithm / f"seed-{seed}"))
            if done:  # TensorBoard drops the events after this step (a resumed shard)
                start = event_pb2.SessionLog(status=event_pb2.SessionLog.START)
                writer.add_event(
                    event_pb2.Event(wall_time=time.time(), step=done, session_log=start)
                )
            self.writers[seed] = writer

    def log(self, seed: int, episode: int, values: dict[str, float]) -> None:
        summary = self._summary.Summary(
            value=[self._summary.Summary.Value(tag=k, simple_value=v) for k, v in values.items()]
        )
        event = self._event.Event(wall_time=time.time(), step=episode, summary=summary)
        self.writers[seed].add_event(event)

    def flush(self) -> None:
        for writer in self.writers.values():
            writer.flush()

    def close(self) -> None:
        for writer in self.writers.values():
            writer.close()


def _run_id(root: Path, algorithm: str, seed: int) -> str:
    """A stable id per (run folder, algorithm, seed), so a resumed shard continues its run."""
    return hashlib.sha256(f"{root}|{algorithm}|{seed}".encode()).hexdigest()[:16]


class _Wandb(_Backend):
    def __init__(
        self, root: Path, algorithm: str, seeds: list[int], config: dict[str, Any]
    ) -> None:
        import wandb

        group = root.parent.name
        self.runs = {
            seed: wandb.init(
                project=os.environ.get("WANDB_PROJECT", "coadapt"),
                group=group,
                name=f"{group}/{algorithm}/seed-{seed}",
                id=_run_id(root, algorithm, seed),
                resume="allow",
                dir=str(root),
                config={**config, "algorithm": algorithm, "seed": seed},
                reinit="create_new",
            )
            for seed in seeds
        }

    def log(self, seed: int, episode: int, values: dict[str, float]) -> None:
        self.runs[seed].log(values, step=episode)

    def close(self) -> None:
        for run in self.runs.values():
            run.finish()


class _Mlflow(_Backend):
    def __init__(
        self, root: Path, algorithm: str, seeds: list[int], config: dict[str, Any]
    ) -> None:
        from mlflow.entities import Metric

        self._metric = Metric
        uri = os.environ.get("MLFLOW_TRACKING_URI") or f"sqlite:///{root / 'mlflow.db'}"
        root.mkdir(parents=True, exist_ok=True)
        # The shards' workers start together: one at a time creates the store and experiment.
        with FileLock(root / "mlflow.lock"):
            self._open(uri, str(config.get("name", "coadapt")), root, algorithm, seeds)

    def _open(self, uri: str, name: str, root: Path, algorithm: str, seeds: list[int]) -> None:
        from mlflow.exceptions import MlflowException
        from mlflow.tracking import MlflowClient

        self.client = MlflowClient(tracking_uri=uri)
        experiment = self.client.get_experiment_by_name(name)
        if experiment is None:
            try:
                experiment_id = self.client.create_experiment(name)
            except MlflowException:  # another run on the same server created it first
                existing = self.client.get_experiment_by_name(name)
                if existing is None:
                    raise
                experiment_id = existing.experiment_id
        else:
            experiment_id = experiment.experiment_id
        self.runs = {}
        for seed in seeds:
            run_key = _run_id(root, algorithm, seed)
            found = self.client.search_runs([experiment_id], f"tags.coadapt_run = '{run_key}'")
            if found:
                self.runs[seed] = found[0].info.run_id
                continue
            run = self.client.create_run(
                experiment_id,
                run_name=f"{root.parent.name}/{algorithm}/seed-{seed}",
                tags={"coadapt_run": run_key, "algorithm": algorithm, "seed": str(seed)},
            )
            self.runs[seed] = run.info.run_id

    def log(self, seed: int, episode: int, values: dict[str, float]) -> None:
        now = int(time.time() * 1000)
        metrics = [self._metric(k, v, now, episode) for k, v in values.items()]
        self.client.log_batch(self.runs[seed], metrics=metrics)

    def close(self) -> None:
        for run_id in self.runs.values():
            self.client.set_terminated(run_id)


class ShardTracker:
    """The backends of one shard: :meth:`log_chunk` after every chunk, :meth:`close` at its end.

    Tracking is best effort, as progress is: a backend that fails (a full disk, a server that
    goes away) is dropped with one line on stderr, and the shard trains on."""

    def __init__(
        self,
        loggers: tuple[str, ...],
        root: Path,
        algorithm: str,
        seeds: list[int],
        done: int,
        config: dict[str, Any],
        n_agents: int,
    ) -> None:
        self.seeds = list(seeds)
        self.where = f"{algorithm} seeds {seeds[0]}-{seeds[-1]}"
        makers = {
            "csv": lambda: _Csv(root, algorithm, seeds, done, n_agents),
            "tensorboard": lambda: _TensorBoard(root, algorithm, seeds, done),
            "wandb": lambda: _Wandb(root, algorithm, seeds, config),
            "mlflow": lambda: _Mlflow(root, algorithm, seeds, config),
        }
        self.backends: dict[str, _Backend] = {}
        for name in dict.fromkeys(loggers):
            try:
                self.backends[name] = makers[name]()
            except Exception as exc:  # noqa: BLE001 - any backend failure only stops tracking
                self._drop(name, exc)

    def _drop(self, name: str, exc: BaseException) -> None:
        self.backends.pop(name, None)
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(
            f"coadapt: --logger {name} stopped for {self.where} ({reason}); training goes on",
            file=sys.stderr,
        )

    def log_chunk(self, host: dict[str, np.ndarray], start: int) -> None:
        points = chunk_points(host, start)
        for name, backend in list(self.backends.items()):
            try:
                for s, episode, values in points:
                    backend.log(self.seeds[s], episode, values)
                if hasattr(backend, "flush"):
                    backend.flush()
            except Exception as exc:  # noqa: BLE001
                self._drop(name, exc)

    def close(self) -> None:
        for name, backend in list(self.backends.items()):
            try:
                backend.close()
            except Exception as exc:  # noqa: BLE001
                self._drop(name, exc)
