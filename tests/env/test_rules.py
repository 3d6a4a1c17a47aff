"""Every rule of the grid world (paper, section "Environment"), checked through core.step.

Most scenarios are drawn on one canvas shape (3 rows x 5 columns, 4 agents, 2 resources, 25
steps) so that the jitted step compiles once; agents a scenario does not need stand idle.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from coadapt.env import core, rules
from coadapt.env.layouts import Layout
from coadapt.errors import CoadaptError

U, D, L, R, IDLE = rules.UP, rules.DOWN, rules.LEFT, rules.RIGHT, rules.IDLE
LETTERS = {"U": U, "D": D, "L": L, "R": R, "I": IDLE}
STEP = jax.jit(core.step)
#: One batched step for every batched test here, always over N_BATCH environments (one compile).
BATCHED_STEP = jax.jit(jax.vmap(core.step, in_axes=(0, 0, 0, None)))
N_BATCH = 4000
KEY = jax.random.key(0)


def start(params: core.EnvParams) -> core.EnvState:
    return core.reset(KEY, params)[1]


def picture(params: core.EnvParams, state: core.EnvState) -> str:
    """The state as layout text: agents' digits, '*' unconsumed, 'o' consumed, '.' empty."""
    grid = [["."] * params.width for _ in range(params.height)]
    for (r, c), done in zip(
        np.asarray(params.resources).tolist(), np.asarray(state.consumed), strict=True
    ):
        grid[r][c] = "o" if done else "*"
    for k, (r, c) in enumerate(np.asarray(state.positions).tolist()):
        grid[r][c] = str(k)
    return "\n".join("".join(row) for row in grid)


def do(params: core.EnvParams, state: core.EnvState, actions: Any, key: jax.Array = KEY) -> Any:
    """One jitted step; actions as letters ("RLII") or a list of ints."""
    if isinstance(actions, str):
        actions = [LETTERS[a] for a in actions]
    return STEP(key, state, jnp.asarray(actions, jnp.int32), params)


def after(text: str, actions: str, malfunctions: dict[str, str] | None = None) -> str:
    params = core.make_params(text, malfunctions=malfunctions)
    _, state, *_ = do(params, start(params), actions)
    return picture(params, state)


def rewards_of(out: Any) -> list[float]:
    return np.asarray(out[2]).tolist()


# --- Moves: one agent per cell ----------------------------------------------------------------

MOVE_CASES = [
    # name, before, actions of agents 0..3, after
    ("off-grid left, right, down", "0...1\n.*.*.\n2...3", "LRDR", "0...1\n.*.*.\n2...3"),
    ("off-grid up", "0...1\n.*.*.\n2...3", "UUII", "0...1\n.*.*.\n2...3"),
    ("free moves", "0...1\n.*.*.\n2...3", "DDII", ".....\n0*.*1\n2...3"),
    ("two target one cell", "0.1..\n.....\n*.23*", "RLII", "0.1..\n.....\n*.23*"),
    ("three target one cell", ".0...\n1.2..\n3*..*", "DRLI", ".0...\n1.2..\n3*..*"),
    ("horizontal swap", "01...\n.....\n*.23*", "RLII", "01...\n.....\n*.23*"),
    ("vertical swap", "0....\n1....\n*.23*", "DUII", "0....\n1....\n*.23*"),
    ("chain of three moves together", "012..\n.....\n*..3*", "RRRI", ".012.\n.....\n*..3*"),
    ("chain of four moves together", "0123.\n.....\n*...*", "RRRR", ".0123\n.....\n*...*"),
    ("chain against the wall stays", "..012\n.....\n*3..*", "RRRI", "..012\n.....\n*3..*"),
    ("chain of four against the wall stays", ".0123\n.....\n*...*", "RRRR", ".0123\n.....\n*...*"),
    ("chain behind a contested cell stays", "01...\n..2..\n*..3*", "RRUI", "01...\n..2..\n*..3*"),
    ("follow into a vacated cell", "01..*\n.....\n2..3*", "RDII", ".0..*\n.1...\n2..3*"),
    ("occupant stays after an off-grid move", "01...\n.....\n*.23*", "RUII", "01...\n.....\n*.23*"),
    ("cycle of four rotates", "01...\n32...\n..*.*", "RDLU", "30...\n21...\n..*.*"),
    ("cycle of four rotates anticlockwise", "03...\n12...\n..*.*", "DRUL", "32...\n01...\n..*.*"),
]


