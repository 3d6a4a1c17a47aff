"""The progress display of a run: a rich bar per algorithm, fed by the shards' chunk events."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Mapping, Sequence
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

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
        # Speed counts the episodes trained here: a shard resumed from a checkpoint or forked
        # from its base's prefix jumps at its first event, and that jump is not speed.
        self.first: dict[str, float] = {}  # algorithm -> time of its first event
        self.baseline: dict[tuple[str, tuple[int, ...]], int] = {}  # shard -> 1st episodes_done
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
            TextColumn("{task.fields[speed]}"),
            TextColumn("team test reward {task.fields[team]}"),
            console=self.console,
        )
        for algorithm in self.config.algorithms:
            self.tasks[algorithm] = self.progress.add_task(
                algorithm,
                total=self.total,
                completed=self._done(algorithm),
                team="–",
                speed="compiling…",  # until its first chunk lands (the first compile: tens of s)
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

    def _rate(self, algorithm: str, now: float) -> float:
        """Episodes per second trained here since the algorithm's first event (seed-weighted as
        :meth:`_done`; a shard's first ``episodes_done`` is its baseline)."""
        group = self.shards[algorithm]
        gained = sum(
            (self.done[(algorithm, s)] - self.baseline[(algorithm, s)]) * len(s)
            for s in group
            if (algorithm, s) in self.baseline
        ) / max(1, sum(len(s) for s in group))
        elapsed = now - self.first[algorithm]
        return gained / elapsed if elapsed > 0 and gained > 0 else math.nan

    def _speed_text(self, algorithm: str, done: float, now: float) -> str:
        rate = self._rate(algorithm, now)
        if not math.isfinite(rate):
            return "– ep/s"
        left = (self.total - done) / rate
        return f"{rate:.0f} ep/s, {_clock(left)} left"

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
            self.baseline.setdefault(key, self.done[key])
            self.reward[key] = float(event.get("team_test_reward", math.nan))
            done, team = self._done(algorithm), self._team(algorithm)
            now = time.perf_counter()
            self.first.setdefault(algorithm, now)
            team_text = "–" if not math.isfinite(team) else f"{team:.1f}"
            speed = self._speed_text(algorithm, done, now)
            if self.progress is not None:
                self.progress.update(
                    self.tasks[algorithm], completed=done, team=team_text, speed=speed
                )
                return
            tenth = int(10 * done // max(1, self.total))
            if tenth <= self.logged.get(algorithm, -1) or not self.console:
                return
            self.logged[algorithm] = tenth
            self.console.print(
                f"{algorithm}: {done:.0f}/{self.total} episodes ({100 * done / self.total:.0f}%)"
                f", {speed}, team test reward {team_text}",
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


def _clock(seconds: float) -> str:
    """``3725`` -> ``1:02:05``."""
    whole = max(0, round(seconds))
    hours, rest = divmod(whole, 3600)
    return f"{hours}:{rest // 60:02d}:{rest % 60:02d}"


class SweepProgress:
    """A sweep's display, fed by :func:`coadapt.experiment.sweep.run_sweep`'s events: a line per
    landed shard, and on a terminal a bar of shards under them. The time left is the time so
    far scaled by the seed-episodes left over those landed in this session (a shard forked
    from its base's prefix costs less than it counts, so the estimate errs long)."""

    def __init__(self, total_shards: int, console: Console | None = None) -> None:
        self.console = console if console is not None else stderr_console()
        self.total = total_shards
        self.start = time.perf_counter()
        self.trained = 0  # seed-episodes landed in this session
        self.progress: Any = None
        self.task: Any = None

    def __enter__(self) -> SweepProgress:
        if self.console.is_terminal:
            self.progress = Progress(
                TextColumn("[bold]sweep"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("shards, {task.fields[left]}"),
                console=self.console,
            )
            self.task = self.progress.add_task("sweep", total=self.total, left="time left –")
            self.progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.progress is not None:
            self.progress.stop()

    def time_left(self, event: Mapping[str, Any]) -> str:
        self.trained += int(event.get("seed_episodes", 0))
        left = int(event.get("seed_episodes_left", 0))
        elapsed = time.perf_counter() - self.start
        if left == 0:
            return "done"
        if self.trained == 0:
            return "time left –"
        return f"{_clock(elapsed * left / self.trained)} left"

    def __call__(self, event: Mapping[str, Any]) -> None:
        kind = event.get("event")
        if kind == "landed":
            left = self.time_left(event)
            host = f" on {event['host']}" if event.get("host") else ""
            line = f"[{event['done']}/{event['total']}] {event['shard']}: {event['seconds']:.1f} s{host}"
            if self.progress is not None:
                self.progress.update(self.task, completed=int(event["done"]), left=left)
            else:
                line += f"; {left}"
            self.console.print(line, highlight=False, soft_wrap=True, markup=False)
        elif kind == "failed":
            self.console.print(
                f"FAILED {event['shard']}: {event['error']}", highlight=False, markup=False
            )
        elif kind == "cell":
            self.console.print(f"  cell {event['cell']}: outputs written", highlight=False)
