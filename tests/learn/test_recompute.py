"""Independent recomputation of the learner's plumbing (docs/stability.md, "Ruling out bugs").

The networks are re-evaluated with numpy from the raw parameters, the greedy test and the
epsilon-greedy rollout are replayed step by step on the host through the environment's
``step``, and one training episode's replay writes, gradients, Adam steps and target copy are
redone in float64 numpy: the learner's own code paths (vmapped agent MLPs, the scanned
rollout and its masks, the replay writes, autodiff through the custom dense layer, optax) are
what is checked.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from coadapt.config.bridge import make_trainer
from coadapt.env import core
from coadapt.learn.chunk import run_chunk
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


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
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


def numpy_vdn_loss_and_grads(agent_params, target_params, batch, weights, gamma):
    """Paper eq. 1 for VDN with eq. 2's team reward, and its gradient by hand-written
    backpropagation through each agent's ReLU MLP, in float64."""
    layers = {
        k: {p: np.asarray(v, np.float64) for p, v in d.items()} for k, d in agent_params.items()
    }
    names = sorted(k for k in layers if k.startswith("hidden_")) + ["head"]
    n = layers["head"]["kernel"].shape[0]
    obs = np.asarray(batch["obs"], np.float64)
    actions = np.asarray(batch["actions"])
    rows = np.arange(len(obs))
    q_next = numpy_q(target_params, np.asarray(batch["next_obs"], np.float64)).max(-1)  # (n, B)
    r_team = (np.asarray(batch["rewards"], np.float64) @ np.asarray(weights, np.float64).T).sum(-1)
    keep = gamma * (1.0 - np.asarray(batch["terminated"], np.float64))
    target = r_team + keep * q_next.sum(0)
    acts, q_taken = [], np.zeros((n, len(obs)))
    for i in range(n):
        a = [obs]
        for name in names:
            z = a[-1] @ layers[name]["kernel"][i] + layers[name]["bias"][i]
            a.append(z if name == "head" else np.maximum(z, 0))
        acts.append(a)
        q_taken[i] = a[-1][rows, actions[:, i]]
    error = q_taken.sum(0) - target
    loss = float(np.mean(error**2))
    grads = {k: {p: np.zeros_like(v) for p, v in d.items()} for k, d in layers.items()}
    for i in range(n):
        delta = np.zeros_like(acts[i][-1])
        delta[rows, actions[:, i]] = 2.0 * error / len(obs)
        for depth in range(len(names) - 1, -1, -1):
            name, inputs = names[depth], acts[i][depth]
            grads[name]["kernel"][i] = inputs.T @ delta
            grads[name]["bias"][i] = delta.sum(0)
            delta = (delta @ layers[name]["kernel"][i].T) * (inputs > 0)
    return loss, grads


@pytest.mark.slow
def test_one_training_episode_equals_a_float64_recomputation(trainer):
    """Algorithm 1, one episode: the rollout's valid steps appended to the ring replay, ``m``
    Adam steps on uniform draws of ``b`` transitions with the gradient of eq. 1, and the hard
    target copy on every ``k``-th episode, all redone on the host."""
    tr = trainer("vdn")
    s = tr.spec
    episode = 24  # before tiny_config's malfunction; (24 + 1) % k == 0: a target copy follows
    batch_state, _ = run_chunk(tr, tr.init_batch([0]), 0, episode)
    # A copy first: the chunk program takes over (donates) the state it is given.
    before = jax.tree_util.tree_map(lambda x: jnp.array(x[0]), batch_state)
    after_batch, metrics = run_chunk(tr, batch_state, episode, 1)
    after = jax.tree_util.tree_map(lambda x: np.asarray(x[0]), after_batch)
    assert (episode + 1) % s.learning.target_update_every == 0

    k_roll, k_update, _ = jax.random.split(jax.random.fold_in(before.key, episode), 3)
    eps = float(np.asarray(metrics["epsilon"])[0, 0])
    trans, valid, _ = tr.rollout(before.params, tr.env_params, k_roll, jnp.float32(eps))
    valid = np.asarray(valid)
    # The ring: the valid steps in order from ``ptr``, wrapping around.
    replay = {
        f: np.array(getattr(before.replay, f))
        for f in ("obs", "actions", "rewards", "next_obs", "terminated")
    }
    slots = (int(before.replay.ptr) + np.arange(int(valid.sum()))) % s.learning.buffer_size
    for f in replay:
        replay[f][slots] = np.asarray(trans[f])[valid]
        np.testing.assert_array_equal(getattr(after.replay, f), replay[f])
    assert int(after.replay.ptr) == (int(before.replay.ptr) + valid.sum()) % s.learning.buffer_size
    filled = int(after.replay.size)
    assert filled == s.learning.buffer_size  # the ring has wrapped: every slot can be drawn

    params = {
        k: {p: np.asarray(v, np.float64) for p, v in d.items()}
        for k, d in before.params["agents"]["params"].items()
    }
    adam = before.opt_state[0]
    mu = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), adam.mu["agents"]["params"])
    nu = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), adam.nu["agents"]["params"])
    count, losses = int(adam.count), []
    target = before.target_params["agents"]
    for key in jax.random.split(k_update, s.learning.updates_per_episode):
        index = np.asarray(jax.random.randint(key, (s.learning.batch_size,), 0, filled))
        batch = {f: v[index] for f, v in replay.items()}
        loss, grads = numpy_vdn_loss_and_grads(
            params, target, batch, before.weights, s.learning.gamma
        )
        losses.append(loss)
        count += 1
        for name in params:
            for p in params[name]:
                g = grads[name][p]
                mu[name][p] = 0.9 * mu[name][p] + 0.1 * g
                nu[name][p] = 0.999 * nu[name][p] + 0.001 * g**2
                step = (mu[name][p] / (1 - 0.9**count)) / (
                    np.sqrt(nu[name][p] / (1 - 0.999**count)) + s.learning.adam_eps
                )
                params[name][p] = params[name][p] - s.learning.lr * step
    np.testing.assert_allclose(float(np.asarray(metrics["loss"])[0, 0]), np.mean(losses), rtol=1e-4)
    trained = after.params["agents"]["params"]
    moved = 0.0
    for name in params:
        for p in params[name]:
            old = np.asarray(before.params["agents"]["params"][name][p])
            np.testing.assert_allclose(trained[name][p] - old, params[name][p] - old, atol=1e-7)
            moved = max(moved, float(np.abs(params[name][p] - old).max()))
            np.testing.assert_array_equal(
                after.target_params["agents"]["params"][name][p], trained[name][p]
            )
    assert moved > 1e-4  # the check compares real steps, not two unchanged copies
