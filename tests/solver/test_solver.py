"""The exact solver: the paper's optima, brute-force agreement, weights, replays and errors."""

from __future__ import annotations

import itertools
import time
from collections import deque

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from coadapt import solver
from coadapt.env import core, rules
from coadapt.errors import CoadaptError, SolverBudgetError
from coadapt.relations import RelationalNetwork, parse_relations
from coadapt.solver import instance as solver_instance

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


def open_grid(size: int = 50) -> str:
    """A size x size grid, the paper's four agents in the middle and resources in the corners:
    none is in reach in 25 steps, so the search must go through every level, and its third
    level (18,569 states, 11.6M transitions) outlasts any budget of a few seconds."""
    rows = [["."] * size for _ in range(size)]
    for r, c in ((0, 0), (0, size - 1), (size - 1, 0), (size - 1, size - 1)):
        rows[r][c] = "*"
    middle = size // 2
    for k, (r, c) in enumerate(itertools.product((middle - 1, middle), repeat=2)):
        rows[r][c] = str(k)
    return "\n".join("".join(row) for row in rows)


BIG = open_grid()
#: Seconds a refusal may come past ``budget * 1.1`` once building and compiling are done: the
#: search checks the clock at least once per device call (64 states x 625 joint actions,
#: about 20 ms of CPU) and twice in its host work (under 0.1 s). Measured overruns of 3 s
#: budgets were 0.01-0.05 s on a 2-core machine at load 12; the rest is room for a stall.
TIME_SLACK = 1.0


def warm_up(params: core.EnvParams) -> float:
    """Build and compile all that a solve of ``params`` needs (a refusal after the first level)
    and return the seconds it took: what no clock check can cut short in a fresh process."""
    began = time.perf_counter()
    with pytest.raises(SolverBudgetError, match=r"state budget \(max_states=1 expanded"):
        solver.solve(params, max_states=1)
    return time.perf_counter() - began


def test_the_time_budget_is_kept_on_a_50x50_grid() -> None:
    """Refused within the budget plus 10%; in a fresh process building and compiling the
    50x50 instance come on top (a few seconds on a CPU: ``warm_up``), as no check can cut
    a compilation short."""
    params = core.make_params(BIG)
    setup = warm_up(params)
    budget = 3.0
    began = time.perf_counter()
    with pytest.raises(SolverBudgetError) as refused:
        solver.solve(params, max_seconds=budget)
    elapsed = time.perf_counter() - began
    assert elapsed <= budget * 1.1 + TIME_SLACK, (elapsed, setup)
    message = str(refused.value)
    assert message.startswith("the exact solver hit its time budget (3 s budget, max_seconds=3)")
    assert " while searching, after " in message
    assert message.endswith("raise max_seconds (--max-seconds)")
    assert "\n" not in message


def test_the_state_budget_is_named_and_refused_before_the_level() -> None:
    params = core.make_params(BIG)
    with pytest.raises(SolverBudgetError) as refused:
        solver.solve(params, max_states=1000)
    message = str(refused.value)
    # Levels of 1 and 323 states are expanded; the third (18,569 states) would pass the budget.
    assert message.startswith(
        "the exact solver hit its state budget (max_states=1000 expanded states): 324 expanded"
    )
    assert "its next level has 18569 more" in message
    assert message.endswith("raise max_states (--max-states)")
    assert "time budget" not in message


