"""The exact solver: the paper's optima, brute-force agreement, weights, replays and errors."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from coadapt import solver
from coadapt.env import core, rules
from coadapt.errors import CoadaptError
from coadapt.relations import RelationalNetwork, parse_relations

KEY = jax.random.PRNGKey(0)
_step = jax.jit(core.step)


def replay(params: core.EnvParams, plan: list[tuple[int, ...]]) -> tuple[np.ndarray, list]:
    """Per-agent returns and per-step ``(state, info)`` of ``plan``, through core.step."""
    _, state = core.reset(KEY, params)
    total = np.zeros(params.n_agents)
    steps = []
    for t, actions in enumerate(plan):
        _, state, rewards, terminated, truncated, info = _step(
            KEY, state, jnp.asarray(actions, jnp.int32), params
        )
        total += np.asarray(rewards, dtype=np.float64)
        steps.append((state, {k: np.asarray(v) for k, v in info.items()}))
        ended = bool(terminated) or bool(truncated)
        # A plan ends exactly when its episode does.
        assert ended == (t == len(plan) - 1)
    return total, steps


def assert_replays(params: core.EnvParams, solution: solver.Solution) -> None:
    total, _ = replay(params, solution.plan)
    assert tuple(total.tolist()) == solution.agent_returns
    assert solution.team_return == pytest.approx(float(total.sum()))
    assert solution.length == len(solution.plan)
    coeff = np.asarray(solution.coefficients)
    assert solution.weighted_return == pytest.approx(float(coeff @ total))


def _all_sequences_returns(
    actions: jax.Array, params: core.EnvParams
) -> tuple[jax.Array, jax.Array]:
    """Returns and lengths of one fixed joint-action sequence (frozen once the episode ends)."""
    _, start = core.reset(KEY, params)

    def body(carry, joint):  # type: ignore[no-untyped-def]
        state, done, total, length = carry
        _, new, rewards, terminated, truncated, _ = core.step(KEY, state, joint, params)
        total = total + jnp.where(done, 0.0, rewards)
        state = jax.tree.map(lambda old, fresh: jnp.where(done, old, fresh), state, new)
        length = length + (~done).astype(jnp.int32)
        return (state, done | terminated | truncated, total, length), None

    init = (start, jnp.bool_(False), jnp.zeros(params.n_agents), jnp.int32(0))
    (_, _, total, length), _ = jax.lax.scan(body, init, actions)
    return total, length


_brute_batch = jax.jit(jax.vmap(_all_sequences_returns, in_axes=(0, None)))


def brute_force_returns(params: core.EnvParams) -> tuple[np.ndarray, np.ndarray]:
    """Per-agent returns and lengths of every joint-action sequence of ``max_steps`` steps."""
    n, horizon = params.n_agents, params.max_steps
    joint = np.asarray(list(itertools.product(range(rules.N_ACTIONS), repeat=n)), np.int32)
    sequences = np.asarray(list(itertools.product(range(len(joint)), repeat=horizon)))
    total, length = _brute_batch(jnp.asarray(joint[sequences]), params)
    return np.asarray(total, dtype=np.float64), np.asarray(length)


def best_of(total: np.ndarray, length: np.ndarray, coeff: np.ndarray) -> tuple[float, float, int]:
    """(best weighted return, best team return among those, shortest length among those)."""
    weighted = total @ coeff
    best = weighted.max()
    tied = np.isclose(weighted, best, rtol=0, atol=1e-6)
    team = total.sum(axis=1)
    best_team = team[tied].max()
    tied &= np.isclose(team, best_team, rtol=0, atol=1e-6)
    return float(best), float(best_team), int(length[tied].min())


def test_paper_optimum_is_plus_six_each() -> None:
    """(a) Before any malfunction every agent walks to its nearest corner: +6 each in 2 steps."""
    params = core.make_params()
    solution = solver.solve(params)
    assert solution.agent_returns == (6.0, 6.0, 6.0, 6.0)
    assert solution.team_return == 24.0
    assert solution.weighted_return == 24.0
    assert solution.length == 2
    assert solution.visited_states > 0
    assert_replays(params, solution)


def test_immobile_agent_is_pushed_onto_a_resource() -> None:
    """(b) With agent_3 immobile, the best plan pushes it onto a resource it then eats."""
    params = core.make_params(malfunctions={"agent_3": "immobile"})
    solution = solver.solve(params)
    assert_replays(params, solution)
    _, steps = replay(params, solution.plan)
    start = np.asarray(params.agent_starts)[3]
    positions = [np.asarray(state.positions)[3] for state, _ in steps]
    assert any((p != start).any() for p in positions)
    assert any(info["consumed"][3] > 0 for _, info in steps)
    assert all(info["effective_actions"][3] == rules.IDLE for _, info in steps)
    # Eating its resource is worth more to the team than leaving it: agent_3 ends positive.
    assert solution.agent_returns[3] > 0
    # The healthy optimum is out of reach once an agent cannot move on its own.
    assert solution.team_return < solver.solve(core.make_params()).team_return


# Tiny instances that share one shape (2x3, 2 agents, 2 resources, 3 steps), so that the brute
# force and the solver compile once for all of them.
TINY = [
    ("0.*\n*.1", None, {}),
    ("0*1\n..*", None, {}),
    ("01*\n*..", {"agent_1": "immobile"}, {}),
    ("*01\n..*", {"agent_0": "one-way:down"}, {}),
    ("*0.\n.1*", {"agent_1": "one-way:right"}, {}),
    # Penalties dear and food cheap: stopping early (truncation) and safe spots matter.
    ("0.*\n*.1", None, {"resource_reward": 1.0, "step_penalty": 3.0}),
    ("*.1\n0.*", {"agent_1": "immobile"}, {"resource_reward": 2.0, "step_penalty": 1.0}),
]
WEIGHTS = [None, np.array([[1.0, 1.0], [0.0, 1.0]]), np.array([[1.0, 0.0], [0.5, 0.2]])]


@pytest.mark.parametrize("layout, malfunctions, rewards", TINY)
def test_matches_brute_force(layout: str, malfunctions: dict | None, rewards: dict) -> None:
    params = core.make_params(layout, max_steps=3, malfunctions=malfunctions, **rewards)
    total, length = brute_force_returns(params)
    for matrix in WEIGHTS:
        solution = solver.solve(params, matrix)
        coeff = solver.reward_coefficients(matrix, params.n_agents)
        best, best_team, shortest = best_of(total, length, coeff)
        assert solution.weighted_return == pytest.approx(best, abs=1e-6)
        # Ties go to the best plain team return, then to the shortest plan.
        assert solution.team_return == pytest.approx(best_team, abs=1e-6)
        assert solution.length == shortest
        assert_replays(params, solution)
        assert_bound_admissible_at_start(params, coeff, best)


def assert_bound_admissible_at_start(
    params: core.EnvParams, coeff: np.ndarray, best: float
) -> None:
    """The weighted search's A* bound never exceeds the true cost to come from the start."""
    if np.allclose(coeff, coeff[0]):
        return
    inst = solver._Instance(params)
    start = inst.encode(inst.start_cells[None], np.zeros(1))
    bound = solver._TourBound(inst, coeff)(start, np.zeros(1, np.int64))[0]
    cost_to_come = float(params.resource_reward) * coeff.max() * params.n_resources - best
    assert 0.0 <= bound <= cost_to_come + 1e-9


