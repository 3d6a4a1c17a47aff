"""The exact optimum of a run's world, before and after its malfunctions (``env.solver``)."""

from __future__ import annotations

from collections.abc import Mapping
from functools import lru_cache

from coadapt.agents import agent_label
from coadapt.errors import CoadaptError
from coadapt.experiment.config import ExperimentConfig
from coadapt.experiment.schedule import host_schedule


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

    from coadapt.env.malfunctions import is_stochastic

    env = config.env
    schedule = host_schedule(config)
    final = schedule.at_end()
    if is_stochastic(final):
        return None

    def solve(active: Mapping[str, str]) -> dict[str, float]:
        returns = _solve_cached(
            env.layout, env.max_steps, float(env.resource_reward), float(env.step_penalty),
            tuple(sorted(active.items())),
        )  # fmt: skip
        return {agent_label(k): float(v) for k, v in enumerate(returns)}

    try:
        result = {"before": solve({})}
        if schedule.first_malfunction() is not None:
            result["after"] = solve(final)
    except CoadaptError:  # too large for the exact solver
        return None
    return result
