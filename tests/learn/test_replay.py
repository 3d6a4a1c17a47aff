import jax
import jax.numpy as jnp
import numpy as np
import pytest

from coadapt.learn.replay import replay_add, replay_init, replay_sample


def _batch(values, n_agents=2, obs_dim=3):
    t = len(values)
    v = jnp.asarray(values, jnp.float32)
    return {
        "obs": jnp.tile(v[:, None], (1, obs_dim)),
        "actions": jnp.tile(v[:, None].astype(jnp.int32), (1, n_agents)),
        "rewards": jnp.tile(v[:, None], (1, n_agents)),
        "next_obs": jnp.tile(v[:, None] + 0.5, (1, obs_dim)),
        "terminated": jnp.zeros((t,), bool),
    }


@pytest.mark.slow
def test_only_valid_rows_are_written_in_order():
    r = replay_init(10, 3, 2)
    r = replay_add(r, _batch([1, 2, 3, 4]), jnp.array([True, True, False, False]))
    assert int(r.size) == 2 and int(r.ptr) == 2
    np.testing.assert_array_equal(np.asarray(r.obs[:3, 0]), [1, 2, 0])


def test_invalid_rows_leave_every_unwritten_slot_untouched():
    r = replay_init(10, 3, 2)
    r = replay_add(r, _batch([1, 2, 3, 4]), jnp.array([False, True, False, False]))
    assert float(r.obs[0, 0]) == 2 and float(r.next_obs[0, 0]) == 2.5
    for field in ("obs", "actions", "rewards", "next_obs"):
        assert not np.asarray(getattr(r, field)[1:]).any(), field


@pytest.mark.slow
def test_wrap_around_overwrites_the_oldest():
    r = replay_init(5, 3, 2)
    r = replay_add(r, _batch([1, 2, 3, 4]), jnp.ones(4, bool))
    r = replay_add(r, _batch([5, 6, 7]), jnp.ones(3, bool))
    assert int(r.size) == 5 and int(r.ptr) == 2
    np.testing.assert_array_equal(np.asarray(r.obs[:, 0]), [6, 7, 3, 4, 5])
    np.testing.assert_array_equal(np.asarray(r.next_obs[:, 0]), [6.5, 7.5, 3.5, 4.5, 5.5])


@pytest.mark.slow
def test_sampling_draws_only_filled_rows_and_is_seeded():
    r = replay_init(100, 3, 2)
    r = replay_add(r, _batch([1, 2, 3]), jnp.ones(3, bool))
    a = replay_sample(r, jax.random.PRNGKey(0), 500)
    b = replay_sample(r, jax.random.PRNGKey(0), 500)
    vals = np.asarray(a["obs"][:, 0])
    assert set(vals.tolist()) == {1.0, 2.0, 3.0}
    np.testing.assert_array_equal(vals, np.asarray(b["obs"][:, 0]))
    # A transition's fields stay together.
    np.testing.assert_array_equal(np.asarray(a["rewards"][:, 0]), vals)
