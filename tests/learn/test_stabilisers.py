"""The stabilisers of docs/stability.md, each a config key, each checked against its definition."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from coadapt.config.bridge import make_trainer
from coadapt.learn.chunk import run_chunk
from coadapt.learn.replay import episode_replay_add, episode_replay_init, episode_replay_sample

from .configs import tiny_config


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def _batch(key, shape=(6,), n=4, obs_dim=12):
    k = jax.random.split(key, 5)
    return {
        "obs": jax.random.uniform(k[0], (*shape, obs_dim)),
        "next_obs": jax.random.uniform(k[1], (*shape, obs_dim)),
        "actions": jax.random.randint(k[2], (*shape, n), 0, 5),
        "rewards": jax.random.normal(k[3], (*shape, n)) * 5,
        "terminated": jax.random.uniform(k[4], shape) < 0.3,
    }


def _vdn_errors(tr, params, target, batch):
    """Team TD errors recomputed with numpy from the networks' outputs."""
    q = np.asarray(tr.networks.apply(params["agents"], batch["obs"]))
    a = np.asarray(batch["actions"])
    q_taken = np.take_along_axis(q, a[..., None], -1)[..., 0].sum(-1)
    q_next = np.asarray(tr.networks.apply(target["agents"], batch["next_obs"])).max(-1).sum(-1)
    keep = 0.99 * (1 - np.asarray(batch["terminated"], float))
    return q_taken - (np.asarray(batch["rewards"]).sum(-1) + keep * q_next)


@pytest.mark.slow
@pytest.mark.parametrize("delta", [0.5, 3.0])
def test_huber_loss_is_squared_inside_delta_and_linear_outside(delta):
    tr = make_trainer(tiny_config("learning.loss='huber'", f"learning.huber_delta={delta}"), "vdn")
    params, target = tr.init(0).params, tr.init(1).params
    batch = _batch(jax.random.PRNGKey(0))
    err = _vdn_errors(tr, params, target, batch)
    small = np.abs(err) <= delta
    assert (~small).any() and (small.any() or delta < 1)  # both branches, for delta=3
    expected = np.where(small, err**2, 2 * delta * np.abs(err) - delta**2)
    loss = float(tr.td_loss(params, target, batch, jnp.eye(4)))
    np.testing.assert_allclose(loss, expected.mean(), rtol=1e-5)


@pytest.mark.slow
def test_episode_batches_average_over_valid_steps_only():
    tr = make_trainer(tiny_config(), "vdn")
    params, target = tr.init(0).params, tr.init(1).params
    batch = _batch(jax.random.PRNGKey(1), shape=(3, 5))
    valid = np.array([[1, 1, 0, 0, 0], [1, 1, 1, 1, 1], [1, 0, 0, 0, 0]], bool)
    err = _vdn_errors(tr, params, target, batch)
    loss = float(tr.td_loss(params, target, {**batch, "valid": jnp.asarray(valid)}, jnp.eye(4)))
    np.testing.assert_allclose(loss, (err[valid] ** 2).mean(), rtol=1e-5)


@pytest.mark.slow
def test_episode_replay_keeps_whole_episodes_and_wraps():
    r = episode_replay_init(2, 3, 1, 1)
    for value, length in ((1.0, 2), (2.0, 3), (3.0, 1)):
        steps = {
            "obs": jnp.full((3, 1), value),
            "next_obs": jnp.full((3, 1), value),
            "actions": jnp.zeros((3, 1), jnp.int32),
            "rewards": jnp.full((3, 1), value),
            "terminated": jnp.zeros(3, bool),
        }
        r = episode_replay_add(r, steps, jnp.arange(3) < length)
    assert int(r.size) == 2 and int(r.ptr) == 1
    np.testing.assert_array_equal(np.asarray(r.obs[:, 0, 0]), [3.0, 2.0])  # 1.0 overwritten
    np.testing.assert_array_equal(np.asarray(r.valid), [[1, 0, 0], [1, 1, 1]])
    sample = episode_replay_sample(r, jax.random.PRNGKey(0), 64)
    # An episode's rows and mask travel together.
    lengths = np.asarray(sample["valid"]).sum(-1)
    np.testing.assert_array_equal(np.where(lengths == 1, 3.0, 2.0), sample["obs"][:, 0, 0])


