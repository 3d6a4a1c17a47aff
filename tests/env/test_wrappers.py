"""The PettingZoo ParallelEnv and the Gymnasium env (as EPyMARL's gymma loads it)."""

from __future__ import annotations

import warnings

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.spaces import flatdim
from pettingzoo.test import parallel_api_test, parallel_seed_test

import coadapt.env
from coadapt.env import core, render, wrappers
from coadapt.errors import CoadaptError

AGENTS = ["agent_0", "agent_1", "agent_2", "agent_3"]


def test_parallel_api_test_passes() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # PettingZoo reports API slips as warnings
        parallel_api_test(wrappers.parallel_env(), num_cycles=60)
        parallel_api_test(
            wrappers.parallel_env(malfunctions={"agent_1": "erratic:0.5"}, max_steps=10),
            num_cycles=30,
        )


def test_parallel_seed_test_passes() -> None:
    def make() -> wrappers.GridWorldParallelEnv:
        return wrappers.parallel_env(
            malfunctions={"agent_0": "erratic:0.7", "agent_2": "erratic:0.3"}
        )

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parallel_seed_test(make, num_cycles=30)


def _trajectory(
    env: wrappers.GridWorldParallelEnv, seed: int | None
) -> list[list[tuple[int, int]]]:
    env.reset(seed=seed)
    out = []
    for _ in range(6):
        _, _, _, _, infos = env.step(dict.fromkeys(env.agents, 4))
        out.append([infos[a]["position"] for a in AGENTS])
    return out


def test_the_seed_drives_the_erratic_malfunction() -> None:
    env = wrappers.parallel_env(malfunctions={a: "erratic:1.0" for a in AGENTS})
    first, again, other = _trajectory(env, 1), _trajectory(env, 1), _trajectory(env, 2)
    assert first == again
    assert first != other
    # Without a new seed the key runs on, so the next episode is a new draw.
    assert _trajectory(env, 1) == first
    assert _trajectory(env, None) != first


def test_spaces_agents_and_observations() -> None:
    env = wrappers.parallel_env()
    assert env.possible_agents == AGENTS
    assert env.metadata["name"] == wrappers.ENV_NAME
    obs, infos = env.reset(seed=0)
    assert env.agents == AGENTS
    for agent in AGENTS:
        assert env.action_space(agent) == gymnasium.spaces.Discrete(5)
        space = env.observation_space(agent)
        assert isinstance(space, gymnasium.spaces.Box)
        assert space.shape == (12,) and space.dtype == np.float32
        assert float(space.low.min()) == 0.0 and float(space.high.max()) == 1.0
        assert space.contains(obs[agent])
    expected = np.asarray(core.reset(jax.random.key(0), core.make_params("paper"))[0])
    np.testing.assert_array_equal(obs["agent_2"], expected)
    np.testing.assert_array_equal(env.state(), expected)
    assert env.state_space.contains(env.state())
    # Each agent gets its own array: writing to one leaves the rest alone.
    obs["agent_0"][0] = 0.5
    assert obs["agent_1"][0] == expected[0] and env.state()[0] == expected[0]
    assert infos["agent_1"] == {
        "position": (1, 2),
        "on_resource": False,
        "resources_left": 4,
        "consumed": 0,
        "effective_action": 4,
    }


def test_infos_are_plain_python_values() -> None:
    env = wrappers.parallel_env()
    env.reset(seed=0)
    _, rewards, terminations, truncations, infos = env.step(
        {"agent_0": 2, "agent_1": 0, "agent_2": 4, "agent_3": 4}
    )
    _, rewards, terminations, truncations, infos = env.step(
        {"agent_0": 0, "agent_1": 4, "agent_2": 4, "agent_3": 4}
    )
    info = infos["agent_0"]
    assert info == {
        "position": (0, 0),
        "on_resource": True,
        "resources_left": 3,
        "consumed": 1,
        "effective_action": 0,
    }
    assert type(info["position"][0]) is int and type(info["on_resource"]) is bool
    assert type(info["resources_left"]) is int
    assert infos["agent_1"]["position"] == (0, 2)
    assert rewards == {"agent_0": 10.0, "agent_1": -3.0, "agent_2": -3.0, "agent_3": -3.0}
    assert all(type(r) is float for r in rewards.values())
    assert terminations == dict.fromkeys(AGENTS, False)
    assert truncations == dict.fromkeys(AGENTS, False)
    assert env.positions()[0] == (0, 0)