@pytest.mark.parametrize(
    ("before", "actions", "expected"),
    [case[1:] for case in MOVE_CASES],
    ids=[case[0] for case in MOVE_CASES],
)
def test_moves(before: str, actions: str, expected: str) -> None:
    assert after(before, actions) == expected


# --- Pushes ---------------------------------------------------------------------------------

PUSH_CASES = [
    ("push right", "01...\n.....\n*.23*", "RIII", "0.1..\n.....\n*.23*"),
    ("push down", "0...*\n1....\n..23*", "DIII", "0...*\n.....\n1.23*"),
    ("push left", "...10\n.....\n*.23*", "LIII", "..1.0\n.....\n*.23*"),
    ("push up", "....*\n1....\n0.23*", "UIII", "1...*\n.....\n0.23*"),
    ("blocked by the wall", "...01\n.....\n*.23*", "RIII", "...01\n.....\n*.23*"),
    ("blocked by an idle occupant", "012..\n.....\n*..3*", "RIII", "012..\n.....\n*..3*"),
    ("into a cell its occupant leaves", "012..\n.....\n*..3*", "RIRI", "0.12.\n.....\n*..3*"),
    ("two opposite pushers cancel", "012..\n.....\n*..3*", "RILI", "012..\n.....\n*..3*"),
    ("two perpendicular pushers cancel", ".1...\n02...\n*..3*", "RDII", ".1...\n02...\n*..3*"),
    ("competing with a move", "01...\n..2..\n*..3*", "RIUI", "01...\n..2..\n*..3*"),
    ("competing with another push", "01.23\n.....\n*...*", "RIIL", "01.23\n.....\n*...*"),
    (
        "the pusher stays, so its follower is blocked",
        "201..\n.....\n*..3*",
        "RIRI",
        "20.1.\n.....\n*..3*",
    ),
    ("a moving agent is not pushed", "01...\n.....\n*.23*", "RDII", ".0...\n.1...\n*.23*"),
]


@pytest.mark.parametrize(
    ("before", "actions", "expected"),
    [case[1:] for case in PUSH_CASES],
    ids=[case[0] for case in PUSH_CASES],
)
def test_pushes(before: str, actions: str, expected: str) -> None:
    assert after(before, actions) == expected


def test_immobile_agent_is_pushed_onto_a_resource_and_consumes_it() -> None:
    params = core.make_params("01*..\n.....\n*.23.", malfunctions={"agent_1": "immobile"})
    out = do(params, start(params), "RRII")
    assert picture(params, out[1]) == "0.1..\n.....\n*.23."
    # agent_1 consumed (+10); one resource is left, so everyone else pays 1.
    assert rewards_of(out) == [-1.0, 10.0, -1.0, -1.0]
    assert np.asarray(out[5]["consumed"]).tolist() == [0, 1, 0, 0]


# --- Effective actions ------------------------------------------------------------------------


def test_immobile_agent_never_moves_but_others_still_move() -> None:
    for action in "UDLR":
        assert after(".0.1.\n.....\n*.23*", action + "DII", {"agent_0": "immobile"}) == (
            ".0...\n...1.\n*.23*"
        )


@pytest.mark.parametrize("direction", ["up", "down", "left", "right"])
def test_one_way_keeps_only_its_direction(direction: str) -> None:
    params = core.make_params(
        "0...1\n.*.*.\n2...3", malfunctions={"agent_1": f"one-way:{direction}"}
    )
    allowed = core.DIRECTION_NAMES[direction]
    for action in range(rules.N_ACTIONS):
        out = do(params, start(params), [IDLE, action, IDLE, IDLE])
        effective = np.asarray(out[5]["effective_actions"]).tolist()
        assert effective == [IDLE, action if action == allowed else IDLE, IDLE, IDLE]


def test_one_way_agent_moves_its_way_and_is_pushed_otherwise() -> None:
    text = "01...\n.....\n*.23*"
    assert after(text, "IRII", {"agent_1": "one-way:right"}) == "0.1..\n.....\n*.23*"
    # Its left move is idled, so agent_0 pushes it.
    assert after(text, "RLII", {"agent_1": "one-way:right"}) == "0.1..\n.....\n*.23*"
    assert after(text, "IDII", {"agent_1": "one-way:right"}) == text