@pytest.mark.slow
def test_episode_sampling_unit_trains_on_padded_episodes():
    tr = make_trainer(tiny_config("learning.sample_unit='episode'"), "qmix")
    state, m = run_chunk(tr, tr.init_batch([0]), 0, 12)
    assert state.replay.valid.shape == (1, 300 // 25, 25)
    assert int(state.replay.size[0]) == 12
    stored = np.asarray(state.replay.valid[0]).sum(-1)
    np.testing.assert_array_equal(stored, np.asarray(m["episode_length"])[:, 0])
    assert np.all(np.isfinite(np.asarray(m["loss"])))


@pytest.mark.slow
@pytest.mark.parametrize("truncation", ["bootstrap", "terminal"])
def test_truncation_stops_bootstrapping_only_when_asked(truncation):
    tr = make_trainer(tiny_config("env.max_steps=3", f"learning.truncation='{truncation}'"), "vdn")
    trans, valid, _ = tr.rollout(tr.init(0).params, tr.env_params, jax.random.PRNGKey(0), 1.0)
    assert np.asarray(valid).all()  # three random steps never finish the paper world
    np.testing.assert_array_equal(
        np.asarray(trans["terminated"]), [False, False, truncation == "terminal"]
    )


@functools.cache
def _gradient():
    tr = make_trainer(tiny_config(), "vdn")
    params, target = tr.init(0).params, tr.init(1).params
    batch = _batch(jax.random.PRNGKey(3))
    return params, jax.jit(jax.grad(tr.td_loss))(params, target, batch, jnp.eye(4))


def _moved(*overrides):
    """The largest weight change of one optimiser step on one TD-loss gradient: the trainer's
    own optimiser and loss, without compiling a training chunk."""
    params, grads = _gradient()
    optimizer = make_trainer(tiny_config(*overrides), "vdn").optimizer
    updates, _ = optimizer.update(grads, optimizer.init(params), params)
    return max(float(np.abs(u).max()) for u in _leaves(updates))


@pytest.mark.slow
def test_adam_eps_and_gradient_clipping_reach_the_optimizer():
    adam = _moved("learning.adam_eps=1e-8")
    # Adam's first step is lr * sign(g) per weight; a huge eps turns it into lr * g / eps.
    assert adam == pytest.approx(1e-3, rel=1e-3)
    assert _moved("learning.adam_eps=1e6") < 1e-6
    loose = _moved()  # tiny_config's eps, 1.0, damps small gradients
    assert loose < adam
    assert _moved("learning.adam_eps=3.0") < loose  # the presets' eps damps them more
    # With a large eps the step follows the gradient's size, so clipping it shows.
    clipped = _moved("learning.adam_eps=1.0", "learning.grad_clip_norm=1e-3")
    assert clipped < loose / 10


#: Epsilon counted in environment steps, a settle period and a Polyak target: one compiled
#: program, three tests (none of them depends on what the others change). The detector's
#: window (400 episodes by default) outlasts the 60-episode run, so it collects armed
#: episodes and never fires.
STEPS = (
    "exploration.unit='steps'",
    "exploration.decay_steps=200",
    "exploration.eps_end=0.1",
    "trigger.mode='detect'",
    "trigger.settle_episodes=7",
    "learning.target_tau=0.25",
)
EPISODES = ("exploration.decay_episodes=20", "trigger.mode='detect'", "trigger.settle_episodes=7")


@pytest.mark.slow
def test_polyak_target_moves_a_fraction_tau_after_every_episode(trainer):
    tr = trainer("vdn", *STEPS)  # learning.target_tau = 0.25
    before = tr.init_batch([0])
    old_target = _leaves(before.target_params)
    state, _ = run_chunk(tr, before, 0, 1)
    for t_new, t_old, p in zip(
        _leaves(state.target_params), old_target, _leaves(state.params), strict=True
    ):
        np.testing.assert_allclose(t_new, 0.75 * t_old + 0.25 * p, rtol=1e-5, atol=1e-7)


@pytest.mark.slow
def test_epsilon_can_count_environment_steps(learn_run):
    _, m = learn_run("vdn", (0,), 60, *STEPS)
    steps = np.concatenate([[0], np.cumsum(m["episode_length"][:, 0])[:-1]])
    expected = 1.0 - 0.9 * np.clip(steps / 200, 0, 1)
    np.testing.assert_allclose(m["epsilon"][:, 0], expected, rtol=1e-6)
    assert steps[-1] > 200  # the floor is reached within the run


@pytest.mark.slow
@pytest.mark.parametrize("unit", ["episodes", "steps"])
def test_trigger_arms_a_settle_period_after_epsilon_reaches_its_floor(unit, learn_run):
    state, m = learn_run("vdn", (0,), 60, *(STEPS if unit == "steps" else EPISODES))
    eps = m["epsilon"][:, 0]
    first_floor = int(np.flatnonzero(np.isclose(eps, eps.min()))[0])
    assert 0 < first_floor < 50
    assert int(state.episodes_at_floor[0]) == 60 - first_floor
    # The detector collects one sample per armed episode: arming waits 7 episodes at the floor.
    assert int(state.trigger.count[0]) == 60 - first_floor - 7
    assert int(state.trigger.detections[0]) == 0


@pytest.mark.slow
@pytest.mark.parametrize("base", ["iql", "vdn", "qmix"])
def test_a_ca_variant_equals_its_base_until_the_first_firing(base, learn_run):
    """The before-phase figures of docs/stability.md hold for both members of a pair."""
    # tiny_config's oracle trigger: the first firing is the malfunction at episode 30.
    _, plain = learn_run(base, (0,), 45)
    _, ca = learn_run(f"ca-{base}", (0,), 45)
    for key in ("train_reward", "test_reward", "episode_length", "loss"):
        np.testing.assert_array_equal(plain[key][:31], ca[key][:31])
    # After the firing the relational networks differ, and so does learning.
    assert not np.array_equal(plain["loss"][32:], ca["loss"][32:])