def test_wrapper_follows_the_core_step_by_step() -> None:
    env = wrappers.parallel_env(layout="wide6", malfunctions={"agent_3": "immobile"})
    params = core.make_params("wide6", malfunctions={"agent_3": "immobile"})
    env.reset(seed=3)
    _, state = core.reset(jax.random.key(3), params)
    rng = np.random.default_rng(0)
    for _ in range(12):
        joint = rng.integers(0, 5, size=4)
        _, rewards, terminations, _, infos = env.step(
            dict(zip(AGENTS, joint.tolist(), strict=True))
        )
        _, state, core_rewards, terminated, *_ = jax.jit(core.step)(
            jax.random.key(0), state, jnp.asarray(joint, jnp.int32), params
        )
        assert [rewards[a] for a in AGENTS] == np.asarray(core_rewards).tolist()
        assert [infos[a]["position"] for a in AGENTS] == [
            tuple(p) for p in np.asarray(state.positions).tolist()
        ]
        assert terminations["agent_0"] == bool(terminated)


@pytest.mark.slow
def test_agents_are_removed_at_truncation_and_termination() -> None:
    env = wrappers.parallel_env(max_steps=2)
    env.reset(seed=0)
    env.step(dict.fromkeys(AGENTS, 4))
    assert env.agents == AGENTS
    _, _, terminations, truncations, _ = env.step(dict.fromkeys(AGENTS, 4))
    assert truncations == dict.fromkeys(AGENTS, True)
    assert terminations == dict.fromkeys(AGENTS, False)
    assert env.agents == []
    with pytest.raises(CoadaptError, match="episode is over"):
        env.step(dict.fromkeys(AGENTS, 4))

    env = wrappers.parallel_env(layout="0*\n1*")
    env.reset(seed=0)
    _, rewards, terminations, truncations, _ = env.step({"agent_0": 3, "agent_1": 3})
    assert terminations == {"agent_0": True, "agent_1": True}
    assert truncations == {"agent_0": False, "agent_1": False}
    assert rewards == {"agent_0": 10.0, "agent_1": 10.0}
    assert env.agents == []
    env.reset()
    assert env.agents == ["agent_0", "agent_1"]


@pytest.mark.parametrize("bad", [5, -1, "up", 1.5, True, None, np.array([1, 2])])
def test_bad_action_is_a_clear_error(bad: object) -> None:
    env = wrappers.parallel_env()
    env.reset(seed=0)
    actions: dict[str, object] = dict.fromkeys(AGENTS, 4)
    actions["agent_2"] = bad
    with pytest.raises(CoadaptError, match="for agent_2 is not valid; use an integer 0 up"):
        env.step(actions)


def test_numpy_integer_actions_are_accepted() -> None:
    env = wrappers.parallel_env()
    env.reset(seed=0)
    _, _, _, _, infos = env.step({a: np.int64(1) for a in AGENTS} | {"agent_0": np.array(0)})
    assert infos["agent_0"]["position"] == (0, 1)


def test_unknown_and_missing_agents_are_clear_errors() -> None:
    env = wrappers.parallel_env()
    env.reset(seed=0)
    with pytest.raises(CoadaptError, match="unknown agent id 'agent_9'; use agent_0, agent_1"):
        env.step(dict.fromkeys(AGENTS, 4) | {"agent_9": 1})
    with pytest.raises(CoadaptError, match="no action for agent_3"):
        env.step(dict.fromkeys(AGENTS[:3], 4))


