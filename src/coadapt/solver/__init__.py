"""The exact solver of small grid-world instances: the best joint plan and its returns.

Without ``erratic`` malfunctions the environment is deterministic, so the best team return is
a shortest path in the joint state space of ``(positions, consumed, time)``. States are
expanded with the environment's own :func:`coadapt.env.core.step`, batched with
``jax.jit(jax.vmap(...))`` over many states times every joint action, so the solver holds no
second copy of the rules.

Cost rewriting. Let ``c_j = sum_i w_ij`` be the coefficient of agent ``j``'s reward in the
relational team reward (paper, eq. 2; ``c_j = 1`` without weights), ``rho`` the resource
reward and ``U`` the resources left. For any potential ``Phi`` of the state with ``Phi = 0`` at
termination, the weighted return of an episode ``s_0 .. s_T`` with rewards ``r_t`` is::

    sum_t c . r_t = Phi(s_0) - [ sum_t cost_t + Phi(s_T) ],   cost_t = Phi(s_{t-1}) - Phi(s_t) - c . r_t

so maximizing the return is a uniform-cost (Dijkstra) search as long as every ``cost_t >= 0``,
with the terminal cost ``Phi(s_T)`` on truncation. With ``Phi = rho * c_max * U`` (``c_max =
max_j c_j``)::

    cost_t = rho * sum_{j eats} (c_max - c_j) + penalty * U_t * sum_{j off a resource} c_j >= 0

This is tight when all ``c_j`` are equal (no weights, or ``self``). Under a support network
every consumption by an unsupported agent costs ``rho * (c_max - c_j)``, so the search must
rule out many more cheap detours first (see :func:`solve` for sizes). The weighted search
starts from the unweighted optimum, valued under the weights, as its bound, and is an A*
search with an admissible bound on the cost to come (:class:`_TourBound`): the supported
agents must travel, one cell per step at most, to whatever they are to eat.

Ties between plans of equal weighted return go to the better unweighted team return, then to
the shorter plan. Nodes ``(state, time)`` are deduplicated keeping the cheapest; ``time`` is
part of a node because truncation at ``max_steps`` depends on it.
"""

from __future__ import annotations

import time as clock
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from coadapt.env import core, rules
from coadapt.errors import UserError
from coadapt.solver.instance import (
    MAX_TRANSITIONS_PER_CALL,
    Budget,
    _Instance,
    distinct_joint_actions,
)
from coadapt.solver.search import (
    _COST_DECIMALS,
    MAX_RESOURCES_FOR_TOUR_BOUND,
    _Plan,
    _search,
    _TourBound,
)

__all__ = [
    "DEFAULT_MAX_SECONDS",
    "DEFAULT_MAX_STATES",
    "MAX_RESOURCES_FOR_TOUR_BOUND",
    "MAX_TRANSITIONS_PER_CALL",
    "Solution",
    "_COST_DECIMALS",
    "_Instance",
    "_TourBound",
    "check_deterministic",
    "distinct_joint_actions",
    "reward_coefficients",
    "solve",
]

#: Default limit on expanded states (all runs together); the paper's instances need far fewer.
DEFAULT_MAX_STATES = 2_000_000
#: The default time budget of ``coadapt env solve``, in seconds.
DEFAULT_MAX_SECONDS = 120.0


@dataclass(frozen=True)
class Solution:
    """The best plan of an instance (optionally under relational weights) and its returns.

    ``agent_returns`` and ``team_return`` are the plan's unweighted returns (team = their sum);
    ``weighted_return = sum_j c_j * agent_returns[j]`` with ``c_j = sum_i w_ij`` (eq. 2), the
    objective the plan maximizes. ``plan`` holds one joint action (agent order) per step.
    """

    team_return: float
    agent_returns: tuple[float, ...]
    weighted_return: float
    length: int
    plan: list[tuple[int, ...]]
    visited_states: int
    coefficients: tuple[float, ...] = field(compare=False)


def reward_coefficients(weights: Any, n_agents: int) -> np.ndarray:
    """``c_j = sum_i w_ij``: agent ``j``'s coefficient in the team reward (paper, eq. 2).

    ``weights`` is ``None`` (all ones), an ``(n, n)`` matrix or anything with a ``.weights``
    matrix, such as :class:`coadapt.relations.RelationalNetwork`.
    """
    if weights is None:
        return np.ones(n_agents, np.float64)
    matrix = np.asarray(getattr(weights, "weights", weights), dtype=np.float64)
    if matrix.shape != (n_agents, n_agents):
        raise UserError(
            f"relational weights have shape {matrix.shape}; give an {n_agents}x{n_agents} matrix"
        )
    if not np.all(np.isfinite(matrix)) or np.any(matrix < 0):
        raise UserError("relational weights must be finite and nonnegative (paper: in [0, 1])")
    return matrix.sum(axis=0)