def test_progress_names_every_phase(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(solver_instance, "PROGRESS_EVERY", 0.0)  # report at every check
    monkeypatch.setattr(solver_instance, "_COMPILE_SECONDS", {})  # every shape is new again
    params = core.make_params(SMALL_FOUR, max_steps=4)
    network = parse_relations("support:agent_3", 4)
    seen: list[tuple[str, int, float]] = []
    solver.solve(params, network, progress=lambda s, t, phase: seen.append((phase, s, t)))
    phases = [phase for phase, _, _ in seen]
    assert set(phases) == {"building", "compiling", "searching", "replaying", "bounding"}
    assert phases[0] == "building" and phases[-1] == "replaying"
    assert phases.index("bounding") > phases.index("searching")
    states, seconds = [s for _, s, _ in seen], [t for _, _, t in seen]
    assert states == sorted(states) and seconds == sorted(seconds) and states[-1] > 0
    # A callback of (states, seconds) only, as before phases were named, is still served.
    two: list[tuple[int, float]] = []
    solver.solve(params, progress=lambda s, t: two.append((s, t)))
    assert two and two[-1][0] > 0


def test_smaller_device_calls_give_the_same_solution(monkeypatch: pytest.MonkeyPatch) -> None:
    """Blocks of joint actions and shrunken calls change the device calls, not the host's units
    of work: the same order, so the same plan among ties and the same count of states."""
    params = core.make_params()
    expected = solver.solve(params)
    monkeypatch.setattr(solver_instance, "MAX_TRANSITIONS_PER_CALL", 256)
    assert solver._Instance(params).n_blocks == 3  # 625 joint actions, one state per call
    assert solver.solve(params) == expected
    monkeypatch.undo()
    monkeypatch.setattr(solver_instance, "CALL_SHARE", 0.0)  # every call takes too long
    shrunk: list[int] = []
    shrink = solver_instance._Instance.shrink

    def spy(inst: solver_instance._Instance) -> None:
        shrink(inst)
        shrunk.append(inst.rows_per_call)

    monkeypatch.setattr(solver_instance._Instance, "shrink", spy)
    assert solver.solve(params, max_seconds=1e6) == expected
    assert shrunk and set(shrunk) == {4}  # 64 states per call, then 4
    small = core.make_params(SMALL_FOUR, max_steps=4, malfunctions={"agent_3": "immobile"})
    weighted = parse_relations("support:agent_3", 4)
    assert solver.solve(small, weighted, max_seconds=1e6) == solver.solve(small, weighted)


def reference_tour_table(params: core.EnvParams) -> np.ndarray:
    """The tour bound's table as first written: a search from every cell, a loop over starts."""
    height, width, n_res = params.height, params.width, params.n_resources
    n_cells, horizon = height * width, params.max_steps + 1
    resources = [int(r) * width + int(c) for r, c in np.asarray(params.resources).tolist()]
    is_resource = np.zeros(n_cells, bool)
    is_resource[resources] = True
    rows, cols = np.divmod(np.arange(n_cells), width)
    manhattan = np.abs(rows[:, None] - rows[None, :]) + np.abs(cols[:, None] - cols[None, :])
    off = np.full((n_cells, n_cells), np.inf)
    for source in range(n_cells):
        dist = off[source]
        dist[source] = 0.0
        frontier = deque([source])
        while frontier:
            cell = frontier.popleft()
            r, c = divmod(cell, width)
            for nr, nc in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)):
                if 0 <= nr < height and 0 <= nc < width:
                    nxt = nr * width + nc
                    step = 0.0 if is_resource[nxt] else 1.0
                    if dist[cell] + step < dist[nxt]:
                        dist[nxt] = dist[cell] + step
                        frontier.appendleft(nxt) if step == 0.0 else frontier.append(nxt)
    table = np.full((n_cells, 2**n_res, n_res + 1, horizon), np.inf)
    table[:, :, 0, :] = 0.0
    for mask in range(2**n_res):
        left = [i for i in range(n_res) if not (mask >> i) & 1]
        for k in range(1, len(left) + 1):
            for order in itertools.permutations(left, k):
                for start in range(n_cells):
                    length, cost, here = 0, 0.0, start
                    for i, cell in enumerate(resources[j] for j in order):
                        length += int(manhattan[here, cell])
                        cost += off[here, cell] * (k - i)
                        here = cell
                    if length < horizon:
                        slot = table[start, mask, k, length:]
                        np.minimum(slot, cost, out=slot)
    return table


@pytest.mark.parametrize(
    "layout, max_steps",
    [("paper", 25), ("*..*.\n.01..\n..2.*\n*...3", 12), ("*.*.*\n.0.1.\n*...*", 9), ("big6x6", 9)],
)
def test_tour_table_matches_a_search_from_every_cell(layout: str, max_steps: int) -> None:
    """One search per resource (paths reversed) gives the table a search per cell gave."""
    params = core.make_params(layout, max_steps=max_steps)
    table = solver._TourBound._tour_table(params)
    assert np.array_equal(table, reference_tour_table(params))
