"""JaxMARL's Q-learning baselines on the grid world: the stock ``CTRolloutManager``'s zeroed
reset observation, ``GridWorldRolloutManager`` that mends it, and the baseline recipe of
docs/interop.md (JaxMARL's baselines are scripts in its repository, so the recipe is run here the
way ``baselines/QLearning/vdn_ff.py`` calls the manager)."""

from __future__ import annotations

import shlex
import tomllib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from coadapt.env.jaxmarl_env import GridWorldJaxMARL, make
from tests.env.test_interop_docs import DOC, _blocks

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


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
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


# --- the recipe of docs/interop.md ------------------------------------------------------------


def _baseline_command() -> dict[str, str]:
    """The hydra overrides of the docs' baseline command, and the script it runs."""
    (block,) = _blocks("jaxmarl-baselines-command")
    lines = [shlex.split(x, comments=True) for x in block.splitlines()]
    assert ["pip", "install", "coadapt[jaxmarl-baselines]"] in lines
    (run,) = [w for w in lines if w[:1] == ["python"]]
    assert run[1].startswith("baselines/QLearning/") and run[2].startswith("+alg=")
    return {"script": run[1], **dict(w.split("=", 1) for w in run[2:])}


def test_the_baselines_extra_is_what_their_scripts_import_and_not_in_dev() -> None:
    extras = tomllib.loads((DOC.parents[1] / "pyproject.toml").read_text())["project"][
        "optional-dependencies"
    ]
    names = {r.split(">")[0].split("<")[0].split("[")[0] for r in extras["jaxmarl-baselines"]}
    assert names == {"coadapt", "flashbax", "hydra-core", "omegaconf", "wandb"}
    assert "coadapt[jaxmarl]" in extras["jaxmarl-baselines"]
    assert not any("jaxmarl-baselines" in r for r in extras["dev"])


@pytest.mark.slow
def test_a_baseline_with_the_recipe_runs_the_grid_world(reset_obs: np.ndarray) -> None:
    """The docs' two imports, added after a baseline script's own, and the script's calls:
    ``env_from_config`` (its LogWrapper branch) and ``make_train``'s managers and sampling."""
    command = _baseline_command()
    (imports,) = _blocks("jaxmarl-baselines-imports")
    script: dict[str, Any] = {}
    exec(  # the script's own imports of make and CTRolloutManager, then the recipe's
        "from jaxmarl import make\n"
        "from jaxmarl.wrappers.baselines import CTRolloutManager, LogWrapper\n" + imports,
        script,
    )
    assert script["make"] is make and script["CTRolloutManager"] is GridWorldRolloutManager
    config = {"ENV_NAME": command["alg.ENV_NAME"], "ENV_KWARGS": {}, "NUM_ENVS": 4}
    # env_from_config sends names with smax, overcooked or mpe to their own wrappers.
    assert not any(k in config["ENV_NAME"].lower() for k in ("smax", "overcooked", "mpe"))
    env = script["LogWrapper"](script["make"](config["ENV_NAME"], **config["ENV_KWARGS"]))
    assert isinstance(env._env, GridWorldJaxMARL) and env._env.params.max_steps == 25
    wrapped_env = script["CTRolloutManager"](env, batch_size=config["NUM_ENVS"])
    assert wrapped_env.obs_size == 16 and wrapped_env.max_action_space == 5

    def _step_env(carry, _):  # vdn_ff.py's sampling step, with random actions for its network
        last_obs, env_state, rng = carry
        rng, rng_a, rng_s = jax.random.split(rng, 3)
        keys = jax.random.split(rng_a, env.num_agents)
        new_action = {
            a: wrapped_env.batch_sample(k, a) for a, k in zip(env.agents, keys, strict=True)
        }
        new_obs, new_env_state, reward, new_done, info = wrapped_env.batch_step(
            rng_s, env_state, new_action
        )
        return (new_obs, new_env_state, rng), (last_obs, new_done, info)

    @jax.jit
    def run(key):
        obs, env_state = wrapped_env.batch_reset(key)
        return jax.lax.scan(_step_env, (obs, env_state, key), None, 26)[1]

    obs, dones, infos = jax.device_get(run(jax.random.key(0)))
    assert obs["__all__"].shape == (26, 4, 12)
    # What the network sees at step t (the buffer's first.obs): after the step that ended an
    # episode (all resources consumed, or the timeout at t = 24), the next one's real first
    # observation and state. The buffer stores either end as terminal (dones).
    for e in range(4):
        end = int(np.flatnonzero(dones["__all__"][:, e])[0])
        timed_out = bool(infos["truncated"][end, e].all())
        assert timed_out == (end == 24) and timed_out != (infos["resources_left"][end, e, 0] == 0)
        np.testing.assert_array_equal(obs["agent_2"][end + 1, e], [*reset_obs, 0, 0, 1, 0])
        np.testing.assert_array_equal(obs["__all__"][end + 1, e], reset_obs)
