"""The main job end to end: train with checkpoints, then write every output of a run folder.

``coadapt reproduce`` and ``coadapt train`` call :func:`run_experiment`; sweeps call
:func:`write_outputs` per condition. A run folder holds::

    config.toml       the fully resolved config (provenance in a comment header)
    metrics.parquet   one row per (algorithm, seed, episode, agent)  (Results.to_frame())
    table.csv/.md     Table I (paper, "Results & Discussion") plus the exact optimum's rows
    figures/          learning curves per algorithm pair, trigger detections, Table I bars
    report.html       one self-contained page: table, figures, verdicts vs the paper, run facts
    checkpoints/      one .npz per (algorithm, seed shard), rewritten after every chunk, and
                      the shard's online parameters at the malfunction episode (the runner's
                      ``*.params-ep<M>.npz`` snapshot, the policy "before" for render/evaluate)

:func:`evaluate_run` and :func:`render_episode` replay greedy policies from those checkpoints.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from coadapt.errors import CoadaptError
from coadapt.experiment.config import ExperimentConfig, load_toml, validate
from coadapt.experiment.runner import (
    Results,
    config_fingerprint,
    default_workers,
    load_checkpoint,
    shard_seeds,
    train,
)

if TYPE_CHECKING:
    import pandas as pd
    from rich.console import Console

#: Table I's window W: each run's last W greedy test points before the malfunction ("before")
#: and at the end of training ("after"). The paper does not give it; with a test every 50
#: episodes, W = 10 spans the last 500 episodes of a phase.
TABLE_WINDOW = 10
#: Files and folders of a run folder that this module writes (and --force replaces).
OUTPUT_FILES = (
    "config.toml",
    "metrics.parquet",
    "table.csv",
    "table.md",
    "report.html",
    "evaluation.csv",
)
OUTPUT_DIRS = ("checkpoints", "figures")
#: Malfunction types that mean "healthy" (a schedule entry that breaks nothing).
_HEALTHY_TYPES = ("none", "healthy", "")
_SHARD_FILE = re.compile(r"^seeds-(\d+)-(\d+)\.npz$")
#: Base of the keys of evaluation episodes (distinct from every training key).
_EVALUATION_KEY = 2**20


# ----- config on disk ------------------------------------------------------------------------
def package_version() -> str:
    try:
        return metadata.version("coadapt")
    except metadata.PackageNotFoundError:  # pragma: no cover - the package is installed
        return "unknown"


def git_revision() -> str | None:
    """``"<12 hex>"`` or ``"<12 hex> (with uncommitted changes)"`` from a checkout, else None."""
    root = Path(__file__).resolve().parents[3]
    if not (root / ".git").exists():
        return None
    try:
        rev = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"],
            capture_output=True, text=True, timeout=10, check=True,
        ).stdout.strip()  # fmt: skip
        status = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, timeout=10, check=True,
        ).stdout.strip()  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    return f"{rev} (with uncommitted changes)" if status else rev


def config_text(config: ExperimentConfig) -> str:
    """``config.toml``: a comment header (provenance, ignored by every TOML reader) + the config."""
    parts = [f"coadapt {package_version()}"]
    revision = git_revision()
    if revision:
        parts.append(f"git {revision}")
    parts.append(f"python {sys.version.split()[0]}")
    header = [
        "# coadapt experiment config, fully resolved (every key, defaults included).",
        "# Run it again with `coadapt train --config <this file>`; # lines are comments.",
        f"# provenance: {'; '.join(parts)}",
        f"# fingerprint: {config_fingerprint(config)} (what --resume checks; name and [run] "
        "do not count)",
        "",
    ]
    return "\n".join(header) + config.to_toml()


def read_run_config(out_dir: str | os.PathLike[str]) -> ExperimentConfig:
    """The config of a run folder (its ``config.toml``)."""
    path = Path(out_dir) / "config.toml"
    if not path.is_file():
        raise CoadaptError(
            f"{str(out_dir)!r} holds no coadapt run (no config.toml); pass the --out folder of "
            "`coadapt reproduce` or `coadapt train`"
        )
    return validate(load_toml(path))


def _flat(data: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(data, dict):
        out: dict[str, Any] = {}
        for key, value in data.items():
            out.update(_flat(value, f"{prefix}{key}."))
        return out
    return {prefix[:-1]: data}


def config_differences(old: ExperimentConfig, new: ExperimentConfig) -> list[str]:
    """``["seeds: 10 -> 4", ...]`` over the keys that change a result (not name, not [run])."""
    a = _flat({k: v for k, v in old.model_dump(mode="json").items() if k not in ("name", "run")})
    b = _flat({k: v for k, v in new.model_dump(mode="json").items() if k not in ("name", "run")})
    return [
        f"{k}: {a.get(k)!r} -> {b.get(k)!r}"
        for k in sorted(set(a) | set(b))
        if a.get(k) != b.get(k)
    ]


# ----- what the config implies ---------------------------------------------------------------
def _breaks(spec_type: str) -> bool:
    return spec_type.strip().lower() not in _HEALTHY_TYPES


def malfunction_episode(config: ExperimentConfig) -> int | None:
    """The first scheduled malfunction that happens during training (splits Table I), or None."""
    episodes = [
        m.episode for m in config.malfunctions if _breaks(m.type) and m.episode < config.episodes
    ]
    return min(episodes) if episodes else None


def malfunctions_in_force(config: ExperimentConfig, episode: int) -> dict[str, str]:
    """``{agent: type}`` at ``episode``, as the trainer's schedule applies them (a later entry
    for the same agent overrides an earlier one)."""
    from coadapt.env.core import agent_index
    from coadapt.env.layouts import get_layout

    n = get_layout(config.env.layout).n_agents
    active: dict[str, str] = {}
    for spec in config.malfunctions:
        if spec.episode <= episode:
            name = f"agent_{agent_index(spec.agent, n)}"
            if _breaks(spec.type):
                active[name] = spec.type.strip().lower()
            else:
                active.pop(name, None)
    return active


def describe_malfunctions(active: Mapping[str, str]) -> str:
    """``{"agent_3": "immobile"}`` -> ``"agent_3 (green) immobile"``; ``"none"`` if empty."""
    from coadapt.env.core import agent_label

    if not active:
        return "none"
    return ", ".join(
        f"{agent} ({agent_label(int(agent.removeprefix('agent_')))}) {kind}"
        for agent, kind in active.items()
    )


def _stochastic(active: Mapping[str, str]) -> bool:
    from coadapt.env import core, rules

    for kind in active.values():
        code, _, prob = core.parse_malfunction(kind)
        if code == rules.ERRATIC and prob > 0:
            return True
    return False


def algorithm_pairs(algorithms: Sequence[str]) -> list[tuple[str, ...]]:
    """Each base algorithm with its ``ca-`` variant where both are present, else alone."""
    present = list(algorithms)
    groups: list[tuple[str, ...]] = []
    used: set[str] = set()
    for name in present:
        if name in used:
            continue
        base = name.removeprefix("ca-")
        group = (base, f"ca-{base}")
        chosen = group if all(a in present for a in group) else (name,)
        groups.append(chosen)
        used.update(chosen)
    return groups


@lru_cache(maxsize=64)
def _solve_cached(
    layout: str,
    max_steps: int | None,
    resource_reward: float,
    step_penalty: float,
    malfunctions: tuple[tuple[str, str], ...],
) -> tuple[float, ...]:
    from coadapt.env import core, solver

    params = core.make_params(layout, max_steps, dict(malfunctions), resource_reward, step_penalty)
    return tuple(solver.solve(params).agent_returns)


def optimal_returns(config: ExperimentConfig) -> dict[str, dict[str, float]] | None:
    """The exact solver's best team plan, per agent label: ``{"before": ..., "after": ...}``.

    ``before``: the config's world without malfunctions; ``after``: with the malfunctions in
    force at the end of training (left out when training has none). None when the instance is
    stochastic (an ``erratic`` malfunction) or too large for the solver. Cached in-process per
    (layout, malfunctions).
    """
    from coadapt.env.core import agent_label

    env = config.env
    final = malfunctions_in_force(config, config.episodes - 1)
    if _stochastic(final):
        return None

    def solve(active: Mapping[str, str]) -> dict[str, float]:
        returns = _solve_cached(
            env.layout, env.max_steps, float(env.resource_reward), float(env.step_penalty),
            tuple(sorted(active.items())),
        )  # fmt: skip
        return {agent_label(k): float(v) for k, v in enumerate(returns)}

    try:
        result = {"before": solve({})}
        if malfunction_episode(config) is not None:
            result["after"] = solve(final)
    except CoadaptError:  # too large for the exact solver
        return None
    return result


# ----- run folders ---------------------------------------------------------------------------
def _is_nonempty_dir(path: Path) -> bool:
    return path.is_dir() and any(path.iterdir())


def existing_shards(checkpoints: Path, algorithm: str) -> dict[tuple[int, ...], Path]:
    """The shard checkpoint files of ``algorithm`` (``seeds-<a>-<b>.npz``), by seed range."""
    folder = checkpoints / algorithm
    out: dict[tuple[int, ...], Path] = {}
    if folder.is_dir():
        for path in sorted(folder.iterdir()):
            match = _SHARD_FILE.match(path.name)
            if match:
                out[(int(match.group(1)), int(match.group(2)))] = path
    return out


def _clear_outputs(out: Path) -> None:
    """--force: remove what a run writes (never anything else in the folder)."""
    for name in OUTPUT_FILES:
        (out / name).unlink(missing_ok=True)
    for name in OUTPUT_DIRS:
        if (out / name).is_dir():
            shutil.rmtree(out / name)


def _check_out_dir(out: Path, config: ExperimentConfig, resume: bool, force: bool) -> None:
    if resume and force:
        raise CoadaptError(
            "--resume and --force exclude each other: continue the run or replace it"
        )
    if out.exists() and not out.is_dir():
        raise CoadaptError(f"--out {str(out)!r} is a file; give a folder")
    if not _is_nonempty_dir(out):
        return
    if force:
        _clear_outputs(out)
        return
    if not resume:
        raise CoadaptError(
            f"output folder {str(out)!r} is not empty; add --resume to continue the run in it, "
            "--force to start over (its results are replaced), or choose another --out"
        )
    if not (out / "config.toml").is_file():
        raise CoadaptError(
            f"{str(out)!r} is not empty but holds no coadapt run (no config.toml); choose "
            "another --out, or --force to write a run into it"
        )
    previous = read_run_config(out)
    if config_fingerprint(previous) != config_fingerprint(config):
        changes = config_differences(previous, config)
        shown = "; ".join(changes[:3]) + (
            f"; and {len(changes) - 3} more" if len(changes) > 3 else ""
        )
        raise CoadaptError(
            f"{str(out)!r} holds a run of another config ({shown}); resume with its options, "
            "use a new --out, or --force to start over"
        )


def _resume_point(
    out: Path, config: ExperimentConfig, workers: int
) -> tuple[int, dict[tuple[str, tuple[int, ...]], int]]:
    """Validate the checkpoints of a run being resumed; returns (workers, episodes done per
    shard). Keeps the original seed sharding (one checkpoint per shard) whatever ``workers``."""
    root = out / "checkpoints"
    seeds = config.seed_list
    found = {a: existing_shards(root, a) for a in config.algorithms}
    ranges = {r for shards in found.values() for r in shards}
    if ranges:
        # The requested sharding if the checkpoints fit it, else the first one they fit.
        for k in [workers, *range(1, len(seeds) + 1)]:
            layout = {(s[0], s[-1]) for s in shard_seeds(seeds, k)}
            if ranges <= layout:
                workers = k
                break
        else:
            raise CoadaptError(
                f"the checkpoints in {str(root)!r} do not split the seeds {seeds[0]}..{seeds[-1]} "
                "into shards of one run; use --force to start over"
            )
    fingerprint = config_fingerprint(config)
    done: dict[tuple[str, tuple[int, ...]], int] = {}
    for algorithm, shards in found.items():
        for path in shards.values():
            meta, _, _ = load_checkpoint(path)  # refuses a corrupt file clearly
            if meta.get("fingerprint") != fingerprint:
                raise CoadaptError(
                    f"checkpoint {str(path)!r} belongs to another config or seed set; "
                    "use a new --out folder or --force to start over"
                )
            done[(algorithm, tuple(meta["seeds"]))] = int(meta["episodes_done"])
    return workers, done


def effective_workers(config: ExperimentConfig, workers: int | None) -> int:
    """What :func:`coadapt.experiment.runner.train` would use for ``workers``."""
    if workers is not None and workers < 1:
        raise CoadaptError(f"--workers must be at least 1, got {workers}")
    n = len(config.seed_list)
    chosen = workers if workers is not None else (config.run.workers or default_workers(n))
    return max(1, min(chosen, n))


def run_experiment(
    config: ExperimentConfig,
    out_dir: str | os.PathLike[str],
    *,
    resume: bool = False,
    force: bool = False,
    workers: int | None = None,
    show_progress: bool = True,
) -> Path:
    """Train every algorithm of ``config`` with checkpoints in ``out_dir/checkpoints``, then
    :func:`write_outputs`. Returns the run folder.

    A non-empty ``out_dir`` is refused unless ``resume`` (continue the run in it: same config,
    same seed sharding; a finished run only has its outputs rewritten) or ``force`` (remove
    what a run writes, then start over). Results are a pure function of the config: a resumed
    run ends with the same metrics as an uninterrupted one.
    """
    out = Path(out_dir)
    _check_out_dir(out, config, resume, force)
    n_workers = effective_workers(config, workers)
    start: dict[tuple[str, tuple[int, ...]], int] = {}
    if resume:
        kept, start = _resume_point(out, config, n_workers)
        if kept != n_workers and show_progress:
            _stderr_console().print(
                f"resuming with the run's own seed sharding: {kept} worker(s) instead of "
                f"{n_workers}"
            )
        n_workers = kept
    out.mkdir(parents=True, exist_ok=True)
    from coadapt.report import atomic_write_text

    atomic_write_text(out / "config.toml", config_text(config))
    shards = shard_seeds(config.seed_list, n_workers)
    if show_progress:
        _stderr_console().print(
            f"{config.name}: {', '.join(config.algorithms)}, {config.seeds} seeds x "
            f"{config.episodes} episodes on {n_workers} worker(s); checkpoints in "
            f"{out / 'checkpoints'}",
            highlight=False,
            soft_wrap=True,
        )
    finished = len(start) == len(config.algorithms) * len(shards) and all(
        done >= config.episodes for done in start.values()
    )
    if finished:
        # Nothing left to train: the outputs come from the checkpoints (what the runner would
        # return), without starting a worker.
        results = results_from_checkpoints(out, config)
    else:
        display = ProgressDisplay(config, shards, start, enabled=show_progress)
        with display:
            results = train(
                config,
                workers=n_workers,
                checkpoint_dir=out / "checkpoints",
                resume=resume,
                progress=display,
            )
    info = {"workers": str(n_workers), "seed shards": ", ".join(_shard_name(s) for s in shards)}
    if finished:
        info["resumed"] = "training had finished: outputs rewritten from the checkpoints"
    elif start:
        info["resumed"] = "; ".join(
            f"{a} seeds {_shard_name(list(s))} from episode {d}"
            for (a, s), d in sorted(start.items())
        )
    write_outputs(results, out, run_info=info)
    return out


def results_from_checkpoints(out_dir: str | os.PathLike[str], config: ExperimentConfig) -> Results:
    """The results of a finished run, read back from its shard checkpoints (wall time NaN)."""
    from coadapt.experiment.runner import AlgorithmResult

    results = Results(config=config, wall_seconds=math.nan)
    for algorithm in config.algorithms:
        parts = [
            load_checkpoint(p)
            for p in existing_shards(Path(out_dir) / "checkpoints", algorithm).values()
        ]
        if not parts:
            raise CoadaptError(f"{str(out_dir)!r} has no checkpoints of {algorithm}")
        parts.sort(key=lambda part: part[0]["seeds"][0])
        for meta, _, _ in parts:
            if int(meta["episodes_done"]) < config.episodes:
                raise CoadaptError(
                    f"{algorithm} seeds {_shard_name(meta['seeds'])} trained only "
                    f"{meta['episodes_done']} of {config.episodes} episodes; resume the run"
                )
        seeds = [int(s) for meta, _, _ in parts for s in meta["seeds"]]
        metrics = {k: np.concatenate([m[k] for _, _, m in parts], axis=1) for k in parts[0][2]}
        results.algorithms[algorithm] = AlgorithmResult(algorithm, seeds, metrics)
    return results


def _shard_name(seeds: Sequence[int]) -> str:
    return f"{seeds[0]}-{seeds[-1]}" if len(seeds) > 1 else str(seeds[0])


# ----- progress ------------------------------------------------------------------------------
def _stderr_console() -> Console:
    from rich.console import Console

    return Console(stderr=True)


class ProgressDisplay:
    """A rich progress bar per algorithm, fed by the runner's per-shard chunk events.

    An algorithm's progress is the seed-weighted mean of its shards' ``episodes_done``; its
    reward is the seed-weighted mean of the shards' latest mean team test reward. On a console
    that is not a terminal it prints a line at every tenth of an algorithm instead. It never
    raises into the runner (a display error must not stop training).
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
        self.console = console if console is not None else _stderr_console()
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
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn
        from rich.progress import TimeRemainingColumn as Remaining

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


