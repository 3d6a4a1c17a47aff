"""The exact optimum of a run's world, before and after its malfunctions (``coadapt.solver``)."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from collections.abc import Callable, Mapping, Sequence
from functools import lru_cache
from pathlib import Path

import numpy as np

from coadapt import solver
from coadapt.agents import agent_label
from coadapt.config.bridge import host_schedule
from coadapt.config.model import ExperimentConfig
from coadapt.env import core
from coadapt.env.malfunctions import is_stochastic
from coadapt.errors import CoadaptError
from coadapt.io import atomic_write_text

#: The exact optimum's budget in a run (both instances together): expanded states, seconds.
MAX_STATES = 2_000_000
MAX_SECONDS = 120.0
#: The budget of one weighted solve (a relational network a run trained under).
WEIGHTED_MAX_STATES = 1_000_000
WEIGHTED_MAX_SECONDS = 300.0
#: Why the optimum of an instance is unknown, by instance (filled when its solve gives up).
_UNKNOWN: dict[tuple[object, ...], str] = {}
#: Where a solve in progress reports (states, seconds); set by :func:`solver_note`.
_PROGRESS: list[Callable[[int, float], None]] = []


@lru_cache(maxsize=64)
def _solve_cached(
    layout: str,
    max_steps: int | None,
    resource_reward: float,
    step_penalty: float,
    malfunctions: tuple[tuple[str, str], ...],
) -> tuple[float, ...] | None:
    """The optimum's per-agent returns, or None (reason in ``_UNKNOWN``) past the budget; both
    cached, so the output step never repeats a solve that gave up before training."""
    key = (layout, max_steps, resource_reward, step_penalty, malfunctions)
    params = core.make_params(layout, max_steps, dict(malfunctions), resource_reward, step_penalty)
    try:
        solution = solver.solve(
            params,
            max_states=MAX_STATES,
            max_seconds=MAX_SECONDS,
            progress=_PROGRESS[-1] if _PROGRESS else None,
        )
    except CoadaptError as exc:  # too large, or the budget ran out
        _UNKNOWN[key] = str(exc)
        return None
    return tuple(solution.agent_returns)


def solver_note(config: ExperimentConfig, log: Callable[[str], None] | None = None) -> str | None:
    """Solve the run's optimum now, before training (bounded: ``MAX_STATES``, ``MAX_SECONDS``,
    with progress to ``log``); a line saying why it is unknown, or None when it is known or not
    defined (stochastic)."""

    def report(states: int, seconds: float) -> None:
        if log is not None:
            log(f"exact optimum: {states} states expanded in {seconds:.0f} s (budget {MAX_STATES}"
                f" states, {MAX_SECONDS:g} s)")  # fmt: skip

    _PROGRESS.append(report)
    try:
        known = optimal_returns(config)
    finally:
        _PROGRESS.pop()
    if known is not None or unknown_reason(config) is None:
        return None
    return (
        f"the exact optimum is unknown ({unknown_reason(config)}); training goes on and "
        "Table I marks the optimum unknown"
    )


def unknown_reason(config: ExperimentConfig) -> str | None:
    """Why :func:`optimal_returns` gave None for a deterministic world, else None."""
    env = config.env
    for malfunctions in (
        (),
        tuple(sorted(host_schedule(config).at_end().items())),
    ):
        key = (
            env.layout,
            env.max_steps,
            float(env.resource_reward),
            float(env.step_penalty),
            malfunctions,
        )
        if key in _UNKNOWN:
            return _UNKNOWN[key]
    return None


def unknown_optimum(config: ExperimentConfig) -> dict[str, dict[str, float]] | None:
    """NaN optimum rows (shown as "unknown" in Table I) where the solver gave up, else None."""
    if unknown_reason(config) is None:
        return None
    schedule = host_schedule(config)
    nan = {agent_label(k): float("nan") for k in range(schedule.n_agents)}
    result = {"before": dict(nan)}
    if schedule.first_malfunction() is not None:
        result["after"] = dict(nan)
    return result


def optimal_returns(config: ExperimentConfig) -> dict[str, dict[str, float]] | None:
    """The exact solver's best team plan, per agent label: ``{"before": ..., "after": ...}``.

    ``before``: the config's world without malfunctions; ``after``: with the malfunctions in
    force at the end of training (left out when training has none). None when the instance is
    stochastic (an ``erratic`` malfunction) or too large for the solver. Cached in-process per
    (layout, malfunctions).
    """

    env = config.env
    schedule = host_schedule(config)
    final = schedule.at_end()
    if is_stochastic(final):
        return None

    def solve(active: Mapping[str, str]) -> dict[str, float] | None:
        returns = _solve_cached(
            env.layout, env.max_steps, float(env.resource_reward), float(env.step_penalty),
            tuple(sorted(active.items())),
        )  # fmt: skip
        if returns is None:
            return None
        return {agent_label(k): float(v) for k, v in enumerate(returns)}

    before = solve({})
    if before is None:
        return None
    result = {"before": before}
    if schedule.first_malfunction() is not None:
        after = solve(final)
        if after is None:
            return None
        result["after"] = after
    return result


#: Environment variable: the folder of solved weighted optima, or ``off``.
OPTIMA_CACHE_ENV = "COADAPT_OPTIMA_CACHE"
#: Bump when the solver's answers could change: older entries are then ignored.
OPTIMA_CACHE_VERSION = 1


def optima_cache_dir() -> Path | None:
    """Where solved weighted optima are kept between processes (a weighted search takes about
    15 CPU-seconds on the paper's world, and every run of a preset repeats it):
    ``COADAPT_OPTIMA_CACHE`` (a folder, or ``off``), else ``$XDG_CACHE_HOME/coadapt/optima``.
    A JSON file per instance: the answer is a pure function of the key, so no lock is needed."""
    raw = (os.environ.get(OPTIMA_CACHE_ENV) or "").strip()
    if raw.lower() in ("off", "0", "none", "false", "no"):
        return None
    if raw:
        return Path(raw).expanduser()
    try:
        base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    except RuntimeError:  # no home directory
        return None
    return Path(base) / "coadapt" / "optima"


@lru_cache(maxsize=256)
def _solve_weighted_cached(
    layout: str,
    max_steps: int | None,
    resource_reward: float,
    step_penalty: float,
    malfunctions: tuple[tuple[str, str], ...],
    weights: tuple[tuple[float, ...], ...],
) -> tuple[float, tuple[float, ...], int] | str:
    """``(weighted return, per-agent returns, steps)`` of the best plan under ``weights``, or
    the reason it is unknown (past the budget; not kept on disk)."""
    key = json.dumps(
        [OPTIMA_CACHE_VERSION, layout, max_steps, resource_reward, step_penalty,
         malfunctions, weights]
    )  # fmt: skip
    folder = optima_cache_dir()
    path = folder / f"{hashlib.sha256(key.encode()).hexdigest()[:32]}.json" if folder else None
    if path is not None:
        with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
            entry = json.loads(path.read_text())
            if entry["key"] == key:
                return float(entry["weighted"]), tuple(entry["returns"]), int(entry["steps"])
    params = core.make_params(layout, max_steps, dict(malfunctions), resource_reward, step_penalty)
    try:
        solution = solver.solve(
            params,
            weights=np.asarray(weights, np.float64),
            max_states=WEIGHTED_MAX_STATES,
            max_seconds=WEIGHTED_MAX_SECONDS,
        )
    except CoadaptError as exc:
        return str(exc)
    found = (solution.weighted_return, tuple(solution.agent_returns), solution.length)
    if path is not None:
        # A cache that cannot be written only costs the next run the search again.
        with contextlib.suppress(OSError, CoadaptError):
            path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_text(
                path,
                json.dumps(
                    {"key": key, "weighted": found[0], "returns": found[1], "steps": found[2]}
                ),
            )
    return found


def weighted_optimum(
    config: ExperimentConfig, weights: Sequence[Sequence[float]]
) -> dict[str, object] | None:
    """The exact best plan under a relational network ``weights`` (eq. 2) in the world at the
    end of training: ``{"weighted": its weighted return, "team": its team return, "agents":
    {label: return}, "steps": n}``, ``{"unknown": reason}`` past the solver's budget, or None
    for a stochastic world."""
    env = config.env
    final = host_schedule(config).at_end()
    if is_stochastic(final):
        return None
    found = _solve_weighted_cached(
        env.layout, env.max_steps, float(env.resource_reward), float(env.step_penalty),
        tuple(sorted(final.items())), tuple(tuple(float(w) for w in row) for row in weights),
    )  # fmt: skip
    if isinstance(found, str):
        return {"unknown": found}
    weighted, returns, steps = found
    return {
        "weighted": float(weighted),
        "team": float(sum(returns)),
        "agents": {agent_label(k): float(v) for k, v in enumerate(returns)},
        "steps": int(steps),
    }
