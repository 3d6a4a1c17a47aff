"""Independent recomputation of the learner's plumbing (docs/stability.md, "Ruling out bugs").

The networks are re-evaluated with numpy from the raw parameters, and the greedy test and the
epsilon-greedy rollout are replayed step by step on the host through the environment's
``step``: the learner's own code paths (vmapped agent MLPs, the scanned rollout and its masks,
the replay writes) are what is checked.
"""

import jax
import jax.numpy as jnp
import numpy as np

from coadapt.env import core
from coadapt.experiment.config import make_trainer
from coadapt.learn.replay import replay_add

from .configs import tiny_config


def numpy_q(agent_params, obs):
    """Per-agent MLPs evaluated with numpy: ``(obs_dim,) -> (n, A)``."""
    layers = agent_params["params"]
    n = layers["head"]["kernel"].shape[0]
    hidden = sorted(k for k in layers if k.startswith("hidden_"))
    out = []
    for i in range(n):
        x = np.asarray(obs, np.float64)
        for name in hidden:
            x = np.maximum(
                x @ np.asarray(layers[name]["kernel"][i]) + np.asarray(layers[name]["bias"][i]),
                0,
            )
        out.append(
            x @ np.asarray(layers["head"]["kernel"][i]) + np.asarray(layers["head"]["bias"][i])
        )
    return np.stack(out)


def test_agent_networks_are_the_mlps_the_config_names():
    tr = make_trainer(tiny_config("network.hidden=[32, 16, 8]"), "vdn")
    params = tr.init(3).params["agents"]
    layers = params["params"]
    assert sorted(layers) == ["head", "hidden_0", "hidden_1", "hidden_2"]
    assert [layers[f"hidden_{i}"]["kernel"].shape for i in range(3)] == [
        (4, 12, 32),
        (4, 32, 16),
        (4, 16, 8),
    ]
    obs = jax.random.uniform(jax.random.PRNGKey(0), (12,))
    np.testing.assert_allclose(
        np.asarray(tr.networks.apply(params, obs)), numpy_q(params, obs), rtol=1e-5, atol=1e-5
    )
    # The agents' networks are distinct (one MLP per agent, the paper's).
    q = numpy_q(params, obs)
    assert not np.allclose(q[0], q[1])


def test_greedy_test_equals_a_host_replay_of_the_greedy_policy(trainer, learn_run):
    tr = trainer("vdn")
    state, _ = learn_run("vdn", (0,), 45)  # some learning, so Q is not flat
    params = jax.tree_util.tree_map(lambda x: x[0], state.params)
    _, _, returns = tr.rollout(params, tr.env_params, jax.random.PRNGKey(5), jnp.float32(0.0))
    obs, env_state = core.reset(jax.random.PRNGKey(5), tr.env_params)
    total = np.zeros(4)
    for _ in range(tr.env_params.max_steps):
        action = numpy_q(params["agents"], obs).argmax(-1)
        obs, env_state, reward, terminated, truncated, _ = core.step(
            jax.random.PRNGKey(0), env_state, jnp.asarray(action), tr.env_params
        )
        total += np.asarray(reward)
        if bool(terminated) or bool(truncated):
            break
    np.testing.assert_allclose(np.asarray(returns), total, rtol=1e-6)


def test_rollout_records_what_the_environment_did_and_the_replay_keeps_it_in_order():
    tr = make_trainer(tiny_config("env.max_steps=25"), "vdn")
    params = tr.init(0).params
    trans, valid, returns = tr.rollout(params, tr.env_params, jax.random.PRNGKey(2), 0.5)
    trans = {k: np.asarray(v) for k, v in trans.items()}
    valid = np.asarray(valid)
    obs, env_state = core.reset(jax.random.PRNGKey(2), tr.env_params)
    ended = False
    for t in range(tr.env_params.max_steps):
        assert valid[t] == (not ended)
        if ended:
            continue
        np.testing.assert_allclose(trans["obs"][t], np.asarray(obs))
        obs, env_state, reward, terminated, truncated, _ = core.step(
            jax.random.PRNGKey(0), env_state, jnp.asarray(trans["actions"][t]), tr.env_params
        )
        np.testing.assert_allclose(trans["rewards"][t], np.asarray(reward))
        np.testing.assert_allclose(trans["next_obs"][t], np.asarray(obs))
        assert trans["terminated"][t] == bool(terminated)
        ended = bool(terminated) or bool(truncated)
    np.testing.assert_allclose(np.asarray(returns), (trans["rewards"] * valid[:, None]).sum(0))
    # The replay memory holds exactly the valid steps, in order, after a wrap-around.
    capacity = int(valid.sum()) + 3
    replay = tr._replay_init().replace(
        obs=jnp.zeros((capacity, 12)),
        actions=jnp.zeros((capacity, 4), jnp.int32),
        rewards=jnp.zeros((capacity, 4)),
        next_obs=jnp.zeros((capacity, 12)),
        terminated=jnp.zeros(capacity, bool),
    )
    replay = replay_add(replay, {k: jnp.asarray(v) for k, v in trans.items()}, jnp.asarray(valid))
    replay = replay_add(replay, {k: jnp.asarray(v) for k, v in trans.items()}, jnp.asarray(valid))
    n = int(valid.sum())
    order = [(n + i) % capacity for i in range(n)]  # the second copy starts at slot n
    np.testing.assert_allclose(np.asarray(replay.rewards)[order], trans["rewards"][valid])
    assert int(replay.size) == capacity
