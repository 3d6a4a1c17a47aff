"""Malfunctions as a wrapper of any JaxMARL env: fixed, erratic and subset actions, scheduled by
episode as data, on coadapt's grid world and on JaxMARL's own MPE simple_spread."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from coadapt.env import rules
from coadapt.env.jaxmarl_env import make
from coadapt.env.malfunction_wrapper import MalfunctionWrapper
from coadapt.errors import UserError

AGENTS = ["agent_0", "agent_1", "agent_2", "agent_3"]


@pytest.fixture(scope="module")
def grid() -> MalfunctionWrapper:
    return MalfunctionWrapper(make("coadapt/GridWorld-Paper-v0"))


def _effective(env, state, chosen, keys=(0,)):
    """The effective actions under each key in ``keys``, (len(keys), n): one compile."""
    keys = jax.vmap(jax.random.key)(jnp.asarray(keys))
    draw = jax.vmap(env.effective_actions, in_axes=(0, None, None))
    return np.asarray(jax.jit(draw)(keys, state, chosen))


def test_each_kind_replaces_the_chosen_action_from_its_episode_on(grid) -> None:
    plan = grid.schedule(
        {
            "agent_1": {"kind": "fixed", "action": rules.IDLE, "episode": 2},
            "agent_2": {"kind": "subset", "allowed": [rules.UP, rules.IDLE], "episode": 0},
            "agent_3": {"kind": "erratic", "p": 1.0, "episode": 1},
        }
    )
    _, state = grid.reset(jax.random.key(0))
    state = grid.with_breakdowns(state, plan)
    chosen = [jnp.int32(a) for a in (rules.DOWN, rules.DOWN, rules.DOWN, rules.DOWN)]
    # Episode 0: only agent_2 is broken (staggered starts); DOWN is not in its subset.
    (at0,) = _effective(grid, state, chosen)
    assert at0[:2].tolist() == [rules.DOWN, rules.DOWN] and at0[3] == rules.DOWN
    assert at0[2] in (rules.UP, rules.IDLE)
    # Episode 2: agent_1 idles whatever it chose; agent_3 acts at random (p = 1).
    later = dataclasses.replace(state, episode=jnp.int32(2))
    draws = _effective(grid, later, chosen, keys=range(60))
    assert set(draws[:, 1]) == {rules.IDLE} and set(draws[:, 0]) == {rules.DOWN}
    assert set(draws[:, 2]) == {rules.UP, rules.IDLE}
    assert set(draws[:, 3]) == set(range(grid.num_actions))  # uniform over all 5
    # An allowed action is kept.
    kept = [jnp.int32(rules.UP)] * 4
    assert _effective(grid, state, kept)[0, 2] == rules.UP


def test_the_episode_count_rises_at_each_automatic_reset_and_the_broken_agent_idles(grid) -> None:
    plan = grid.schedule({"agent_3": {"kind": "fixed", "action": rules.IDLE, "episode": 1}})
    _, state = grid.reset(jax.random.key(1))
    state = grid.with_breakdowns(state, plan)
    down = {a: jnp.int32(rules.DOWN) for a in AGENTS}

    def one(state, key):
        _, state, _, dones, infos = grid.step(key, state, down)
        return state, (state.episode, infos["effective_actions"], dones["__all__"])

    keys = jax.random.split(jax.random.key(2), 60)  # 25-step episodes: two resets
    _, (episodes, effective, done) = jax.lax.scan(one, state, keys)
    episodes, effective = np.asarray(episodes), np.asarray(effective)
    assert np.asarray(done).sum() == 2 and episodes[-1] == 2
    first = int(np.argmax(episodes >= 1))  # the first step of episode 1 acts under it
    assert (effective[: first + 1, 3] == rules.DOWN).all()
    assert (effective[first + 1 :, 3] == rules.IDLE).all()
    assert (effective[:, :3] == rules.DOWN).all()


def test_a_new_schedule_is_data_and_never_recompiles(grid) -> None:
    traces = []

    def step(key, state, actions):
        traces.append(1)
        return grid.step(key, state, actions)

    jitted = jax.jit(step)
    _, state = grid.reset(jax.random.key(3))
    actions = {a: jnp.int32(rules.UP) for a in AGENTS}
    for spec in (
        {},
        {"agent_0": {"kind": "fixed", "action": 4}},
        {"agent_2": {"kind": "erratic", "p": 0.5, "episode": 7}},
    ):
        jitted(jax.random.key(4), grid.with_breakdowns(state, grid.schedule(spec)), actions)
    assert len(traces) == 1


def test_a_jaxmarl_env_coadapt_did_not_write_steps_as_with_the_replaced_actions() -> None:
    jaxmarl = pytest.importorskip("jaxmarl")
    env = jaxmarl.make("MPE_simple_spread_v3")
    wrapped = MalfunctionWrapper(env, {"agent_0": {"kind": "fixed", "action": 0}})  # no-op
    key = jax.random.key(5)
    obs, state = wrapped.reset(key)
    chosen = {a: jnp.int32(3) for a in env.agents}
    step_key = jax.random.key(6)
    obs_w, _, rewards_w, _, infos = jax.jit(wrapped.step)(step_key, state, chosen)
    # The same step, by hand: agent_0's action replaced by the no-op, the same keys.
    env_key, act_key = jax.random.split(step_key)
    assert np.asarray(infos["effective_actions"]).tolist() == [0, 3, 3]
    given = {**chosen, "agent_0": jnp.int32(0)}
    obs_h, _, rewards_h, _, _ = jax.jit(env.step)(env_key, state.env_state, given)
    for a in env.agents:
        np.testing.assert_array_equal(np.asarray(obs_w[a]), np.asarray(obs_h[a]))
        assert float(rewards_w[a]) == float(rewards_h[a])


@pytest.mark.parametrize(
    ("spec", "needle"),
    [
        ({"agent_9": {"kind": "fixed", "action": 0}}, "unknown agent 'agent_9'"),
        ({"agent_0": {"kind": "sticky"}}, "unknown kind 'sticky'"),
        ({"agent_0": {"kind": "fixed", "action": 5}}, "action 5 is not in 0..4"),
        ({"agent_0": {"kind": "erratic", "p": 1.5}}, "erratic needs p in [0, 1]"),
        ({"agent_0": {"kind": "subset", "allowed": []}}, "non-empty list"),
    ],
)
def test_a_bad_schedule_is_refused_in_one_line(grid, spec, needle) -> None:
    with pytest.raises(UserError, match=None) as refused:
        grid.schedule(spec)
    assert needle in str(refused.value) and "\n" not in str(refused.value)
