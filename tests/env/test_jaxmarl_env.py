"""The JaxMARL ``MultiAgentEnv`` over the core: its API contract (no jaxmarl needed), then the
env inside JaxMARL's own wrappers under jit and vmap (when jaxmarl is installed)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from coadapt.env import core, jaxmarl_env, rules
from coadapt.env.jaxmarl_env import GridWorldJaxMARL, JaxMARLState
from coadapt.errors import CoadaptError

AGENTS = ["agent_0", "agent_1", "agent_2", "agent_3"]


def _actions(joint: list[int] | np.ndarray, agents: list[str] = AGENTS) -> dict[str, jax.Array]:
    return {a: jnp.int32(int(x)) for a, x in zip(agents, joint, strict=True)}


# --- the API contract ------------------------------------------------------------------------


def test_reset_is_the_core_reset_per_agent() -> None:
    env = GridWorldJaxMARL("paper", malfunctions={"agent_3": "immobile"})
    obs, state = env.reset(jax.random.key(0))
    core_obs, world = core.reset(jax.random.key(0), core.make_params("paper"))
    assert env.agents == AGENTS and env.num_agents == 4
    assert list(obs) == AGENTS
    for agent in AGENTS:
        np.testing.assert_array_equal(obs[agent], core_obs)
        assert bool(env.observation_space(agent).contains(obs[agent]))
        assert env.observation_space(agent).shape == (12,)
        assert env.action_space(agent).n == 5
    np.testing.assert_array_equal(state.world.positions, world.positions)
    assert np.asarray(state.malfunctions.kind).tolist() == [0, 0, 0, rules.IMMOBILE]
    assert int(state.step) == 0
    np.testing.assert_array_equal(env.world_state(state), core_obs)
    assert env.name == "GridWorldJaxMARL" and env.agent_classes == {"robot": AGENTS}
    avail = env.get_avail_actions(state)
    assert all(np.asarray(avail[a]).tolist() == [True] * 5 for a in AGENTS)


@pytest.mark.slow
def test_steps_follow_the_core() -> None:
    malfunctions = {"agent_3": "immobile", "agent_1": "one-way:left"}
    env = GridWorldJaxMARL("wide6", malfunctions=malfunctions)
    params = core.make_params("wide6", malfunctions=malfunctions)
    _, state = env.reset(jax.random.key(3))
    _, world = core.reset(jax.random.key(3), params)
    rng = np.random.default_rng(0)
    core_step = jax.jit(core.step)
    for t in range(12):
        joint = rng.integers(0, 5, size=4)
        obs, state, rewards, dones, infos = env.step(jax.random.key(t), state, _actions(joint))
        core_obs, world, core_rewards, terminated, truncated, info = core_step(
            jax.random.key(0), world, jnp.asarray(joint, jnp.int32), params
        )
        assert [float(rewards[a]) for a in AGENTS] == np.asarray(core_rewards).tolist()
        np.testing.assert_array_equal(state.world.positions, world.positions)
        np.testing.assert_array_equal(obs["agent_2"], core_obs)
        np.testing.assert_array_equal(infos["effective_action"], info["effective_actions"])
        np.testing.assert_array_equal(infos["consumed"], info["consumed"])
        assert bool(dones["__all__"]) == bool(terminated | truncated) is False
        assert int(state.step) == t + 1


def test_infos_are_per_agent_arrays() -> None:
    env = GridWorldJaxMARL()
    _, state = env.reset(jax.random.key(0))
    *_, infos = env.step(jax.random.key(1), state, _actions([2, 0, 4, 4]))
    assert set(infos) == {
        "consumed",
        "on_resource",
        "effective_action",
        "resources_left",
        "truncated",
    }
    assert all(v.shape == (4,) for v in infos.values())
    assert np.asarray(infos["resources_left"]).tolist() == [4, 4, 4, 4]


def test_the_erratic_malfunction_follows_the_key() -> None:
    env = GridWorldJaxMARL(malfunctions={a: "erratic:1.0" for a in AGENTS})
    _, state = env.reset(jax.random.key(0))

    def positions(seed: int) -> list[list[int]]:
        _, after, *_ = env.step(jax.random.key(seed), state, _actions([4, 4, 4, 4]))
        return np.asarray(after.world.positions).tolist()

    assert positions(1) == positions(1)
    assert len({str(positions(s)) for s in range(6)}) > 1


def test_termination_ends_and_resets_keeping_the_malfunctions() -> None:
    env = GridWorldJaxMARL("0*\n1*")
    _, state = env.reset(jax.random.key(0))
    state = env.set_malfunctions(state, {"agent_1": "one-way:right"})
    obs, after, rewards, dones, infos = env.step(
        jax.random.key(1), state, _actions([3, 3], AGENTS[:2])
    )
    assert {k: bool(v) for k, v in dones.items()} == {
        "agent_0": True,
        "agent_1": True,
        "__all__": True,
    }
    assert {a: float(r) for a, r in rewards.items()} == {"agent_0": 10.0, "agent_1": 10.0}
    assert np.asarray(infos["truncated"]).tolist() == [False, False]
    assert np.asarray(infos["consumed"]).tolist() == [1, 1]
    # The returned obs and state are the next episode's start...
    start_obs, start = env.reset(jax.random.key(9))
    np.testing.assert_array_equal(obs["agent_0"], start_obs["agent_0"])
    np.testing.assert_array_equal(after.world.positions, start.world.positions)
    assert int(after.step) == 0 and not bool(after.world.consumed.any())
    # ... with the malfunction it had.
    assert np.asarray(after.malfunctions.kind).tolist() == [0, rules.ONE_WAY]


def test_truncation_is_done_and_flagged() -> None:
    env = GridWorldJaxMARL(max_steps=2)
    _, state = env.reset(jax.random.key(0))
    _, state, _, dones, infos = env.step(jax.random.key(1), state, _actions([4] * 4))
    assert not bool(dones["__all__"]) and not bool(infos["truncated"].any())
    _, state, rewards, dones, infos = env.step(jax.random.key(2), state, _actions([4] * 4))
    assert bool(dones["__all__"]) and bool(infos["truncated"].all())
    assert float(rewards["agent_0"]) == -4.0
    assert int(state.step) == 0


@pytest.mark.slow
def test_reset_state_replaces_the_automatic_reset() -> None:
    env = GridWorldJaxMARL("0*\n1*")
    _, state = env.reset(jax.random.key(0))
    _, moved, *_ = env.step(jax.random.key(1), state, _actions([4, 1], AGENTS[:2]))
    chosen = moved.replace(world=moved.world.replace(time=jnp.int32(7)))
    obs, after, *_ = env.step(jax.random.key(2), state, _actions([3, 3], AGENTS[:2]), chosen)
    assert int(after.step) == 7
    np.testing.assert_array_equal(after.world.positions, moved.world.positions)
    np.testing.assert_array_equal(obs["agent_1"], env.world_state(chosen))


@pytest.mark.slow
def test_vmap_with_one_malfunction_per_env_never_recompiles() -> None:
    env = GridWorldJaxMARL()
    keys = jax.random.split(jax.random.key(0), 2)
    _, state = jax.vmap(env.reset)(keys)
    broken = env.malfunctions({"agent_3": "immobile"})
    healthy = env.malfunctions(None)
    per_env = jax.tree.map(lambda b, h: jnp.stack([b, h]), broken, healthy)
    state = state.replace(malfunctions=per_env)
    up = {a: jnp.zeros(2, jnp.int32) for a in AGENTS}
    step = jax.jit(jax.vmap(env.step))
    _, after, _, _, infos = step(keys, state, up)
    # agent_3 starts at (2, 2): immobile in env 0, it moves up in env 1.
    assert np.asarray(after.world.positions[:, 3]).tolist() == [[2, 2], [1, 2]]
    assert np.asarray(infos["effective_action"][:, 3]).tolist() == [4, 0]
    compiled = step._cache_size()
    swapped = state.replace(malfunctions=jax.tree.map(lambda x: x[::-1], per_env))
    _, after, *_ = step(keys, swapped, up)
    assert np.asarray(after.world.positions[:, 3]).tolist() == [[1, 2], [2, 2]]
    assert step._cache_size() == compiled


def test_set_malfunctions_reaches_into_wrapper_states() -> None:
    @struct.dataclass
    class Wrapped:  # the shape of JaxMARL's LogEnvState
        env_state: JaxMARLState
        returns: jax.Array

    env = GridWorldJaxMARL()
    _, state = jax.vmap(env.reset)(jax.random.split(jax.random.key(0), 3))
    wrapped = env.set_malfunctions(Wrapped(state, jnp.zeros(3)), {"agent_0": "erratic:0.5"})
    assert wrapped.env_state.malfunctions.kind.shape == (3, 4)
    assert np.asarray(wrapped.env_state.malfunctions.prob[:, 0]).tolist() == [0.5] * 3
    # A batched assignment (one per env) goes in as it is.
    per_env = jax.tree.map(lambda x: x.at[1].set(0), wrapped.env_state.malfunctions)
    again = env.set_malfunctions(state, per_env)
    assert np.asarray(again.malfunctions.kind[:, 0]).tolist() == [rules.ERRATIC, 0, rules.ERRATIC]
    with pytest.raises(
        CoadaptError, match="set_malfunctions got a dict, which holds no JaxMARLState"
    ):
        env.set_malfunctions({"state": state}, None)
    with pytest.raises(CoadaptError, match="unknown malfunction 'sleepy'"):
        env.set_malfunctions(state, {"agent_0": "sleepy"})


def test_missing_actions_and_bad_settings_are_clear_errors() -> None:
    env = GridWorldJaxMARL()
    _, state = env.reset(jax.random.key(0))
    with pytest.raises(CoadaptError, match="no action for agent_2, agent_3; give an action 0..4"):
        env.step(jax.random.key(1), state, _actions([0, 0], AGENTS[:2]))
    idle = dict.fromkeys(AGENTS, 4)
    for bad, needle in (
        ({**idle, "agent_0": 2.7}, "agent_0 is a float32"),  # never cut to 2 (left)
        ({**idle, "agent_0": True}, "agent_0 is a bool"),  # never promoted to 1 (down)
        ({**idle, "agent_7": 1}, "no agent agent_7"),
        (jnp.full(4, 4), "dict of agent to action.*got an array"),
    ):
        with pytest.raises(CoadaptError, match=needle):
            env.step(jax.random.key(1), state, bad)
    # Out of range, which jit cannot refuse: idle, never a move read from the table's end.
    for value in (-3, -1, 5):
        _, moved, _, _, infos = env.step(jax.random.key(1), state, {**idle, "agent_0": value})
        assert np.array_equal(moved.world.positions, state.world.positions)
        assert int(infos["effective_action"][0]) == 4
    with pytest.raises(CoadaptError, match="unknown layout"):
        GridWorldJaxMARL("nowhere")
    with pytest.raises(CoadaptError, match="unknown agent id 'agent_7'"):
        GridWorldJaxMARL(malfunctions={"agent_7": "immobile"})


def test_local_spaces() -> None:
    discrete, box = jaxmarl_env.Discrete(5), jaxmarl_env.Box(0.0, 1.0, (3,))
    draws = jax.vmap(discrete.sample)(jax.random.split(jax.random.key(0), 200))
    assert draws.dtype == jnp.int32 and set(np.asarray(draws).tolist()) == {0, 1, 2, 3, 4}
    assert bool(discrete.contains(jnp.int32(4))) and not bool(discrete.contains(jnp.int32(5)))
    sample = box.sample(jax.random.key(1))
    assert sample.shape == (3,) and bool(box.contains(sample))
    assert not bool(box.contains(jnp.array([0.5, 1.5, 0.5])))


def test_make_names_the_env_with_the_gymnasium_ids() -> None:
    env = jaxmarl_env.make("coadapt/GridWorld-Paper-Immobile-v0")
    assert type(env) is GridWorldJaxMARL and env.params.max_steps == 25
    assert np.asarray(env.params.malfunctions.kind).tolist() == [0, 0, 0, rules.IMMOBILE]
    # kwargs override the id's settings, as in gymnasium.make.
    env = jaxmarl_env.make("coadapt/GridWorld-Paper-v0", max_steps=7)
    assert (env.params.max_steps, env.num_agents) == (7, 4)
    assert not np.asarray(env.params.malfunctions.kind).any()
    env = jaxmarl_env.make(layout="wide6", malfunctions={"agent_1": "immobile"})
    assert env.params.width == 6 and int(env.params.malfunctions.kind[1]) == rules.IMMOBILE
    with pytest.raises(CoadaptError, match="unknown env id 'coadapt/Nowhere-v0': coadapt's are "):
        jaxmarl_env.make("coadapt/Nowhere-v0")


def test_make_without_jaxmarl_names_only_coadapt_ids(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(jaxmarl_env, "HAVE_JAXMARL", False)
    assert type(jaxmarl_env.make("coadapt/GridWorld-v0")) is GridWorldJaxMARL
    with pytest.raises(CoadaptError, match="jaxmarl is not installed"):
        jaxmarl_env.make("MPE_simple_spread_v3")


ROLLOUT = """
import jax, jax.numpy as jnp
from coadapt.env import jaxmarl_env
env = jaxmarl_env.GridWorldJaxMARL("paper", malfunctions={"agent_3": "immobile"})