def _effective_over_keys(params: core.EnvParams, actions: list[int]) -> np.ndarray:
    """Effective actions of one start state and joint action under N_BATCH different keys."""
    keys = jax.random.split(jax.random.key(123), N_BATCH)
    states = jax.tree.map(lambda x: jnp.broadcast_to(x, (N_BATCH, *x.shape)), start(params))
    joint = jnp.tile(jnp.asarray(actions, jnp.int32), (N_BATCH, 1))
    out = BATCHED_STEP(keys, states, joint, params)
    return np.asarray(out[5]["effective_actions"])


@pytest.mark.slow
def test_erratic_probability_one_replaces_by_uniform_random_actions() -> None:
    spec = {"agent_0": "erratic:1.0", "agent_1": "erratic:0.0", "agent_2": "erratic:0.5"}
    params = core.make_params("0...1\n.*.*.\n2...3", malfunctions=spec)
    effective = _effective_over_keys(params, [IDLE, R, U, D])
    frequencies = np.bincount(effective[:, 0], minlength=rules.N_ACTIONS) / len(effective)
    # Uniform over the five actions: each near 0.2 (binomial sd 0.006).
    np.testing.assert_allclose(frequencies, 0.2, atol=0.03)
    # p = 0: the choice always survives; healthy agent_3 too.
    assert (effective[:, 1] == R).all()
    assert (effective[:, 3] == D).all()
    # p = 0.5: replaced half the time, and a replacement differs with probability 4/5.
    changed = (effective[:, 2] != U).mean()
    assert abs(changed - 0.5 * 0.8) < 0.04


@pytest.mark.slow
def test_erratic_is_driven_by_the_key() -> None:
    params = core.make_params("0...1\n.*.*.\n2...3", malfunctions={"agent_0": "erratic:1.0"})
    a = _effective_over_keys(params, [IDLE, IDLE, IDLE, IDLE])
    b = _effective_over_keys(params, [IDLE, IDLE, IDLE, IDLE])
    np.testing.assert_array_equal(a, b)
    assert len(set(a[:, 0].tolist())) == rules.N_ACTIONS


@pytest.mark.parametrize(
    ("spec", "expected"),
    [
        ("none", (rules.HEALTHY, 0, 0.0)),
        ("immobile", (rules.IMMOBILE, 0, 0.0)),
        (" Immobile ", (rules.IMMOBILE, 0, 0.0)),
        ("one-way:left", (rules.ONE_WAY, rules.LEFT, 0.0)),
        ("erratic:0.25", (rules.ERRATIC, 0, 0.25)),
        ("erratic:1", (rules.ERRATIC, 0, 1.0)),
    ],
)
def test_parse_malfunction(spec: str, expected: tuple[int, int, float]) -> None:
    assert core.parse_malfunction(spec) == expected


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("broken", "unknown malfunction"),
        ("one-way:north", "unknown direction"),
        ("erratic:1.5", "p must be a number in [0, 1]"),
        ("erratic:x", "p must be a number in [0, 1]"),
    ],
)
def test_bad_malfunction_is_a_clear_error(spec: str, message: str) -> None:
    with pytest.raises(CoadaptError, match=message.replace("[", r"\[").replace("]", r"\]")):
        core.parse_malfunction(spec)


def test_bad_agent_id_in_malfunctions_is_a_clear_error() -> None:
    for agent in ("agent_4", "green", "agent_-1"):
        with pytest.raises(CoadaptError, match="unknown agent id"):
            core.make_params("paper", malfunctions={agent: "immobile"})


# --- Consumption and penalty ------------------------------------------------------------------


def test_consumption_consume_once_and_safe_spots() -> None:
    params = core.make_params("0*...\n.....\n*.123")
    state = start(params)
    out = do(params, state, "RIII")
    # agent_0 consumes (+10) and stands on a resource; the others pay U = 1 (counted after).
    assert rewards_of(out) == [10.0, -1.0, -1.0, -1.0]
    assert np.asarray(out[1].consumed).tolist() == [True, False]
    assert int(out[5]["resources_left"]) == 1
    assert not bool(out[3])
    out = do(params, out[1], "LIII")  # off the spot: pays too
    assert rewards_of(out) == [-1.0, -1.0, -1.0, -1.0]
    assert picture(params, out[1]) == "0o...\n.....\n*.123"
    out = do(params, out[1], "RIII")  # back on the consumed spot: no second +10, but safe
    assert rewards_of(out) == [0.0, -1.0, -1.0, -1.0]
    assert np.asarray(out[5]["consumed"]).tolist() == [0, 0, 0, 0]
    out = do(params, out[1], "IIII")  # staying on it stays safe
    assert rewards_of(out) == [0.0, -1.0, -1.0, -1.0]
    assert np.asarray(out[5]["on_resource"]).tolist() == [True, False, False, False]


