"""Property tests: random layouts, malfunctions and action sequences through core.step.

Each step is checked against the rules as stated (one agent per cell, who may move and why a
move failed, consumption, penalty, episode end, observation). Layouts are drawn on a few fixed
shapes so that the jitted step compiles once per shape.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

from coadapt.env import core, rules
from coadapt.env.layouts import Layout

#: (height, width, agents, resources, max_steps); the short limits cross truncation.
SHAPES = [(2, 3, 5, 2, 5), (4, 4, 4, 4, 25), (1, 5, 3, 2, 6)]
N_STEPS = 8
DELTAS = np.array([[-1, 0], [1, 0], [0, -1], [0, 1], [0, 0]])
SETTINGS = settings(max_examples=40, deadline=None, derandomize=True, database=None)

STEP = jax.jit(core.step)
BATCHED_STEP = jax.jit(jax.vmap(core.step, in_axes=(0, 0, 0, None)))


@dataclass
class Scenario:
    params: core.EnvParams
    actions: np.ndarray  # (N_STEPS, n)
    seed: int


@st.composite
def scenarios(draw: Any) -> Scenario:
    height, width, n, r, max_steps = draw(st.sampled_from(SHAPES))
    cells = [(i, j) for i in range(height) for j in range(width)]
    agents = draw(st.permutations(cells))[:n]
    # Resources are placed independently, so an agent may start on one.
    resources = draw(st.permutations(cells))[:r]
    layout = Layout(height, width, tuple(agents), tuple(resources))
    # Mostly healthy agents, so that moves, pushes and conflicts happen often.
    kinds = st.sampled_from([rules.HEALTHY] * 5 + [rules.IMMOBILE, rules.ONE_WAY, rules.ERRATIC])
    kind = draw(st.lists(kinds, min_size=n, max_size=n))
    direction = draw(st.lists(st.integers(0, 3), min_size=n, max_size=n))
    prob = draw(st.lists(st.floats(0.0, 1.0, width=32), min_size=n, max_size=n))
    malfunctions = core.Malfunctions(
        kind=jnp.asarray(kind, jnp.int32),
        direction=jnp.asarray(direction, jnp.int32),
        prob=jnp.asarray(prob, jnp.float32),
    )
    params = core.make_params(layout, max_steps=max_steps).with_malfunctions(malfunctions)
    actions = draw(
        st.lists(
            st.lists(st.integers(0, 4), min_size=n, max_size=n),
            min_size=N_STEPS,
            max_size=N_STEPS,
        )
    )
    return Scenario(params, np.asarray(actions, np.int32), draw(st.integers(0, 2**31 - 1)))


def run(scenario: Scenario) -> list[tuple[Any, core.EnvState, Any]]:
    """``(key, state before, outputs)`` per step, stepping on past the episode's end."""
    params = scenario.params
    key = jax.random.key(scenario.seed)
    _, state = core.reset(key, params)
    steps = []
    for t in range(N_STEPS):
        step_key = jax.random.fold_in(key, t)
        out = STEP(step_key, state, jnp.asarray(scenario.actions[t]), params)
        steps.append((step_key, state, out))
        state = out[1]
    return steps