def body(state, key):
    acts = {a: jax.random.randint(k, (3,), 0, 5) for a, k in zip(env.agents, jax.random.split(key, 4))}
    _, state, rewards, dones, _ = jax.vmap(env.step)(jax.random.split(key, 3), state, acts)
    return state, jnp.stack([rewards[a] for a in env.agents])

_, state = jax.vmap(env.reset)(jax.random.split(jax.random.key(0), 3))
_, rewards = jax.jit(lambda s: jax.lax.scan(body, s, jax.random.split(jax.random.key(1), 30)))(state)
print(jaxmarl_env.HAVE_JAXMARL, type(env.action_space("agent_0")).__module__)
print(float(rewards.sum()))
"""


@pytest.mark.slow
def test_works_without_jaxmarl_and_gives_the_same_rollout() -> None:
    def run(hide_jaxmarl: bool) -> list[str]:
        code = ("import sys; sys.modules['jaxmarl'] = None\n" if hide_jaxmarl else "") + ROLLOUT
        done = subprocess.run(
            [sys.executable, "-c", textwrap.dedent(code)],
            capture_output=True,
            text=True,
            timeout=300,
            env={**os.environ, "JAX_PLATFORMS": "cpu"},
        )
        assert done.returncode == 0, done.stderr
        return done.stdout.splitlines()[-2:]

    without = run(hide_jaxmarl=True)
    assert without[0] == "False coadapt.env.jaxmarl_env"
    if jaxmarl_env.HAVE_JAXMARL:
        with_it = run(hide_jaxmarl=False)
        assert with_it[0] == "True jaxmarl.environments.spaces"
        assert with_it[1] == without[1]


# --- inside JaxMARL's own wrappers -------------------------------------------------------------


def test_is_a_jaxmarl_multi_agent_env() -> None:
    pytest.importorskip("jaxmarl")
    from jaxmarl.environments import spaces
    from jaxmarl.environments.multi_agent_env import MultiAgentEnv

    env = GridWorldJaxMARL()
    assert jaxmarl_env.HAVE_JAXMARL
    assert isinstance(env, MultiAgentEnv)
    assert isinstance(env.action_space("agent_0"), spaces.Discrete)
    assert isinstance(env.observation_space("agent_0"), spaces.Box)


@pytest.mark.slow
def test_log_wrapper_under_jit_and_vmap() -> None:
    pytest.importorskip("jaxmarl")
    from jaxmarl.wrappers.baselines import LogWrapper

    env = LogWrapper(GridWorldJaxMARL("0.*\n1.*", max_steps=5))
    n_envs, n_steps = 4, 24

    def body(state, key):
        key_act, key_step = jax.random.split(key)
        keys = jax.random.split(key_act, 2)
        actions = {
            a: jax.random.randint(k, (n_envs,), 0, 5) for a, k in zip(env.agents, keys, strict=True)
        }
        _, state, rewards, dones, info = jax.vmap(env.step)(
            jax.random.split(key_step, n_envs), state, actions
        )
        return state, (jnp.stack([rewards[a] for a in env.agents], -1), dones["__all__"], info)

    @jax.jit
    def run(key):
        _, state = jax.vmap(env.reset)(jax.random.split(key, n_envs))
        return jax.lax.scan(body, state, jax.random.split(key, n_steps))[1]

    rewards, ended, info = jax.device_get(run(jax.random.key(0)))
    assert rewards.shape == (n_steps, n_envs, 2) and ended.any()
    # Independently: the returns and lengths of every finished episode.
    for e in range(n_envs):
        start = 0
        for t in np.flatnonzero(ended[:, e]):
            np.testing.assert_allclose(
                info["returned_episode_returns"][t, e], rewards[start : t + 1, e].sum(0)
            )
            assert (info["returned_episode_lengths"][t, e] == t + 1 - start).all()
            start = t + 1
    # The baselines' metric pattern: every info masked by returned_episode, then averaged.
    means = jax.tree.map(
        lambda x: jnp.nanmean(jnp.where(info["returned_episode"], x, jnp.nan)), info
    )
    assert set(means) >= {"returned_episode_returns", "consumed", "truncated"}
    assert all(np.isfinite(float(v)) for v in means.values())


@pytest.mark.slow
def test_ct_rollout_manager_of_the_q_learning_baselines() -> None:
    pytest.importorskip("jaxmarl")
    from jaxmarl.wrappers.baselines import CTRolloutManager, LogWrapper

    batch = 3
    manager = CTRolloutManager(LogWrapper(GridWorldJaxMARL("paper")), batch_size=batch)
    manager.global_state = lambda obs, state: obs["agent_0"]
    assert (manager.obs_size, manager.max_action_space) == (16, 5)

    def body(state, key):
        key_act, key_step = jax.random.split(key)
        keys = jax.random.split(key_act, 4)
        actions = {a: manager.batch_sample(k, a) for a, k in zip(manager.agents, keys, strict=True)}
        obs, state, rewards, dones, infos = manager.batch_step(key_step, state, actions)
        valid = manager.get_valid_actions(state.env_state)
        return state, (obs, rewards, infos["effective_action"], valid["agent_0"])

    @jax.jit
    def run(state, key):
        return jax.lax.scan(body, state, jax.random.split(key, 8))

    obs, state = manager.batch_reset(jax.random.key(0))
    assert obs["__all__"].shape == (batch, 12) and obs["agent_1"].shape == (batch, 16)
    np.testing.assert_array_equal(obs["agent_1"][:, 12:], np.tile(np.eye(4)[1], (batch, 1)))
    state = manager.set_malfunctions(state, {"agent_3": "immobile"})
    state, (obs, rewards, effective, valid) = run(state, jax.random.key(1))
    np.testing.assert_array_equal(obs["__all__"], obs["agent_2"][..., :12])
    total = sum(rewards[a] for a in manager.agents)
    np.testing.assert_allclose(rewards["__all__"], total)
    assert valid.shape == (8, batch, 5)
    assert (np.asarray(effective[..., 3]) == rules.IDLE).all()
    # Healthy again: agent_3 now does what it chose, so it moves at some point.
    state = manager.set_malfunctions(state, None)
    _, (_, _, effective, _) = run(state, jax.random.key(2))
    assert (np.asarray(effective[..., 3]) != rules.IDLE).any()


def test_make_passes_jaxmarl_ids_to_jaxmarl_make() -> None:
    jaxmarl = pytest.importorskip("jaxmarl")
    env = jaxmarl_env.make("MPE_simple_spread_v3", max_steps=7)
    assert type(env) is type(jaxmarl.make("MPE_simple_spread_v3")) and env.max_steps == 7
    with pytest.raises(CoadaptError, match="JaxMARL's are listed in jaxmarl.registered_envs"):
        jaxmarl_env.make("MPE_nowhere_v3")


def test_jaxmarl_make_cannot_be_taught_a_new_id(monkeypatch: pytest.MonkeyPatch) -> None:
    """Documents jaxmarl 0.2's registration (docs/interop.md): ``jaxmarl.make`` is a fixed chain
    of ids behind the ``registered_envs`` list, with no registry to add to. Listing an id only
    gets it past the guard, to an unbound ``env``. If this fails, JaxMARL can register envs:
    register coadapt's ids there and update the docs."""
    jaxmarl = pytest.importorskip("jaxmarl")
    from jaxmarl import registration

    with pytest.raises(ValueError, match="not in registered jaxmarl environments"):
        jaxmarl.make("coadapt/GridWorld-Paper-v0")
    assert not hasattr(registration, "register")
    monkeypatch.setattr(
        registration, "registered_envs", [*registration.registered_envs, "coadapt/GridWorld-v0"]
    )
    with pytest.raises(UnboundLocalError):
        jaxmarl.make("coadapt/GridWorld-v0")