class _SpeedColumn:
    """Episodes per second (of every seed; seeds run in parallel) from rich's estimate."""

    def __new__(cls) -> Any:
        from rich.progress import ProgressColumn
        from rich.text import Text

        class SpeedColumn(ProgressColumn):
            def render(self, task: Any) -> Text:
                speed = task.finished_speed or task.speed
                return Text("– ep/s" if speed is None else f"{speed:.0f} ep/s")

        return SpeedColumn()


# ----- outputs -------------------------------------------------------------------------------
def _write_parquet(frame: pd.DataFrame, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        frame.to_parquet(tmp, engine="pyarrow", index=False)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def final_network(results: Results, algorithm: str) -> tuple[Any, int, int]:
    """The relational network in force at the last episode in most seeds: (net, seeds, of)."""
    from coadapt.relations import RelationalNetwork

    weights = np.asarray(results.algorithms[algorithm].metrics["relation_weights"][-1])
    flat = weights.reshape(weights.shape[0], -1)
    unique, counts = np.unique(flat, axis=0, return_counts=True)
    best = int(np.argmax(counts))
    n = weights.shape[-1]
    return RelationalNetwork.from_matrix(unique[best].reshape(n, n)), int(counts[best]), len(flat)


def write_outputs(
    results: Results,
    out_dir: str | os.PathLike[str],
    *,
    run_info: Mapping[str, str] | None = None,
) -> None:
    """Write config.toml, metrics.parquet, table.csv/.md, figures/ and report.html.

    ``run_info`` adds facts to the report's "Run" section (workers, resumed shards, ...).
    """
    from coadapt.report import atomic_write_text
    from coadapt.report.figures import (
        detection_figure,
        learning_curves,
        save_figure,
        table_bar_chart,
    )
    from coadapt.report.html import build_report, machine_info, reproduction_sections
    from coadapt.report.tables import (
        algorithm_name,
        detections_from_metrics,
        paper_table_one,
        per_run_scores,
        recovery_summary,
        recovery_table,
        robust_summary,
        table_one,
        write_table,
    )

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    config = results.config
    toml_text = config_text(config)
    atomic_write_text(out / "config.toml", toml_text)
    frame = results.to_frame()
    _write_parquet(frame, out / "metrics.parquet")

    split = malfunction_episode(config)
    optimum = optimal_returns(config)
    table = table_one(
        frame, split if split is not None else config.episodes, window=TABLE_WINDOW,
        optimal=optimum,
    )  # fmt: skip
    paper = paper_table_one()
    write_table(table, out, paper=paper)

    figures_dir = out / "figures"
    figures: dict[str, str | os.PathLike[str]] = {}
    for pair in algorithm_pairs(config.algorithms):
        nets = {}
        notes = []
        for algorithm in pair:
            net, count, of = final_network(results, algorithm)
            nets[algorithm] = net
            notes.append(f"{algorithm_name(algorithm)}: in {count} of {of} seeds")
        fig = learning_curves(
            frame, algorithms=pair, malfunction_episode=split, optimum=optimum, relations=nets
        )
        stem = "curves-" + "-".join(pair)
        paths = save_figure(fig, figures_dir, stem)
        figures[
            f"Learning curves, {' | '.join(algorithm_name(a) for a in pair)}: training reward "
            "(band: mean ± 95% CI over seeds, smoothed over 50 episodes) and greedy test reward "
            "(lines); dashed: the exact optimum per agent; dotted: the malfunction; inset: the "
            f"relational network at the end of training ({'; '.join(notes)})"
        ] = paths["png"]
    detections = detections_from_metrics(frame)
    fig = detection_figure(detections, split, algorithms=list(config.algorithms))
    detection_paths = save_figure(fig, figures_dir, "detections")
    fig = table_bar_chart(table)
    figures["Table I as bars (95% CI; dashed: the exact optimum)"] = save_figure(
        fig, figures_dir, "table"
    )["png"]

    extra: dict[str, Any] = {}
    if split is not None:
        try:
            recovery = recovery_table(frame, split, window=TABLE_WINDOW, detections=detections)
            summary = recovery_summary(recovery)
            extra["Recovery of the team reward after the malfunction (mean over runs, 95% CI)"] = (
                summary[summary["agent"] == "team"].reset_index(drop=True)
            )
            scores = per_run_scores(frame, split, TABLE_WINDOW)
            extra["Robust summary after the malfunction (IQM, probability of improvement)"] = (
                robust_summary(scores)
            )
        except (CoadaptError, ValueError):
            pass  # too few runs or points for these statistics; Table I still stands

    verdicts = []
    for pair in algorithm_pairs(config.algorithms):
        if len(pair) == 2:
            verdicts += verdicts_for(table, optimum, pair[0], pair[1])
    facts = {"coadapt": package_version()}
    revision = git_revision()
    if revision:
        facts["git revision"] = revision
    facts.update(run_info or {})
    sections = reproduction_sections(
        table=table,
        figures=figures,
        verdicts=verdicts,
        detections=detections,
        detection_plot=detection_paths["png"].read_bytes(),
        extra_tables=extra,
        config_toml=toml_text,
        run_time_s=results.wall_seconds if math.isfinite(results.wall_seconds) else None,
        machine=machine_info(facts),
        discussion=discussion(table, optimum, config, paper),
        paper=paper,
    )
    malfunction = describe_malfunctions(malfunctions_in_force(config, config.episodes - 1))
    subtitle = (
        f"{', '.join(algorithm_name(a) for a in config.algorithms)}; {config.seeds} seeds × "
        f"{config.episodes:,} episodes; malfunction: {malfunction}"
        + (f" from episode {split:,}" if split is not None else "")
    )
    build_report(
        out / "report.html",
        title=f"Collaborative Adaptation: {config.name}",
        sections=sections,
        subtitle=subtitle,
    )


def verdicts_for(
    table: pd.DataFrame,
    optimum: Mapping[str, Mapping[str, float]] | None,
    baseline: str,
    method: str,
) -> list[Any]:
    from coadapt.report.html import verdicts_vs_paper

    return verdicts_vs_paper(table, optimum, baseline=baseline, method=method)


def _team(table: pd.DataFrame, algorithm: str, phase: str) -> tuple[float, int]:
    rows = table[
        (table["algorithm"] == algorithm) & (table["agent"] == "team") & (table["phase"] == phase)
    ]
    if rows.empty:
        return math.nan, 0
    return float(rows["mean"].iloc[0]), int(rows["n"].iloc[0])


def _num(value: float) -> str:
    return "n/a" if not math.isfinite(value) else f"{value:.1f}"


def discussion(
    table: pd.DataFrame,
    optimum: Mapping[str, Mapping[str, float]] | None,
    config: ExperimentConfig,
    paper: pd.DataFrame,
) -> list[str]:
    """The report's discussion: the published table's tension, what was measured, caveats."""
    from coadapt.report.tables import algorithm_name

    paragraphs = []
    before = [
        float(v) for v in paper[(paper["algorithm"] == "ca-vdn") & (paper["phase"] == "before")
        & (paper["agent"] != "team")]["mean"]
    ]  # fmt: skip
    after = [
        float(v) for v in paper[(paper["algorithm"] == "ca-vdn") & (paper["phase"] == "after")
        & (paper["agent"] != "team")]["mean"]
    ]  # fmt: skip
    if optimum is not None and "after" in optimum:
        best = (
            f"in this run's world the exact optimum of the team reward is "
            f"{_num(sum(optimum['before'].values()))} without the malfunction and "
            f"{_num(sum(optimum['after'].values()))} with it"
        )
    elif optimum is not None:
        best = f"the exact optimum here is {_num(sum(optimum['before'].values()))} (no malfunction)"
    else:
        best = "the exact optimum is not available for this config (stochastic or too large)"
    paragraphs.append(
        "A tension in the published Table I: CA-VDN's team reward after the malfunction ("
        + "+".join(f"{v:g}" for v in after)
        + f" ≈ {sum(after):.1f}) exceeds its value before it ("
        + "+".join(f"{v:g}" for v in before)
        + f" ≈ {sum(before):.1f}), yet a malfunction can only restrict the team: an immobile "
        "robot's moves all act as idle, which a healthy robot could have chosen, so the best "
        f"achievable team reward cannot rise. Here {best}. The after-malfunction numbers of "
        "the paper cannot be matched literally under the rewards it states, so this report "
        "judges recovery against the exact optimum instead of the published values."
    )
    measured = []
    for pair in algorithm_pairs(config.algorithms):
        for algorithm in pair:
            b, nb = _team(table, algorithm, "before")
            a, na = _team(table, algorithm, "after")
            measured.append(
                f"{algorithm_name(algorithm)} {_num(b)} before and {_num(a)} after "
                f"({max(nb, na)} runs)"
            )
    if measured:
        paragraphs.append(
            f"Measured team reward (each run's last W = {TABLE_WINDOW} greedy test points of a "
            "phase, averaged over runs): " + "; ".join(measured) + "."
        )
    if config.seeds < 10 or config.episodes < 25_000:
        paragraphs.append(
            f"This run uses {config.seeds} seeds and {config.episodes:,} episodes (the paper: 10 "
            "runs of 25,000): the intervals are wider and the agents have less time to recover "
            "than in the paper, so a verdict here is weaker evidence than the full protocol."
        )
    return paragraphs


# ----- trained policies ----------------------------------------------------------------------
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
        import jax

        index = self.seeds.index(seed)
        return jax.tree_util.tree_map(lambda x: x[index], self.params)


def _state_structure(config: ExperimentConfig, algorithm: str, seeds: list[int]) -> Any:
    import jax

    from coadapt.learn.trainer import Trainer

    trainer = Trainer(config, algorithm)
    return trainer, jax.eval_shape(lambda: trainer.init_batch(seeds))


def _read_policy_file(path: Path, config: ExperimentConfig, algorithm: str | None = None) -> Policy:
    """A shard checkpoint (``seeds-*.npz``) or a parameter snapshot (``*.params-ep*.npz``)."""
    import jax

    from coadapt.experiment import runner

    if not path.is_file():
        raise CoadaptError(f"checkpoint {str(path)!r} does not exist; check the path")
    try:
        with np.load(path, allow_pickle=False) as data:
            is_snapshot = "params/0" in data.files
    except Exception as exc:
        raise CoadaptError(
            f"checkpoint {str(path)!r} is corrupt or unreadable ({type(exc).__name__}); "
            "delete it or rerun with --force"
        ) from None
    if is_snapshot:
        try:
            meta, leaves = runner.load_params_snapshot(path)
        except Exception as exc:
            raise CoadaptError(
                f"checkpoint {str(path)!r} is corrupt or unreadable ({type(exc).__name__})"
            ) from None
    else:
        meta, leaves, _ = load_checkpoint(path)
    if meta.get("fingerprint") != config_fingerprint(config):
        raise CoadaptError(
            f"checkpoint {str(path)!r} belongs to another config than this run folder's "
            "config.toml; pass a checkpoint of this run"
        )
    name = str(meta["algorithm"])
    if algorithm is not None and name != algorithm:
        raise CoadaptError(f"checkpoint {str(path)!r} holds {name}, not {algorithm}")
    seeds = [int(s) for s in meta["seeds"]]
    _, structure = _state_structure(config, name, seeds)
    target = structure.params if is_snapshot else structure
    treedef = jax.tree_util.tree_structure(target)
    shapes = [x.shape for x in jax.tree_util.tree_leaves(target)]
    if len(leaves) != len(shapes) or any(a.shape != b for a, b in zip(leaves, shapes, strict=True)):
        raise CoadaptError(f"checkpoint {str(path)!r} does not match this run's trainer")
    tree = jax.tree_util.tree_unflatten(treedef, [np.asarray(x) for x in leaves])
    params = tree if is_snapshot else tree.params
    return Policy(name, seeds, params, int(meta["episodes_done"]), path)


def _retrain_params(config: ExperimentConfig, algorithm: str, seeds: list[int], until: int) -> Any:
    """Train one shard from scratch to episode ``until`` (chunked like the runner)."""
    from coadapt.learn.trainer import Trainer

    trainer = Trainer(config, algorithm)
    state = trainer.init_batch(seeds)
    done = 0
    while done < until:
        length = min(config.run.chunk_episodes, until - done)
        state, _ = trainer.run_chunk(state, done, length)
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
    first malfunction episode (the runner's snapshot; retrained from scratch, deterministically,
    if the snapshot is missing).
    """
    from coadapt.experiment import runner

    out = Path(out_dir)
    config = config if config is not None else read_run_config(out)
    if algorithm not in config.algorithms:
        raise CoadaptError(
            f"this run has no {algorithm!r}; choose one of {', '.join(config.algorithms)}"
        )
    if when not in ("before", "after"):
        raise CoadaptError(f"--when must be 'before' or 'after', got {when!r}")
    shards = existing_shards(out / "checkpoints", algorithm)
    if not shards:
        raise CoadaptError(
            f"{str(out)!r} has no checkpoints of {algorithm}; train it first (or --resume)"
        )
    split = malfunction_episode(config)
    policies = []
    for (first, last), path in shards.items():
        if seed is not None and not first <= seed <= last:
            continue
        if when == "after":
            policy = _read_policy_file(path, config, algorithm)
            if policy.episodes_done < config.episodes:
                raise CoadaptError(
                    f"{algorithm} seeds {_shard_name(policy.seeds)} trained only "
                    f"{policy.episodes_done} of {config.episodes} episodes; finish the run "
                    "with --resume first"
                )
            policies.append(policy)
            continue
        if split is None:
            raise CoadaptError(
                "this run schedules no malfunction during training, so there is no 'before'; "
                "use --when after"
            )
        snapshot = runner.snapshot_path(path, split)
        if snapshot.is_file():
            policies.append(_read_policy_file(snapshot, config, algorithm))
            continue
        meta, _, _ = load_checkpoint(path)
        seeds = [int(s) for s in meta["seeds"]]
        if log is not None:
            log(
                f"no parameter snapshot at episode {split} for {algorithm} seeds "
                f"{_shard_name(seeds)}; retraining them to it from scratch (deterministic)"
            )
        params = _retrain_params(config, algorithm, seeds, split)
        policies.append(Policy(algorithm, seeds, params, split, path, recomputed=True))
    return policies


def _evaluation_env(config: ExperimentConfig, algorithm: str, episodes_done: int) -> Any:
    """The trainer and the environment as it is at the last episode the policy trained."""
    import jax.numpy as jnp

    from coadapt.learn.trainer import Trainer

    trainer = Trainer(config, algorithm)
    n = trainer.spec.n_agents
    episode = jnp.int32(max(0, episodes_done - 1))
    env_params = trainer.env_params.with_malfunctions(trainer.schedule.malfunctions_at(episode, n))
    return trainer, env_params


#: One jitted greedy evaluator per config (fingerprint): see :func:`_greedy_returns`.
_EVALUATORS: dict[str, Any] = {}


def _greedy_returns(config: ExperimentConfig, algorithm: str) -> Any:
    """A jitted ``(params (S, ...), env_params, keys (S, E)) -> returns (S, E, n)`` of greedy
    episodes. The acting networks are the same for every algorithm of a config (algorithms
    differ in mixer and relational network only), so one compilation serves them all."""
    import jax

    from coadapt.learn.trainer import Trainer

    key = config_fingerprint(config)
    if key not in _EVALUATORS:
        trainer = Trainer(config, algorithm)

        def returns(params: Any, env_params: Any, episode_key: jax.Array) -> jax.Array:
            return trainer.rollout(params, env_params, episode_key, jax.numpy.float32(0.0))[2]

        over_episodes = jax.vmap(returns, in_axes=(None, None, 0))
        _EVALUATORS[key] = jax.jit(jax.vmap(over_episodes, in_axes=(0, None, 0)))
    return _EVALUATORS[key]


def _episode_keys(seeds: Sequence[int], episodes: int) -> Any:
    """``(seeds, episodes)`` keys ``fold_in(fold_in(K, seed), i)``."""
    import jax

    base = jax.random.PRNGKey(_EVALUATION_KEY)

    def key(seed: jax.Array, i: jax.Array) -> jax.Array:
        return jax.random.fold_in(jax.random.fold_in(base, seed), i)

    over_episodes = jax.vmap(key, in_axes=(None, 0))
    return jax.vmap(over_episodes, in_axes=(0, None))(
        jax.numpy.asarray(list(seeds)), jax.numpy.arange(episodes)
    )


def evaluate_policies(
    config: ExperimentConfig, policies: Sequence[Policy], episodes: int
) -> dict[tuple[str, int], np.ndarray]:
    """``{(algorithm, seed): returns (episodes, agents)}`` of greedy episodes under the
    malfunctions in force at each policy's last trained episode. The key of episode ``i`` of
    ``seed`` is ``fold_in(fold_in(K, seed), i)``: the same for every algorithm."""

    if episodes < 1:
        raise CoadaptError(f"--episodes must be at least 1, got {episodes}")
    out: dict[tuple[str, int], np.ndarray] = {}
    for policy in policies:
        _, env_params = _evaluation_env(config, policy.algorithm, policy.episodes_done)
        batched = _greedy_returns(config, policy.algorithm)
        keys = _episode_keys(policy.seeds, episodes)
        values = np.asarray(batched(policy.params, env_params, keys), dtype=np.float64)
        for k, seed in enumerate(policy.seeds):
            out[(policy.algorithm, seed)] = values[k]
    return out


def evaluate_run(
    out_dir: str | os.PathLike[str],
    episodes: int = 100,
    checkpoint: str | os.PathLike[str] | None = None,
) -> pd.DataFrame:
    """Greedy re-evaluation of a run's final (or one given) checkpoint; writes evaluation.csv.

    Per algorithm and agent (and ``team``): the mean over seeds of each seed's mean return over
    ``episodes`` greedy episodes, with a Student-t 95% CI over seeds. Columns: ``algorithm,
    agent, mean, ci95_low, ci95_high, n, episodes, checkpoint_episode, malfunctions,
    deterministic``. Without an ``erratic`` malfunction the greedy episodes are deterministic:
    every episode of a seed is the same, and the interval is the spread across seeds.
    """
    import pandas as pd

    from coadapt.env.core import agent_label
    from coadapt.report import atomic_write_text
    from coadapt.report.stats import mean_ci

    out = Path(out_dir)
    config = read_run_config(out)
    if checkpoint is not None:
        single = _read_policy_file(Path(checkpoint), config)
        groups = {single.algorithm: [single]}
    else:
        groups = {a: load_policies(out, a, "after", config=config) for a in config.algorithms}
    rows = []
    for algorithm, policies in groups.items():
        returns = evaluate_policies(config, policies, episodes)
        stacked = np.stack([returns[(algorithm, s)] for p in policies for s in p.seeds])
        done = policies[0].episodes_done
        active = malfunctions_in_force(config, max(0, done - 1))
        deterministic = not _stochastic(active)
        per_seed = stacked.mean(axis=1)  # (seeds, n)
        labels = [agent_label(k) for k in range(stacked.shape[-1])]
        columns = [*labels, "team"]
        values = np.concatenate([per_seed, per_seed.sum(axis=1, keepdims=True)], axis=1)
        for j, label in enumerate(columns):
            interval = mean_ci(values[:, j])
            rows.append(
                {
                    "algorithm": algorithm,
                    "agent": label,
                    "mean": interval.mean,
                    "ci95_low": interval.low,
                    "ci95_high": interval.high,
                    "n": interval.n,
                    "episodes": episodes,
                    "checkpoint_episode": done,
                    "malfunctions": describe_malfunctions(active),
                    "deterministic": deterministic,
                }
            )
    frame = pd.DataFrame(rows)
    atomic_write_text(out / "evaluation.csv", frame.to_csv(index=False))
    return frame


#: Jitted (greedy action, environment step) per config fingerprint, for :func:`render_episode`.
_ACTORS: dict[str, tuple[Any, Any]] = {}


def _greedy_actor(config: ExperimentConfig, trainer: Any) -> tuple[Any, Any]:
    """``act(params, obs) -> actions`` (argmax of every agent's Q) and ``core.step``, jitted
    once per config (the acting networks are the same for all its algorithms)."""
    import jax
    import jax.numpy as jnp

    from coadapt.env import core

    key = config_fingerprint(config)
    if key not in _ACTORS:
        networks = trainer.networks

        def act(params: Any, obs: jax.Array) -> jax.Array:
            return jnp.argmax(networks.apply(params["agents"], obs), axis=-1).astype(jnp.int32)

        _ACTORS[key] = (jax.jit(act), jax.jit(core.step))
    return _ACTORS[key]


@dataclass
class Rendering:
    """What :func:`render_episode` wrote and saw."""

    path: Path
    frames: int
    returns: dict[str, float]
    malfunctions: str
    #: Per malfunctioning agent: ``moves`` (steps in which it changed cell: pushes, for an
    #: immobile agent) and ``on_resource`` (whether it ends the episode on a resource).
    broken: dict[str, dict[str, Any]]
    episodes_done: int
    recomputed: bool


def render_episode(
    out_dir: str | os.PathLike[str],
    algorithm: str,
    seed: int,
    when: str,
    gif: str | os.PathLike[str] | None = None,
    *,
    force: bool = False,
    fps: int = 3,
    log: Callable[[str], None] | None = None,
) -> Rendering:
    """An animated GIF of one greedy episode of ``algorithm``'s policy for ``seed``.

    ``before``: the parameters at the first malfunction episode in the healthy world; ``after``:
    the final parameters under the malfunctions in force at the end of training. An existing
    ``gif`` is refused unless ``force``.
    """
    import jax

    from coadapt.env import core, render

    out = Path(out_dir)
    config = read_run_config(out)
    if seed not in config.seed_list:
        raise CoadaptError(
            f"seed {seed} is not in this run; choose one of "
            f"{config.seed_list[0]}..{config.seed_list[-1]}"
        )
    target = Path(gif) if gif is not None else out / f"{algorithm}-seed{seed}-{when}.gif"
    if target.exists() and not force:
        raise CoadaptError(f"{str(target)!r} exists; pass --force to overwrite it or another --gif")
    policies = load_policies(out, algorithm, when, config=config, log=log, seed=seed)
    policy = next((p for p in policies if seed in p.seeds), None)
    if policy is None:
        raise CoadaptError(f"{str(out)!r} has no checkpoint of {algorithm} for seed {seed}")
    trainer, env_params = _evaluation_env(config, algorithm, policy.episodes_done)
    params = policy.for_seed(seed)
    act, step = _greedy_actor(config, trainer)
    key = jax.random.fold_in(jax.random.PRNGKey(_EVALUATION_KEY), seed)
    key, reset_key = jax.random.split(key)
    obs, state = core.reset(reset_key, env_params)
    states = [state]
    total = np.zeros(env_params.n_agents)
    on_resource = np.zeros(env_params.n_agents, bool)
    moves = np.zeros(env_params.n_agents, np.int64)
    for _ in range(env_params.max_steps):
        key, step_key = jax.random.split(key)
        actions = act(params, obs)
        obs, state, rewards, terminated, truncated, info = step(
            step_key, state, actions, env_params
        )
        moves += np.any(np.asarray(state.positions) != np.asarray(states[-1].positions), axis=-1)
        states.append(state)
        total += np.asarray(rewards, dtype=np.float64)
        on_resource = np.asarray(info["on_resource"], bool)
        if bool(terminated) or bool(truncated):
            break
    frames = [render.render_rgb(env_params, s) for s in states]
    render.write_gif(frames, target, fps=fps)
    active = malfunctions_in_force(config, max(0, policy.episodes_done - 1))
    from coadapt.env.core import agent_index, agent_label

    n = env_params.n_agents
    return Rendering(
        path=target,
        frames=len(frames),
        returns={agent_label(k): float(total[k]) for k in range(n)},
        malfunctions=describe_malfunctions(active),
        broken={
            a: {
                "moves": int(moves[agent_index(a, n)]),
                "on_resource": bool(on_resource[agent_index(a, n)]),
            }
            for a in active
        },
        episodes_done=policy.episodes_done,
        recomputed=policy.recomputed,
    )


__all__ = [
    "OUTPUT_DIRS",
    "OUTPUT_FILES",
    "TABLE_WINDOW",
    "Policy",
    "ProgressDisplay",
    "Rendering",
    "algorithm_pairs",
    "config_text",
    "evaluate_run",
    "load_policies",
    "malfunction_episode",
    "optimal_returns",
    "read_run_config",
    "render_episode",
    "run_experiment",
    "write_outputs",
]
