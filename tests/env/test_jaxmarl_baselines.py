"""JaxMARL's Q-learning baselines on the grid world: the stock ``CTRolloutManager``'s zeroed
reset observation, and ``GridWorldRolloutManager`` that mends it."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from coadapt.env.jaxmarl_env import GridWorldJaxMARL, make

pytest.importorskip("jaxmarl")

from jaxmarl.wrappers.baselines import CTRolloutManager, LogWrapper  # noqa: E402

from coadapt.env.jaxmarl_baselines import GridWorldRolloutManager  # noqa: E402

BATCH, STEPS, MAX_STEPS = 2, 7, 3  # episodes end (time out) at steps 2 and 5 of the rollout


def _rollout(manager: Any, env: GridWorldJaxMARL, seed: int = 0) -> dict[str, Any]:
    """A random rollout through ``manager`` as the baselines step it: the first observation, then
    each step's observation, dones, infos and the env's own state after the step."""

    def body(state, key):
        keys = jax.random.split(key, env.num_agents + 1)
        actions = {
            a: manager.batch_sample(k, a) for a, k in zip(env.agents, keys[:-1], strict=True)
        }
        valid = manager.get_valid_actions(state.env_state)
        obs, state, rewards, dones, infos = manager.batch_step(keys[-1], state, actions)
        world = jax.vmap(env.world_state)(state.env_state)
        return state, (obs, rewards, dones, infos, world, valid)

    @jax.jit
    def run(key):
        obs, state = manager.batch_reset(key)
        _, steps = jax.lax.scan(body, state, jax.random.split(key, STEPS))
        return obs, steps

    first, (obs, rewards, dones, infos, world, valid) = jax.device_get(run(jax.random.key(seed)))
    return {
        "first": first,
        "obs": obs,
        "rewards": rewards,
        "dones": dones,
        "infos": infos,
        "world": world,
        "valid": valid,
    }


@pytest.fixture(scope="module")
def env() -> GridWorldJaxMARL:
    return GridWorldJaxMARL("paper", max_steps=MAX_STEPS)


@pytest.fixture(scope="module")
def reset_obs(env: GridWorldJaxMARL) -> np.ndarray:
    """The env's own first observation (the paper's starts are fixed)."""
    return np.asarray(env.reset(jax.random.key(0))[0]["agent_0"])


def _ended(run: dict[str, Any]) -> np.ndarray:
    ended = run["dones"]["__all__"]
    assert ended.shape == (STEPS, BATCH)
    assert ended[MAX_STEPS - 1].all() and ended[2 * MAX_STEPS - 1].all()  # two auto-resets each
    return ended


def test_stock_manager_zeroes_the_first_observation_of_an_auto_reset_episode(
    env: GridWorldJaxMARL, reset_obs: np.ndarray
) -> None:
    """Documents a defect of jaxmarl 0.2.0 (docs/interop.md's warning): ``CTRolloutManager``'s
    ``wrapped_step`` (jaxmarl/wrappers/baselines.py, "ensure that the obs are 0s for done
    agents") zeroes a done agent's observation, one-hot id included; the env has already reset,
    so that is the next episode's first observation, and every agent gets the same zeros. If
    this fails, JaxMARL fixed it: the warning and GridWorldRolloutManager's override can go."""
    run = _rollout(CTRolloutManager(LogWrapper(env), batch_size=BATCH), env)
    ended = _ended(run)
    for agent in env.agents:
        np.testing.assert_array_equal(run["obs"][agent][ended], 0.0)
        assert (run["obs"][agent][~ended] != 0).any(axis=-1).all()
    # Its default global state is n observations over (not zeroed: it reads the raw ones).
    assert run["obs"]["__all__"].shape == (STEPS, BATCH, 4 * 12)
    np.testing.assert_array_equal(run["obs"]["__all__"][ended][:, :12], np.tile(reset_obs, (4, 1)))


def test_grid_world_manager_keeps_the_reset_observation_and_gives_the_state_once(
    env: GridWorldJaxMARL, reset_obs: np.ndarray
) -> None:
    manager = GridWorldRolloutManager(LogWrapper(env), batch_size=BATCH)
    assert manager.is_grid_world and (manager.obs_size, manager.max_action_space) == (16, 5)
    run = _rollout(manager, env)
    ended = _ended(run)
    ids = dict(zip(env.agents, np.eye(4), strict=True))
    # Reset: the env's observation and the agent's id, and the 12-value state.
    for agent in env.agents:
        np.testing.assert_array_equal(run["first"][agent], [[*reset_obs, *ids[agent]]] * BATCH)
    np.testing.assert_array_equal(run["first"]["__all__"], [reset_obs] * BATCH)
    # The step that ends an episode returns the next one's first observation, kept as it is.
    for agent in env.agents:
        firsts = run["obs"][agent][ended]
        np.testing.assert_array_equal(firsts, [[*reset_obs, *ids[agent]]] * len(firsts))
        assert (firsts != 0).any(axis=-1).all()
    # On every step the agents' inputs differ (their ids), and the mixer's state is the env's
    # own 12 values, once: the state the step left the env in.
    for i, a in enumerate(env.agents):
        for b in env.agents[i + 1 :]:
            assert (run["obs"][a] != run["obs"][b]).any(axis=-1).all()
        np.testing.assert_array_equal(run["obs"][a][..., :12], run["world"])
    assert run["obs"]["__all__"].shape == (STEPS, BATCH, 12)
    np.testing.assert_array_equal(run["obs"]["__all__"], run["world"])
    # The rest is the stock manager's: summed reward, the baselines' valid actions, and the
    # env's infos passed through, with truncated (here every episode times out) among them.
    total = sum(run["rewards"][a] for a in env.agents)
    np.testing.assert_allclose(run["rewards"]["__all__"], total)
    assert run["valid"]["agent_0"].shape == (STEPS, BATCH, 5) and run["valid"]["agent_0"].all()
    np.testing.assert_array_equal(run["infos"]["truncated"], np.repeat(ended[..., None], 4, -1))
    assert run["infos"]["returned_episode"][ended].all()


def test_grid_world_manager_without_preprocessing_keeps_the_raw_observation(
    env: GridWorldJaxMARL, reset_obs: np.ndarray
) -> None:
    manager = GridWorldRolloutManager(LogWrapper(env), batch_size=1, preprocess_obs=False)
    obs, state = manager.batch_reset(jax.random.key(0))
    idle = {a: jnp.full((1,), 4, jnp.int32) for a in env.agents}
    for t in range(MAX_STEPS):
        obs, state, _, dones, _ = manager.batch_step(jax.random.key(t), state, idle)
    assert bool(dones["__all__"][0])
    for agent in [*env.agents, "__all__"]:
        np.testing.assert_array_equal(obs[agent], [reset_obs])


def test_other_envs_get_the_stock_manager() -> None:
    """An edited baseline script still runs JaxMARL's own envs as before."""
    spread = LogWrapper(make("MPE_simple_spread_v3"))
    manager = GridWorldRolloutManager(spread, batch_size=2)
    stock = CTRolloutManager(spread, batch_size=2)
    assert not manager.is_grid_world
    obs, _ = manager.batch_reset(jax.random.key(0))
    expected, _ = stock.batch_reset(jax.random.key(0))
    assert obs["__all__"].shape == (2, 3 * 18)  # the stock concatenation
    np.testing.assert_array_equal(obs["__all__"], expected["__all__"])