def test_matches_brute_force_with_two_supported_agents() -> None:
    """Two top agents share the resources in the A* bound (a min-plus split)."""
    params = core.make_params("0*1\n*2*", max_steps=2)
    total, length = brute_force_returns(params)
    network = parse_relations("support:agent_1,agent_2", 3)
    coeff = network.coefficients().astype(np.float64)
    assert coeff.tolist() == [1.0, 3.0, 3.0]
    solution = solver.solve(params, network)
    best, best_team, shortest = best_of(total, length, coeff)
    assert solution.weighted_return == pytest.approx(best)
    assert (solution.team_return, solution.length) == (pytest.approx(best_team), shortest)
    assert_replays(params, solution)
    assert_bound_admissible_at_start(params, coeff, best)


def test_matches_brute_force_on_a_2x2_grid_over_four_steps() -> None:
    params = core.make_params("0*\n*1", max_steps=4, malfunctions={"agent_0": "immobile"})
    total, length = brute_force_returns(params)
    for matrix in WEIGHTS:
        solution = solver.solve(params, matrix)
        coeff = solver.reward_coefficients(matrix, 2)
        assert solution.weighted_return == pytest.approx(best_of(total, length, coeff)[0])
        assert_replays(params, solution)


SMALL_FOUR = "0*1\n2*3"


@pytest.mark.parametrize("malfunctions", [None, {"agent_3": "immobile"}])
def test_support_weights_never_lose_to_the_self_plan(malfunctions: dict | None) -> None:
    params = core.make_params(SMALL_FOUR, max_steps=4, malfunctions=malfunctions)
    support = parse_relations("support:agent_3", 4)
    coeff = support.coefficients().astype(np.float64)
    self_plan = solver.solve(params, RelationalNetwork.self_interested(4))
    supported = solver.solve(params, support)
    assert_replays(params, self_plan)
    assert_replays(params, supported)
    assert supported.coefficients == (1.0, 1.0, 1.0, 4.0)
    assert supported.weighted_return >= float(coeff @ np.asarray(self_plan.agent_returns)) - 1e-9
    # The self-interested network is VDN's plain team reward.
    assert self_plan.team_return == solver.solve(params).team_return
    assert self_plan.weighted_return == self_plan.team_return
    # Weighting an agent more never lowers its own optimal-plan share below the plain plan's.
    assert supported.agent_returns[3] >= self_plan.agent_returns[3]


def test_paper_self_weights_equal_the_unweighted_optimum() -> None:
    params = core.make_params(malfunctions={"agent_3": "immobile"})
    plain = solver.solve(params)
    weighted = solver.solve(params, parse_relations("self", 4))
    assert weighted.team_return == plain.team_return
    assert weighted.plan == plain.plan


def test_joint_actions_skip_equivalent_choices() -> None:
    params = core.make_params(malfunctions={"agent_3": "immobile", "agent_0": "one-way:left"})
    joint = solver.distinct_joint_actions(params)
    assert joint.shape == (2 * 5 * 5 * 1, 4)
    assert set(joint[:, 3].tolist()) == {rules.IDLE}
    assert set(joint[:, 0].tolist()) == {rules.LEFT, rules.IDLE}
    assert len({tuple(row) for row in joint.tolist()}) == len(joint)


def test_erratic_is_refused() -> None:
    params = core.make_params(malfunctions={"agent_3": "erratic:0.3"})
    with pytest.raises(CoadaptError, match="erratic"):
        solver.solve(params)


def test_bad_weights_are_refused() -> None:
    params = core.make_params()
    with pytest.raises(CoadaptError, match="4x4"):
        solver.solve(params, np.eye(3))
    with pytest.raises(CoadaptError, match="nonnegative"):
        solver.solve(params, -np.eye(4))


def test_max_states_is_enforced() -> None:
    params = core.make_params(malfunctions={"agent_3": "immobile"})
    with pytest.raises(CoadaptError, match="max_states=5"):
        solver.solve(params, max_states=5)