def test_bad_construction_and_use_are_clear_errors() -> None:
    with pytest.raises(CoadaptError, match="unknown render_mode 'rgb'; use None, 'ansi'"):
        wrappers.parallel_env(render_mode="rgb")
    with pytest.raises(CoadaptError, match="unknown layout"):
        wrappers.parallel_env(layout="nowhere")
    with pytest.raises(CoadaptError, match="unknown malfunction"):
        wrappers.parallel_env(malfunctions={"agent_0": "sleepy"})
    env = wrappers.parallel_env()
    with pytest.raises(CoadaptError, match="call reset"):
        env.step(dict.fromkeys(AGENTS, 4))
    with pytest.raises(CoadaptError, match="call reset"):
        env.state()


@pytest.mark.parametrize(
    ("build", "needle"),
    [
        (lambda: wrappers.parallel_env(malfunctions={"agent_3": None}), "is not text"),
        (lambda: wrappers.parallel_env(malfunctions={"agent_3": 1}), "is not text"),
        (lambda: core.make_params(malfunctions=[("agent_3", "immobile")]), "not a mapping"),
        (lambda: core.make_params(malfunctions={"agent_²": "immobile"}), "unknown agent id"),
        (lambda: wrappers.parallel_env(layout=None), "layout None is not text"),
        (lambda: core.make_params(["*..*", ".01."]), "is not text"),
        (lambda: core.make_params(max_steps=2.5), "max_steps must be a whole number"),
        (lambda: core.make_params(max_steps="x"), "max_steps must be a whole number"),
        (lambda: core.make_params(step_penalty=float("nan")), "step_penalty must be a finite"),
        (lambda: core.make_params(resource_reward="x"), "resource_reward must be a finite"),
    ],
)
def test_malformed_settings_are_named(build, needle: str) -> None:
    with pytest.raises(CoadaptError, match=needle):
        build()


def test_settings_take_numpy_and_jax_scalars_and_traced_rewards() -> None:
    params = core.make_params(max_steps=np.int64(7), resource_reward=jnp.float32(3.0))
    assert params.max_steps == 7 and float(params.resource_reward) == 3.0
    assert core.make_params(max_steps=25.0).max_steps == 25  # a float that is a whole number
    # Rewards are data: params built under vmap (one reward per env) are never refused.
    rewards = jax.vmap(lambda r: core.make_params(resource_reward=r).resource_reward)
    assert np.asarray(rewards(jnp.array([1.0, 2.0]))).tolist() == [1.0, 2.0]


@pytest.mark.parametrize("seed", [1.5, "3", -1, True])
def test_a_seed_is_a_non_negative_integer(seed: object) -> None:
    with pytest.raises(CoadaptError, match="seed must be a non-negative integer"):
        wrappers.parallel_env().reset(seed=seed)  # type: ignore[arg-type]


def test_seeds_past_32_bits_get_their_own_keys() -> None:
    def data(seed: int) -> list[int]:
        return jax.random.key_data(wrappers._seed_key(seed)).tolist()

    assert data(5) == jax.random.key_data(jax.random.key(5)).tolist()  # below 2**32: as before
    assert len({str(data(s)) for s in (0, 2**32, 5, 2**32 + 5, 2**63, 2**64 + 5)}) == 6


def test_a_parallel_step_takes_a_dict() -> None:
    env = wrappers.parallel_env()
    env.reset(seed=0)
    with pytest.raises(CoadaptError, match="dict of agent to action"):
        env.step(None)  # type: ignore[arg-type]


