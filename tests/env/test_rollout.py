"""The one rollout: a trajectory that records what core.reset / core.step did, step by step."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from coadapt.env import core, rules
from coadapt.env.rollout import episode_states, plan_policy, random_episode, rollout

#: agent_0 left, agent_1 right, then both up: two corners eaten in two steps (paper layout).
CONSUME_TWO = [[2, 3, 4, 4], [0, 0, 4, 4]]


def _host_replay(key: jax.Array, params: core.EnvParams, actions: np.ndarray) -> dict:
    """The episode replayed on the host with the documented keys: step t's environment key is
    the third part of ``split(split(key, T)[t], 3)``."""
    obs, state = core.reset(key, params)
    step_keys = jax.random.split(key, params.max_steps)
    out: dict = {"rewards": [], "positions": [np.asarray(state.positions)], "obs": []}
    for t in range(params.max_steps):
        env_key = jax.random.split(step_keys[t], 3)[2]
        out["obs"].append(np.asarray(obs))
        obs, state, reward, terminated, truncated, _ = core.step(
            env_key, state, jnp.asarray(actions[t]), params
        )
        out["rewards"].append(np.asarray(reward))
        out["positions"].append(np.asarray(state.positions))
        if bool(terminated) or bool(truncated):
            break
    return out


@pytest.mark.slow
@pytest.mark.parametrize("malfunction", [None, "erratic:0.6"])
def test_the_trajectory_is_what_core_step_does(malfunction: str | None) -> None:
    params = core.make_params(
        "paper", malfunctions={"agent_0": malfunction} if malfunction else None
    )
    key = jax.random.PRNGKey(7)
    traj = random_episode(key, params)
    actions = np.asarray(traj.actions)
    host = _host_replay(key, params, actions)
    taken = len(host["rewards"])
    valid = np.asarray(traj.valid)
    assert valid[:taken].all() and not valid[taken:].any()
    assert int(traj.length()) == taken
    np.testing.assert_array_equal(np.asarray(traj.rewards)[:taken], host["rewards"])
    np.testing.assert_array_equal(np.asarray(traj.obs)[:taken], host["obs"])
    states = episode_states(traj)
    assert len(states) == taken + 1
    np.testing.assert_array_equal([np.asarray(s.positions) for s in states], host["positions"])
    np.testing.assert_allclose(np.asarray(traj.returns()), np.sum(host["rewards"], axis=0))
    assert actions.min() >= 0 and actions.max() < rules.N_ACTIONS
    if malfunction:  # the erratic agent's actions were overridden at some steps
        effective = np.asarray(traj.effective_actions)[:taken, 0]
        assert (effective != actions[:taken, 0]).any()


@pytest.mark.slow
def test_a_plan_replay_ends_with_the_episode_and_idles_past_the_plan() -> None:
    params = core.make_params("paper", max_steps=5)
    traj = jax.jit(lambda k, p: rollout(k, p, plan_policy(jnp.asarray(CONSUME_TWO))))(
        jax.random.PRNGKey(0), params
    )
    np.testing.assert_array_equal(np.asarray(traj.actions)[:2], CONSUME_TWO)
    assert (np.asarray(traj.actions)[2:] == rules.IDLE).all()
    assert np.asarray(traj.truncated).tolist() == [False] * 4 + [True]
    assert np.asarray(traj.on_resource)[1].tolist() == [True, True, False, False]
    # The two corners are eaten by the second step (the rewards are test_rules.py's business).
    assert np.asarray(traj.states.consumed)[2].sum() == 2


@pytest.mark.slow
def test_batched_trajectories_give_per_episode_returns() -> None:
    params = core.make_params("paper")
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    batch = jax.vmap(random_episode, in_axes=(0, None))(keys, params)
    assert batch.returns().shape == (3, params.n_agents)
    for i in range(3):
        one = random_episode(keys[i], params)
        np.testing.assert_array_equal(np.asarray(batch.returns()[i]), np.asarray(one.returns()))
    assert not np.array_equal(np.asarray(batch.actions[0]), np.asarray(batch.actions[1]))


def _optimal_plan(params: core.EnvParams) -> jax.Array:
    """The paper layout's optimum: every agent eats its nearest corner, ending in 2 steps."""
    from coadapt import solver

    return jnp.asarray(solver.solve(params).plan, jnp.int32)


@pytest.mark.slow
def test_rows_after_the_end_are_zero_and_the_states_stay_at_the_last() -> None:
    params = core.make_params("paper", max_steps=6)
    traj = jax.jit(lambda k, p, plan: rollout(k, p, plan_policy(plan)))(
        jax.random.PRNGKey(0), params, _optimal_plan(params)
    )
    assert np.asarray(traj.valid).tolist() == [True] * 2 + [False] * 4
    assert np.asarray(traj.terminated).tolist() == [False, True] + [False] * 4
    for field in ("obs", "actions", "effective_actions", "rewards", "next_obs", "on_resource"):
        assert not np.asarray(getattr(traj, field))[2:].any(), field
    assert np.asarray(traj.states.consumed)[2].all()
    for leaf in jax.tree_util.tree_leaves(traj.states):
        leaf = np.asarray(leaf)
        assert leaf.shape[0] == 7
        np.testing.assert_array_equal(leaf[3:], np.broadcast_to(leaf[2], leaf[3:].shape))


@pytest.mark.slow
def test_a_batch_of_episodes_of_different_lengths_equals_each_run_alone() -> None:
    # Under vmap the loop runs until the batch's longest episode ends; the shorter one must
    # stay exactly as it ended, as when it runs alone.
    params = core.make_params("paper", max_steps=5)
    optimal = _optimal_plan(params)
    plans = jnp.stack([optimal, jnp.full_like(optimal, rules.IDLE)])  # ends at 2, then at 5

    def one(plan: jax.Array) -> object:
        return rollout(jax.random.PRNGKey(3), params, plan_policy(plan))

    batch = jax.jit(jax.vmap(one))(plans)
    assert np.asarray(batch.length()).tolist() == [2, 5]
    for i in range(2):
        alone = jax.jit(one)(plans[i])
        leaves = zip(
            jax.tree_util.tree_leaves(alone), jax.tree_util.tree_leaves(batch), strict=True
        )
        for a, b in leaves:
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[i])