def test_one_agent_consumes_several_resources_in_an_episode() -> None:
    params = core.make_params("0*...\n.*...\n..123")
    first = do(params, start(params), "RIII")
    second = do(params, first[1], "DIII")
    assert rewards_of(first)[0] == 10.0 and rewards_of(second)[0] == 10.0
    assert np.asarray(second[1].consumed).all()
    assert bool(second[3])


def test_two_agents_consume_at_once_and_the_episode_terminates_without_penalty() -> None:
    params = core.make_params("0*.*1\n.....\n...23")
    out = do(params, start(params), "RLII")
    assert rewards_of(out) == [10.0, 10.0, 0.0, 0.0]
    assert bool(out[3]) and not bool(out[4])


def test_penalty_scales_with_resources_left_and_the_configured_sizes() -> None:
    params = core.make_params("paper", resource_reward=3.0, step_penalty=0.5)
    out = do(params, start(params), "IIII")
    assert rewards_of(out) == [-2.0] * 4  # 4 resources left x 0.5
    out = do(params, start(params), "UIII")  # agent_0 walks to (0, 1): not a resource
    assert rewards_of(out) == [-2.0] * 4
    out = do(params, out[1], "LIII")  # then onto the corner (0, 0): +3, and 3 left
    assert rewards_of(out) == [3.0, -1.5, -1.5, -1.5]
    assert core.reward_bounds(params) == (-2.0, 12.0)
    assert core.reward_bounds(core.make_params("paper")) == (-4.0, 40.0)


def test_agent_starting_on_a_resource_consumes_it_on_the_first_step() -> None:
    layout = Layout(2, 2, agent_starts=((0, 0),), resources=((0, 0), (1, 1)))
    params = core.make_params(layout)
    out = STEP(KEY, start(params), jnp.asarray([IDLE], jnp.int32), params)
    assert rewards_of(out) == [10.0]
    assert np.asarray(out[1].consumed).tolist() == [True, False]


# --- Episode end ------------------------------------------------------------------------------


def test_truncation_at_max_steps_only() -> None:
    params = core.make_params("0...1\n.*.*.\n2...3")
    assert params.max_steps == 25
    state = start(params)
    for t in range(1, 26):
        _, state, _, terminated, truncated, _ = do(params, state, "IIII")
        assert int(state.time) == t
        assert not bool(terminated)
        assert bool(truncated) == (t == 25)


def test_termination_on_the_last_step_is_not_truncation() -> None:
    params = core.make_params("0*.*1\n.....\n...23")
    state = start(params)
    for _ in range(24):
        _, state, *_ = do(params, state, "IIII")
    _, state, _, terminated, truncated, _ = do(params, state, "RLII")
    assert int(state.time) == params.max_steps
    assert bool(terminated) and not bool(truncated)


def test_max_steps_must_be_positive_and_fit_the_step_counter() -> None:
    with pytest.raises(CoadaptError, match="max_steps must be at least 1"):
        core.make_params("paper", max_steps=0)
    with pytest.raises(CoadaptError, match="max_steps must be at most 2,147,483,647"):
        core.make_params("paper", max_steps=2**31)
    assert core.make_params("paper", max_steps=2**31 - 1).max_steps == 2**31 - 1


# --- Observation ----------------------------------------------------------------------------


def test_observation_encoding_at_reset_and_after_a_step() -> None:
    params = core.make_params("paper")
    obs, state = core.reset(KEY, params)
    third, two_thirds = 1 / 3, 2 / 3
    expected = [third, third, third, two_thirds, two_thirds, third, two_thirds, two_thirds]
    np.testing.assert_allclose(np.asarray(obs), expected + [1.0] * 4, rtol=1e-6)
    assert obs.dtype == jnp.float32 and obs.shape == (params.obs_dim,) == (12,)
    np.testing.assert_array_equal(np.asarray(core.observe(state, params)), np.asarray(obs))

    canvas = core.make_params("0*...\n.....\n*.123")
    obs, state, *_ = do(canvas, start(canvas), "RIII")
    # (row / 2, col / 4) per agent, then availability of resources (0, 1) and (2, 0).
    expected = [0.0, 0.25, 1.0, 0.5, 1.0, 0.75, 1.0, 1.0, 0.0, 1.0]
    np.testing.assert_allclose(np.asarray(obs), expected, rtol=1e-6)