def check_moves(
    before: np.ndarray, effective: np.ndarray, after: np.ndarray, h: int, w: int
) -> None:
    """Who moved, where to, and why anyone who tried stayed (docs/environment.md, rules 2 and 3, "Push" and "Moves")."""
    n = len(before)
    moving = effective != rules.IDLE
    delta = DELTAS[effective]
    target = before + delta
    occupant = {tuple(p): k for k, p in enumerate(before.tolist())}
    pushers: dict[int, list[int]] = {j: [] for j in range(n)}
    for i in range(n):
        j = occupant.get(tuple(target[i].tolist()))
        if moving[i] and j is not None and not moving[j]:
            pushers[j].append(i)
    is_pusher = {i for group in pushers.values() for i in group}
    if any(len(group) > 1 for group in pushers.values()):
        event("pushers cancel")
    intent: dict[int, tuple[int, int]] = {}
    for i in range(n):
        if moving[i] and i not in is_pusher:
            intent[i] = tuple(target[i].tolist())
        elif not moving[i] and len(pushers[i]) == 1:
            intent[i] = tuple((before[i] + delta[pushers[i][0]]).tolist())

    moved = {i for i in range(n) if tuple(after[i]) != tuple(before[i])}
    for i in moved:  # pushers, doubly pushed and unpushed idle agents never move
        assert i in intent and tuple(after[i].tolist()) == intent[i], (i, intent)
    finals = {tuple(p) for p in after.tolist()}
    for i, dest in intent.items():
        off_grid = not (0 <= dest[0] < h and 0 <= dest[1] < w)
        contested = any(k != i and intent.get(k) == dest for k in intent)
        k = occupant.get(dest)
        swap = k is not None and intent.get(k) == tuple(before[i].tolist())
        if i in moved:
            assert not (off_grid or contested or swap), (i, dest, intent)
            event("push succeeded" if not moving[i] else "move succeeded")
        else:
            for name, flag in (("off grid", off_grid), ("contested", contested), ("swap", swap)):
                if flag:
                    event(f"stayed: {name}")
            assert off_grid or contested or swap or dest in finals, (
                f"agent {i} stayed for no reason"
            )


def check_step(params: core.EnvParams, before: core.EnvState, out: Any) -> None:
    obs, state, rewards, terminated, truncated, info = jax.device_get(out)
    h, w = params.height, params.width
    p0, p1 = np.asarray(before.positions), state.positions
    resources = np.asarray(params.resources)

    # On the grid, one agent per cell, at most one cell per step.
    assert ((p1 >= 0) & (p1 < [h, w])).all()
    assert len({tuple(p) for p in p1.tolist()}) == params.n_agents
    assert (np.abs(p1 - p0).sum(axis=1) <= 1).all()
    check_moves(p0, info["effective_actions"], p1, h, w)

    # Consumption: flags only turn on, exactly where an agent now stands.
    at = (p1[:, None, :] == resources[None, :, :]).all(axis=-1)  # [agent, resource]
    c0 = np.asarray(before.consumed)
    np.testing.assert_array_equal(state.consumed, c0 | at.any(axis=0))
    assert (state.consumed >= c0).all()
    eaten = (at & ~c0[None, :]).sum(axis=1)
    np.testing.assert_array_equal(info["consumed"], eaten)

    # Reward: +10 per consumption, minus resources left for agents off every resource cell.
    left = int((~state.consumed).sum())
    on_resource = at.any(axis=1)
    low, high = core.reward_bounds(params)
    assert ((rewards >= low) & (rewards <= high)).all()
    np.testing.assert_allclose(rewards, 10.0 * eaten - left * ~on_resource)
    np.testing.assert_array_equal(info["on_resource"], on_resource)
    assert int(info["resources_left"]) == left

    # Episode end and time.
    assert int(state.time) == int(before.time) + 1
    assert bool(terminated) == (left == 0)
    assert bool(truncated) == (int(state.time) >= params.max_steps and left > 0)

    # Observation: (row / (H-1), col / (W-1)) per agent, then availability.
    scale = np.array([max(h - 1, 1), max(w - 1, 1)], np.float32)
    expected = np.concatenate([(p1 / scale).reshape(-1), (~state.consumed).astype(np.float32)])
    assert obs.dtype == np.float32 and obs.shape == (params.obs_dim,)
    np.testing.assert_allclose(obs, expected, rtol=1e-6)


@pytest.mark.slow
@SETTINGS
@given(scenarios())
def test_every_step_obeys_the_rules(scenario: Scenario) -> None:
    for _, before, out in run(scenario):
        check_step(scenario.params, before, out)


@pytest.mark.slow
@settings(max_examples=25, deadline=None, derandomize=True, database=None)
@given(scenarios())
def test_batched_step_equals_unbatched(scenario: Scenario) -> None:
    steps = run(scenario)
    keys = jnp.stack([key for key, _, _ in steps])
    states = jax.tree.map(lambda *xs: jnp.stack(xs), *[state for _, state, _ in steps])
    batched = BATCHED_STEP(keys, states, jnp.asarray(scenario.actions), scenario.params)
    for t, (_, _, single) in enumerate(steps):
        for x, y in zip(jax.tree.leaves(single), jax.tree.leaves(batched), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y)[t])