def test_render_modes() -> None:
    env = wrappers.parallel_env(render_mode="ansi")
    env.reset(seed=0)
    env.step({"agent_0": 2, "agent_1": 3, "agent_2": 4, "agent_3": 4})
    text = env.render()
    assert text == render.render_text(env.params, env.env_state)
    assert isinstance(text, str) and text.splitlines()[1] == "0..1"
    env = wrappers.parallel_env(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert isinstance(frame, np.ndarray)
    np.testing.assert_array_equal(frame, render.render_rgb(env.params, env.env_state))
    env = wrappers.parallel_env()
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode=None"):
        assert env.render() is None


def test_set_malfunctions_takes_effect_without_recompiling() -> None:
    env = wrappers.parallel_env()
    env.reset(seed=0)
    env.step(dict.fromkeys(AGENTS, 4))
    compiled = wrappers._jit_step._cache_size()
    env.set_malfunctions({"agent_3": "immobile"})
    env.reset(seed=0)
    # All move up: agent_2 follows agent_0, and the immobile agent_3 stays.
    _, _, _, _, infos = env.step(dict.fromkeys(AGENTS, 0))
    assert infos["agent_3"]["position"] == (2, 2) and infos["agent_3"]["effective_action"] == 4
    assert infos["agent_2"]["position"] == (1, 1)
    env.set_malfunctions(None)
    env.reset(seed=0)
    _, _, _, _, infos = env.step(dict.fromkeys(AGENTS, 0))
    assert infos["agent_3"]["position"] == (1, 2)
    assert wrappers._jit_step._cache_size() == compiled


def test_package_level_parallel_env() -> None:
    env = coadapt.env.parallel_env(layout="paper", malfunctions={"agent_3": "immobile"})
    assert isinstance(env, wrappers.GridWorldParallelEnv)


# --- Gymnasium / EPyMARL ----------------------------------------------------------------------


@pytest.mark.parametrize("env_id", sorted(wrappers.GYM_IDS))
def test_gymnasium_make(env_id: str) -> None:
    env = gymnasium.make(env_id)
    base = env.unwrapped
    assert isinstance(base, wrappers.GridWorldGymEnv)
    assert base.n_agents == 4
    assert isinstance(env.action_space, gymnasium.spaces.Tuple)
    assert all(space == gymnasium.spaces.Discrete(5) for space in env.action_space)
    assert isinstance(env.observation_space, gymnasium.spaces.Tuple)
    obs, info = env.reset(seed=0)
    assert isinstance(obs, tuple) and len(obs) == 4
    assert env.observation_space.contains(obs)
    assert info == {"resources_left": 4}
    obs, rewards, terminated, truncated, info = env.step([2, 4, 4, 4])
    assert env.observation_space.contains(obs)
    assert isinstance(rewards, list) and len(rewards) == 4
    assert all(type(r) is float for r in rewards)
    assert type(terminated) is bool and type(truncated) is bool
    assert info == {"resources_left": 4}
    env.close()


def test_gym_ids_carry_their_settings() -> None:
    paper = gymnasium.make("coadapt/GridWorld-Paper-Immobile-v0").unwrapped
    assert paper.params.max_steps == 25
    assert np.asarray(paper.params.malfunctions.kind).tolist() == [0, 0, 0, 1]
    custom = gymnasium.make("coadapt/GridWorld-v0", layout="big6x6", max_steps=9).unwrapped
    assert (custom.params.height, custom.params.width, custom.params.max_steps) == (6, 6, 9)


def test_module_prefixed_id_imports_the_registration() -> None:
    # EPyMARL's key "module:env-id" makes gymnasium import the module before making the env.
    env = gymnasium.make("coadapt.env.wrappers:coadapt/GridWorld-v0")
    assert env.unwrapped.n_agents == 4


def test_register_envs_is_idempotent() -> None:
    specs = {env_id: gymnasium.registry[env_id] for env_id in wrappers.GYM_IDS}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        wrappers.register_envs()
        wrappers.register_envs()
    assert {env_id: gymnasium.registry[env_id] for env_id in wrappers.GYM_IDS} == specs


@pytest.mark.slow
def test_gym_step_errors() -> None:
    env = wrappers.GridWorldGymEnv()
    env.reset(seed=0)
    with pytest.raises(CoadaptError, match="got 3 actions for 4 agents"):
        env.step([0, 0, 0])
    with pytest.raises(CoadaptError, match="for agent_1 is not valid"):
        env.step([0, 7, 0, 0])
    with pytest.raises(CoadaptError, match="sequence of 4 actions"):
        env.step(3)  # type: ignore[arg-type]
    with pytest.raises(CoadaptError, match="not a mapping"):  # its keys are no actions
        env.step({0: 4, 1: 4, 2: 4, 3: 4})  # type: ignore[arg-type]
    short = wrappers.GridWorldGymEnv(max_steps=1)
    short.reset(seed=0)
    assert short.step([4, 4, 4, 4])[3]  # truncated
    with pytest.raises(CoadaptError, match="the episode is over; call reset"):
        short.step([4, 4, 4, 4])
    short.reset(seed=0)
    assert short.step([4, 4, 4, 4])[3]  # a reset starts the next one


def test_gymma_style_use() -> None:
    """What EPyMARL's ``envs/gymma.py`` does with the env, step by step."""
    time_limit = 25
    env = gymnasium.make("coadapt:coadapt/GridWorld-Paper-v0")
    env = gymnasium.wrappers.TimeLimit(env, max_episode_steps=time_limit)
    n_agents = env.unwrapped.n_agents
    longest_action_space = max(env.action_space, key=lambda x: x.n)
    longest_observation_space = max(env.observation_space, key=lambda x: x.shape)
    assert (n_agents, longest_action_space.n, flatdim(longest_observation_space)) == (4, 5, 12)
    # gymma's get_state_size: the env's state_size if it has one, else n * obs; its get_state
    # is always the concatenation, so a state_size would have to equal n * obs anyway.
    assert not hasattr(env.unwrapped, "state_size")
    env.unwrapped.seed(5)  # gymma tries the old seed() first
    obs, _ = env.reset()
    returns = np.zeros(n_agents)
    rng = np.random.default_rng(0)
    played = []
    while len(played) < 100:
        actions = [int(a) for a in rng.integers(0, 5, size=n_agents)]
        obs, reward, done, truncated, info = env.step(actions)
        played.append(actions)
        returns += reward  # per-agent rewards (common_reward=False)
        state = np.concatenate(obs, axis=0)  # gymma's get_state
        assert state.shape == (n_agents * 12,)
        if done or truncated:
            break
    assert all(isinstance(v, (int, float, bool)) for v in info.values())
    # The same actions through the core give the same per-agent returns and episode end (the
    # paper layout starts from fixed positions, and nothing here is random).
    params = env.unwrapped.params
    _, core_state = core.reset(jax.random.PRNGKey(0), params)
    replayed = np.zeros(n_agents)
    for t, actions in enumerate(played):
        step = core.step(jax.random.PRNGKey(0), core_state, jnp.asarray(actions), params)
        _, core_state, reward_t, terminated, truncated_t, _ = step
        replayed += np.asarray(reward_t)
        ended = bool(terminated) or bool(truncated_t) or t + 1 == time_limit
        assert ended == (t + 1 == len(played)), t
    np.testing.assert_allclose(returns, replayed)
    assert len(played) <= time_limit


def test_gym_seed_reproduces_erratic_runs() -> None:
    def run(seed: int) -> list[list[float]]:
        env = gymnasium.make("coadapt/GridWorld-v0", malfunctions={"agent_0": "erratic:1.0"})
        env.reset(seed=seed)
        return [env.step([4, 4, 4, 4])[0][0].tolist() for _ in range(5)]

    assert run(4) == run(4)
    assert run(4) != run(5)


def test_gym_render() -> None:
    env = gymnasium.make("coadapt/GridWorld-v0", render_mode="ansi")
    env.reset(seed=0)
    assert env.render().splitlines()[0] == "*..*"