# --- jit, vmap, recompilation -----------------------------------------------------------------


def test_vmap_over_states_equals_single_steps() -> None:
    params = core.make_params("0...1\n.*.*.\n2...3", malfunctions={"agent_2": "erratic:0.5"})
    states = [start(params)]
    for actions in ("RDII", "DRUI", "RILD"):
        states.append(do(params, states[-1], actions)[1])
    assert len({picture(params, s) for s in states}) == 4
    repeats = N_BATCH // len(states)
    batch = jax.tree.map(
        lambda *xs: jnp.tile(jnp.stack(xs), (repeats,) + (1,) * xs[0].ndim), *states
    )
    joint = np.tile(
        [[R, IDLE, IDLE, L], [D, D, U, IDLE], [L, R, IDLE, U], [IDLE, IDLE, R, IDLE]], (repeats, 1)
    )
    keys = jax.random.split(KEY, N_BATCH)
    batched = BATCHED_STEP(keys, batch, jnp.asarray(joint, jnp.int32), params)
    for b in range(len(states)):
        single = do(params, states[b], joint[b], keys[b])
        for x, y in zip(jax.tree.leaves(single), jax.tree.leaves(batched), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y)[b])


@pytest.mark.slow
def test_changing_malfunctions_does_not_recompile() -> None:
    traces: list[int] = []

    def counted_step(key: jax.Array, state: core.EnvState, actions: jax.Array, params: Any) -> Any:
        traces.append(1)  # runs only while tracing
        return core.step(key, state, actions, params)

    step = jax.jit(counted_step)
    text = "01...\n.....\n*.23*"
    actions = jnp.asarray([R, R, R, R], jnp.int32)
    moved = []
    for spec in (
        None,
        {"agent_0": "immobile"},
        {"agent_1": "one-way:up"},
        {"agent_3": "erratic:0.3"},
    ):
        params = core.make_params(text, malfunctions=spec)
        moved.append(picture(params, step(KEY, start(params), actions, params)[1]))
    assert len(traces) == 1 and step._cache_size() == 1
    assert moved[0] != moved[1]  # the malfunction really took effect
    # Control: a static field (the episode limit) does retrace, so the counter can see it.
    params = core.make_params(text, max_steps=7)
    step(KEY, start(params), actions, params)
    assert len(traces) == 2


def test_core_step_checks_the_actions_shape_and_dtype_as_it_traces() -> None:
    params = core.make_params()
    _, state = core.reset(None, params)
    for bad, needle in (
        (jnp.array([4, 4, 4]), r"shape \(3,\); give one integer action 0..4 per agent"),
        (jnp.array(4), r"shape \(\)"),
        (jnp.array([1.0, 4, 4, 4]), "dtype float32"),
        (jnp.array([True, False, True, False]), "dtype bool"),
    ):
        with pytest.raises(CoadaptError, match=needle):
            STEP(jax.random.key(1), state, bad, params)


@pytest.mark.slow
def test_wide_integer_actions_out_of_range_act_as_idle_under_x64() -> None:
    """With 64-bit integers on, a value that would wrap into 0..4 at the int32 cast (2**32 + 3
    is 3, right) still acts as idle: the range is checked before the cast."""
    enable_x64 = getattr(jax, "enable_x64", None)
    if enable_x64 is None:  # older JAX
        from jax.experimental import enable_x64
    params = core.make_params()
    state = start(params)
    with enable_x64(True):
        wide = jnp.array([2**32 + rules.RIGHT, 2**32, -(2**40), rules.IDLE], jnp.int64)
        assert wide.dtype == jnp.int64
        _, moved, *_, info = core.step(jax.random.key(1), state, wide, params)
    assert (np.asarray(info["effective_actions"]) == rules.IDLE).all(), info["effective_actions"]
    np.testing.assert_array_equal(moved.positions, state.positions)
