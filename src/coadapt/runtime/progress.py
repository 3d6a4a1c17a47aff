"""The progress display of a run: a rich bar per algorithm, fed by the shards' chunk events."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Mapping, Sequence
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, ProgressColumn, TextColumn
from rich.progress import TimeRemainingColumn as Remaining
from rich.text import Text

from coadapt.config.model import ExperimentConfig


def stderr_console() -> Console:
    return Console(stderr=True)


class ProgressDisplay:
    """A rich progress bar per algorithm, fed by the shards' chunk events (runtime.worker.run_shard).

    An algorithm's progress is the seed-weighted mean of its shards' ``episodes_done``; its
    reward is the seed-weighted mean of the shards' latest mean team test reward. On a console
    that is not a terminal it prints a line at every tenth of an algorithm instead. It never
    raises into training (a display error must not stop training).
    """

    def __init__(
        self,
        config: ExperimentConfig,
        shards: Sequence[Sequence[int]],
        start: Mapping[tuple[str, tuple[int, ...]], int] | None = None,
        *,
        enabled: bool = True,
        console: Console | None = None,
    ) -> None:
        self.config = config
        self.enabled = enabled
        self.console = console if console is not None else stderr_console()
        self.total = config.episodes
        self.shards = {a: [tuple(s) for s in shards] for a in config.algorithms}
        start = start or {}
        self.done = {
            (a, s): int(start.get((a, s), 0)) for a, group in self.shards.items() for s in group
        }
        self.reward: dict[tuple[str, tuple[int, ...]], float] = {}
        self.first: dict[str, tuple[float, float]] = {}  # algorithm -> (time, done) of 1st event
        self.logged: dict[str, int] = {}
        self.lock = threading.Lock()
        self.progress: Any = None
        self.tasks: dict[str, Any] = {}

    def __enter__(self) -> ProgressDisplay:
        if not self.enabled or not self.console.is_terminal:
            return self
        self.progress = Progress(
            TextColumn("[bold]{task.description:>8}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("episodes"),
            _SpeedColumn(),
            Remaining(),
            TextColumn("team test reward {task.fields[team]}"),
            console=self.console,
        )
        for algorithm in self.config.algorithms:
            self.tasks[algorithm] = self.progress.add_task(
                algorithm, total=self.total, completed=self._done(algorithm), team="–"
            )
        self.progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.progress is not None:
            self.progress.stop()

    def _done(self, algorithm: str) -> float:
        group = self.shards[algorithm]
        weights = [len(s) for s in group]
        return sum(
            self.done[(algorithm, s)] * w for s, w in zip(group, weights, strict=True)
        ) / max(1, sum(weights))

    def _team(self, algorithm: str) -> float:
        values = [
            (v, len(s)) for (a, s), v in self.reward.items() if a == algorithm and math.isfinite(v)
        ]
        if not values:
            return math.nan
        return sum(v * w for v, w in values) / sum(w for _, w in values)

    def __call__(self, event: Mapping[str, Any]) -> None:
        try:
            self._update(event)
        except Exception:  # noqa: BLE001 - never let the display stop training
            pass

    def _update(self, event: Mapping[str, Any]) -> None:
        if not self.enabled:
            return
        algorithm = str(event["algorithm"])
        seeds = [int(s) for s in event["seeds"]]
        key = self._shard_key(algorithm, seeds)
        with self.lock:
            self.done[key] = int(event["episodes_done"])
            self.reward[key] = float(event.get("team_test_reward", math.nan))
            done, team = self._done(algorithm), self._team(algorithm)
            now = time.perf_counter()
            self.first.setdefault(algorithm, (now, done))
            team_text = "–" if not math.isfinite(team) else f"{team:.1f}"
            if self.progress is not None:
                self.progress.update(self.tasks[algorithm], completed=done, team=team_text)
                return
            tenth = int(10 * done // max(1, self.total))
            if tenth <= self.logged.get(algorithm, -1) or not self.console:
                return
            self.logged[algorithm] = tenth
            t0, d0 = self.first[algorithm]
            rate = (done - d0) / (now - t0) if now > t0 else math.nan
            rate_text = f", {rate:.0f} episodes/s" if math.isfinite(rate) and rate > 0 else ""
            self.console.print(
                f"{algorithm}: {done:.0f}/{self.total} episodes ({100 * done / self.total:.0f}%)"
                f"{rate_text}, team test reward {team_text}",
                highlight=False,
                soft_wrap=True,
            )

    def _shard_key(self, algorithm: str, seeds: list[int]) -> tuple[str, tuple[int, ...]]:
        for shard in self.shards.get(algorithm, []):
            if list(shard) == seeds:
                return (algorithm, shard)
        shard = tuple(seeds)
        self.shards.setdefault(algorithm, []).append(shard)
        self.done.setdefault((algorithm, shard), 0)
        return (algorithm, shard)


class _SpeedColumn(ProgressColumn):
    """Episodes per second (of every seed; seeds run in parallel) from rich's estimate."""

    def render(self, task: Any) -> Text:
        speed = task.finished_speed or task.speed
        return Text("– ep/s" if speed is None else f"{speed:.0f} ep/s")
