"""The exact optimum of a run's world, before and after its malfunctions (``env.solver``)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from functools import lru_cache

from coadapt.agents import agent_label
from coadapt.errors import CoadaptError
from coadapt.experiment.config import ExperimentConfig
from coadapt.experiment.schedule import host_schedule

#: The exact optimum's budget in a run (both instances together): expanded states, seconds.
MAX_STATES = 2_000_000
MAX_SECONDS = 120.0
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
    from coadapt.env import core, solver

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

    from coadapt.env.malfunctions import is_stochastic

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