def check_deterministic(params: core.EnvParams) -> None:
    """Refuse instances whose transitions are random: an agent whose malfunction kind draws at
    random (``erratic`` with ``p > 0``; see ``rules.MalfunctionKind.stochastic``)."""
    kind = np.asarray(params.malfunctions.kind).tolist()
    prob = np.asarray(params.malfunctions.prob).tolist()
    known = [
        (k, rules.kind_of(c)) for k, c in enumerate(kind) if 0 < c < len(rules.MALFUNCTION_KINDS)
    ]
    random = [(k, spec.name) for k, spec in known if spec.stochastic(prob[k])]
    if random:
        agents = ", ".join(f"agent_{k}" for k, _ in random)
        names = " or ".join(dict.fromkeys(name for _, name in random))
        fixed = [k.name for k in rules.MALFUNCTION_KINDS[1:] if not k.random]
        raise UserError(
            f"the exact solver needs a deterministic environment but {agents} is {names}; "
            f"use {', '.join(fixed)} or no malfunction"
        )


def solve(
    params: core.EnvParams,
    weights: Any = None,
    max_states: int = DEFAULT_MAX_STATES,
    max_seconds: float | None = None,
    progress: Callable[..., None] | None = None,
    started: float | None = None,
) -> Solution:
    """The joint plan with the best (weighted) team return, by exact uniform-cost search.

    ``weights`` is ``None`` (every agent's reward counts once, as in VDN), an ``(n, n)`` matrix
    ``w_ij`` or a :class:`coadapt.relations.RelationalNetwork` (paper eq. 2: agent ``j``'s
    reward counts ``sum_i w_ij`` times). ``max_states`` bounds the expanded states and
    ``max_seconds`` the wall time of every phase together (building the instance, compiling,
    searching, bounding, replaying), counted from ``started`` (a ``time.perf_counter()``;
    default: the call); past either a :class:`~coadapt.errors.SolverBudgetError` (a
    CoadaptError) naming the limit is raised, the time checked at least once per device call.
    ``progress(states, seconds, phase)`` (or ``progress(states, seconds)``) is called about
    every ten seconds in every phase (see :class:`~coadapt.solver.instance.Budget`).
    Erratic malfunctions (and any random kind) are refused (not deterministic).

    Sizes on the paper's world (25 steps): 324 expanded states without malfunction, 156 with
    ``agent_3`` immobile (a few seconds, mostly compilation); under ``support:agent_3`` about
    100k with ``agent_3`` immobile (about 15 s of CPU) and far more with every agent healthy.
    """
    if max_seconds is not None and not max_seconds > 0:
        raise UserError(f"max_seconds must be a positive number, got {max_seconds}")
    budget = Budget(
        max_states,
        max_seconds,
        progress,
        began=clock.perf_counter() if started is None else started,
    )
    budget.enter("building")
    check_deterministic(params)
    coeff = reward_coefficients(weights, params.n_agents)
    if float(params.resource_reward) < 0 or float(params.step_penalty) < 0:
        raise UserError("the exact solver needs a nonnegative resource reward and step penalty")
    inst = _Instance(params, budget)
    ones = np.ones(params.n_agents)
    budget.enter("searching")
    plan, visited = _search(inst, ones, None, budget)
    assert plan is not None  # every episode ends by max_steps
    if not np.allclose(coeff, 1.0):
        # The unweighted optimum, valued under the weights, bounds the weighted search.
        budget.enter("replaying")
        returns = inst.replay_returns(plan.indices)
        plan = _Plan(float(coeff @ returns), plan.plain, plan.length, plan.indices)
        if not np.allclose(coeff, coeff[0]):
            bound: _TourBound | None = None
            if params.n_resources <= MAX_RESOURCES_FOR_TOUR_BOUND:
                budget.enter("bounding")
                bound = _TourBound(inst, coeff, budget.tick)
            budget.enter("searching")
            found, count = _search(inst, coeff, plan, budget, bound)
            visited += count
            if found is not None and found.beats(plan):
                plan = found
    budget.enter("replaying")
    returns = inst.replay_returns(plan.indices)
    weighted = float(coeff @ returns)
    if abs(weighted - plan.weighted) > 1e-3 * max(1.0, abs(weighted)):
        raise RuntimeError(  # pragma: no cover - guards the cost rewriting
            f"the replayed weighted return {weighted} differs from the search's {plan.weighted}"
        )
    return Solution(
        team_return=float(returns.sum()),
        agent_returns=tuple(float(x) for x in returns),
        weighted_return=weighted,
        length=len(plan.indices),
        plan=[tuple(int(a) for a in inst.joint_actions[i]) for i in plan.indices],
        visited_states=visited,
        coefficients=tuple(float(c) for c in coeff),
    )
